#!/usr/bin/env python
"""mbctl benchmark suite (issue 5): one command, every figure a ratio measured side by side.

    python benchmarks/run.py            full run (about a minute), a readable table on stdout
    python benchmarks/run.py --json     the same figures, machine-readable, on stdout
    python benchmarks/run.py --quick    tiny sizes (about 15 s): proves the suite still runs;
                                        its numbers mean nothing and nothing asserts on them
    python benchmarks/run.py --profile  adds a statement-by-statement cost breakdown of the
                                        controller step, the plant step and the sensors

Absolute times on a shared machine with two cores are noise, so every figure is a ratio
of two things timed in the same run, in alternation (A, B, A, B, ...), on the same inputs.
Each call is timed alone with ``time.perf_counter_ns``, the garbage collector off; figures
give the median and the 99th percentile over all repetitions. Absolute times are printed
in [brackets] to give a sense of scale, not to compare across machines. Progress goes to
stderr.

Sections:

1. Control step, paper tuning (twolink, erd, Np = 110, Nc = 1, input box only): the
   whole ``ctrl.step(k, q_meas, v_est)`` against the algorithmic limit, the closed-form
   clip of the scalar QP in numpy on the same x and z; and fast_path=False (ProxSuite at
   every step). Measurements recorded from one closed-loop run are replayed.
2. Output-band QP (bench2, Nc = 10, 2 Np band rows): mbctl's step against the same QP
   through cvxpy + OSQP and against a bare ProxSuite call on the same matrices; warm
   start against no initial guess; agreement of du. The bench2 loop itself may diverge
   with its default band, so the states come from the stable erd run above.
3. Study throughput (twolink, quintic 2.5 s, erd, nonlinear plant): simulated seconds per
   wall second with recording off and on, and where the time goes (pyinstrument).
4. Scaling: step cost against Np, and against the chain length (generated planar chains
   of 2..7 links) for the controller and the plant step; sweep wall time against workers.
5. Start-up: ``mbctl study ... --no-record`` as a process against ``import mbctl`` and
   against importing the heavy stack.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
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


# ------------------------------------------------------------------------------ helpers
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


def fit_exponent(sizes, costs) -> float:
    """a in cost ~ size^a, least squares in log-log."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.asarray(costs, float))
    return float(np.polyfit(x, y, 1)[0])


def figure(value, unit, what, *, p99=None, op=None, bound=None) -> dict:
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
    }


def make_ctrl(name, lm, traj, n_steps, mpc, **kw):
    from mbctl.controllers import ControllerContext, make_controller

    return make_controller(name, ControllerContext(lm, traj, n_steps, mpc=mpc, **kw))


def replay_step(ctrl, Qm, Ve, u0, n) -> np.ndarray:
    """Reset, then time each ``ctrl.step(k, q_meas, v_est)`` on recorded measurements [ns]."""
    ctrl.reset(Qm[0], Ve[0], u_prev=u0, n_steps=n)
    t = np.empty(n, np.int64)
    step = ctrl.step
    for k in range(n):
        q = Qm[k]
        v = Ve[k]
        t0 = pn()
        step(k, q, v)
        t[k] = pn() - t0
    return t


# ------------------------------------------------------------------------------ set-up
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


# ------------------------------------------------------------------------------ 1. step
def bench_step(S: Setup, quick: bool) -> dict:
    from mbctl.mpc import FAST_PATH, MPCConfig

    reps = 2 if quick else 12
    n = S.n_steps
    fast = make_ctrl("erd", S.lm, S.traj, n, MPCConfig())
    slow = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(fast_path=False))

    # One untimed pass records what the limit needs: x(k), z(k) and the box of du(k).
    fast.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    X, Z, LO, HI, DU = [], [], [], [], []
    for k in range(n):
        LO.append(fast.u_min - fast.u_prev)
        HI.append(fast.u_max - fast.u_prev)
        fast.step(k, S.Qm[k], S.Ve[k])
        X.append(np.array(fast.x))
        Z.append(np.array(fast.reference.state(k)))
        DU.append(np.array(fast.dU[: fast.n_in]))
    fast_frac = float(np.mean(fast.log.status == FAST_PATH))
    K_z, K_x = fast.K_z, fast.K_x
    du_lim = np.array([np.clip(K_z @ Z[k] - K_x @ X[k], LO[k], HI[k]) for k in range(n)])
    agree = float(np.max(np.abs(du_lim - np.array(DU))))
    slow.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    du_slow = []
    for k in range(n):
        slow.step(k, S.Qm[k], S.Ve[k])
        du_slow.append(np.array(slow.dU[: slow.n_in]))
    agree_slow = float(np.max(np.abs(np.array(du_slow) - np.array(DU))))

    def limit_pass():
        t = np.empty(n, np.int64)
        for k in range(n):
            x = X[k]
            z = Z[k]
            lo = LO[k]
            hi = HI[k]
            t0 = pn()
            du = np.clip(K_z @ z - K_x @ x, lo, hi)  # the minimal numpy: 2 matvecs, -, clip
            t[k] = pn() - t0
        return t

    def empty_pass():
        t = np.empty(n, np.int64)
        for k in range(n):
            t0 = pn()
            t[k] = pn() - t0
        return t

    tf, tl, ts_, te = [], [], [], []
    with no_gc():
        for rep in range(reps):
            tf.append(replay_step(fast, S.Qm, S.Ve, S.u0, n))
            tl.append(limit_pass())
            ts_.append(replay_step(slow, S.Qm, S.Ve, S.u0, n))
            te.append(empty_pass())
    tf, tl, ts_, te = (np.concatenate(a) for a in (tf, tl, ts_, te))
    f, l, s = us(tf), us(tl), us(ts_)
    figs = {
        "step.erd_vs_limit": figure(
            med(f) / med(l), "x", "ctrl.step (measurement in, torque out) / numpy clip of the scalar QP",
            p99=p99(f) / p99(l), op="<=", bound=2.0),
        "step.erd_noFastPath_vs_fastPath": figure(
            med(s) / med(f), "x", "ctrl.step with fast_path=False (ProxSuite every step) / with the fast path",
            p99=p99(s) / p99(f)),
        "step.erd_noFastPath_vs_limit": figure(
            med(s) / med(l), "x", "ctrl.step with fast_path=False / numpy limit", p99=p99(s) / p99(l)),
    }
    details = {
        "steps": n, "reps": reps, "fast_path_fraction": fast_frac,
        "ctrl_step": dist(tf), "limit": dist(tl), "ctrl_step_no_fast_path": dist(ts_),
        "timer_overhead": dist(te),
        "proxsuite_fixed_overhead_us": med(s) - med(f),
        "du_limit_vs_ctrl_max_abs_Nm": agree, "du_no_fast_path_vs_fast_max_abs_Nm": agree_slow,
    }
    return {"figures": figs, "details": details}


# ------------------------------------------------------------------------------ 2. bench2
def _bare_qp(ctrl, H, C, init, initial_guess, *, like_mbctl_reset=False):
    """A ProxSuite dense QP with mbctl's matrices, settings and initial vectors ``init``
    (g, l, u as the controller built them).

    It is solved once on the initial vectors before the first update: in ProxSuite 0.8,
    update(..., update_preconditioner=False) right after init, before any solve,
    segfaults. ``like_mbctl_reset`` makes that first solve ``solve(zeros, None, None)``
    as MPCController.reset does, which switches ProxSuite's initial_guess to WARM_START
    for every later solve (so mbctl does not warm-start from the previous result).
    """
    import proxsuite

    nz = H.shape[0]
    qp = proxsuite.proxqp.dense.QP(nz, 0, C.shape[0])
    src = ctrl.qp.solver.settings  # ProxSuite's settings object
    for key in dir(src):  # every setting as mbctl has it (tolerances, limits, tests)
        if key.startswith("_") or key == "initial_guess":
            continue
        with contextlib.suppress(Exception):
            value = getattr(src, key)
            if not callable(value):
                setattr(qp.settings, key, value)
    qp.settings.initial_guess = initial_guess
    g0, l0, u0 = (np.array(a) for a in init)
    qp.init(H, g0, None, None, C, l0, u0)
    if like_mbctl_reset:
        qp.solve(np.zeros(nz), None, None)
    else:
        qp.solve()
    return qp


