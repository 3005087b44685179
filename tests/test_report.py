"""mbctl.report: figures and report.md from real (short) run directories."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import matplotlib  # noqa: F401, E402  (a dependency of mbctl: a missing one fails, not skips)
from PIL import Image  # noqa: E402  (installed with matplotlib)

from mbctl.errors import ConfigError  # noqa: E402
from mbctl.report import DPI, FIGSIZE, load_run, render_markdown, write_report  # noqa: E402
from mbctl.study import run_study, study_from_dict  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TWOLINK = ROOT / "robots" / "twolink.urdf"
SIZE_PX = (int(round(FIGSIZE[0] * DPI)), int(round(FIGSIZE[1] * DPI)))  # (width, height)
REFERENCE = {"kind": "quintic", "move_time": 0.5, "rest_time": 0.0}


def _assert_png(path: Path) -> None:
    """A readable PNG of the expected size with real content on a white background."""
    assert path.is_file(), path
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size == SIZE_PX
        rgb = np.asarray(im.convert("RGB"), dtype=float)
    assert rgb.std() > 10.0, f"{path.name} looks blank"
    background = np.array([255.0, 255.0, 255.0])
    differs = np.any(np.abs(rgb - background) > 8, axis=2).mean()
    assert differs > 0.03, f"{path.name}: only {differs:.1%} of pixels differ from the background"


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory) -> Path:
    """std and erd on the two-link arm for 0.3 s (about a second).

    bench2 is not in this run: with its default band it does not diverge on this
    reference but needs about two minutes for 0.3 s (thousands of QP iterations per
    step), far over this file's budget. It has its own short run below.
    """
    config = study_from_dict({"study": {"robot": str(TWOLINK), "duration": 0.3}, "reference": REFERENCE}, None)
    out = tmp_path_factory.mktemp("paper")
    run_study(config, ["std", "erd"], out, record=False)
    return out


@pytest.fixture(scope="module")
def band_run(tmp_path_factory) -> Path:
    """std and bench2 with a wide band (50 mm), 0.1 s, Np = 40: a real band run that is fast."""
    config = study_from_dict(
        {"study": {"robot": str(TWOLINK), "duration": 0.1}, "reference": REFERENCE,
         "mpc": {"Np": 40}, "bench2": {"band": 0.05, "first_step": 20}},
        None,
    )
    out = tmp_path_factory.mktemp("band")
    # bench2 must not diverge here: a regression fails every band test (issue 11: no
    # test may skip a regression)
    run_study(config, ["std", "bench2"], out, record=False)
    return out


@pytest.fixture(scope="module")
def paper_report(paper_run):
    """The report of paper_run, written once for the tests that read it: (written, report.md)."""
    written = write_report(paper_run)
    return written, (paper_run / "report.md").read_text()


def test_report_of_std_and_erd(paper_run, paper_report):
    written = paper_report[0]
    assert written == [paper_run / "tracking.png", paper_run / "torque.png", paper_run / "passive.png",
                       paper_run / "report.md"]
    assert not (paper_run / "band.png").exists()  # no controller with a band
    for png in written[:3]:
        _assert_png(png)
    md = (paper_run / "report.md").read_text()
    summary = json.loads((paper_run / "summary.json").read_text())["controllers"]
    # the metrics table: header, one row per controller with summary.json's numbers
    assert "| controller | max abs e [mm] | RMS e [mm] | max abs tau [N m] |" in md
    for name, m in summary.items():
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1] == f"{m['e_max_mm']:.2f}" and cells[2] == f"{m['e_rms_mm']:.2f}"
        assert cells[3] == f"{m['tau_max_nm']:.3f}" and cells[7] == str(m["fallbacks"])
        assert cells[8] == "-"  # no band
        assert cells[9] == f"{m['passive_swing_rad']:.3f}" and cells[10] == f"{m['tip_vibration_mm']:.2f}"
    # improvement of erd over std, 100 (1 - e / e_std)
    d_max = 100 * (1 - summary["erd"]["e_max_mm"] / summary["std"]["e_max_mm"])
    d_rms = 100 * (1 - summary["erd"]["e_rms_mm"] / summary["std"]["e_rms_mm"])
    assert f"| erd | {d_max:.1f} % | {d_rms:.1f} % |" in md
    # figures and the command; study.toml lists std and erd, so no --ctrl is needed
    assert "[tracking.png](tracking.png)" in md and "[torque.png](torque.png)" in md
    assert "[passive.png](passive.png)" in md and "## Closed-loop analysis (pre-flight)" in md
    assert "band.png" not in md
    assert f"mbctl study {paper_run / 'study.toml'} --no-record" in md
    assert "source: none recorded" in md


def test_report_is_idempotent_and_leaves_no_temporaries(paper_run, paper_report):
    first = paper_report[1]  # the first write's report.md
    write_report(paper_run)
    assert (paper_run / "report.md").read_text() == first
    assert not list(paper_run.glob(".*.part"))
    umask = os.umask(0)
    os.umask(umask)
    for name in ("tracking.png", "torque.png", "report.md"):  # not mkstemp's 0600
        assert (paper_run / name).stat().st_mode & 0o777 == 0o666 & ~umask


def test_band_figure_for_bench2(band_run):
    with np.load(band_run / "bench2.npz") as z:
        assert float(z["band"]) == pytest.approx(0.05)  # a real band, from the run
    written = write_report(band_run)
    names = [p.name for p in written]
    assert names == ["tracking.png", "torque.png", "passive.png", "band.png", "report.md"]
    for png in written[:3]:
        _assert_png(png)
    md = (band_run / "report.md").read_text()
    m = json.loads((band_run / "summary.json").read_text())["controllers"]["bench2"]
    row = next(line for line in md.splitlines() if line.startswith("| bench2 |"))
    assert [c.strip() for c in row.strip("|").split("|")][8] == str(m["band_violations"])
    assert "[band.png](band.png)" in md
    # study.toml holds the controllers that ran, so no --ctrl is needed to reproduce it
    assert f"mbctl study {band_run / 'study.toml'} --no-record" in md


def test_several_outputs(tmp_path):
    """A real run with two outputs: threelink with joint_2 actuated too (a test-only sidecar)."""
    urdf = tmp_path / "threelink2.urdf"
    text = (ROOT / "robots" / "threelink.urdf").read_text()
    j = text.index('<joint name="joint_2"')
    k = text.index('effort="0"', j)
    urdf.write_text(text[:k] + 'effort="3.2"' + text[k + len('effort="0"'):])
    (tmp_path / "threelink2.toml").write_text(
        "[joints.joint_1]\nactuated = true\narmature = 2.7e-5\ndamping = 0.0\n\n"
        "[joints.joint_2]\nactuated = true\narmature = 2.7e-5\ndamping = 0.0\n\n"
        "[joints.joint_3]\nactuated = false\nstiffness = 0.20\nrest = 0.0\ndamping = 1.0e-4\n\n"
        '[output]\nframes = ["tip", "link3"]\naxes = ["x", "x"]\n\n'
        "[linearization]\nq0 = [0.3, 0.3, 0.0]\n"
    )
    from mbctl.robot import Robot

    y0 = Robot.load(urdf).outputs(np.array([0.3, 0.3, 0.0]))
    config = study_from_dict(
        {"study": {"robot": str(urdf), "duration": 0.1, "name": "two-outputs"},
         "reference": {"kind": "quintic", "start": (y0 - 0.005).tolist(), "stop": (y0 + 0.005).tolist(),
                       "move_time": 0.1, "rest_time": 0.0}},
        None,
    )
    out = tmp_path / "run"
    run_study(config, ["std"], out, record=False)
    run = load_run(out)
    assert run.output_labels == ("tip.x", "link3.x")
    assert run.controllers["std"].r.shape == (100, 2) and run.controllers["std"].tau.shape == (100, 2)
    written = write_report(out)
    for png in written[:2]:
        _assert_png(png)
    md = (out / "report.md").read_text()
    assert "Euclidean tip error" in md and "Improvement over std" not in md  # std alone


def _single_line_naming(exc: ConfigError, directory: Path) -> str:
    msg = str(exc)
    assert "\n" not in msg and str(directory) in msg
    return msg


def test_not_a_run_directory(tmp_path, paper_run):
    missing = tmp_path / "nope"
    with pytest.raises(ConfigError) as info:
        write_report(missing)
    assert "no such directory" in _single_line_naming(info.value, missing)

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError) as info:
        write_report(empty)
    assert "no summary.json" in _single_line_naming(info.value, empty)
    assert list(empty.iterdir()) == []  # nothing written

    partial = tmp_path / "partial"
    shutil.copytree(paper_run, partial)
    (partial / "erd.npz").unlink()
    with pytest.raises(ConfigError) as info:
        write_report(partial)
    assert "erd.npz is missing" in _single_line_naming(info.value, partial)

    (partial / "erd.npz").write_bytes(b"not a zip file")
    with pytest.raises(ConfigError) as info:
        write_report(partial)
    assert re.search(r"erd\.npz is not readable", _single_line_naming(info.value, partial))

    (partial / "summary.json").write_text("{ truncated")
    with pytest.raises(ConfigError) as info:
        write_report(partial)
    assert "summary.json" in _single_line_naming(info.value, partial)


def test_import_does_not_load_matplotlib():
    code = "import sys, mbctl.report; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("status, stable, verdict", [
    ("stable", True, "is stable:"),
    ("marginal", True, "is marginal (stable, near the unit circle):"),
    ("unstable", False, "is UNSTABLE:"),
])
def test_the_report_states_the_analysis_status_as_it_is(paper_run, tmp_path, status, stable, verdict):
    run = tmp_path / "run"
    shutil.copytree(paper_run, run)
    summary = json.loads((run / "summary.json").read_text())
    summary["analysis"] = {**summary["analysis"], "status": status, "stable": stable}
    (run / "summary.json").write_text(json.dumps(summary, indent=2))
    write_report(run)
    md = (run / "report.md").read_text()
    assert f"The linear closed loop of {summary['analysis']['controller']} {verdict}" in md


def test_a_prismatic_cart_s_force_is_labelled_in_newtons(tmp_path):
    """Issue 20: report.md and the figures label a prismatic joint's input in N and its
    coordinate in m (the units by joint kind of mbctl.robot.UNITS, kept in summary.json)."""
    cart = ROOT / "robots" / "cartpole.urdf"
    config = study_from_dict({"study": {"robot": str(cart), "duration": 0.1}}, None)
    out = tmp_path / "cart"
    run_study(config, ["std"], out, record=False)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["effort_units"] == ["N"] and summary["joint_units"] == ["m", "rad"]
    write_report(out)
    md = (out / "report.md").read_text()
    assert "| max abs tau [N] | RMS tau [N] |" in md and "[N m]" not in md
    run = load_run(out)
    assert (run.effort_unit(0), run.effort_label(), run.joint_unit(0), run.joint_unit(1)) == ("N", "N", "m", "rad")
    # a run of an older mbctl (no units in summary.json) keeps N m, or the analysis' record
    del summary["effort_units"], summary["joint_units"]
    (out / "summary.json").write_text(json.dumps(summary))
    assert load_run(out).effort_label() == ("N" if (summary.get("analysis") or {}).get("effort_units") else "N m")
    # a damaged unit list is refused, naming the field, before anything is written
    for bad, why in ((["N m", "N"], "effort_units has 2 units; the run has 1 inputs"),
                     (["furlongs"], 'effort_units = ["furlongs"]; expected a list of "N m" or "N"')):
        (out / "summary.json").write_text(json.dumps({**summary, "effort_units": bad}))
        with pytest.raises(ConfigError, match=re.escape(why)):
            write_report(out)


def test_a_two_input_arm_of_both_kinds_says_both_units(paper_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(paper_run, run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["effort_units"] == ["N m"]
    run = load_run(run_dir)
    run.summary["effort_units"] = ["N m", "N"]
    for c in run.controllers.values():
        c.tau = np.column_stack([c.tau, c.tau])
    assert run.effort_label() == "N m or N" and "| max abs tau [N m or N] |" in render_markdown(run, [])
