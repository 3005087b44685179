"""The QP as public data (mbctl.qp): read-only views, the solvers' agreement with ProxSuite
on the very problems a closed loop builds, and the fallback when a solver fails."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from mbctl.controllers import ControllerContext, make_controller
from mbctl.linear import linearize
from mbctl.mpc import FALLBACK, QP_SOLVED, BandConfig, MPCConfig
from mbctl.qp import SOLVERS, SolverSettings
from mbctl.robot import Robot
from mbctl.simulate import run_closed_loop
from mbctl.trajectories import Quintic

ROOT = Path(__file__).resolve().parents[1]
TOL_NM = 1e-6  # agreement of du between solvers [N m]


@pytest.fixture(scope="module")
def lm():
    return linearize(Robot.load(ROOT / "robots" / "twolink.urdf"), ts=0.001)


def _problems(lm, name, n, mpc, **sections):
    """The QP of every step of a closed loop (ProxSuite, from scratch each step)."""
    tr = Quintic()
    ctrl = make_controller(name, ControllerContext(lm, tr, n, mpc=mpc, **sections))
    r = tr.sample(np.arange(n) * 0.001)[0]
    q0 = lm.robot.pose_for_output(r[0])
    seen = []
    solve = ctrl.qp.solve

    def recording_solve():
        ok = solve()
        seen.append((ctrl.qp.problem(), np.array(ctrl.qp.dU), ok))
        return ok

    ctrl.qp.solve = recording_solve
    run_closed_loop(ctrl, lm.robot, r, 0.001, n, q0)
    return ctrl, seen


def test_the_qp_views_are_read_only_and_match_the_prediction(lm):
    ctrl = make_controller("erd", ControllerContext(lm, Quintic(), 20, mpc=MPCConfig(Nc=3, fast_path=False)))
    qp = ctrl.qp
    for a in (qp.H, qp.g, qp.C, qp.l, qp.u):
        with pytest.raises(ValueError):
            a[0] = 1.0
    np.testing.assert_allclose(qp.H * qp.scale, ctrl.pred.H, rtol=1e-14)
    np.testing.assert_array_equal(qp.C, np.kron(np.tril(np.ones((3, 3))), np.eye(1)))
    assert qp.A is qp.C


def _exact_box_solution(H, g, C, l, u):
    """The exact minimiser of 1/2 z'Hz + g'z s.t. l <= C z <= u for a few rows, by
    enumerating the active sets and keeping the one that meets the KKT conditions."""
    import itertools

    m, n = C.shape
    for states in itertools.product((0, -1, 1), repeat=m):  # free, at l, at u
        act = [i for i, st in enumerate(states) if st]
        A = C[act]
        b = np.array([l[i] if states[i] < 0 else u[i] for i in act])
        K = np.block([[H, A.T], [A, np.zeros((len(act), len(act)))]])
        sol = np.linalg.solve(K, np.concatenate([-g, b]))
        z, lam = sol[:n], sol[n:]  # H z + g + A' lam = 0
        feasible = np.all(C @ z >= l - 1e-12) and np.all(C @ z <= u + 1e-12)
        signs = all((lam[j] <= 1e-14 if states[i] < 0 else lam[j] >= -1e-14) for j, i in enumerate(act))
        if feasible and signs:
            return z
    raise AssertionError("no active set meets the KKT conditions")


def _require(solver: str) -> None:
    """The test extra (mbctl[test]) carries every solver: a missing one is a broken test
    environment, not a reason to skip (issue 11: no test may skip a regression)."""
    if importlib.util.find_spec(solver) is None:
        pytest.fail(f"{solver} is not installed; install the test extra: pip install -e '.[test]'")


@pytest.mark.parametrize("solver", ["proxsuite", "piqp", "daqp"])
def test_box_qp_solvers_agree_with_the_exact_solution(lm, solver):
    """On the saturating input-box QP (Nc = 3) of a closed loop, every solver's du equals
    the exact active-set solution to 1e-6 N m, at eps_abs = 1e-14. (At the default
    eps_abs = 1e-10, ProxSuite and PIQP stop up to 6.6e-5 N m off on these steps: the
    gradient is of the order of the tolerance; DAQP is exact.)"""
    _require(solver)
    ctrl, seen = _problems(lm, "erd", 600, MPCConfig(Nc=3, u_max=0.03, warm_start=False))
    assert len(seen) > 50
    H, C = np.array(ctrl.qp.H), np.array(ctrl.qp.C)
    other = SOLVERS[solver](ctrl.qp.nz, C.shape[0], SolverSettings(solver, eps_abs=1e-14, warm_start=False))
    other.init(H, seen[0][0]["g"], C, seen[0][0]["l"], seen[0][0]["u"])
    worst = 0.0
    for prob, _du, _ok in seen:
        other.reset()
        assert other.solve(prob["g"], prob["l"], prob["u"])
        exact = _exact_box_solution(H, prob["g"], C, prob["l"], prob["u"])
        worst = max(worst, float(np.max(np.abs(other.x[: ctrl.nU] - exact))))
    assert worst <= TOL_NM, f"{solver}: {worst:.2e} N m off"


def _certified_optimum(H, g, C, l, u, tol=1e-9):
    """The exact minimiser, certified by the KKT conditions: DAQP (primal tolerance 1e-12)
    proposes an active set, numpy solves its equality-constrained KKT system, and the point
    is kept only when it is feasible and every multiplier pushes from its bound's side."""
    import daqp

    x, _f, flag, _ = daqp.solve(np.array(H), g.copy(), np.array(C), u.copy(), l.copy(),
                                np.zeros(C.shape[0], np.int32), primal_tol=1e-12)
    assert flag > 0
    c = C @ x
    at_u, at_l = np.abs(c - u) <= tol, np.abs(c - l) <= tol
    act = np.where(at_u | at_l)[0]
    A, b = C[act], np.where(at_u[act], u[act], l[act])
    n = H.shape[0]
    K = np.block([[H, A.T], [A, np.zeros((act.size, act.size))]])
    sol = np.linalg.solve(K, np.concatenate([-g, b]))
    z, lam = sol[:n], sol[n:]  # H z + g + A' lam = 0: lam > 0 pushes down from u
    assert np.all(C @ z >= l - 1e-12) and np.all(C @ z <= u + 1e-12)
    assert np.all(lam[at_u[act]] >= -1e-12) and np.all(lam[at_l[act] & ~at_u[act]] <= 1e-12)
    return z