def _bare_pass(qp, G, L, U, nU, W):
    t = np.empty(W, np.int64)
    it = np.empty(W, np.int64)
    ok = np.empty(W, bool)
    x = np.empty((W, nU))
    solved = type(qp.results.info.status).PROXQP_SOLVED
    for k in range(W):
        g = G[k]
        lo = L[k]
        hi = U[k]
        t0 = pn()
        qp.update(g=g, l=lo, u=hi, update_preconditioner=False)
        qp.solve()
        du = qp.results.x[:nU]
        t[k] = pn() - t0
        x[k] = du
        it[k] = qp.results.info.iter
        ok[k] = qp.results.info.status == solved
    return t, it, ok, x


class _StubSolver:
    """Stands in for the QP's solver (mbctl.qp): reset() and solve() do nothing, and the
    last solution stays."""

    def __init__(self, solver):
        self.x = np.array(solver.x)
        self.iterations = solver.iterations
        self.settings = solver.settings

    def reset(self):
        pass

    def solve(self, g, l, u):
        return True


def _paired_pass(ctrl, H, C, init, S, W):
    """(mbctl step times, bare call times) [ns], interleaved per step on mbctl's vectors."""
    import proxsuite

    qp = _bare_qp(ctrl, H, C, init, ctrl.qp.solver.settings.initial_guess)
    ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=W)
    pn = time.perf_counter_ns
    tm, tb = [], []
    for k in range(W):
        t0 = pn()
        ctrl.step(k, S.Qm[k], S.Ve[k])
        t1 = pn()
        g, l, u = ctrl.qp.g.copy(), ctrl.qp.l.copy(), ctrl.qp.u.copy()
        t2 = pn()
        qp.update(g=g, l=l, u=u, update_preconditioner=False)
        qp.solve()
        _ = qp.results.x
        t3 = pn()
        tm.append(t1 - t0)
        tb.append(t3 - t2)
    del proxsuite
    return np.array(tm, float), np.array(tb, float)


def _box_iterations(S: Setup, warm: bool, quick: bool) -> float:
    """Mean ProxSuite iterations of erd with a saturating box, Nc = 3, closed loop."""
    from mbctl.mpc import QP_SOLVED, MPCConfig
    from mbctl.simulate import run_closed_loop

    n = min(S.n_steps, 300 if quick else 1500)
    ctrl = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(Nc=3, u_max=0.03, warm_start=warm))
    res = run_closed_loop(ctrl, S.robot, S.r, TS, n, S.q_init)
    solved = res.log.status == QP_SOLVED
    return float(np.mean(res.log.iterations[solved])) if solved.any() else math.nan


