"""Infinite-horizon discrete LQR on mbctl's velocity-form model, with the held reference.

    x(k) = [dx_d(k); y(k)],  x(k+1) = A x(k) + B du(k),  y = C x       (mbctl eq. 4-5)
    min sum_k (y(k) - r)' Q (y(k) - r) + du(k)' R du(k)

For a held r, x_r = [0; r] is an equilibrium of the velocity form at du = 0, so the
optimal law is du(k) = -K (x(k) - x_r), K from the discrete algebraic Riccati equation
(scipy.linalg.solve_discrete_are), and u(k) = u(k-1) + du(k), clipped to |u| <= u_max.
The integrator embedded in the velocity form gives offset-free tracking.

With the clip inactive the law is linear, so the controller implements mbctl's
linear-feedback contract (``linear_feedback()``, :mod:`mbctl.feedback`): ``mbctl analyze
--ctrl lqr`` then computes its closed-loop poles with the study's sensors and actuator lag.

Registered as the mbctl controller "lqr", with its own study section [lqr].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl.controllers import ControllerContext, register
from mbctl import schema
from mbctl.feedback import Gains, LinearFeedback
from mbctl.mpc import StepLog
from mbctl.velocity import VelocityForm

__all__ = ["LQRConfig", "LQRController", "build"]


@dataclass(frozen=True)
@schema.bounded("lqr", Q=schema.above(0.0), R=schema.above(0.0), u_max=schema.above(0.0, unit="N m"))
class LQRConfig:
    """The [lqr] section of a study.

    Q: weight on the tracking error [1/m^2]; R: weight on the input increment
    [1/(N m)^2] (R > 0); u_max: torque bound [N m], default [mpc] u_max or the URDF limit.
    """

    Q: float = 1.0
    R: float = 1.0
    u_max: float | None = None



class LQRController:
    """The plugin's controller: reset, step and log, as mbctl.controllers.Controller asks."""

    name = "lqr"

    def __init__(self, lm, r: np.ndarray, config: LQRConfig, u_max=None):
        from scipy.linalg import solve_discrete_are

        self.lm, self.config = lm, config
        self.vf = VelocityForm(lm)
        A, B, C = self.vf.A, self.vf.B, self.vf.C
        n_out, n_in = C.shape[0], B.shape[1]
        Qx = config.Q * (C.T @ C)
        R = config.R * np.eye(n_in)
        P = solve_discrete_are(A, B, Qx, R)
        self.P = P  # the Riccati solution: the cost to go is x' P x
        self.K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)  # du = -K (x - x_r)
        if u_max is None:
            u_max = lm.robot.effort_limit
        self.u_max = np.broadcast_to(np.asarray(u_max, float), (n_in,)).copy()
        self.r = r  # r(k), one row per step [m]
        self.n, self.n_out, self.n_in = lm.n, n_out, n_in
        self._robot, self._data = lm.robot, lm.robot.new_data()
        self.x = np.zeros(self.vf.n_aug)
        self._xd = np.zeros(2 * lm.n)
        self._xd_prev = np.zeros(2 * lm.n)
        self._e = np.zeros(self.vf.n_aug)
        self.u = np.zeros(n_in)
        self.u_prev = np.zeros(n_in)
        self.log = StepLog.empty(0)

    def linear_feedback(self) -> LinearFeedback:
        """The unclipped law u(k) = u(k-1) - K x(k) + K x_r(k): one gain for the whole run,
        the sensors' speed estimate, an infinite horizon (mbctl.feedback)."""
        return LinearFeedback(Gains(self.lm, self.K), u_max=self.u_max, estimator=None, Np=None)

    def reset(self, q_meas, v_est, u_prev=None, n_steps: int = 0, horizon_every: int = 0) -> None:
        n = self.n
        np.subtract(q_meas, self.lm.q0, out=self._xd_prev[:n])
        self._xd_prev[n:] = v_est
        self.u_prev[:] = self.lm.u0 if u_prev is None else u_prev
        self.log = StepLog.empty(n_steps)  # no horizon: horizon_every is ignored

    def step(self, k: int, q_meas, v_est):
        n, x, xd = self.n, self.x, self._xd
        np.subtract(q_meas, self.lm.q0, out=xd[:n])
        xd[n:] = v_est
        np.subtract(xd, self._xd_prev, out=x[: 2 * n])
        self._xd_prev[:] = xd
        self._robot.outputs(q_meas, self._data, x[2 * n :])
        e = self._e
        e[:] = x
        e[2 * n :] -= self.r[min(k, len(self.r) - 1)]  # x - x_r, x_r = [0; r(k)]
        np.dot(self.K, e, out=self.u)
        np.subtract(self.u_prev, self.u, out=self.u)
        np.clip(self.u, -self.u_max, self.u_max, out=self.u)
        self.u_prev[:] = self.u
        return self.u


@register("lqr", "infinite-horizon discrete LQR on the velocity-form model, held reference (plugin)",
          section="lqr", config=LQRConfig)
def build(ctx: ControllerContext) -> LQRController:
    cfg = ctx.section("lqr")
    r = ctx.trajectory.sample(np.arange(ctx.n_steps + 1) * ctx.lm.ts)[0]
    u_max = cfg.u_max if cfg.u_max is not None else ctx.mpc.u_max
    return LQRController(ctx.lm, r, cfg, u_max)
