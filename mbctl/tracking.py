"""The tracking error that the linear closed loop predicts for a controller's feedforward.

With the input box inactive an MPC controller of mbctl is linear (:mod:`mbctl.analysis`):

    u(k) = u(k-1) - K_x x(k) - K_o o(k) + ff(k),   ff(k) = (K_z z(k))_0

K_x (and so the poles) is the same for std, erd and preview; they differ only in the
feedforward of the reference state z(k), which the law tabulates before the run
(``MPCLaw.KzZ``). Driving the analysis's loop (plant, actuator lag, encoders, speed
estimate, controller) with that feedforward, from the arm at rest at the plan's first
output, gives the tip error the linear model predicts over the run: its RMS is the
figure the study prints as ``RMS e``, without the arm's nonlinearity, the input box and
the encoders' quantisation. The design rules read erd's against std's
(:data:`mbctl.rules.TRACK_RATIO`).

Measured against the nonlinear plant (``mbctl study``) on the hanging pendubot, eight
designs (Np 1116; Nc 1-40, move_steps 1-55, R 74-2230, two Kalman filters): the linear
erd / std ratio was within 0.002 of the plant's in every one (0.114-0.357 against
0.116-0.357).
"""

from __future__ import annotations

import numpy as np

from mbctl.analysis import closed_loop, plant_with_lag


def static_pose(lm, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q - q0, u - u0) of the linear model at rest with its outputs at ``y``: the
    accelerations zero (the passive joints in balance) and Cy (q - q0) = y - y0."""
    n, m = lm.n, lm.n_in
    Cy = lm.Cd[:, :n]
    M = np.block([[lm.Ac[n:, :n], lm.Bc[n:]], [Cy, np.zeros((lm.n_out, m))]])
    rhs = np.concatenate([np.zeros(n), np.asarray(y, float) - lm.y0])
    sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return sol[:n], sol[n:]


def tracking_rms(ctrl, sensors, actuator_tau: float, r: np.ndarray) -> float | None:
    """The RMS tip error [m] over the steps of ``r`` (r(k), (n_steps, n_out)) that the
    linear closed loop of the MPC controller ``ctrl`` predicts (module docstring), or None
    for a law this model does not cover (gains scheduled along the plan, or a loop that is
    not of the velocity form)."""
    law = getattr(ctrl, "law", None)
    fb = ctrl.linear_feedback()
    if law is None or law.every or fb.loop is not None:
        return None
    loop = closed_loop(fb, sensors, actuator_tau)
    lm, idx = fb.gains.lm, loop.idx
    n, m = lm.n, lm.n_in
    ns = loop.A.shape[0]
    # the feedforward enters as the command does: into the plant (and lag) and u_prev
    _, Gam = plant_with_lag(lm, actuator_tau, lm.ts)
    B_ff = np.zeros((ns, m))
    B_ff[idx["x_d"].start : idx["x_d"].start + Gam.shape[0]] = Gam
    B_ff[idx["u_prev"]] = np.eye(m)
    # ff(k): the law's K_z z(k), and its parts on the absolute output y0 and the angle
    # terms' reference (the loop's states are deviations from q0, u0, y0)
    K_x = law.K_x[:m]
    ff_const = -K_x[:, 2 * n :] @ lm.y0
    if law.offset:
        ff_const = ff_const - law.K_o[:m] @ (lm.q0[law.offset_joints] - law.pred.offset_ref)
    n_steps = r.shape[0]
    ff = law.KzZ[:n_steps, :m] + ff_const
    # at rest at the first output: every part of the loop at its steady value
    q_s, u_s = static_pose(lm, r[0])
    xd_s = np.concatenate([q_s, np.zeros(n)])
    s = np.zeros(ns)
    s[idx["x_d"]] = xd_s
    if idx["tau"].stop > idx["tau"].start:
        s[idx["tau"]] = u_s
    if idx["q_prev"].stop > idx["q_prev"].start:
        s[idx["q_prev"]] = q_s
    if idx["x_hat"].stop > idx["x_hat"].start:
        s[idx["x_hat"]] = xd_s
    s[idx["xd_prev"]] = xd_s
    s[idx["u_prev"]] = u_s
    # y(k) - r(k) = Cy q(k) - (r(k) - y0), q(k) the first n rows of s
    A, Cq = loop.A, lm.Cd[:, :n]
    d = np.asarray(r, float) - lm.y0
    total = 0.0
    drive = ff @ B_ff.T  # (n_steps, ns)
    for k in range(n_steps):
        e = Cq @ s[:n] - d[k]
        total += float(e @ e)
        s = A @ s + drive[k]
    return float(np.sqrt(total / n_steps))
