"""The nonlinear MPC's state estimate (:mod:`mbctl.nmpc`): x_hat = [q; v] and an input
disturbance d (the offset-free action), from the encoder angles, split as the real-time
iteration is: the prediction before the measurement, the correction after it."""

from __future__ import annotations

import numpy as np

from mbctl.nmpc_config import model_terms, squarings

ESTIMATOR_ORDER = 4  # terms of the exponential-Euler series at Ts (the estimator's step)


class NonlinearKalman:
    """x_hat = [q; v] and the input disturbance d from the encoder angles.

    Predict with the arm: x(k|k-1) = F_Ts(x(k-1|k-1), u(k-1) + d), one exponential-Euler
    step on Pinocchio's ABA derivatives; d(k|k-1) = d(k-1|k-1). Correct with the
    steady-state gain L of the linear model at q0 augmented with d:
    [x; d](k|k) = [x; d](k|k-1) + L (q_meas - q(k|k-1)). Measurement noise: one encoder
    count / sqrt(12) (or estimator.angle_noise); process noise: estimator.accel_noise on
    the accelerations and ``disturbance_noise`` on d.
    """

    def __init__(self, lm, estimator_config, resolution: float, disturbance_noise: float):
        import pinocchio as pin
        from scipy.linalg import solve_discrete_are

        robot = lm.robot
        n, n_in, ts = lm.n, lm.n_in, lm.ts
        self.n, self.n_in, self.ts = n, n_in, ts
        na = 2 * n + n_in
        A = np.zeros((na, na))
        A[: 2 * n, : 2 * n] = lm.Ad
        A[: 2 * n, 2 * n :] = lm.Bd
        A[2 * n :, 2 * n :] = np.eye(n_in)
        C = np.zeros((n, na))
        C[:, :n] = np.eye(n)
        res = np.broadcast_to(np.asarray(resolution, float), (n,))  # one encoder count per joint, or one for all
        sigma_q = np.full(n, estimator_config.angle_noise) if estimator_config.angle_noise \
            else np.maximum(res, 1e-9) / np.sqrt(12.0)
        G = np.vstack([0.5 * ts**2 * np.eye(n), ts * np.eye(n)])
        W = np.zeros((na, na))
        W[: 2 * n, : 2 * n] = estimator_config.accel_noise**2 * (G @ G.T)
        W[2 * n :, 2 * n :] = (disturbance_noise**2 * ts) * np.eye(n_in)
        W += 1e-18 * np.eye(na)
        V = np.diag(sigma_q**2)
        P = solve_discrete_are(A.T, C.T, W, V)
        L = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
        self.L = L
        self.squarings = squarings(float(np.abs(np.linalg.eigvals(lm.Ac)).max()), ts)
        self.Lx = np.ascontiguousarray(L[: 2 * n])
        self.Ld = np.ascontiguousarray(L[2 * n :]) if disturbance_noise > 0 else np.zeros((n_in, n))
        self.model, self.data = robot.model, robot.model.createData()
        self._cabad = pin.computeABADerivatives
        self.act, self.K, self.D, self.c = model_terms(robot)
        self.x = np.zeros(2 * n)
        self.d = np.zeros(n_in)
        self._q, self._v = self.x[:n], self.x[n:]
        self._tau = np.zeros(n)
        self._dv = np.zeros(n)
        self._ud = np.zeros(n_in)
        self._innov = np.zeros(n)
        self.dx = np.zeros(2 * n)  # the last correction of x and of d
        self.dd = np.zeros(n_in)
        nx = 2 * n
        self._work = tuple(np.zeros((nx, nx)) for _ in range(4)) + (np.zeros((nx, n_in)), np.zeros(nx))
        d = self.data
        self._views = (d.ddq, d.ddq_dq, d.ddq_dv, d.Minv)

    def reset(self, q_meas: np.ndarray) -> None:
        self.x[: self.n] = q_meas
        self.x[self.n :] = 0.0
        self.d[:] = 0.0

    def predict(self, u_prev: np.ndarray) -> np.ndarray:
        """x(k|k-1) from x(k-1|k-1) and u(k-1) + d, into ``self.x`` (returned)."""
        from mbctl.kernels_nmpc import nmpc_predict  # lazy: numba, ~0.5 s to import with the cached kernels

        tau = self._tau
        np.dot(self.K, self._q, out=tau)
        np.negative(tau, out=tau)
        tau += self.c
        np.dot(self.D, self._v, out=self._dv)
        tau -= self._dv
        np.add(u_prev, self.d, out=self._ud)
        tau[self.act] += self._ud
        self._cabad(self.model, self.data, self._q, self._v, tau)
        acc, dq, dv, mi = self._views
        A, T, Psi, Ad, Bd, F = self._work
        nmpc_predict(self.x, acc, dq, dv, mi, self.act, self.K, self.D, self.ts, ESTIMATOR_ORDER, self.squarings,
                     A, T, Psi, Ad, Bd, F)
        self.x[:] = F
        return self.x

    def correct(self, q_meas: np.ndarray) -> np.ndarray:
        """x(k|k), d(k|k) from the measurement; ``self.dx``, ``self.dd`` hold the
        corrections (returns x(k|k))."""
        np.subtract(q_meas, self._q, out=self._innov)
        np.dot(self.Lx, self._innov, out=self.dx)
        np.dot(self.Ld, self._innov, out=self.dd)
        self.x += self.dx
        self.d += self.dd
        return self.x

    def update(self, q_meas: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One period: predict with u(k-1) + d, correct with q_meas(k); returns x_hat(k|k)
        (``self.d`` holds the disturbance estimate)."""
        self.predict(u_prev)
        return self.correct(q_meas)
