"""State estimators: what the controller makes of the encoder angles.

- ``differentiator`` (the paper's): the sensors' filtered numerical derivative gives the
  joint speeds; the angles are the encoder angles.
- ``kalman`` (beyond the paper): a steady-state Kalman filter on the discrete linear model
  (eq. 3), driven by the controller's own torque command and corrected by the encoder
  angles. Quantisation is modelled as white measurement noise of variance res^2 / 12,
  and the model error as white process noise on the joint accelerations. It estimates the
  speeds without the lag of a low-pass filter and without its noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl import schema
from mbctl.errors import ConfigError
from mbctl.linear import LinearModel

ESTIMATORS = ("differentiator", "kalman")


@dataclass(frozen=True)
@schema.bounded("estimator", kind=ESTIMATORS, accel_noise=schema.above(0.0), angle_noise=schema.at_least(0.0))
class EstimatorConfig:
    """The controller's state estimate.

    kind: "differentiator" (filtered numerical derivative, the paper's) or "kalman".
    accel_noise: Kalman process noise, standard deviation of unmodelled joint
        acceleration [rad/s^2].
    angle_noise: Kalman measurement noise [rad]; 0 means one encoder count / sqrt(12).
    """

    kind: str = "differentiator"
    accel_noise: float = 20.0
    angle_noise: float = 0.0



class KalmanEstimator:
    """x_hat(k|k) of x_d = [q - q0; q'] from the encoder angles and the commanded torque.

    Predict: x(k|k-1) = Ad x(k-1|k-1) + Bd (u(k-1) - u0); correct with the steady-state
    gain L: x(k|k) = x(k|k-1) + L (q_meas - q0 - Cq x(k|k-1)). L comes from the discrete
    algebraic Riccati equation (scipy), so each step is two small products.
    """

    def __init__(self, lm: LinearModel, config: EstimatorConfig, resolution: float):
        from scipy.linalg import solve_discrete_are

        n = lm.n
        self.lm = lm
        Ad, Bd = lm.Ad, lm.Bd
        Cq = np.hstack([np.eye(n), np.zeros((n, n))])
        # per joint: the angle noise, else the quantisation's (resolution [rad or m], one
        # for every joint or one per joint)
        res = np.broadcast_to(np.asarray(resolution, float), (n,))
        sigma_q = np.full(n, config.angle_noise) if config.angle_noise else np.maximum(res, 1e-9) / np.sqrt(12.0)
        ts = lm.ts
        # acceleration noise enters like an input: G = [ts^2/2 I; ts I]
        G = np.vstack([0.5 * ts**2 * np.eye(n), ts * np.eye(n)])
        W = config.accel_noise**2 * (G @ G.T) + 1e-18 * np.eye(2 * n)
        V = np.diag(sigma_q**2)
        # the gain depends only on the model and the two noises: kept on the model for the
        # next estimator on it (a design search builds hundreds, each a Riccati solve)
        gains = lm.__dict__.setdefault("_kalman_gains", {})
        key = (float(config.accel_noise), sigma_q.tobytes())
        if key not in gains:
            P = solve_discrete_are(Ad.T, Cq.T, W, V)
            gains[key] = P @ Cq.T @ np.linalg.inv(Cq @ P @ Cq.T + V)
        self.L = gains[key].copy()
        self.Ad, self.Bd, self.Cq = Ad, Bd, Cq
        self.x = np.zeros(2 * n)
        self._pred = np.zeros(2 * n)
        self._innov = np.zeros(n)
        self._tmp = np.zeros(2 * n)
        self._du = np.zeros(lm.n_in)

    def reset(self, q_meas: np.ndarray) -> None:
        self.x[: self.lm.n] = q_meas - self.lm.q0
        self.x[self.lm.n :] = 0.0

    def update(self, q_meas: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One step: predict with u(k-1), correct with q_meas(k); returns x_hat(k|k)."""
        n = self.lm.n
        np.dot(self.Ad, self.x, out=self._pred)
        np.subtract(u_prev, self.lm.u0, out=self._du)
        np.dot(self.Bd, self._du, out=self._tmp)
        self._pred += self._tmp
        np.subtract(q_meas, self.lm.q0, out=self._innov)
        self._innov -= self._pred[:n]
        np.dot(self.L, self._innov, out=self.x)
        self.x += self._pred
        return self.x
