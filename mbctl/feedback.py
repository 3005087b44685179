"""The linear-feedback contract: how a controller that is linear when unconstrained
exposes its gains to the closed-loop analysis (:mod:`mbctl.analysis`), the pre-flight
(:mod:`mbctl.preflight`) and ``mbctl tune``.

A controller implements :class:`LinearController`: one method, ``linear_feedback()``, that
returns a :class:`LinearFeedback`. With its input box inactive the controller's command is

    u(k) = u(k-1) - K_x x(k) - K_o (q(k)[joints] - q_ref) + (feedforward of the reference)

on the velocity-form state x(k) = [x_d(k) - x_d(k-1); y(k)] (:mod:`mbctl.velocity`), with
x_d = [q - q0; v] from the sensors' angles and speed estimate, or from the controller's own
state estimator (``estimator``: an object with the steady-state Kalman filter's ``Ad``,
``Bd``, ``Cq`` and ``L``, :class:`mbctl.estimators.KalmanEstimator`). The feedforward and
q_ref are inputs outside the loop's dynamics; only the gains enter the poles.

A controller whose gains change along the plan (a relinearised model, a cost term that
switches on at the final rest) lists every distinct law in ``frozen``; the analysis then
reports the worst frozen-time loop. Nothing else is read from the controller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Gains:
    """One linear law about one operating point.

    lm: the linear model it was designed on (:class:`mbctl.linear.LinearModel`; its q0, Ts
    and robot). K_x: (n_in, n_aug), the first move's gain on x(k). K_o: (n_in, len(joints)),
    the gain on the joint angles q[joints] (empty without an angle term). joints: indices
    into q."""

    lm: object
    K_x: np.ndarray
    K_o: np.ndarray | None = None
    joints: tuple = ()

    def __post_init__(self):
        n_in = self.lm.n_in
        object.__setattr__(self, "K_x", np.asarray(self.K_x, float)[:n_in])
        K_o = np.zeros((n_in, 0)) if self.K_o is None else np.asarray(self.K_o, float)[:n_in]
        object.__setattr__(self, "K_o", K_o)
        object.__setattr__(self, "joints", tuple(int(j) for j in self.joints))
        if K_o.shape[1] != len(self.joints):
            raise ValueError(f"K_o has {K_o.shape[1]} columns for {len(self.joints)} joints")


@dataclass(frozen=True)
class LinearFeedback:
    """A controller's linear law (see the module docstring).

    gains: the law at the controller's own model. frozen: every distinct law of a
    scheduled controller along the plan (empty: one law for the whole run). estimator: the
    controller-side state estimator, or None (the sensors' angles and speed estimate).
    u_max: the effort limit of each input [N m] (the quantisation figures are read against
    it). Np: the prediction horizon [samples], None for an infinite-horizon law (LQR).
    loop: for a law that is not of the velocity form above (a state feedback with its own
    estimator, as the nonlinear MPC's, linearised at q0): a callable
    loop(sensors, actuator_tau, plant_lm) -> :class:`mbctl.analysis.ClosedLoop` that builds
    the linear closed loop itself; ``gains`` then only name the model (lm) and K_x is unused.
    notes: lines the analysis adds to its notes (e.g. how the law was linearised)."""

    gains: Gains
    u_max: np.ndarray
    estimator: object | None = None
    Np: int | None = None
    frozen: tuple = ()
    loop: object | None = None
    notes: tuple = ()

    @property
    def lm(self):
        return self.gains.lm


@runtime_checkable
class LinearController(Protocol):
    """A controller that is linear when its constraints are inactive."""

    def linear_feedback(self) -> LinearFeedback: ...
