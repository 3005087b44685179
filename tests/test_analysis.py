"""The closed-loop analysis (mbctl.analysis), the arm-derived defaults and the passive
damping term, checked against known cases and against simulations of the same loop."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl.preflight import analyze_study
from mbctl.linear import zoh
from mbctl.cli import app
from mbctl.controllers import make_controller
from mbctl.mpc import VelocityForm
from mbctl.plant import Sensors
from mbctl.study import controller_context, load_study, prepare, study_for_urdf

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "studies" / "paper_fig2.toml"
runner = CliRunner()


# ---------------------------------------------------------------------- known cases
def test_table1_tuning_is_linearly_unstable_at_the_flexible_mode():
    a = analyze_study(load_study(PAPER))
    assert not a.stable
    assert 2.3 <= a.growth_rate_per_s <= 3.0
    assert 6.0 <= a.dominant_hz <= 6.7
    assert a.passive_share > 0.5  # it is the passive joint that swings
    assert any("mostly passive-joint motion" in d for d in a.diagnosis)


def test_long_horizon_large_r_is_stable_with_the_known_quantisation_torque():
    a = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0}))
    assert a.stable
    assert a.spectral_radius == pytest.approx(0.99887, abs=2e-4)
    assert a.quantization_torque_rms_nm[0] == pytest.approx(0.057, rel=0.05)
    assert a.hints == []


def test_threelink_short_horizon_has_a_real_unstable_pole_and_says_why():
    config = study_for_urdf(str(ROOT / "robots" / "threelink.urdf"), {"mpc.Np": 110, "mpc.R": 1.0})
    a = analyze_study(config)
    assert not a.stable
    assert a.dominant_hz == pytest.approx(0.0, abs=1e-6)  # a real pole
    assert a.growth_rate_per_s == pytest.approx(15.6, abs=0.5)
    assert a.final_sign_s == pytest.approx(0.120, abs=0.002)
    assert any("takes its final sign (120 ms): the gain has the wrong sign" in d for d in a.diagnosis)


# ------------------------------------------------- the same loop, simulated on the linear plant
def _linear_loop(config, n_steps: int, *, noise: bool, x0=None):
    """Run the study's own controller and sensors on the ZOH linear plant with the
    actuator lag, a constant reference at y0 and (optionally) white angle noise of one
    encoder count / sqrt(12) instead of quantisation. Returns (q deviations, u)."""
    config = dataclasses.replace(config, mpc=dataclasses.replace(config.mpc, output="linear", u_max=1e6))
    prepared = prepare(config)
    ctx = controller_context(config, prepared)
    lm = ctx.lm
    ctrl = make_controller("std", ctx)
    ctrl.reference.Z[:] = lm.y0  # hold r = y0: the loop about its equilibrium
    ctrl._KzZ[:] = ctrl.reference.Z @ ctrl.K_z.T
    res = config.sensors.resolution
    sens_cfg = dataclasses.replace(config.sensors, encoder_ppr=0, angle_noise=res / np.sqrt(12) if noise else 0.0)
    sen = Sensors(sens_cfg, config.ts, lm.n)
    n, m, T = lm.n, lm.n_in, config.plant.actuator_tau
    Ap = np.block([[lm.Ac, lm.Bc], [np.zeros((m, 2 * n)), -np.eye(m) / T]])
    Bp = np.vstack([np.zeros((2 * n, m)), np.eye(m) / T])
    Phi, Gam = zoh(Ap, Bp, config.ts)
    s = np.zeros(2 * n + m)
    if x0 is not None:
        s[:n] = x0
    sen.reset(lm.q0 + s[:n])
    ctrl.reset(sen.q_meas, sen.v_est, u_prev=lm.u0, n_steps=n_steps)
    Q, U = np.zeros((n_steps, n)), np.zeros((n_steps, m))
    last = ctrl.reference.Z.shape[0] - 1
    for k in range(n_steps):
        sen.measure(lm.q0 + s[:n])
        u = ctrl.step(min(k, last), sen.q_meas, sen.v_est)
        Q[k], U[k] = s[:n], u - lm.u0
        s = Phi @ s + Gam @ (u - lm.u0)
    return Q, U


def test_growth_rate_and_frequency_match_a_simulation_of_the_same_loop():
    config = load_study(PAPER)
    a = analyze_study(config)
    Q, _ = _linear_loop(config, 4000, noise=False, x0=[0.0, 1e-3])
    qb = Q[:, 1]
    t = np.arange(qb.size) * config.ts
    early, late = slice(1000, 2000), slice(3000, 4000)
    growth = np.log(np.abs(qb[late]).max() / np.abs(qb[early]).max()) / (t[3000] - t[1000])
    assert growth == pytest.approx(a.growth_rate_per_s, rel=0.1)
    crossings = np.flatnonzero(np.diff(np.sign(qb[2000:])) != 0)
    freq = 0.5 * (crossings.size - 1) / ((crossings[-1] - crossings[0]) * config.ts)
    assert freq == pytest.approx(a.dominant_hz, rel=0.03)


@pytest.mark.parametrize("estimator", ["differentiator", "kalman"])
def test_quantisation_torque_matches_a_simulation_with_white_angle_noise(estimator):
    config = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "estimator.kind": estimator})
    a = analyze_study(config)
    _, U = _linear_loop(config, 30000, noise=True)
    rms = float(np.sqrt(np.mean(U[3000:, 0] ** 2)))
    assert rms == pytest.approx(a.quantization_torque_rms_nm[0], rel=0.08)


LARGE_QUANT = {"mpc.Np": 200, "mpc.R": 10.0}  # the paper's arm, a stiff weight: 15 % of the effort limit


def test_a_large_quantisation_torque_matches_the_nonlinear_plant_with_its_quantising_encoder():
    """Where the figure decides a design (15 % of the effort limit, not a few per mille), the
    applied torque the analysis predicts from white angle noise is what the nonlinear arm,
    with its real 4000-count encoders, does at rest after a small move."""
    from mbctl.study import simulate

    config = load_study(PAPER, {**LARGE_QUANT, "reference.start": -0.01, "reference.stop": 0.01,
                                "reference.move_time": 1.0, "reference.rest_time": 6.0,
                                "study.controllers": ["std"]})
    a = analyze_study(config)
    assert a.status == "stable"
    assert 10.0 < a.quantization_torque_applied_pct[0] < 30.0  # large, and far from saturating the box
    results, _ = simulate(config, ["std"])
    res = results["std"]
    rest = res.t > 3.0  # two seconds after the move, on to the end of the rest
    tau = res.tau[rest, 0] - res.tau[rest, 0].mean()
    u = res.u_cmd[rest, 0] - res.u_cmd[rest, 0].mean()
    assert np.sqrt(np.mean(tau**2)) == pytest.approx(a.quantization_torque_applied_rms_nm[0], rel=0.15)
    assert np.sqrt(np.mean(u**2)) == pytest.approx(a.quantization_torque_rms_nm[0], rel=0.15)
    # and the same figure against the linear loop driven by white noise (the model's own oracle)
    _, U = _linear_loop(load_study(PAPER, LARGE_QUANT), 30000, noise=True)
    assert float(np.sqrt(np.mean(U[3000:, 0] ** 2))) == pytest.approx(a.quantization_torque_rms_nm[0], rel=0.08)


def test_the_analysis_uses_the_speed_filter_and_the_actuator_lag_of_the_study():
    base = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0}))
    slower = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "sensors.speed_filter_hz": 20.0}))
    no_lag = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "plant.actuator_tau": 0.0}))
    second = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "sensors.speed_filter_order": 2}))
    poles = [np.sort_complex(x.poles) for x in (base, slower, no_lag, second)]
    assert not np.allclose(poles[0], poles[1])
    assert poles[2].size == poles[0].size - 1  # one lag state fewer
    assert poles[3].size == poles[0].size + 2  # one more filter state per joint
    assert slower.quantization_torque_rms_nm[0] < base.quantization_torque_rms_nm[0]


# ----------------------------------------------------------------- the passive damping term
def test_passive_speed_prediction_rows_match_rolling_the_model_forward():
    config = load_study(PAPER, {"mpc.Np": 30, "mpc.Nc": 4, "mpc.passive_weight": 1e-6})
    ctx = controller_context(config, prepare(config))
    ctrl = make_controller("std", ctx)
    pred, vf = ctrl.pred, ctrl.vf
    rng = np.random.default_rng(1)
    x = rng.normal(size=vf.n_aug) * 1e-3
    dU = rng.normal(size=config.mpc.Nc) * 1e-2
    F_p, Phi_p, _ = pred.rows("passive_weight")
    z = F_p @ x + Phi_p @ dU
    xi, passive = x.copy(), vf.passive
    for i in range(config.mpc.Np):
        du = dU[min(i, config.mpc.Nc - 1)] if i < config.mpc.Nc else 0.0
        xi = vf.A @ xi + vf.B[:, 0] * du
        assert z[i * passive.size : (i + 1) * passive.size] == pytest.approx(xi[passive] / config.ts, rel=1e-9, abs=1e-12)


def test_passive_weight_changes_the_gain_and_damps_the_flexible_mode():
    plain = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0})
    damped = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "mpc.passive_weight": 1e-6})
    k = [make_controller("std", controller_context(c, prepare(c))).K_x for c in (plain, damped)]
    assert not np.allclose(k[0], k[1])
    a0, a1 = analyze_study(plain), analyze_study(damped)
    assert a1.growth_rate_per_s < a0.growth_rate_per_s - 2.0  # measured: -1.13 -> -4.79 /s


def test_passive_weight_on_an_arm_without_passive_joints_is_an_error():
    res = runner.invoke(app, ["analyze", "example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf",
                              "--set", "mpc.passive_weight=[1.0, 2.0]"])
    assert res.exit_code == 1 and "passive_weight has 2 values" in res.stderr


# ------------------------------------------------------------------------- the command
def test_analyze_json_has_the_documented_keys():
    res = runner.invoke(app, ["analyze", str(PAPER), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    for key in ("stable", "spectral_radius", "growth_rate_per_s", "dominant_hz", "poles",
                "quantization_torque_rms_nm", "hints"):
        assert key in d
    assert d["stable"] is False and d["quantization_torque_rms_nm"] == [None]  # strict JSON
    assert all(len(p) == 2 for p in d["poles"])


def test_analyze_text_names_the_verdict_and_the_limits_of_the_analysis():
    res = runner.invoke(app, ["analyze", str(PAPER), "--set", "mpc.Np=200", "--set", "mpc.R=100"])
    assert res.exit_code == 0, res.output
    assert "stable: spectral radius 0.998" in res.stdout
    assert "bench2's output band" in res.stdout


def test_study_summary_records_the_preflight_and_warns(tmp_path):
    res = runner.invoke(app, ["study", str(PAPER), "--ctrl", "erd", "--no-record", "-q", "--out", str(tmp_path / "r"),
                              "--set", "study.duration=0.2"])
    assert res.exit_code == 0, res.output
    assert "mbctl: warning: pre-flight: the linear closed loop is unstable" in res.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["analysis"]["stable"] is False


# ------------------------------------------------------------------- arm-derived defaults
def test_twolink_keeps_the_paper():
    config = study_for_urdf(str(ROOT / "robots" / "twolink.urdf"))
    paper = load_study(PAPER)
    assert (config.mpc, config.reference, config.sensors) == (paper.mpc, paper.reference, paper.sensors)
    assert config.name == "twolink"


@pytest.mark.parametrize("arm", ["hanging3", "fourlink", "threelink_2in"])
def test_derived_defaults_meet_their_own_rules(arm):
    from mbctl import defaults

    config = study_for_urdf(str(ROOT / "robots" / f"{arm}.urdf"))
    a = analyze_study(config)
    assert a.stable and a.growth_rate_per_s <= -defaults.MIN_DECAY
    assert max(a.quantization_torque_pct) <= defaults.QUANT_PCT
    assert max(a.quantization_angle_rms_rad.values()) <= defaults.QUANT_ANGLE
    assert config.mpc.Np >= a.final_sign_s / config.ts  # the horizon is past the sign change
    ref = config.reference
    start, stop = np.atleast_1d(ref["start"]), np.atleast_1d(ref["stop"])
    assert start.size == config.mpc.Q if isinstance(config.mpc.Q, list) else start.size >= 1
    lm_y0 = prepare(config).lm.y0
    assert 0.5 * (start + stop) == pytest.approx(lm_y0, abs=1e-5)  # centred on the outputs at q0


def test_a_user_value_is_kept_and_taken_out_of_the_search():
    config = study_for_urdf(str(ROOT / "robots" / "fourlink.urdf"), {"mpc.Np": 300, "reference.move_time": 3.0})
    assert config.mpc.Np == 300 and config.reference["move_time"] == 3.0


def test_derived_study_runs_every_controller_and_erd_beats_std(tmp_path):
    res = runner.invoke(app, ["study", str(ROOT / "robots" / "threelink.urdf"), "--ctrl", "std", "--ctrl", "erd",
                              "--json", "--no-record", "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    assert {v["status"] for v in m.values()} == {"ok"}
    assert m["erd"]["e_rms_mm"] <= m["std"]["e_rms_mm"] / 5


# -------------------------------------------------------------------------- misc. issue 8
def test_the_table1_limit_cycle_shows_in_the_passive_swing(tmp_path):
    res = runner.invoke(app, ["study", str(PAPER), "--ctrl", "erd", "--json", "--no-record", "--out", str(tmp_path / "r")])
    m = json.loads(res.stdout)["erd"]
    assert m["passive_swing_rad"] >= 0.3
    assert m["tip_vibration_mm"] > 0.5


def test_set_takes_toml_lists(tmp_path):
    # Np, R (a list too) and the speed estimate set to the derived ones: they leave the
    # derivation's search (test_derived_defaults_meet_their_own_rules tests that), so the run is
    # the derived study's and this test pays no search
    res = runner.invoke(app, ["study", str(ROOT / "robots" / "threelink_2in.urdf"), "--ctrl", "erd", "--json",
                              "--no-record", "--out", str(tmp_path / "r"), "--set", "study.duration=0.1",
                              "--set", "reference.start=[0.04, 0.32]", "--set", "reference.stop=[0.05, 0.33]",
                              "--set", "mpc.Np=90", "--set", "mpc.R=[0.04503, 0.09726]",
                              "--set", 'estimator.kind="kalman"', "--set", "estimator.accel_noise=5.0"])
    assert res.exit_code == 0, res.output
    saved = (tmp_path / "r" / "study.toml").read_text()
    assert "start = [0.04, 0.32]" in saved and "stop = [0.05, 0.33]" in saved
    assert "R = [0.04503, 0.09726]" in saved


def test_urdf_damping_is_the_default_and_the_sidecar_overrides_it(tmp_path):
    from mbctl.robot import Robot

    urdf = (ROOT / "robots" / "twolink.urdf").read_text()
    marker = '<limit lower="-3.14159" upper="3.14159" effort="0" velocity="50"/>'
    assert marker in urdf
    (tmp_path / "arm.urdf").write_text(urdf.replace(marker, marker + '\n    <dynamics damping="0.003"/>'))
    side = (ROOT / "robots" / "twolink.toml").read_text().replace('"../studies/', f'"{ROOT}/studies/')
    (tmp_path / "arm.toml").write_text(side)
    assert Robot.load(tmp_path / "arm.urdf").D[1, 1] == pytest.approx(2e-4)  # the sidecar's
    (tmp_path / "arm.toml").write_text(side.replace("damping = 2.0e-4", ""))
    robot = Robot.load(tmp_path / "arm.urdf")
    assert robot.D[1, 1] == pytest.approx(0.003) and robot.sources["joint_B"]["damping"] == "urdf"
    assert np.all(np.asarray(robot.model.damping) == 0)  # applied once, by mbctl
    res = runner.invoke(app, ["info", str(tmp_path / "arm.urdf"), "--json"])
    joints = json.loads(res.stdout)["joints"]
    assert joints[1]["damping"] == pytest.approx(0.003) and joints[1]["sources"]["damping"] == "urdf"


def test_divergence_is_caught_on_an_arm_whose_urdf_gives_no_limits(tmp_path):
    res = runner.invoke(app, ["study", str(ROOT / "robots" / "hanging3.urdf"), "--ctrl", "std", "--json",
                              "--no-record", "--out", str(tmp_path / "r"), "--set", "mpc.R=1e-6",
                              "--set", "mpc.Np=20", "--set", "study.duration=3.0"])
    assert res.exit_code == 1
    m = json.loads(res.stdout)["std"]
    assert m["status"] == "diverged" and m["diverged_joint"].startswith("joint_")
    assert "travel bound (the URDF gives no limits)" in m["message"]


def test_find_equilibrium_is_an_option_of_info_study_and_analyze():
    for cmd in (["info"], ["analyze"]):
        res = runner.invoke(app, [*cmd, str(ROOT / "robots" / "twolink.urdf"), "--find-equilibrium"])
        assert res.exit_code == 0, res.output


def test_a_lighter_payload_in_the_plant_makes_the_loop_grow_faster():
    light = analyze_study(load_study(PAPER, {"plant.payload_scale": 0.8}))
    nominal = analyze_study(load_study(PAPER))
    assert light.growth_rate_per_s == pytest.approx(8.0, abs=1.0)  # independent model: about +8 /s
    assert light.growth_rate_per_s > nominal.growth_rate_per_s + 3
    assert any("plant.* mismatch" in n for n in light.notes)


@pytest.mark.slow
def test_sweep_rows_carry_each_case_analysis(tmp_path, dask_cluster):
    res = runner.invoke(app, ["sweep", str(PAPER), "--vary", "plant.payload_scale=0.8,1.2", "--ctrl", "std",
                              "--scheduler", dask_cluster, "--json", "--out", str(tmp_path / "s")])
    rows = json.loads(res.stdout)
    by_case = {r["plant.payload_scale"]: r for r in rows}
    assert by_case[0.8]["stable"] is False and by_case[1.2]["stable"] is True
    assert by_case[0.8]["growth_rate_per_s"] > 5


# --------------------------------------------------- the model relinearised along the plan
def test_relinearised_gains_follow_the_planned_pose():
    config = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 30.0, "mpc.relinearize_every": 50})
    ctx = controller_context(config, prepare(config))
    ctrl = make_controller("erd", ctx)
    models = ctrl.linear_feedback().frozen
    assert len(models) > 3
    # the output row moves with the arm (tip x = -(l1 sin qA + l2 sin(qA + qB))): cos qA
    c0 = [abs(g.lm.Cd[0, 0]) for g in models]
    assert max(c0) / min(c0) > 1.05
    gains = np.array([g.K_x[0] for g in models])
    assert np.ptp(gains, axis=0).max() > 0  # the gains are not all the same
    # a model is the arm linearised at its planned pose: its tip x is the planned reference
    lm_mid = models[len(models) // 2].lm
    assert lm_mid.robot.outputs(lm_mid.q0)[0] == pytest.approx(lm_mid.y0[0])


def test_relinearised_qp_path_matches_the_fast_path(tmp_path):
    common = ["--ctrl", "erd", "--json", "--no-record", "--set", "mpc.Np=200", "--set", "mpc.R=30",
              "--set", "mpc.relinearize_every=10", "--set", "study.duration=0.3"]  # 30 segments
    fast = runner.invoke(app, ["study", str(PAPER), *common, "--out", str(tmp_path / "a")])
    qp = runner.invoke(app, ["study", str(PAPER), *common, "--set", "mpc.fast_path=false", "--out", str(tmp_path / "b")])
    a, b = (json.loads(r.stdout)["erd"] for r in (fast, qp))
    assert b["qp_solves"] == 300 and a["qp_solves"] == 0
    assert b["e_rms_mm"] == pytest.approx(a["e_rms_mm"], rel=1e-6)
    assert b["tau_rms_nm"] == pytest.approx(a["tau_rms_nm"], rel=1e-6)


def test_relinearised_model_cuts_the_error_of_the_large_move():
    # the move itself (2 s of the paper's 2.5 s): the error of a fixed model is made there
    fixed = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 30.0, "study.duration": 2.0})
    # every 50 steps (40 models over the move): the error is 0.34 of the fixed model's, as
    # with every 10 steps (0.33), at a quarter of the tabulation
    moving = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 30.0, "mpc.relinearize_every": 50, "study.duration": 2.0})
    from mbctl.study import simulate

    e = [simulate(c, ["preview"])[0]["preview"].metrics["e_rms_mm"] for c in (fixed, moving)]
    assert e[1] < 0.6 * e[0]


@pytest.mark.slow
def test_paper_best_beats_the_papers_erd_figures_with_a_stable_loop(tmp_path):
    best = ROOT / "studies" / "paper_best.toml"
    res = runner.invoke(app, ["study", str(best), "--ctrl", "erd", "--json", "--no-record", "--out", str(tmp_path / "r")])
    m = json.loads(res.stdout)["erd"]
    assert m["status"] == "ok"
    assert m["e_max_mm"] <= 1.20 and m["e_rms_mm"] <= 0.55  # the paper's MPC-ERD: 1.20 / 0.55 mm
    assert m["tau_max_nm"] <= 3.2
    assert analyze_study(load_study(best)).stable
    # same plant, sensors and reference as the paper's study
    paper, mine = load_study(PAPER), load_study(best)
    assert (paper.plant, paper.sensors, paper.reference) == (mine.plant, mine.sensors, mine.reference)
