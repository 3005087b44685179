"""The controller plugin contract from outside the package: examples/lqr_plugin is
pip-installed into the test environment, found through the entry-point group
``mbctl.controllers``, and run by ``mbctl study`` and a two-case ``mbctl sweep`` (whose
Dask workers are other processes: they find the plugin the same way)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # see pyproject: run by `pytest --all` (and CI), not by plain `pytest`


def _mbctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, "-m", "mbctl.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


# the lqr_plugin fixture (conftest.py) pip-installs examples/lqr_plugin once per session


def test_lqr_plugin_runs_a_study(lqr_plugin, tmp_path):
    out = tmp_path / "run"
    proc = _mbctl("study", str(ROOT / "robots" / "twolink.urdf"), "--ctrl", "lqr", "--no-record", "--json",
                  "--set", "reference.rest_time=0.2", "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads(proc.stdout)["lqr"]
    assert m["status"] == "ok" and 0 < m["e_rms_mm"] < 100  # it tracks (std: 14 mm)
    # the plugin's own section is part of the resolved study
    assert "[lqr]" in (out / "study.toml").read_text()


def test_lqr_plugin_section_is_validated_by_the_shared_schema(lqr_plugin, tmp_path):
    proc = _mbctl("study", str(ROOT / "robots" / "twolink.urdf"), "--ctrl", "lqr", "--no-record",
                  "--set", "lqr.nope=1", cwd=tmp_path)
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("mbctl: error: ") and "unknown key lqr.nope; expected one of Q, R, u_max" in last
    proc = _mbctl("study", str(ROOT / "robots" / "twolink.urdf"), "--ctrl", "nope", "--no-record", cwd=tmp_path)
    assert "valid controllers are bench2, erd, lqr, nmpc, nmpc_preview, nmpc_std, preview, std" in proc.stderr


def test_lqr_plugin_runs_a_two_case_sweep(lqr_plugin, tmp_path):
    study = tmp_path / "s.toml"
    study.write_text(
        f'[study]\nrobot = "{ROOT / "robots" / "twolink.urdf"}"\nduration = 0.3\ncontrollers = ["lqr"]\n'
        '[reference]\nmove_time = 0.3\nrest_time = 0.0\n'
    )
    proc = _mbctl("sweep", str(study), "--ctrl", "lqr", "--vary", "plant.payload_scale=0.9,1.1",
                  "--workers", "2", "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = list(csv.DictReader(open(tmp_path / "o" / "sweep.csv")))
    assert [(r["controller"], r["status"]) for r in rows] == [("lqr", "ok"), ("lqr", "ok")]
    assert rows[0]["e_rms_mm"] != rows[1]["e_rms_mm"]  # the payload reached the plant


def test_lqr_gain_is_the_riccati_gain(lqr_plugin):
    """Independent check of the plugin's DARE gain: iterate the Riccati difference equation
    to its fixed point and compare."""
    import importlib

    from mbctl.linear import linearize
    from mbctl.robot import Robot

    mod = importlib.import_module("mbctl_lqr")
    lm = linearize(Robot.load(ROOT / "robots" / "twolink.urdf"), ts=0.001)
    ctrl = mod.LQRController(lm, np.zeros((10, 1)), mod.LQRConfig(Q=1.0, R=1.0))
    A, B, C = ctrl.vf.A, ctrl.vf.B, ctrl.vf.C
    Qx, R = C.T @ C, np.eye(1)
    P = Qx.copy()
    for _ in range(200_000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_next = Qx + A.T @ P @ (A - B @ K)
        if np.max(np.abs(P_next - P)) <= 1e-14 * np.max(np.abs(P)):
            break
        P = P_next
    np.testing.assert_allclose(ctrl.K, K, rtol=1e-6)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ ctrl.K))) < 1.0  # stabilising


def test_a_broken_plugin_is_skipped_with_a_warning_and_named_when_asked_for(tmp_path):
    """A distribution whose entry point no longer imports (uninstalled from under its
    metadata) must not take every command down: a warning, and an error only for its name."""
    dist = tmp_path / "site" / "mbctl_broken-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mbctl-broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[mbctl.controllers]\nghost = mbctl_ghost_module_that_is_gone\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path / "site")])}
    base = [sys.executable, "-m", "mbctl.cli", "study", str(ROOT / "robots" / "twolink.urdf"), "--no-record",
            "-q", "--set", "study.duration=0.05", "--out", str(tmp_path / "r")]
    ok = subprocess.run([*base, "--ctrl", "erd"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert "plugin entry point ghost" in ok.stderr and "it is skipped" in ok.stderr
    bad = subprocess.run([*base, "--ctrl", "ghost"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert bad.returncode == 1
    err = [l for l in bad.stderr.splitlines() if l.startswith("mbctl: error:")]
    assert len(err) == 1 and "controller 'ghost'" in err[0] and "No module named" in err[0]


def test_a_study_that_does_not_use_a_plugin_does_not_carry_it(lqr_plugin):
    """A sweep's tasks name no plugin module the study does not use: workers started
    before the plugin was installed (or without it) still run them."""
    import pickle

    from mbctl.study import study_from_dict

    raw = {"study": {"robot": str(ROOT / "robots" / "twolink.urdf"), "duration": 0.1},
           "reference": {"move_time": 0.1, "rest_time": 0.0}, "erd": {"rcond": 1e-9}}
    config = study_from_dict(raw, None)
    blob = pickle.dumps(config)
    assert b"mbctl_lqr" not in blob and b"rcond" in blob  # [erd] is set, it travels
    assert config.section("lqr").R == config.to_dict()["lqr"]["R"]  # defaults, resolved on use
    with_lqr = study_from_dict({**raw, "lqr": {"R": 2.0}}, None)
    assert b"mbctl_lqr" in pickle.dumps(with_lqr) and with_lqr.section("lqr").R == 2.0
