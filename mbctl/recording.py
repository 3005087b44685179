"""Rerun recordings of a closed-loop run: one ``.rrd`` per controller.

Everything is logged in columns with ``send_columns`` on the ``time`` timeline (seconds),
so a recording costs little next to the simulation. Entity paths:

    robot/q/<joint>          true joint angle [rad]
    robot/q_meas/<joint>     encoder angle [rad]
    robot/v_est/<joint>      estimated joint speed [rad/s]
    tip/<output>/true        true output [m]
    tip/<output>/measured    output from the encoder angles [m]
    reference/<output>       reference r(k) [m]
    error/<output>           tracking error r - y [mm]
    ctrl/u_cmd/<i>           commanded torque [N m]
    ctrl/tau/<i>             applied torque [N m]
    qp/solve_time            optimisation time per step [us]
    qp/iterations            ProxSuite iterations per step (0: exact fast path)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

APPLICATION_ID = "mbctl"


def _series(rec, path: str, t, values, name: str) -> None:
    import rerun as rr

    rec.log(path, rr.SeriesLines(names=name), static=True)
    rec.send_columns(
        path,
        indexes=[rr.TimeColumn("time", duration=t)],
        columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values, dtype=float)),
    )


def write_recording(res, path: Path, config=None, robot=None) -> Path:
    """Write the run ``res`` (a ``RunResult``) to the ``.rrd`` file ``path``."""
    import rerun as rr

    study = getattr(config, "name", "study")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{study}-{res.name}", send_properties=False)
    rec.save(str(path))
    t = res.t
    for j, joint in enumerate(res.joint_names):
        _series(rec, f"robot/q/{joint}", t, res.q[:, j], f"q {joint} [rad]")
        _series(rec, f"robot/q_meas/{joint}", t, res.q_meas[:, j], f"q_meas {joint} [rad]")
        _series(rec, f"robot/v_est/{joint}", t, res.v_est[:, j], f"v_est {joint} [rad/s]")
    for j, label in enumerate(res.output_labels):
        _series(rec, f"tip/{label}/true", t, res.y[:, j], f"{label} true [m]")
        _series(rec, f"tip/{label}/measured", t, res.y_meas[:, j], f"{label} measured [m]")
        _series(rec, f"reference/{label}", t, res.r[:, j], f"r {label} [m]")
        _series(rec, f"error/{label}", t, 1e3 * (res.r[:, j] - res.y[:, j]), f"e {label} [mm]")
    for i in range(res.u_cmd.shape[1]):
        _series(rec, f"ctrl/u_cmd/{i}", t, res.u_cmd[:, i], f"u_cmd {i} [N m]")
        _series(rec, f"ctrl/tau/{i}", t, res.tau[:, i], f"tau {i} [N m]")
    _series(rec, "qp/solve_time", t, res.log.solve_us, "solve time [us]")
    _series(rec, "qp/iterations", t, res.log.iterations, "iterations")
    rec.flush()
    rec.disconnect()
    return path


def read_scalars(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Entity path -> (time [s], values) of every scalar series in an ``.rrd`` file."""
    from rerun.chunk import RrdReader

    parts: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" not in names or "time" not in names:
            continue
        t = np.asarray(batch.column(names.index("time")).cast("int64")) * 1e-9
        v = np.asarray(batch.column(names.index("Scalars:scalars")).flatten())
        parts.setdefault(chunk.entity_path, []).append((t, v))
    out = {}
    for entity, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        v = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], v[order])
    return out
