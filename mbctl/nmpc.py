"""Nonlinear MPC with the embedded reference: a real-time iteration (RTI) Gauss-Newton SQP
on the multibody model over the horizon (beyond the paper; issue 21).

The prediction model is the arm itself, not its linearisation at q0: the horizon is
split into N shooting intervals of dt = interval_steps Ts, and at every control period
one Gauss-Newton iteration is taken about the previous plan shifted one period ahead
(Diehl's real-time iteration):

1. at each node j: ``pin.computeABADerivatives`` gives the acceleration a_j, its partial
   derivatives and M^-1 (springs, damping and armature as in the plant), and the output
   frames' placements and Jacobians give y_j and dy/dq;
2. each interval is discretised by the exponential-Euler step (:mod:`mbctl.kernels_nmpc`),
   the nodes are condensed onto the control moves with the gaps between them (multiple
   shooting), and the cost gives a dense QP in the moves' increments dU;
3. the QP is solved: its unconstrained minimiser by Cholesky when it meets the input box
   (then it is the QP's solution), otherwise ProxSuite's dense solver with box bounds,
   warm-started from the previous step;
4. the plan takes the full step, the first move is applied, and the plan is shifted by
   one period for the next step.

The iteration is split as Diehl's RTI is (:mod:`mbctl.nmpc_horizon`): the *preparation*
(steps 1-2 and the Cholesky factor, about the plan whose first node is the Kalman
filter's prediction x(k|k-1)) needs no measurement; the *feedback* (the filter's
correction, the gradient at the corrected state, two triangular solves; ProxSuite only
when the box binds) is all that lies between the measurement and u(k). The correction
enters the QP linearly, through the condensed prediction's sensitivity to the first node
and to the disturbance. :meth:`NMPCController.step` runs both; ``feedback_us`` logs the
feedback phase alone (the study's solve time is the whole step).

Parts: :mod:`mbctl.nmpc_config` (the ``[nmpc]`` keys), :mod:`mbctl.nmpc_kalman` (the
estimate), :mod:`mbctl.nmpc_horizon` (the plan and the two phases),
:mod:`mbctl.kernels_nmpc` (the compiled algebra), :mod:`mbctl.nmpc_linear` (the law at
q0 and its closed loop, for the pre-flight), and this controller.

Cost (the [nmpc] weights, the rest ones derived from the arm unless given:
:func:`mbctl.nmpc_config.passive_weights`; every stage weight is multiplied by
interval_steps, so that the sum over the N nodes approximates the linear MPC's sum over its
N interval_steps steps):

    sum_i Q (y_i - r_i)^2 (S on the last node) + sum_b R (u_b - u_{b-1})^2
      + passive_weight sum_i qd_p,i^2 + passive_rest_weight sum_{i in rest} qd_p,i^2
      + passive_rest_angle_weight sum_{i in rest} (q_p,i - q_p,rest)^2

with r_i the reference model's r_J at the nodes' times (the same ``std``, ``erd`` and
``preview`` models as the linear controllers: :mod:`mbctl.references`).

Offset-free action: the velocity form's integrator is what makes the linear MPC
offset-free; it is the same as holding the last one-step model residual over the
horizon. Here the equivalent is an input disturbance d (one per input, a random walk)
estimated with the state by a Kalman filter whose prediction is the nonlinear model
(one exponential-Euler step per period, Pinocchio's ABA derivatives) and whose gain is
the steady-state gain of the arm linearised at q0, augmented with d. The plan then acts
through u + d. A constant torque offset (a payload under gravity, a wrong u0) is removed
at steady state, as by the velocity form.
"""

from __future__ import annotations

import time

import numpy as np

from mbctl.errors import ConfigError
from mbctl.feedback import Gains, LinearFeedback
from mbctl.mpc import StepLog
from mbctl.nmpc_config import NMPCConfig, model_terms
from mbctl.nmpc_horizon import PLAN_BOUND, Horizon
from mbctl.nmpc_kalman import ESTIMATOR_ORDER, NonlinearKalman
from mbctl import nmpc_linear
from mbctl.nmpc_linear import PLAN_SPEED_LIMIT

__all__ = ["ESTIMATOR_ORDER", "PLAN_BOUND", "PLAN_SPEED_LIMIT", "NMPCConfig", "NMPCController", "NonlinearKalman", "model_terms"]


