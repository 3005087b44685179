"""Section 2, output-band QP (bench2, Nc = 10, 2 Np band rows): mbctl's step against cvxpy +
OSQP and a bare ProxSuite call on the same matrices; warm against cold; agreement of du.
"""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np

from harness import Setup, TS, dist, figure, log, make_ctrl, med, no_gc, p99, pn, replay_step, us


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


def _solver_pass(settings, H, C, init, G, L, U, nU, warm: bool):
    """mbctl's own ProxSuite solver (mbctl.qp.ProxSuiteSolver, as MPCQP sets it up) on the
    recorded QPs: warm (the previous result, mu_in set back to BAND_WARM_MU_IN at each
    update, WARM_CAP) or from no initial guess. (times [ns], iterations, solved, du) per step."""
    import dataclasses

    from mbctl.qp import ProxSuiteSolver

    sol = ProxSuiteSolver(H.shape[0], C.shape[0], dataclasses.replace(settings, name="proxsuite", warm_start=warm))
    g0, l0, u0 = init
    sol.init(H, g0, C, l0, u0)
    W = len(G)
    t, it, ok, x = np.empty(W, np.int64), np.empty(W, np.int64), np.empty(W, bool), np.empty((W, nU))
    for k in range(W):
        t0 = pn()
        ok[k] = sol.solve(G[k], L[k], U[k])
        t[k] = pn() - t0
        it[k] = sol.iterations
        x[k] = sol.x[:nU]
    return t, it, ok, x


def _shifted_pass(ctrl, H, C, init, G, L, U, nU, m, n_slack):
    """Bare ProxSuite from the previous plan shifted by one step (the usual MPC warm start:
    dU_{k+1|k} as the guess for dU_{k|k+1}, the last move zero; the box and band rows'
    multipliers shifted by one horizon step too, the last zero), passed as WARM_START.
    Mean iterations and solved steps."""
    import proxsuite

    IG = proxsuite.proxqp.InitialGuess
    qp = _bare_qp(ctrl, H, C, init, IG.NO_INITIAL_GUESS)
    n_in, n_out = ctrl.n_in, ctrl.n_out
    it, ok = [], []
    solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    x = z = None
    for k in range(len(G)):
        qp.update(g=G[k], l=L[k], u=U[k], update_preconditioner=False)
        if x is None:
            qp.solve()
        else:
            xs, zs = np.zeros_like(x), np.zeros_like(z)
            xs[: nU - n_in], xs[nU:] = x[n_in:nU], x[nU:]
            zs[: nU - n_in] = z[n_in:nU]
            for off in (nU, nU + m):  # band rows: horizon step i + 1 at k is step i at k + 1
                zs[off : off + m - n_out] = z[off + n_out : off + m]
            zs[nU + 2 * m :] = z[nU + 2 * m :]
            qp.solve(xs, None, zs)
        it.append(qp.results.info.iter)
        ok.append(qp.results.info.status == solved)
        x, z = np.array(qp.results.x), np.array(qp.results.z)
    return float(np.mean(it)), int(np.sum(ok))


def _box_iterations(S: Setup, warm: bool, quick: bool) -> float:
    """Mean ProxSuite iterations of erd with a saturating box, Nc = 3, closed loop."""
    from mbctl.mpc import QP_SOLVED, MPCConfig
    from mbctl.simulate import run_closed_loop

    n = min(S.n_steps, 300 if quick else 1500)
    ctrl = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(Nc=3, u_max=0.03, warm_start=warm, solver="proxsuite"))
    res = run_closed_loop(ctrl, S.robot, S.r, TS, n, S.q_init)
    solved = res.log.status == QP_SOLVED
    return float(np.mean(res.log.iterations[solved])) if solved.any() else math.nan


