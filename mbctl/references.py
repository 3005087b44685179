"""Stage 6: the reference over the prediction horizon, r_J (paper eq. 9-15).

Every model writes r_J = N z(k): a constant lift matrix N (n_out Np x n_z) times a small
state z(k) that the model provides at step k. The controller folds N into its gains once,
so the per-step cost of any reference model is one matrix-vector product.

- ``std`` (eq. 9):  z = r(k), N = N_std = [I; I; ...; I]: the reference is held.
- ``erd`` (eq. 10-15): z = x_r(k) = [p; s; a], N = N_erd = [C_r A_r; ...; C_r A_r^Np],
  with A_r fitted by Dynamic Mode Decomposition on N_s samples of the planned trajectory.
- ``preview``: z = [r(k+1); ...; r(k+Np)], N = I. The true future: an oracle, the bound
  any reference model can reach.

r_J is stacked by time: rows i*n_out .. (i+1)*n_out - 1 hold r(k+i+1).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from mbctl import schema
from mbctl._util import Registry
from mbctl.errors import ConfigError, RegistryError
from mbctl.trajectories import Trajectory

# Built in below; plugins through the entry-point group "mbctl.references" (a
# ReferenceModel subclass, or a module that registers one on import).
REFERENCE_MODELS = Registry("reference model", "mbctl.references", attribute="name")
register_reference = REFERENCE_MODELS.register


@dataclass(frozen=True)
@schema.bounded("erd", ns=schema.Range(lo=2, also=(0,)), window_start=schema.at_least(0.0, unit="s"),
                rcond=schema.at_least(0.0))
class ErdConfig:
    """The DMD fit of the embedded reference model (eq. 11-12).

    ns: number of samples N_s of the planned trajectory used for the fit [-];
        0 means the whole plan, sampled at Ts.
    window_start: time of the first fitted sample [s].
    rcond: relative cut-off of small singular values in the pseudo-inverse X^+ [-].
    """

    ns: int = 0
    window_start: float = 0.0
    rcond: float = 1e-12



def dmd(X: np.ndarray, X1: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """Best-fit linear operator A with X1 = A X in least squares: A = X1 X^+ (eq. 11)."""
    return X1 @ np.linalg.pinv(X, rcond=rcond)


def reference_states(trajectory: Trajectory, t: np.ndarray) -> np.ndarray:
    """x_r = [p; s; a] (eq. 10) at times t, as rows of length 3 n_out."""
    p, s, a = trajectory.sample(t)
    return np.hstack([p, s, a])


class ReferenceModel(ABC):
    """r_J = N z(k): the reference over the horizon, as a lift of a small state z(k)."""

    name: str = ""

    def __init__(self, trajectory: Trajectory, ts: float, Np: int, n_steps: int):
        self.trajectory = trajectory
        self.ts = ts
        self.Np = Np
        self.n_out = trajectory.n_out
        self.n_steps = n_steps
        # r(k) for k = 0 .. n_steps + Np: the plan sampled at Ts (rest after its end).
        self.r = trajectory.sample(np.arange(n_steps + Np + 1) * ts)[0]
        self.N = self._lift()
        self.Z = np.ascontiguousarray(self._states())

    @abstractmethod
    def _lift(self) -> np.ndarray:
        """N (n_out Np x n_z)."""

    @abstractmethod
    def _states(self) -> np.ndarray:
        """z(k) for every step k = 0 .. n_steps, as rows."""

    @property
    def n_z(self) -> int:
        return self.N.shape[1]

    def state(self, k: int) -> np.ndarray:
        """z(k), a read-only view (no allocation)."""
        return self.Z[k]

    def horizon(self, k: int) -> np.ndarray:
        """r_J(k) = N z(k): the reference this model assumes over the horizon."""
        return self.N @ self.Z[k]

    def dynamics(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(A_z, C_z) of an autonomous reference model z(k+1) = A_z z(k), r(k) = C_z z(k),
        which ``mpc.feedforward = "regulator"`` solves the regulator equations with; None
        for a model whose plan needs no input increment (the held reference) or that has no
        such model (the preview's window)."""
        return None


@register_reference("std")
class HeldReference(ReferenceModel):
    """eq. 9: r_J = N_std r(k)."""

    def _lift(self):
        return np.kron(np.ones((self.Np, 1)), np.eye(self.n_out))

    def _states(self):
        return self.r[: self.n_steps + 1]


@register_reference("preview")
class PreviewReference(ReferenceModel):
    """The true future samples r(k+1 .. k+Np): an oracle, not in the paper."""

    def _lift(self):
        return np.eye(self.n_out * self.Np)

    def _states(self):
        from numpy.lib.stride_tricks import sliding_window_view

        win = sliding_window_view(self.r[1:], self.Np, axis=0)  # (steps, n_out, Np)
        return win[: self.n_steps + 1].transpose(0, 2, 1).reshape(self.n_steps + 1, -1)


@register_reference("erd")
class EmbeddedReference(ReferenceModel):
    """eq. 10-15: x_r(k+1) = A_r x_r(k), r(k) = C_r x_r(k), A_r by DMD."""

    def __init__(self, trajectory, ts, Np, n_steps, config: ErdConfig | None = None):
        self.config = config or ErdConfig()
        self.A_r, self.C_r = self.fit(trajectory, ts, self.config)
        super().__init__(trajectory, ts, Np, n_steps)

    @staticmethod
    def fit(trajectory: Trajectory, ts: float, config: ErdConfig):
        """A_r = X1 X^+ over N_s samples (eq. 11-12), and C_r = [I 0 0] (eq. 13)."""
        ns = config.ns or int(round(trajectory.duration / ts)) + 1
        t = config.window_start + np.arange(ns) * ts
        Xall = reference_states(trajectory, t).T  # (n_r, N_s)
        A_r = dmd(Xall[:, :-1], Xall[:, 1:], config.rcond)
        n_out = trajectory.n_out
        C_r = np.hstack([np.eye(n_out), np.zeros((n_out, 2 * n_out))])
        return A_r, C_r

    def dynamics(self):
        return self.A_r, self.C_r

    def _lift(self):
        rows, Ak = [], np.eye(self.A_r.shape[0])
        for _ in range(self.Np):  # eq. 15
            Ak = self.A_r @ Ak
            rows.append(self.C_r @ Ak)
        return np.vstack(rows)

    def _states(self):
        return reference_states(self.trajectory, np.arange(self.n_steps + 1) * self.ts)


def make_reference(name: str, trajectory: Trajectory, ts: float, Np: int, n_steps: int, **options):
    if name not in REFERENCE_MODELS:
        raise RegistryError(REFERENCE_MODELS.unknown(
            name, f"reference model {name!r} is unknown; expected one of {', '.join(REFERENCE_MODELS.names())}"))
    return REFERENCE_MODELS[name](trajectory, ts, Np, n_steps, **options)