def bench_band(S: Setup, quick: bool) -> dict:
    import proxsuite

    from mbctl.mpc import QP_SOLVED, BandConfig, MPCConfig

    W_max = 8 if quick else 150  # steps of the replayed window, from k = 0
    budget = 1.0 if quick else 4.0  # [s] per pass: the window is cut where mbctl reaches it
    W_cvx = 8 if quick else W_max  # cvxpy replays the whole window (time allowing)
    cvx_budget = 2.0 if quick else 12.0
    reps = 1 if quick else 3
    n = S.n_steps
    # band rows on every horizon step (2 Np rows), whatever BandConfig's defaults are
    import dataclasses

    band_fields = {f.name for f in dataclasses.fields(BandConfig)}
    every = {k: v for k, v in (("first_step", 1), ("last_step", 0), ("stride", 1)) if k in band_fields}
    band_cfg = dataclasses.replace(BandConfig(), **every)
    ctrl = make_ctrl("bench2", S.lm, S.traj, n, MPCConfig(Nc=10), bench2=band_cfg)
    # The QP as the controller built it: z = [dU; slack(s)], rows [box; band lo; band hi; s >= 0]
    init = (np.array(ctrl.qp.g), np.array(ctrl.qp.l), np.array(ctrl.qp.u))
    C, H = np.array(ctrl.qp.C), np.array(ctrl.qp.H)  # the QP's public, read-only view
    nU, nz = ctrl.nU, C.shape[1]
    n_slack = nz - nU
    m = (C.shape[0] - nU - n_slack) // 2  # band rows per side

    # Recording pass: mbctl's QP vectors at each step (and its own result).
    ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    G, L, U, DU = [], [], [], []
    t_rec = []
    t_begin = time.perf_counter()
    for k in range(min(W_max, n)):
        t0 = pn()
        ctrl.step(k, S.Qm[k], S.Ve[k])
        t_rec.append(pn() - t0)
        G.append(np.array(ctrl.qp.g))
        L.append(np.array(ctrl.qp.l))
        U.append(np.array(ctrl.qp.u))
        DU.append(np.array(ctrl.dU))
        if time.perf_counter() - t_begin > budget:
            break
    W = len(G)
    status = np.array(ctrl.log.status[:W])
    iters_mbctl = np.array(ctrl.log.iterations[:W])
    log(f"  bench2 window: {W} steps (mbctl {sum(t_rec) / 1e9:.2f} s)")

    warm = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
    cold = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
    effective = str(ctrl.qp.solver.settings.initial_guess).split(".")[-1]  # after reset + steps
    tm, tb = [], []
    with no_gc():
        for rep in range(reps):
            tm.append(replay_step(ctrl, S.Qm, S.Ve, S.u0, W))
            qp = _bare_qp(ctrl, H, C, init, warm)
            t, it_w, ok_w, x_w = _bare_pass(qp, G, L, U, nU, W)
            tb.append(t)
        # the same bare call, started the way MPCController.reset starts its QP
        qp = _bare_qp(ctrl, H, C, init, warm, like_mbctl_reset=True)
        t_as, it_as, ok_as, x_as = _bare_pass(qp, G, L, U, nU, W)
        qp = _bare_qp(ctrl, H, C, init, cold)
        tc, it_c, ok_c, x_c = _bare_pass(qp, G, L, U, nU, W)
        # what-if: band rows scaled to unit norm (same feasible set, same solution)
        d = np.ones(C.shape[0])
        rows = slice(nU, nU + 2 * m)
        d[rows] = 1.0 / np.maximum(np.linalg.norm(C[rows, :nU], axis=1), 1e-300)
        qp = _bare_qp(ctrl, H, C * d[:, None], (init[0], init[1] * d, init[2] * d), warm)
        t_sc, it_sc, ok_sc, x_sc = _bare_pass(qp, G, [l * d for l in L], [u * d for u in U], nU, W)
        # mbctl's step with the solver stubbed out (update/solve do nothing, the last
        # results stay): what mbctl itself costs around ProxSuite
        real_solver = ctrl.qp.solver
        ctrl.qp.solver = _StubSolver(real_solver)
        try:
            t_stub = replay_step(ctrl, S.Qm, S.Ve, S.u0, W)
        finally:
            ctrl.qp.solver = real_solver
        # Paired and interleaved: at every step mbctl's step, then the bare call (same
        # initial-guess mode as mbctl) on exactly the vectors mbctl just built. Machine
        # noise hits both sides of each pair alike.
        tp_m, tp_b = _paired_pass(ctrl, H, C, init, S, W)
        # Warm start on the input-box QP (erd, Nc = 3, a box the move needs to exceed):
        # mean iterations with and without the previous result as the start.
        it_box = {ws: _box_iterations(S, ws, quick) for ws in (True, False)}
    tm, tb = np.concatenate(tm), np.concatenate(tb)
    tm_last = tm[-W:]
    # mbctl's own cost around the solver: step minus the same bare call, paired per step
    # on the steps where both took the same number of iterations
    same = iters_mbctl == it_as
    overhead_us = med(us(tm_last[same] - t_as[same])) if same.any() else math.nan
    du_m = np.array(DU)[:, :nU]
    both = (status == QP_SOLVED) & ok_w
    diff_bare = float(np.max(np.abs(du_m[both] - x_w[both]))) if both.any() else math.nan
    both_sc = (status == QP_SOLVED) & ok_sc
    diff_sc = float(np.max(np.abs(du_m[both_sc] - x_sc[both_sc]))) if both_sc.any() else math.nan

    # cvxpy + OSQP: what many users would write (Parameters, built once, warm start).
    log("  bench2: cvxpy + OSQP")
    import cvxpy as cp

    t0 = time.perf_counter()
    Lm, C_lo, C_hi = C[:nU, :nU], C[nU : nU + m], C[nU + m : nU + 2 * m]
    z = cp.Variable(nz)  # [du; slack(s)]
    g_p, lo_p, hi_p = cp.Parameter(nz), cp.Parameter(nU), cp.Parameter(nU)
    elo_p, ehi_p = cp.Parameter(m), cp.Parameter(m)
    objective = cp.Minimize(0.5 * cp.quad_form(z, H) + g_p @ z)
    cons = [Lm @ z[:nU] >= lo_p, Lm @ z[:nU] <= hi_p, C_lo @ z >= elo_p, C_hi @ z <= ehi_p, z[nU:] >= 0]
    prob = cp.Problem(objective, cons)
    Wc = min(W, W_cvx)
    t_cvx, x_cvx, st_cvx, osqp_s = [], [], [], []
    build_s = time.perf_counter() - t0
    import warnings

    t_begin = time.perf_counter()
    with warnings.catch_warnings(), no_gc():
        warnings.simplefilter("ignore")
        for k in range(Wc):
            g_p.value = G[k]
            lo_p.value = L[k][:nU]
            hi_p.value = U[k][:nU]
            elo_p.value = L[k][nU : nU + m]
            ehi_p.value = U[k][nU + m : nU + 2 * m]
            t0 = pn()
            prob.solve(solver=cp.OSQP, warm_start=True)
            t_cvx.append(pn() - t0)
            x_cvx.append(np.full(nU, np.nan) if z.value is None else np.array(z.value[:nU]))
            st_cvx.append(prob.status)
            osqp_s.append(prob.solver_stats.solve_time or 0.0)
            if time.perf_counter() - t_begin > cvx_budget and k >= 1:
                break
    Wc = len(t_cvx)
    x_cvx = np.array(x_cvx)
    opt = np.array([st == "optimal" for st in st_cvx])
    dc = np.abs(du_m[:Wc] - x_cvx).max(axis=1)
    both_c = (status[:Wc] == QP_SOLVED) & opt
    compared_on = "both optimal"
    if not both_c.any():  # (tiny windows) compare wherever OSQP returned something
        both_c = (status[:Wc] == QP_SOLVED) & np.isfinite(dc)
        compared_on = "OSQP returned a point (none optimal)"
    diff_cvx = float(np.max(dc[both_c])) if both_c.any() else math.nan
    tol_cvx = 1e-3
    tm_w = tm.reshape(reps, W)[:, :Wc].ravel()  # mbctl on the cvxpy steps
    figs = {
        "bench2.cvxpy_vs_mbctl": figure(
            med(t_cvx) / med(tm_w), "x",
            "cvxpy Problem.solve(OSQP, warm start) / mbctl ctrl.step, same steps",
            p99=p99(t_cvx) / p99(tm_w), op=">=", bound=20.0),
        "bench2.mbctl_vs_proxsuite": figure(
            med(tm) / med(tb), "x",
            "mbctl ctrl.step / bare ProxSuite update(g,l,u)+solve+read x, warm start",
            p99=p99(tm) / p99(tb), op="<=", bound=1.3),
        "bench2.mbctl_vs_best_bare_proxsuite": figure(
            med(tm) / min(med(tb), med(tc)), "x",
            "mbctl ctrl.step / the faster bare ProxSuite call (warm start or no initial guess)",
            op="<=", bound=1.3),
        "bench2.mbctl_vs_proxsuite_started_like_mbctl": figure(
            med(tm_last) / med(t_as), "x",
            "mbctl ctrl.step / the same bare call started like MPCController.reset (same iterations)",
            p99=p99(tm_last) / p99(t_as), op="<=", bound=1.3),
        "bench2.mbctl_vs_bare_paired": figure(
            float(np.median(tp_m / tp_b)), "x",
            "mbctl ctrl.step / bare update+solve in mbctl's own initial-guess mode, paired per step",
            p99=float(np.percentile(tp_m / tp_b, 99)), op="<=", bound=1.3),
        "bench2.box_warm_vs_cold_iterations": figure(
            it_box[True] / max(it_box[False], 1e-12), "x",
            "input-box QP (erd, Nc=3, |u| <= 0.03 N m): mean iterations, warm / no initial guess",
            op="<", bound=1.0),
        "bench2.warm_vs_cold_iterations": figure(
            float(np.mean(it_w)) / max(float(np.mean(it_c)), 1e-12), "x",
            "mean ProxSuite iterations, WARM_START_WITH_PREVIOUS_RESULT / NO_INITIAL_GUESS",
            op="<", bound=1.0),
        "bench2.mbctl_vs_warm_iterations": figure(
            float(np.mean(iters_mbctl)) / max(float(np.mean(it_w)), 1e-12), "x",
            "mean iterations, mbctl as it runs / bare ProxSuite warm-started from the previous result"),
        "bench2.warm_vs_cold_time": figure(
            med(tb[-W:]) / med(tc), "x", "bare ProxSuite time, warm start / no initial guess",
            p99=p99(tb[-W:]) / p99(tc)),
        "bench2.du_max_diff_proxsuite": figure(
            diff_bare, "N m", "max |du mbctl - du bare ProxSuite| where both solved", op="<=", bound=1e-6),
        "bench2.du_max_diff_cvxpy": figure(
            diff_cvx, "N m", "max |du mbctl - du cvxpy/OSQP| where both report optimal",
            op="<=", bound=tol_cvx),
    }
    details = {
        "window_steps": W, "window_start": 0, "reps": reps, "cvxpy_steps": Wc,
        "qp": {"variables": nz, "constraints": int(C.shape[0]), "band_rows": int(2 * m), "slacks": n_slack},
        "band_config": {k: v for k, v in dataclasses.asdict(band_cfg).items()},
        "mbctl_step": dist(tm), "bare_proxsuite": dist(tb), "bare_proxsuite_cold": dist(tc),
        "bare_proxsuite_started_like_mbctl": dist(t_as),
        "mbctl_effective_initial_guess": effective,
        "mbctl_overhead_over_bare_us": overhead_us, "overhead_paired_steps": int(same.sum()),
        "mbctl_step_solver_stubbed": dist(t_stub),
        "mbctl_step_on_cvxpy_steps": dist(tm_w), "cvxpy": dist(t_cvx),
        "cvxpy_osqp_solve_time": {"median_us": med(np.array(osqp_s) * 1e6), "n": len(osqp_s)},
        "cvxpy_build_s": build_s,
        "cvxpy_status": {st: int(sum(1 for x in st_cvx if x == st)) for st in sorted(set(st_cvx))},
        "cvxpy_steps_within_tol": int(np.sum(dc <= tol_cvx)), "cvxpy_tol_Nm": tol_cvx,
        "mbctl_status": {"qp_solved": int(np.sum(status == QP_SOLVED)), "fallback": int(np.sum(status == 2))},
        "mbctl_iterations_mean": float(np.mean(iters_mbctl)),
        "mbctl_iterations_equal_bare_started_like_mbctl": bool(np.array_equal(iters_mbctl, it_as)),
        "paired": {"mbctl": dist(tp_m), "bare": dist(tp_b)},
        "box_iterations_mean": {"warm": it_box[True], "cold": it_box[False]},
        "iterations_median": {"warm": med(it_w), "cold": med(it_c), "like_mbctl": med(it_as),
                              "warm_row_scaled": med(it_sc)},
        "cvxpy_du_median_diff_Nm": float(np.median(dc[both_c])) if both_c.any() else math.nan,
        "cvxpy_du_compared_on": compared_on, "cvxpy_du_compared_steps": int(both_c.sum()),
        "iterations_mean": {"warm": float(np.mean(it_w)), "cold": float(np.mean(it_c)),
                            "like_mbctl": float(np.mean(it_as)), "warm_row_scaled": float(np.mean(it_sc))},
        "iterations_max": {"warm": int(np.max(it_w)), "cold": int(np.max(it_c)),
                           "like_mbctl": int(np.max(it_as)), "warm_row_scaled": int(np.max(it_sc))},
        "solved_steps": {"warm": int(ok_w.sum()), "cold": int(ok_c.sum()), "like_mbctl": int(ok_as.sum()),
                         "warm_row_scaled": int(ok_sc.sum())},
        "row_scaled_what_if": {"time": dist(t_sc), "du_max_diff_Nm": diff_sc,
                               "time_vs_unscaled_median": med(t_sc) / med(tb[-W:])},
    }
    return {"figures": figs, "details": details}


# ------------------------------------------------------------------- 2b. QP solvers
def _record_qp(ctrl, S, W):
    """Replay W steps; the QP's vectors (g, l, u) at every step that solved a QP."""
    ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=W)
    G, L, U = [], [], []
    for k in range(W):
        ctrl.step(k, S.Qm[k], S.Ve[k])
        if ctrl.log.status[k] != 0:
            G.append(np.array(ctrl.qp.g)), L.append(np.array(ctrl.qp.l)), U.append(np.array(ctrl.qp.u))
    return G, L, U


