"""The design rules (mbctl.rules): the horizon from the arm's physics, the weight scales,
the speed estimates, the acceptance thresholds, and the derived design's decision when no
candidate meets them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl import defaults, rules
from mbctl.analysis import Analysis, final_sign_step, horizon_sum
from mbctl.cli import app
from mbctl.linear import linearize
from mbctl.mpc import VelocityForm
from mbctl.robot import Robot

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / "robots"
DP = "example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf"


def _lm(urdf, sidecar=None):
    return linearize(Robot.load(urdf, sidecar), None, 0.001)


def _analysis(**kw):
    base = dict(controller="std", stable=True, spectral_radius=0.99, growth_rate_per_s=-5.0, dominant_hz=3.0,
                poles=np.array([0.99]), mode_shape={"a": 1.0}, passive_share=0.2,
                quantization_torque_rms_nm=[0.01], quantization_torque_pct=[1.0],
                quantization_torque_applied_rms_nm=[0.009], quantization_torque_applied_pct=[0.9],
                quantization_angle_rms_rad={"a": 1e-4}, final_sign_s=0.05, horizon_s=0.1)
    base.update(kw)
    return Analysis(**base)


# ------------------------------------------------------------------------------ the horizon
def test_the_horizon_is_past_the_sign_change_of_a_non_minimum_phase_arm():
    lm = _lm(ROBOTS / "threelink.urdf")
    n_sign = final_sign_step(horizon_sum(VelocityForm(lm), 2000))
    assert n_sign == 120
    hs = rules.horizons(lm, n_sign)
    assert hs[0] == rules.horizon_floor(lm, n_sign) == 180  # 1.5 x the sign step (the shipped design)
    assert hs == sorted(hs) and hs[-1] <= rules.NP_MAX_S / lm.ts
    assert {180, 300, 480} <= set(hs)  # the sign-change margins
    T = rules.slowest_period(lm)
    assert T == pytest.approx(1 / lm.modes()[0].freq_hz)
    assert math.ceil(2.0 * T / lm.ts) in hs  # two periods of the slowest mode


def test_an_arm_whose_sum_has_its_sign_at_once_gets_the_unstable_poles_time_constants(tmp_path):
    """The upright double pendulum: the sign rule alone gives 1 step; the rules cover half
    its unstable pole's time constant and search up to six of them."""
    lm = _lm(DP, ROBOTS / "double_pendulum.toml")
    tau = rules.unstable_time_constant(lm)
    p = lm.poles()
    assert tau == pytest.approx(1.0 / p.real.max())  # the one unstable pole, +5.58 /s
    hs = rules.horizons(lm, 1)
    assert hs[0] >= max(rules.NP_MIN, math.ceil(rules.MIN_TIME_CONSTANTS * tau / lm.ts))
    for f in rules.TIME_CONSTANT_MULTIPLES:
        assert math.ceil(f * tau / lm.ts) in hs
    assert rules.unstable_time_constant(_lm(ROBOTS / "threelink.urdf")) is None  # a stable arm


def test_an_upright_arms_control_horizon_spans_its_fastest_unstable_pole():
    """The upright pendubot's open-loop poles (eigenvalues of Ac, by numpy): +2.23 and
    +5.73 /s; Nc is NC_TIME_CONSTANTS of the fastest one's time constant (44 and 131
    samples at 1 ms); a stable arm gets NC_STABLE."""
    lm = _lm(ROBOTS / "pendubot_upright.urdf")
    ev = np.linalg.eigvals(lm.Ac)
    fastest = float(ev.real.max())
    assert fastest == pytest.approx(5.73, abs=0.01)
    assert rules.fastest_unstable_time_constant(lm) == pytest.approx(1.0 / fastest)
    assert rules.unstable_time_constant(lm) == pytest.approx(1.0 / min(ev.real[ev.real > 1e-6]))
    assert rules.control_horizons(lm) == [math.ceil(f / fastest / lm.ts) for f in rules.NC_TIME_CONSTANTS] == [44, 131]
    assert rules.control_horizons(_lm(ROBOTS / "threelink.urdf")) == list(rules.NC_STABLE)
    assert rules.fastest_unstable_time_constant(_lm(ROBOTS / "threelink.urdf")) is None


