"""The rest-phase damping terms of the MPC (mpc.passive_rest_weight and
mpc.passive_rest_angle_weight, issue 9): prediction rows against rolling the model
forward, the controller's command against the minimum of the cost rolled forward (an
oracle that shares no code with mbctl's prediction matrices), the QP path against the
fast path, the defaults against the paper's cost, and the closed-loop analysis."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from typer.testing import CliRunner

from mbctl.analysis import closed_loop
from mbctl.preflight import analyze_study
from mbctl.cli import app
from mbctl.controllers import ControllerContext, make_controller
from mbctl.feedback import Gains
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig, Prediction, VelocityForm
from mbctl.plant import Sensors
from mbctl.robot import Robot
from mbctl.study import controller_context, load_study, prepare
from mbctl.trajectories import Quintic
from oracles import fd_optimum, first_move_from_a_swing, rolled_cost

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper_fig2.toml"
BEST = ROOT / "studies" / "paper_best.toml"
runner = CliRunner()


def _twolink():
    robot = Robot.load(ROOT / "robots" / "twolink.urdf")
    return robot, linearize(robot, np.array([0.3, 0.0]), 0.001, find_equilibrium=True)


def _hanging3():
    """Two passive joints whose static balance moves with the pose (gravity)."""
    robot = Robot.load(ROOT / "robots" / "hanging3.urdf")
    return robot, linearize(robot, np.array([0.4, 0.0, 0.0]), 0.002, find_equilibrium=True)


def test_rest_rows_match_rolling_the_model_forward():
    """F_q x + Phi_q dU is the passive angle's predicted change (the running sum of the
    rolled increments); the speed and angle weights sit on the rows from rest_from on."""
    _, lm = _twolink()
    vf = VelocityForm(lm)
    Np, Nc, rest_from = 30, 4, 12
    config = MPCConfig(Np=Np, Nc=Nc, passive_weight=2e-6, passive_rest_weight=5e-6,
                       passive_rest_angle_weight=3e-3)
    pred = Prediction(vf, config, rest_from)
    rng = np.random.default_rng(4)
    x = rng.normal(size=vf.n_aug) * 1e-3
    dU = rng.normal(size=Nc) * 1e-2
    F_q, Phi_q, Wq = pred.rows("passive_rest_angle_weight")
    F_p, Phi_p, Wp = pred.rows("passive_weight")
    F_r, Phi_r, Wr = pred.rows("passive_rest_weight")
    np.testing.assert_array_equal(F_r, F_p)  # the rest speed term weights the same rows
    angle = F_q @ x + Phi_q @ dU
    speed = F_p @ x + Phi_p @ dU
    xi, total, p = x.copy(), 0.0, vf.passive[0]
    for i in range(Np):
        xi = vf.A @ xi + vf.B[:, 0] * (dU[i] if i < Nc else 0.0)
        total += xi[p]
        assert angle[i] == pytest.approx(total, rel=1e-9, abs=1e-14)
        assert speed[i] == pytest.approx(xi[p] / lm.ts, rel=1e-9, abs=1e-12)
    np.testing.assert_array_equal(Wq, np.r_[np.zeros(rest_from), np.full(Np - rest_from, 3e-3)])
    np.testing.assert_array_equal(Wp, np.full(Np, 2e-6))
    np.testing.assert_array_equal(Wr, np.r_[np.zeros(rest_from), np.full(Np - rest_from, 5e-6)])
    # no row at rest: the paper's cost plus passive_weight only
    plain = Prediction(vf, config, None)
    assert plain.rows("passive_rest_angle_weight") is None and not np.any(plain.G_o)
    assert plain.rows("passive_rest_weight") is None
    np.testing.assert_array_equal(plain.rows("passive_weight")[2], np.full(Np, 2e-6))


def test_first_move_at_rest_is_the_minimum_of_the_rolled_cost_with_the_rest_terms():
    """std at rest on a target off q0, from a swinging, deflected state: u(k) = u(k-1) +
    du*_0, du* the minimum of the rolled cost with the rest speed and angle terms, about
    the passive joint's static balance at the target (checked with Pinocchio's RNEA)."""
    robot, lm = _hanging3()
    target = float(lm.y0[0] + 0.01)
    traj = Quintic(start=target, stop=target, move_time=1.0)  # the whole plan is at rest
    config = MPCConfig(Np=40, Nc=3, Q=1.0, S=4.0, R=0.05, u_max=100.0, passive_weight=1e-6,
                       passive_rest_weight=2e-6, passive_rest_angle_weight=5e-3)
    ctrl = make_controller("std", ControllerContext(lm, traj, 10, mpc=config))
    # the rest pose: the target's output, the passive joint balanced
    q_star = robot.pose_for_output(np.array([target]), lm.q0)
    model, data = robot.model, robot.model.createData()
    tau = pin.rnea(model, data, q_star, np.zeros(robot.n), np.zeros(robot.n)) + robot.K @ (q_star - robot.q_rest)
    assert np.max(np.abs(np.delete(tau, robot.actuated))) < 1e-9
    assert robot.outputs(q_star)[0] == pytest.approx(target, abs=1e-12)
    q_rest = ctrl.schedule[-1].o_ref  # the rest-angle term's offset reference
    np.testing.assert_allclose(q_rest, q_star[robot.passive], atol=1e-12)
    assert np.max(np.abs(q_rest - lm.q0[robot.passive])) > 1e-3  # the offset counts

    u, x0, (q_prev, v_prev, q, v) = first_move_from_a_swing(ctrl, robot, lm, seed=5)
    vf = VelocityForm(lm)
    p = robot.passive
    dU = fd_optimum(lambda d: rolled_cost(
        vf, x0, target, d, q[p], config, angle_weight=config.passive_rest_angle_weight, q_ref=q_star[p],
        speed_weight=config.passive_weight + config.passive_rest_weight), config.Nc)
    np.testing.assert_allclose(u, lm.u0 + dU[:1], rtol=1e-6, atol=1e-9)
    # without the angle term the command differs: the term is in the optimum
    plain = make_controller("std", ControllerContext(lm, traj, 10, mpc=MPCConfig(
        Np=40, Nc=3, Q=1.0, S=4.0, R=0.05, u_max=100.0, passive_weight=1e-6, passive_rest_weight=2e-6)))
    plain.reset(q_prev, v_prev, n_steps=10)
    assert abs(plain.step(0, q, v)[0] - u[0]) > 1e-3 * abs(u[0] - lm.u0[0])


def test_defaults_keep_the_papers_fixed_gains():
    config = load_study(PAPER)
    ctrl = make_controller("erd", controller_context(config, prepare(config)))
    assert config.mpc.passive_rest_weight == 0.0 and config.mpc.passive_rest_angle_weight == 0.0
    fb = ctrl.linear_feedback()
    assert ctrl.schedule == [] and fb.frozen == () and fb.gains.K_o.size == 0


def test_rest_weight_without_relinearising_tabulates_per_step_gains_of_the_fixed_model():
    config = load_study(PAPER, {"mpc.Np": 60, "mpc.R": 30.0, "mpc.passive_rest_angle_weight": 3e-3})
    ctrl = make_controller("std", controller_context(config, prepare(config)))
    models = ctrl.linear_feedback().frozen
    assert all(m.lm is ctrl.lm for m in models)  # the model stays the one at q0
    assert len(models) == config.mpc.Np + 1  # rest rows 0 .. Np: one set of gains each
    assert not np.any(models[0].K_o) and np.any(models[-1].K_o)  # K_o only once rest is in view


def test_rest_angle_qp_path_matches_the_fast_path(tmp_path):
    common = ["--ctrl", "erd", "--json", "--no-record", "--set", "reference.move_time=0.3",
              "--set", "reference.rest_time=0.3", "--set", "mpc.Np=60", "--set", "mpc.Nc=4"]
    fast = runner.invoke(app, ["study", str(BEST), *common, "--out", str(tmp_path / "a")])
    qp = runner.invoke(app, ["study", str(BEST), *common, "--set", "mpc.fast_path=false", "--out", str(tmp_path / "b")])
    assert fast.exit_code == 0, fast.output
    a, b = (json.loads(r.stdout)["erd"] for r in (fast, qp))
    assert b["qp_solves"] == 600 and a["qp_solves"] == 0
    assert b["e_rms_mm"] == pytest.approx(a["e_rms_mm"], rel=1e-6)
    assert b["passive_swing_rad"] == pytest.approx(a["passive_swing_rad"], rel=1e-6)


def test_the_analysis_feeds_back_the_rest_angle_gain():
    """The loop frozen at rest includes -K_o q_p: built without it, the poles differ; and
    its first step matches the controller's own command for the same deviation."""
    config = load_study(BEST, {"reference.move_time": 0.3, "reference.rest_time": 0.3, "mpc.Np": 60,
                               "estimator.kind": "differentiator"})  # xd = the measured angles
    prepared = prepare(config)
    ctrl = make_controller("erd", controller_context(config, prepared))
    fb = ctrl.linear_feedback()
    rest = fb.frozen[-1]
    lm_r, K_q = rest.lm, rest.K_o
    assert np.any(K_q) and rest.joints == tuple(lm_r.robot.passive)
    sensors = Sensors(config.sensors, config.ts, lm_r.n)
    with_q = closed_loop(fb, sensors, config.plant.actuator_tau, gains=rest)
    without = closed_loop(fb, sensors, config.plant.actuator_tau, gains=Gains(lm_r, rest.K_x))
    assert not np.allclose(np.linalg.eigvals(with_q.A), np.linalg.eigvals(without.A))
    # a deviation of the passive angle alone: the command moves by -K_q[0] times it
    s = np.zeros(with_q.A.shape[0])
    dq = np.zeros(lm_r.n)
    dq[lm_r.robot.passive[0]] = 1e-3
    du = (with_q.Cu @ s + with_q.Du @ dq) - (without.Cu @ s + without.Du @ dq)
    assert du[0] == pytest.approx(-K_q[0, 0] * 1e-3, rel=1e-9)


@pytest.mark.slow
def test_paper_best_meets_the_swing_target_on_its_seeds_and_payloads(tmp_path):
    """Issue 9's targets of studies/paper_best.toml beyond the error: swing at rest, the
    noise seeds and the payloads."""
    def run(*sets):
        args = ["study", str(BEST), "--ctrl", "erd", "--json", "--no-record", "--out", str(tmp_path / "r")]
        for s in sets:
            args += ["--set", s]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        return json.loads(res.stdout)["erd"]

    nominal = run()
    assert nominal["passive_swing_rad"] <= 0.02
    for seed in range(3):
        m = run("sensors.angle_noise=1e-5", f"sensors.seed={seed}")
        assert m["e_max_mm"] <= 1.5 and m["e_rms_mm"] <= 0.65
    for scale in (0.8, 1.2):
        m = run(f"plant.payload_scale={scale}")
        assert m["e_rms_mm"] <= 1.0 and m["passive_swing_rad"] <= 0.05
