"""The command line, run in-process with typer's CliRunner and as a real subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl.cli import app

ROOT = Path(__file__).resolve().parents[1]
TWOLINK = str(ROOT / "robots" / "twolink.urdf")
runner = CliRunner()

LINEAR_KEYS = {"Me", "De", "Ke", "P", "Ac", "Bc", "Cc", "Ad", "Bd", "Cd", "poles", "zeros", "ts"}
SUMMARY_KEYS = {
    "e_max_mm", "e_rms_mm", "tau_max_nm", "tau_rms_nm", "solve_us_median", "solve_us_p99",
    "fallbacks", "band_violations",
}


def _short_study(tmp_path, extra: str = "", controllers='["std", "erd"]') -> Path:
    path = tmp_path / "short.toml"
    path.write_text(
        f"""
[study]
name = "short"
robot = "{TWOLINK}"
controllers = {controllers}
duration = 0.3

[reference]
kind = "quintic"
move_time = 0.5
rest_time = 0.0
{extra}
"""
    )
    return path


def test_linearize_json_has_every_key_and_consistent_shapes():
    res = runner.invoke(app, ["linearize", TWOLINK, "--ts", "0.001", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert LINEAR_KEYS <= set(d)
    assert np.shape(d["Ad"]) == (4, 4) and np.shape(d["Bd"]) == (4, 1) and np.shape(d["Cd"]) == (1, 4)
    assert d["ts"] == 0.001
    assert all(len(p) == 2 for p in d["poles"])
    # one right-half-plane zero: the arm is non-minimum phase
    assert sum(z[0] > 0 for z in d["zeros"]) == 1


def test_linearize_at_overrides_the_point():
    res = runner.invoke(app, ["linearize", TWOLINK, "--json", "--at", "0.3,0"])
    d = json.loads(res.output)
    assert d["q0"] == [0.3, 0.0]
    np.testing.assert_allclose(d["Cc"][0][0], -(0.170 + 0.155) * np.cos(0.3), rtol=1e-12)


def test_info_reports_modes_zeros_and_non_minimum_phase():
    res = runner.invoke(app, ["info", TWOLINK])
    assert res.exit_code == 0, res.output
    assert "passive" in res.output and "actuated" in res.output
    assert "mode 1:" in res.output and "Hz" in res.output
    assert "non-minimum phase: yes" in res.output


def test_study_runs_and_prints_json_summary(tmp_path):
    out = tmp_path / "run"
    res = runner.invoke(app, ["study", str(_short_study(tmp_path)), "--json", "--out", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert set(summary) == {"std", "erd"}
    for m in summary.values():
        assert SUMMARY_KEYS <= set(m)
        assert np.isfinite(m["e_max_mm"]) and m["e_max_mm"] >= m["e_rms_mm"] > 0
    files = sorted(p.name for p in out.iterdir())
    assert files == ["erd.npz", "erd.rrd", "std.npz", "std.rrd", "study.toml", "summary.json"]
    saved = json.loads((out / "summary.json").read_text())
    assert saved["controllers"]["erd"]["e_max_mm"] == summary["erd"]["e_max_mm"]


def test_study_table_prints_improvement_and_how_to_open(tmp_path):
    res = runner.invoke(
        app, ["study", str(_short_study(tmp_path)), "--out", str(tmp_path / "r"), "--no-record", "-q"]
    )
    assert res.exit_code == 0, res.output
    assert "improvement over std" in res.output
    assert "max|e| mm" in res.output


def test_study_ctrl_option_overrides_the_file(tmp_path):
    res = runner.invoke(
        app,
        ["study", str(_short_study(tmp_path)), "--ctrl", "preview", "--json", "--no-record",
         "--out", str(tmp_path / "r")],
    )
    assert res.exit_code == 0, res.output
    assert set(json.loads(res.stdout)) == {"preview"}


def _one_line_error(res, *needles):
    """One error line (pre-flight warnings, on their own lines, may come before it)."""
    assert res.exit_code != 0
    err = "\n".join(l for l in res.stderr.strip().splitlines() if not l.startswith("mbctl: warning: "))
    assert err.count("\n") == 0, err
    assert err.startswith("mbctl: error: ")
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in err, err


def test_unknown_controller_lists_valid_names(tmp_path):
    res = runner.invoke(app, ["study", TWOLINK, "--ctrl", "mystery", "--out", str(tmp_path / "x")])
    _one_line_error(res, "'mystery'", "bench2", "erd", "preview", "std")
    assert not (tmp_path / "x").exists()


def test_unknown_study_key_is_named(tmp_path):
    path = _short_study(tmp_path, extra="\n[mpc]\nNp = 50\nhorizon = 3\n")
    res = runner.invoke(app, ["study", str(path)])
    _one_line_error(res, str(path), "mpc.horizon")


def test_missing_study_key_is_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[study]\nname = "x"\n')
    res = runner.invoke(app, ["study", str(path)])
    _one_line_error(res, "study.robot")


def test_nc_greater_than_np_is_rejected(tmp_path):
    path = _short_study(tmp_path, extra="\n[mpc]\nNp = 10\nNc = 20\n")
    res = runner.invoke(app, ["study", str(path)])
    _one_line_error(res, "mpc.Nc = 20", "mpc.Np = 10")


def test_wrong_type_and_negative_values_are_named(tmp_path):
    res = runner.invoke(app, ["study", str(_short_study(tmp_path, extra="\n[mpc]\nNp = 1.5\n"))])
    _one_line_error(res, "mpc.Np", "integer")
    res = runner.invoke(app, ["study", str(_short_study(tmp_path, extra="\n[plant]\nactuator_tau = -1\n"))])
    _one_line_error(res, "plant.actuator_tau")


def test_missing_urdf_and_bad_sidecar_are_one_line(tmp_path):
    res = runner.invoke(app, ["info", str(tmp_path / "nothing.urdf")])
    _one_line_error(res, "nothing.urdf", "not found")
    urdf = tmp_path / "arm.urdf"
    urdf.write_text((ROOT / "robots" / "twolink.urdf").read_text())
    res = runner.invoke(app, ["info", str(urdf)])
    _one_line_error(res, "arm.toml")  # says which sidecar to create
    side = (ROOT / "robots" / "twolink.toml").read_text().replace("stiffness = 0.1772", "stiffness = -0.1772")
    side = side.replace('"../studies/', f'"{ROOT}/studies/')
    (tmp_path / "arm.toml").write_text(side)
    res = runner.invoke(app, ["info", str(urdf)])
    _one_line_error(res, "joints.joint_B.stiffness", "negative")


def test_diverging_simulation_is_one_line_and_keeps_every_outcome(tmp_path):
    # The plant's payload nearly gone (0.01 kg of 0.25 kg) under the nominal controller:
    # the passive link swings out past its joint limit.
    path = _short_study(tmp_path, extra="\n[plant]\npayload_delta = -0.24\n")
    res = runner.invoke(app, ["study", str(path), "--out", str(tmp_path / "run"), "-q"])
    _one_line_error(res, "diverged", "joint_B", "t = ")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    for m in summary["controllers"].values():
        assert m["status"] == "diverged" and m["diverged_joint"] == "joint_B"
        assert m["diverged_at_s"] > 0 and "joint_B" in m["message"]
    assert not list((tmp_path / "run").glob("*.part"))


def test_real_process_exit_status_and_stderr(tmp_path):
    """The installed console script: non-zero exit and a single stderr line."""
    proc = subprocess.run(
        [sys.executable, "-m", "mbctl.cli", "study", TWOLINK, "--ctrl", "nope"],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "valid controllers are" in proc.stderr


def test_view_without_display_says_how_to_open(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "run"
    res = runner.invoke(app, ["study", str(_short_study(tmp_path)), "--ctrl", "erd", "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["view", str(out)])
    _one_line_error(res, "no display", f"rerun {out / 'erd.rrd'}")
    res = runner.invoke(app, ["view", str(tmp_path / "empty")])
    _one_line_error(res, "not a finished run directory (no such directory)")
    bare = tmp_path / "bare"
    res = runner.invoke(app, ["study", str(_short_study(tmp_path)), "--ctrl", "erd", "--out", str(bare), "-q",
                              "--no-record"])
    assert res.exit_code == 0, res.output
    _one_line_error(runner.invoke(app, ["view", str(bare)]), "no .rrd recordings")


def test_study_report_writes_figures(tmp_path):
    out = tmp_path / "run"
    res = runner.invoke(app, ["study", str(_short_study(tmp_path)), "--out", str(out), "--report",
                              "--no-record", "-q"])
    assert res.exit_code == 0, res.output
    for name in ("tracking.png", "torque.png", "report.md"):
        assert (out / name).is_file() and f"wrote {out / name}" in res.output
    res = runner.invoke(app, ["report", str(tmp_path)])
    _one_line_error(res, str(tmp_path), "not a finished run directory")


def test_linearize_json_matches_the_hand_derived_model_to_1e9(hand):
    """`mbctl linearize robots/twolink.urdf --ts 0.001 --json` against the independent
    Lagrangian of tests/conftest.py, with the ZOH computed here by a matrix exponential."""
    from scipy.linalg import expm

    res = runner.invoke(app, ["linearize", TWOLINK, "--ts", "0.001", "--json"])
    d = {k: np.array(v) for k, v in json.loads(res.output).items() if k not in ("joints", "outputs")}
    q0 = np.zeros(2)
    Ac, Bc, Cc = hand.state_space(q0)
    aug = np.zeros((5, 5))
    aug[:4, :4], aug[:4, 4:] = Ac, Bc
    E = expm(aug * 0.001)
    expected = {"Me": hand.M(q0), "Ke": hand.K, "De": hand.D, "P": hand.P, "Ac": Ac, "Bc": Bc,
                "Cc": Cc, "Ad": E[:4, :4], "Bd": E[:4, 4:], "Cd": Cc}
    for key, want in expected.items():
        scale = np.abs(want).max()
        assert np.abs(d[key] - want).max() <= 1e-9 * scale, key


def test_resolved_study_in_the_run_directory_runs_again(tmp_path, monkeypatch):
    """`mbctl study <run>/study.toml` reproduces the run, from any working directory."""
    monkeypatch.chdir(ROOT)
    out = tmp_path / "run"
    import os

    study = tmp_path / "rel.toml"  # the robot given relative to the study file
    rel = os.path.relpath(TWOLINK, tmp_path)
    study.write_text(_short_study(tmp_path).read_text().replace(f'"{TWOLINK}"', f'"{rel}"'))
    assert rel in study.read_text()
    res = runner.invoke(app, ["study", str(study), "--json", "--no-record", "--out", str(out)])
    first = json.loads(res.stdout)
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["study", str(out / "study.toml"), "--json", "--no-record", "--out", str(tmp_path / "again")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["erd"]["e_rms_mm"] == first["erd"]["e_rms_mm"]


@pytest.mark.parametrize(
    "extra, needle",
    [
        ('\n[reference]\nkind = "quintic"\nmove_time = "a"\n', "move_time"),
        ('\n[mpc]\nu_max = [1.0, 2.0]\n', "mpc.u_max has 2 values"),
        ('\n[sensors]\nseed = -1\n', "sensors.seed"),
        ('\n[study]\ncontrollers = []\n', "study.controllers"),
    ],
)
def test_more_bad_study_values_are_one_line(tmp_path, extra, needle):
    path = tmp_path / "bad.toml"
    base = f'[study]\nrobot = "{TWOLINK}"\nduration = 0.1\n'
    if extra.startswith("\n[study]"):
        base = f'[study]\nrobot = "{TWOLINK}"\nduration = 0.1\ncontrollers = []\n'
        extra = ""
    path.write_text(base + extra)
    res = runner.invoke(app, ["study", str(path), "--out", str(tmp_path / "o")])
    _one_line_error(res, needle)


def test_a_directory_as_study_file_is_one_line(tmp_path):
    d = tmp_path / "dir.toml"
    d.mkdir()
    _one_line_error(runner.invoke(app, ["study", str(d)]), "cannot read")


def test_rerun_into_the_same_directory_replaces_the_summary_with_the_new_outcome(tmp_path):
    out = tmp_path / "run"
    runner.invoke(app, ["study", str(_short_study(tmp_path)), "--out", str(out), "--no-record", "-q"])
    assert {m["status"] for m in json.loads((out / "summary.json").read_text())["controllers"].values()} == {"ok"}
    bad = _short_study(tmp_path, extra="\n[plant]\npayload_delta = -0.24\n")
    res = runner.invoke(app, ["study", str(bad), "--out", str(out), "--no-record", "-q"])
    assert res.exit_code == 1
    summary = json.loads((out / "summary.json").read_text())
    assert {m["status"] for m in summary["controllers"].values()} == {"diverged"}


def test_set_overrides_a_study_key(tmp_path):
    base = runner.invoke(app, ["study", str(_short_study(tmp_path)), "--ctrl", "erd", "--json", "--no-record",
                               "--out", str(tmp_path / "a")])
    changed = runner.invoke(app, ["study", str(_short_study(tmp_path)), "--ctrl", "erd", "--json", "--no-record",
                                  "--set", "sensors.speed_filter_hz=20", "--out", str(tmp_path / "b")])
    assert changed.exit_code == 0, changed.output
    a, b = json.loads(base.stdout)["erd"], json.loads(changed.stdout)["erd"]
    assert a["tau_rms_nm"] != b["tau_rms_nm"]
    saved = (tmp_path / "b" / "study.toml").read_text()
    assert "speed_filter_hz = 20" in saved
    _one_line_error(runner.invoke(app, ["study", TWOLINK, "--set", "mpc.horizon=3"]), "mpc.horizon")


def test_band_controller_reports_active_relaxed_and_violated(tmp_path):
    res = runner.invoke(app, ["study", str(_short_study(tmp_path, controllers='["bench2"]')),
                              "--no-record", "-q", "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    line = next(x for x in res.stdout.splitlines() if x.startswith("bench2: output band"))
    assert "active" in line and "relaxed" in line and "violated" in line and "of 300" in line


def _on_a_terminal(args, cwd):
    """Run the mbctl CLI with stderr on a pseudo-terminal; (exit status, what it showed)."""
    import os
    import pty
    import subprocess
    import sys

    master, slave = pty.openpty()
    env = {**os.environ, "COLUMNS": "120", "TERM": "xterm"}
    proc = subprocess.Popen([sys.executable, "-m", "mbctl.cli", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=slave, env=env)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    proc.wait(timeout=300)
    os.close(master)
    return proc.returncode, b"".join(chunks).decode(errors="replace")


def test_progress_is_a_bar_on_a_terminal_and_lines_in_a_log(tmp_path):
    robot = str(ROOT / "robots" / "twolink.urdf")
    code, shown = _on_a_terminal(["study", robot, "--ctrl", "erd", "--no-record", "--set", "study.duration=1.5",
                                  "--out", str(tmp_path / "a")], tmp_path)
    assert code == 0, shown
    assert "━" in shown and "steps" in shown and "erd: done" in shown  # rich's bar, then the line
    # off a terminal: no bar characters, the same "done" line
    proc = CliRunner().invoke(app, ["study", robot, "--ctrl", "erd", "--no-record", "--set", "study.duration=0.2",
                                    "--out", str(tmp_path / "b")])
    assert proc.exit_code == 0 and "━" not in proc.output


def test_sweep_progress_prints_lines_in_a_log():
    import io
    import sys

    from mbctl._progress import counter

    err, sys.stderr = sys.stderr, io.StringIO()
    try:
        update = counter("cases")
        for i in range(1, 21):
            update(i, 20)
        text = sys.stderr.getvalue()
    finally:
        sys.stderr = err
    lines = text.strip().splitlines()
    assert 5 <= len(lines) <= 12 and lines[-1] == "  cases: 100% (20/20)"


def test_the_command_line_builds_only_the_named_command_and_says_the_same(capsys, monkeypatch):
    """`mbctl <command> ...` builds that command alone (start-up), with the usage line,
    options and errors of the whole app; `mbctl --help` and an unknown command get the
    whole app."""
    import typer.main

    from mbctl.cli import run_app

    built = []
    real = typer.main.get_command
    monkeypatch.setattr(typer.main, "get_command", lambda t: built.append(len(t.registered_commands)) or real(t))
    with pytest.raises(SystemExit):
        run_app(["info", "--help"])
    with pytest.raises(SystemExit):
        run_app(["--help"])
    assert built == [1, len(app.registered_commands)]
    capsys.readouterr()
    names = [c.name or c.callback.__name__ for c in app.registered_commands]
    assert {"study", "analyze", "sweep", "tune", "info", "linearize", "view", "report"} <= set(names)
    runner = CliRunner()
    for name in names:
        with pytest.raises(SystemExit) as done:
            run_app([name, "--help"])
        assert done.value.code == 0
        mine = capsys.readouterr().out
        whole = runner.invoke(app, [name, "--help"], terminal_width=200).output
        assert mine.splitlines()[0] == f"Usage: mbctl {name} " + whole.splitlines()[0].split(f" {name} ", 1)[1]
        options = lambda text: sorted(w for w in text.split() if w.startswith("--"))  # noqa: E731
        assert options(mine) == options(whole), name
    with pytest.raises(SystemExit) as done:
        run_app(["study", "--no-such-option"])
    assert done.value.code == 2 and "No such option: --no-such-option" in capsys.readouterr().err
    with pytest.raises(SystemExit) as done:
        run_app(["stdy"])
    assert done.value.code == 2 and "No such command 'stdy'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as done:
        run_app(["--help"])
    listing = capsys.readouterr().out
    assert all(name in listing for name in names)
