"""Contract tests generated from the registries, in the style of dm_control's suite tests:
every registered controller (plugins included), reference model and trajectory kind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl.controllers import Controller, ControllerContext, make_controller, names
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig, StepLog
from mbctl.plant import PlantConfig, SensorConfig
from mbctl.references import REFERENCE_MODELS, make_reference
from mbctl.robot import Robot
from mbctl.simulate import run_closed_loop
from mbctl.trajectories import TRAJECTORIES, Quintic, make_trajectory

ROOT = Path(__file__).resolve().parents[1]
N = 100  # control steps of each contract run (three runs each; bench2 solves its band QP every step)
U_MAX = 0.2  # N m: a box that the quintic's move exceeds, so bounds are exercised


@pytest.fixture(scope="module")
def setup():
    robot = Robot.load(ROOT / "robots" / "twolink.urdf")
    lm = linearize(robot, ts=0.001)
    traj = Quintic(move_time=0.1, rest_time=0.0)  # a 0.1 s move: every controller reaches the box
    r = traj.sample(np.arange(N) * 0.001)[0]
    return robot, lm, traj, r, robot.pose_for_output(r[0])


def _run(ctrl, setup):
    robot, _lm, _traj, r, q0 = setup
    return run_closed_loop(ctrl, robot, r, 0.001, N, q0, PlantConfig(), SensorConfig(seed=1))


# lqr: the example plugin, pip-installed by the lqr_plugin fixture (slow)
@pytest.mark.parametrize("name", [*sorted(set(names()) - {"lqr"}), pytest.param("lqr", marks=pytest.mark.slow)])
def test_controller_contract(name, setup, request):
    if name == "lqr":
        request.getfixturevalue("lqr_plugin")
    robot, lm, traj, r, q0 = setup
    ctx = ControllerContext(lm, traj, N, mpc=MPCConfig(u_max=U_MAX))
    ctrl = make_controller(name, ctx)
    assert isinstance(ctrl, Controller) and ctrl.name == name
    first = _run(ctrl, setup)
    # the shape of the log: one entry per step
    log = ctrl.log
    assert isinstance(log, StepLog)
    for key in ("solve_us", "iterations", "status", "slack", "band_active"):
        assert getattr(log, key).shape == (N,), key
    assert first.u_cmd.shape == (N, robot.n_in) and np.all(np.isfinite(first.u_cmd))
    assert np.all(np.abs(first.u_cmd) <= U_MAX + 1e-9)  # |u| <= u_max
    assert np.any(np.abs(first.u_cmd) >= U_MAX - 1e-6)  # ... and the box was reached: the check can fail
    # reset gives the same result: the same controller, run again
    again = _run(ctrl, setup)
    np.testing.assert_allclose(again.u_cmd, first.u_cmd, rtol=0, atol=1e-9)
    # determinism: a second controller built from the same context
    other = _run(make_controller(name, ctx), setup)
    np.testing.assert_allclose(other.u_cmd, first.u_cmd, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", REFERENCE_MODELS.names())
def test_reference_model_contract(name):
    traj = Quintic()
    ref = make_reference(name, traj, 0.001, 30, 200)
    assert ref.N.shape[0] == 30 * traj.n_out and ref.Z.shape == (201, ref.n_z)
    assert np.all(np.isfinite(ref.N)) and np.all(np.isfinite(ref.Z))
    np.testing.assert_array_equal(ref.horizon(17), ref.N @ ref.state(17))
    again = make_reference(name, traj, 0.001, 30, 200)
    np.testing.assert_array_equal(again.Z, ref.Z)


@pytest.mark.parametrize("kind", TRAJECTORIES.names())
def test_trajectory_contract(kind):
    traj = make_trajectory({"kind": kind})
    assert traj.kind == kind and traj.duration > 0
    t = np.linspace(0.0, traj.duration, 50)
    p, s, a = traj.sample(t)
    assert p.shape == s.shape == a.shape == (50, traj.n_out)
    assert all(np.all(np.isfinite(x)) for x in (p, s, a))
    # speed is the derivative of position (central differences)
    h = 1e-6
    tm = t[1:-1]
    num = (traj.sample(tm + h)[0] - traj.sample(tm - h)[0]) / (2 * h)
    np.testing.assert_allclose(num, traj.sample(tm)[1], atol=1e-5 * max(1.0, np.abs(s).max()))


def test_a_factory_without_the_contract_is_a_clear_error(setup):
    from mbctl.controllers import CONTROLLERS, register
    from mbctl.errors import RegistryError

    _robot, lm, traj, _r, _q0 = setup
    register("broken_for_test")(lambda ctx: object())
    try:
        with pytest.raises(RegistryError, match="without reset, step, log"):
            make_controller("broken_for_test", ControllerContext(lm, traj, 10))
    finally:
        del CONTROLLERS.table["broken_for_test"]


def test_a_section_claimed_twice_or_a_core_section_is_an_error():
    from mbctl.controllers import register
    from mbctl.errors import RegistryError
    from mbctl.references import ErdConfig

    with pytest.raises(RegistryError, match="both claim the section"):
        register("erd2_for_test", section="erd", config=ErdConfig)(lambda ctx: None)
    with pytest.raises(RegistryError, match="core study section"):
        register("mpc2_for_test", section="mpc", config=ErdConfig)(lambda ctx: None)
