"""The Kalman estimator: a known answer on the linear model, and its effect in closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl.errors import ConfigError
from mbctl.estimators import EstimatorConfig, KalmanEstimator
from mbctl.linear import linearize
from mbctl.plant import quantize
from mbctl.robot import Robot
from mbctl.study import load_study, run_study

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lm():
    return linearize(Robot.load(ROOT / "robots" / "twolink.urdf"), ts=0.001)


def test_kalman_tracks_the_linear_model_from_quantised_angles(lm):
    res = 2 * np.pi / 4000
    est = KalmanEstimator(lm, EstimatorConfig(kind="kalman"), res)
    rng = np.random.default_rng(0)
    x = np.zeros(2 * lm.n)
    est.reset(lm.q0 + x[: lm.n])
    err = []
    u = np.zeros(1)
    for k in range(3000):
        u_next = 0.02 * np.sin(2 * np.pi * 1.5 * k * lm.ts) + rng.normal(0, 1e-3, 1)
        x = lm.Ad @ x + lm.Bd @ u  # the true linear system, driven by u(k-1)
        q_meas = quantize(lm.q0 + x[: lm.n], res)
        xh = est.update(q_meas, u)
        err.append(xh - x)
        u = u_next
    err = np.array(err[500:])
    # angle errors below one encoder count, speed errors far below what a raw
    # difference of quantised angles gives (one count per period = 1.57 rad/s)
    assert np.abs(err[:, : lm.n]).max() < res
    assert np.sqrt(np.mean(err[:, lm.n :] ** 2)) < 0.05 * res / lm.ts


def test_kalman_at_a_gravity_loaded_pose_predicts_with_the_torque_about_u0():
    """hanging3 swung 0.4 rad sideways: holding it takes a torque u0 != 0, and the model is
    in deviations, x(k+1) = Ad x(k) + Bd (u(k) - u0). On exact angles the filter started at
    the true state stays on it, whatever its gain; the true system here is (Ac, Bc) held at
    Ts by scipy's expm, not the model's own Ad, Bd."""
    from scipy.linalg import expm

    robot = Robot.load(ROOT / "robots" / "hanging3.urdf")
    lm = linearize(robot, np.array([0.4, 0.0, 0.0]), 0.002, find_equilibrium=True)
    assert np.abs(lm.u0).max() > 0.05  # the premise: a torque holds the arm
    n, m = lm.n, lm.n_in
    E = expm(np.block([[lm.Ac, lm.Bc], [np.zeros((m, 2 * n + m))]]) * lm.ts)
    Ad, Bd = E[: 2 * n, : 2 * n], E[: 2 * n, 2 * n :]
    est = KalmanEstimator(lm, EstimatorConfig(kind="kalman"), 2 * np.pi / 4000)
    x = np.zeros(2 * n)
    est.reset(lm.q0 + x[:n])
    u = lm.u0.copy()  # u(k-1): the holding torque, then a swing about it
    err = []
    for k in range(400):
        x = Ad @ x + Bd @ (u - lm.u0)
        xh = est.update(lm.q0 + x[:n], u)
        err.append(np.abs(xh - x).max())
        u = lm.u0 + 0.05 * np.sin(2 * np.pi * 3.0 * k * lm.ts)
    assert np.abs(x[n:]).max() > 0.05  # the arm moved
    assert np.all(np.array(err) < 1e-9)  # a NaN fails too


def test_kalman_cuts_torque_chatter_in_closed_loop(tmp_path):
    """Same study with the paper's differentiator and with the Kalman filter."""
    base = load_study(ROOT / "studies" / "paper_fig2.toml")
    kal = load_study(ROOT / "studies" / "kalman.toml")
    d = run_study(base, ["erd"], tmp_path / "d", record=False).results["erd"].metrics
    k = run_study(kal, ["erd"], tmp_path / "k", record=False).results["erd"].metrics
    assert k["tau_rms_nm"] < 0.6 * d["tau_rms_nm"]
    assert k["e_rms_mm"] <= 1.0 and k["e_max_mm"] <= 2.5


def test_estimator_config_errors():
    with pytest.raises(ConfigError, match="estimator.kind"):
        EstimatorConfig(kind="luenberger")
    with pytest.raises(ConfigError, match="accel_noise"):
        EstimatorConfig(kind="kalman", accel_noise=0.0)
