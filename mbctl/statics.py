"""Statics of a robot: static residuals, equilibria and poses for given outputs.

An equilibrium is a pose where gravity and the springs are held by the actuators alone,

    g(q) + K (q - q_rest) = P u0,

so that the passive coordinates are in balance; the linear model (paper eq. 2-3) is taken
about one. :class:`mbctl.robot.Robot` keeps these as methods that call the functions here.
"""

from __future__ import annotations

import numpy as np

from mbctl.errors import RobotError


def static_residual(robot, q, data=None) -> tuple[np.ndarray, np.ndarray]:
    """(u0, r): the actuator torque that best holds q at rest, and the residual
    generalised force [N m] that no actuator can supply (zero at an equilibrium)."""
    tau = robot.gravity(q, data) + robot.K @ (np.asarray(q) - robot.q_rest)
    u0, *_ = np.linalg.lstsq(robot.P, tau, rcond=None)
    return u0, tau - robot.P @ u0


def find_equilibrium(robot, q, *, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
    """Solve the passive coordinates for static balance, actuated ones held at ``q``."""
    import pinocchio as pin

    q = np.array(q, float)
    data = robot.new_data()
    p = robot.passive
    _, r = static_residual(robot, q, data)
    for _ in range(max_iter):
        norm = np.max(np.abs(r[p]), initial=0.0)
        if norm < tol:
            return q
        dg = pin.computeGeneralizedGravityDerivatives(robot.model, data, q)
        J = (dg + robot.K)[np.ix_(p, p)]
        step = np.linalg.lstsq(J, r[p], rcond=None)[0]
        # Damped Newton: halve the step until the residual decreases.
        alpha = 1.0
        while True:
            trial = q.copy()
            trial[p] -= alpha * step
            _, r_trial = static_residual(robot, trial, data)
            if np.max(np.abs(r_trial[p])) < norm or alpha < 1e-6:
                break
            alpha *= 0.5
        q, r = trial, r_trial
    raise RobotError(
        f"no equilibrium found near q = {np.round(q, 6).tolist()}: passive residual "
        f"{np.abs(r[p]).max():.3e} {robot.unit(int(p[np.argmax(np.abs(r[p]))]), 'effort')} after {max_iter} Newton steps"
    )


def pose_for_output(robot, y, q_guess=None, *, tol: float = 1e-12, max_iter: int = 100):
    """A static pose whose outputs equal ``y`` [m], passive joints in balance."""
    q = np.array(robot.default_q0() if q_guess is None else q_guess, float)
    y = np.atleast_1d(np.asarray(y, float))
    data = robot.new_data()
    a, p = robot.actuated, robot.passive
    lo, hi = robot.position_limits()
    for _ in range(max_iter):
        q = find_equilibrium(robot, q)
        err = robot.outputs(q, data) - y
        if np.max(np.abs(err)) < tol:
            return _inside_limits(robot, q, y)
        # Passive joints follow the actuated ones at equilibrium: dq_p = -Kpp^-1 Kpa dq_a.
        import pinocchio as pin

        Ks = pin.computeGeneralizedGravityDerivatives(robot.model, data, q) + robot.K
        S = np.eye(robot.n)[:, a]
        if p.size:  # lstsq: a passive joint without spring or gravity (a free rigid mode) stays put
            S[p] = -np.linalg.lstsq(Ks[np.ix_(p, p)], Ks[np.ix_(p, a)], rcond=None)[0]
        J = robot.output_jacobian(q, data) @ S
        q[a] -= np.linalg.lstsq(J, err, rcond=None)[0]
        q[a] = np.clip(q[a], lo[a], hi[a])  # the search stays inside the joints' limits
    raise RobotError(f"output {y.tolist()} m is out of reach of {robot.urdf_path.name}")


def _inside_limits(robot, q, y) -> np.ndarray:
    """``q`` with each revolute angle moved by whole turns into the joint's limits (the
    same pose); a pose that no turn brings inside them is an error naming the joint."""
    lo, hi = robot.position_limits()
    q = np.array(q, float)
    two_pi = 2.0 * np.pi
    for i in range(q.size):
        if lo[i] <= q[i] <= hi[i]:
            continue
        if robot.model.joints[i + 1].shortname().startswith("JointModelR"):  # revolute (any axis)
            turned = q[i] + two_pi * np.ceil((lo[i] - q[i]) / two_pi)
            if turned <= hi[i]:
                q[i] = turned
                continue
        raise RobotError(
            f"the start pose for the output {np.round(y, 6).tolist()} m puts joint {robot.joint_names[i]!r} at "
            f"{q[i]:.4g}, outside its limits [{lo[i]:.4g}, {hi[i]:.4g}]; start the reference inside the "
            "arm's reach within its limits (reference.start), or widen the limits in the URDF"
        )
    return q