def test_proxsuite_warm_started_box_steps_are_the_certified_optimum(lm):
    """The default ProxSuite setup (warm start, eps_abs 1e-10) on the box QP of erd with
    Nc = 10 and |u| <= 0.03 N m, in its own closed loop: every solved step's du equals the
    KKT-certified optimum to 1e-6 N m. A warm start used to stop at a wrong active set (a
    row held at its upper bound by a negative multiplier), 2.7e-4 N m off, reported solved;
    such a step is now solved again from no initial guess (ProxSuiteSolver._signs_ok)."""
    ctrl, seen = _problems(lm, "erd", 2500, MPCConfig(Nc=10, u_max=0.03, solver="proxsuite"))
    assert len(seen) > 2000
    H, C = np.array(ctrl.qp.H), np.array(ctrl.qp.C)
    worst = max(float(np.max(np.abs(du - _certified_optimum(H, p["g"], C, p["l"], p["u"])[: ctrl.nU])))
                for p, du, ok in seen if ok)
    assert worst <= TOL_NM, f"{worst:.2e} N m off the certified optimum"


def test_proxsuite_warm_started_band_steps_are_the_cold_solution_in_fewer_iterations(lm):
    """bench2's band QP with rows on every horizon step (Nc = 10, 220 rows), as its own
    closed loop builds it, solved in order warm (the previous result, ProxSuite's mu_in set
    back at each update: ProxSuiteSolver.WARM_MU_IN) and from no initial guess: every step
    solved both ways, du the same to 1e-9 N m, and fewer iterations warm. With ProxSuite's
    mu carried from the previous solve (its own WARM_START_WITH_PREVIOUS_RESULT) a warm start
    took 4 times the iterations of a cold one, one step 3000."""
    import dataclasses

    band = BandConfig(first_step=1, warm_start=False)
    ctrl, seen = _problems(lm, "bench2", 150, MPCConfig(Nc=10, solver="proxsuite"), bench2=band)
    assert len(seen) == 150
    H, C = np.array(ctrl.qp.H), np.array(ctrl.qp.C)
    out = {}
    for warm in (True, False):
        s = SOLVERS["proxsuite"](ctrl.qp.nz, C.shape[0], dataclasses.replace(ctrl.qp.settings, warm_start=warm))
        s.init(H, seen[0][0]["g"], C, seen[0][0]["l"], seen[0][0]["u"])
        oks, its, xs = [], [], []
        for prob, _du, _ok in seen:
            oks.append(s.solve(prob["g"], prob["l"], prob["u"]))
            its.append(s.iterations)
            xs.append(np.array(s.x[: ctrl.nU]))
        out[warm] = (np.array(oks), np.array(its), np.array(xs))
    assert out[True][0].all() and out[False][0].all()
    worst = float(np.max(np.abs(out[True][2] - out[False][2])))
    assert worst <= 1e-9, f"warm and cold du differ by {worst:.2e} N m"
    assert out[True][1].mean() < out[False][1].mean(), (out[True][1].mean(), out[False][1].mean())


