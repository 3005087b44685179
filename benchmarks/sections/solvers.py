"""Section 2b, QP solvers: bench2's band QP and the saturating box QP with [mpc] solver =
proxsuite | piqp | daqp, against the bare solvers on the same vectors (issue 12, item 3).
"""

from __future__ import annotations

import math

import numpy as np

from harness import Setup, dist, figure, log, make_ctrl, med, no_gc, p99, pn, repeat_until_steady, replay_step, us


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
    daqp | auto (the default), against the bare solvers on the same vectors (issue 12, item
    3); every pass interleaved, repeated until the per-pass ratio is steady (issue 19)."""
    import dataclasses
    import importlib.util

    from mbctl.mpc import QP_SOLVED, BandConfig, MPCConfig
    from mbctl.qp import resolve_solver

    have = {name: importlib.util.find_spec(name) is not None for name in ("piqp", "daqp")}
    if not all(have.values()):
        log("  solvers: piqp/daqp missing (pip install 'mbctl[solvers]'): section skipped")
        return {"figures": {}, "details": {"available": False, "note": "pip install 'mbctl[solvers]'"}}
    figs, details = {}, {"available": True, "auto_resolves_to": resolve_solver("auto")}
    names = ("proxsuite", "piqp", "daqp", "auto")
    bare_names = ("proxsuite", "piqp", "daqp")

    # bench2: Nc = 10, band rows on every horizon step (2 Np rows)
    W = 6 if quick else 120
    band = dataclasses.replace(BandConfig(), first_step=1, last_step=0, stride=1)
    ctrls = {name: make_ctrl("bench2", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, solver=name), bench2=band)
             for name in names}
    G, L, U = _record_qp(ctrls["proxsuite"], S, W)
    compiled = have_compiled_step(ctrls["proxsuite"])
    if compiled:  # warm-up: compile or load the kernels
        replay_step(ctrls["proxsuite"], S.Qm, S.Ve, S.u0, 2, compiled=True)
    t_ctrl = {name: [] for name in ctrls}
    t_py = {name: [] for name in ctrls}
    t_bare = {name: [] for name in bare_names}
    ok_bare, x_bare = {}, {}

    def rep_bench2():  # interleaved: each mbctl pass, then each bare pass
        with no_gc():
            for name, ctrl in ctrls.items():
                t_py[name].append(replay_step(ctrl, S.Qm, S.Ve, S.u0, W))
                if compiled:
                    t_ctrl[name].append(replay_step(ctrl, S.Qm, S.Ve, S.u0, W, compiled=True))
                if name in t_bare:
                    t, ok, x = _bare_solver(name, ctrl, G, L, U, warm_start=band.warm_start)
                    t_bare[name].append(t)
                    ok_bare[name], x_bare[name] = ok, x

    def last(tc, name):  # the figure on the last repetition
        return med(tc[name][-1]) / med(t_bare[_fastest(t_bare, ok_bare)][-1])

    tc_ref = t_ctrl if compiled else t_py
    steady = repeat_until_steady(rep_bench2, lambda: last(tc_ref, resolve_solver("auto")), quick=quick)
    log(f"  bench2 solvers: {steady['reps']} passes, spread {steady['spread']:.2f}, load {steady['load1']}")
    fastest = _fastest(t_bare, ok_bare)
    per_rep = {name: [med(a) / med(b) for a, b in zip(tc_ref[name], t_bare[fastest])] for name in names}
    t_py = {k: np.concatenate(v) for k, v in t_py.items()}
    t_ctrl = {k: np.concatenate(v) for k, v in t_ctrl.items()} if compiled else t_py
    t_barec = {k: np.concatenate(v) for k, v in t_bare.items()}
    best = min(t_ctrl, key=lambda k: med(t_ctrl[k]))
    ref = x_bare["proxsuite"]
    diffs = {k: float(np.max(np.abs(x_bare[k][ok_bare[k] & ok_bare["proxsuite"]] - ref[ok_bare[k] & ok_bare["proxsuite"]])))
             if (ok_bare[k] & ok_bare["proxsuite"]).any() else math.nan for k in t_barec}
    which = "the compiled step (numba kernels)" if compiled else "ctrl.step (numba not installed)"
    figs["bench2.mbctl_vs_fastest"] = figure(
        med(per_rep[fastest]), "x",
        f"bench2 {which} with [mpc] solver = {fastest} / the fastest bare solver that solves every step "
        f"({fastest}), same QP vectors; median of {steady['reps']} interleaved passes",
        p99=p99(t_ctrl[fastest]) / p99(t_barec[fastest]), op="<=", bound=1.5, steady=steady)
    figs["bench2.python_step_vs_fastest"] = figure(
        med(t_py[fastest]) / med(t_barec[fastest]), "x",
        f"bench2 ctrl.step (the numpy step) with [mpc] solver = {fastest} / the same bare solver")
    figs["bench2.mbctl_default_vs_fastest"] = figure(
        med(per_rep["auto"]), "x",
        f"bench2 {which} with the default solver (auto: {ctrls['auto'].qp.solver.name}) / the fastest bare "
        f"solver ({fastest})", op="<=", bound=3.0, steady=steady)
    figs["bench2.mbctl_proxsuite_vs_fastest"] = figure(
        med(per_rep["proxsuite"]), "x",
        f"bench2 {which} with solver = proxsuite (the default without the [solvers] extra) / the fastest bare "
        f"solver ({fastest})")
    figs["bench2.mbctl_proxsuite_vs_bare_proxsuite"] = figure(
        med(t_ctrl["proxsuite"]) / med(t_barec["proxsuite"]), "x",
        "bench2 with solver = proxsuite / bare ProxSuite on the same vectors")
    details["bench2"] = {
        "window_steps": W, "qp_steps": len(G), "fastest_solving_every_step": fastest, "fastest_mbctl": best,
        "mbctl_step": {k: dist(v) for k, v in t_ctrl.items()}, "bare": {k: dist(v) for k, v in t_barec.items()},
        "bare_solved_steps": {k: int(v.sum()) for k, v in ok_bare.items()},
        "mbctl_fallbacks": {k: int(np.sum(c.log.status[:W] == 2)) for k, c in ctrls.items()},
        "auto_backup_steps": int(getattr(ctrls["auto"].qp.solver, "backup_steps", 0)),
        "du_max_diff_vs_proxsuite_Nm": diffs, "per_pass_ratios": per_rep, "steady": steady,
    }

    # box: erd, Nc = 10, a box the move exceeds (|u| <= 0.03 N m); QP steps only
    n = min(S.n_steps, 300 if quick else 1500)
    ctrls = {name: make_ctrl("erd", S.lm, S.traj, n, MPCConfig(Nc=10, u_max=0.03, solver=name))
             for name in ("proxsuite", "daqp", "auto")}
    G, L, U = _record_qp(ctrls["proxsuite"], S, n)
    q_us = {k: [] for k in ctrls}
    q_py = {k: [] for k in ctrls}  # the numpy step's, for the details
    t_bare = {k: [] for k in ("proxsuite", "daqp")}

    def rep_box():
        with no_gc():
            for name, ctrl in ctrls.items():
                for sink, comp in ((q_py, False), (q_us, True)) if compiled else ((q_us, False),):
                    replay_step(ctrl, S.Qm, S.Ve, S.u0, n, compiled=comp)
                    solved = ctrl.log.status[:n] == QP_SOLVED
                    sink[name].append(np.array(ctrl.log.solve_us[:n][solved]) * 1e3)  # [ns]
                if name in t_bare:
                    t, ok, _ = _bare_solver(name, ctrl, G, L, U)
                    t_bare[name].append(t)

    steady = repeat_until_steady(rep_box, lambda: med(q_us["daqp"][-1]) / med(t_bare["daqp"][-1]), quick=quick)
    log(f"  box solvers: {steady['reps']} passes, spread {steady['spread']:.2f}, load {steady['load1']}")
    per_rep = {name: [med(a) / med(b) for a, b in zip(q_us[name], t_bare["daqp"])] for name in ctrls}
    q_usc = {k: np.concatenate(v) for k, v in q_us.items()}
    t_barec = {k: np.concatenate(v) for k, v in t_bare.items()}
    figs["box.mbctl_vs_daqp"] = figure(
        med(per_rep["daqp"]), "x",
        f"input-box QP step of erd (Nc=10, |u| <= 0.03 N m) with [mpc] solver = daqp (the timed QP part of "
        f"{which}) / bare DAQP update+solve on the same vectors; median of {steady['reps']} interleaved passes",
        p99=p99(q_usc["daqp"]) / p99(t_barec["daqp"]), op="<=", bound=2.0, steady=steady)
    figs["box.mbctl_default_vs_daqp"] = figure(
        med(per_rep["auto"]), "x",
        f"the same QP step with the default solver (auto: {ctrls['auto'].qp.solver.name}) / bare DAQP",
        op="<=", bound=2.0, steady=steady)
    figs["box.mbctl_proxsuite_vs_daqp"] = figure(
        med(per_rep["proxsuite"]), "x",
        "the same QP step with solver = proxsuite (the default without the [solvers] extra) / bare DAQP")
    details["box"] = {"steps": n, "qp_steps": len(G), "mbctl_qp_step": {k: dist(v) for k, v in q_usc.items()},
                      "mbctl_qp_step_numpy": {k: dist(np.concatenate(v)) for k, v in q_py.items() if v},
                      "bare": {k: dist(v) for k, v in t_barec.items()}, "per_pass_ratios": per_rep,
                      "steady": steady}
    details["proxsuite_options"] = proxsuite_options(S, quick)
    return {"figures": figs, "details": details}


def _fastest(t_bare, ok_bare) -> str:
    every = [k for k in t_bare if k in ok_bare and ok_bare[k].all()]
    return min(every, key=lambda k: med(np.concatenate(t_bare[k]))) if every else "proxsuite"


# ProxSuite's own options on these QPs (issue 19 item 4): initial guess, dense backend,
# tolerance and the duality-gap test, each against the exact optimum (DAQP, primal tolerance
# 1e-12), timed in interleaved passes.
_WARM, _NO = "WARM_START_WITH_PREVIOUS_RESULT", "NO_INITIAL_GUESS"
PROX_OPTIONS = (  # (initial guess, backend, eps_abs, duality-gap check)
    [(g, "Automatic", 1e-10, True) for g in (_WARM, _NO, "COLD_START_WITH_PREVIOUS_RESULT",
                                              "EQUALITY_CONSTRAINED_INITIAL_GUESS")]
    + [(g, backend, 1e-10, True) for backend in ("PrimalLDLT", "PrimalDualLDLT") for g in (_WARM, _NO)]
    + [(g, "Automatic", eps, gap) for eps, gap in ((1e-8, True), (1e-10, False)) for g in (_WARM, _NO)]
)


def _prox_pass(H, C, G, L, U, nU, guess, backend, eps, gap):
    import proxsuite

    n, m = C.shape[1], C.shape[0]
    qp = proxsuite.proxqp.dense.QP(n, 0, m, False, proxsuite.proxqp.dense.HessianType.Dense,
                                   getattr(proxsuite.proxqp.dense.DenseBackend, backend))
    st = qp.settings
    st.eps_abs, st.eps_rel, st.max_iter = eps, 0.0, 1000
    st.eps_primal_inf = st.eps_dual_inf = 1e-14
    st.check_duality_gap, st.eps_duality_gap_abs, st.eps_duality_gap_rel = gap, eps, 0.0
    qp.init(H, G[0], None, None, C, L[0], U[0])
    qp.solve()
    qp.settings.initial_guess = getattr(proxsuite.proxqp.InitialGuess, guess)
    solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    T, X, it, ok = np.empty(len(G), np.int64), np.empty((len(G), nU)), np.empty(len(G)), np.empty(len(G), bool)
    for k in range(len(G)):
        t0 = pn()
        qp.update(g=G[k], l=L[k], u=U[k], update_preconditioner=False)
        qp.solve()
        x = qp.results.x
        T[k] = pn() - t0
        X[k], it[k], ok[k] = x[:nU], qp.results.info.iter, qp.results.info.status == solved
    return T, X, it, ok


def proxsuite_options(S: Setup, quick: bool) -> dict:
    import dataclasses

    from mbctl.mpc import BandConfig, MPCConfig
    from sections.bench2 import _exact_optimum

    band = dataclasses.replace(BandConfig(), first_step=1, last_step=0, stride=1)
    problems = {
        "bench2_band": make_ctrl("bench2", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, solver="proxsuite"), bench2=band),
        "box_Nc10": make_ctrl("erd", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, u_max=0.03, solver="proxsuite")),
    }
    out = {}
    for label, ctrl in problems.items():
        W = 6 if quick else (120 if label == "bench2_band" else 1500)
        G, L, U = _record_qp(ctrl, S, W)
        if not G:
            continue
        if quick:
            G, L, U = G[:4], L[:4], U[:4]
        H, C, nU = np.array(ctrl.qp.H), np.array(ctrl.qp.C), ctrl.nU
        X, okx = _exact_optimum(H, C, G, L, U, nU)
        opts = PROX_OPTIONS[:2] if quick else PROX_OPTIONS
        times = {o: [] for o in opts}
        res = {}
        for _ in range(1 if quick else 3):
            for o in opts:
                T, Xo, it, ok = _prox_pass(H, C, G, L, U, nU, *o)
                times[o].append(T)
                res[o] = (Xo, it, ok)
        rows = []
        for o in opts:
            Xo, it, ok = res[o]
            both = ok & okx
            rows.append({"initial_guess": o[0], "backend": o[1], "eps_abs": o[2], "duality_gap_check": o[3],
                         "median_us": med(us(np.concatenate(times[o]))), "iterations_mean": float(np.mean(it)),
                         "solved": int(ok.sum()), "steps": len(G),
                         "max_du_vs_exact_Nm": float(np.max(np.abs(Xo[both] - X[both]))) if both.any() else math.nan})
        # mbctl's own ProxSuite setup (mbctl.qp.ProxSuiteSolver: warm start as the QP's
        # settings say, a step whose multipliers have the wrong sign solved again cold)
        T, ok, Xm = _bare_solver("proxsuite", ctrl, G, L, U, warm_start=ctrl.qp.settings.warm_start)
        both = ok & okx
        rows.append({"initial_guess": "mbctl ProxSuiteSolver", "backend": "Automatic",
                     "eps_abs": ctrl.qp.settings.eps_abs, "duality_gap_check": True, "median_us": med(us(T)),
                     "iterations_mean": math.nan, "solved": int(ok.sum()), "steps": len(G),
                     "max_du_vs_exact_Nm": float(np.max(np.abs(Xm[both] - X[both]))) if both.any() else math.nan})
        rows.sort(key=lambda r: r["median_us"])
        out[label] = {"exact_solved": int(okx.sum()), "rows": rows}
    return out
