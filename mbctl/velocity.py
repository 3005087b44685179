"""Stage 3: the velocity form (eq. 4-5), its prediction rows, and the horizon sums.

    x(k) = [dx_d(k); y(k)],  x(k+1) = A x(k) + B du(k),  y(k) = C x(k)         (eq. 4-5)

The prediction rows z(k+i) = F_i x(k) + Phi_i dU of any output map of the velocity-form
state (:func:`predict_rows`) are what the cost terms (:mod:`mbctl.costs`) are built of;
the horizon sum of the tip's step response (:func:`horizon_sum`, :func:`final_sign_step`)
is what the design rules read the horizon from.
"""

from __future__ import annotations

import numpy as np

from mbctl.linear import LinearModel


class VelocityForm:
    """eq. 4-5: the augmented model with the embedded integrator, n_aug = 2n + n_out."""

    def __init__(self, lm: LinearModel):
        Ad, Bd, Cd = lm.Ad, lm.Bd, lm.Cd
        nx, n_out = Ad.shape[0], Cd.shape[0]
        self.ts = lm.ts
        self.passive = lm.robot.passive  # indices of the passive joints in q
        self.q0 = lm.q0  # the linearisation pose [rad]
        self.A = np.block([[Ad, np.zeros((nx, n_out))], [Cd @ Ad, np.eye(n_out)]])
        self.B = np.vstack([Bd, Cd @ Bd])
        self.C = np.hstack([np.zeros((n_out, nx)), np.eye(n_out)])

    @property
    def n_aug(self) -> int:
        return self.A.shape[0]


def predict_rows(A: np.ndarray, B: np.ndarray, C: np.ndarray, Np: int, Nc: int):
    """(F, Phi) with z(k+i) = C x(k+i) = F_i x(k) + Phi_i dU for i = 1 .. Np, stacked by
    time: rows (i-1) p .. i p - 1 hold step i (p = rows of C); Nc moves, then held."""
    p, n_in = C.shape[0], B.shape[1]
    F = np.zeros((p * Np, A.shape[0]))
    CAB = np.zeros((Np, p, n_in))  # C A^i B, i = 0 .. Np-1
    Ak = np.eye(A.shape[0])
    for i in range(Np):
        CAB[i] = C @ Ak @ B
        Ak = A @ Ak
        F[i * p : (i + 1) * p] = C @ Ak
    Phi = np.zeros((p * Np, n_in * Nc))
    for i in range(Np):
        for j in range(min(i + 1, Nc)):
            Phi[i * p : (i + 1) * p, j * n_in : (j + 1) * n_in] = CAB[i - j]
    return F, Phi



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