def test_prediction_rows_are_the_model_rolled_forward():
    """predict_rows against rolling x(k+1) = A x + B du (moves j < Nc, then held at 0
    increments) on a random system, for each initial state and each move."""
    from mbctl.velocity import predict_rows

    rng = np.random.default_rng(7)
    n, m, p, Np, Nc = 6, 2, 3, 25, 4
    A = rng.normal(size=(n, n)) * 0.4
    B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
    F, Phi = predict_rows(A, B, C, Np, Nc)
    x0, dU = rng.normal(size=n), rng.normal(size=m * Nc)
    x, rolled = x0.copy(), []
    for i in range(Np):
        du = dU[i * m:(i + 1) * m] if i < Nc else np.zeros(m)
        x = A @ x + B @ du
        rolled.append(C @ x)
    np.testing.assert_allclose(F @ x0 + Phi @ dU, np.concatenate(rolled), rtol=1e-10, atol=1e-10)
    F1, Phi1 = predict_rows(A, B, C, 3, 5)  # Nc > Np: the moves past the horizon see nothing
    np.testing.assert_allclose(Phi1[:, 3 * m:], 0.0)


@pytest.mark.slow
def test_the_upright_cart_pole_gets_a_balancing_design_that_meets_every_rule():
    """The second pass on an open-loop unstable arm: the derived design meets the rules,
    with Nc spanning its unstable pole and the low-noise Kalman filter."""
    d = defaults.derive_design(str(ROBOTS / "cartpole_upright.urdf"), None, {}, echo=lambda line: None)
    assert not d.unmet, [u.text() for u in d.unmet]
    lm = _lm(ROBOTS / "cartpole_upright.urdf")
    assert d.raw["mpc"]["Nc"] in rules.control_horizons(lm)
    assert d.raw["estimator"] == {"kind": "kalman", "accel_noise": rules.BALANCE_ESTIMATE[1]}


# ------------------------------------------------------------------------------ the weights
def test_r_floor_is_one_counts_tip_error_against_moves_of_the_quantisation_bound():
    """By hand on the paper's two-link arm at q0 = 0 (link 1 = 0.15 m, tip 0.15 m along
    link 2, the tip's x): dx/dq1 = -0.3 m/rad, dx/dq2 = -0.15 m/rad; one count of a
    4000-count encoder is 2 pi / 4000 rad; the floor is Np e^2 / (Nc (QUANT_PCT % of the
    limit)^2), so it scales with the encoder's resolution squared and the inverse square
    of the effort limit."""
    robot = Robot.load(ROBOTS / "twolink.urdf")
    lm = linearize(robot, None, 0.001)
    Cy = lm.Cd[:, :lm.n]
    res = 2 * np.pi / 4000
    e_hand = math.hypot(Cy[0, 0], Cy[0, 1]) * res
    assert rules.tip_count(lm, res, 1.0) == pytest.approx(e_hand, rel=1e-12)
    effort = float(robot.effort_limit[0])
    floor = rules.r_floor(lm, res, [effort], 1.0, 200, 4)
    assert floor[0] == pytest.approx(200 * e_hand**2 / (4 * (rules.QUANT_PCT / 100 * effort) ** 2), rel=1e-12)
    assert rules.r_floor(lm, 2 * res, [effort], 1.0, 200, 4)[0] == pytest.approx(4 * floor[0])
    assert rules.r_floor(lm, res, [2 * effort], 1.0, 200, 4)[0] == pytest.approx(floor[0] / 4)


