"""The shelf (robots/shelf.toml): every arm loads, linearises about its q0 and is described
by `mbctl info`; the generated chains are what benchmarks/chains.py writes; the arms that
are links to one URDF each find their own sidecar."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.linear import linearize
from mbctl.robot import Robot

ROOT = Path(__file__).resolve().parents[1]
SHELF_FILE = ROOT / "robots" / "shelf.toml"
SHELF = tomllib.loads(SHELF_FILE.read_text())["arms"]
runner = CliRunner()


def shelf_arm(name: str) -> tuple[str, str]:
    """(urdf, sidecar) of a shelf arm, as paths a command accepts from any directory."""
    arm = SHELF[name]
    urdf = arm["urdf"]
    if not urdf.startswith("example-robot-data:"):
        urdf = str(SHELF_FILE.parent / urdf)
    side = arm.get("sidecar")
    sidecar = str(SHELF_FILE.parent / side) if side else str(Path(urdf).with_suffix(".toml"))
    return urdf, sidecar


def test_shelf_lists_the_arms_of_issue_17():
    assert {"ur5", "finger_edu", "double_pendulum", "double_pendulum_simple",
            "double_pendulum_continuous", "acrobot", "acrobot_upright", "pendubot",
            "pendubot_upright", "cartpole", "cartpole_upright", "chain8", "chain16",
            "chain32"} <= set(SHELF)
    for name, arm in SHELF.items():
        assert set(arm) <= {"urdf", "sidecar", "about"} and arm["about"], name


@pytest.mark.parametrize("name", sorted(SHELF))
def test_every_shelf_arm_loads_and_linearises_about_an_equilibrium(name):
    urdf, sidecar = shelf_arm(name)
    robot = Robot.load(urdf, sidecar)
    assert Path(robot.sidecar.path) == Path(sidecar)
    q0 = robot.default_q0()
    u0, residual = robot.static_residual(q0)
    assert np.abs(residual).max() < 1e-9  # q0 is an equilibrium of the passive joints
    lm = linearize(robot, q0, 0.001)
    for M in (lm.Ac, lm.Bc, lm.Cc, lm.Ad, lm.Bd):
        assert np.all(np.isfinite(M))
    assert lm.Bc.shape == (2 * robot.n, robot.n_in) and lm.Cc.shape[0] == robot.n_out == robot.n_in
    # the input moves the output: a first Markov parameter or a later one is not zero
    assert np.abs(lm.Cd @ lm.Bd).max() + np.abs(lm.Cd @ lm.Ad @ lm.Ad @ lm.Bd).max() > 0


@pytest.mark.parametrize("name", sorted(SHELF))
def test_info_describes_every_shelf_arm(name):
    urdf, sidecar = shelf_arm(name)
    result = runner.invoke(app, ["info", urdf, "--sidecar", sidecar])
    assert result.exit_code == 0, result.output
    robot = Robot.load(urdf, sidecar)
    for joint in robot.joint_names:
        assert f"  {joint} " in result.output  # its own column, whatever its length
    assert "non-minimum phase:" in result.output


def test_the_shipped_chains_are_what_the_generator_writes():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from chains import chain_sidecar, chain_urdf
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    for n in (8, 16, 32):
        assert (ROOT / "robots" / f"chain{n}.urdf").read_text() == chain_urdf(n)
        assert (ROOT / "robots" / f"chain{n}.toml").read_text() == chain_sidecar(n)


@pytest.mark.parametrize("link, driven", [("acrobot_upright", "elbow"), ("pendubot", "shoulder"),
                                          ("pendubot_upright", "shoulder"), ("cartpole_upright", "cart_slider")])
def test_a_linked_urdf_finds_the_sidecar_beside_the_link(link, driven):
    path = ROOT / "robots" / f"{link}.urdf"
    assert path.is_symlink()
    robot = Robot.load(path)
    assert robot.sidecar.path == path.with_suffix(".toml")
    assert robot.joint_names[robot.actuated[0]] == driven