@pytest.mark.parametrize("solver", ["piqp", "daqp"])
def test_band_qp_solvers_agree_with_proxsuite(lm, solver):
    """bench2's soft-band QP: where both solve, du agrees with ProxSuite to 1e-6 N m. PIQP
    solves every step; DAQP cycles on some (those steps fall back in a run)."""
    _require(solver)
    ctrl, seen = _problems(lm, "bench2", 150, MPCConfig(), bench2=BandConfig())
    assert len(seen) > 50
    other = SOLVERS[solver](ctrl.qp.nz, ctrl.qp.C.shape[0], SolverSettings(solver, warm_start=False))
    other.init(ctrl.qp.H, seen[0][0]["g"], ctrl.qp.C, seen[0][0]["l"], seen[0][0]["u"])
    compared, worst = 0, 0.0
    for prob, du_prox, ok in seen:
        other.reset()
        if ok and other.solve(prob["g"], prob["l"], prob["u"]):
            worst = max(worst, float(np.max(np.abs(other.x[: ctrl.nU] - du_prox))))
            compared += 1
    assert compared >= (len(seen) if solver == "piqp" else 0.5 * len(seen))
    assert worst <= TOL_NM, f"{solver} differs from ProxSuite by {worst:.2e} N m"


@pytest.mark.parametrize("solver", ["proxsuite", "piqp", "daqp"])
def test_a_failing_solver_hands_the_step_to_the_fallback(lm, solver):
    """max_iter = 1 makes every solve fail: each step falls back to the unconstrained
    optimum clipped to the box, and is counted."""
    _require(solver)
    limit = 0.03
    tr = Quintic()
    n = 400
    mpc = MPCConfig(Nc=3, u_max=limit, max_iter=1, solver=solver)
    ctrl = make_controller("erd", ControllerContext(lm, tr, n, mpc=mpc))
    r = tr.sample(np.arange(n) * 0.001)[0]
    res = run_closed_loop(ctrl, lm.robot, r, 0.001, n, lm.robot.pose_for_output(r[0]))
    fell = res.log.status == FALLBACK
    assert fell.sum() > 20 and not np.any(res.log.status == QP_SOLVED)
    assert res.metrics["fallbacks"] == int(fell.sum()) == ctrl.qp.failures  # each failure counted once
    assert np.all(np.abs(res.u_cmd) <= limit + 1e-12)  # the clip holds the box
    assert np.sum(np.abs(res.u_cmd) >= limit - 1e-12) > 20  # and it was the clip that acted


