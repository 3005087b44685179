#!/usr/bin/env python
"""Where a recording's time goes (issue 19): the study of ``benchmarks/run.py --only study``
(twolink, quintic 2.5 s, erd) simulated once, then its .rrd written again and again, each
part timed alone, CPU (``time.process_time``: every thread of the process, rerun's own
writer threads too) beside the wall, medians of REPS.

    python benchmarks/recording_parts.py

Parts: rerun's stream with its file sink and default blueprint; the scalar series; the 3D
arm; the horizon strips; flush and disconnect. Then the whole ``write_recording`` as it is,
with rerun's batcher off (``ChunkBatcherConfig.NEVER``) and into a binary stream written to
the file at the end, alternated.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import TWOLINK  # noqa: E402

REPS = 10


def main() -> None:
    import rerun as rr

    import mbctl.recording as R
    from mbctl.study import simulate, study_from_dict

    cfg = study_from_dict({"study": {"robot": str(TWOLINK), "controllers": ["erd"], "name": "bench"},
                           "reference": {"kind": "quintic", "move_time": 2.0, "rest_time": 0.5}}, None)
    results, robot = simulate(cfg, ["erd"], horizon_every=cfg.record.horizon_every)
    res = results["erd"]
    T: dict[str, list] = {}

    def part(name, fn):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        T.setdefault(name, []).append((time.process_time() - c0, time.perf_counter() - w0))
        return out

    with TemporaryDirectory() as tmp:
        R.write_recording(res, Path(tmp) / "warm.rrd", cfg, robot)  # imports, first use
        for i in range(REPS):
            def stream():
                rec = rr.RecordingStream(R.APPLICATION_ID, recording_id="bench-erd", send_properties=False)
                rec.save(str(Path(tmp) / f"p{i}.rrd"), default_blueprint=R.blueprint(res))
                return rec

            rec = part("stream, file sink, blueprint", stream)
            t = [rr.TimeColumn("time", duration=res.t)]

            def series():
                for j, joint in enumerate(res.joint_names):
                    for name, a in (("q", res.q), ("q_meas", res.q_meas), ("v_est", res.v_est)):
                        R._series(rec, f"robot/{name}/{joint}", t, a[:, j], name)
                for j, label in enumerate(res.output_labels):
                    for name, a in (("true", res.y), ("measured", res.y_meas), ("r", res.r), ("e", res.r - res.y)):
                        R._series(rec, f"tip/{label}/{name}", t, a[:, j], name)
                for i_in in range(res.u_cmd.shape[1]):
                    R._series(rec, f"ctrl/u_cmd/{i_in}", t, res.u_cmd[:, i_in], "u")
                    R._series(rec, f"ctrl/tau/{i_in}", t, res.tau[:, i_in], "tau")
                R._series(rec, "qp/solve_time", t, res.log.solve_us, "us")
                R._series(rec, "qp/iterations", t, res.log.iterations, "it")

            part("scalar series", series)
            part("3D arm", lambda: R._log_arm(rec, res, robot, cfg.record.arm_every))
            part("horizon strips", lambda: R._log_horizon(rec, res, cfg))
            part("flush, disconnect", lambda: (rec.flush(), rec.disconnect()))
        whole = {"write_recording": None, "batcher NEVER": "NEVER", "binary stream": "binary"}
        orig = rr.RecordingStream
        for i in range(REPS):
            for name, how in whole.items():
                if how == "NEVER":
                    rr.RecordingStream = lambda *a, **k: orig(*a, batcher_config=rr.ChunkBatcherConfig.NEVER(), **k)
                try:
                    if how == "binary":
                        def binary():
                            rec = rr.RecordingStream(R.APPLICATION_ID, recording_id="bench-erd",
                                                     send_properties=False)
                            stream = rec.binary_stream()
                            rec.send_blueprint(R.blueprint(res), make_active=False, make_default=True)
                            R._series(rec, "robot/q/0", [rr.TimeColumn("time", duration=res.t)], res.q[:, 0], "q")
                            R._log_arm(rec, res, robot, cfg.record.arm_every)
                            R._log_horizon(rec, res, cfg)
                            (Path(tmp) / f"b{i}.rrd").write_bytes(stream.read(flush=True))

                        part(f"whole: {name} (one series)", binary)
                    else:
                        part(f"whole: {name}", lambda: R.write_recording(res, Path(tmp) / f"w{i}.rrd", cfg, robot))
                finally:
                    rr.RecordingStream = orig
    print(f"load {'/'.join(f'{x:.2f}' for x in os.getloadavg())}; medians of {REPS}")
    for name, v in T.items():
        v = np.array(v)
        print(f"  {name:40s} CPU {1e3 * np.median(v[:, 0]):6.1f} ms   wall {1e3 * np.median(v[:, 1]):6.1f} ms")


if __name__ == "__main__":
    main()
