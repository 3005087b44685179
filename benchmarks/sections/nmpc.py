"""Section 7, the nonlinear MPC (issue 21): the cost of one ``nmpc`` step (one real-time
iteration on studies/paper_nmpc.toml: 20 intervals of 10 ms, 8 moves, the Kalman filter)
against the linear erd step of the same study (paper_best's tuning), alternated on the
measurements of one recorded nmpc run; and against a bare Crocoddyl Box-FDDP solve of
the same problem when Crocoddyl works beside the installed Pinocchio.

Each step is timed twice: wall time (``perf_counter_ns``, what the study's solve_us
records) and the thread's CPU time (``thread_time_ns``): on a shared two-core machine the
wall time's tail is the scheduler's (another process holding the core), the CPU time's
the step's own.

Crocoddyl: the probe runs in a subprocess, since a Crocoddyl wheel built against another
Pinocchio crashes the interpreter (crocoddyl 3.2.1, the newest on the package index, was
built against pin 4.0.0 and dies with a segmentation fault in ``calcDiff`` beside pin
4.1.0; with pin 4.0.0 it solves). Without a working Crocoddyl the comparison is skipped
with that note.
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


def crocoddyl_status() -> tuple[bool, str]:
    """(works, note): Crocoddyl imported and one calcDiff run in a subprocess."""
    import importlib.util

    if importlib.util.find_spec("crocoddyl") is None:
        return False, "crocoddyl is not installed (pip install 'mbctl[nmpc]')"
    import pinocchio

    code = CROC_PROBE.format(urdf=str(ROOT / "robots" / "twolink.urdf"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        why = "a segmentation fault" if proc.returncode == -11 else f"exit status {proc.returncode}"
        return False, (f"crocoddyl is installed but its calcDiff ends in {why} beside pin "
                       f"{pinocchio.__version__} (the wheel was built against another Pinocchio)")
    return True, proc.stdout.strip()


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
    works, note = crocoddyl_status()
    details = {"steps": int(n), "crocoddyl": note, "crocoddyl_works": works,
               "run_metrics": {k: metrics[k] for k in ("e_max_mm", "e_rms_mm", "solve_us_median", "solve_us_p99")},
               "nmpc_cpu_p99_us": p99(us["cpu"]["nmpc"]), "nmpc_wall_p99_us": p99(us["wall"]["nmpc"]),
               "erd_cpu_median_us": med(us["cpu"]["erd"])}
    if works:  # a bare Box-FDDP iteration of the same size, in a subprocess (one OpenMP thread)
        import os

        proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "crocoddyl_step.py")], capture_output=True,
                              text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("CPU_MEDIAN_US")), "")
        if line:
            croc = float(line.split()[1])
            figures["nmpc.step_vs_crocoddyl"] = figure(
                med(us["cpu"]["nmpc"]) / croc, "x",
                "one nmpc step / one bare Box-FDDP iteration of the same size (CPU medians; see crocoddyl_step.py)")
            details["crocoddyl_cpu_median_us"] = croc
    log(f"  nmpc: {note}")
    return {"figures": figures, "details": details}
