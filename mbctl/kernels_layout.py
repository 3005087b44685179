"""Where each vector lives in the buffers of the compiled kernels (:mod:`mbctl.kernels`).

Kept apart from the kernels so that the numpy path lays out its arrays the same way
without importing numba."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HEAD = 8  # [n, n_in, lag, e_half, e_full, h, 0, 1]
ONE = HEAD - 1  # the constant 1 (the numpy path's linear stage maps read it: mbctl.plant)


@dataclass(frozen=True)
class PlantLayout:
    """Offsets into the plant buffer B = [header | W (4 x 3n) | f (n) | b (3 x n) | st (2n) |
    tau (n_in) | u (n_in) | KD (n x 2n) | lo (2n) | hi (2n) | w (4) | limit | c | act]."""

    n: int
    n_in: int

    @property
    def W(self) -> int:
        return HEAD

    @property
    def f(self) -> int:
        return HEAD + 12 * self.n

    @property
    def b(self) -> int:
        return self.f + self.n

    @property
    def st(self) -> int:
        return self.b + 3 * self.n

    @property
    def tau(self) -> int:
        return self.st + 2 * self.n

    @property
    def u(self) -> int:
        return self.tau + self.n_in

    @property
    def KD(self) -> int:
        return self.u + self.n_in

    @property
    def size(self) -> int:
        n, n_in = self.n, self.n_in
        return self.KD + 2 * n * n + 4 * n + 4 + 3 * n_in

    def fill_constants(self, B, lag, e_half, e_full, h, KD, lo, hi, w, limit, c_act, act) -> None:
        B[:HEAD] = (self.n, self.n_in, float(lag), e_half, e_full, h, 0.0, 1.0)
        B[self.KD :] = np.concatenate([np.ravel(KD), lo, hi, w, limit, c_act, np.asarray(act, float)])


def plant_layout(n: int, n_in: int) -> PlantLayout:
    return PlantLayout(int(n), int(n_in))


MPC_HEAD = 4  # [n, n_in, nU, n_aug]


@dataclass(frozen=True)
class MPCLayout:
    """Offsets into the controller buffer B = [header | q0 (n) | xd (2n) | xd_prev (2n) |
    x (n_aug) | dU (nU) | u (n_in) | u_prev (n_in) | u_min (n_in) | u_max (n_in)]."""

    n: int
    n_in: int
    nU: int
    n_aug: int

    @property
    def q0(self) -> int:
        return MPC_HEAD

    @property
    def xd(self) -> int:
        return self.q0 + self.n

    @property
    def xd_prev(self) -> int:
        return self.xd + 2 * self.n

    @property
    def x(self) -> int:
        return self.xd_prev + 2 * self.n

    @property
    def dU(self) -> int:
        return self.x + self.n_aug

    @property
    def u(self) -> int:
        return self.dU + self.nU

    @property
    def u_prev(self) -> int:
        return self.u + self.n_in

    @property
    def u_min(self) -> int:
        return self.u_prev + self.n_in

    @property
    def u_max(self) -> int:
        return self.u_min + self.n_in

    @property
    def size(self) -> int:
        return self.u_max + self.n_in

    def buffer(self) -> np.ndarray:
        B = np.zeros(self.size)
        B[:MPC_HEAD] = (self.n, self.n_in, self.nU, self.n_aug)
        return B
