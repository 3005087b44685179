"""Move blocking of the linear MPC (``[mpc] move_steps``): the prediction rows against a
rolled model, the default against today's matrices, the controller's closed loop against
a simulation, the input box, and the bad values."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl.cli import app
from mbctl.costs import Horizon, Prediction
from mbctl.errors import ConfigError
from mbctl.mpc import MPCConfig, VelocityForm
from mbctl.preflight import analyze_study
from mbctl.study import load_study
from mbctl.velocity import predict_rows
from oracles import rolled_outputs
from test_analysis import _linear_loop

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper_fig2.toml"
runner = CliRunner()


@pytest.mark.parametrize("Np, Nc, move_steps", [(25, 4, 1), (25, 4, 6), (25, 3, 8), (30, 5, 7), (12, 1, 12)])
def test_prediction_rows_are_the_blocked_model_rolled_forward(Np, Nc, move_steps):
    """Phi's column of move j starts at step j * move_steps: against rolling the model with
    the increments at those steps only, on a random system, from a random state."""
    rng = np.random.default_rng(11)
    n, m, p = 6, 2, 3
    A = rng.normal(size=(n, n)) * 0.4
    B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
    F, Phi = predict_rows(A, B, C, Np, Nc, move_steps)
    for _ in range(3):
        x0, dU = rng.normal(size=n), rng.normal(size=m * Nc)
        np.testing.assert_allclose(F @ x0 + Phi @ dU, rolled_outputs(A, B, C, x0, dU, Np, Nc, move_steps),
                                   rtol=1e-10, atol=1e-10)


def test_the_default_is_todays_consecutive_moves_exactly():
    """move_steps = 1 (the default) gives the very matrices of Nc consecutive moves: bit for bit."""
    assert MPCConfig().move_steps == 1
    rng = np.random.default_rng(3)
    A, B, C = rng.normal(size=(5, 5)) * 0.5, rng.normal(size=(5, 1)), rng.normal(size=(2, 5))
    F0, Phi0 = predict_rows(A, B, C, 20, 4)
    F1, Phi1 = predict_rows(A, B, C, 20, 4, 1)
    assert np.array_equal(F0, F1) and np.array_equal(Phi0, Phi1)
    config = load_study(PAPER, {"mpc.Nc": 5})
    vf = VelocityForm(__import__("mbctl.linear", fromlist=["linearize"]).linearize(
        __import__("mbctl.robot", fromlist=["Robot"]).Robot.load(config.robot), config.q0, config.ts))
    default = Prediction(vf, config.mpc)
    explicit = Prediction(vf, dataclasses.replace(config.mpc, move_steps=1))
    assert np.array_equal(default.H, explicit.H) and np.array_equal(default.HxF, explicit.HxF)
    assert np.array_equal(Horizon(vf, 30, 3).tip[1], Horizon(vf, 30, 3, move_steps=1).tip[1])


def test_blocking_changes_the_gains_and_the_analysis_predicts_the_simulated_loop():
    """With blocked moves the first move's gain K_x differs, and the closed-loop analysis of
    that gain (the loop stays u(k) = u(k-1) + dU_0) gives the growth rate and frequency of
    the same loop simulated step by step with the controller itself on the linear plant."""
    keys = {"mpc.Nc": 5, "mpc.move_steps": 20}
    blocked, plain = load_study(PAPER, keys), load_study(PAPER, {"mpc.Nc": 5})
    a, b = analyze_study(blocked), analyze_study(plain)
    assert abs(a.growth_rate_per_s - b.growth_rate_per_s) > 0.05  # blocking moved the poles
    Q, _ = _linear_loop(blocked, 4000, noise=False, x0=[0.0, 1e-3])
    qb = Q[:, 1]
    t = np.arange(qb.size) * blocked.ts
    early, late = slice(1000, 2000), slice(3000, 4000)
    growth = np.log(np.abs(qb[late]).max() / np.abs(qb[early]).max()) / (t[3000] - t[1000])
    assert growth == pytest.approx(a.growth_rate_per_s, rel=0.1, abs=0.05)
    crossings = np.flatnonzero(np.diff(np.sign(qb[2000:])) != 0)
    freq = 0.5 * (crossings.size - 1) / ((crossings[-1] - crossings[0]) * blocked.ts)
    assert freq == pytest.approx(a.dominant_hz, rel=0.03)


def test_the_box_holds_over_the_blocked_moves():
    """The input box rows are the cumulative sums of the moves, as without blocking: a run
    whose unconstrained moves leave a tight box keeps every command inside it."""
    from mbctl.study import simulate

    config = load_study(PAPER, {"mpc.Nc": 4, "mpc.move_steps": 25, "mpc.u_max": 0.03, "study.controllers": ["erd"]})
    results, _ = simulate(config, ["erd"])
    res = results["erd"]
    assert np.max(np.abs(res.u_cmd)) <= 0.03 + 1e-9
    assert np.count_nonzero(res.log.status == 1) > 0  # the QP ran (the box was active)


@pytest.mark.parametrize("value, expected", [
    ("0", "mpc.move_steps"), ("-2", "mpc.move_steps"), ("1.5", "mpc.move_steps"), ('"3"', "mpc.move_steps"),
])
def test_a_move_steps_that_is_not_a_positive_integer_is_one_clear_line(value, expected):
    r = runner.invoke(app, ["analyze", str(PAPER), "--set", f"mpc.move_steps={value}"])
    assert r.exit_code != 0
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and expected in lines[0] and "Traceback" not in r.output, r.output


def test_moves_that_span_past_the_horizon_are_one_clear_line():
    with pytest.raises(ConfigError, match=r"mpc.Nc = 5 moves of mpc.move_steps = 30 samples span 150 samples, "
                                          r"beyond mpc.Np = 110"):
        MPCConfig(Np=110, Nc=5, move_steps=30)
    r = runner.invoke(app, ["analyze", str(PAPER), "--set", "mpc.Nc=5", "--set", "mpc.move_steps=30"])
    assert r.exit_code != 0 and "Nc * move_steps <= Np" in r.output and "Traceback" not in r.output
    assert len([ln for ln in r.output.strip().splitlines() if ln.strip()]) == 1


def test_analyzes_hints_keep_blocked_moves_inside_a_shorter_horizon():
    """A suggested shorter horizon comes with the moves held Np // Nc samples, so that the
    hint can be built (Nc * move_steps <= Np)."""
    from mbctl.analysis import fitted_moves

    mpc = MPCConfig(Np=200, Nc=5, move_steps=40)
    assert fitted_moves(mpc, 400) == {}
    assert fitted_moves(mpc, 110) == {"mpc.move_steps": 22}
    assert fitted_moves(mpc, 3) == {"mpc.Nc": 3, "mpc.move_steps": 1}
    assert fitted_moves(MPCConfig(Np=200, Nc=5), 3) == {"mpc.Nc": 3}


def test_the_headers_name_the_blocking():
    r = runner.invoke(app, ["analyze", str(PAPER), "--set", "mpc.Nc=4", "--set", "mpc.move_steps=20"])
    assert "Nc = 4 (each held 20 samples)" in r.output
    r = runner.invoke(app, ["analyze", str(PAPER)])
    assert "each held" not in r.output