class NMPCController:
    """The real-time-iteration nonlinear MPC (see the module docstring).

    reference: a :class:`mbctl.references.ReferenceModel` built with
    Np = config.horizon_steps; its r_J is read at the nodes' times. lm: the linear model
    at q0 (the Kalman gain, u0 and the pre-flight's linearisation). estimator: "kalman"
    (the nonlinear Kalman filter with the disturbance) or "differentiator" (the sensors'
    angles and filtered derivative, and no disturbance estimate).
    """

    name = "nmpc"

    def __init__(self, lm, reference, config: NMPCConfig, u_min, u_max, estimator_config,
                 resolution: float = 0.0):
        self.lm, self.reference, self.config = lm, reference, config
        self.robot = lm.robot
        self.horizon = hz = Horizon(lm, reference, config, u_min, u_max)
        self.n, self.n_in, self.n_out, self.N, self.m = hz.n, hz.n_in, hz.n_out, hz.N, hz.m
        self.u_max, self.u_min = hz.u_max, hz.u_min
        tip_only = not (np.any(hz._wp > 0) or np.any(hz._wr > 0) or np.any(hz._wa > 0))
        speed, joint = nmpc_linear.plan_speed(hz) if tip_only else (0.0, -1)
        if speed > PLAN_SPEED_LIMIT:  # a tip-only cost leaves the passive joints' motion nearly free
            raise ConfigError(
                f"nmpc.R = {config.R} with nmpc.passive_weight = 0, nmpc.passive_rest_weight = 0 and "
                f"nmpc.passive_rest_angle_weight = 0: the "
                f"first plan at q0 swings {self.robot.joint_names[joint]} at {speed:.3g} rad/s per mm of tip error, "
                f"expected <= {PLAN_SPEED_LIMIT:g} with a tip-only cost; raise nmpc.R (1e-3) or give "
                f"nmpc.passive_weight (1e-6, the default)")
        self.estimator = None
        if estimator_config.kind == "kalman":
            self.estimator = NonlinearKalman(lm, estimator_config, resolution, config.disturbance_noise)
        n, n_in = self.n, self.n_in
        self.u = np.zeros(n_in)
        self.xhat = np.zeros(2 * n)
        self._dx = np.zeros(2 * n)
        self._dd = np.zeros(n_in)  # no disturbance correction (the differentiator; the unsplit step)
        self._dx0 = np.zeros(2 * n)
        self._u0, self._du0 = hz.Um[0], hz.z[:n_in]  # views: u(k) = Um[0] + dU[0]
        self._perf = time.perf_counter_ns
        self.log = StepLog.empty(0)
        self.feedback_us = np.zeros(0)
        self._horizon_every = 0
        self._k = 0
        self._restarted = False

    @property
    def u_prev(self) -> np.ndarray:
        return self.horizon.u_prev

    @property
    def dhat(self) -> np.ndarray:
        return self.horizon.dhat

    # ------------------------------------------------------------------ the two phases
    def prepare(self, k: int) -> None:
        """Before q_meas(k): the filter's prediction as the plan's first node, and the
        horizon's preparation phase."""
        hz = self.horizon
        if self.estimator is not None:
            hz.X[0] = self.estimator.predict(hz.u_prev)
            hz.dhat[:] = self.estimator.d
        hz.rest_weights(k)
        hz.prepare(k)

    def feedback(self, q_meas, v_est) -> tuple[int, int]:
        """After q_meas(k): the estimate's correction and u(k) into ``self.u``;
        (status, QP iterations)."""
        hz = self.horizon
        if self.estimator is not None:
            self.xhat[:] = self.estimator.correct(q_meas)
            return self._solve(self.estimator.dx, self.estimator.dd)
        self.xhat[: self.n] = q_meas
        self.xhat[self.n :] = v_est
        np.subtract(self.xhat, hz.X[0], out=self._dx)
        return self._solve(self._dx, self._dd)

    def _solve(self, dx, dd) -> tuple[int, int]:
        hz = self.horizon
        status, iters = hz.feedback(dx, dd)
        self._restarted = iters < 0
        if self._restarted:  # the plan diverged: restarted, u(k-1) held
            hz.restart(self.xhat)
            np.copyto(self.u, hz.u_prev)
            return status, 0
        np.add(self._u0, self._du0, out=self.u)
        return status, iters

    def _full(self, k: int, q_meas, v_est) -> tuple[int, int]:
        """The unsplit iteration (nmpc.split = false): the whole estimate first, then the
        preparation about it (X[0] = x_hat(k|k)) and the feedback with no correction."""
        hz = self.horizon
        if self.estimator is not None:
            self.xhat[:] = self.estimator.update(q_meas, hz.u_prev)
            hz.dhat[:] = self.estimator.d
        else:
            self.xhat[: self.n] = q_meas
            self.xhat[self.n :] = v_est
        hz.X[0] = self.xhat
        hz.rest_weights(k)
        hz.prepare(k)
        return self._solve(self._dx0, self._dd)

    # ------------------------------------------------------------------ linearisation at q0
    def linear_law(self, eps: float = 1e-6):
        """(K_x, K_u, K_d) at q0: :func:`mbctl.nmpc_linear.linear_law`."""
        return nmpc_linear.linear_law(self, eps)

    def closed_loop(self, sensors, actuator_tau: float, plant_lm=None):
        """The linear closed loop at q0: :func:`mbctl.nmpc_linear.closed_loop`."""
        return nmpc_linear.closed_loop(self, sensors, actuator_tau, plant_lm)

    def linear_feedback(self):
        """The pre-flight's view (:mod:`mbctl.feedback`): the law linearised at q0
        (:meth:`linear_law`) in its own closed loop (:meth:`closed_loop`)."""
        lm = self.lm
        return LinearFeedback(
            gains=Gains(lm, np.zeros((lm.n_in, 2 * lm.n + lm.n_out))), u_max=self.u_max,
            estimator=None, Np=self.reference.Np, loop=self.closed_loop,
            notes=(f"{self.name}: the real-time iteration linearised at q0 at rest (central differences "
                   "of its own step), with its Kalman filter and disturbance state linearised there; "
                   "the analysis does not see the arm's nonlinearity it predicts with",))

    # ------------------------------------------------------------------ API
    def reset(self, q_meas, v_est, u_prev=None, n_steps: int = 0, horizon_every: int = 0):
        """Start from a measured state at rest, u(-1) = u_prev [N m]; the plan holds the
        state and u_prev over the horizon."""
        hz = self.horizon
        hz.u_prev[:] = self.lm.u0 if u_prev is None else u_prev
        self.xhat[: self.n] = q_meas
        self.xhat[self.n :] = v_est
        if self.estimator is not None:
            self.estimator.reset(q_meas)
            self.xhat[self.n :] = 0.0
        hz.dhat[:] = 0.0
        hz.X[:] = self.xhat
        hz.Um[:] = hz.u_prev
        self.log = StepLog.empty(n_steps, horizon_every, self.n_out * self.reference.Np)
        self.feedback_us = np.zeros(n_steps)
        self._horizon_every = horizon_every
        hz.qp = None

    def step(self, k: int, q_meas, v_est):
        """One control period: the preparation, the feedback (u(k)), the step on the plan
        (more Gauss-Newton iterations if ``iterations`` > 1) and its shift."""
        hz = self.horizon
        t0 = self._perf()
        if self.config.split:
            self.prepare(k)
            t1 = self._perf()
            status, iters = self.feedback(q_meas, v_est)
        else:
            t1 = t0
            status, iters = self._full(k, q_meas, v_est)
        t2 = self._perf()
        self._k = k
        if not self._restarted:
            hz.commit()
        for _ in range(self.config.iterations - 1):
            if self.estimator is not None:
                hz.dhat[:] = self.estimator.d
            s, it = hz.iterate(k)
            status, iters = max(status, s), iters + it
            np.copyto(self.u, self._u0)
        hz.u_prev[:] = self.u
        t3 = self._perf()
        log = self.log
        if k < log.status.size:
            log.solve_us[k] = (t3 - t0) * 1e-3
            self.feedback_us[k] = (t2 - t1) * 1e-3
            log.iterations[k] = iters
            log.status[k] = status
            if self._horizon_every and k % self._horizon_every == 0:
                self._snapshot(k // self._horizon_every)
        hz.shift()
        return self.u

    def _snapshot(self, j: int) -> None:
        """r_J(k) and the predicted output over the horizon, at every period (the nodes'
        predictions interpolated linearly between the nodes, from y(k) at the start)."""
        log = self.log
        np.dot(self.reference.N, self.reference.state(self._k), out=log.horizon_ref[j])
        y0 = self.robot.outputs(self.xhat[: self.n])
        nodes = np.vstack([y0, self.horizon.Ypred])  # (N + 1, n_out) at i m periods ahead
        t_nodes = np.arange(self.N + 1) * self.m
        t = np.arange(1, self.reference.Np + 1)
        pred = np.column_stack([np.interp(t, t_nodes, nodes[:, o]) for o in range(self.n_out)])
        log.horizon_pred[j] = pred.ravel()
