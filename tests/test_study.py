"""Tests generated from the registries (every robot x every controller), the study files,
the recordings, and the paper's study on the nonlinear plant."""

from __future__ import annotations

import json
import subprocess
import tomllib
import sys
from pathlib import Path

import numpy as np
import pytest

from mbctl.controllers import names
from mbctl.recording import has_blueprint, read_entities, read_scalars
from mbctl.study import load_study, run_study, study_from_dict

ROOT = Path(__file__).resolve().parents[1]
# The shelf's arms (robots/shelf.toml) run every controller in the slow suite (CI's
# --all): each adds a study per controller, and tests/test_shelf.py loads, linearises and
# describes every one in the fast run. chain32 (a 40 000 rad/s pole: 407 RK4 substeps a
# step, about a minute per controller for 0.2 s) runs only there and in the benchmarks.
SHELF_STEMS = {Path(a["urdf"]).stem for a in tomllib.loads((ROOT / "robots" / "shelf.toml").read_text())["arms"].values()}
ROBOTS = [pytest.param(p, marks=pytest.mark.slow) if p.stem in SHELF_STEMS else p
          for p in sorted((ROOT / "robots").glob("*.urdf")) if p.stem != "chain32"]
EXAMPLE_PENDULUM = "example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf"
STUDIES = sorted((ROOT / "studies").glob("*.toml"))


def _sidecar_for(urdf) -> str | None:
    return str(ROOT / "robots" / "double_pendulum.toml") if str(urdf) == EXAMPLE_PENDULUM else None


def _reference_for(urdf) -> dict:
    """A short pick-and-place for each output, around the arm's q0 outputs."""
    from mbctl.robot import Robot

    robot = Robot.load(urdf, _sidecar_for(urdf))
    y0 = robot.outputs(robot.default_q0())
    return {"kind": "quintic", "start": (y0 - 0.01).tolist(), "stop": (y0 + 0.01).tolist(),
            "move_time": 0.3, "rest_time": 0.0}


@pytest.mark.parametrize("ctrl", names())
@pytest.mark.parametrize("urdf", ROBOTS + [EXAMPLE_PENDULUM], ids=lambda p: Path(str(p)).stem)
def test_every_controller_on_every_robot_gives_finite_values(urdf, ctrl, tmp_path):
    study = {"robot": str(urdf), "duration": 0.2, "name": f"{Path(str(urdf)).stem}-{ctrl}"}
    if _sidecar_for(urdf):
        study["sidecar"] = _sidecar_for(urdf)
    config = study_from_dict(
        {"study": study,
         "reference": _reference_for(urdf), "mpc": {"Np": 40},
         # bench2: band rows inside the shorter horizon; a wide band, since its tuning is
         # the two-link paper arm's (far higher torque) and this test checks mechanics
         "bench2": {"first_step": 20, "band": 0.05}},
        None,
    )
    result = run_study(config, [ctrl], tmp_path, record=False)
    res = result.results[ctrl]
    for arr in (res.q, res.v, res.u_cmd, res.tau, res.y):
        assert np.all(np.isfinite(arr))
    assert res.u_cmd.shape == (200, res.tau.shape[1])
    m = res.metrics
    # a fallback is a counted, documented event (ProxSuite not converged); it must stay rare
    assert np.isfinite(m["e_max_mm"]) and m["fallbacks"] <= 0.01 * res.t.size


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.stem)
def test_study_files_load(path):
    from mbctl.robot import resolve_urdf

    config = load_study(path)
    assert config.controllers and resolve_urdf(config.robot).is_file()


