"""The cost terms (mbctl.costs): each term against an oracle that shares no code with the
prediction matrices (rolling the velocity-form model forward one step at a time), the sum
against the paper's H and gradient, and the new passive-angle regulation term
(mpc.passive_angle_weight) in the controller, the schedule and the closed-loop analysis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbctl.analysis import closed_loop
from mbctl.cli import app
from mbctl.controllers import ControllerContext, make_controller
from mbctl.costs import Horizon, InputIncrement, PassiveAngle, Prediction, TipTracking, cost_terms
from mbctl.errors import ConfigError
from mbctl.feedback import Gains
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig, VelocityForm
from mbctl.plant import Sensors
from mbctl.preflight import analyze_study
from mbctl.robot import Robot
from mbctl.study import controller_context, load_study, prepare
from mbctl.trajectories import Quintic
from oracles import fd_optimum, first_move_from_a_swing, rolled_cost

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper_fig2.toml"
runner = CliRunner()


def _hanging3():
    """Two passive joints under gravity, linearised off the symmetric point (u0 != 0)."""
    robot = Robot.load(ROOT / "robots" / "hanging3.urdf")
    return robot, linearize(robot, np.array([0.4, 0.0, 0.0]), 0.002, find_equilibrium=True)


def test_the_sum_of_the_papers_terms_is_the_papers_qp():
    """Tip tracking + dU: H = Phi' W_y Phi + W_du and G_x = Phi' W_y F, with W_y = diag(Q.., S)."""
    _, lm = _hanging3()
    vf = VelocityForm(lm)
    config = MPCConfig(Np=25, Nc=3, Q=2.0, S=5.0, R=0.3)
    pred = Prediction(vf, config)
    assert [type(t) for t in pred.terms] == [TipTracking, InputIncrement]
    F, Phi = Horizon(vf, 25, 3).tip
    Wy = np.r_[np.full(24, 2.0), 5.0]
    np.testing.assert_allclose(pred.H, Phi.T @ np.diag(Wy) @ Phi + 0.3 * np.eye(3), rtol=1e-12)
    np.testing.assert_allclose(pred.HxF, Phi.T @ np.diag(Wy) @ F, rtol=1e-12)
    np.testing.assert_allclose(pred.G_r, Phi.T @ np.diag(Wy), rtol=1e-12)
    assert pred.G_o.shape == (3, 0) and pred.offset_joints.size == 0


def test_passive_angle_rows_weight_every_row_about_the_linearisation_pose():
    robot, lm = _hanging3()
    vf = VelocityForm(lm)
    Np, Nc = 30, 4
    config = MPCConfig(Np=Np, Nc=Nc, passive_angle_weight=[2e-3, 7e-3])
    pred = Prediction(vf, config)
    F_q, Phi_q, W = pred.rows("passive_angle_weight")
    np.testing.assert_array_equal(W, np.tile([2e-3, 7e-3], Np))  # rows i = 1 .. Np, no rest window
    np.testing.assert_array_equal(pred.offset_joints, robot.passive)
    np.testing.assert_array_equal(pred.offset_ref, lm.q0[robot.passive])
    rng = np.random.default_rng(3)
    x = rng.normal(size=vf.n_aug) * 1e-3
    dU = rng.normal(size=Nc) * 1e-2
    angle = F_q @ x + Phi_q @ dU
    xi, total, p = x.copy(), np.zeros(2), list(robot.passive)
    for i in range(Np):
        xi = vf.A @ xi + vf.B[:, 0] * (dU[i] if i < Nc else 0.0)
        total = total + xi[p]
        np.testing.assert_allclose(angle[2 * i: 2 * i + 2], total, rtol=1e-9, atol=1e-14)
    # the offset's gain: G_o = Phi_q' W T with T stacking the identity
    np.testing.assert_allclose(pred.G_o, Phi_q.T @ (W[:, None] * np.tile(np.eye(2), (Np, 1))), rtol=1e-14)


def test_first_move_with_the_passive_angle_term_is_the_minimum_of_the_rolled_cost():
    """std off the symmetric point (hanging3 under gravity, u0 != 0, the passive joints
    deflected and swinging): u(k) = u(k-1) + du*_0, du* the minimum of the rolled cost."""
    robot, lm = _hanging3()
    assert np.any(np.abs(lm.u0) > 1e-3)
    target = float(lm.y0[0] + 0.01)
    traj = Quintic(start=target, stop=target, move_time=1.0)
    config = MPCConfig(Np=40, Nc=3, Q=1.0, S=4.0, R=0.05, u_max=100.0, passive_angle_weight=[3e-3, 1e-2])
    ctrl = make_controller("std", ControllerContext(lm, traj, 10, mpc=config))
    assert ctrl.schedule == []  # not scheduled: one law, an offset about q0's passive angles
    u, x0, (q_prev, v_prev, q, v) = first_move_from_a_swing(ctrl, robot, lm, seed=8)
    vf = VelocityForm(lm)
    p = robot.passive
    dU = fd_optimum(lambda d: rolled_cost(vf, x0, target, d, q[p], config,
                                          angle_weight=config.passive_angle_weight, q_ref=lm.q0[p]), config.Nc)
    np.testing.assert_allclose(u, lm.u0 + dU[:1], rtol=1e-6, atol=1e-9)
    # the QP path (fast path off) gives the same command: qp.extra_g carries the offset
    slow = make_controller("std", ControllerContext(lm, traj, 10, mpc=MPCConfig(
        **{**config.__dict__, "fast_path": False})))
    slow.reset(q_prev, v_prev, n_steps=10)
    np.testing.assert_allclose(slow.step(0, q, v), u, rtol=1e-7, atol=1e-10)
    # without the term the command differs
    plain = make_controller("std", ControllerContext(lm, traj, 10, mpc=MPCConfig(
        Np=40, Nc=3, Q=1.0, S=4.0, R=0.05, u_max=100.0)))
    plain.reset(q_prev, v_prev, n_steps=10)
    assert abs(plain.step(0, q, v)[0] - u[0]) > 1e-3 * abs(u[0] - lm.u0[0])


def test_relinearised_passive_angle_term_regulates_about_each_segments_pose():
    """hanging3 under gravity: the passive joints' balance moves with the pose, so each
    segment's offset reference is its own linearisation pose's passive angles."""
    robot, lm = _hanging3()
    traj = Quintic(start=float(lm.y0[0] - 0.03), stop=float(lm.y0[0] + 0.03), move_time=1.0)
    config = MPCConfig(Np=40, Nc=2, R=0.05, u_max=100.0, relinearize_every=100, passive_angle_weight=1e-2)
    ctrl = make_controller("std", ControllerContext(lm, traj, 500, mpc=config))
    assert len(ctrl.schedule) > 2
    for seg in ctrl.schedule:
        np.testing.assert_array_equal(seg.o_ref, seg.lm.q0[list(robot.passive)])
        assert np.any(seg.K_o)
    refs = {tuple(np.round(s.o_ref, 9)) for s in ctrl.schedule}
    assert len(refs) > 2  # the planned poses' balances differ
    assert len(ctrl.linear_feedback().frozen) == len(ctrl.schedule)


def test_the_analysis_feeds_back_the_passive_angle_gain():
    """The loop includes -K_o q_p: the same gains without it give other poles; a passive
    deviation alone moves the command by -K_o times it; and the term moves the poles of
    the paper's arm (the passive mode it regulates)."""
    config = load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0, "mpc.passive_angle_weight": 1e-2})
    ctrl = make_controller("std", controller_context(config, prepare(config)))
    fb = ctrl.linear_feedback()
    g = fb.gains
    assert g.joints == tuple(ctrl.lm.robot.passive) and np.any(g.K_o)
    sensors = Sensors(config.sensors, config.ts, ctrl.lm.n)
    with_o = closed_loop(fb, sensors, config.plant.actuator_tau)
    without = closed_loop(fb, sensors, config.plant.actuator_tau, gains=Gains(g.lm, g.K_x))
    assert not np.allclose(np.sort_complex(np.linalg.eigvals(with_o.A)), np.sort_complex(np.linalg.eigvals(without.A)))
    s = np.zeros(with_o.A.shape[0])
    dq = np.zeros(ctrl.lm.n)
    dq[ctrl.lm.robot.passive[0]] = 1e-3
    du = (with_o.Cu @ s + with_o.Du @ dq) - (without.Cu @ s + without.Du @ dq)
    assert du[0] == pytest.approx(-g.K_o[0, 0] * 1e-3, rel=1e-9)
    off = analyze_study(load_study(PAPER, {"mpc.Np": 200, "mpc.R": 100.0}))
    on = analyze_study(config)
    assert on.spectral_radius != pytest.approx(off.spectral_radius, rel=1e-6)


def test_passive_angle_weight_is_checked():
    with pytest.raises(ConfigError, match="passive_angle_weight"):
        MPCConfig(passive_angle_weight=-1.0)
    _, lm = _hanging3()
    vf = VelocityForm(lm)
    vf.passive = []  # an arm without a passive joint
    with pytest.raises(ConfigError, match="mpc.passive_angle_weight = 1.0; the arm has no passive joint"):
        Prediction(vf, MPCConfig(Np=10, passive_angle_weight=1.0))
    res = runner.invoke(app, ["analyze", str(PAPER), "--set", "mpc.passive_angle_weight=[1.0, 2.0]"])
    assert res.exit_code == 1 and "passive_angle_weight has 2 values" in res.stderr


def test_cost_terms_are_the_papers_two_then_those_switched_on():
    terms = cost_terms(MPCConfig(passive_angle_weight=1e-3))
    assert [type(t).__name__ for t in terms] == ["TipTracking", "InputIncrement", "PassiveAngle"]
    assert isinstance(terms[-1], PassiveAngle) and terms[-1].offset and not terms[-1].scheduled
