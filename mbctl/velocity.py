"""Stage 3: the velocity form (eq. 4-5), its prediction rows, and the horizon sums.

    x(k) = [dx_d(k); y(k)],  x(k+1) = A x(k) + B du(k),  y(k) = C x(k)         (eq. 4-5)

The prediction rows z(k+i) = F_i x(k) + Phi_i dU of any output map of the velocity-form
state (:func:`predict_rows`) are what the cost terms (:mod:`mbctl.costs`) are built of;
the horizon sum of the tip's step response (:func:`horizon_sum`, :func:`final_sign_step`)
is what the design rules read the horizon from.
"""

from __future__ import annotations

import numpy as np

from mbctl.kernels_layout import MPCLayout
from mbctl.linear import LinearModel


class VelocityForm:
    """eq. 4-5: the augmented model with the embedded integrator, n_aug = 2n + n_out."""

    def __init__(self, lm: LinearModel):
        Ad, Bd, Cd = lm.Ad, lm.Bd, lm.Cd
        nx, n_out = Ad.shape[0], Cd.shape[0]
        self.ts = lm.ts
        self.passive = lm.robot.passive  # indices of the passive joints in q
        self.q0 = lm.q0  # the linearisation pose [rad]
        self.Cd = Cd  # the output rows of the model's state, y - y0 = Cd x_d
        self.A = np.block([[Ad, np.zeros((nx, n_out))], [Cd @ Ad, np.eye(n_out)]])
        self.B = np.vstack([Bd, Cd @ Bd])
        self.C = np.hstack([np.zeros((n_out, nx)), np.eye(n_out)])
        # the prediction rows of its output maps, shared by every controller on this model
        # (:func:`free_rows`): a design search builds hundreds on one arm
        self.rows_cache = lm.__dict__.setdefault("_free_rows", {})

    @property
    def n_aug(self) -> int:
        return self.A.shape[0]


