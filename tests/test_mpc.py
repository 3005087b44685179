"""Known-answer tests of the MPC stages: velocity form, prediction, DMD, QP, constraints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl.controllers import ControllerContext, make_controller
from mbctl.linear import linearize
from mbctl.mpc import FAST_PATH, QP_SOLVED, BandConfig, MPCConfig, Prediction, VelocityForm
from mbctl.plant import PlantConfig, SensorConfig
from mbctl.references import ErdConfig, dmd, make_reference
from mbctl.robot import Robot
from mbctl.simulate import run_closed_loop
from mbctl.trajectories import Quintic

ROBOTS = Path(__file__).resolve().parents[1] / "robots"


@pytest.fixture(scope="module")
def lm():
    return linearize(Robot.load(ROBOTS / "twolink.urdf"), ts=0.001)


def test_velocity_form_reproduces_original_output(lm):
    """eq. 4-5 driven by du reproduce y of eq. 3 driven by u, from the same start."""
    rng = np.random.default_rng(1)
    vf = VelocityForm(lm)
    steps = 200
    u = rng.normal(0, 0.01, (steps, lm.n_in))
    xd_prev = rng.normal(0, 0.01, 2 * lm.n)
    xd = lm.Ad @ xd_prev + lm.Bd @ u[0]  # x_d(1), u(0) applied
    x = np.concatenate([xd - xd_prev, lm.Cd @ xd])
    for k in range(1, steps - 1):
        xd_next = lm.Ad @ xd + lm.Bd @ u[k]
        x = vf.A @ x + vf.B @ (u[k] - u[k - 1])
        np.testing.assert_allclose(vf.C @ x, lm.Cd @ xd_next, rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(x[: 2 * lm.n], xd_next - xd, rtol=1e-9, atol=1e-13)
        xd = xd_next


@pytest.mark.parametrize("Np,Nc", [(110, 1), (30, 5), (12, 12)])
def test_prediction_matches_rolling_the_model(lm, Np, Nc):
    """Y = F x + Phi dU equals stepping x(k+1) = A x + B du, with du = 0 after Nc moves."""
    vf = VelocityForm(lm)
    pred = Prediction(vf, MPCConfig(Np=Np, Nc=Nc))
    rng = np.random.default_rng(2)
    x = rng.normal(0, 1e-2, vf.n_aug)
    dU = rng.normal(0, 1e-2, lm.n_in * Nc)
    Y = []
    xi = x.copy()
    for i in range(Np):
        du = dU[i * lm.n_in : (i + 1) * lm.n_in] if i < Nc else np.zeros(lm.n_in)
        xi = vf.A @ xi + vf.B @ du
        Y.append(vf.C @ xi)
    np.testing.assert_allclose(pred.F @ x + pred.Phi @ dU, np.concatenate(Y), rtol=1e-9, atol=1e-15)
    # W_y = diag(Q..Q, S), W_du = diag(R..R), H = Phi' W_y Phi + W_du (eq. 7)
    assert pred.Wy.shape == (Np * lm.n_out,) and pred.Wdu.shape == (Nc * lm.n_in,)


def test_dmd_recovers_known_linear_system():
    rng = np.random.default_rng(3)
    A = rng.normal(0, 0.3, (3, 3))
    X = np.empty((3, 40))
    X[:, 0] = rng.normal(size=3)
    for k in range(39):
        X[:, k + 1] = A @ X[:, k]
    np.testing.assert_allclose(dmd(X[:, :-1], X[:, 1:]), A, rtol=1e-9, atol=1e-12)


def test_erd_is_exact_on_constant_acceleration_reference():
    """A parabola is an exact orbit of x_r = [p; s; a]: DMD and N_erd predict it exactly."""
    from mbctl.trajectories import Sine

    # A sinusoid is also exact for [p; s; a]: jerk = -w^2 s is linear in the state.
    tr = Sine(center=0.02, amplitude=0.1, period=0.8, cycles=3.0)
    ts, Np, n = 1e-3, 60, 2000
    ref = make_reference("erd", tr, ts, Np, n, config=ErdConfig(ns=2000))
    for k in (0, 500, 1700):
        np.testing.assert_allclose(ref.horizon(k), ref.r[k + 1 : k + Np + 1, 0], atol=1e-9)


def test_erd_prediction_error_within_taylor_bound():
    """On the paper's quintic, N_erd x_r(k) deviates from the true future by no more than
    a constant-acceleration extrapolation would: max|jerk| (Np Ts)^3 / 6."""
    tr = Quintic()
    ts, Np, n = 1e-3, 110, 2500
    ref = make_reference("erd", tr, ts, Np, n)
    err = max(np.abs(ref.horizon(k) - ref.r[k + 1 : k + Np + 1, 0]).max() for k in range(n))
    jerk_max = 60 * abs(tr.stop - tr.start) / tr.move_time**3
    bound = jerk_max * (Np * ts) ** 3 / 6
    assert 0 < err <= bound
    # std holds r(k): its horizon error is the whole move over the horizon, far larger.
    std = make_reference("std", tr, ts, Np, n)
    err_std = max(np.abs(std.horizon(k) - std.r[k + 1 : k + Np + 1, 0]).max() for k in range(n))
    assert err_std > 20 * err


def test_preview_is_the_true_future():
    tr = Quintic()
    ref = make_reference("preview", tr, 1e-3, 50, 300)
    np.testing.assert_array_equal(ref.horizon(123), ref.r[124:174, 0])


def _controller(lm, name="erd", **mpc):
    tr = Quintic()
    ctx = ControllerContext(lm, tr, 2500, mpc=MPCConfig(**mpc))
    return make_controller(name, ctx)


@pytest.mark.parametrize("Nc", [1, 4])
def test_qp_equals_closed_form_when_constraints_inactive(lm, Nc):
    """With the box inactive, ProxSuite's solution equals -H^-1 g, and so does the fast path."""
    fast = _controller(lm, Nc=Nc, fast_path=True)
    slow = _controller(lm, Nc=Nc, fast_path=False)
    rng = np.random.default_rng(4)
    q = np.array([0.3, 0.0])
    for c in (fast, slow):
        c.reset(q, np.zeros(2), u_prev=np.zeros(1), n_steps=10)
    for k in range(5):
        qm = q + rng.normal(0, 1e-3, 2)
        vm = rng.normal(0, 1e-2, 2)
        u_fast = fast.step(k, qm, vm).copy()
        u_slow = slow.step(k, qm, vm).copy()
        # independent closed form from the prediction matrices
        x = slow.x
        rJ = slow.reference.horizon(k)
        pred = slow.pred
        g = -pred.Phi.T @ (pred.Wy * (rJ - pred.F @ x))
        dU = np.linalg.solve(pred.H, -g)
        np.testing.assert_allclose(slow.dU, dU, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(u_fast, u_slow, rtol=1e-6, atol=1e-12)
        assert fast.log.status[k] == FAST_PATH and slow.log.status[k] == QP_SOLVED


def test_input_constraints_hold_in_a_saturating_closed_loop(lm):
    """A bound below what the move needs: the QP keeps |u| <= u_max at every step."""
    robot = lm.robot
    tr = Quintic()
    ts, n = 0.001, 1500
    limit = 0.03  # N m; the unconstrained erd move needs more than 0.07 N m
    ctx = ControllerContext(lm, tr, n, mpc=MPCConfig(u_max=limit, Nc=3))
    ctrl = make_controller("erd", ctx)
    r = tr.sample(np.arange(n) * ts)[0]
    q0 = robot.pose_for_output(r[0])
    res = run_closed_loop(ctrl, robot, r, ts, n, q0, PlantConfig(), SensorConfig(encoder_ppr=0, speed_filter_hz=0))
    assert np.all(np.abs(res.u_cmd) <= limit + 1e-9)
    assert np.sum(np.abs(res.u_cmd) > limit - 1e-6) > 50  # it did saturate
    assert np.sum(res.log.status == QP_SOLVED) > 50 and res.metrics["fallbacks"] == 0


def test_soft_band_is_exact_when_feasible(lm):
    """When the band can be met, the soft QP has zero slack and equals the hard solution,
    computed here independently for Nc = 1 as the clip of the unconstrained optimum to
    the interval where every band row and the box hold."""
    tr = Quintic()
    # Band rows on the last steps of the horizon, where the input has authority.
    band = BandConfig(band=0.0025, first_step=30, penalty=1e4, reference="held")
    ctx = ControllerContext(lm, tr, 100, mpc=MPCConfig(Np=40), bench2=band)
    ctrl = make_controller("bench2", ctx)
    # At rest with the tip 4 mm off the reference r(0) = -0.137 m: the band binds.
    q_off = lm.robot.pose_for_output([-0.137 + 0.004])
    ctrl.reset(q_off, np.zeros(2), u_prev=np.zeros(1), n_steps=100)
    ctrl.step(0, q_off, np.zeros(2))
    k = 0
    pred, x = ctrl.pred, ctrl.x
    rows = ctrl.qp.band.rows
    e_free = (ctrl.reference.horizon(k) - pred.F @ x)
    phi = pred.Phi[:, 0]
    # |e_free - phi du| <= band  <=>  du in [(e_free - band)/phi, (e_free + band)/phi] (phi sign)
    a = (e_free[rows] - band.band) / phi[rows]
    b = (e_free[rows] + band.band) / phi[rows]
    lo = np.max(np.minimum(a, b))
    hi = np.min(np.maximum(a, b))
    lo = max(lo, ctrl.u_min[0] - ctrl.u_prev[0] + ctrl.dU[0])  # u_prev already updated
    hi = min(hi, ctrl.u_max[0] - ctrl.u_prev[0] + ctrl.dU[0])
    assert lo < hi, "test state must have a feasible band"
    g = -pred.Phi.T @ (pred.Wy * e_free)
    du_free = -g[0] / pred.H[0, 0]
    du_hard = np.clip(du_free, lo, hi)
    assert ctrl.log.slack[k] < 1e-9
    assert abs(ctrl.dU[0] - du_hard) <= 1e-6 * max(abs(du_hard), 1e-6)
    assert abs(du_free - du_hard) > 1e-6  # the band really was active
    assert ctrl.log.band_active[k]


def test_unknown_reference_and_controller_list_valid_names(lm):
    from mbctl.errors import RegistryError

    with pytest.raises(RegistryError, match="valid controllers are .*erd.*std"):
        _controller(lm, name="nope")
    with pytest.raises(RegistryError, match="expected one of .*erd.*preview.*std"):
        make_reference("nope", Quintic(), 1e-3, 10, 10)


def test_nc_greater_than_np_is_an_error():
    from mbctl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"mpc.Nc = 20 exceeds mpc.Np = 10"):
        MPCConfig(Np=10, Nc=20)


def test_duplicate_registration_is_an_error():
    from mbctl.controllers import register
    from mbctl.errors import RegistryError

    with pytest.raises(RegistryError, match="registered twice"):
        register("std")(lambda ctx: None)


def test_a_reset_controller_runs_again_with_the_same_result(lm):
    """reset() starts a fresh problem: a second closed loop on the same controller (with a
    saturating box, so ProxSuite works every step) completes and repeats the first."""
    robot = lm.robot
    tr = Quintic()
    ts, n = 0.001, 400
    ctx = ControllerContext(lm, tr, n, mpc=MPCConfig(u_max=0.03, Nc=3))
    ctrl = make_controller("erd", ctx)
    r = tr.sample(np.arange(n) * ts)[0]
    q0 = robot.pose_for_output(r[0])
    sensors = SensorConfig(encoder_ppr=0, speed_filter_hz=0)
    first = run_closed_loop(ctrl, robot, r, ts, n, q0, PlantConfig(), sensors)
    second = run_closed_loop(ctrl, robot, r, ts, n, q0, PlantConfig(), sensors)
    assert np.sum(second.log.status == QP_SOLVED) > 50
    np.testing.assert_allclose(second.u_cmd, first.u_cmd, atol=1e-8)
