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
    assert res.metrics["fallbacks"] == int(fell.sum())
    assert np.all(np.abs(res.u_cmd) <= limit + 1e-12)  # the clip holds the box
    assert np.sum(np.abs(res.u_cmd) >= limit - 1e-12) > 20  # and it was the clip that acted


def test_an_unknown_solver_lists_the_valid_ones():
    from mbctl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"mpc.solver = 'nope'; expected one of daqp, piqp, proxsuite"):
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