def _bare_solver(name, ctrl, G, L, U, **settings):
    """Times [ns] and success of a bare mbctl.qp solver (update + solve + read x)."""
    from mbctl.qp import SOLVERS, SolverSettings

    qp = ctrl.qp
    solver = SOLVERS[name](qp.nz, qp.C.shape[0], SolverSettings(name, **settings))
    solver.init(np.array(qp.H), G[0], np.array(qp.C), L[0], U[0])
    solver.reset()
    t = np.empty(len(G), np.int64)
    ok = np.empty(len(G), bool)
    x = np.empty((len(G), qp.nU))
    for k in range(len(G)):
        t0 = pn()
        ok[k] = solver.solve(G[k], L[k], U[k])
        x[k] = solver.x[: qp.nU]
        t[k] = pn() - t0
    return t, ok, x


def bench_solvers(S: Setup, quick: bool) -> dict:
    """bench2's band QP and the saturating box QP with [mpc] solver = proxsuite | piqp |
    daqp, against the bare solvers on the same vectors (issue 12, item 3)."""
    import dataclasses
    import importlib.util

    from mbctl.mpc import QP_SOLVED, BandConfig, MPCConfig

    have = {name: importlib.util.find_spec(name) is not None for name in ("piqp", "daqp")}
    if not all(have.values()):
        log("  solvers: piqp/daqp missing (pip install 'mbctl[solvers]'): section skipped")
        return {"figures": {}, "details": {"available": False, "note": "pip install 'mbctl[solvers]'"}}
    reps = 1 if quick else 5
    figs, details = {}, {"available": True}

    # bench2: Nc = 10, band rows on every horizon step (2 Np rows)
    W = 6 if quick else 120
    band = dataclasses.replace(BandConfig(), first_step=1, last_step=0, stride=1)
    ctrls = {name: make_ctrl("bench2", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, solver=name), bench2=band)
             for name in ("proxsuite", "piqp", "daqp")}
    G, L, U = _record_qp(ctrls["proxsuite"], S, W)
    t_ctrl = {name: [] for name in ctrls}
    t_bare = {name: [] for name in ctrls}
    ok_bare, x_bare = {}, {}
    with no_gc():
        for _ in range(reps):  # interleaved: each mbctl pass, then each bare pass
            for name, ctrl in ctrls.items():
                t_ctrl[name].append(replay_step(ctrl, S.Qm, S.Ve, S.u0, W))
                t, ok, x = _bare_solver(name, ctrl, G, L, U, warm_start=band.warm_start)
                t_bare[name].append(t)
                ok_bare[name], x_bare[name] = ok, x
    t_ctrl = {k: np.concatenate(v) for k, v in t_ctrl.items()}
    t_bare = {k: np.concatenate(v) for k, v in t_bare.items()}
    every = [k for k in t_bare if ok_bare[k].all()]
    fastest = min(every, key=lambda k: med(t_bare[k])) if every else "piqp"
    best = min(t_ctrl, key=lambda k: med(t_ctrl[k]))
    ref = x_bare["proxsuite"]
    diffs = {k: float(np.max(np.abs(x_bare[k][ok_bare[k] & ok_bare["proxsuite"]] - ref[ok_bare[k] & ok_bare["proxsuite"]])))
             if (ok_bare[k] & ok_bare["proxsuite"]).any() else math.nan for k in t_bare}
    figs["bench2.mbctl_vs_fastest"] = figure(
        med(t_ctrl[fastest]) / med(t_bare[fastest]), "x",
        f"bench2 ctrl.step with [mpc] solver = {fastest} / the fastest bare solver that solves every step "
        f"({fastest}), same QP vectors", p99=p99(t_ctrl[fastest]) / p99(t_bare[fastest]), op="<=", bound=1.5)
    figs["bench2.mbctl_default_vs_fastest"] = figure(
        med(t_ctrl["proxsuite"]) / med(t_bare[fastest]), "x",
        f"bench2 ctrl.step with the default solver (proxsuite) / the fastest bare solver ({fastest})")
    details["bench2"] = {
        "window_steps": W, "qp_steps": len(G), "fastest_solving_every_step": fastest, "fastest_mbctl": best,
        "mbctl_step": {k: dist(v) for k, v in t_ctrl.items()}, "bare": {k: dist(v) for k, v in t_bare.items()},
        "bare_solved_steps": {k: int(v.sum()) for k, v in ok_bare.items()},
        "mbctl_fallbacks": {k: int(np.sum(c.log.status[:W] == 2)) for k, c in ctrls.items()},
        "du_max_diff_vs_proxsuite_Nm": diffs,
    }

    # box: erd, Nc = 10, a box the move exceeds (|u| <= 0.03 N m); QP steps only
    n = min(S.n_steps, 300 if quick else 1500)
    ctrls = {name: make_ctrl("erd", S.lm, S.traj, n, MPCConfig(Nc=10, u_max=0.03, solver=name))
             for name in ("proxsuite", "daqp")}
    G, L, U = _record_qp(ctrls["proxsuite"], S, n)
    q_us = {k: [] for k in ctrls}
    t_bare = {k: [] for k in ctrls}
    with no_gc():
        for _ in range(reps):
            for name, ctrl in ctrls.items():
                replay_step(ctrl, S.Qm, S.Ve, S.u0, n)
                solved = ctrl.log.status[:n] == QP_SOLVED
                q_us[name].append(np.array(ctrl.log.solve_us[:n][solved]) * 1e3)  # [ns]
                t, ok, _ = _bare_solver(name, ctrl, G, L, U)
                t_bare[name].append(t)
    q_us = {k: np.concatenate(v) for k, v in q_us.items()}
    t_bare = {k: np.concatenate(v) for k, v in t_bare.items()}
    figs["box.mbctl_vs_daqp"] = figure(
        med(q_us["daqp"]) / med(t_bare["daqp"]), "x",
        "input-box QP step of erd (Nc=10, |u| <= 0.03 N m) with [mpc] solver = daqp (the timed QP part of "
        "ctrl.step) / bare DAQP update+solve on the same vectors", p99=p99(q_us["daqp"]) / p99(t_bare["daqp"]),
        op="<=", bound=2.0)
    figs["box.mbctl_default_vs_daqp"] = figure(
        med(q_us["proxsuite"]) / med(t_bare["daqp"]), "x",
        "the same QP step with the default solver (proxsuite) / bare DAQP")
    details["box"] = {"steps": n, "qp_steps": len(G), "mbctl_qp_step": {k: dist(v) for k, v in q_us.items()},
                      "bare": {k: dist(v) for k, v in t_bare.items()}}
    return {"figures": figs, "details": details}


