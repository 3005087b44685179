"""Long chains (issues 17 and 19): the robust rule, the passive-only quantisation angle,
the derived designs of the 16-link chain, and the design search's speed-ups, which must not
change what it finds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mbctl import analysis, costs, defaults, rules
from mbctl.analysis import Analysis, noise_covariance_factor
from mbctl.estimators import KalmanEstimator
from mbctl.preflight import analyze_study
from mbctl.studyconfig import load_study

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / "robots"

# the 16-link chain's derived design before the robust rule (docs/arms.md): it met every
# other linear rule and diverged on the plant (joint_1 past its limits at 1.5-3.8 s)
FRAGILE16 = {"mpc.Np": 529, "mpc.Nc": 4, "mpc.R": 66490.0, "estimator.kind": "kalman", "estimator.accel_noise": 1.0}


def _analysis(**kw):
    base = dict(controller="std", stable=True, spectral_radius=0.99, growth_rate_per_s=-5.0, dominant_hz=3.0,
                poles=np.array([0.99]), mode_shape={"a": 1.0, "b": 0.5}, passive_share=0.2,
                quantization_torque_rms_nm=[0.01], quantization_torque_pct=[1.0],
                quantization_torque_applied_rms_nm=[0.009], quantization_torque_applied_pct=[0.9],
                quantization_angle_rms_rad={"a": 1e-4, "b": 1e-4}, final_sign_s=0.05, horizon_s=0.1)
    base.update(kw)
    return Analysis(**base)


def _chain16_study(tmp_path, keys: dict):
    """A study of robots/chain16.urdf with the derived reference and ``keys`` (section.key)."""
    raw = {"study": {"robot": str(ROBOTS / "chain16.urdf")},
           "reference": {"kind": "quintic", "start": -0.0325, "stop": 0.0325, "move_time": 5.0, "rest_time": 2.642},
           "mpc": {"passive_weight": [6.565e-05 * 10**-k for k in range(15)][:15]}}
    path = tmp_path / "chain16.toml"
    lines = []
    for section, table in raw.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n")
    return load_study(path, keys)


# ------------------------------------------------------------------------------ the rules
def test_the_robust_rule_fails_a_loop_unstable_with_the_springs_off_nominal():
    assert rules.linear_unmet(_analysis(robust_growth_per_s=-0.1)) == []
    assert rules.linear_unmet(_analysis(robust_growth_per_s=None)) == []  # not checked: no rule
    (u,) = rules.linear_unmet(_analysis(robust_growth_per_s=0.25))
    assert (u.rule, u.value, u.bound) == ("robust", 0.25, 0.0)
    assert "5 % off nominal" in u.text() and "+0.25" in u.text()
    assert [x.rule for x in rules.linear_unmet(_analysis(robust_growth_per_s=0.0))] == ["robust"]  # marginal
    s = [rules.shortfall(_analysis(robust_growth_per_s=g)) for g in (-0.1, 0.0, 1.0, 8.0)]
    assert s[0] == 0.0 and 0.0 < s[1] < s[2] < s[3]


def test_the_quantisation_angle_rule_bounds_the_passive_joints_only():
    big = 2.0 * rules.QUANT_ANGLE
    driven_noisy = _analysis(quantization_angle_rms_rad={"a": big, "b": 0.5 * rules.QUANT_ANGLE}, passive_joints=("b",))
    assert rules.meets(driven_noisy)
    assert rules.passive_quant_angle(driven_noisy) == 0.5 * rules.QUANT_ANGLE
    passive_noisy = _analysis(quantization_angle_rms_rad={"a": 0.0, "b": big}, passive_joints=("b",))
    assert [u.rule for u in rules.linear_unmet(passive_noisy)] == ["quant_angle"]
    # an analysis that does not say which joints are passive: every joint counts
    assert [u.rule for u in rules.linear_unmet(_analysis(quantization_angle_rms_rad={"a": big}))] == ["quant_angle"]
    assert rules.passive_quant_angle(_analysis(passive_joints=())) == 0.0  # a fully actuated arm


# ------------------------------------------------------------------------------ the robust check
def test_the_robust_figure_is_the_worst_of_the_loops_on_the_plants_with_scaled_springs(tmp_path):
    """The fragile 16-link design: stable at the nominal springs, unstable with every spring
    5 % off. The figure equals what the analysis of a study with plant.stiffness_scale = 0.95
    and 1.05 finds (the plant loaded with the scale, another path), and the rules refuse it."""
    config = _chain16_study(tmp_path, {**FRAGILE16, "mpc.passive_angle_weight": 0.0})
    res = analyze_study(config, "std", robust=True)
    assert res.status == "stable"
    growth = [analyze_study(_chain16_study(tmp_path, {**FRAGILE16, "mpc.passive_angle_weight": 0.0,
                                                     "plant.stiffness_scale": f}), "std").growth_rate_per_s
              for f in (1 - rules.ROBUST_STIFFNESS, 1 + rules.ROBUST_STIFFNESS)]
    assert res.robust_growth_per_s == pytest.approx(max(growth), abs=1e-6)
    assert res.robust_growth_per_s > 1.0  # it grows (+8 /s at 13.4 Hz)
    assert 12.0 < res.robust_hz < 15.0  # the rotor against the first spring
    assert "robust" in [u.rule for u in rules.linear_unmet(res)]
    assert res.to_dict()["robust_growth_per_s"] == pytest.approx(res.robust_growth_per_s)


def test_an_arm_without_springs_has_no_robust_figure():
    from mbctl.linear import linearize
    from mbctl.robot import Robot
    from mbctl.robustness import perturbed_plants

    lm = linearize(Robot.load(ROBOTS / "acrobot.urdf"), None, 0.001)
    assert perturbed_plants(lm) == []


# ------------------------------------------------------------------------------ the derived designs
def _unbudgeted(monkeypatch):
    """The search without its wall-time budgets: the same candidates on a loaded machine."""
    for key in ("FIRST_PASS_BUDGET_S", "SECOND_PASS_BUDGET_S", "POLISH_BUDGET_S"):
        monkeypatch.setattr(defaults, key, 1e9)


def test_the_16_link_chain_gets_a_design_that_meets_every_rule_robust_included(monkeypatch):
    _unbudgeted(monkeypatch)
    d = defaults.derive_design(str(ROBOTS / "chain16.urdf"), None, {})
    assert d.unmet == []
    config = load_study_from_raw(d.raw)
    res = analyze_study(config, "std", robust=True)
    assert rules.meets(res) and res.robust_growth_per_s < 0.0
    assert rules.passive_quant_angle(res) <= rules.QUANT_ANGLE


@pytest.mark.slow
def test_the_16_link_chains_design_runs_on_the_plant_within_the_swing_the_rule_predicts(monkeypatch):
    """The quantisation angle rule's premise, against a simulation: the derived design runs
    (4000 ppr, the default integrator), and its passive swing at rest is at most the bound
    and at most 1 / QUANT_ANGLE_FRACTION times the predicted RMS angle."""
    from mbctl.study import simulate

    _unbudgeted(monkeypatch)
    d = defaults.derive_design(str(ROBOTS / "chain16.urdf"), None, {})
    config = load_study_from_raw(d.raw)
    predicted = rules.passive_quant_angle(analyze_study(config, "std"))
    res = simulate(config, ["std"]).results["std"]
    assert res.metrics["status"] == "ok"
    swing = res.metrics["passive_swing_rad"]
    assert swing <= rules.SWING_BOUND
    assert swing <= predicted / rules.QUANT_ANGLE_FRACTION


def load_study_from_raw(raw):
    from mbctl.studyconfig import study_from_dict

    return study_from_dict(raw, None)


@pytest.mark.slow
def test_the_search_speed_ups_do_not_change_the_design(monkeypatch):
    """The 8-link chain's derived design, with the search's speed-ups and without them (no
    cheap necessary test, the full eigendecomposition, column-by-column loops, no kept
    Kalman gains or prediction rows): the same study."""
    _unbudgeted(monkeypatch)
    # the tracking search after the polish (its own time budget) is left out: it takes the
    # polished design's exact scores either way
    monkeypatch.setattr(defaults, "_track_search", lambda start, axes, design, state, trial_of, *a, **k:
                        trial_of(*(start[key] for key in defaults.SEARCH_ORDER)))
    urdf = str(ROBOTS / "chain8.urdf")
    fast = defaults.derive_design(urdf, None, {})
    assert fast.unmet == []

    monkeypatch.setattr(defaults, "_decay_bound_test", lambda cutoff: None)
    tabulate = analysis.tabulate_loop
    monkeypatch.setattr(analysis, "tabulate_loop", lambda *a, batched=False, **k: tabulate(*a, **k))
    predict = costs.predict_rows
    monkeypatch.setattr(costs, "predict_rows", lambda A, B, C, Np, Nc, move_steps=1, cache=None:
                        predict(A, B, C, Np, Nc, move_steps))
    init = KalmanEstimator.__init__

    def fresh(self, lm, config, resolution):
        lm.__dict__.pop("_kalman_gains", None)
        init(self, lm, config, resolution)

    monkeypatch.setattr(KalmanEstimator, "__init__", fresh)
    slow = defaults.derive_design(urdf, None, {})
    assert slow.raw == fast.raw


def test_the_noise_covariance_stops_when_its_test_says_so_and_its_partial_sums_only_grow():
    rng = np.random.default_rng(0)
    A = np.diag([0.99, 0.9, 0.5]) + 0.001 * rng.standard_normal((3, 3))
    G = rng.standard_normal((3, 2))
    full = noise_covariance_factor(A, G)
    assert full is not None
    seen = []

    def record(L):
        seen.append(np.sum(L**2, axis=1))
        return False

    again = noise_covariance_factor(A, G, record)
    assert np.allclose(again @ again.T, full @ full.T) and len(seen) > 3
    final = np.sum(full**2, axis=1)
    for a, b in zip(seen, seen[1:]):
        assert np.all(b >= a - 1e-12)
    assert np.all(seen[-1] <= final + 1e-12)
    assert noise_covariance_factor(A, G, lambda L: True) == analysis.STOPPED
