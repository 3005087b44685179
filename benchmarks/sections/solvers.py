"""Section 2b, QP solvers: bench2's band QP and the saturating box QP with [mpc] solver =
proxsuite | piqp | daqp, against the bare solvers on the same vectors (issue 12, item 3).
"""

from __future__ import annotations

import math

import numpy as np

from harness import Setup, dist, figure, log, make_ctrl, med, no_gc, p99, pn, replay_step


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


def have_compiled_step(ctrl) -> bool:
    """Whether the compiled step is there (numba installed and a version that has it)."""
    try:
        from mbctl.simulate import numba_available
    except ImportError:
        return False
    from mbctl.mpc import MPCController

    return numba_available() and isinstance(ctrl, MPCController)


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
    compiled = have_compiled_step(ctrls["proxsuite"])
    if compiled:  # warm-up: compile or load the kernels
        replay_step(ctrls["proxsuite"], S.Qm, S.Ve, S.u0, 2, compiled=True)
    t_ctrl = {name: [] for name in ctrls}
    t_py = {name: [] for name in ctrls}
    t_bare = {name: [] for name in ctrls}
    ok_bare, x_bare = {}, {}
    with no_gc():
        for _ in range(reps):  # interleaved: each mbctl pass, then each bare pass
            for name, ctrl in ctrls.items():
                t_py[name].append(replay_step(ctrl, S.Qm, S.Ve, S.u0, W))
                if compiled:
                    t_ctrl[name].append(replay_step(ctrl, S.Qm, S.Ve, S.u0, W, compiled=True))
                t, ok, x = _bare_solver(name, ctrl, G, L, U, warm_start=band.warm_start)
                t_bare[name].append(t)
                ok_bare[name], x_bare[name] = ok, x
    t_py = {k: np.concatenate(v) for k, v in t_py.items()}
    t_ctrl = {k: np.concatenate(v) for k, v in t_ctrl.items()} if compiled else t_py
    t_bare = {k: np.concatenate(v) for k, v in t_bare.items()}
    every = [k for k in t_bare if ok_bare[k].all()]
    fastest = min(every, key=lambda k: med(t_bare[k])) if every else "piqp"
    best = min(t_ctrl, key=lambda k: med(t_ctrl[k]))
    ref = x_bare["proxsuite"]
    diffs = {k: float(np.max(np.abs(x_bare[k][ok_bare[k] & ok_bare["proxsuite"]] - ref[ok_bare[k] & ok_bare["proxsuite"]])))
             if (ok_bare[k] & ok_bare["proxsuite"]).any() else math.nan for k in t_bare}
    which = "the compiled step (numba kernels)" if compiled else "ctrl.step (numba not installed)"
    figs["bench2.mbctl_vs_fastest"] = figure(
        med(t_ctrl[fastest]) / med(t_bare[fastest]), "x",
        f"bench2 {which} with [mpc] solver = {fastest} / the fastest bare solver that solves every step "
        f"({fastest}), same QP vectors", p99=p99(t_ctrl[fastest]) / p99(t_bare[fastest]), op="<=", bound=1.5)
    figs["bench2.python_step_vs_fastest"] = figure(
        med(t_py[fastest]) / med(t_bare[fastest]), "x",
        f"bench2 ctrl.step (the numpy step) with [mpc] solver = {fastest} / the same bare solver")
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