# ------------------------------------------------------------------------------ 3. study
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

    cats = [
        ("plant step (Plant.step)", Plant.step),
        ("  RK4 right-hand side (Plant._rhs, incl. pin.aba)", Plant._rhs),
        ("  divergence check (Plant._check)", Plant._check),
        ("controller step (MPCController.step)", MPCController.step),
        ("  output forward kinematics (measure_output)", MPCController.measure_output),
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
    # Plant._rhs. Time it on recorded states, side by side, and count the calls.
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
    rows.insert(labels.index("  RK4 right-hand side (Plant._rhs, incl. pin.aba)") + 1,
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
    for i in range(reps):
        for record, walls, loops in ((False, off, loop_off), (True, on, loop_on)):
            t0 = time.perf_counter()
            res = run_study(cfg, ["erd"], tmp / f"study_{record}_{i}", record=record)
            walls.append(time.perf_counter() - t0)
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
        "study.recording_overhead": figure(
            med(on) / med(off) - 1.0, "fraction", "wall(record on) / wall(record off) - 1",
            op="<=", bound=0.25),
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
        "sim_s": sim_s, "reps": reps, "wall_off_s": off, "wall_on_s": on,
        "closed_loop_s": loop_off + loop_on, "profile": prof, "loop_split": split, "recording_split": rec_split,
        "note": "p99 of a real-time factor is its 1st percentile (the slow tail)",
    }
    return {"figures": figs, "details": details}


# ------------------------------------------------------------------------------ 4. scaling
def bench_scaling(S: Setup, quick: bool, tmp: Path) -> dict:
    from chains import write_chain

    from mbctl.linear import linearize
    from mbctl.mpc import FAST_PATH, MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors
    from mbctl.robot import Robot

    reps = 1 if quick else 4
    n = S.n_steps
    # -- Np ------------------------------------------------------------------------
    nps = (50, 100) if quick else (50, 100, 200, 400)
    ctrls, build = {}, {}
    for Np in nps:
        t0 = time.perf_counter()
        ctrls[Np] = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(Np=Np))
        build[Np] = time.perf_counter() - t0
    times = {Np: [] for Np in nps}
    with no_gc():
        for rep in range(reps):
            for Np in nps:
                times[Np].append(replay_step(ctrls[Np], S.Qm, S.Ve, S.u0, n))
    np_rows = []
    for Np in nps:
        t = np.concatenate(times[Np])
        fp = np.tile(ctrls[Np].log.status[:n] == FAST_PATH, reps)
        np_rows.append({"Np": Np, **dist(t), "build_s": build[Np],
                        "fast_path_fraction": float(np.mean(fp)),
                        "fast_path_median_us": med(us(t[fp])) if fp.any() else math.nan})
    base = np_rows[0]["median_us"]
    for row in np_rows:
        row["vs_first"] = row["median_us"] / base
    a_np = fit_exponent(nps, [r["median_us"] for r in np_rows])
    a_np_fast = fit_exponent(nps, [r["fast_path_median_us"] for r in np_rows])
    a_np_build = fit_exponent(nps, [r["build_s"] for r in np_rows])

    # -- chain length ----------------------------------------------------------------
    links = (2, 3) if quick else (2, 3, 4, 5, 6, 7)
    K = 200 if quick else 1000
    chain_rows = []
    prepared = {}
    for nl in links:
        urdf = write_chain(tmp / "chains", nl)
        robot = Robot.load(urdf)
        lm = linearize(robot, None, TS)
        ctrl = make_ctrl("erd", lm, S.traj, K, MPCConfig())
        plant = Plant(robot, PlantConfig(), TS)
        sens = Sensors(SensorConfig(), TS, robot.n)
        q0 = np.array(lm.q0)
        u_seq = [np.array([0.05 * math.sin(2 * math.pi * 2.0 * k * TS)]) + lm.u0 for k in range(K)]
        # an open-loop run (small sinusoidal torque) gives the measurements to replay; the
        # paper's tuning does not stabilise every generated chain, and the cost of a step
        # does not depend on it
        plant.reset(q0)
        sens.reset(plant.q)
        Qm, Ve = [], []
        for k in range(K):
            sens.measure(plant.q)
            Qm.append(sens.q_meas.copy())
            Ve.append(sens.v_est.copy())
            plant.step(u_seq[k])
        prepared[nl] = (robot, lm, ctrl, plant, q0, u_seq, Qm, Ve)
    tc = {nl: [] for nl in links}
    tp = {nl: [] for nl in links}

    def plant_pass(plant, q0, u_seq):
        plant.reset(q0)
        t = np.empty(len(u_seq), np.int64)
        step = plant.step
        for k in range(len(u_seq)):
            u = u_seq[k]
            t0 = pn()
            step(u)
            t[k] = pn() - t0
        return t

    with no_gc():
        for rep in range(reps):
            for nl in links:
                robot, lm, ctrl, plant, q0, u_seq, Qm, Ve = prepared[nl]
                tc[nl].append(replay_step(ctrl, Qm, Ve, lm.u0, K))
                tp[nl].append(plant_pass(plant, q0, u_seq))
    for nl in links:
        robot, lm, ctrl, plant, *_ = prepared[nl]
        c, p = np.concatenate(tc[nl]), np.concatenate(tp[nl])
        fp = np.tile(ctrl.log.status[:K] == FAST_PATH, reps)
        chain_rows.append({
            "links": nl, "ctrl": dist(c), "plant": dist(p), "substeps": plant.substeps,
            "plant_per_substep_us": med(us(p)) / plant.substeps,
            "fast_path_fraction": float(np.mean(fp)),
            "ctrl_fast_path_median_us": med(us(c[fp])) if fp.any() else math.nan,
        })
    c0 = chain_rows[0]["ctrl"]["median_us"]
    p0 = chain_rows[0]["plant"]["median_us"]
    s0 = chain_rows[0]["plant_per_substep_us"]
    for row in chain_rows:
        row["ctrl_vs_first"] = row["ctrl"]["median_us"] / c0
        row["plant_vs_first"] = row["plant"]["median_us"] / p0
        row["plant_substep_vs_first"] = row["plant_per_substep_us"] / s0
    a_ctrl = fit_exponent(links, [r["ctrl"]["median_us"] for r in chain_rows])
    a_ctrl_fast = fit_exponent(links, [r["ctrl_fast_path_median_us"] for r in chain_rows])
    a_plant = fit_exponent(links, [r["plant"]["median_us"] for r in chain_rows])
    a_sub = fit_exponent(links, [r["plant_per_substep_us"] for r in chain_rows])

    figs = {
        "scaling.step_vs_Np_exponent": figure(a_np, "a", f"erd step cost ~ Np^a, Np in {list(nps)}"),
        "scaling.step_fast_path_vs_Np_exponent": figure(a_np_fast, "a", "erd step cost on fast-path steps ~ Np^a"),
        "scaling.build_vs_Np_exponent": figure(a_np_build, "a", "erd controller build time ~ Np^a"),
        "scaling.ctrl_vs_links_exponent": figure(a_ctrl, "a", f"erd step cost ~ links^a, links in {list(links)}"),
        "scaling.ctrl_fast_path_vs_links_exponent": figure(a_ctrl_fast, "a", "erd step cost on fast-path steps ~ links^a"),
        "scaling.plant_vs_links_exponent": figure(a_plant, "a", "plant step (one control period) ~ links^a"),
        "scaling.plant_substep_vs_links_exponent": figure(a_sub, "a", "plant cost per RK4 substep ~ links^a"),
        f"scaling.step_Np{nps[-1]}_vs_Np{nps[0]}": figure(np_rows[-1]["vs_first"], "x",
                                                          "erd step cost, largest / smallest Np"),
    }
    figs.update(bench_sweep(quick))
    details = {"Np": np_rows, "links": chain_rows, "reps": reps, "chain_steps": K,
               "sweep": figs.pop("_sweep_details", None)}
    return {"figures": figs, "details": details}


def bench_sweep(quick: bool) -> dict:
    """Sweep wall time against the number of Dask workers (1, 2), and in-process serial."""
    import importlib.util

    if importlib.util.find_spec("mbctl.sweep") is None:
        return {"_sweep_details": {"available": False, "note": "not available (no mbctl.sweep)"}}
    try:
        from mbctl.sweep import case_configs, plan_sweep, run_case, run_sweep
    except ImportError as exc:  # pragma: no cover
        return {"_sweep_details": {"available": False, "note": f"not available ({exc})"}}
    raw = {
        "study": {"robot": str(TWOLINK), "controllers": ["erd"], "name": "bench_sweep"},
        "reference": {"kind": "quintic", "move_time": 2.0, "rest_time": 0.5},
    }
    if quick:
        raw["study"]["duration"] = 0.1
    values = [0.95, 1.05] if quick else [0.9, 0.95, 1.0, 1.05, 1.1, 1.15]
    plan = plan_sweep(raw, [("plant.payload_scale", values)])
    log(f"  sweep: {len(plan.cases)} cases in process, then Dask with 1 and 2 workers")
    t0 = time.perf_counter()
    rows = []
    for i, (cfg, case) in enumerate(zip(case_configs(raw, "", plan), plan.cases)):
        rows.extend(run_case(cfg, i, case, ["erd"]))
    serial = time.perf_counter() - t0
    walls, oks = {}, {}
    for w in (1, 2):
        t0 = time.perf_counter()
        res = run_sweep(raw, "", plan, ["erd"], workers=w)
        walls[w] = time.perf_counter() - t0
        oks[w] = sum(1 for r in res.rows if r["status"] == "ok")
        log(f"  sweep: {w} worker(s) {walls[w]:.2f} s")
    mc = bench_monte_carlo(quick, raw)
    return {
        **mc.pop("figures"),
        "sweep.wall_2_vs_1_workers": figure(walls[2] / walls[1], "x",
                                            "run_sweep wall time, 2 workers / 1 worker (incl. cluster start)"),
        "sweep.wall_1_worker_vs_in_process": figure(walls[1] / serial, "x",
                                                    "run_sweep with 1 worker / the same cases run_case in process"),
        "_sweep_details": {"available": True, "cases": len(plan.cases), "in_process_s": serial,
                           "monte_carlo": mc,
                           "wall_s": {str(k): v for k, v in walls.items()},
                           "ok_rows": {str(k): v for k, v in oks.items()},
                           "in_process_ok_rows": sum(1 for r in rows if r["status"] == "ok")},
    }