def test_the_derived_search_skips_r_under_its_floor_and_keeps_the_shipped_design(monkeypatch):
    """Every candidate under R's floor fails the quantisation rule (checked on threelink's
    first pass); skipping them leaves the design found unchanged."""
    arm = str(ROBOTS / "threelink.urdf")
    d = defaults.derive_design(arm, None, {}, second_pass=False)
    monkeypatch.setattr(rules, "r_floor", lambda *a, **k: np.zeros(1))  # no floor
    d0 = defaults.derive_design(arm, None, {}, second_pass=False)
    assert d.raw["mpc"] == d0.raw["mpc"] and d.tried < d0.tried
    assert d.raw["mpc"]["Np"] == 262 and d.raw["mpc"]["R"] == 2029.0  # the shipped design


@pytest.mark.slow
def test_the_polish_keeps_a_design_that_meets_every_rule_and_decays_faster():
    """finger_edu: the first candidate meeting the rules decays near MIN_DECAY; the polished
    design meets every rule too and decays several times faster."""
    from mbctl.preflight import analyze_study
    from mbctl.studyconfig import study_from_dict

    arm = "example-robot-data:finger_edu_description/robots/finger_edu.urdf"
    side = str(ROBOTS / "finger_edu.toml")
    first = defaults.derive_design(arm, side, {}, second_pass=False)
    polished = defaults.derive_design(arm, side, {}, echo=lambda line: None)
    assert not first.unmet and not polished.unmet
    res = [analyze_study(study_from_dict(d.raw, None, {})) for d in (first, polished)]
    assert rules.meets(res[1])
    assert -res[1].growth_rate_per_s > 3 * -res[0].growth_rate_per_s


def test_r_scale_is_the_squared_sum_of_the_held_increment_response():
    vf = VelocityForm(_lm(ROBOTS / "threelink_2in.urdf"))
    Np = 50
    s = np.zeros((Np, vf.C.shape[0], vf.B.shape[1]))
    x = vf.B.copy()
    for i in range(Np):  # s(i) = C A^(i-1) B, summed term by term
        s[i] = vf.C @ x
        x = vf.A @ x
    np.testing.assert_allclose(rules.r_scale(vf, Np), (s**2).sum(axis=(0, 1)), rtol=1e-10)
    R = rules.r_value(vf, Np, 0.1)
    assert isinstance(R, list) and len(R) == 2
    np.testing.assert_allclose(R, 0.1 * (s**2).sum(axis=(0, 1)), rtol=1e-3)


def test_passive_scales_are_the_tip_cost_of_each_passive_joint():
    lm = _lm(ROBOTS / "hanging3.urdf")
    Q = 2.0
    c = lm.Cd[0, : lm.n]
    a0 = rules.passive_angle_weight_scale(Q, lm)
    np.testing.assert_allclose(a0, Q * c[lm.robot.passive] ** 2)
    w1 = 2 * np.pi * lm.modes()[0].freq_hz
    np.testing.assert_allclose(rules.passive_weight_scale(Q, lm), a0 / w1**2)
    assert rules.passive_weight_scale(Q, _lm(ROBOTS / "twolink.urdf")).size == 1


def test_estimate_keys_and_tables():
    assert rules.estimate_keys(("kalman", 5.0)) == {"estimator.kind": "kalman", "estimator.accel_noise": 5.0}
    assert rules.estimate_tables(("differentiator", 20.0)) == {
        "estimator": {"kind": "differentiator"}, "sensors": {"speed_filter_hz": 20.0}}
    assert rules.user_estimate({"sensors.speed_filter_hz": 1}) and not rules.user_estimate({"mpc.R": 1})