def test_an_unknown_solver_lists_the_valid_ones():
    from mbctl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"mpc.solver = 'nope'; expected one of auto, daqp, piqp, proxsuite"):
        MPCConfig(solver="nope")


@pytest.mark.parametrize("warm_start", [True, False])
def test_proxsuite_box_steps_are_the_exact_clip(warm_start):
    """With Nc = 1 the box QP is a scalar one: its solution is the unconstrained optimum
    clipped to the box. ProxSuite used to stop on its residuals with a wrong active set
    (up to 5e-3 N m off, reported solved); the duality-gap test catches that."""
    from mbctl.study import controller_context, load_study, prepare, simulate

    over = {"mpc.u_max": 0.03, "study.controllers": ["erd"], "study.duration": 1.2, "study.kernels": "python",
            "mpc.warm_start": warm_start}
    config = load_study(ROOT / "studies" / "paper_fig2.toml", over)
    run = simulate(config, ["erd"])[0]["erd"]
    ctrl = make_controller("erd", controller_context(config, prepare(config, None)))
    n = len(run.t)
    ctrl.reset(run.q_meas[0], run.v_est[0], u_prev=run.tau[0], n_steps=n)
    worst, qp_steps = 0.0, 0
    for k in range(n):
        u_prev = float(ctrl.u_prev[0])
        ctrl.step(k, run.q_meas[k], run.v_est[k])
        if ctrl.log.status[k] == QP_SOLVED:
            qp_steps += 1
            du_star = float((ctrl._neg_K_x @ ctrl.x + ctrl._KzZ[k])[0])
            exact = min(max(u_prev + du_star, -0.03), 0.03) - u_prev
            worst = max(worst, abs(float(ctrl.dU[0]) - exact))
    assert qp_steps > 500  # the box binds for much of the move
    assert worst < TOL_NM


# ------------------------------------------------- the problem data, against the docstring's
# The QP built straight from small hand-made matrices (no controller, no arm): the rows, the
# bounds and the gradient are checked against the formulas of mbctl/qp.py's docstring, written
# out here independently, and the solution against the exact active-set minimiser.
def _spd(rng, n):
    M = rng.standard_normal((n, n))
    return M @ M.T + n * np.eye(n)


