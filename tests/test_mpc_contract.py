"""The MPC's small contracts, each against its definition: the range of every tuning key
(the boundary value accepted, the next one refused with a message that names the key),
the input-box test of eq. 8 on every branch, the step log and its snapshots, and the two
output measurements. Written for the survivors of mutation testing (docs/mutation.md):
each test fails when one comparison, bound or branch of mbctl/mpc.py changes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl.controllers import ControllerContext, make_controller
from mbctl.errors import ConfigError
from mbctl.linear import linearize
from mbctl.mpc import FAST_PATH, QP_SOLVED, BandConfig, MPCConfig, StepLog
from mbctl.robot import Robot
from mbctl.trajectories import Quintic

ROBOTS = Path(__file__).resolve().parents[1] / "robots"


@pytest.fixture(scope="module")
def lm():
    return linearize(Robot.load(ROBOTS / "twolink.urdf"), ts=0.001)


@pytest.fixture(scope="module")
def lm2():
    """Two inputs, under gravity, linearised off the zero pose."""
    robot = Robot.load(ROBOTS / "threelink_2in.urdf")
    return linearize(robot, robot.default_q0(), 0.001, find_equilibrium=True)


# key, a value at the boundary (accepted), the value past it (refused), the message
MPC_BOUNDS = [
    ("Np", 1, 0, "mpc.Np = 0; expected an integer >= 1"),
    ("Nc", 1, 0, "mpc.Nc = 0; expected an integer >= 1"),
    ("max_iter", 1, 0, "mpc.max_iter = 0; expected an integer >= 1"),
    ("relinearize_every", 0, -1, "mpc.relinearize_every = -1; expected an integer >= 0"),
    ("Q", 0.0, -1e-12, "mpc.Q = -1e-12; expected weights >= 0"),
    ("S", [0.0], [-1.0], "mpc.S = [-1.0]; expected weights >= 0"),
    ("passive_weight", 0.0, -1e-9, "mpc.passive_weight = -1e-09; expected weights >= 0"),
    ("passive_rest_weight", 0.0, -1.0, "mpc.passive_rest_weight = -1.0; expected weights >= 0"),
    ("passive_rest_angle_weight", 0.0, -1.0, "mpc.passive_rest_angle_weight = -1.0; expected weights >= 0"),
    ("passive_angle_weight", [0.0], [0.1, -1.0], "mpc.passive_angle_weight = [0.1, -1.0]; expected weights >= 0"),
    ("R", 1e-12, 0.0, "mpc.R = 0.0; expected weights > 0"),
    ("eps_abs", 1e-300, 0.0, "mpc.eps_abs = 0.0; expected a number > 0"),
    ("output", "linear", "lin", "mpc.output = 'lin'; expected 'kinematic' or 'linear'"),
    ("solver", "proxsuite", "osqp", "mpc.solver = 'osqp'; expected one of"),
]


@pytest.mark.parametrize("key", ["Np", "Nc", "max_iter", "relinearize_every"])
@pytest.mark.parametrize("value", [2.0, True, "3"])
def test_integer_keys_refuse_floats_booleans_and_text(key, value):
    with pytest.raises(ConfigError, match=f"mpc.{key} = "):
        MPCConfig(**{key: value})


def test_nc_may_equal_np_and_not_exceed_it():
    assert MPCConfig(Np=7, Nc=7).Nc == 7
    with pytest.raises(ConfigError, match="mpc.Nc = 8 exceeds mpc.Np = 7; expected Nc <= Np"):
        MPCConfig(Np=7, Nc=8)


BAND_BOUNDS = [
    ("band", 1e-12, 0.0, "bench2.band = 0.0 m; expected a number > 0"),
    ("first_step", 1, 0, "bench2.first_step = 0; expected an integer >= 1"),
    ("stride", 1, 0, "bench2.stride = 0; expected an integer >= 1"),
    ("last_step", 0, -1, "bench2.last_step = -1; expected an integer >= 0"),
    ("penalty", 1e-12, 0.0, "bench2.penalty = 0.0; expected a number > 0"),
    ("slack_weight", 1e-12, 0.0, "bench2.slack_weight = 0.0; expected a number > 0"),
    ("reference", "held", "both", "bench2.reference = 'both'; expected 'held' or 'plan'"),
    ("slack", "per_row", "none", "bench2.slack = 'none'; expected 'single' or 'per_row'"),
]


BOUNDS = [(MPCConfig, *b) for b in MPC_BOUNDS] + [(BandConfig, *b) for b in BAND_BOUNDS]


@pytest.mark.parametrize("cls,key,ok,bad,message", BOUNDS, ids=[f"{c.__name__}.{k}" for c, k, *_ in BOUNDS])
def test_every_key_accepts_its_boundary_and_refuses_the_next_value(cls, key, ok, bad, message):
    over = {"Np": 5} if (cls, key) == (MPCConfig, "Nc") else {}
    assert getattr(cls(**over, **{key: ok}), key) == ok
    with pytest.raises(ConfigError) as err:
        cls(**over, **{key: bad})
    assert message in str(err.value)


def _controller(lm, **mpc):
    """erd on a move from y0 to y0 + 0.05 m in every output."""
    y0 = lm.y0.tolist() if lm.n_out > 1 else float(lm.y0[0])
    y1 = (lm.y0 + 0.05).tolist() if lm.n_out > 1 else float(lm.y0[0] + 0.05)
    ctx = ControllerContext(lm, Quintic(start=y0, stop=y1, move_time=0.2, rest_time=0.1), 300, mpc=MPCConfig(**mpc))
    return make_controller("erd", ctx)


def _box_by_definition(ctrl, dU) -> bool:
    """eq. 8: u_min <= u(k-1) + sum_{j<=i} dU_j <= u_max for every i < Nc and input."""
    n_in, Nc = ctrl.n_in, ctrl.config.Nc
    u = ctrl.u_prev + np.cumsum(np.asarray(dU).reshape(Nc, n_in), axis=0)
    return bool(np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max))


@pytest.mark.parametrize("which,Nc", [("one input", 1), ("one input", 4), ("two inputs", 1), ("two inputs", 3)])
def test_the_box_test_is_eq_8_on_every_branch(lm, lm2, which, Nc):
    """The fast path's box test, on random increments and on increments that land exactly
    on a bound (accepted) or just past it (refused), and NaN (refused)."""
    model = lm if which == "one input" else lm2
    ctrl = _controller(model, Nc=Nc, Np=20, u_max=[0.5] * model.robot.n_in, u_min=[-0.2] * model.robot.n_in)
    n_in = ctrl.n_in
    rng = np.random.default_rng(7)
    seen = set()
    for _ in range(300):
        ctrl.u_prev[:] = rng.uniform(-0.3, 0.6, n_in)
        dU = rng.normal(0, 0.2, Nc * n_in)
        expected = _box_by_definition(ctrl, dU)
        seen.add(expected)
        assert ctrl._box_ok(dU) is expected or ctrl._box_ok(dU) == expected
    assert seen == {True, False}  # both outcomes were exercised
    for bound in (0.5, -0.2):
        for j in range(Nc * n_in):
            ctrl.u_prev[:] = 0.0
            dU = np.zeros(Nc * n_in)
            dU[j] = bound  # the input of that slot reaches the bound from there on
            assert ctrl._box_ok(dU), (bound, j)
            dU[j] = bound + np.copysign(1e-9, bound)
            assert not ctrl._box_ok(dU), (bound, j)
            dU[j] = np.nan
            assert not ctrl._box_ok(dU)


@pytest.mark.parametrize("n,every,snaps", [(10, 0, 0), (10, 1, 10), (10, 3, 4), (9, 3, 3), (1, 5, 1), (0, 2, 0)])
def test_an_empty_log_has_one_zero_row_per_step_and_a_snapshot_every_k_steps(n, every, snaps):
    log = StepLog.empty(n, every, 6)
    for name, dtype in (("solve_us", np.float64), ("iterations", np.int32), ("status", np.int8),
                        ("slack", np.float64), ("band_active", np.bool_)):
        a = getattr(log, name)
        assert a.shape == (n,) and a.dtype == dtype and not np.any(a), name
    assert log.horizon_every == every
    assert log.horizon_ref.shape == log.horizon_pred.shape == (snaps, 6)
    assert not np.any(log.horizon_ref) and not np.any(log.horizon_pred)
    cut = log.truncated(max(0, n - 2))
    assert cut.status.shape == (max(0, n - 2),)
    assert cut.horizon_ref.shape[0] == (-(-(max(0, n - 2)) // every) if every else 0)


def test_each_step_is_logged_and_the_horizon_snapshots_are_the_controllers_own(lm):
    """status, iterations and time per step; every 3rd step the horizon r_J(k) = N z(k)
    and the prediction Y = F x + Phi dU of that step."""
    ctrl = _controller(lm, Np=30, Nc=2, u_max=1e-4)
    q = lm.robot.default_q0() + np.array([0.0, 0.01])
    ctrl.reset(q, np.zeros(2), u_prev=np.zeros(1), n_steps=7, horizon_every=3)
    rng = np.random.default_rng(3)
    expected_ref, expected_pred = [], []
    for k in range(9):  # past the log's end: no row written, no error
        ctrl.step(k, q + rng.normal(0, 1e-3, 2), rng.normal(0, 0.05, 2))
        if k < 7 and k % 3 == 0:
            expected_ref.append(ctrl.reference.N @ ctrl.reference.state(k))
            expected_pred.append(ctrl.pred.F @ ctrl.x + ctrl.pred.Phi @ ctrl.dU)
    log = ctrl.log
    assert log.status.shape == (7,) and set(log.status.tolist()) <= {FAST_PATH, QP_SOLVED}
    assert np.all(log.solve_us > 0)
    assert np.all((log.status == QP_SOLVED) == (log.iterations > 0))
    assert np.any(log.status == QP_SOLVED) and np.any(log.status == FAST_PATH)  # the box binds at some steps
    np.testing.assert_allclose(log.horizon_ref, np.array(expected_ref), rtol=0, atol=1e-15)
    np.testing.assert_allclose(log.horizon_pred, np.array(expected_pred), rtol=1e-12, atol=1e-15)


def test_the_two_output_measurements(lm2):
    """"kinematic": forward kinematics of the angles; "linear": y0 + Cd x_d, both at a
    pose off the linearisation point of a two-input arm under gravity."""
    kin = _controller(lm2, Np=20, output="kinematic")
    lin = _controller(lm2, Np=20, output="linear")
    q = lm2.q0 + np.linspace(0.02, -0.03, lm2.robot.n)
    v = np.zeros(lm2.robot.n)
    for c in (kin, lin):
        c.reset(lm2.q0, v, n_steps=1)
        c.step(0, q, v)
    n_out = lm2.robot.n_out
    np.testing.assert_allclose(kin.x[-n_out:], lm2.robot.outputs(q), rtol=0, atol=1e-15)
    Cq = lm2.Cd[:, : lm2.robot.n]
    np.testing.assert_allclose(lin.x[-n_out:], lm2.y0 + Cq @ (q - lm2.q0), rtol=0, atol=1e-15)
    assert np.max(np.abs(kin.x[-n_out:] - lin.x[-n_out:])) > 1e-6  # they do differ there


def test_u_min_must_lie_below_u_max_on_every_input(lm2):
    n_in = lm2.robot.n_in
    ok = _controller(lm2, Np=10, u_max=[0.5] * n_in, u_min=[0.5 - 1e-9] * n_in)
    assert np.all(ok.u_min < ok.u_max)
    with pytest.raises(ConfigError, match=r"mpc.u_min = \[0.5, -1.0\] must be below mpc.u_max = \[0.5, 1.0\]"):
        _controller(lm2, Np=10, u_max=[0.5, 1.0], u_min=[0.5, -1.0])


def test_fast_path_steps_log_no_band_and_their_time_in_microseconds(lm):
    """A controller without a band: no step reports band activity or slack. The logged
    solve times [us] add up to less than the wall time of the steps around them."""
    import time

    ctrl = _controller(lm, Np=30, Nc=2, u_max=1e-4)
    q = lm.robot.default_q0()
    ctrl.reset(q, np.zeros(2), u_prev=np.zeros(1), n_steps=50)
    t0 = time.perf_counter()
    for k in range(50):
        ctrl.step(k, q + 1e-3 * np.sin(k), np.zeros(2))
    wall_us = (time.perf_counter() - t0) * 1e6
    log = ctrl.log
    assert np.any(log.status == FAST_PATH) and np.any(log.status == QP_SOLVED)
    assert not np.any(log.band_active) and not np.any(log.slack)
    assert 0 < log.solve_us.sum() <= wall_us


def test_band_rows_are_the_horizon_steps_first_to_last_by_stride_for_every_output(lm2):
    """bench2.first_step, last_step, stride: rows (i - 1) n_out + j of the prediction, for
    i = first_step, first_step + stride, ... <= last_step, and every output j."""
    y0, y1 = lm2.y0.tolist(), (lm2.y0 + 0.05).tolist()
    traj = Quintic(start=y0, stop=y1, move_time=0.2, rest_time=0.1)

    def band_rows(**band):
        ctx = ControllerContext(lm2, traj, 300, mpc=MPCConfig(Np=12), bench2=BandConfig(**band))
        return make_controller("bench2", ctx).qp.band.rows.tolist()

    assert band_rows(first_step=3, last_step=11, stride=4) == [4, 5, 12, 13, 20, 21]
    assert band_rows(first_step=12, last_step=12) == [22, 23]  # one step: first = last = Np
    assert band_rows(first_step=1, last_step=0, stride=5) == [0, 1, 10, 11, 20, 21]  # last 0: Np
    for bad in ({"first_step": 5, "last_step": 4}, {"first_step": 1, "last_step": 13}, {"first_step": 13}):
        with pytest.raises(ConfigError, match="bench2 band steps"):
            band_rows(**bad)
