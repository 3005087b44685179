"""Section 7, the nonlinear MPC (issue 21): the cost of one ``nmpc`` step (one real-time
iteration on studies/paper_nmpc.toml: 20 intervals of 10 ms, 8 moves, the Kalman filter)
against the linear erd step of the same study (paper_best's tuning), alternated on the
measurements of one recorded nmpc run; and against a bare Crocoddyl Box-FDDP solve of
the same problem, in Crocoddyl's own environment (below).

Each step is timed twice: wall time (``perf_counter_ns``, what the study's solve_us
records) and the thread's CPU time (``thread_time_ns``): on a shared two-core machine the
wall time's tail is the scheduler's (another process holding the core), the CPU time's
the step's own.

The feedback phase (``nmpc.feedback_us``): the same replay with ``nmpc.split = true``,
timing only what lies between the measurement and u(k) (:mod:`mbctl.nmpc_horizon`).

Crocoddyl: no Crocoddyl wheel on the package index works beside the installed Pinocchio
(crocoddyl 3.2.1, the newest, was built against pin 4.0.0 and dies with a segmentation
fault in ``calcDiff`` beside pin 4.1.0). So the bare Crocoddyl solve
(benchmarks/crocoddyl_step.py) runs in a subprocess with its own environment: the
installed one when the probe passes there, otherwise a virtual environment with the
pinned wheels CROCODDYL_ENV_PINS, created on demand by this section at
``$MBCTL_CROCODDYL_ENV`` (default ``~/.cache/mbctl/crocoddyl-env``; ~40 s and ~150 MB
from the package index, once). The Crocoddyl run is timed before and after the nmpc
replay and the ratio taken against the mean of its two CPU medians; the load average is
printed beside each. Without a reachable package index the comparison is skipped with a
note.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from harness import figure, log, med, no_gc, p99

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "studies" / "paper_nmpc.toml"
CROC_PROBE = """
import numpy as np, pinocchio as pin, crocoddyl
model = pin.buildModelFromUrdf({urdf!r})
state = crocoddyl.StateMultibody(model)
act = crocoddyl.ActuationModelFull(state)
costs = crocoddyl.CostModelSum(state, act.nu)
costs.addCost("u", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelControl(state, act.nu)), 1.0)
dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, act, costs)
iam = crocoddyl.IntegratedActionModelEuler(dam, 0.01)
d = iam.createData()
iam.calcDiff(d, np.zeros(state.nx), np.zeros(act.nu))
print("ok", crocoddyl.__version__ if hasattr(crocoddyl, "__version__") else "")
"""


CROCODDYL_ENV_PINS = ("pin==4.0.0", "libpinocchio==4.0.0", "crocoddyl==3.2.1", "libcrocoddyl==3.2.1")


def _probe(python: str) -> tuple[bool, str]:
    """(works, note) of Crocoddyl under ``python``: one calcDiff, in a subprocess."""
    code = CROC_PROBE.format(urdf=str(ROOT / "robots" / "twolink.urdf"))
    try:
        proc = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"{python}: {exc}"
    if proc.returncode != 0:
        if proc.returncode == -11:
            return False, "a segmentation fault in calcDiff (the wheel was built against another Pinocchio)"
        last = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        return False, last
    return True, proc.stdout.strip()


def crocoddyl_env() -> Path:
    import os

    return Path(os.environ.get("MBCTL_CROCODDYL_ENV", Path.home() / ".cache" / "mbctl" / "crocoddyl-env"))


def crocoddyl_python() -> tuple[str | None, str]:
    """(python, note): an interpreter whose Crocoddyl solves: this one, or the pinned
    environment (created here if absent), or None with the reason."""
    import importlib.util

    import pinocchio

    if importlib.util.find_spec("crocoddyl") is not None:
        works, note = _probe(sys.executable)
        if works:
            return sys.executable, f"crocoddyl beside pin {pinocchio.__version__} in this environment ({note})"
        here = f"the installed crocoddyl fails beside pin {pinocchio.__version__}: {note}; "
    else:
        here = "crocoddyl is not installed here; "
    env = crocoddyl_env()
    python = env / "bin" / "python"
    if not python.exists():
        log(f"  nmpc: creating the Crocoddyl environment {env} ({', '.join(CROCODDYL_ENV_PINS)})")
        try:
            subprocess.run([sys.executable, "-m", "venv", str(env)], check=True, capture_output=True, timeout=300)
            subprocess.run([str(python), "-m", "pip", "install", "-q", *CROCODDYL_ENV_PINS, "numpy"], check=True,
                           capture_output=True, text=True, timeout=1200)
        except (OSError, subprocess.SubprocessError) as exc:
            why = getattr(exc, "stderr", "") or str(exc)
            return None, here + f"creating {env} failed: {why.strip().splitlines()[-1] if why.strip() else exc}"
    works, note = _probe(str(python))
    if not works:
        return None, here + f"the pinned environment {env} fails too: {note}"
    return str(python), here + f"measured in {env} ({', '.join(CROCODDYL_ENV_PINS)}; {note})"


def _crocoddyl_run(python: str) -> tuple[float | None, str]:
    """(CPU median [us], its line) of one run of benchmarks/crocoddyl_step.py."""
    import os

    proc = subprocess.run([python, str(ROOT / "benchmarks" / "crocoddyl_step.py")], capture_output=True,
                          text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("CPU_MEDIAN_US")), "")
    full = next((ln for ln in proc.stdout.splitlines() if ln.startswith("crocoddyl")), "")
    return (float(line.split()[1]) if line else None), full


def _load() -> str:
    import os

    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _recorded(config, n):
    from mbctl.study import simulate

    res, _ = simulate(config, ["nmpc"])
    r = res["nmpc"]
    return r.q_meas[:n], r.v_est[:n], r.metrics


def bench_nmpc(S, quick: bool) -> dict:
    import dataclasses

    from mbctl.build import controller_context, prepare
    from mbctl.controllers import make_controller
    from mbctl.study import load_study

    config = load_study(STUDY)
    if quick:
        config = dataclasses.replace(config, duration=0.2)
    load0 = _load()
    croc_before = None
    if not quick:
        python, _ = crocoddyl_python()
        if python is not None:
            croc_before, _ = _crocoddyl_run(python)
    log("  nmpc: one recorded closed-loop run")
    Qm, Ve, metrics = _recorded(config, 10**9)
    n = Qm.shape[0]
    prepared = prepare(config)
    ctx = controller_context(config, prepared)
    nmpc = make_controller("nmpc", ctx)
    erd = make_controller("erd", ctx)
    u0 = prepared.lm.u0
    for c in (nmpc, erd):
        c.reset(Qm[0], Ve[0], u_prev=u0, n_steps=n)
    wall = {"nmpc": np.empty(n, np.int64), "erd": np.empty(n, np.int64)}
    cpu = {"nmpc": np.empty(n, np.int64), "erd": np.empty(n, np.int64)}
    perf, thread = time.perf_counter_ns, time.thread_time_ns
    with no_gc():
        for k in range(n):  # alternated: nmpc, erd, nmpc, erd, ...
            for name, c in (("nmpc", nmpc), ("erd", erd)):
                t0, c0 = perf(), thread()
                c.step(k, Qm[k], Ve[k])
                c1, t1 = thread(), perf()
                wall[name][k], cpu[name][k] = t1 - t0, c1 - c0
    us = {key: {name: v * 1e-3 for name, v in d.items()} for key, d in (("wall", wall), ("cpu", cpu))}
    figures = {
        "nmpc.step_us": figure(med(us["wall"]["nmpc"]), "us", "one nmpc step (wall), median; p99 beside it",
                              p99=p99(us["wall"]["nmpc"]), op="<=", bound=300.0),
        "nmpc.step_cpu_us": figure(med(us["cpu"]["nmpc"]), "us",
                                  "one nmpc step (the thread's CPU time), median; p99 beside it",
                                  p99=p99(us["cpu"]["nmpc"]), op="<=", bound=300.0),
        "nmpc.step_vs_erd": figure(med(us["cpu"]["nmpc"]) / med(us["cpu"]["erd"]), "x",
                                  "nmpc step / linear erd step (paper_best tuning), CPU time medians"),
    }
    details = {"steps": int(n), "load_start": load0, "load_after_replay": _load(),
               "run_metrics": {k: metrics[k] for k in ("e_max_mm", "e_rms_mm", "solve_us_median", "solve_us_p99")},
               "nmpc_cpu_p99_us": p99(us["cpu"]["nmpc"]), "nmpc_wall_p99_us": p99(us["wall"]["nmpc"]),
               "erd_cpu_median_us": med(us["cpu"]["erd"])}
    # the feedback phase alone: a fresh controller with nmpc.split = true on the same measurements
    split_cfg = load_study(STUDY, {"nmpc.split": True})
    if quick:
        split_cfg = dataclasses.replace(split_cfg, duration=0.2)
    split = make_controller("nmpc", controller_context(split_cfg, prepare(split_cfg)))
    split.reset(Qm[0], Ve[0], u_prev=u0, n_steps=n)
    with no_gc():
        for k in range(n):
            split.step(k, Qm[k], Ve[k])
    fb = split.feedback_us
    figures["nmpc.feedback_us"] = figure(med(fb), "us", "the split RTI's feedback phase (measurement to u(k), wall), "
                                         "median; p99 beside it", p99=p99(fb), op="<=", bound=300.0)
    details.update({"nmpc_split_step_wall_median_us": med(split.log.solve_us),
                    "nmpc_split_step_wall_p99_us": p99(split.log.solve_us), "nmpc_feedback_p99_us": p99(fb),
                    "load_after_nmpc": _load()})
    python, note = crocoddyl_python() if not quick else (None, "skipped (--quick)")
    details["crocoddyl"] = note
    if python is not None:  # a bare Box-FDDP iteration of the same size, before and after the nmpc replay
        croc_after, line = _crocoddyl_run(python)
        runs = [c for c in (croc_before, croc_after) if c is not None]
        if runs:
            croc = float(np.mean(runs))
            figures["nmpc.step_vs_crocoddyl"] = figure(
                med(us["cpu"]["nmpc"]) / croc, "x",
                "one nmpc step / one bare Box-FDDP iteration of the same size (CPU medians; Crocoddyl in its own "
                "environment, see crocoddyl_step.py)")
            details.update({"crocoddyl_cpu_median_us": croc, "crocoddyl_runs_cpu_median_us": runs,
                            "crocoddyl_line": line, "load_after_crocoddyl": _load()})
    log(f"  nmpc: {note}")
    return {"figures": figures, "details": details}
