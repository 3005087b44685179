"""Known answers away from the symmetric point (issue 11): q0 != 0 under gravity,
u0 != 0, y0 != 0, Q != S, two outputs, against oracles that share no code with mbctl's
MPC: the cost summed by rolling the velocity-form model forward step by step, its minimum
found from finite differences of that sum (exact for a quadratic), the static torque from
Pinocchio's RNEA, and the discrete LQR gain from scipy's Riccati solver.

At q0 = 0, u0 = 0, y0 = 0, Q = S and one output, offsets and weights vanish, and bugs in
them hide: each case here makes every one of them count.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import solve_discrete_are

from mbctl.controllers import ControllerContext, make_controller
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig, VelocityForm
from mbctl.robot import Robot
from mbctl.trajectories import Quintic
from oracles import fd_optimum

ROOT = Path(__file__).resolve().parents[1]

# (robot, pose near which q0 is taken (passive joints then balanced), Q, S, R, Np, Nc)
CASES = {
    # hanging under gravity, swung sideways: q0 != 0, u0 != 0 (gravity), y0 != 0
    "hanging3": ("hanging3.urdf", [0.4, 0.0, 0.0], 3.0, 11.0, 0.02, 25, 4),
    # two outputs (tip x and y), per-output weights, Q != S, per-input R
    "threelink_2in": ("threelink_2in.urdf", [0.3, -0.5, 0.2], [1.0, 4.0], [10.0, 2.0], [0.5, 2.0], 20, 3),
}


def _setup(case):
    urdf, pose, Q, S, R, Np, Nc = CASES[case]
    robot = Robot.load(ROOT / "robots" / urdf)
    lm = linearize(robot, np.array(pose), 0.002, find_equilibrium=True)
    return robot, lm, MPCConfig(Np=Np, Nc=Nc, Q=Q, R=R, S=S, u_max=100.0)


def _w(value, size):
    w = np.atleast_1d(np.asarray(value, float))
    return np.repeat(w, size) if w.size == 1 else w


def rolled_cost(vf, x0, r, dU, Q, S, R, Np, Nc):
    """The MPC cost (eq. 7) summed by rolling x(k+1) = A x + B du forward, one step at a
    time: sum_{i<Np} |r - y(k+i)|^2_Q + |r - y(k+Np)|^2_S + sum_j |du_j|^2_R."""
    n_in = vf.B.shape[1]
    x, J = x0.copy(), 0.0
    for i in range(1, Np + 1):
        du = dU[(i - 1) * n_in: i * n_in] if i <= Nc else np.zeros(n_in)
        x = vf.A @ x + vf.B @ du
        e = r - vf.C @ x
        J += e @ ((S if i == Np else Q) * e)
    for j in range(Nc):
        du = dU[j * n_in: (j + 1) * n_in]
        J += du @ (R * du)
    return J


@pytest.mark.parametrize("case", CASES)
def test_static_torque_and_outputs_at_the_equilibrium(case):
    """u0 holds q0 at rest (RNEA: P u0 = g(q0) + K (q0 - q_rest), nothing left on the
    passive joints) and y0 is the forward kinematics of q0; both are far from 0 here."""
    robot, lm, _ = _setup(case)
    model = robot.model
    data = model.createData()
    tau = pin.rnea(model, data, lm.q0, np.zeros(robot.n), np.zeros(robot.n)) + robot.K @ (lm.q0 - robot.q_rest)
    assert np.max(np.abs(np.delete(tau, robot.actuated))) < 1e-9  # passive joints balanced
    np.testing.assert_allclose(lm.u0, tau[robot.actuated], rtol=1e-9, atol=1e-12)
    pin.framesForwardKinematics(model, data, lm.q0)
    y0 = [data.oMf[f].translation[a] for f, a in zip(robot.output_frame_ids, robot.output_axes)]
    np.testing.assert_allclose(lm.y0, y0, atol=1e-12)
    assert np.max(np.abs(lm.y0)) > 0.05 and np.max(np.abs(lm.q0)) > 0.1
    if case == "hanging3":
        assert abs(lm.u0[0]) > 1e-3  # gravity needs holding torque off the vertical


@pytest.mark.parametrize("case", CASES)
def test_first_move_is_the_minimum_of_the_rolled_cost(case):
    """std's command at a non-rest state, u0 != 0, y0 != 0 and an error in every output:
    u(k) = u(k-1) + du*_0, du* the minimum of the cost rolled forward (the oracle)."""
    robot, lm, config = _setup(case)
    Np, Nc, n_in, n_out = config.Np, config.Nc, lm.n_in, lm.n_out
    start = lm.y0 + np.linspace(0.01, -0.02, n_out)  # the reference r(0), off y0
    traj = Quintic(start=start.tolist() if n_out > 1 else float(start[0]),
                   stop=(start + 0.05).tolist() if n_out > 1 else float(start[0] + 0.05), move_time=1.0)
    ctrl = make_controller("std", ControllerContext(lm, traj, 10, mpc=config))
    rng = np.random.default_rng(3)
    q_prev = lm.q0 + 0.01 * rng.standard_normal(robot.n)
    v_prev = 0.05 * rng.standard_normal(robot.n)
    q = q_prev + 0.002 * rng.standard_normal(robot.n)
    v = v_prev + 0.1 * rng.standard_normal(robot.n)
    ctrl.reset(q_prev, v_prev, n_steps=10)  # u(-1) = u0
    u = ctrl.step(0, q, v).copy()
    # the oracle: x(0) = [dx_d; y], y from the forward kinematics of the measured angles
    vf = VelocityForm(lm)
    y = robot.outputs(q)
    x0 = np.concatenate([q - q_prev, v - v_prev, y])
    Q, S, R = _w(config.Q, n_out), _w(config.S, n_out), _w(config.R, n_in)
    dU = fd_optimum(lambda d: rolled_cost(vf, x0, start, d, Q, S, R, Np, Nc), n_in * Nc)
    np.testing.assert_allclose(u, lm.u0 + dU[:n_in], rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(dU[:n_in])) > 1e-4  # the move is not trivially zero


@pytest.mark.parametrize("case", CASES)
def test_at_rest_on_target_the_command_is_the_static_torque(case):
    """At q0, at rest, with r = y0: no move, u = u0 (an offset bug would move the arm)."""
    robot, lm, config = _setup(case)
    traj = Quintic(start=lm.y0.tolist() if lm.n_out > 1 else float(lm.y0[0]),
                   stop=lm.y0.tolist() if lm.n_out > 1 else float(lm.y0[0]), move_time=1.0)
    ctrl = make_controller("std", ControllerContext(lm, traj, 10, mpc=config))
    ctrl.reset(lm.q0, np.zeros(robot.n), n_steps=10)
    for k in range(3):
        u = ctrl.step(k, lm.q0, np.zeros(robot.n))
        np.testing.assert_allclose(u, lm.u0, atol=1e-10)


def _lqr_gain(vf, Q, R):
    """The discrete LQR gain of the velocity form with state weight C' Q C, input weight R
    (scipy's DARE: the oracle)."""
    A, B, C = vf.A, vf.B, vf.C
    Qx = C.T @ np.diag(Q) @ C
    P = solve_discrete_are(A, B, Qx, np.diag(R))
    return np.linalg.solve(np.diag(R) + B.T @ P @ B, B.T @ P @ A)


@pytest.mark.parametrize("case", ["twolink", "hanging3", "threelink_2in"])
def test_long_horizon_mpc_tends_to_the_lqr_gain(case):
    """With Nc = Np and a long horizon, the unconstrained MPC's first move is the LQR law
    du = -K x of the same weighted problem (python-control's cross-check): the gap shrinks
    with the horizon and is small at the longest; the terminal weight S (here != Q) stops
    mattering."""
    if case == "twolink":
        robot = Robot.load(ROOT / "robots" / "twolink.urdf")
        lm = linearize(robot, ts=0.01)
        Q, S, R = 2.0, 7.0, 0.05
    else:
        urdf, pose, Q, S, R, *_ = CASES[case]
        robot = Robot.load(ROOT / "robots" / urdf)
        lm = linearize(robot, np.array(pose), 0.01, find_equilibrium=True)
    vf = VelocityForm(lm)
    K = _lqr_gain(vf, _w(Q, lm.n_out), _w(R, lm.n_in))
    gaps = []
    for N in (40, 400):
        config = MPCConfig(Np=N, Nc=N, Q=Q, S=S, R=R, u_max=100.0)
        traj = Quintic(start=lm.y0.tolist() if lm.n_out > 1 else float(lm.y0[0]),
                       stop=lm.y0.tolist() if lm.n_out > 1 else float(lm.y0[0]))
        ctrl = make_controller("std", ControllerContext(lm, traj, 2, mpc=config))
        K_mpc = ctrl.K_x[: lm.n_in]
        gaps.append(np.max(np.abs(K_mpc - K)) / np.max(np.abs(K)))
    assert gaps[1] < 1e-3, gaps
    assert gaps[1] < gaps[0], gaps
