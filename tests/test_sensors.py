"""Per-joint sensors: a prismatic joint is measured in m (sensors.linear_resolution, or the
sidecar's joints.<name>.resolution), a revolute one in rad (sensors.encoder_ppr); the
quantisation, the Kalman filter and the analysis's quantisation figure take each joint's
own count. Units follow the joint's kind in `mbctl info` and in errors."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl import compiled
from mbctl.preflight import analyze_study
from mbctl.cli import app
from mbctl.errors import RobotError
from mbctl.linear import linearize
from mbctl.plant import SensorConfig, Sensors, quantize
from mbctl.robot import Robot
from mbctl.study import load_study

ROOT = Path(__file__).resolve().parents[1]
CARTPOLE = ROOT / "robots" / "cartpole.urdf"
PAPER = ROOT / "studies" / "paper_fig2.toml"
runner = CliRunner()


def test_a_cart_is_counted_in_metres_and_a_pole_in_radians():
    robot = Robot.load(CARTPOLE)
    assert robot.joint_kinds == ("prismatic", "revolute")
    res = SensorConfig().resolutions(robot)
    assert res[0] == 1e-5  # sensors.linear_resolution's default: a 10 um linear encoder
    assert res[1] == pytest.approx(2 * math.pi / 4000, rel=1e-15)
    res = SensorConfig(encoder_ppr=1000, linear_resolution=2e-4).resolutions(robot)
    assert res.tolist() == [2e-4, pytest.approx(2 * math.pi / 1000, rel=1e-15)]


def test_the_sidecar_gives_a_joint_its_own_count(tmp_path):
    side = tmp_path / "cartpole.toml"
    side.write_text((ROOT / "robots" / "cartpole.toml").read_text().replace(
        "[joints.pole_pivot]\n", "[joints.pole_pivot]\nresolution = 1.0e-3\n"))
    robot = Robot.load(CARTPOLE, side)
    assert SensorConfig().resolutions(robot).tolist() == [1e-5, 1e-3]
    side.write_text(side.read_text().replace("resolution = 1.0e-3", "resolution = -1.0"))
    with pytest.raises(RobotError, match=r"joints\.pole_pivot\.resolution = -1\.0 is negative"):
        Robot.load(CARTPOLE, side)


@pytest.mark.parametrize("order", [1, 2])  # the scalar path (order 1) and the vector path
def test_each_joint_is_rounded_to_its_own_count(order):
    res = np.array([1e-5, 2 * math.pi / 4000, 0.0])  # a cart, a pole, a joint not quantised
    q = np.array([0.123456789, 0.5, 0.3333])
    expected = np.array([round(q[0] / res[0]) * res[0], round(q[1] / res[1]) * res[1], q[2]])
    assert expected[0] == pytest.approx(0.12346, abs=1e-15)
    np.testing.assert_array_equal(quantize(q, res), expected)
    cfg = SensorConfig(speed_filter_order=order)
    a, b = Sensors(cfg, 1e-3, 3, res), Sensors(cfg, 1e-3, 3, res)
    a.reset(np.zeros(3))
    b.reset(np.zeros(3))
    a.measure(q)
    np.testing.assert_array_equal(a.q_meas, expected)
    X, M = np.zeros((1, 6)), np.zeros((1, 6))
    compiled.sensors_measure(b)(q, np.zeros(6), X, M, 0)
    np.testing.assert_array_equal(M[0], a.meas)  # the compiled kernel reads the same counts
    with pytest.raises(Exception, match="expected 3 finite numbers >= 0"):
        Sensors(cfg, 1e-3, 3, [1e-5, -1.0, 0.0])


def _quant_torque(tmp_path, lines: dict[str, str]) -> float:
    """The analysis's quantisation torque of the paper's arm at a stable tuning, with
    resolution lines added to joint tables of robots/twolink.toml."""
    text = (ROOT / "robots" / "twolink.toml").read_text()
    for joint, line in lines.items():
        text = text.replace(f"[joints.{joint}]\n", f"[joints.{joint}]\n{line}\n")
    for name in ("twolink.urdf",):
        shutil.copy(ROOT / "robots" / name, tmp_path / name)
    side = tmp_path / f"side{len(list(tmp_path.glob('side*')))}.toml"
    side.write_text(text.replace("../studies/", str(ROOT / "studies") + "/"))
    a = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "study.sidecar": str(side)}))
    assert a.stable
    return a.quantization_torque_rms_nm[0]


def test_the_quantisation_figure_adds_each_joints_own_noise(tmp_path):
    # white noise of variance res_i^2 / 12 on each joint, independent: the torque variances add
    both = _quant_torque(tmp_path, {})
    only_a = _quant_torque(tmp_path, {"joint_B": "resolution = 0.0"})
    only_b = _quant_torque(tmp_path, {"joint_A": "resolution = 0.0"})
    assert only_a > 0 and only_b > 0
    assert both**2 == pytest.approx(only_a**2 + only_b**2, rel=1e-9)
    # and each joint's share scales with its own count
    twice_b = _quant_torque(tmp_path, {"joint_A": "resolution = 0.0",
                                       "joint_B": f"resolution = {2 * 2 * math.pi / 4000!r}"})
    assert twice_b == pytest.approx(2 * only_b, rel=1e-9)


def test_info_prints_a_prismatic_joints_units():
    res = runner.invoke(app, ["info", str(CARTPOLE)])
    assert res.exit_code == 0, res.output
    cart = next(line for line in res.output.splitlines() if line.strip().startswith("cart_slider"))
    pole = next(line for line in res.output.splitlines() if line.strip().startswith("pole_pivot"))
    assert "prismatic" in cart and "0 N/m" in cart and "N s/m" in cart and " kg " in cart + " "
    assert "10 N (urdf)" in cart and "N m" not in cart
    assert "revolute" in pole and "N m/rad" in pole and "N m s/rad" in pole
    assert "q0 = [0.0, 0.0] (m, rad)" in res.output


def test_a_prismatic_joints_residual_is_a_force_in_newtons():
    robot = Robot.load(CARTPOLE)
    robot.K[0, 0] = 5.0  # a spring on the cart, so that q0 off the rest is out of balance
    robot.P[:] = 0.0
    robot.P[1, 0] = 1.0  # the pole driven, the cart passive
    with pytest.raises(RobotError, match=r"joint 'cart_slider' has a residual force of 0\.5 N that"):
        linearize(robot, np.array([0.1, 0.0]), 0.001)


def test_a_prismatic_joints_divergence_is_in_metres():
    from mbctl.errors import SimulationError
    from mbctl.plant import Plant, PlantConfig

    robot = Robot.load(CARTPOLE)
    plant = Plant(robot, PlantConfig(substeps=1), 0.001)
    plant.reset(np.array([2.5, 0.0]))  # the cart past its rail's end (URDF limits +-2.4 m)
    with pytest.raises(SimulationError, match=r"joint 'cart_slider' at 2\.5 m left its limits \[-2\.4, 2\.4\] m$"):
        plant.step(np.zeros(1))
    plant.reset(np.array([0.0, 0.0]), v=np.array([60.0, 0.0]))  # 10x its 5 m/s velocity limit is 50 m/s
    with pytest.raises(SimulationError, match=r"joint 'cart_slider' at \S+ m/s, over its speed bound \(50 m/s\)"):
        plant.step(np.zeros(1))


def test_a_cart_studys_summary_gives_the_force_in_newtons(tmp_path):
    res = runner.invoke(app, ["study", str(CARTPOLE), "--ctrl", "std", "--no-record", "-q", "--out",
                              str(tmp_path / "run"), "--set", "study.duration=0.05", "--json"])
    assert res.exit_code == 0, res.output
    text = runner.invoke(app, ["study", str(CARTPOLE), "--ctrl", "std", "--no-record", "-q", "--out",
                               str(tmp_path / "run2"), "--set", "study.duration=0.05"]).output
    assert "max|tau| N  RMS tau N" in text and "Nm" not in text.splitlines()[1]
    import json

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["analysis"]["effort_units"] == ["N"]


def test_linearize_names_a_prismatic_joints_units():
    text = runner.invoke(app, ["linearize", str(CARTPOLE)]).output
    assert "linearised at q0 = [0.0, 0.0] (m, rad)" in text
    assert "(coordinates: cart_slider m, pole_pivot rad;" in text and "Me [kg m^2]" not in text
    # and the cart-pole's mass matrix is the textbook one: [[M + m, -m lc], [-m lc, I + m lc^2]]
    m, lc, length = 0.1, 0.5, 1.0
    lm = linearize(Robot.load(CARTPOLE), None, 0.001)
    np.testing.assert_allclose(lm.Me, [[1.1, -m * lc], [-m * lc, m * length**2 / 12 + m * lc**2]], rtol=1e-3)
    np.testing.assert_allclose(lm.Ke[1, 1], m * 9.81 * lc, rtol=1e-12)