def bench_monte_carlo(quick: bool, raw: dict) -> dict:
    """sweep.2w_vs_1w: a Monte Carlo of seeds x payload (20 sensor seeds, 10 payload draws
    within +-20 % each: 200 cases of the 2.5 s study, erd) on the embedded cluster with 2
    workers against 1, cluster start included, alternated (1, 2, 1, 2), medians."""
    from mbctl.sweep import plan_sweep, run_sweep

    seeds, draws, reps = (2, 2, 1) if quick else (20, 10, 2)
    plan = plan_sweep(raw, [("sensors.seed", list(range(seeds)))], samples=draws,
                      perturb=[("plant.payload_scale", 0.2)], seed=1)
    walls, oks = {1: [], 2: []}, {1: [], 2: []}
    for rep in range(reps):
        for w in (1, 2):
            t0 = time.perf_counter()
            res = run_sweep(raw, "", plan, ["erd"], workers=w)
            walls[w].append(time.perf_counter() - t0)
            oks[w].append(sum(1 for r in res.rows if r["status"] == "ok"))
            log(f"  Monte Carlo: {len(plan.cases)} cases, {w} worker(s): {walls[w][-1]:.2f} s")
    ratio = med(walls[2]) / med(walls[1])
    return {
        "figures": {"sweep.2w_vs_1w": figure(
            ratio, "x", f"Monte Carlo of {len(plan.cases)} cases (seeds x payload), run_sweep wall time with "
            "2 local workers / 1 worker (cluster start included)", op="<=", bound=0.6)},
        "cases": len(plan.cases), "reps": reps, "wall_s": {str(k): v for k, v in walls.items()},
        "ok_rows": {str(k): v for k, v in oks.items()},
    }


# ------------------------------------------------------------------------------ 5. start-up
def bench_startup(quick: bool, tmp: Path) -> dict:
    reps = 1 if quick else 9
    py = sys.executable
    script = Path(py).parent / "mbctl"
    mbctl_cmd = [str(script)] if script.exists() else [py, "-m", "mbctl.cli"]
    cmds = {
        "python -c pass": [py, "-c", "pass"],
        "import mbctl": [py, "-c", "import mbctl"],
        "import pinocchio, proxsuite, rerun": [py, "-c", "import pinocchio, proxsuite, rerun"],
        "import pinocchio, proxsuite, scipy.linalg": [py, "-c", "import pinocchio, proxsuite, scipy.linalg"],
        "import typer": [py, "-c", "import typer"],
        "mbctl --help": mbctl_cmd + ["--help"],
        "mbctl study --ctrl erd --no-record": mbctl_cmd
        + ["study", "robots/twolink.urdf", "--ctrl", "erd", "--no-record", "--out", str(tmp / "startup")],
    }
    # Bytecode caching on, as in an installed package (pip compiles it): a
    # PYTHONDONTWRITEBYTECODE in the environment would recompile mbctl on every start.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    for cmd in (cmds["mbctl --help"], cmds["mbctl study --ctrl erd --no-record"]):  # warm-up, writes bytecode
        subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    walls = {k: [] for k in cmds}
    for rep in range(reps):
        for name, cmd in cmds.items():
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
            walls[name].append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
        log(f"  start-up rep {rep + 1}/{reps}")
    m = {k: med(v) for k, v in walls.items()}
    stack = m["import pinocchio, proxsuite, rerun"]
    floor = m["import pinocchio, proxsuite, scipy.linalg"]
    figs = {
        "startup.study_vs_imports": figure(
            m["mbctl study --ctrl erd --no-record"] / floor, "x",
            "mbctl study twolink --ctrl erd --no-record (whole process) / "
            "python -c 'import pinocchio, proxsuite, scipy.linalg'", op="<=", bound=1.5),
        "startup.help_vs_typer": figure(
            m["mbctl --help"] / m["import typer"], "x", "mbctl --help / python -c 'import typer'",
            op="<=", bound=2.0),
        "startup.study_vs_import_stack": figure(
            m["mbctl study --ctrl erd --no-record"] / stack, "x",
            "mbctl study twolink --ctrl erd --no-record (whole process) / python -c 'import pinocchio, proxsuite, rerun'"),
        "startup.import_mbctl_vs_import_stack": figure(
            m["import mbctl"] / stack, "x", "python -c 'import mbctl' / importing the heavy stack"),
        "startup.import_mbctl_vs_python": figure(
            m["import mbctl"] / m["python -c pass"], "x", "python -c 'import mbctl' / python -c pass"),
        "startup.cli_help_vs_python": figure(
            m["mbctl --help"] / m["python -c pass"], "x", "mbctl --help / python -c pass"),
    }
    return {"figures": figs, "details": {"reps": reps, "median_s": m, "all_s": walls,
                                         "mbctl": " ".join(mbctl_cmd)}}


# ------------------------------------------------------------------------------ --profile
def micro_breakdown(S: Setup) -> dict:
    """Each statement of MPCController.step, Plant.step and Sensors.measure timed alone
    (the same numpy calls on same-sized buffers), against the whole call."""
    import pinocchio as pin

    from mbctl.mpc import MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors

    N = 4000

    def tm(fn):
        for _ in range(200):
            fn()
        t = np.empty(N, np.int64)
        for i in range(N):
            t0 = pn()
            fn()
            t[i] = pn() - t0
        return med(us(t))

    out = {}
    with no_gc():
        base = tm(lambda: None)
        out["(empty lambda: subtract from each line)"] = base
        # -- controller
        ctrl = make_ctrl("erd", S.lm, S.traj, S.n_steps, MPCConfig())
        k = S.n_steps // 2
        q, v = S.Qm[k], S.Ve[k]
        out["ctrl.step (whole; median of a replayed run)"] = med(us(replay_step(ctrl, S.Qm, S.Ve, S.u0, S.n_steps)))
        ctrl.reset(S.Qm[k - 1], S.Ve[k - 1], u_prev=S.u0, n_steps=S.n_steps)
        n = S.robot.n
        xd, xdp, x = np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n + 1)
        q0 = np.array(S.lm.q0)
        out["  np.subtract(q, q0, out=xd[:n])"] = tm(lambda: np.subtract(q, q0, out=xd[:n]))
        out["  xd[n:] = v_est"] = tm(lambda: xd.__setitem__(slice(n, None), v))
        out["  np.subtract(xd, xd_prev, out=x[:2n])"] = tm(lambda: np.subtract(xd, xdp, out=x[: 2 * n]))
        out["  xd_prev[:] = xd"] = tm(lambda: xdp.__setitem__(slice(None), xd))
        out["  measure_output(q) (FK of the output frame)"] = tm(lambda: ctrl.measure_output(q))
        data = S.robot.new_data()
        out["    pin.forwardKinematics alone"] = tm(lambda: pin.forwardKinematics(S.robot.model, data, q))
        out["  reference.state(k)"] = tm(lambda: ctrl.reference.state(k))
        zbuf = np.zeros(ctrl.K_z.shape[1])
        out["  z_buffer[:] = reference.state(k)"] = tm(lambda: zbuf.__setitem__(slice(None), ctrl.reference.state(k)))
        w = np.zeros(ctrl.K_x.shape[1] + ctrl.K_z.shape[1])
        Kw = np.hstack([-ctrl.K_x, ctrl.K_z])
        dU = np.zeros(ctrl.nU)
        out["  np.dot(K_w, w, out=dU) (fast-path core)"] = tm(lambda: np.dot(Kw, w, out=dU))
        out["  _box_ok(dU)"] = tm(lambda: ctrl._box_ok(ctrl.dU))
        out["  perf_counter_ns() x2"] = tm(lambda: (time.perf_counter_ns(), time.perf_counter_ns()))
        u, up = np.zeros(1), np.zeros(1)
        out["  np.add(u_prev, dU[:n_in], out=u)"] = tm(lambda: np.add(up, dU[:1], out=u))
        logs = ctrl.log

        def log5():
            logs.solve_us[k] = 1.0
            logs.iterations[k] = 0
            logs.status[k] = 0
            logs.slack[k] = 0.0
            logs.band_active[k] = False

        out["  5 log stores (StepLog)"] = tm(log5)
        # -- plant
        plant = Plant(S.robot, PlantConfig(), TS)
        plant.reset(S.res.q[k])  # at rest, a deflected spring, no torque: stays bounded
        uc = np.zeros(S.robot.n_in)
        out["plant.step (whole, substeps=%d)" % plant.substeps] = tm(lambda: plant.step(uc))
        lim = plant.robot.effort_limit
        ut = np.zeros_like(uc)
        out["  np.clip(u, -lim, lim, out=)"] = tm(lambda: np.clip(uc, -lim, lim, out=ut))
        b = np.zeros((3, n))
        c = np.zeros(n)
        act = S.robot.actuated
        tau = np.zeros(S.robot.n_in)

        def fancy():
            b[0, act] += tau

        out["  b[:] = c"] = tm(lambda: b.__setitem__(slice(None), c))
        out["  b[0, act] += tau (fancy index; x3 per substep)"] = tm(fancy)
        tmid = np.zeros_like(tau)

        def fancy_expr():
            b[1, act] += uc + 0.5 * tmid

        out["  b[1, act] += u + e_half * tau_mid (2 temporaries)"] = tm(fancy_expr)
        a0 = int(act[0])

        def sliced():
            b[0, a0 : a0 + 1] += tau

        out["    the same with a basic slice b[0, a:a+1] += tau"] = tm(sliced)
        s = np.array(plant.s)
        kk = np.zeros((4, 2 * n))
        out["  _rhs(s, b, out) (x4 per substep)"] = tm(lambda: plant._rhs(s, b[0], kk[0]))
        f = np.zeros(n)
        out["    pin.aba alone"] = tm(lambda: pin.aba(plant.model, plant.data, s[:n], s[n:], f))
        out["    np.dot(KD, s, out=f)"] = tm(lambda: np.dot(plant._KD, s, out=f))
        st = np.zeros(2 * n)

        def stage():
            np.multiply(kk[0], 0.5e-3, out=st)
            st.__iadd__(s)

        out["  RK4 stage: multiply(out) + iadd (x3 per substep)"] = tm(stage)
        sc = s.copy()  # scratch state: the combination is applied to it, not to s

        def combine():
            kk[1] += kk[2]
            kk[1] *= 2.0
            kk[1] += kk[0]
            kk[1] += kk[3]
            kk[1] *= 1e-3 / 6.0
            sc.__iadd__(kk[1])

        out["  RK4 combination (6 in-place ops)"] = tm(combine)
        wts = np.array([1.0, 2.0, 2.0, 1.0]) * (1e-3 / 6.0)
        inc = np.zeros(2 * n)
        out["    the same as one np.dot(weights, k, out=) + iadd"] = tm(
            lambda: (np.dot(wts, kk, out=inc), sc.__iadd__(inc)))
        out["  _check() (finite, limits, speed)"] = tm(plant._check)
        qlo, qhi = plant._q_lo.tolist(), plant._q_hi.tolist()

        def py_check():
            for qi, lo, hi in zip(plant.q.tolist(), qlo, qhi):
                if not lo <= qi <= hi:
                    return False
            return True

        out["    pure-Python bounds test on q.tolist() (NaN fails too)"] = tm(py_check)
        qv = plant.q
        out["    np.all(np.isfinite(q))"] = tm(lambda: np.all(np.isfinite(qv)))
        out["    bool(np.isfinite(q).all())"] = tm(lambda: bool(np.isfinite(qv).all()))
        # -- sensors
        sens = Sensors(SensorConfig(), TS, n)
        sens.reset(S.res.q[k])
        qk = S.res.q[k]
        out["sensors.measure (whole)"] = tm(lambda: sens.measure(qk))
        out["  filter.step (Butterworth, order 1)"] = tm(lambda: sens.filter.step(sens._diff, sens.v_est))
        from mbctl.plant import quantize

        qout = np.zeros(n)
        out["  quantize(q, resolution, out=)"] = tm(lambda: quantize(qk, sens.resolution, out=qout))
    return out


