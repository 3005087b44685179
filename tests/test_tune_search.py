"""`mbctl tune`'s search space on the arms that need it (the upright pendubot: an unstable
open-loop pole, a passive joint), its refinement with low-noise Kalman estimates, and its
linear pass on the parallel pre-screen (mbctl.prescreen), unmet rules carried. The real
linear analysis throughout (nothing mocked)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mbctl import prescreen, rules, tune
from mbctl.build import prepare
from mbctl.studyconfig import study_from_dict

ROBOTS = Path(__file__).resolve().parents[1] / "robots"


def _setup(arm: str):
    cfg = study_from_dict({"study": {"robot": str(ROBOTS / f"{arm}.urdf")}, "mpc": {"Np": 100, "R": 1.0}}, None)
    raw = tune.study_table(cfg)
    base = tune._config_of(raw)
    return raw, base, prepare(base)


@pytest.fixture(scope="module")
def upright():
    return _setup("pendubot_upright")


def test_an_upright_arm_s_grid_reaches_long_horizons_and_the_passive_angle_weight(upright):
    _raw, base, prepared = upright
    lm = prepared.lm
    tau = rules.unstable_time_constant(lm)
    assert tau is not None  # the upright pendubot has an unstable open-loop pole
    grid = tune.candidate_grid(base, prepared, set())
    nps = {c.keys["mpc.Np"] for c in grid if c.source == "grid"}
    assert max(nps) * base.ts >= 3.0 * tau  # the hand-found design's 600 ms: three time constants
    a0 = rules.passive_angle_weight_scale(base.mpc.Q, lm)
    pas = {c.pa_factor for c in grid if c.source == "grid"}
    assert pas == set(tune.PA_FACTORS)
    strongest = next(c for c in grid if c.pa_factor == max(tune.PA_FACTORS))
    assert math.isclose(strongest.keys["mpc.passive_angle_weight"], max(tune.PA_FACTORS) * float(a0[0]),
                        rel_tol=1e-3)
    # Nc 4 and a Kalman estimate of the lowest grid noise come first on an upright arm
    first = grid[1]
    assert first.keys["mpc.Nc"] == max(tune.NC_GRID) and first.keys["estimator.kind"] == "kalman"
    assert first.keys["estimator.accel_noise"] == min(v for k, v in tune.TUNE_SPEED_ESTIMATES if k == "kalman")
    # a key the user fixes leaves its axis
    fixed = tune.candidate_grid(base, prepared, {"mpc.passive_angle_weight", "mpc.Nc"})
    assert all("mpc.passive_angle_weight" not in c.keys and "mpc.Nc" not in c.keys for c in fixed)


def test_a_hanging_arm_s_grid_starts_without_the_angle_weight():
    _raw, base, prepared = _setup("pendubot")
    assert rules.unstable_time_constant(prepared.lm) is None
    grid = tune.candidate_grid(base, prepared, set())
    assert grid[1].pa_factor == 0.0 and grid[1].keys["mpc.passive_angle_weight"] == 0.0
    assert grid[1].keys["estimator.kind"] == tune.TUNE_SPEED_ESTIMATES[0][0]
    # the first step along the estimate axis reaches a Kalman filter (the lowest noise): the
    # linear pass may stop before the finer steps
    kinds = [k for k, _ in tune.TUNE_SPEED_ESTIMATES]
    assert kinds[:2] == ["differentiator", "kalman"] and sorted(kinds) == sorted(k for k, _ in
                                                                                  (*rules.SPEED_ESTIMATES, ("kalman", 0)))
    assert tune.TUNE_SPEED_ESTIMATES[1] == ("kalman", tune.LOW_ACCEL_NOISE)


def test_kalman_noise_for_a_bandwidth_scales_with_the_encoder(upright):
    _raw, base, prepared = upright
    res = float(np.max(np.atleast_1d(base.sensors.resolutions(prepared.model_robot))))
    a = tune.kalman_noise_for(base, prepared, 1.5)
    assert math.isclose(a, res / math.sqrt(12.0) * 1.5**2, rel_tol=1e-2)
    fine = study_from_dict(tune.study_table(base), None, {"sensors.encoder_ppr": 40000})
    assert math.isclose(tune.kalman_noise_for(fine, prepared, 1.5), a / 10.0, rel_tol=1e-2)


def test_the_refinement_turns_a_quantisation_failure_into_a_design_that_meets_the_rules(upright):
    """The hand-found upright pendubot design (issue 17: Np 600, Nc 4, R 1e-3, passive
    weight 1e-3) fails only the quantisation rules (the torque, over 100 %, and since the
    angle rule's 1/8 of the swing bound the passive angle) with the grid's Kalman estimate;
    the refinement's lower process noise meets every rule at the same decay."""
    raw, base, prepared = upright
    gains = {"mpc.Np": 600, "mpc.Nc": 4, "mpc.R": 1e-3, "mpc.passive_weight": 1e-3}
    hand = tune.Candidate(1, {**gains, "estimator.kind": "kalman", "estimator.accel_noise": 1.0})
    unstable = tune.Candidate(2, {"mpc.Np": 20, "mpc.Nc": 1, "mpc.R": 1.0, "estimator.kind": "kalman",
                                  "estimator.accel_noise": 1.0})
    tune.linear_pass(raw, base, [hand, unstable], prepared, tune.SWING_BOUND)
    assert [u.rule for u in hand.unmet][0] == "quant_torque" and hand.linear["quant_torque_pct"] > 100
    assert {u.rule for u in hand.unmet} <= {"quant_torque", "quant_angle"}
    assert unstable.unmet and unstable.unmet[0].rule == "stable"
    refine = tune.refinement_candidates([hand, unstable], base, prepared, set(), first_id=10)
    assert len(refine) == len(tune.REFINE_BANDWIDTHS)  # the unstable one is not refined
    assert [c.id for c in refine] == list(range(10, 10 + len(refine)))
    for c in refine:
        assert c.source == "refine" and {k: c.keys[k] for k in gains} == gains
        assert c.keys["estimator.kind"] == "kalman" and c.keys["estimator.accel_noise"] < 1.0
    tune.linear_pass(raw, base, refine, prepared, tune.SWING_BOUND)
    met = [c for c in refine if not c.unmet]
    assert met, [(c.keys["estimator.accel_noise"], [u.text() for u in c.unmet]) for c in refine]
    for c in met:
        assert c.linear["quant_torque_pct"] <= rules.QUANT_PCT
        assert abs(c.linear["growth_rate_per_s"] - hand.linear["growth_rate_per_s"]) < 0.05
    # a user who fixes the estimate gets no refinement
    assert tune.refinement_candidates([hand], base, prepared, {"estimator.kind"}, 0) == []


def test_the_parallel_pre_screen_carries_the_unmet_rules_and_honours_the_budget(upright, monkeypatch):
    import copy
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform: the parallel pass falls back to the serial one")
    raw, base, prepared = upright
    cands = tune.candidate_grid(base, prepared, set())[1::97][:16]
    serial, parallel = copy.deepcopy(cands), copy.deepcopy(cands)
    tune.linear_pass(raw, base, serial, prepared, tune.SWING_BOUND)
    monkeypatch.setattr(prescreen, "MIN_PER_WORKER", 2)
    prescreen.linear_pass_parallel(raw, base, parallel, prepared, tune.SWING_BOUND, workers=2,
                                   serial=tune.linear_pass)
    assert any(c.unmet for c in serial)
    for a, b in zip(serial, parallel):
        assert a.unmet == b.unmet and a.screen == b.screen
    # a spent budget: every candidate is marked, none analysed
    spent = copy.deepcopy(cands)
    prescreen.linear_pass_parallel(raw, base, spent, prepared, tune.SWING_BOUND, workers=2,
                                   serial=tune.linear_pass, budget_s=0.0)
    assert all(c.screen == "budget" and not c.linear and not c.unmet for c in spent)


def test_tune_runs_its_linear_pass_on_the_pre_screen_and_tables_its_unmet_rules(monkeypatch):
    """tune.tune on fourlink with a grid that nothing passes (Np 5, as in test_tune.py): the
    linear pass goes through mbctl.prescreen with the workers asked for, and the rule table
    counts the unmet rules the workers sent back."""
    calls = []
    real = prescreen.linear_pass_parallel

    def spy(*args, **kwargs):
        calls.append(kwargs.get("workers"))
        return real(*args, **kwargs)

    monkeypatch.setattr(prescreen, "linear_pass_parallel", spy)
    monkeypatch.setattr(prescreen, "MIN_PER_WORKER", 2)
    cfg = study_from_dict({"study": {"robot": str(ROBOTS / "fourlink.urdf"), "duration": 4.5},
                           "mpc": {"Np": 5, "R": 1.0, "passive_weight": 0.0}}, None)
    result = tune.tune(cfg, "erd", fixed={"mpc.Np", "mpc.R", "mpc.passive_weight", "mpc.passive_angle_weight"},
                       workers=2, linear_budget_s=60.0)
    assert calls and calls[0] == 2
    assert result.chosen is None and not result.kept
    judged = [c for c in result.candidates if c.screen != "budget"]
    assert judged and all(c.unmet and c.unmet[0].rule == "stable" for c in judged)
    row = next(r for r in tune.rule_table(result) if r["rule"] == "stable")
    assert row["failed"] == row["candidates"] == len(judged)


def test_the_linear_pass_stops_when_enough_gain_sets_passed(upright, monkeypatch):
    """survivors_counter(budget) stops the pass at ENOUGH_FACTOR * budget distinct passing
    gain sets, serial and on the forked pre-screen alike; what is left is marked "enough"."""
    import copy
    import multiprocessing as mp

    raw, base, prepared = upright
    gains = {"mpc.Np": 900, "mpc.Nc": 4, "mpc.passive_weight": 0.0, "mpc.passive_angle_weight": 0.0,
             "estimator.kind": "kalman", "estimator.accel_noise": 1e-4}
    # 16 passing designs (rho 1e-5 at Np 900 meets every rule, and so do larger R nearby)
    cands = [tune.Candidate(i, {**gains, "mpc.R": 0.01 * (1 + 0.05 * i)}) for i in range(16)]
    serial = copy.deepcopy(cands)
    tune.linear_pass(raw, base, serial, prepared, tune.SWING_BOUND, enough=tune.survivors_counter(1))
    passed = [c for c in serial if not c.screen]
    assert len(passed) == tune.ENOUGH_FACTOR and all(c.screen == "enough" for c in serial[tune.ENOUGH_FACTOR:])
    assert all(not c.linear for c in serial if c.screen == "enough")
    if "fork" not in mp.get_all_start_methods():
        return
    monkeypatch.setattr(prescreen, "MIN_PER_WORKER", 2)
    monkeypatch.setattr(prescreen, "CHUNK", 1)
    parallel = copy.deepcopy(cands)
    prescreen.linear_pass_parallel(raw, base, parallel, prepared, tune.SWING_BOUND, workers=2,
                                   serial=tune.linear_pass, enough=tune.survivors_counter(1))
    n_pass = sum(1 for c in parallel if not c.screen)
    # the children see the flag after the chunk in hand: a few more than needed may pass
    assert tune.ENOUGH_FACTOR <= n_pass < len(cands)
    assert sum(1 for c in parallel if c.screen == "enough") >= 1


def test_nmpc_is_judged_on_the_plant_for_the_quantisation_angle():
    """The nonlinear MPC's linear pass analyses its law of the move (no rest-angle weight);
    the quantisation-angle rule, about holding the arm still at rest, is left to the plant
    pass's swing bound (tune.NMPC_PLANT_RULES). On paper_nmpc the move's law is above the
    rule's 0.0083 rad, yet the candidate goes on to the plant."""
    from mbctl.study import load_study

    cfg = load_study(str(ROBOTS.parent / "studies" / "paper_nmpc.toml"))
    raw = tune.study_table(cfg)
    base = tune._config_of(raw)
    prepared = prepare(base)
    nmpc = tune.Candidate(0, {})
    tune.linear_pass(raw, base, [nmpc], prepared, tune.SWING_BOUND, analysed="nmpc")
    assert nmpc.linear["stable"] and nmpc.linear["quant_angle_rms_rad"] > rules.QUANT_ANGLE
    assert nmpc.screen == "" and not nmpc.unmet


def test_a_kalman_filter_the_riccati_solver_rejects_is_a_failed_candidate_not_a_crash():
    """The refinement's lowest process noise on the 16-link chain (0.5 rad/s) makes scipy's
    Riccati solver raise ValueError (ill-conditioned); tune's pass marks that candidate
    "failed" with the reason and goes on (it crashed the whole tune)."""
    raw, base, prepared = _setup("chain16")
    low = tune.kalman_noise_for(base, prepared, min(tune.REFINE_BANDWIDTHS))
    bad = tune.Candidate(0, {"estimator.kind": "kalman", "estimator.accel_noise": low})
    fine = tune.Candidate(1, {"estimator.kind": "kalman", "estimator.accel_noise": 5.0})
    tune.linear_pass(raw, base, [bad, fine], prepared, tune.SWING_BOUND)
    assert bad.screen == "failed" and "error" in bad.linear
    assert "growth_rate_per_s" in fine.linear  # the next candidate was analysed
