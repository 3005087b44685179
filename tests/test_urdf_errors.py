"""A URDF that urdfdom rejects: one line with urdfdom's own reason and what to do; an SDF
file: "SDF is not supported"."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.errors import RobotError
from mbctl.robot import Robot

ROOT = Path(__file__).resolve().parents[1]
TWOLINK = (ROOT / "robots" / "twolink.urdf").read_text()
runner = CliRunner()
SDF = '<?xml version="1.0"?>\n<!-- an SDFormat model -->\n<sdf version="1.7"><model name="a"><link name="l"/></model></sdf>\n'


def _urdf(tmp_path: Path, text: str, name: str = "arm.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    shutil.copy(ROOT / "robots" / "twolink.toml", path.with_suffix(".toml"))
    return path


@pytest.mark.parametrize("text, expected", [
    # a joint hung on a world link that is not declared: urdfdom says what to do itself
    (TWOLINK.replace('<link name="base_link"/>', '<link name="base_link"/>\n<joint name="w" type="fixed">'
                     '<parent link="world"/><child link="base_link"/></joint>'),
     'parent link [world] of joint [w] not found'),
    (TWOLINK.replace('<child link="link2"/>', '<child link="link9"/>'),
     'child link [link9] of joint [joint_B] not found; add <link name="link9"/>, or make the <child> of '
     'joint joint_B a link that exists'),
    (TWOLINK.replace('type="revolute"', 'type="wobbly"', 1),
     "Joint [joint_A] has no known type [wobbly]; a joint's type is revolute, prismatic, continuous or fixed"),
    (TWOLINK.replace("</robot>", ""), "not well-formed XML near line 20 (urdfdom: XML_ERROR_PARSING"),
    ("this is not XML at all", "not well-formed XML near line 1"),
    ('<?xml version="1.0"?>\n<robo name="x"/>\n', "Could not find the 'robot' element in the xml file; "
     'a URDF\'s root element is <robot name="...">'),
    (TWOLINK.replace('<mass value="0.050"/>', '<mass value="nan"/>'), "Inertial: mass [nan] is not a float"),
], ids=["no-world-link", "no-child-link", "unknown-joint-type", "unclosed-robot", "not-xml", "no-robot-element",
        "nan-mass"])
def test_urdfdoms_reason_and_what_to_do(tmp_path, text, expected):
    path = _urdf(tmp_path, text)
    with pytest.raises(RobotError) as exc:
        Robot.load(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: not a valid URDF: ") and expected in msg, msg
    assert "\n" not in msg and "model.cpp" not in msg  # one line, without urdfdom's source locations
    if "[world]" in expected:
        assert 'add "<link name="world" />"' in msg
    # the same from text (a sweep's workers get the URDF as text)
    with pytest.raises(RobotError, match="not a valid URDF: "):
        Robot.load(path, urdf_text=text, sidecar_text=path.with_suffix(".toml").read_text())


@pytest.mark.parametrize("name", ["arm.sdf", "arm.urdf"])
def test_an_sdf_file_is_named_as_such(tmp_path, name):
    path = tmp_path / name
    path.write_text(SDF)  # and no sidecar: the SDF is what to report
    res = runner.invoke(app, ["info", str(path)])
    assert res.exit_code == 1
    assert res.output.strip() == f"mbctl: error: {path}: SDF is not supported; convert it to URDF (mbctl reads URDF only)"
