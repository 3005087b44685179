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