def _exact_optimum(H, C, G, L, U, nU):
    """The optimum of each recorded QP by DAQP (dual active set: exact to round-off once it
    reports success, from a fresh start per problem, primal tolerance 1e-12 instead of its
    default 1e-6); (du, solved) per step."""
    import daqp

    X, ok = np.full((len(G), nU), np.nan), np.zeros(len(G), bool)
    sense = np.zeros(C.shape[0], np.int32)
    for k in range(len(G)):
        x, _f, flag, _info = daqp.solve(np.array(H), G[k].copy(), np.array(C), U[k].copy(), L[k].copy(),
                                        sense.copy(), primal_tol=1e-12)
        if flag > 0 and np.all(np.isfinite(x)):
            X[k], ok[k] = x[:nU], True
    return X, ok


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
    ctrl = make_ctrl("bench2", S.lm, S.traj, n, MPCConfig(Nc=10, solver="proxsuite"), bench2=band_cfg)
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
        # mbctl's ProxSuite solver warm (bench2.warm_start = true) and cold (the default
        # false), alternated: the figure bench2.warm_vs_cold_iterations
        sw, sc = {"t": [], "it": None}, {"t": [], "it": None}
        for rep in range(reps):
            for warm_start, acc in ((True, sw), (False, sc)):
                t_s, it_s, ok_s, x_s = _solver_pass(ctrl.qp.settings, H, C, init, G, L, U, nU, warm_start)
                acc["t"].append(t_s)
                acc["it"], acc["ok"], acc["x"] = it_s, ok_s, x_s
        shifted_it, shifted_ok = _shifted_pass(ctrl, H, C, init, G, L, U, nU, m, n_slack)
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
    # The exact optimum from an active-set solver (DAQP, where it reports success) on every
    # recorded step, to tell which side of the cvxpy comparison is off (issue 19 item 5):
    # OSQP at cvxpy's defaults (eps_abs = eps_rel = 1e-5) stops 5e-3..9e-3 N m from it,
    # mbctl within 1e-20; OSQP at eps 1e-9 does not converge on this QP (status
    # user_limit after 200 000 iterations, objective 1.0 against the optimum's -2e-10).
    x_exact, ok_exact = _exact_optimum(H, C, G, L, U, nU)
    opt = np.array([st == "optimal" for st in st_cvx])
    dc = np.abs(du_m[:Wc] - x_cvx).max(axis=1)
    both_c = (status[:Wc] == QP_SOLVED) & opt
    compared_on = "both optimal"
    if not both_c.any():  # (tiny windows) compare wherever OSQP returned something
        both_c = (status[:Wc] == QP_SOLVED) & np.isfinite(dc)
        compared_on = "OSQP returned a point (none optimal)"
    diff_cvx = float(np.max(dc[both_c])) if both_c.any() else math.nan
    both_e = (status == QP_SOLVED) & ok_exact
    diff_exact = float(np.max(np.abs(du_m[both_e] - x_exact[both_e]))) if both_e.any() else math.nan
    ex_c = ok_exact[:Wc] & both_c
    cvx_defaults_vs_exact = float(np.max(np.abs(x_cvx[ex_c] - x_exact[:Wc][ex_c]))) if ex_c.any() else math.nan
    # mbctl may differ from cvxpy by cvxpy's own error and no more (the bound was 1e-3, below
    # OSQP's default accuracy on this QP)
    tol_cvx = cvx_defaults_vs_exact + 1e-6 if math.isfinite(cvx_defaults_vs_exact) else 1e-3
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
            float(np.mean(sw["it"])) / max(float(np.mean(sc["it"])), 1e-12), "x",
            "mean iterations of mbctl's ProxSuite solver on the band QP, warm (bench2.warm_start = true: the "
            "previous result, mu_in set back, a capped solve) / no initial guess", op="<", bound=1.0),
        "bench2.warm_vs_cold_solver_time": figure(
            med(np.concatenate(sw["t"])) / med(np.concatenate(sc["t"])), "x",
            "mbctl's ProxSuite solver on the band QP, time warm / no initial guess, alternated passes",
            p99=p99(np.concatenate(sw["t"])) / p99(np.concatenate(sc["t"]))),
        "bench2.bare_carried_warm_vs_cold_iterations": figure(
            float(np.mean(it_w)) / max(float(np.mean(it_c)), 1e-12), "x",
            "mean iterations of bare ProxSuite, WARM_START_WITH_PREVIOUS_RESULT (its mu carried from the last "
            "solve) / NO_INITIAL_GUESS (the old definition of warm_vs_cold_iterations)"),
        "bench2.shifted_warm_vs_cold_iterations": figure(
            shifted_it / max(float(np.mean(it_c)), 1e-12), "x",
            "mean iterations of bare ProxSuite from the previous plan shifted one step (x and multipliers, "
            "WARM_START) / NO_INITIAL_GUESS"),
        "bench2.du_max_diff_warm_vs_cold": figure(
            float(np.max(np.abs(sw["x"][sw["ok"] & sc["ok"]] - sc["x"][sw["ok"] & sc["ok"]])))
            if (sw["ok"] & sc["ok"]).any() else math.nan, "N m",
            "max |du warm - du cold| of mbctl's ProxSuite solver where both solved", op="<=", bound=1e-9),
        "bench2.mbctl_vs_warm_iterations": figure(
            float(np.mean(iters_mbctl)) / max(float(np.mean(it_w)), 1e-12), "x",
            "mean iterations, mbctl as it runs / bare ProxSuite warm-started from the previous result"),
        "bench2.warm_vs_cold_time": figure(
            med(tb[-W:]) / med(tc), "x", "bare ProxSuite time, warm start / no initial guess",
            p99=p99(tb[-W:]) / p99(tc)),
        "bench2.du_max_diff_proxsuite": figure(
            diff_bare, "N m", "max |du mbctl - du bare ProxSuite| where both solved", op="<=", bound=1e-6),
        "bench2.du_max_diff_cvxpy": figure(
            diff_cvx, "N m", "max |du mbctl - du cvxpy/OSQP at its defaults| where both report optimal; bound: "
            "OSQP's own distance from the exact optimum (bench2.cvxpy_defaults_vs_exact) + 1e-6",
            op="<=", bound=tol_cvx),
        "bench2.du_max_diff_exact": figure(
            diff_exact, "N m", "max |du mbctl - the exact optimum (DAQP, an active-set solver, primal tolerance "
            "1e-12)| where both solved", op="<=", bound=1e-6),
        "bench2.cvxpy_defaults_vs_exact": figure(
            cvx_defaults_vs_exact, "N m", "max |du cvxpy/OSQP at its defaults - the exact optimum (DAQP)|"),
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
        "exact_solved_steps": int(ok_exact.sum()),
        "mbctl_status": {"qp_solved": int(np.sum(status == QP_SOLVED)), "fallback": int(np.sum(status == 2))},
        "mbctl_iterations_mean": float(np.mean(iters_mbctl)),
        "mbctl_iterations_equal_bare_started_like_mbctl": bool(np.array_equal(iters_mbctl, it_as)),
        "paired": {"mbctl": dist(tp_m), "bare": dist(tp_b)},
        "box_iterations_mean": {"warm": it_box[True], "cold": it_box[False]},
        "solver_warm_cold": {"iterations_mean": {"warm": float(np.mean(sw["it"])), "cold": float(np.mean(sc["it"])),
                                                 "shifted_bare": shifted_it},
                             "iterations_max": {"warm": int(np.max(sw["it"])), "cold": int(np.max(sc["it"]))},
                             "solved": {"warm": int(sw["ok"].sum()), "cold": int(sc["ok"].sum()),
                                        "shifted_bare": shifted_ok},
                             "time": {"warm": dist(np.concatenate(sw["t"])), "cold": dist(np.concatenate(sc["t"]))}},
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