# ------------------------------------------------------------------------------ output
def fmt_ratio(f: dict) -> tuple[str, str]:
    def one(v):
        if v is None:
            return "-"
        if f["unit"] in ("N m",):
            return f"{v:.2e}"
        if f["unit"] == "fraction":
            return f"{100 * v:+.1f} %"
        if f["unit"] == "a":
            return f"{v:+.2f}"
        return f"{v:.3g}" + ("x" if f["unit"] == "x" else "")

    return one(f["value"]), one(f["p99"])


SECTIONS = [
    ("step", "1. Control step: twolink, erd, Np=110, Nc=1, input box (replayed closed loop)"),
    ("bench2", "2. Output-band QP: bench2, Nc=10, band rows on every horizon step"),
    ("box", "   QP solvers: the input-box QP (erd, Nc=10, saturating) and bench2 by [mpc] solver"),
    ("study", "3. Study throughput: twolink, quintic 2.5 s, erd, nonlinear plant"),
    ("scaling", "4. Scaling"),
    ("sweep", "   Sweep (mbctl.sweep on a Dask LocalCluster)"),
    ("startup", "5. Start-up (whole processes, median)"),
]


def render(report: dict) -> str:
    M = report["machine"]
    lines = [
        f"mbctl benchmarks ({'QUICK: sizes too small to mean anything' if report['quick'] else 'full run'})",
        f"  cpu_count = {M['cpu_count']}, load average {M['loadavg_start']} -> {M['loadavg_end']}, "
        f"Python {M['python']}, numpy {M['numpy']}, pinocchio {M['pinocchio']}, proxsuite {M['proxsuite']}, "
        f"cvxpy {M['cvxpy']}, osqp {M['osqp']}; mbctl at {M.get('git', '?')}",
        "  every figure is a ratio of times measured side by side in this run; [absolute times] are for scale only",
        f"  total benchmark wall time {report['wall_s']:.1f} s",
        "",
    ]
    figs = report["figures"]
    head = f"  {'figure':<44s}{'median':>11s}{'p99':>11s}{'target':>11s}{'met':>6s}"
    for key, title in SECTIONS:
        if (key == "sweep" and "scaling" not in report["details"]) or (
            key not in ("sweep", "box") and key not in report["details"]
        ):
            continue
        rows = [(k, f) for k, f in figs.items() if k.split(".")[0] == key]
        lines.append(title)
        if key == "sweep" and not rows:
            lines.append("  sweep wall time vs workers: not available")
            lines.append("")
            continue
        lines.append(head)
        for k, f in rows:
            a, b = fmt_ratio(f)
            met = "-" if f["met"] is None else ("yes" if f["met"] else "NO")
            lines.append(f"  {k.split('.', 1)[1]:<44s}{a:>11s}{b:>11s}{(f['target'] or '-'):>11s}{met:>6s}")
        lines += _section_notes(key, report["details"])
        lines.append("")
    if report["details"].get("micro"):
        lines.append("Statement costs (--profile), median us per call, each timed alone:")
        for k, v in report["details"]["micro"].items():
            lines.append(f"  {k:<58s}{v:8.2f}")
        lines.append("")
    lines.append("Figures: " + ", ".join(figs))
    return "\n".join(lines)


