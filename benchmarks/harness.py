"""The benchmark harness: timing helpers, the figure record, the shared set-up (the
paper's arm, its linear model and one recorded erd closed loop), machine facts.

Every figure is a ratio of two things timed in the same run, in alternation, each call
timed alone with ``time.perf_counter_ns`` and the garbage collector off.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TWOLINK = ROOT / "robots" / "twolink.urdf"
TS = 0.001  # the paper's control period [s]

if str(HERE) not in sys.path:  # helpers beside this file (benchmarks/chains.py)
    sys.path.insert(0, str(HERE))

pn = time.perf_counter_ns
T_START = time.perf_counter()



def log(msg: str) -> None:
    sys.stderr.write(f"[bench {time.perf_counter() - T_START:6.1f}s] {msg}\n")
    sys.stderr.flush()


@contextlib.contextmanager
def no_gc():
    gc.collect()
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def us(ns) -> np.ndarray:
    return np.asarray(ns, float) * 1e-3


def med(a) -> float:
    return float(np.median(np.asarray(a, float)))


def p99(a) -> float:
    return float(np.percentile(np.asarray(a, float), 99))


def dist(ns) -> dict:
    """Median and p99 [us] of per-call times given in ns."""
    a = us(ns)
    return {"median_us": med(a), "p99_us": p99(a), "n": int(a.size)}


def spread(values) -> float:
    """The interquartile range / median of per-repetition ratios: how far apart the
    repetitions are (one outlier repetition does not count)."""
    a = np.asarray(values, float)
    if not a.size:
        return math.nan
    q1, q3 = np.percentile(a, [25, 75])
    return float((q3 - q1) / np.median(a))


def repeat_until_steady(one_rep, ratio, *, min_reps: int = 5, max_reps: int = 15, tol: float = 0.10,
                        quick: bool = False) -> dict:
    """Run ``one_rep()`` (one interleaved pass of a figure's A and B) until the spread of the
    per-repetition ratios ``ratio()`` (the figure recomputed on the last repetition alone)
    is at most ``tol``, or ``max_reps``; records the load average at each repetition.
    Returns {"reps", "ratios", "spread", "steady", "load1": [min, max]}."""
    reps, ratios, loads = (1, 1) if quick else (min_reps, max_reps), [], []
    lo, hi = reps
    while True:
        one_rep()
        ratios.append(float(ratio()))
        loads.append(os.getloadavg()[0])
        if len(ratios) >= hi or (len(ratios) >= lo and spread(ratios) <= tol):
            break
    return {"reps": len(ratios), "ratios": ratios, "spread": spread(ratios), "steady": spread(ratios) <= tol,
            "load1": [min(loads), max(loads)]}


def time_loop(n: int, call, record=None) -> np.ndarray:
    """Times [ns] of ``call(k)`` for k = 0 .. n-1, each timed alone; ``record(k)`` (not
    timed) after each."""
    t = np.empty(n, np.int64)
    for k in range(n):
        t0 = pn()
        call(k)
        t[k] = pn() - t0
        if record is not None:
            record(k)
    return t


def plant_times(plant, u_seq, compiled: bool, record=None) -> np.ndarray:
    """Per period [ns]: ``plant.step(u)`` or, ``compiled``, the compiled loop's plant
    advance (:func:`mbctl.compiled.plant_advance`) on the commands ``u_seq``."""
    n_k, n_in = len(u_seq), plant.robot.n_in
    if not compiled:
        step = plant.step
        return time_loop(n_k, lambda k: step(u_seq[k]), record)
    from mbctl.compiled import plant_advance

    U, T = np.empty((n_k, n_in)), np.empty((n_k, n_in))
    advance = plant_advance(plant)
    return time_loop(n_k, lambda k: advance(u_seq[k], U, T, k), record)


def fit_exponent(sizes, costs) -> float:
    """a in cost ~ size^a, least squares in log-log."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.asarray(costs, float))
    return float(np.polyfit(x, y, 1)[0])


def figure(value, unit, what, *, p99=None, op=None, bound=None, steady=None) -> dict:
    """A figure; ``steady``: the record of :func:`repeat_until_steady` behind it (its
    repetitions, their spread and the load average while it was measured)."""
    met = None
    if op is not None and value is not None and math.isfinite(value):
        met = {"<=": value <= bound, "<": value < bound, ">=": value >= bound}[op]
        met = bool(met)
    return {
        "value": float(value),
        "p99": None if p99 is None else float(p99),
        "unit": unit,
        "target": f"{op} {bound:g}" if op else None,
        "met": met,
        "what": what,
        **({} if steady is None else {"reps": steady["reps"], "spread": steady["spread"],
                                      "steady": steady["steady"], "load1": steady["load1"]}),
    }


def make_ctrl(name, lm, traj, n_steps, mpc, **kw):
    from mbctl.controllers import ControllerContext, make_controller

    return make_controller(name, ControllerContext(lm, traj, n_steps, mpc=mpc, **kw))


def replay_step(ctrl, Qm, Ve, u0, n, compiled: bool = False) -> np.ndarray:
    """Reset, then time each ``ctrl.step(k, q_meas, v_est)`` on recorded measurements [ns];
    ``compiled``: the step of the compiled loop (``mbctl.compiled.controller_step(ctrl)``, numba kernels)."""
    ctrl.reset(Qm[0], Ve[0], u_prev=u0, n_steps=n)
    t = np.empty(n, np.int64)
    from mbctl.compiled import controller_step

    step = controller_step(ctrl) if compiled else ctrl.step
    for k in range(n):
        q = Qm[k]
        v = Ve[k]
        t0 = pn()
        step(k, q, v)
        t[k] = pn() - t0
    return t


class Setup:
    """The paper's arm, its linear model, the quintic and one recorded erd closed loop."""

    def __init__(self, quick: bool):
        from mbctl.linear import linearize
        from mbctl.mpc import MPCConfig
        from mbctl.robot import Robot
        from mbctl.simulate import run_closed_loop
        from mbctl.trajectories import Quintic

        self.robot = Robot.load(TWOLINK)
        self.lm = linearize(self.robot, None, TS)
        self.traj = Quintic()  # the paper's pick-and-place: 2 s move + 0.5 s rest
        full = int(round(self.traj.duration / TS))
        self.n_steps = 300 if quick else full
        self.r = self.traj.sample(np.arange(self.n_steps) * TS)[0]
        self.q_init = self.robot.pose_for_output(self.r[0], self.lm.q0)
        self.u0, _ = self.robot.static_residual(self.q_init)
        ctrl = make_ctrl("erd", self.lm, self.traj, self.n_steps, MPCConfig())
        t0 = time.perf_counter()
        self.res = run_closed_loop(ctrl, self.robot, self.r, TS, self.n_steps, self.q_init)
        self.closed_loop_s = time.perf_counter() - t0
        # rows as separate arrays: replay loops index a list, not a 2-D array
        self.Qm = [np.array(row) for row in self.res.q_meas]
        self.Ve = [np.array(row) for row in self.res.v_est]


def versions() -> dict:
    out = {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count()}
    for mod in ("numpy", "pinocchio", "proxsuite", "cvxpy", "osqp", "rerun", "pyinstrument"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception:  # pragma: no cover
            out[mod] = "missing"
    return out


def git_state() -> str:
    """The commit measured, and whether mbctl/ has uncommitted edits."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "mbctl"], cwd=ROOT, capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "?"
    return f"{head or '?'}{' + uncommitted edits in mbctl/' if dirty else ''}"


def _load() -> str:
    with contextlib.suppress(OSError):
        return "/".join(f"{x:.2f}" for x in os.getloadavg())
    return "?"