def test_two_input_box_rows_bounds_and_gradient_are_eq_8():
    """Two inputs, Nc = 3: u(k-1) differs per input, so the box of each input is its own."""
    from mbctl.qp import MPCQP

    rng = np.random.default_rng(3)
    n_in, Nc, nx, steps = 2, 3, 4, 6
    H_dU = _spd(rng, n_in * Nc)
    G_x = rng.standard_normal((n_in * Nc, nx))
    GzZ = rng.standard_normal((steps, n_in * Nc))
    u_min, u_max = np.array([-1.0, -0.5]), np.array([2.0, 0.7])
    qp = MPCQP(H_dU, G_x, GzZ, u_min, u_max, Nc, solver=SolverSettings(eps_abs=1e-13, warm_start=False))
    x, u_prev, k = 40.0 * rng.standard_normal(nx), np.array([0.3, -0.2]), 4
    qp.reset()  # ProxSuite must be reset (solved once) before its first update
    qp.update(k, x, u_prev)
    scale = np.max(np.diag(H_dU))
    L = np.kron(np.tril(np.ones((Nc, Nc))), np.eye(n_in))  # u(k+j) = u(k-1) + sum_{i<=j} du(k+i)
    np.testing.assert_allclose(qp.H, H_dU / scale, rtol=1e-15)
    np.testing.assert_array_equal(qp.C, L)
    np.testing.assert_allclose(qp.g, (G_x @ x + GzZ[k]) / scale, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(qp.l, np.tile(u_min - u_prev, Nc), rtol=0, atol=1e-15)
    np.testing.assert_allclose(qp.u, np.tile(u_max - u_prev, Nc), rtol=0, atol=1e-15)
    copy = qp.problem()  # a copy of the same problem, for replays
    assert set(copy) == {"H", "g", "C", "l", "u"}
    for key in copy:
        np.testing.assert_array_equal(copy[key], getattr(qp, key))
        assert not np.shares_memory(copy[key], getattr(qp, key))
    assert qp.solve() and qp.failures == 0
    exact = _exact_box_solution(H_dU, G_x @ x + GzZ[k], L, qp.l, qp.u)
    u_plan = u_prev + (L @ exact).reshape(Nc, n_in)
    assert np.any(np.isclose(u_plan, u_min) | np.isclose(u_plan, u_max))  # the box binds
    np.testing.assert_allclose(qp.dU, exact, atol=1e-7)


def _band_qp(slack: str, band: float, rng_seed: int = 5):
    from mbctl.qp import MPCQP, BandRows

    rng = np.random.default_rng(rng_seed)
    Nc, nx, steps, m = 2, 3, 4, 3
    H_dU = _spd(rng, Nc)
    G_x, GzZ = rng.standard_normal((Nc, nx)), rng.standard_normal((steps, Nc))
    rows = BandRows(rows=np.array([2, 4, 6]), Phi=rng.standard_normal((m, Nc)), F=rng.standard_normal((m, nx)),
                    NZ=0.05 * rng.standard_normal((steps, m)), band=band, slack=slack, penalty=50.0,
                    slack_weight=1e-4)
    qp = MPCQP(H_dU, G_x, GzZ, np.array([-5.0]), np.array([5.0]), Nc, band=rows,
               solver=SolverSettings(eps_abs=1e-12, warm_start=False))
    return qp, rows, 0.05 * rng.standard_normal(nx), H_dU


@pytest.mark.parametrize("slack", ["single", "per_row"])
def test_band_rows_are_the_soft_band_in_band_units(slack):
    qp, b, x, H_dU = _band_qp(slack, band=0.01)
    k, u_prev = 2, np.array([0.4])
    qp.update(k, x, u_prev)
    m, Nc = b.rows.size, 2
    n_s = 1 if slack == "single" else m
    assert qp.n_slack == n_s and qp.nz == Nc + n_s
    sigma = 1.0 / b.band
    smap = np.ones((m, 1)) if slack == "single" else np.eye(m)
    L = np.tril(np.ones((Nc, Nc)))
    C = np.block([[L, np.zeros((Nc, n_s))], [sigma * b.Phi, sigma * smap], [sigma * b.Phi, -sigma * smap],
                  [np.zeros((n_s, Nc)), np.eye(n_s)]])
    np.testing.assert_allclose(qp.C, C, rtol=1e-15)
    e_free = b.NZ[k] - b.F @ x  # [m]
    np.testing.assert_allclose(qp.l[Nc:], np.concatenate([sigma * (e_free - b.band), np.full(m, -np.inf),
                                                          np.zeros(n_s)]), rtol=1e-12)
    np.testing.assert_allclose(qp.u[Nc:], np.concatenate([np.full(m, np.inf), sigma * (e_free + b.band),
                                                          np.full(n_s, np.inf)]), rtol=1e-12)
    np.testing.assert_allclose(qp.l[:Nc], -5.0 - 0.4, rtol=0, atol=1e-15)
    np.testing.assert_allclose(qp.H[Nc:, Nc:], b.slack_weight * np.eye(n_s), rtol=1e-15)
    np.testing.assert_allclose(qp.g[Nc:], b.penalty, rtol=1e-15)
    np.testing.assert_allclose(qp.H[:Nc, :Nc], H_dU / np.max(np.diag(H_dU)), rtol=1e-15)


@pytest.mark.parametrize("slack", ["single", "per_row"])
def test_the_band_holds_in_metres_and_slack_and_band_active_report_the_solution(slack):
    """A tight band (1 mm, the free error is ~ 5 cm): the band binds, relaxed by the slack;
    a wide band (1 m): it does not bind and the slack is 0."""
    qp, b, x, _ = _band_qp(slack, band=0.001)
    k = 1
    qp.reset()
    qp.update(k, x, np.array([0.0]))
    assert qp.solve()
    z = np.array(qp.z)
    dU, s = z[:2], z[2:]
    e = (b.NZ[k] - b.F @ x) - b.Phi @ dU  # the error left on the band rows [m]
    s_rows = np.full(b.rows.size, s[0]) if slack == "single" else s
    assert np.all(np.abs(e) <= b.band + s_rows + 1e-9)  # |e| <= band + s on every row
    assert np.all(s >= -1e-9) and s.max() > 1e-3  # the 1 mm band is relaxed
    assert qp.slack() == pytest.approx(s.max(), abs=1e-12)
    assert np.isclose(np.abs(e), b.band + s_rows, atol=1e-7).any()  # a row sits on its relaxed band
    assert qp.band_active()
    wide, b2, x2, _ = _band_qp(slack, band=1.0)
    wide.reset()
    wide.update(k, x2, np.array([0.0]))
    assert wide.solve()
    e2 = (b2.NZ[k] - b2.F @ x2) - b2.Phi @ np.array(wide.dU)
    assert np.all(np.abs(e2) < 0.5)  # far inside the band
    assert wide.slack() == pytest.approx(0.0, abs=1e-8) and not wide.band_active()


def test_a_qp_without_a_band_reports_no_slack_and_no_active_band(lm):
    ctrl = make_controller("std", ControllerContext(lm, Quintic(), 20, mpc=MPCConfig(Nc=3, fast_path=False)))
    ctrl.qp.reset()  # ProxSuite must be reset (solved once) before its first update
    ctrl.qp.update(0, np.zeros(ctrl.vf.n_aug), np.zeros(1))
    assert ctrl.qp.solve()
    assert ctrl.qp.slack() == 0.0 and ctrl.qp.band_active() is False


def test_an_unknown_solver_name_given_to_the_qp_itself_lists_the_valid_ones():
    from mbctl.errors import ConfigError
    from mbctl.qp import MPCQP

    with pytest.raises(ConfigError, match=r"mpc.solver = 'nope'; expected one of auto, daqp, piqp, proxsuite"):
        MPCQP(np.eye(2), np.zeros((2, 1)), np.zeros((3, 2)), np.array([-1.0]), np.array([1.0]), 2,
              solver=SolverSettings("nope"))


# ------------------------------------------------------- the solvers in a closed loop
@pytest.mark.parametrize("warm_start", [True, False], ids=["warm", "cold"])
@pytest.mark.parametrize("solver", ["piqp", "daqp"])
def test_every_solver_runs_the_saturating_closed_loop_as_proxsuite_does(lm, solver, warm_start):
    """The solvers' own per-step path (PIQP: set up once, then update; DAQP: update, warm or
    not), not a fresh set-up per step: the same closed loop as ProxSuite's to 1e-6 N m. At
    eps_abs = 1e-13 (at the default 1e-10, PIQP ends up to 1.4e-5 N m off in this loop)."""
    _require(solver)
    tr, n = Quintic(), 300
    r = tr.sample(np.arange(n) * 0.001)[0]
    runs = {}
    for name in ("proxsuite", solver):
        mpc = MPCConfig(Nc=3, u_max=0.03, solver=name, warm_start=warm_start, eps_abs=1e-13)
        ctrl = make_controller("erd", ControllerContext(lm, tr, n, mpc=mpc))
        runs[name] = run_closed_loop(ctrl, lm.robot, r, 0.001, n, lm.robot.pose_for_output(r[0]))
        assert ctrl.qp.failures == int(np.sum(runs[name].log.status == FALLBACK))
    ref, res = runs["proxsuite"], runs[solver]
    assert np.sum(res.log.status == QP_SOLVED) > 50 and not np.any(res.log.status == FALLBACK)
    np.testing.assert_allclose(res.u_cmd, ref.u_cmd, rtol=0, atol=1e-6)


def test_a_relinearised_qp_follows_its_schedule_as_the_fast_path_does(lm):
    """mpc.relinearize_every: the QP loads each segment's H and state gain when the segment
    starts; with an inactive box it must give the fast path's (unconstrained) moves."""
    tr, n = Quintic(start=-0.137, stop=0.137, move_time=0.15, rest_time=0.0), 120
    r = tr.sample(np.arange(n) * 0.001)[0]
    runs, ctrls = {}, {}
    for fast in (True, False):
        # a small R, so that H is Phi' W Phi's, which moves with the pose (0.5 % between
        # segments; at R = 30 H is R's to 1e-7 and a QP that never reloads H would pass);
        # a wide box (|u| stays under 5 N m), so that the QP's optimum is the fast path's
        mpc = MPCConfig(Np=60, R=1e-3, u_max=100.0, relinearize_every=20, fast_path=fast)
        ctrls[fast] = make_controller("erd", ControllerContext(lm, tr, n, mpc=mpc))
        runs[fast] = run_closed_loop(ctrls[fast], lm.robot, r, 0.001, n, lm.robot.pose_for_output(r[0]))
    gains = np.array([g.K_x[0] for g in ctrls[True].linear_feedback().frozen])
    assert len(gains) >= 3 and np.ptp(gains, axis=0).max() > 1e-3 * np.abs(gains).max()  # the segments differ
    assert np.all(runs[False].log.status == QP_SOLVED) and not np.any(runs[True].log.status == QP_SOLVED)
    np.testing.assert_allclose(runs[False].u_cmd, runs[True].u_cmd, rtol=1e-6, atol=1e-9)
    # a second run of the same controller starts again from the first segment
    again = run_closed_loop(ctrls[False], lm.robot, r, 0.001, n, lm.robot.pose_for_output(r[0]))
    np.testing.assert_allclose(again.u_cmd, runs[False].u_cmd, rtol=0, atol=1e-9)


def test_a_qp_with_a_band_takes_no_schedule():
    from mbctl.errors import ConfigError

    qp, *_ = _band_qp("single", band=0.01)
    with pytest.raises(ConfigError, match="takes no model schedule"):
        qp.schedule(np.zeros(1, int), 10, [np.eye(2)], [np.zeros((2, 3))])


def test_band_active_when_the_optimum_is_pushed_onto_the_band_from_inside():
    """The free error is inside a 20 cm band (every band row's l < 0 < u), and the gradient
    alone pushes the unconstrained optimum out of it: the solution sits on the band, and
    band_active() must see it from the solution, not from the bounds."""
    qp, b, _x, H_dU = _band_qp("single", band=0.2)
    k, x = 3, np.zeros(3)  # x = 0: e_free = N z(k) only (5 cm scale)
    qp.reset()
    qp.update(k, x, np.array([0.0]))
    m = b.rows.size
    l_band, u_band = np.array(qp.l[2:2 + m]), np.array(qp.u[2 + m:2 + 2 * m])
    assert np.all(l_band < 0) and np.all(u_band > 0)  # dU = 0 lies inside the band
    free = np.linalg.solve(H_dU, -np.array(qp.g[:2]) * np.max(np.diag(H_dU)))  # the unconstrained dU
    e_free = b.NZ[k]
    assert np.any(np.abs(e_free - b.Phi @ free) > b.band)  # ... and leaves it
    assert qp.solve()
    e = e_free - b.Phi @ np.array(qp.dU)
    assert np.all(np.abs(e) <= b.band + qp.slack() + 1e-9)
    assert np.isclose(np.abs(e), b.band + qp.slack(), atol=1e-7).any()
    assert qp.band_active()


_SOLVE_BEFORE_RESET = """
import numpy as np
from mbctl.controllers import ControllerContext, make_controller
from mbctl.linear import linearize
from mbctl.mpc import BandConfig, MPCConfig
from mbctl.robot import Robot
from mbctl.trajectories import Quintic
lm = linearize(Robot.load({urdf!r}), ts=0.001)
ctrl = make_controller({name!r}, ControllerContext(lm, Quintic(), 50, mpc=MPCConfig(Nc=4, solver={solver!r}),
                                                  bench2=BandConfig()))
qp = ctrl.qp
rng = np.random.default_rng(1)
for k in (0, 7):
    qp.update(k, rng.normal(0.0, 0.01, ctrl.x.size), rng.normal(0.0, 0.1, ctrl.n_in))
    assert qp.solve(), k
print("solved")
"""


@pytest.mark.parametrize("name", ["erd", "bench2"])
def test_a_qp_solves_before_any_reset(name):
    """A controller's QP can be updated and solved as soon as it is built, before any
    ctrl.reset(): ProxSuite crashed (a segmentation fault) when it solved after an update
    of a problem it had never solved. In a child process, so that a crash fails this test
    and not the whole run."""
    import subprocess
    import sys

    code = _SOLVE_BEFORE_RESET.format(urdf=str(ROOT / "robots" / "twolink.urdf"), name=name, solver="proxsuite")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "solved" in proc.stdout, proc.stderr[-1500:]


def test_auto_takes_daqp_on_the_band_and_proxsuite_where_daqp_fails_or_leaves_a_row(lm):
    """solver = "auto" on bench2's band QP (paper_fig4's tuning: Nc = 1, band rows on
    horizon steps 60..Np, where DAQP cycles on many steps): DAQP first, ProxSuite on every
    step DAQP does not solve or whose point leaves a row by more than 1e-9; so every step
    is solved and every accepted point is feasible to 1e-9."""
    _require("daqp")
    from mbctl.qp import AutoSolver

    ctrl, seen = _problems(lm, "bench2", 800, MPCConfig(), bench2=BandConfig())
    solver = ctrl.qp.solver
    assert isinstance(solver, AutoSolver) and solver.chosen == "daqp" and solver.band
    assert len(seen) == 800
    assert solver.backup_steps > 0  # DAQP did fail here, and ProxSuite took those steps
    failed = [p for p, _du, ok in seen if not ok]
    assert len(failed) < 10
    prox = SOLVERS["proxsuite"](ctrl.qp.nz, ctrl.qp.C.shape[0], SolverSettings("proxsuite", warm_start=False))
    prox.init(ctrl.qp.H, seen[0][0]["g"], ctrl.qp.C, seen[0][0]["l"], seen[0][0]["u"])
    for p in failed:  # a step auto leaves unsolved is one ProxSuite alone does not solve either
        prox.reset()
        assert not prox.solve(p["g"], p["l"], p["u"])
    C = np.array(ctrl.qp.C)
    for p, du, _ok in seen:
        z = np.concatenate([du, [0.0]])  # the slack is not kept by _problems: check the box rows
        c = C[: ctrl.nU] @ z
        assert np.all(c >= p["l"][: ctrl.nU] - 1e-9) and np.all(c <= p["u"][: ctrl.nU] + 1e-9)
    # the feasibility test itself: a point outside a band row is refused
    x = np.zeros(ctrl.qp.nz)
    l, u = np.array(ctrl.qp.l), np.array(ctrl.qp.u)
    rows = C @ x
    bad = np.where(np.isfinite(l))[0][-2]  # a band row's lower bound
    l[bad] = rows[bad] + 1e-6
    assert not solver._feasible(x, l, u)
    l[bad] = rows[bad] - 1e-6
    u = np.maximum(u, rows + 1e-6)
    l = np.minimum(l, rows - 1e-6)
    assert solver._feasible(x, l, u)