# ------------------------------------------------------------------------------ acceptance
def test_each_acceptance_rule_at_its_threshold():
    assert rules.linear_unmet(_analysis()) == []
    assert [u.rule for u in rules.linear_unmet(_analysis(stable=False, spectral_radius=1.01, growth_rate_per_s=2.0))] \
        == ["stable"]
    marginal = rules.linear_unmet(_analysis(spectral_radius=1 - 1e-5, growth_rate_per_s=-0.01))
    assert [u.rule for u in marginal] == ["stable"] and "marginal" in marginal[0].text()
    d = rules.MIN_DECAY
    assert rules.meets(_analysis(growth_rate_per_s=-d))
    assert [u.rule for u in rules.linear_unmet(_analysis(growth_rate_per_s=-0.99 * d))] == ["decay"]
    # the applied torque decides, not the command's
    assert rules.meets(_analysis(quantization_torque_pct=[50.0], quantization_torque_applied_pct=[rules.QUANT_PCT]))
    (u,) = rules.linear_unmet(_analysis(quantization_torque_applied_pct=[1.01 * rules.QUANT_PCT]))
    assert u.rule == "quant_torque" and f"{rules.QUANT_PCT:g} %" in u.text()
    (u,) = rules.linear_unmet(_analysis(quantization_angle_rms_rad={"a": 1.01 * rules.QUANT_ANGLE}))
    assert u.rule == "quant_angle"
    assert rules.meets(_analysis(quantization_angle_rms_rad={"a": rules.QUANT_ANGLE}))
    # the shortfall ranks: meets < fails one rule a little < fails more < unstable
    s = [rules.shortfall(a) for a in (_analysis(), _analysis(growth_rate_per_s=-0.4),
                                      _analysis(growth_rate_per_s=-0.1, quantization_torque_applied_pct=[30.0]),
                                      _analysis(stable=False, spectral_radius=1.01, growth_rate_per_s=0.1))]
    assert s[0] == 0.0 and s == sorted(s) and len(set(s)) == 4


def test_one_set_of_thresholds_shared_by_defaults_tune_and_analyze():
    from mbctl import analysis, tune

    assert defaults.MIN_DECAY == tune.MIN_DECAY == rules.MIN_DECAY
    assert tune.QUANT_PCT == defaults.QUANT_PCT == rules.QUANT_PCT
    assert tune.SWING_BOUND == rules.SWING_BOUND and defaults.QUANT_ANGLE == rules.QUANT_ANGLE
    assert not hasattr(analysis, "SUGGEST_DECAY")
    assert analysis.QUANT_WARN_PCT == rules.QUANT_WARN_PCT


# ------------------------------------------------------------------------------ the decision
@pytest.fixture
def impossible(monkeypatch):
    """Rules nothing can meet (a decay of 1e9 /s), and a search of five candidates."""
    monkeypatch.setattr(rules, "MIN_DECAY", 1e9)
    monkeypatch.setattr(rules, "RHO_CANDIDATES", (10.0,))
    monkeypatch.setattr(rules, "SPEED_ESTIMATES", (("kalman", 5.0),))
    monkeypatch.setattr(defaults, "SECOND_PASS_BUDGET_S", 0.0)


def test_no_design_meeting_the_rules_is_a_refusal_naming_each_rule(impossible):
    arm = str(ROBOTS / "threelink.urdf")
    d = defaults.derive_design(arm, None, {})
    assert d.unmet and d.searched and d.tried == len(rules.horizons(_lm(arm), 120))
    msg = defaults.refusal(d, arm)
    assert "no derived design meets the rules" in msg
    assert "slower than 1e+09 /s" in msg and f"mbctl tune {arm}" in msg
    assert "mpc.Np=" in msg and "mpc.R=" in msg  # the nearest design, as keys


def test_study_exits_1_rather_than_run_a_design_that_fails_the_rules(impossible, tmp_path):
    arm = str(ROBOTS / "threelink.urdf")
    res = CliRunner().invoke(app, ["study", arm, "--ctrl", "std", "--no-record", "--out", str(tmp_path / "r")])
    assert res.exit_code == 1
    assert "no derived design meets the rules" in res.output and "mbctl tune" in res.output
    assert not (tmp_path / "r").exists()  # nothing ran
    # a user who sets Np (or R) owns the design: it runs
    res = CliRunner().invoke(app, ["study", arm, "--ctrl", "std", "--no-record", "--out", str(tmp_path / "u"),
                                   "--set", "mpc.Np=180", "--set", "study.duration=0.5"])
    assert res.exit_code == 0, res.output


