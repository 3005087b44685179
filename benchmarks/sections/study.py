"""Section 3, study throughput (twolink, quintic 2.5 s, erd, nonlinear plant): simulated s
per wall s with recording off and on, and where the time goes (pyinstrument).
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import numpy as np

from harness import Setup, TS, TWOLINK, figure, log, make_ctrl, med, no_gc, p99, pn, us


def _study_config(quick: bool):
    from mbctl.study import study_from_dict

    raw = {
        "study": {"robot": str(TWOLINK), "controllers": ["erd"], "name": "bench"},
        "reference": {"kind": "quintic", "move_time": 2.0, "rest_time": 0.5},
    }
    if quick:
        raw["study"]["duration"] = 0.3
    return study_from_dict(raw, None)


def _code_id(fn):
    code = fn.__code__
    return (os.path.realpath(code.co_filename), code.co_firstlineno, code.co_name)


def profile_study(cfg, out_dir: Path, S: Setup) -> dict:
    """Where the time of one recorded study goes, by function, with pyinstrument."""
    import mbctl.recording as recording
    import mbctl.simulate as simulate
    import mbctl.study as study
    from mbctl.controllers import make_controller
    from mbctl.mpc import MPCController
    from mbctl.plant import Plant, Sensors
    from mbctl.velocity import VelocityState

    cats = [
        ("plant step (Plant.step)", Plant.step),
        ("  divergence check (Plant._check)", Plant._check),
        ("controller step (MPCController.step)", MPCController.step),
        ("  output forward kinematics (VelocityState.measure_output)", VelocityState.measure_output),
        ("  box test (MPCController._box_ok)", MPCController._box_ok),
        ("  QP (MPCController._solve_qp)", MPCController._solve_qp),
        ("sensors (Sensors.measure)", Sensors.measure),
        ("closed loop, total (run_closed_loop)", simulate.run_closed_loop),
        ("recording (write_recording)", recording.write_recording),
        ("  scalar series (recording._series)", getattr(recording, "_series", None)),
        ("  3D arm (recording._log_arm)", getattr(recording, "_log_arm", None)),
        ("  horizon (recording._log_horizon)", getattr(recording, "_log_horizon", None)),
        ("time series (save_npz)", study.save_npz),
        ("set-up (study.prepare: URDF, linearisation, reference)", study.prepare),
        ("controller build (make_controller)", make_controller),
    ]
    cats = [(label, fn) for label, fn in cats if fn is not None]
    ids = {}
    for label, fn in cats:
        with contextlib.suppress(AttributeError):
            ids[_code_id(fn)] = label
    from mbctl.study import run_study

    tool = "pyinstrument"
    totals = {label: 0.0 for label, _ in cats}
    try:
        from pyinstrument import Profiler
    except ImportError:  # pragma: no cover - fall back to cProfile
        Profiler = None
    if Profiler is not None:
        prof = Profiler(interval=0.0002)
        prof.start()
        t0 = time.perf_counter()
        result = run_study(cfg, ["erd"], out_dir, record=True)
        wall = time.perf_counter() - t0
        prof.stop()
        root = prof.last_session.root_frame()

        def walk(frame, active):
            key = None
            if frame.file_path and frame.line_no is not None:
                key = (os.path.realpath(frame.file_path), frame.line_no, frame.function)
            label = ids.get(key)
            if label is not None and label not in active:
                totals[label] += frame.time
                active = active | {label}
            for child in frame.children:
                walk(child, active)

        walk(root, frozenset())
    else:  # pragma: no cover
        import cProfile
        import pstats

        tool = "cProfile"
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        result = run_study(cfg, ["erd"], out_dir, record=True)
        prof.disable()
        wall = time.perf_counter() - t0
        for (file, line, func), (_, _, _, ct, _) in pstats.Stats(prof).stats.items():
            label = ids.get((os.path.realpath(file), line, func))
            if label is not None:
                totals[label] += ct
    n_steps = int(result.results["erd"].t.size)
    # pin.aba is a Boost.Python function, invisible to both profilers: it is inside
    # Plant.step. Time it on recorded states, side by side, and count the calls.
    import pinocchio as pin

    from mbctl.plant import PlantConfig

    plant = Plant(S.robot, PlantConfig(), TS)
    calls = 4 * plant.substeps * n_steps
    f = np.zeros(S.robot.n)
    Q, V = S.res.q, S.res.v
    t = np.empty(min(len(Q), 2000), np.int64)
    with no_gc():
        for i in range(t.size):
            q, v = Q[i], V[i]
            t0 = pn()
            pin.aba(plant.model, plant.data, q, v, f)
            t[i] = pn() - t0
    aba_s = med(us(t)) * 1e-6 * calls
    rows = []
    for label, _ in cats:
        rows.append({"entry": label, "s": totals[label], "share": totals[label] / wall,
                     "us_per_step": totals[label] / n_steps * 1e6})
    loop = totals["closed loop, total (run_closed_loop)"]
    inner = sum(totals[k] for k in ("plant step (Plant.step)", "controller step (MPCController.step)",
                                    "sensors (Sensors.measure)"))
    labels = [r["entry"] for r in rows]
    rows.insert(labels.index("closed loop, total (run_closed_loop)") + 1,
                {"entry": "  loop bookkeeping (arrays, outputs, metrics)", "s": loop - inner,
                 "share": (loop - inner) / wall, "us_per_step": (loop - inner) / n_steps * 1e6})
    rows.insert(labels.index("plant step (Plant.step)") + 1,
                {"entry": "    of which pin.aba (timed apart, x calls)", "s": aba_s, "share": aba_s / wall,
                 "us_per_step": aba_s / n_steps * 1e6})
    return {"tool": tool, "wall_s": wall, "n_steps": n_steps, "aba_calls": calls,
            "aba_us_per_call": med(us(t)), "rows": rows}


def loop_split(S: Setup, reps: int) -> dict:
    """The closed loop of run_closed_loop, with each of its three calls timed (no profiler)."""
    from mbctl.mpc import MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors

    n = S.n_steps
    ctrl = make_ctrl("erd", S.lm, S.traj, n, MPCConfig())
    parts = []
    with no_gc():
        for rep in range(reps):
            sim = Plant(S.robot, PlantConfig(), TS)
            sen = Sensors(SensorConfig(), TS, S.robot.n)
            sim.reset(S.q_init)
            sen.reset(sim.q)
            sim.tau[:] = S.u0
            ctrl.reset(sen.q_meas, sen.v_est, u_prev=S.u0, n_steps=n)
            t = np.empty((n, 3), np.int64)
            measure, step, advance = sen.measure, ctrl.step, sim.step
            for k in range(n):
                a = pn()
                measure(sim.q)
                b = pn()
                u = step(k, sen.q_meas, sen.v_est)
                c = pn()
                advance(u)
                d = pn()
                t[k, 0] = b - a
                t[k, 1] = c - b
                t[k, 2] = d - c
            parts.append(t)
    t = us(np.concatenate(parts))
    names = ("sensors (Sensors.measure)", "controller (ctrl.step)", "plant (Plant.step)")
    total = float(t.mean(axis=0).sum())
    return {
        "steps": n, "reps": reps, "substeps": Plant(S.robot, PlantConfig(), TS).substeps,
        "parts": {nm: {"median_us": med(t[:, i]), "mean_us": float(t[:, i].mean()), "p99_us": p99(t[:, i]),
                       "share_of_sum": float(t[:, i].mean()) / total} for i, nm in enumerate(names)},
        "sum_mean_us": total,
    }


def recording_split(cfg, tmp: Path, reps: int) -> dict:
    """One simulated run, then its .rrd and .npz written alone, against the simulation."""
    try:
        from mbctl.recording import write_recording
        from mbctl.study import save_npz, simulate
    except ImportError as exc:  # pragma: no cover - API moved
        return {"available": False, "note": str(exc)}
    sim, rec, npz = [], [], []
    for i in range(reps):
        t0 = time.perf_counter()
        results, plant_robot = simulate(cfg, ["erd"], horizon_every=cfg.record.horizon_every)
        sim.append(time.perf_counter() - t0)
        res = results["erd"]
        t0 = time.perf_counter()
        write_recording(res, tmp / f"alone_{i}.rrd", cfg, plant_robot)
        rec.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        save_npz(res, tmp / f"alone_{i}.npz")
        npz.append(time.perf_counter() - t0)
    return {"available": True, "reps": reps, "simulate_s": med(sim), "write_recording_s": med(rec),
            "save_npz_s": med(npz), "recording_vs_simulate": med(rec) / med(sim)}


def bench_study(S: Setup, quick: bool, tmp: Path) -> dict:
    from mbctl.study import run_study

    cfg = _study_config(quick)
    reps = 1 if quick else 6
    log("  study: warm-up (imports, first recording)")
    warm = run_study(cfg, ["erd"], tmp / "warm_off", record=False)
    sim_s = warm.results["erd"].t.size * cfg.ts
    run_study(cfg, ["erd"], tmp / "warm_on", record=True)
    off, on, loop_off, loop_on = [], [], [], []
    cpu = {False: [], True: []}  # CPU time of the process, every thread (rerun's writers too)
    for i in range(reps):
        for record, walls, loops in ((False, off, loop_off), (True, on, loop_on)):
            c0, t0 = time.process_time(), time.perf_counter()
            res = run_study(cfg, ["erd"], tmp / f"study_{record}_{i}", record=record)
            walls.append(time.perf_counter() - t0)
            cpu[record].append(time.process_time() - c0)
            loops.append(res.results["erd"].metrics["wall_s"])
        log(f"  study rep {i + 1}/{reps}: off {off[-1]:.2f} s, on {on[-1]:.2f} s")
    rt_off = [sim_s / w for w in off]
    rt_on = [sim_s / w for w in on]
    figs = {
        "study.realtime_record_off": figure(
            med(rt_off), "x real time", "simulated s / wall s, run_study(record=False)",
            p99=float(np.percentile(rt_off, 1))),
        "study.realtime_record_on": figure(
            med(rt_on), "x real time", "simulated s / wall s, run_study(record=True)",
            p99=float(np.percentile(rt_on, 1)), op=">=", bound=20.0),
        "study.throughput_norecord": figure(
            med(rt_off), "x real time", "simulated s per wall s of a whole study, recording off (issue 12)",
            p99=float(np.percentile(rt_off, 1))),
        "study.throughput_record": figure(
            med(rt_on), "x real time", "simulated s per wall s of a whole study, recording on (issue 12)",
            p99=float(np.percentile(rt_on, 1))),
        "study.recording_overhead": figure(
            med(on) / med(off) - 1.0, "fraction", "wall(record on) / wall(record off) - 1",
            op="<=", bound=0.25),
        "study.recording_overhead_cpu": figure(
            med(cpu[True]) / med(cpu[False]) - 1.0, "fraction",
            "CPU time (every thread of the process) of run_study, record on / record off - 1: the "
            "recording's own work, which a load on the machine does not change (its wall does: rerun's "
            "writer threads wait for a core)"),
        "study.realtime_record_on_cpu": figure(
            sim_s / med(cpu[True]), "x real time", "simulated s / CPU s of run_study(record=True)"),
        "study.closed_loop_realtime": figure(
            sim_s / med(loop_off + loop_on), "x real time",
            "simulated s / wall s of make_controller + run_closed_loop alone"),
    }
    log("  study: recording and .npz written alone, side by side")
    rec_split = recording_split(cfg, tmp, 1 if quick else 4)
    log("  study: the loop's three calls, timed directly")
    split = loop_split(S, 1 if quick else 3)
    log("  study: profiling one recorded run (pyinstrument)")
    prof = profile_study(cfg, tmp / "study_profiled", S)
    details = {
        "sim_s": sim_s, "reps": reps, "wall_off_s": off, "wall_on_s": on, "cpu_off_s": cpu[False],
        "cpu_on_s": cpu[True], "load1": os.getloadavg()[0],
        "closed_loop_s": loop_off + loop_on, "profile": prof, "loop_split": split, "recording_split": rec_split,
        "note": "p99 of a real-time factor is its 1st percentile (the slow tail)",
    }
    return {"figures": figs, "details": details}
