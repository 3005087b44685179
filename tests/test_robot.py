"""Stage 1 (mbctl.robot): M(q), kinematics, sidecar facts and error messages, against
hand-derived answers."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from conftest import G, planar_chain_mass_matrix
from mbctl.errors import RobotError
from mbctl.robot import Robot

CONFIGS = [
    (0.0, 0.0),
    (0.3, 0.0),
    (0.0, 0.7),
    (-1.1, 2.4),
    (2.0, -np.pi / 2),
    (0.4, np.pi),
]


# ---------------------------------------------------------------------- two-link M(q)
@pytest.mark.parametrize("q", CONFIGS)
def test_twolink_mass_matrix_matches_hand_lagrangian(twolink, hand, q):
    M = twolink.mass_matrix(q)
    np.testing.assert_allclose(M, hand.M(q), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(M, M.T)


def test_twolink_mass_matrix_known_numbers_at_zero(hand):
    """Regression on the hand model itself (Table 1 values worked out on paper)."""
    np.testing.assert_allclose(
        hand.M((0.0, 0.0)),
        [[0.028243341666666667, 0.0130386], [0.0130386, 0.006174425]],
        rtol=1e-12,
    )


def test_twolink_armature_only_on_joint_A(twolink, hand):
    """Jm enters M[0, 0] only: M(q) - (M without Jm) = diag(Jm, 0)."""
    twolink.model.armature[:] = 0.0
    no_rotor = twolink.mass_matrix((0.2, 0.5))
    from dataclasses import replace

    np.testing.assert_allclose(no_rotor, replace(hand, Jm=0.0).M((0.2, 0.5)), rtol=1e-12)


# ---------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("q", CONFIGS)
def test_twolink_tip_x_and_jacobian_match_hand(twolink, hand, q):
    np.testing.assert_allclose(twolink.outputs(q), [hand.tip_x(q)], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        twolink.output_jacobian(q), [hand.dtip_x(q)], rtol=1e-12, atol=1e-15
    )


def test_horizontal_arms_have_no_gravity(twolink, threelink):
    assert np.all(twolink.gravity((0.4, -1.0)) == 0.0)
    assert np.all(threelink.gravity((0.4, -1.0, 0.3)) == 0.0)


def test_twolink_nonlinear_effects_match_hand_coriolis(twolink, hand):
    """d(q, q') from the Christoffel symbols of the hand M(q): with
    h = l1 sin(q2) (m2 l2/2 + m_tip l2),  d = [-h (2 q1' q2' + q2'^2), h q1'^2]."""
    q, v = np.array([0.3, 0.8]), np.array([1.5, -2.0])
    h = hand.l1 * np.sin(q[1]) * (hand.m2 * hand.l2 / 2 + hand.m_tip * hand.l2)
    expected = [-h * (2 * v[0] * v[1] + v[1] ** 2), h * v[0] ** 2]
    np.testing.assert_allclose(twolink.nonlinear_effects(q, v), expected, rtol=1e-12)


# ---------------------------------------------------------------------- three-link M(q)
@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0), (0.3, -0.5, 1.2), (-2.0, 2.5, -0.7)])
def test_threelink_mass_matrix_matches_hand(threelink, q):
    expected = planar_chain_mass_matrix(
        q, masses=(0.050, 0.030, 0.020), lengths=(0.150, 0.130, 0.120), m_tip=0.100,
        armature=(2.7e-5, 0.0, 0.0),
    )
    np.testing.assert_allclose(threelink.mass_matrix(q), expected, rtol=1e-12)


def test_planar_chain_helper_reproduces_twolink_closed_form(hand):
    q = (0.4, -1.3)
    M = planar_chain_mass_matrix(
        q, (hand.m1, hand.m2), (hand.l1, hand.l2), hand.m_tip, (hand.Jm, 0.0)
    )
    np.testing.assert_allclose(M, hand.M(q), rtol=1e-12)


# ---------------------------------------------------------------------- sidecar facts
def test_twolink_sidecar_facts(twolink, hand):
    assert twolink.joint_names == ("joint_A", "joint_B")
    assert (twolink.n, twolink.n_in, twolink.n_out) == (2, 1, 1)
    np.testing.assert_array_equal(twolink.P, hand.P)
    np.testing.assert_array_equal(twolink.K, hand.K)
    np.testing.assert_array_equal(twolink.D, hand.D)
    np.testing.assert_array_equal(twolink.q_rest, [0.0, 0.0])
    np.testing.assert_array_equal(twolink.effort_limit, [3.2])
    np.testing.assert_array_equal(twolink.actuated, [0])
    np.testing.assert_array_equal(twolink.passive, [1])
    assert twolink.output_labels == ("tip.x",)


def test_threelink_sidecar_facts(threelink):
    np.testing.assert_array_equal(threelink.P, [[1.0], [0.0], [0.0]])
    np.testing.assert_array_equal(np.diag(threelink.K), [0.0, 0.30, 0.20])
    np.testing.assert_array_equal(np.diag(threelink.D), [0.0, 2.0e-4, 1.0e-4])
    np.testing.assert_array_equal(threelink.passive, [1, 2])
    np.testing.assert_array_equal(threelink.effort_limit, [3.2])


def test_payload_delta_and_stiffness_scale(robots_dir, hand):
    """payload_delta adds a point mass at the tip: M(q) of a heavier hand model."""
    from dataclasses import replace

    r = Robot.load(robots_dir / "twolink.urdf", payload_delta=0.05, stiffness_scale=1.2)
    q = (0.2, 0.9)
    np.testing.assert_allclose(r.mass_matrix(q), replace(hand, m_tip=0.30).M(q), rtol=1e-12)
    np.testing.assert_allclose(np.diag(r.K), [0.0, 1.2 * hand.ks], rtol=1e-15)


# ---------------------------------------------------------------------- pose_for_output
@pytest.mark.parametrize("y", [0.1, -0.2, 0.0])
def test_pose_for_output_twolink(twolink, hand, y):
    q = twolink.pose_for_output(y)
    assert abs(twolink.outputs(q)[0] - y) < 1e-12
    assert abs(q[1] - twolink.q_rest[1]) < 1e-12  # passive joint at its spring rest
    # With q2 = 0 the hand kinematics give q1 = asin(-y / (l1 + l2)).
    assert q[0] == pytest.approx(np.arcsin(-y / (hand.l1 + hand.l2)), abs=1e-10)


def test_pose_for_output_threelink(threelink):
    q = threelink.pose_for_output(0.15)
    assert abs(threelink.outputs(q)[0] - 0.15) < 1e-12
    np.testing.assert_allclose(q[1:], 0.0, atol=1e-12)
    assert q[0] == pytest.approx(np.arcsin(-0.15 / 0.40), abs=1e-10)


def test_find_equilibrium_vertical_arm_matches_hand_statics(gravity_twolink, hand):
    """Vertical arm, joint A held at 0.2 rad: the passive joint settles where
    ks qB + g (m2 l2/2 + m_tip l2) cos(qA + qB) = 0 (spring against gravity)."""
    r = gravity_twolink
    q = r.find_equilibrium([0.2, -0.5])
    assert q[0] == 0.2
    gB = G * (hand.m2 * hand.l2 / 2 + hand.m_tip * hand.l2)
    assert abs(hand.ks * q[1] + gB * np.cos(q[0] + q[1])) < 1e-12
    _, res = r.static_residual(q)
    assert np.abs(res).max() < 1e-12


def test_find_equilibrium_vertical_arm_from_spring_rest(gravity_twolink, hand):
    """From the spring rest an undamped Newton step overshoots to qB = -3.9 where the
    Jacobian changes sign and diverges; the equilibrium qB = -1.2027 must still be found."""
    q = gravity_twolink.find_equilibrium([0.2, 0.0])
    gB = G * (hand.m2 * hand.l2 / 2 + hand.m_tip * hand.l2)
    assert abs(hand.ks * q[1] + gB * np.cos(q[0] + q[1])) < 1e-12


def test_pose_for_output_out_of_reach(twolink):
    with pytest.raises(RobotError, match="out of reach"):
        twolink.pose_for_output(0.5)  # l1 + l2 = 0.325 m


# ---------------------------------------------------------------------- bad inputs
def _copy_twolink(tmp_path, robots_dir, name="arm", sidecar=True):
    urdf = tmp_path / f"{name}.urdf"
    shutil.copy(robots_dir / "twolink.urdf", urdf)
    if sidecar:
        shutil.copy(robots_dir / "twolink.toml", tmp_path / f"{name}.toml")
    return urdf


@pytest.mark.parametrize(
    "garbage", ["<robot name='x'><link name=", "this is not XML at all", "<robot/>"]
)
def test_broken_urdf(tmp_path, robots_dir, garbage):
    urdf = tmp_path / "broken.urdf"
    urdf.write_text(garbage)
    shutil.copy(robots_dir / "twolink.toml", tmp_path / "broken.toml")
    with pytest.raises(RobotError) as exc:
        Robot.load(urdf)
    msg = str(exc.value)
    assert str(urdf) in msg
    assert "not a valid URDF" in msg


def test_missing_urdf(tmp_path):
    with pytest.raises(RobotError, match=r"nowhere\.urdf: URDF file not found"):
        Robot.load(tmp_path / "nowhere.urdf")


def test_urdf_without_sidecar_says_what_to_add(tmp_path, robots_dir):
    urdf = _copy_twolink(tmp_path, robots_dir, sidecar=False)
    with pytest.raises(RobotError) as exc:
        Robot.load(urdf)
    msg = str(exc.value)
    assert "no actuation sidecar" in msg
    assert str(tmp_path / "arm.toml") in msg
    assert "[joints.<name>]" in msg and "actuated" in msg and "[output]" in msg


def _sidecar_with(tmp_path, robots_dir, old, new):
    text = (robots_dir / "twolink.toml").read_text()
    assert old in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new))
    return path


def test_sidecar_names_unknown_joint(tmp_path, robots_dir):
    side = _sidecar_with(
        tmp_path, robots_dir, "[output]", "[joints.joint_C]\nactuated = false\n\n[output]"
    )
    with pytest.raises(RobotError) as exc:
        Robot.load(robots_dir / "twolink.urdf", side)
    msg = str(exc.value)
    assert str(side) in msg
    assert "joints.joint_C does not exist in twolink.urdf" in msg
    assert "joint_A, joint_B" in msg


def test_sidecar_missing_a_joint(tmp_path, robots_dir):
    side = _sidecar_with(tmp_path, robots_dir, "[joints.joint_B]", "[joints.joint_X]")
    with pytest.raises(RobotError, match="joint_X does not exist"):
        Robot.load(robots_dir / "twolink.urdf", side)


@pytest.mark.parametrize("old, new, expected", [
    ("stiffness = 0.1772", "stiffness = -0.1772", ["joints.joint_B.stiffness = -0.1772 is negative"]),
    ("stiffness = 0.1772", "stifness = 0.1772", ["unknown key joints.joint_B.stifness"]),
    # the missing frame is named, and the frames that do exist are listed
    ('frames = ["tip"]', 'frames = ["tool0"]', ["output frame 'tool0' does not exist in twolink.urdf", "tip"]),
], ids=["negative-stiffness", "unknown-key", "missing-output-frame"])
def test_a_bad_sidecar_value_is_named_with_its_file(tmp_path, robots_dir, old, new, expected):
    side = _sidecar_with(tmp_path, robots_dir, old, new)
    with pytest.raises(RobotError) as exc:
        Robot.load(robots_dir / "twolink.urdf", side)
    msg = str(exc.value)
    assert str(side) in msg
    for part in expected:
        assert part in msg


def test_bad_output_axis(tmp_path, robots_dir):
    side = _sidecar_with(tmp_path, robots_dir, 'axes = ["x"]', 'axes = ["w"]')
    with pytest.raises(RobotError, match=r"output\.axes has 'w'"):
        Robot.load(robots_dir / "twolink.urdf", side)


def test_sidecar_not_toml(tmp_path, robots_dir):
    side = tmp_path / "bad.toml"
    side.write_text("[joints.joint_A\nactuated = ")
    with pytest.raises(RobotError, match="not valid TOML"):
        Robot.load(robots_dir / "twolink.urdf", side)


def test_wrong_q0_length(tmp_path, robots_dir):
    side = _sidecar_with(tmp_path, robots_dir, "q0 = [0.0, 0.0]", "q0 = [0.0]")
    r = Robot.load(robots_dir / "twolink.urdf", side)
    with pytest.raises(RobotError, match=r"linearization\.q0 has 1 values; expected 2"):
        r.default_q0()


def test_gravity_residual_value_in_not_equilibrium_message(gravity_twolink, hand):
    """Known answer for the vertical arm: the passive joint feels
    g (m2 l2 / 2 + m_tip l2) cos(q1 + q2) at rest, which no actuator can hold."""
    from mbctl.linear import linearize

    with pytest.raises(RobotError) as exc:
        linearize(gravity_twolink, [0.0, 0.0])
    msg = str(exc.value)
    assert "not an equilibrium" in msg and "'joint_B'" in msg
    value = float(re.search(r"residual torque of (\S+) N m", msg).group(1))
    expected = G * (hand.m2 * hand.l2 / 2 + hand.m_tip * hand.l2)
    assert value == pytest.approx(expected, rel=5e-4)  # printed with 4 digits


def test_robot_from_text_equals_robot_from_files_without_touching_disk(robots_dir, tmp_path, monkeypatch):
    """A sweep worker builds the robot from the shipped URDF and sidecar text."""
    urdf_text = (robots_dir / "twolink.urdf").read_text()
    sidecar_text = (robots_dir / "twolink.toml").read_text()
    monkeypatch.chdir(tmp_path)  # the names below exist nowhere on this machine
    for kw in ({}, {"payload_scale": 1.3, "stiffness_scale": 0.8}):
        ref = Robot.load(robots_dir / "twolink.urdf", **kw)
        txt = Robot.load("/nowhere/twolink.urdf", urdf_text=urdf_text, sidecar_text=sidecar_text, **kw)
        assert txt.joint_names == ref.joint_names and txt.output_labels == ref.output_labels
        q = np.array([0.3, -0.2])
        np.testing.assert_array_equal(txt.mass_matrix(q), ref.mass_matrix(q))
        np.testing.assert_array_equal(txt.K, ref.K)
        np.testing.assert_array_equal(txt.outputs(q), ref.outputs(q))
    assert str(txt.urdf_path) == "/nowhere/twolink.urdf"
    with pytest.raises(RobotError, match="nowhere/twolink.toml: not valid TOML"):
        Robot.load("/nowhere/twolink.urdf", urdf_text=urdf_text, sidecar_text="[joints\n")
    with pytest.raises(RobotError, match="nowhere/twolink.urdf: not a valid URDF"):
        Robot.load("/nowhere/twolink.urdf", urdf_text="<robot", sidecar_text=sidecar_text)