def test_the_first_pass_is_bounded_in_time(monkeypatch):
    monkeypatch.setattr(defaults, "FIRST_PASS_BUDGET_S", 0.0)
    monkeypatch.setattr(defaults, "SECOND_PASS_BUDGET_S", 0.0)
    d = defaults.derive_design(str(ROBOTS / "threelink.urdf"), None, {})
    assert d.tried == 0 and d.unmet  # nothing analysed: refused, never run unchecked
    assert "no derived design meets the rules" in defaults.refusal(d, "threelink")


def test_tune_walks_every_horizon_coarse_to_fine():
    from mbctl.build import prepare
    from mbctl.study import study_for_urdf
    from mbctl.tune import candidate_grid

    config = study_for_urdf(str(ROBOTS / "threelink.urdf"))
    prepared = prepare(config)
    grid = candidate_grid(config, prepared, set())[1:]
    horizons = sorted({c.keys["mpc.Np"] for c in grid})
    assert horizons[-1] >= 2 * rules.slowest_period(prepared.lm) / config.ts  # long horizons are searched
    first = grid[: len(horizons)]
    assert sorted(c.keys["mpc.Np"] for c in first) == horizons  # one of each horizon first
    n_coarse = len(horizons) * 2 * 10  # (Nc = 1: 7 rho, Nc = 4: 10 rho) per horizon, roughly
    coarse = grid[: n_coarse // 2]
    assert all(c.pw_factor in (0.0, None) and (c.pa_factor in (0.0, None)) for c in coarse)
    assert all(c.keys.get("estimator.kind") == "differentiator" and c.keys["sensors.speed_filter_hz"] == 50.0
               for c in coarse)


def test_an_arm_with_a_mode_no_input_moves_is_refused_at_once(tmp_path):
    """The paper's arm with joint_B's spring removed, in the horizontal plane: the rigid
    mode z = q_B + (M_BA / M_BB) q_A has z'' = 0 whatever the motor does (M q'' = [u, 0],
    by hand), so no design is stable. The derived search says so before searching (it
    took 57-67 s to find nothing)."""
    urdf = (ROBOTS / "twolink.urdf").read_text()
    side = (ROBOTS / "twolink.toml").read_text().split("[defaults]")[0]
    (tmp_path / "zero.urdf").write_text(urdf)
    (tmp_path / "zero.toml").write_text(side.replace("stiffness = 0.1772", "stiffness = 0.0"))
    lm = _lm(tmp_path / "zero.urdf")
    assert rules.unstabilisable_poles(lm) and all(abs(p) < 1e-9 for p in rules.unstabilisable_poles(lm))
    assert not rules.unstabilisable_poles(_lm(ROBOTS / "twolink.urdf"))  # with its spring
    assert not rules.unstabilisable_poles(_lm(ROBOTS / "cartpole_upright.urdf"))  # a driven rigid mode
    d = defaults.derive_design(str(tmp_path / "zero.urdf"), None, {})
    assert d.tried == 0 and [u.rule for u in d.unmet] == ["stabilisable"]
    res = CliRunner().invoke(app, ["study", str(tmp_path / "zero.urdf"), "--no-record", "--out", str(tmp_path / "r")])
    assert res.exit_code == 1 and "no input moves" in res.output and "Traceback" not in res.output


def test_the_balancing_estimate_is_searched_only_on_an_open_loop_unstable_arm():
    """On the 16-link chain a design with it diverged on the plant under quantisation (and
    ran with an ideal encoder): a stable arm's search leaves it out, an upright arm's keeps it."""
    def est_axis(urdf):
        lm = _lm(urdf)
        return defaults._axes(lm, lm.robot, {}, [100], False, False, True)["est"]

    assert rules.BALANCE_ESTIMATE not in est_axis(ROBOTS / "chain8.urdf")
    assert rules.BALANCE_ESTIMATE in est_axis(ROBOTS / "pendubot_upright.urdf")
    assert set(rules.SPEED_ESTIMATES) <= set(est_axis(ROBOTS / "chain8.urdf"))
