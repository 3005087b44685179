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


def test_info_reports_mimo_zeros_consistently():
    """A MIMO arm's phase is its transmission zeros' (printed), not each channel's."""
    urdf, sidecar = shelf_arm("ur5_3in")
    robot = Robot.load(urdf, sidecar)
    lm = linearize(robot, robot.default_q0(), 0.001)
    res = runner.invoke(app, ["info", urdf, "--sidecar", sidecar])
    assert res.exit_code == 0, res.output
    out = res.output
    assert "transmission zeros, all inputs -> all outputs [rad/s]:" in out
    # some single channels have right-half-plane zeros, the MIMO arm has none: both are said
    assert any(np.any(lm.channel_zeros(i, j).real > 1e-6) for i in range(3) for j in range(3))
    assert not lm.non_minimum_phase()
    assert "non-minimum phase: no (right-half-plane transmission zeros: none)" in out
    assert "which do not decide the phase of the MIMO arm" in out
    # and where the MIMO arm has one, it is printed beside the yes
    res = runner.invoke(app, ["info", str(ROOT / "robots" / "threelink_2in.urdf"), "--json"])
    import json

    d = json.loads(res.output)
    assert d["non_minimum_phase"] and len(d["right_half_plane_zeros"]) == 1
    text = runner.invoke(app, ["info", str(ROOT / "robots" / "threelink_2in.urdf")]).output
    rhp = d["right_half_plane_zeros"][0][0]
    assert f"non-minimum phase: yes (right-half-plane transmission zeros: {rhp:.4f})" in text


def test_derived_rest_times_stay_bounded_on_every_shelf_arm():
    """A slow open-loop mode of the driven joints (UR5, three inputs: 0.068 Hz) gave a 73 s rest."""
    from mbctl.defaults import MAX_REST, MIN_REST, derived_reference

    urdf, sidecar = shelf_arm("ur5_3in")
    robot = Robot.load(urdf, sidecar)
    lm = linearize(robot, robot.default_q0(), 0.001)
    assert lm.modes()[0].freq_hz < 0.1  # the slow mode is still there
    assert MIN_REST <= derived_reference(robot, lm)["rest_time"] <= MAX_REST == 5.0


def test_docs_arms_lists_every_shelf_arm():
    text = (ROOT / "docs" / "arms.md").read_text()
    table = text[text.index("## The shelf"):]
    for name in SHELF:
        assert table.count(f"| `{name}` |") >= 2, name  # what it is, and what its study printed


def test_the_rk4_limit_counts_a_long_chains_steps_at_their_cost():
    from mbctl import limits
    from mbctl.errors import ConfigError

    assert limits.rk4_cost(2) == 1.0 and limits.rk4_cost(32) == 8.0
    # chain32's automatic 407 substeps over 10 000 steps and 3 controllers: 12.2 M steps,
    # 97.7 M two-link steps: under the limit; 4 controllers are over it
    limits.check_substeps(407, 0.001, 10_000, 3, n=32)
    with pytest.raises(ConfigError, match=r"1\.63e\+07 RK4 steps of the plant of the 32-joint arm, 8 two-link "
                                          r"steps each, over 4 controller\(s\)"):
        limits.check_substeps(407, 0.001, 10_000, 4, n=32)
    limits.check_substeps(407, 0.001, 10_000, 4, n=2)  # the same steps of a two-link arm pass


@pytest.mark.slow
def test_the_upright_cart_pole_balances_and_tracks_with_the_derived_design(tmp_path):
    """Issue 17's balancing case, on the plant: the derived design (no --set) runs every
    controller "ok", with the passive pole's swing at rest small, the force well inside
    its limit, and erd's RMS error at most a fifth of std's."""
    import json

    urdf, sidecar = shelf_arm("cartpole_upright")
    res = runner.invoke(app, ["study", urdf, "--ctrl", "std", "--ctrl", "erd", "--no-record", "-q",
                              "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["analysis"]["status"] == "stable" and -s["analysis"]["growth_rate_per_s"] >= 0.5
    c = s["controllers"]
    assert {v["status"] for v in c.values()} == {"ok"}
    assert c["erd"]["e_rms_mm"] <= c["std"]["e_rms_mm"] / 5
    limit = float(Robot.load(urdf, sidecar).effort_limit[0])
    assert max(v["tau_rms_nm"] for v in c.values()) <= 0.2 * limit
    assert max(v["passive_swing_rad"] for v in c.values()) <= 0.05
