"""Locking joints (`locked = <position>` in the sidecar, Pinocchio's reduced model) against
the same URDF edited by hand: the locked joints made `fixed` at the same angle."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from mbctl.errors import RobotError
from mbctl.linear import linearize
from mbctl.robot import Robot, resolve_urdf

UR5 = "example-robot-data:ur_description/urdf/ur5_robot.urdf"
ROOT = Path(__file__).resolve().parents[1]
# the UR5 chain of robots/ur5_robot.toml, at a bent pose with the three other joints locked
# away from 0 (each of their URDF origins has rpy = 0, so the locked joint is its origin
# rotated about its axis by the angle)
LOCKS = {"shoulder_pan_joint": ("z", 0.4), "wrist_2_joint": ("z", -0.3), "wrist_3_joint": ("y", 0.2)}
MOVING = """
[joints.shoulder_lift_joint]
actuated = true
armature = 0.1
[joints.elbow_joint]
actuated = false
stiffness = 50.0
damping = 0.5
[joints.wrist_1_joint]
actuated = false
stiffness = 5.0
damping = 0.05
[output]
frames = ["tool0"]
axes = ["x"]
"""


def _fixed_urdf(tmp_path: Path) -> Path:
    """The UR5 URDF with the LOCKS joints made fixed at their angles."""
    root = ET.parse(resolve_urdf(UR5)).getroot()
    for joint in root.findall("joint"):  # not the <transmission>s' <joint> references
        if joint.get("name") in LOCKS:
            axis, angle = LOCKS[joint.get("name")]
            origin = joint.find("origin")
            assert [float(x) for x in origin.get("rpy").split()] == [0.0, 0.0, 0.0]
            assert joint.find("axis").get("xyz").split() == {"y": ["0", "1", "0"], "z": ["0", "0", "1"]}[axis]
            joint.set("type", "fixed")
            origin.set("rpy", {"y": f"0 {angle!r} 0", "z": f"0 0 {angle!r}"}[axis])
    path = tmp_path / "ur5_fixed.urdf"
    path.write_text(ET.tostring(root, encoding="unicode"))
    return path


def _linear_models(tmp_path):
    locked = tmp_path / "locked.toml"
    locked.write_text(MOVING + "".join(f"[joints.{name}]\nlocked = {angle!r}\n" for name, (_, angle) in LOCKS.items()))
    fixed_side = tmp_path / "ur5_fixed.toml"
    fixed_side.write_text(MOVING)
    a = Robot.load(UR5, locked)
    b = Robot.load(_fixed_urdf(tmp_path), fixed_side)
    q0 = np.array([1.2, 0.3, -0.4])
    # the same springs' rest at a balanced pose: solve the passive joints on one, use it on both
    q0 = a.find_equilibrium(q0)
    return a, b, linearize(a, q0, 0.001), linearize(b, q0, 0.001)


def test_locking_gives_the_model_of_the_urdf_edited_to_fixed(tmp_path):
    a, b, la, lb = _linear_models(tmp_path)
    assert a.joint_names == b.joint_names == ("shoulder_lift_joint", "elbow_joint", "wrist_1_joint")
    assert a.notes == ()  # every joint named: nothing locked by default
    for key in ("Me", "De", "Ke", "Ac", "Bc", "Cc", "Ad", "Bd", "Cd"):
        A, B = getattr(la, key), getattr(lb, key)
        assert np.allclose(A, B, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(B).max())), key
    np.testing.assert_allclose(la.u0, lb.u0, rtol=1e-9)
    np.testing.assert_allclose(la.y0, lb.y0, atol=1e-12)
    fa = sorted((m.freq_hz, m.damping_ratio) for m in la.modes())
    fb = sorted((m.freq_hz, m.damping_ratio) for m in lb.modes())
    np.testing.assert_allclose(fa, fb, rtol=1e-8)
    # and the nonlinear model agrees away from q0 (a locked angle that was ignored would not)
    q, v = la.q0 + np.array([0.2, -0.3, 0.5]), np.array([0.4, -1.0, 2.0])
    np.testing.assert_allclose(a.forward_dynamics(q, v, [1.0]), b.forward_dynamics(q, v, [1.0]), rtol=1e-9)
    np.testing.assert_allclose(a.outputs(q), b.outputs(q), atol=1e-12)


def test_a_joint_the_sidecar_does_not_name_is_locked_at_zero_with_a_note(tmp_path):
    side = tmp_path / "ur5.toml"
    side.write_text(MOVING)
    robot = Robot.load(UR5, side)
    assert robot.joint_names == ("shoulder_lift_joint", "elbow_joint", "wrist_1_joint")
    assert len(robot.notes) == 1
    for name in LOCKS:
        assert name in robot.notes[0]
    assert "locked at 0" in robot.notes[0]
    explicit = tmp_path / "explicit.toml"
    explicit.write_text(MOVING + "".join(f"[joints.{name}]\nlocked = 0.0\n" for name in LOCKS))
    q = np.array([1.0, 0.2, -0.1])
    np.testing.assert_allclose(Robot.load(UR5, explicit).mass_matrix(q), robot.mass_matrix(q), rtol=1e-12)


@pytest.mark.parametrize("extra, message", [
    ("[joints.wrist_3_joint]\nlocked = 0.1\nactuated = false\n", "joints.wrist_3_joint is locked = 0.1 and also gives actuated"),
    ("[joints.wrist_9_joint]\nlocked = 0.1\n", "joints.wrist_9_joint does not exist in ur5_robot.urdf"),
    ("[joints.wrist_3_joint]\nlocked = \"up\"\n", "joints.wrist_3_joint.locked"),
])
def test_bad_locks_are_one_line_errors(tmp_path, extra, message):
    side = tmp_path / "ur5.toml"
    side.write_text(MOVING + extra)
    with pytest.raises(RobotError, match=message.replace(".", r"\.")):
        Robot.load(UR5, side)


def test_locking_every_joint_is_an_error(tmp_path):
    side = tmp_path / "all.toml"
    side.write_text("[joints.joint_A]\nlocked = 0.0\n[joints.joint_B]\nlocked = 0.0\n"
                    "[output]\nframes = [\"tip\"]\naxes = [\"x\"]\n")
    with pytest.raises(RobotError, match="every joint of twolink.urdf is locked"):
        Robot.load(ROOT / "robots" / "twolink.urdf", side)


def test_a_continuous_joint_is_read_as_revolute_with_a_note():
    cont = Robot.load("example-robot-data:double_pendulum_description/urdf/double_pendulum_continuous.urdf",
                      ROOT / "robots" / "double_pendulum_continuous.toml")
    rev = Robot.load("example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf",
                     ROOT / "robots" / "double_pendulum.toml")
    assert cont.n == 2 and len(cont.notes) == 2 and "continuous" in cont.notes[0]
    la, lb = linearize(cont, ts=0.001), linearize(rev, ts=0.001)
    np.testing.assert_allclose(la.Ac, lb.Ac, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(la.Bc, lb.Bc, rtol=1e-12, atol=1e-12)


def test_study_and_info_say_which_joints_were_locked_by_default(tmp_path):
    from typer.testing import CliRunner

    from mbctl.cli import app

    side = tmp_path / "ur5.toml"
    side.write_text(MOVING + "[linearization]\nq0 = [1.5707963267948966, 0.0, 0.0]\n")
    runner = CliRunner()
    res = runner.invoke(app, ["info", UR5, "--sidecar", str(side), "--find-equilibrium"])
    assert res.exit_code == 0, res.output
    assert "note: ur5.toml does not name shoulder_pan_joint, wrist_2_joint, wrist_3_joint: locked at 0" in res.output
    # a study file of its own (no derived design: the note is the loading's, not the rules')
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nrobot = "{UR5}"\nsidecar = "{side}"\nduration = 0.02\nfind_equilibrium = true\n'
                     '[reference]\nstart = -0.0935\nstop = -0.0930\nmove_time = 0.02\nrest_time = 0.0\n'
                     '[mpc]\nNp = 20\nR = 1.0\n')
    res = runner.invoke(app, ["study", str(study), "--ctrl", "std", "--no-record", "-q", "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    assert "mbctl: warning: ur5.toml does not name shoulder_pan_joint, wrist_2_joint, wrist_3_joint" in res.output
