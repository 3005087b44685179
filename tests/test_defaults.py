"""The arm-derived reference (mbctl.defaults): its travel against the documented rule,
20 % of the arm's reach shared among the outputs (total travel 0.2 * reach / sqrt(n_out)
per output, centred on the outputs at q0), with the reach read from the URDF's joint
origins, independently of Pinocchio."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from mbctl.defaults import derived_reference
from mbctl.linear import linearize
from mbctl.robot import Robot

ROOT = Path(__file__).resolve().parents[1]
ARMS = ["twolink", "threelink", "threelink_2in", "fourlink", "hanging3"]


def urdf_reach(urdf: Path, tip_link: str) -> float:
    """Sum of the distances between consecutive joints from the first moving joint to the
    tip link: the norm of each joint origin's offset below the first moving joint (the
    distance between two joints fixed in one link depends on no angle)."""
    joints = {j.find("child").get("link"): j for j in ET.parse(urdf).getroot().iter("joint")}
    chain, link = [], tip_link
    while link in joints:  # up from the tip to the root
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    chain.reverse()
    first = next(i for i, j in enumerate(chain) if j.get("type") != "fixed")
    offsets = [np.array(j.find("origin").get("xyz").split(), float) for j in chain[first + 1:]]
    return float(sum(np.linalg.norm(o) for o in offsets))


@pytest.mark.parametrize("arm", ARMS)
def test_the_derived_move_travels_a_fifth_of_the_reach(arm):
    robot = Robot.load(ROOT / "robots" / f"{arm}.urdf")
    lm = linearize(robot, ts=0.001)
    reach = urdf_reach(robot.urdf_path, "tip")
    assert reach > 0.2
    table = derived_reference(robot, lm)
    start, stop = np.atleast_1d(table["start"]), np.atleast_1d(table["stop"])
    assert start.size == stop.size == lm.n_out
    np.testing.assert_allclose(stop - start, 0.2 * reach / np.sqrt(lm.n_out), rtol=0, atol=2e-6)
    np.testing.assert_allclose(0.5 * (start + stop), lm.y0, rtol=0, atol=1e-6)
    assert table["kind"] == "quintic"


def test_the_derived_move_is_sized_so_that_holding_either_end_needs_a_tenth_of_the_effort():
    """The upright pendubot (Spong's parameters: m1 = m2 = 1 kg, l1 = 1 m, lc1 = 0.5 m): a
    static pose with the tip at x has the passive, unsprung elbow's link vertical above it,
    so x = l1 sin(a) and the shoulder holds g (m1 lc1 + m2 l1) sin(a), by hand. A fifth of
    the reach (+-0.3 m) would need 22 % of the 20 N m limit; the derived move stops where
    it needs HOLD_FRACTION of it."""
    from mbctl import defaults

    robot = Robot.load(ROOT / "robots" / "pendubot_upright.urdf")
    lm = linearize(robot, None, 0.001)
    table = derived_reference(robot, lm)
    half = 0.5 * (table["stop"] - table["start"])
    g, m1, m2, l1, lc1, effort = 9.81, 1.0, 1.0, 1.0, 0.5, 20.0
    x_hand = l1 * defaults.HOLD_FRACTION * effort / (g * (m1 * lc1 + m2 * l1))  # sin(a) = x / l1
    assert 0.95 * x_hand <= half <= x_hand
    assert defaults.hold_torque_share(robot, lm, half) <= defaults.HOLD_FRACTION * (1 + 1e-3)
    assert defaults.hold_torque_share(robot, lm, 0.3) == pytest.approx(g * 1.5 * 0.3 / effort, rel=2e-3)


@pytest.mark.parametrize("arm", ARMS)
def test_arms_whose_ends_need_little_torque_keep_a_fifth_of_the_reach(arm):
    """The shipped arms (horizontal or spring-held) need less than HOLD_FRACTION of their
    limit at either end: their derived move is unchanged (the first test above)."""
    from mbctl import defaults

    robot = Robot.load(ROOT / "robots" / f"{arm}.urdf")
    lm = linearize(robot, ts=0.001)
    half = 0.5 * defaults.TRAVEL_FRACTION * defaults.reach(robot, lm.q0) / np.sqrt(lm.n_out)
    assert defaults.hold_torque_share(robot, lm, half) < defaults.HOLD_FRACTION
