"""The tracking error the linear closed loop predicts (mbctl.tracking), against the
nonlinear plant's, and the design rule that reads it (rules.TRACK_RATIO, the derived
design's tracking search)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl import defaults, rules
from mbctl.build import controller_context, prepare
from mbctl.controllers import make_controller
from mbctl.plant import Sensors
from mbctl.study import load_study, simulate
from mbctl.tracking import static_pose, tracking_rms

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper_fig2.toml"
SMALL_MOVE = {"mpc.Np": 200, "mpc.R": 100.0, "reference.start": -0.01, "reference.stop": 0.01,
              "reference.move_time": 1.0, "reference.rest_time": 1.0, "sensors.encoder_ppr": 0}


def _linear_rms(config, name):
    prepared = prepare(config)
    ctrl = make_controller(name, controller_context(config, prepared))
    lm = prepared.lm
    sensors = Sensors(config.sensors, config.ts, lm.n, config.sensors.resolutions(lm.robot))
    return tracking_rms(ctrl, sensors, config.plant.actuator_tau, prepared.r)


@pytest.mark.parametrize("estimator", ["differentiator", "kalman"])
def test_the_linear_tracking_error_is_the_plants_on_a_small_move(estimator):
    """std's and erd's RMS tip error on the paper's arm (a 2 cm move, the box inactive, an
    ideal encoder: the linear figure leaves quantisation out) as the nonlinear plant gives
    it, within 3 %."""
    config = load_study(PAPER, {**SMALL_MOVE, "estimator.kind": estimator, "study.controllers": ["std", "erd"]})
    results, _ = simulate(config, ["std", "erd"])
    for name in ("std", "erd"):
        plant = results[name].metrics["e_rms_mm"] * 1e-3
        assert _linear_rms(config, name) == pytest.approx(plant, rel=0.03), name
    assert _linear_rms(config, "erd") < 0.5 * _linear_rms(config, "std")  # erd's preview shows


def test_the_start_is_a_rest_of_the_linear_model_at_the_first_output():
    """static_pose: zero accelerations and the outputs at the asked value."""
    config = load_study(PAPER)
    lm = prepare(config).lm
    y = lm.y0 + 0.01
    q, u = static_pose(lm, y)
    n = lm.n
    np.testing.assert_allclose(lm.Ac[n:, :n] @ q + lm.Bc[n:] @ u, 0.0, atol=1e-9)
    np.testing.assert_allclose(lm.Cd[:, :n] @ q, y - lm.y0, atol=1e-12)


def test_a_scheduled_law_is_not_covered():
    config = load_study(PAPER, {"mpc.passive_rest_weight": 1e-3})
    assert _linear_rms(config, "std") is None


def test_the_tracking_rule_names_the_ratio_and_its_bound():
    assert rules.tracking_unmet(0.15) == [] and rules.tracking_unmet(None) == []
    (u,) = rules.tracking_unmet(0.41)
    assert u.rule == "tracking" and u.bound == rules.TRACK_RATIO
    assert "0.41 of std's, above 0.2" in u.text()


@pytest.mark.slow
def test_the_hanging_pendubots_derived_design_tracks_within_the_rule():
    """Before the tracking search the derived design (Np 1116, R 2349, Kalman 5) had erd/std
    0.27 on the plant and on the linear model; now it meets every linear rule and the
    tracking one, on the linear model and on the plant."""
    d = defaults.derive_design(str(ROOT / "robots" / "pendubot.urdf"), None, {}, echo=lambda line: None)
    assert not d.unmet
    state = {"prepared": None, "ctrls": {}}
    ratio = defaults.tracking_ratio(d.raw, {}, state)
    assert ratio <= rules.TRACK_RATIO
    from mbctl.studyconfig import study_from_dict

    config = study_from_dict({**d.raw, "study": {**d.raw["study"], "controllers": ["std", "erd"]}}, None, {})
    results, _ = simulate(config, ["std", "erd"])
    e = {k: results[k].metrics["e_rms_mm"] for k in ("std", "erd")}
    assert e["erd"] <= rules.TRACK_RATIO * e["std"]
    assert e["erd"] / e["std"] == pytest.approx(ratio, abs=0.02)


def _search(monkeypatch, ratio_of, design=None, ok=lambda trial: True):
    """defaults._track_search on a made-up design space: trial_of builds the [mpc] table,
    every candidate meets the linear rules unless ``ok`` says not, and the linear ratio
    is ``ratio_of(mpc table)``."""
    design = design or {}
    monkeypatch.setattr(defaults, "tracking_ratio", lambda trial, d, state: ratio_of(trial["mpc"]))

    def trial_of(Np, Nc, rho, est, pw, pa):
        return {"mpc": {"Np": Np, "Nc": Nc, "R": rho}, "estimator": {"accel_noise": est}}

    axes = {"Np": [600, 1200], "Nc": [1, 20], "rho": [1.0, 100.0], "est": [1.0, 5.0], "pw": [0.0], "pa": [0.0]}
    start = {"Np": 1200, "Nc": 1, "rho": 100.0, "est": 5.0, "pw": 0.0, "pa": 0.0}
    said = []
    out = defaults._track_search(start, axes, design, {}, trial_of, lambda trial, cand: 0.0 if ok(trial) else 1.0,
                                 said.append)
    return out, said


def test_the_tracking_search_keeps_a_design_that_already_tracks(monkeypatch):
    out, said = _search(monkeypatch, lambda mpc: 0.1)
    assert out["mpc"] == {"Np": 1200, "Nc": 1, "R": 100.0} and said == []


def test_the_tracking_search_spreads_the_moves_when_that_tracks_best(monkeypatch):
    """Here only Nc 20 with its moves spread over the horizon (move_steps = Np // Nc) tracks."""
    out, said = _search(monkeypatch, lambda mpc: 0.12 if mpc.get("move_steps") == 60 else 0.5)
    assert out["mpc"]["Nc"] == 20 and out["mpc"]["move_steps"] == 60 and said == []


def test_the_tracking_search_moves_two_keys_when_one_does_not_help(monkeypatch):
    """A lower R alone fails the linear rules (say, its quantisation); with the quieter
    estimate it meets them and tracks: the two-key stage finds it."""
    out, _ = _search(monkeypatch, lambda mpc: 0.1 if mpc["R"] == 1.0 else 0.4,
                     ok=lambda trial: trial["mpc"]["R"] == 100.0 or trial["estimator"]["accel_noise"] == 1.0)
    assert out["mpc"]["R"] == 1.0 and out == {**out, "estimator": {"accel_noise": 1.0}}


def test_the_tracking_search_says_so_when_no_design_tracks_and_keeps_the_users_blocking(monkeypatch):
    out, said = _search(monkeypatch, lambda mpc: 0.6, design={"mpc.move_steps": 10})
    assert "move_steps" not in out["mpc"]  # the user's key is applied on top, not searched
    assert len(said) == 1 and "0.6 of std's, above 0.2" in said[0]