def _section_notes(key: str, D: dict) -> list[str]:
    out = []
    if key == "step":
        d = D["step"]
        out.append(
            f"  [ctrl.step {d['ctrl_step']['median_us']:.2f} us (p99 {d['ctrl_step']['p99_us']:.2f}), "
            f"limit {d['limit']['median_us']:.2f} us (p99 {d['limit']['p99_us']:.2f}), "
            f"fast_path=False {d['ctrl_step_no_fast_path']['median_us']:.2f} us; "
            f"timer {d['timer_overhead']['median_us']:.3f} us]")
        out.append(
            f"  {d['steps']} steps x {d['reps']} reps; fast path taken on {100 * d['fast_path_fraction']:.1f} % of steps; "
            f"ProxSuite fixed cost ~{d['proxsuite_fixed_overhead_us']:.1f} us/step; "
            f"|du limit - du ctrl| <= {d['du_limit_vs_ctrl_max_abs_Nm']:.1e} N m, "
            f"|du no-fast - du fast| <= {d['du_no_fast_path_vs_fast_max_abs_Nm']:.1e} N m")
    elif key == "bench2":
        d = D["bench2"]
        out.append(
            f"  QP {d['qp']['variables']} variables x {d['qp']['constraints']} constraints "
            f"({d['qp']['band_rows']} band rows; {d['band_config']}); window: steps 0..{d['window_steps'] - 1} of the erd run "
            f"x {d['reps']} reps, cvxpy on the first {d['cvxpy_steps']}")
        out.append(
            f"  [mbctl {d['mbctl_step']['median_us']:.0f} us (p99 {d['mbctl_step']['p99_us']:.0f}), "
            f"bare ProxSuite {d['bare_proxsuite']['median_us']:.0f} us (p99 {d['bare_proxsuite']['p99_us']:.0f}), "
            f"cold {d['bare_proxsuite_cold']['median_us']:.0f} us, cvxpy {d['cvxpy']['median_us']:.0f} us "
            f"(of which OSQP {d['cvxpy_osqp_solve_time']['median_us']:.0f} us) vs mbctl "
            f"{d['mbctl_step_on_cvxpy_steps']['median_us']:.0f} us on those steps]")
        it = d["iterations_mean"]
        out.append(
            f"  [bare call started like MPCController.reset: {d['bare_proxsuite_started_like_mbctl']['median_us']:.0f} us; "
            f"mbctl's ProxSuite initial_guess after reset: {d['mbctl_effective_initial_guess']}]")
        out.append(
            f"  [mbctl's own cost around the solver: step with ProxSuite stubbed out "
            f"{d['mbctl_step_solver_stubbed']['median_us']:.1f} us; mbctl step - same bare call, paired per step: "
            f"{d['mbctl_overhead_over_bare_us']:.1f} us (median, {d['overhead_paired_steps']} steps)]")
        mx, mi = d["iterations_max"], d["iterations_median"]
        out.append(
            f"  iterations median: warm {mi['warm']:.0f}, cold {mi['cold']:.0f}, like mbctl {mi['like_mbctl']:.0f}, "
            f"row-scaled {mi['warm_row_scaled']:.0f}")
        out.append(
            f"  iterations mean (max): warm {it['warm']:.1f} ({mx['warm']}), cold {it['cold']:.1f} ({mx['cold']}), "
            f"mbctl {d['mbctl_iterations_mean']:.1f}, bare started like mbctl {it['like_mbctl']:.1f} "
            f"({mx['like_mbctl']}; identical to mbctl: {d['mbctl_iterations_equal_bare_started_like_mbctl']}); "
            f"mbctl: {d['mbctl_status']['qp_solved']} solved, {d['mbctl_status']['fallback']} fallbacks")
        out.append(
            f"  cvxpy status {d['cvxpy_status']}; {d['cvxpy_steps_within_tol']}/{d['cvxpy_steps']} steps within "
            f"{d['cvxpy_tol_Nm']:g} N m of mbctl; median |du diff| {d['cvxpy_du_median_diff_Nm']:.1e} N m "
            f"(OSQP at cvxpy's default tolerances)")
        w = d["row_scaled_what_if"]
        out.append(
            f"  what-if, band rows scaled to unit norm (bare ProxSuite): {it['warm_row_scaled']:.1f} iterations "
            f"mean (max {d['iterations_max']['warm_row_scaled']}), solved {d['solved_steps']['warm_row_scaled']}/"
            f"{d['window_steps']} (unscaled {d['solved_steps']['warm']}), time x{w['time_vs_unscaled_median']:.2f} "
            f"of unscaled (median), |du - mbctl| <= {w['du_max_diff_Nm']:.1e} N m")
    elif key == "study":
        d = D["study"]
        out.append(
            f"  [{d['sim_s']:.2f} s simulated; wall off {med(d['wall_off_s']):.2f} s, on {med(d['wall_on_s']):.2f} s; "
            f"closed loop alone {med(d['closed_loop_s']):.2f} s]; {d['reps']} reps after a warm-up")
        p = d["profile"]
        out.append(f"  where the time goes ({p['tool']}, one recorded run, {p['wall_s']:.2f} s wall incl. "
                   f"profiler; pin.aba {p['aba_us_per_call']:.2f} us x {p['aba_calls']} calls):")
        out.append(f"    {'entry':<58s}{'s':>8s}{'share':>8s}{'us/step':>9s}  (profiled: the profiler inflates calls)")
        for r in p["rows"]:
            out.append(f"    {r['entry']:<58s}{r['s']:8.3f}{100 * r['share']:7.1f}%{r['us_per_step']:9.2f}")
        rs = d.get("recording_split") or {}
        if rs.get("available"):
            out.append(f"  written alone ({rs['reps']} reps): write_recording {rs['write_recording_s'] * 1e3:.0f} ms, "
                       f"save_npz {rs['save_npz_s'] * 1e3:.0f} ms, against simulate() {rs['simulate_s'] * 1e3:.0f} ms "
                       f"(recording = {100 * rs['recording_vs_simulate']:.0f} % of the simulation)")
        sp = d["loop_split"]
        out.append(f"  the loop's calls timed directly (no profiler; {sp['steps']} steps x {sp['reps']} reps, "
                   f"{sp['substeps']} RK4 substep(s)/period): mean {sp['sum_mean_us']:.1f} us/step =")
        for nm, v in sp["parts"].items():
            out.append(f"    {nm:<30s} mean {v['mean_us']:7.2f} us  median {v['median_us']:7.2f}  "
                       f"p99 {v['p99_us']:7.2f}  ({100 * v['share_of_sum']:.0f} %)")
    elif key == "scaling":
        d = D["scaling"]
        out.append("  Np    step median us   p99 us   vs first   fast path: share, median us   build s")
        for r in d["Np"]:
            out.append(f"  {r['Np']:<5d}{r['median_us']:>14.2f}{r['p99_us']:>9.2f}{r['vs_first']:>10.2f}x"
                       f"{100 * r['fast_path_fraction']:>14.1f} %{r['fast_path_median_us']:>10.2f}{r['build_s']:>12.3f}")
        out.append("  links  ctrl us  (vs 2)  fast path: share, us   plant us  (vs 2)  substeps  plant us/substep (vs 2)")
        for r in d["links"]:
            out.append(f"  {r['links']:<6d}{r['ctrl']['median_us']:>8.2f}{r['ctrl_vs_first']:>7.2f}x"
                       f"{100 * r['fast_path_fraction']:>12.1f} %{r['ctrl_fast_path_median_us']:>7.2f}"
                       f"{r['plant']['median_us']:>11.2f}{r['plant_vs_first']:>7.2f}x{r['substeps']:>9d}"
                       f"{r['plant_per_substep_us']:>12.2f}{r['plant_substep_vs_first']:>8.2f}x")
        out.append(f"  ({d['reps']} reps; chains replay an open-loop run of {d['chain_steps']} steps)")
    elif key == "sweep":
        s = D["scaling"].get("sweep") or {}
        if s.get("available"):
            out.append(f"  [{s['cases']} cases: in process {s['in_process_s']:.2f} s, "
                       f"1 worker {s['wall_s']['1']:.2f} s, 2 workers {s['wall_s']['2']:.2f} s; "
                       f"ok rows {s['ok_rows']}]")
    elif key == "startup":
        d = D["startup"]
        out.append("  [" + ", ".join(f"{k}: {v:.2f} s" for k, v in d["median_s"].items()) + f"]; {d['reps']} reps")
    return out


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes; proves the suite runs (CI)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON on stdout")
    ap.add_argument("--profile", action="store_true", help="add a statement-level cost breakdown")
    ap.add_argument("--only", default="", help="comma-separated sections: step,bench2,solvers,study,scaling,startup")
    args = ap.parse_args(argv)
    only = {s.strip() for s in args.only.split(",") if s.strip()}

    report = {"schema": 1, "quick": args.quick, "machine": versions(), "figures": {}, "details": {}}
    report["machine"]["loadavg_start"] = _load()
    report["machine"]["git"] = git_state()
    with tempfile.TemporaryDirectory(prefix="mbctl-bench-") as tmpdir:
        tmp = Path(tmpdir)
        log(f"set-up: twolink, erd closed loop ({'quick' if args.quick else 'full'})")
        S = Setup(args.quick)
        plan = [
            ("step", "1/5 control step", lambda: bench_step(S, args.quick)),
            ("bench2", "2/5 output-band QP (bench2)", lambda: bench_band(S, args.quick)),
            ("solvers", "2b/5 QP solvers (proxsuite, piqp, daqp)", lambda: bench_solvers(S, args.quick)),
            ("study", "3/5 study throughput", lambda: bench_study(S, args.quick, tmp)),
            ("scaling", "4/5 scaling (Np, links, sweep)", lambda: bench_scaling(S, args.quick, tmp)),
            ("startup", "5/5 start-up", lambda: bench_startup(args.quick, tmp)),
        ]
        for key, title, fn in plan:
            if only and key not in only:
                continue
            log(title)
            part = fn()
            report["figures"].update(part["figures"])
            report["details"][key] = part["details"]
        if args.profile:
            log("statement-level breakdown (--profile)")
            report["details"]["micro"] = micro_breakdown(S)
    report["machine"]["loadavg_end"] = _load()
    report["wall_s"] = time.perf_counter() - T_START
    log(f"done in {report['wall_s']:.1f} s")
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