def test_recording_holds_the_run_and_verifies(tmp_path):
    config = study_from_dict(
        {"study": {"robot": str(ROOT / "robots" / "twolink.urdf"), "duration": 0.25, "name": "rec"}},
        None,
    )
    result = run_study(config, ["erd"], tmp_path, record=True)
    path = result.recordings["erd"]
    res = result.results["erd"]
    data = read_scalars(path)
    expected = {
        "/robot/q/joint_A", "/robot/q/joint_B", "/robot/q_meas/joint_A", "/robot/v_est/joint_B",
        "/tip/tip.x/true", "/tip/tip.x/measured", "/reference/tip.x", "/error/tip.x",
        "/ctrl/u_cmd/0", "/ctrl/tau/0", "/qp/solve_time", "/qp/iterations",
    }
    assert expected <= set(data)
    t, q_b = data["/robot/q/joint_B"]
    np.testing.assert_allclose(t, res.t, atol=1e-9)
    np.testing.assert_array_equal(q_b, res.q[:, 1])
    np.testing.assert_allclose(data["/error/tip.x"][1], 1e3 * (res.r - res.y)[:, 0])
    np.testing.assert_array_equal(data["/ctrl/tau/0"][1], res.tau[:, 0])
    # rerun's checker as the module of this interpreter: the test needs no venv on PATH
    rerun = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    # the 3D arm, its markers, and the horizon as the controller saw it
    rows = read_entities(path)
    every_arm, every_h = config.record.arm_every, config.record.horizon_every
    n = res.t.size
    assert rows["/arm/joint_state/joint_A"] == rows["/arm/joint_state/joint_B"] == -(-n // every_arm)
    assert rows["/world/tip"] == rows["/world/reference"] == -(-n // every_arm)
    assert any(p.startswith("/arm/twolink/visual_geometries/link2") for p in rows)
    for name in ("reference", "predicted", "true_future"):
        assert rows[f"/horizon/tip.x/{name}"] == -(-n // every_h)
    assert has_blueprint(path)
    # erd's horizon reference is N_erd x_r(k); the predicted output starts at y(k)
    k = every_h
    np.testing.assert_allclose(res.log.horizon_ref[1], res_ref_horizon(config, k), atol=1e-12)
    assert abs(res.log.horizon_pred[1][0] - res.y_meas[k, 0]) < 2e-3


def res_ref_horizon(config, k):
    from mbctl.references import make_reference
    from mbctl.trajectories import make_trajectory

    ref = make_reference("erd", make_trajectory(config.reference), config.ts, config.mpc.Np, 300,
                         config=config.erd)
    return ref.horizon(k)


@pytest.mark.slow
def test_paper_figure2_on_the_nonlinear_plant(tmp_path):
    """The acceptance figures of the paper's study (quantised encoders, Table 1 tuning).

    Paper: erd 1.20 / 0.55 mm, std 21.10 / 12.10 mm (max / RMS)."""
    config = load_study(ROOT / "studies" / "paper_fig2.toml")
    result = run_study(config, ["std", "erd", "preview"], tmp_path, record=False)
    std, erd, pre = (result.results[n].metrics for n in ("std", "erd", "preview"))
    assert erd["e_max_mm"] <= 2.5 and erd["e_rms_mm"] <= 1.0
    assert std["e_max_mm"] >= 15 and std["e_rms_mm"] >= 8
    assert 1 - erd["e_max_mm"] / std["e_max_mm"] >= 0.85
    assert 1 - erd["e_rms_mm"] / std["e_rms_mm"] >= 0.85
    # the same tuning gives torques of the same order
    assert 0.2 < erd["tau_rms_nm"] / std["tau_rms_nm"] < 5
    # the oracle is at least as good as the reference model, within the quantisation noise
    assert pre["e_rms_mm"] <= erd["e_rms_mm"] * 1.02
    assert erd["fallbacks"] == 0 and std["fallbacks"] == 0
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["controllers"]["erd"]["e_rms_mm"] == erd["e_rms_mm"]


@pytest.mark.slow
def test_paper_figure4_benchmark2_qualitatively(tmp_path):
    """Benchmark 2 as tuned in studies/paper_fig4.toml, over three imperceptible encoder
    perturbations (bench2 saturates and chatters, so single runs scatter widely): on
    average less RMS error than std, at a far higher torque, with violations counted."""
    from dataclasses import replace

    from mbctl.plant import SensorConfig

    base = load_study(ROOT / "studies" / "paper_fig4.toml")
    std = run_study(base, ["std"], tmp_path / "std", record=False).results["std"].metrics
    runs = []
    for seed in (0, 1, 2):
        cfg = replace(base, sensors=SensorConfig(angle_noise=1e-5, seed=seed))
        runs.append(run_study(cfg, ["bench2"], tmp_path / f"b{seed}", record=False).results["bench2"])
    rms = np.mean([r.metrics["e_rms_mm"] for r in runs])
    assert rms < std["e_rms_mm"]
    for r in runs:
        assert r.metrics["tau_rms_nm"] > 5 * std["tau_rms_nm"]
        assert isinstance(r.metrics["band_violations"], int)
        assert r.metrics["fallbacks"] < 0.01 * r.t.size
