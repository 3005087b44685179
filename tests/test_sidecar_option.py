"""--sidecar on every command that loads an arm, and one rule for a linked URDF's sidecar
(the one beside the link) in all of them."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbctl.cli import app, load_target
from mbctl.study import load_study, study_for_urdf

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "robots"
runner = CliRunner()


def _stiff_sidecar(tmp_path: Path) -> Path:
    """robots/twolink.toml with a stiffer spring, elsewhere (so only --sidecar finds it)."""
    path = tmp_path / "elsewhere" / "stiff.toml"
    path.parent.mkdir()
    path.write_text((ROBOTS / "twolink.toml").read_text().replace("stiffness = 0.1772", "stiffness = 0.9")
                    .replace('study = "../studies/paper_fig2.toml"', f'study = "{ROOT / "studies" / "paper_fig2.toml"}"'))
    return path


@pytest.mark.parametrize("target", [str(ROBOTS / "twolink.urdf"), str(ROOT / "studies" / "paper_fig2.toml")])
def test_the_sidecar_option_reaches_the_study_of_a_urdf_and_of_a_study_file(target, tmp_path):
    side = _stiff_sidecar(tmp_path)
    config = load_target(target, None, sidecar=side)
    assert config.sidecar == str(side)
    assert load_target(target, None).sidecar in (None, "")


def test_study_runs_with_the_sidecar_option(tmp_path):
    side = _stiff_sidecar(tmp_path)
    out = tmp_path / "run"
    res = runner.invoke(app, ["study", str(ROBOTS / "twolink.urdf"), "--sidecar", str(side), "--ctrl", "std",
                              "--no-record", "-q", "--out", str(out), "--set", "study.duration=0.05"])
    assert res.exit_code == 0, res.output
    written = tomllib.loads((out / "study.toml").read_text())
    assert written["study"]["sidecar"] == str(side)


def test_analyze_uses_the_sidecar_option(tmp_path):
    side = _stiff_sidecar(tmp_path)
    args = ["analyze", str(ROBOTS / "twolink.urdf"), "--json", "--set", "mpc.Np=200", "--set", "mpc.R=100"]
    plain = runner.invoke(app, args)
    stiff = runner.invoke(app, args + ["--sidecar", str(side)])
    assert plain.exit_code == 0 and stiff.exit_code == 0, plain.output + stiff.output
    assert json.loads(plain.output)["poles"] != json.loads(stiff.output)["poles"]


@pytest.mark.parametrize("command", ["study", "analyze", "tune", "sweep", "info"])
def test_every_command_takes_the_sidecar_option_and_names_a_missing_one(command, tmp_path):
    missing = tmp_path / "nowhere.toml"
    args = [command, str(ROBOTS / "twolink.urdf"), "--sidecar", str(missing)]
    if command == "sweep":
        args += ["--vary", "mpc.R=1,2"]
    res = runner.invoke(app, args)
    assert res.exit_code == 1
    assert f"{missing}: sidecar file not found" in res.output


def test_a_linked_urdf_takes_the_sidecar_beside_the_link_in_every_command(tmp_path, monkeypatch):
    link = ROBOTS / "pendubot.urdf"
    assert link.is_symlink() and os.readlink(link) == "acrobot.urdf"
    config = study_for_urdf(str(link))
    assert config.robot == str(link) and config.sidecar in (None, "")
    # a study file that names the link, relative to itself
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nrobot = "{os.path.relpath(link, tmp_path)}"\n')
    assert load_study(study).robot == str(link)
    # info, and analyze (which builds the controller from the study): the shoulder is driven
    res = runner.invoke(app, ["info", str(link)])
    assert res.exit_code == 0 and "(sidecar " + str(ROBOTS / "pendubot.toml") in res.output, res.output
    from mbctl.study import prepare

    robot = prepare(config).model_robot
    assert robot.sidecar.path == ROBOTS / "pendubot.toml"
    assert robot.joint_names[robot.actuated[0]] == "shoulder"
