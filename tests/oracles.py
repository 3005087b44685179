"""Independent oracles shared by the tests (hand-derived; never used by the product)."""

from __future__ import annotations

import numpy as np


def fd_optimum(cost, nz, h=1e-3):
    """argmin of a quadratic from central differences of it (exact up to rounding)."""
    g = np.array([(cost(h * e) - cost(-h * e)) / (2 * h) for e in np.eye(nz)])
    H = np.empty((nz, nz))
    for i, ei in enumerate(np.eye(nz)):
        for j, ej in enumerate(np.eye(nz)):
            H[i, j] = (cost(h * (ei + ej)) - cost(h * (ei - ej)) - cost(h * (ej - ei)) + cost(-h * (ei + ej))) / (4 * h * h)
    return -np.linalg.solve(H, g)


def rolled_cost(vf, x0, r, dU, q_p0, config, *, angle_weight, q_ref, speed_weight=0.0):
    """eq. 7 plus passive-joint terms, summed by rolling x(k+1) = A x + B du one step at a
    time: sum_i Q (r - y_i)^2 (S at i = Np) + speed_weight |v_p(k+i)|^2
    + angle_weight |q_p(k+i) - q_ref|^2, plus R |dU|^2 (every predicted step weighted)."""
    x, J, q_p = x0.copy(), 0.0, q_p0.copy()
    p, ts = vf.passive, vf.ts
    w = np.broadcast_to(np.asarray(angle_weight, float), (len(p),))
    for i in range(1, config.Np + 1):
        du = dU[i - 1] if i <= config.Nc else 0.0
        x = vf.A @ x + vf.B[:, 0] * du
        e = r - (vf.C @ x)[0]
        J += (config.S if i == config.Np else config.Q) * e * e
        J += speed_weight * float(np.sum((x[p] / ts) ** 2))
        q_p = q_p + x[p]
        J += float(np.sum(w * (q_p - q_ref) ** 2))
    return J + config.R * float(dU @ dU)


def first_move_from_a_swing(ctrl, robot, lm, seed):
    """The controller's first command from a deflected, swinging state about q0 (random,
    seeded), with the velocity-form state x0 = [dq, dv, y] it is computed from and (q_prev, v_prev, q, v)."""
    rng = np.random.default_rng(seed)
    q_prev = lm.q0 + 0.02 * rng.standard_normal(robot.n)
    v_prev = 0.05 * rng.standard_normal(robot.n)
    q = q_prev + 0.002 * rng.standard_normal(robot.n)
    v = v_prev + 0.1 * rng.standard_normal(robot.n)
    ctrl.reset(q_prev, v_prev, n_steps=10)
    u = ctrl.step(0, q, v).copy()
    x0 = np.concatenate([q - q_prev, v - v_prev, robot.outputs(q)])
    return u, x0, (q_prev, v_prev, q, v)


def rolled_outputs(A, B, C, x0, dU, Np: int, Nc: int, move_steps: int):
    """z(k+1) .. z(k+Np) by rolling x(k+1) = A x + B du one step at a time, with move j of
    dU (n_in values each) applied at step j * move_steps and no increment at the others
    (move blocking: each move's input held move_steps samples, the last to the end)."""
    m = B.shape[1]
    x, out = np.array(x0, float), []
    for i in range(Np):
        j, rem = divmod(i, move_steps)
        du = dU[j * m:(j + 1) * m] if rem == 0 and j < Nc else np.zeros(m)
        x = A @ x + B @ du
        out.append(C @ x)
    return np.concatenate(out)


def rolled_reference_motion(A, B, C, A_z, C_z, Pi, Gamma, z0, steps: int):
    """The largest output error max_i |C x_i - C_z z_i| over ``steps`` steps of the model
    x+ = A x + B Gamma z from x_0 = Pi z0, z+ = A_z z, rolled one step at a time: zero (up
    to rounding) exactly when (Pi, Gamma) solve the regulator equations."""
    x, z, worst = Pi @ z0, np.array(z0, float), 0.0
    for _ in range(steps):
        worst = max(worst, float(np.max(np.abs(C @ x - C_z @ z))))
        x = A @ x + B @ (Gamma @ z)
        z = A_z @ z
    return worst