class VelocityState:
    """The velocity-form state x(k) = [x_d(k) - x_d(k-1); y(k)] of a controller, built from
    the measurements at each step (eq. 4-5), in the controller's buffer.

    x_d = [q - q0; v]: the encoder angles and the sensors' speed estimate, or the state
    ``estimator``'s estimate (an object with reset(q_meas) and update(q_meas, u_prev) ->
    x_d, e.g. :class:`mbctl.estimators.KalmanEstimator`). y(k): the forward kinematics of
    those angles (``output = "kinematic"``) or y0 + Cd x_d (``"linear"``).

    The buffer ``B`` (:class:`mbctl.kernels_layout.MPCLayout`) holds x_d, x_d(k-1), x and
    the controller's dU, u, u(k-1) and box, so that a compiled step takes one argument
    (:mod:`mbctl.compiled`); the attributes are views of it."""

    def __init__(self, lm: LinearModel, nU: int, estimator=None, output: str = "kinematic"):
        n, n_in, n_out = lm.n, lm.n_in, lm.n_out
        self.n, self.estimator, self.linear_output = n, estimator, output == "linear"
        L = self.layout = MPCLayout(n, n_in, nU, 2 * n + n_out)
        B = self.B = L.buffer()
        self.xd = B[L.xd : L.xd + 2 * n]
        self.xd_prev = B[L.xd_prev : L.xd_prev + 2 * n]
        self.x = B[L.x : L.x + L.n_aug]
        self.q0 = B[L.q0 : L.q0 + n]
        self.q0[:] = lm.q0
        self._q_hat = np.zeros(n)
        self._Cq = lm.Cd[:, :n].copy()
        self._y0 = lm.y0
        self._robot, self._data = lm.robot, lm.robot.new_data()
        self._write_y = None  # Robot.output_writer into y, bound at the first measurement
        self.y = self.x[2 * n : 2 * n + n_out]  # y(k) is written straight into x
        # fixed views for the step (a slice costs per call otherwise)
        self._xd_q, self._xd_v, self._x_d = self.xd[:n], self.xd[n:], self.x[: 2 * n]

    def reset(self, q_meas: np.ndarray, v_est: np.ndarray) -> None:
        """x_d(-1) from a measured state at rest."""
        np.subtract(q_meas, self.q0, out=self.xd_prev[: self.n])
        self.xd_prev[self.n :] = v_est
        if self.estimator is not None:
            self.estimator.reset(q_meas)

    def update(self, q_meas: np.ndarray, v_est: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Write x(k) (and x_d(k) as the next step's x_d(k-1)); returns the joint angles
        y(k) was measured from: the encoders' or the estimate's."""
        xd = self.xd
        if self.estimator is None:  # the sensors' angles and filtered derivative
            np.subtract(q_meas, self.q0, out=self._xd_q)
            self._xd_v[:] = v_est
            q_out = q_meas
        else:  # a model-based estimate from the angles and the last command
            xd[:] = self.estimator.update(q_meas, u_prev)
            q_out = np.add(self._xd_q, self.q0, out=self._q_hat)
        np.subtract(xd, self.xd_prev, out=self._x_d)
        self.xd_prev[:] = xd
        self.measure_output(q_out)
        return q_out

    def output_writer(self):
        """``measure(q_meas)``: :meth:`measure_output` with its calls bound once (the
        compiled loop's per-step call), the same numbers; it returns nothing."""
        if self.linear_output:
            return self.measure_output
        if self._write_y is None:
            self._write_y = self._robot.output_writer(self._data, self.y)
        return self._write_y

    def measure_output(self, q_meas: np.ndarray) -> np.ndarray:
        """y(k) [m] from the joint angles, written into the state x(k)."""
        y = self.y
        if self.linear_output:
            np.dot(self._Cq, self._xd_q, out=y)
            y += self._y0
        else:
            (self._write_y or self.output_writer())(q_meas)
        return y


def predict_rows(A: np.ndarray, B: np.ndarray, C: np.ndarray, Np: int, Nc: int, move_steps: int = 1,
                 cache: dict | None = None):
    """(F, Phi) with z(k+i) = C x(k+i) = F_i x(k) + Phi_i dU for i = 1 .. Np, stacked by
    time: rows (i-1) p .. i p - 1 hold step i (p = rows of C).

    dU holds Nc moves (input increments); move j is applied at step k + j * move_steps and
    the input is then held (move blocking: each move's input lasts ``move_steps`` samples,
    the last one to the horizon's end). move_steps = 1: Nc consecutive moves, then held."""
    p, n_in = C.shape[0], B.shape[1]
    F, CAB = free_rows(A, B, C, Np, cache)
    Phi = np.zeros((p * Np, n_in * Nc))
    cab = CAB.reshape(Np * p, n_in)
    for j in range(Nc):  # move j acts from step j * move_steps + 1 on: block column j
        s = j * move_steps
        if s >= Np:  # a move past the horizon sees nothing
            break
        Phi[s * p :, j * n_in : (j + 1) * n_in] = cab[: (Np - s) * p]
    return F, Phi


def free_rows(A: np.ndarray, B: np.ndarray, C: np.ndarray, Np: int, cache: dict | None = None):
    """(F, CAB) of :func:`predict_rows`: F_i = C A^i (i = 1 .. Np, stacked by time) and
    CAB[i] = C A^i B (i = 0 .. Np-1). ``cache`` (a dict, e.g. a velocity form's
    ``rows_cache``): the rows of an output map C are kept there and a shorter horizon's
    are a prefix of a longer one's (the same products in the same order, so the same
    numbers); a longer horizon continues from where the kept rows end."""
    p, n_in = C.shape[0], B.shape[1]
    key = (C.shape, C.tobytes())
    kept = cache.get(key) if cache is not None else None
    if kept is not None and kept[0] >= Np:
        n, F, CAB, _G = kept
        return F[: p * Np], CAB[:Np]
    start = kept[0] if kept is not None else 0
    F = np.zeros((p * Np, A.shape[0]))
    CAB = np.zeros((Np, p, n_in))  # C A^i B, i = 0 .. Np-1
    if kept is not None:
        F[: p * start], CAB[:start] = kept[1], kept[2]
    G = kept[3] if kept is not None else np.array(C, float)  # C A^i, propagated row-wise: O(Np p n^2)
    for i in range(start, Np):
        CAB[i] = G @ B
        G = G @ A
        F[i * p : (i + 1) * p] = G
    if cache is not None:
        F.flags.writeable = CAB.flags.writeable = False  # shared: nobody may write into them
        cache[key] = (Np, F, CAB, G)
    return F, CAB


def horizon_sum(vf, n_max: int, block: int = 32) -> np.ndarray:
    """H(N) = sum_{i=1..N} s(i) for N = 1 .. n_max: the horizon sum of the output's
    response to a unit input step, (n_max, n_out, n_in). With Nc = 1 the MPC gain is
    proportional to it, so a horizon that ends before H takes its final sign gives a
    wrong-signed gain.

    In the velocity form s(i) = C A^(i-1) B (one increment held). The responses come
    ``block`` steps at a time: X_0 = [B, A B, .., A^(block-1) B], X_(j+1) = A^block X_j,
    and the sums are one cumulative sum, so 2000 steps are about 200 numpy calls instead
    of 6000 (the pre-flight of every study runs this)."""
    A, B, C = vf.A, vf.B, vf.C
    n, m = B.shape
    p = C.shape[0]
    if n_max <= 0:
        return np.zeros((0, p, m))
    block = max(1, min(block, n_max))
    X = np.empty((block, n, m))  # X[i] = A^i B
    X[0] = B
    for i in range(1, block):
        np.matmul(A, X[i - 1], out=X[i])
    A_block = np.linalg.matrix_power(A, block)
    X = X.transpose(1, 0, 2).reshape(n, block * m)  # [A^0 B | A^1 B | ..]
    n_blocks = -(-n_max // block)
    S = np.empty((n_blocks, p, block * m))
    for j in range(n_blocks):
        np.matmul(C, X, out=S[j])
        if j + 1 < n_blocks:
            X = A_block @ X
    # S[j][:, i*m:(i+1)*m] = s(j*block + i + 1): to (steps, p, m), then the running sum
    steps = S.reshape(n_blocks, p, block, m).transpose(0, 2, 1, 3).reshape(n_blocks * block, p, m)[:n_max]
    return np.cumsum(steps, axis=0)


def final_sign_step(H: np.ndarray) -> int:
    """The first horizon length N (1-based) from which sign det H(N) stays at its final sign."""
    d = np.linalg.det(H) if len(H) else np.zeros(0)  # one stacked call, the same values as one by one
    final = np.sign(d[-1])
    wrong = np.flatnonzero(np.sign(d) != final)
    return int(wrong[-1] + 2) if wrong.size else 1
