"""The cost-term plugin contract from outside the package: examples/cost_plugin (a tip-speed
penalty) is pip-installed into the test environment, found through the entry-point group
``mbctl.costs``, and runs in ``mbctl study``, ``mbctl analyze`` (its effect on the poles)
and a two-worker ``mbctl sweep`` (whose Dask workers find it the same way). The LQR
example's linear-feedback contract is checked here too (``mbctl analyze --ctrl lqr``)."""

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
TWOLINK = ROOT / "robots" / "twolink.urdf"
PAPER = ROOT / "studies" / "paper_fig2.toml"
pytestmark = pytest.mark.slow  # pip installs: run by `pytest --all` (and CI)


def _mbctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, "-m", "mbctl.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


SHORT = ["--set", "reference.move_time=0.5", "--set", "reference.rest_time=0.2"]


def test_the_tip_speed_term_runs_in_a_study_and_changes_it(cost_plugin, tmp_path):
    runs = {}
    for w in ("0", "3e-4"):
        out = tmp_path / f"run{w}"
        proc = _mbctl("study", str(PAPER), "--ctrl", "erd", "--no-record", "--json", *SHORT,
                      "--set", f"tip_speed.weight={w}", "--out", str(out), cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs[w] = json.loads(proc.stdout)["erd"]
        assert "[tip_speed]" in (out / "study.toml").read_text()  # the plugin's section is resolved
    assert runs["0"]["status"] == runs["3e-4"]["status"] == "ok"
    assert runs["0"]["e_rms_mm"] != runs["3e-4"]["e_rms_mm"]  # the term reached the controller


def test_the_tip_speed_term_moves_the_poles_in_analyze(cost_plugin, tmp_path):
    res = {}
    for w in ("0", "3e-4"):
        proc = _mbctl("analyze", str(PAPER), "--json", "--set", f"tip_speed.weight={w}", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        res[w] = json.loads(proc.stdout)
    p0, p1 = (np.array([complex(*p) for p in res[w]["poles"]]) for w in ("0", "3e-4"))
    assert p0.size == p1.size and not np.allclose(np.sort_complex(p0), np.sort_complex(p1))
    assert res["0"]["spectral_radius"] != res["3e-4"]["spectral_radius"]
    text = _mbctl("analyze", str(PAPER), "--set", "tip_speed.weight=3e-4", cwd=tmp_path)
    assert text.returncode == 0 and f"spectral radius {res['3e-4']['spectral_radius']:.6f}" in text.stdout


def test_the_tip_speed_term_runs_in_a_two_worker_sweep(cost_plugin, tmp_path):
    study = tmp_path / "s.toml"
    study.write_text(f'[study]\nrobot = "{TWOLINK}"\nduration = 0.3\ncontrollers = ["std"]\n'
                     '[reference]\nmove_time = 0.3\nrest_time = 0.0\n')
    proc = _mbctl("sweep", str(study), "--ctrl", "std", "--vary", "tip_speed.weight=0,1e-3",
                  "--workers", "2", "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = list(csv.DictReader(open(tmp_path / "o" / "sweep.csv")))
    assert [(r["controller"], r["status"]) for r in rows] == [("std", "ok"), ("std", "ok")]
    assert rows[0]["e_rms_mm"] != rows[1]["e_rms_mm"]  # the weight reached the workers' controllers


def test_a_bad_tip_speed_key_is_one_line(cost_plugin, tmp_path):
    proc = _mbctl("study", str(PAPER), "--no-record", "--set", "tip_speed.nope=1", cwd=tmp_path)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 1 and last.startswith("mbctl: error: ") and "unknown key tip_speed.nope" in last


def test_the_tip_speed_rows_are_the_rolled_tip_increments(cost_plugin):
    """The plugin's rows against rolling the velocity form forward: v(k+i) = (y(k+i) -
    y(k+i-1)) / Ts with y the linear output y0 + Cd x_d."""
    import importlib

    from mbctl.costs import Horizon
    from mbctl.linear import linearize
    from mbctl.robot import Robot
    from mbctl.velocity import VelocityForm

    mod = importlib.import_module("mbctl_tipspeed")
    lm = linearize(Robot.load(TWOLINK), np.array([0.3, 0.0]), 0.001)
    vf = VelocityForm(lm)
    Np, Nc = 20, 3
    F_v, Phi_v, W = mod.TipSpeed(2.0).block(Horizon(vf, Np, Nc)).rows
    np.testing.assert_array_equal(W, np.full(Np, 2.0))
    rng = np.random.default_rng(2)
    x = rng.normal(size=vf.n_aug) * 1e-3
    dU = rng.normal(size=Nc) * 1e-2
    v = F_v @ x + Phi_v @ dU
    xi, y_prev = x.copy(), x[-1]
    for i in range(Np):
        xi = vf.A @ xi + vf.B[:, 0] * (dU[i] if i < Nc else 0.0)
        assert v[i] == pytest.approx((xi[-1] - y_prev) / lm.ts, rel=1e-9, abs=1e-12)
        y_prev = xi[-1]


def test_analyze_an_lqr_controller_through_its_linear_feedback(lqr_plugin, tmp_path):
    """`mbctl analyze --ctrl lqr`: the plugin's law through the documented contract; its
    poles move with its own weight, and an infinite horizon is said so."""
    out = {}
    for R in ("1.0", "100.0"):
        proc = _mbctl("analyze", str(TWOLINK), "--ctrl", "lqr", "--json", "--set", f"lqr.R={R}", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        out[R] = json.loads(proc.stdout)
        assert out[R]["controller"] == "lqr" and out[R]["horizon_s"] is None
        assert all(np.isfinite(p).all() for p in out[R]["poles"])
    assert out["1.0"]["spectral_radius"] != out["100.0"]["spectral_radius"]
    text = _mbctl("analyze", str(TWOLINK), "--ctrl", "lqr", cwd=tmp_path)
    assert text.returncode == 0, text.stderr
    assert "closed loop of lqr" in text.stdout and "horizon infinite" in text.stdout
