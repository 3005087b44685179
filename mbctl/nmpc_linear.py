"""The nonlinear MPC linearised at q0 (:mod:`mbctl.nmpc`): its law read off by central
differences of its own real-time iteration, and that law's closed loop with the plant,
the actuator lag, the encoders and the speed estimate (the pre-flight's and the
analysis's view, :mod:`mbctl.feedback`); and the first plan's passive-joint speed at q0,
which screens out a tip-only cost that swings the arm (:data:`PLAN_SPEED_LIMIT`)."""

from __future__ import annotations

import numpy as np

from mbctl.analysis import advance_plant, filtered_difference, plant_with_lag, state_layout, tabulate_loop

# [rad/s per mm of tip error]: with no passive-joint term in the cost (passive_weight,
# passive_rest_weight and passive_rest_angle_weight all 0), the largest passive-joint speed the first plan at q0
# may ask for. Measured (docs/results.md, "Nonlinear MPC"): above it every design diverged
# or swung (hanging3 11.2 and fourlink 25.1 at R = 1e-4: diverged; threelink 15.3: swung
# 0.28 rad; paper_nmpc at R = 1e-5 10.2: swung 0.092 rad at rest); the defaults ask for
# 0.3-0.5, paper_nmpc 4.8 (R = 1e-4) and 10.2 (R = 1e-5, both with its rest-angle term).
PLAN_SPEED_LIMIT = 8.0


def linear_law(ctrl, eps: float = 1e-6):
    """(K_x, K_u, K_d): the real-time iteration at rest at q0, linearised,

        u(k) - u0 = K_x (x_hat(k) - x0) + K_u (u(k-1) - u0) + K_d d_hat(k)

    with the reference held at y0 (its part is a feedforward outside the loop), the plan at
    rest, and no rest term (the rest-angle and rest-speed weights act once the plan's final
    rest enters the horizon). Read off by central differences of the preparation and feedback phases
    themselves (the state and disturbance enter as the feedback's corrections, u(k-1) in
    the preparation): about an equilibrium the plan enters only at second order, so this
    is the controller's linearisation, the box inactive."""
    hz = ctrl.horizon
    lm, n, n_in, nU = ctrl.lm, hz.n, hz.n_in, hz.nU
    saved = (hz.X.copy(), hz.Um.copy(), hz.u_prev.copy(), hz.dhat.copy(), hz.Wq.copy(), hz.Wp.copy())
    x0 = np.concatenate([lm.q0, np.zeros(n)])
    ref = np.tile(lm.y0, (hz.N, 1))
    hz.Wq[:] = 0.0  # the law before the plan's final rest enters the horizon: no rest terms
    hz.Wp[:] = hz._wp

    def u_of(dx, du, dd):
        hz.X[:] = x0
        hz.Um[:] = lm.u0
        hz.u_prev[:] = lm.u0 + du
        hz.dhat[:] = 0.0
        hz.prepare(0, ref)
        hz.feedback(dx, dd)
        return hz.Um[0] + hz.z[:n_in]

    zx, zu = np.zeros(2 * n), np.zeros(n_in)
    K_x = np.zeros((n_in, 2 * n))
    K_u = np.zeros((n_in, n_in))
    K_d = np.zeros((n_in, n_in))
    try:
        for i in range(2 * n):
            e = np.zeros(2 * n)
            e[i] = eps
            K_x[:, i] = (u_of(e, zu, zu) - u_of(-e, zu, zu)) / (2 * eps)
        for i in range(n_in):
            e = np.zeros(n_in)
            e[i] = eps
            K_u[:, i] = (u_of(zx, e, zu) - u_of(zx, -e, zu)) / (2 * eps)
            K_d[:, i] = (u_of(zx, zu, e) - u_of(zx, zu, -e)) / (2 * eps)
    finally:
        hz.X[:], hz.Um[:], hz.u_prev[:], hz.dhat[:], hz.Wq[:], hz.Wp[:] = saved
        hz.z[:nU] = 0.0
    return K_x, K_u, K_d


def closed_loop(ctrl, sensors, actuator_tau: float, plant_lm=None):
    """The linear closed loop at q0 (an :class:`mbctl.analysis.ClosedLoop`): the plant
    (``plant_lm``, default the model at q0) with the actuator lag, the encoders, the
    speed estimate (the sensors' filtered derivative, or the controller's Kalman filter
    linearised: Ad, Bd of the model at q0, with the disturbance state) and
    :func:`linear_law`."""
    lm = ctrl.lm
    plm = lm if plant_lm is None else plant_lm
    n, m, ts = lm.n, lm.n_in, lm.ts
    K_x, K_u, K_d = linear_law(ctrl)
    kalman = ctrl.estimator
    filt = sensors.filter
    lag = actuator_tau > 0
    Phi, Gam = plant_with_lag(plm, actuator_tau, ts)
    nf = 0 if (kalman is not None or filt.passthrough) else filt.z.shape[0]
    idx, ns = state_layout([("x_d", 2 * n), ("tau", m if lag else 0), ("q_prev", n if kalman is None else 0),
                            ("filter", nf * n), ("x_hat", 2 * n if kalman is not None else 0),
                            ("d_hat", m if kalman is not None else 0), ("u_prev", m)])
    b, a = filt.b, filt.a

    def step(s, w):
        xd_plant = s[idx["x_d"]]
        qm = xd_plant[:n] + w
        nxt = np.zeros(ns)
        d_hat = np.zeros(m)
        if kalman is None:
            xh = np.concatenate([qm, filtered_difference(qm, s, nxt, idx, b, a, nf, 1.0 / ts)])
        else:
            pred = lm.Ad @ s[idx["x_hat"]] + lm.Bd @ (s[idx["u_prev"]] + s[idx["d_hat"]])
            innov = qm - pred[:n]
            xh = pred + kalman.Lx @ innov
            d_hat = s[idx["d_hat"]] + kalman.Ld @ innov
            nxt[idx["x_hat"]] = xh
            nxt[idx["d_hat"]] = d_hat
        u = K_x @ xh + K_u @ s[idx["u_prev"]] + K_d @ d_hat
        advance_plant(s, nxt, idx, Phi, Gam, u)
        nxt[idx["u_prev"]] = u
        return nxt, u

    return tabulate_loop(step, ns, n, m, idx["tau"] if lag else None, ts)


def plan_speed(hz) -> tuple[float, int]:
    """(speed, joint index): the largest passive-joint speed in the first plan of the
    horizon problem ``hz`` at rest at q0 for a 1 mm offset of every output's reference
    [rad/s per mm]; the plan is left at rest."""
    lm, n = hz.lm, hz.n
    if hz.pas.size == 0:
        return 0.0, -1
    hz.X[:] = np.concatenate([lm.q0, np.zeros(n)])
    hz.Um[:] = lm.u0
    hz.u_prev[:] = lm.u0
    hz.dhat[:] = 0.0
    hz.Wq[:] = 0.0
    hz.Wp[:] = hz._wp
    hz.iterate(0, np.tile(lm.y0 + 1e-3, (hz.N, 1)))
    speeds = np.abs(hz.X[:, n + hz.pas]).max(axis=0)
    hz.X[:] = np.concatenate([lm.q0, np.zeros(n)])
    hz.Um[:] = lm.u0
    hz.z[:] = 0.0
    hz.qp = None
    i = int(np.argmax(speeds))
    return float(speeds[i]), int(hz.pas[i])
