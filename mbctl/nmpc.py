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

Cost (the [nmpc] weights; every stage weight is multiplied by interval_steps, so that the
sum over the N nodes approximates the linear MPC's sum over its N interval_steps steps):

    sum_i Q (y_i - r_i)^2 (S on the last node) + sum_b R (u_b - u_{b-1})^2
      + passive_weight sum_i qd_p,i^2 + passive_rest_angle_weight sum_{i in rest} (q_p,i - q_p,rest)^2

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
from dataclasses import dataclass

import numpy as np

from mbctl.errors import ConfigError
from mbctl.analysis import filtered_difference, tabulate_loop
from mbctl.feedback import Gains, LinearFeedback
from mbctl.linear import zoh
from mbctl.mpc import FALLBACK, FAST_PATH, QP_SOLVED, MPCController, StepLog, _weights

ESTIMATOR_ORDER = 4  # terms of the exponential-Euler series at Ts (the estimator's step)
PLAN_BOUND = 1e3  # [rad, rad/s, m, m/s]: a plan node beyond this has diverged (restarted)


@dataclass(frozen=True)
class NMPCConfig:
    """Tuning of the nonlinear MPC (the ``[nmpc]`` section; see :mod:`mbctl.nmpc`).

    intervals: shooting intervals N over the horizon [-].
    interval_steps: control periods per interval [-]: dt = interval_steps Ts, and the
        horizon is intervals * interval_steps periods.
    moves: distinct control moves (move blocking) [-]: interval j uses move min(j, moves - 1);
        0 means one move per interval.
    Q, S: weights on the tip error per control period and on the last node [1/m^2].
    R: weight on each move's increment from the move before (the first from u(k-1))
        [1/(N m)^2].
    passive_weight: weight on the passive joints' predicted speeds per control period
        [1/(rad/s)^2]. The defaults (R = 1e-3, passive_weight = 1e-6) are the ones that ran
        every arm of docs/results.md's table of arms nobody tuned for: with a tip-only cost
        and a small R the passive joints' motion is nearly free, and nmpc diverged on two of
        them (R = 1e-4, passive_weight = 0).
    passive_rest_angle_weight: weight on the passive joints' predicted angles about their
        static balance at the plan's final pose, on the nodes in the plan's final rest, per
        control period [1/rad^2].
    iterations: Gauss-Newton (SQP) iterations per control step [-]; 1 is the real-time
        iteration.
    order: terms of the exponential-Euler series phi_1 per interval [-].
    disturbance_noise: random-walk intensity of the input disturbance in the Kalman filter
        [N m / sqrt(s)]; 0 estimates no disturbance (no offset-free action).
    eps_abs, max_iter: ProxSuite's tolerance (on the QP normalised by max diag H) and its
        iteration limits (outer and inner) when the box is active.
    """

    intervals: int = 20
    interval_steps: int = 10
    moves: int = 0
    Q: float | list = 1.0
    R: float | list = 1e-3
    S: float | list = 1.0
    passive_weight: float | list = 1e-6
    passive_rest_angle_weight: float | list = 0.0
    iterations: int = 1
    order: int = 4
    disturbance_noise: float = 0.1
    eps_abs: float = 1e-9
    max_iter: int = 200

    def __post_init__(self):
        for key in ("intervals", "interval_steps", "iterations", "order", "max_iter"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"nmpc.{key} = {value!r}; expected an integer >= 1")
        if not isinstance(self.moves, int) or isinstance(self.moves, bool) or not 0 <= self.moves <= self.intervals:
            raise ConfigError(f"nmpc.moves = {self.moves!r}; expected an integer in 0 .. nmpc.intervals "
                              f"({self.intervals}); 0 means one move per interval")
        for key in ("Q", "S", "passive_weight", "passive_rest_angle_weight"):
            if np.any(np.asarray(getattr(self, key), float) < 0):
                raise ConfigError(f"nmpc.{key} = {getattr(self, key)}; expected weights >= 0")
        if np.any(np.asarray(self.R, float) <= 0):
            raise ConfigError(f"nmpc.R = {self.R}; expected weights > 0 (the QP must be strictly convex)")
        if self.disturbance_noise < 0:
            raise ConfigError(f"nmpc.disturbance_noise = {self.disturbance_noise}; expected >= 0")
        if not self.eps_abs > 0:
            raise ConfigError(f"nmpc.eps_abs = {self.eps_abs}; expected > 0")

    @property
    def horizon_steps(self) -> int:
        """The horizon in control periods."""
        return self.intervals * self.interval_steps


def _model_terms(robot):
    """(act, K, D, c): the actuated joints' indices, the springs, the damping and
    c = K q_rest of the generalised force c + P u - K q - D v."""
    act = np.array(robot.actuated, dtype=np.int64)
    return act, np.ascontiguousarray(robot.K), np.ascontiguousarray(robot.D), np.ascontiguousarray(robot.K @ robot.q_rest)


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
        self.Lx = np.ascontiguousarray(L[: 2 * n])
        self.Ld = np.ascontiguousarray(L[2 * n :]) if disturbance_noise > 0 else np.zeros((n_in, n))
        self.model, self.data = robot.model, robot.model.createData()
        self._cabad = pin.computeABADerivatives
        self.act, self.K, self.D, self.c = _model_terms(robot)
        self.x = np.zeros(2 * n)
        self.d = np.zeros(n_in)
        self._q, self._v = self.x[:n], self.x[n:]
        self._tau = np.zeros(n)
        self._innov = np.zeros(n)
        self._tmp = np.zeros(2 * n)
        self._tmp_d = np.zeros(n_in)
        nx = 2 * n
        self._work = tuple(np.zeros((nx, nx)) for _ in range(4)) + (np.zeros((nx, n_in)), np.zeros(nx))
        d = self.data
        self._views = (d.ddq, d.ddq_dq, d.ddq_dv, d.Minv)

    def reset(self, q_meas: np.ndarray) -> None:
        self.x[: self.n] = q_meas
        self.x[self.n :] = 0.0
        self.d[:] = 0.0

    def update(self, q_meas: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One period: predict with u(k-1) + d, correct with q_meas(k); returns x_hat(k|k)
        (``self.d`` holds the disturbance estimate)."""
        from mbctl.kernels_nmpc import nmpc_predict  # lazy: numba, ~0.5 s to import with the cached kernels

        tau = self._tau
        np.dot(self.K, self._q, out=tau)
        np.negative(tau, out=tau)
        tau += self.c
        tau -= self.D @ self._v
        tau[self.act] += u_prev + self.d
        self._cabad(self.model, self.data, self._q, self._v, tau)
        acc, dq, dv, mi = self._views
        A, T, Psi, Ad, Bd, F = self._work
        nmpc_predict(self.x, acc, dq, dv, mi, self.act, self.K, self.D, self.ts, ESTIMATOR_ORDER, A, T, Psi, Ad, Bd, F)
        np.subtract(q_meas, F[: self.n], out=self._innov)
        np.dot(self.Lx, self._innov, out=self._tmp)
        np.add(F, self._tmp, out=self.x)
        np.dot(self.Ld, self._innov, out=self._tmp_d)
        self.d += self._tmp_d
        return self.x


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
        import pinocchio as pin

        from mbctl import kernels_nmpc as kn  # lazy: numba, ~0.5 s to import with the cached kernels

        robot = lm.robot
        self.lm, self.reference, self.config = lm, reference, config
        self.robot = robot
        n, n_in, n_out = lm.n, lm.n_in, lm.n_out
        N, m = config.intervals, config.interval_steps
        nM = config.moves or N
        if reference.Np != N * m:
            raise ConfigError(f"the reference model has Np = {reference.Np}; the nmpc horizon is "
                              f"{N} x {m} = {N * m} periods")
        self.n, self.n_in, self.n_out, self.N, self.m, self.nM = n, n_in, n_out, N, m, nM
        nx, nU = 2 * n, nM * n_in
        self.nU = nU
        self.dt = m * lm.ts
        self.u_max, self.u_min = np.asarray(u_max, float), np.asarray(u_min, float)
        self._kn = kn
        self.act, self.K, self.D, self.c = _model_terms(robot)
        self.blk = np.minimum(np.arange(N), nM - 1).astype(np.int64)
        # the reference at the nodes: r_J rows of steps k + i m, i = 1 .. N
        rows = ((np.arange(1, N + 1) * m - 1)[:, None] * n_out + np.arange(n_out)[None, :]).ravel()
        self._N_sel = reference.N[rows]
        self._RG = np.ascontiguousarray(reference.Z @ self._N_sel.T).reshape(-1, N, n_out)
        # weights per node (stage weights x m, S on the last node)
        Qv = _weights(config.Q, n_out, "Q") * m
        Sv = _weights(config.S, n_out, "S")
        self.Qw = np.tile(Qv, (N, 1))
        self.Qw[-1] = Sv
        self.pas = np.array(robot.passive, dtype=np.int64)
        n_p = self.pas.size
        wp = np.asarray(config.passive_weight, float)
        wa = np.asarray(config.passive_rest_angle_weight, float)
        if n_p == 0 and (np.any(wp > 0) or np.any(wa > 0)):
            raise ConfigError("nmpc.passive_weight / nmpc.passive_rest_angle_weight: the arm has no passive joint")
        self.Wp = np.tile(_weights(config.passive_weight, n_p, "passive_weight") * m if n_p else np.zeros(0), (N, 1))
        self._wa = _weights(config.passive_rest_angle_weight, n_p, "passive_rest_angle_weight") * m if n_p \
            else np.zeros(0)
        self.Wq = np.zeros((N, n_p))
        self._angle_weighted = bool(np.any(self._wa > 0))
        self._rest_start = MPCController.rest_start(reference)
        self.q_rest = robot.pose_for_output(reference.r[-1], lm.q0)[list(robot.passive)] if n_p else np.zeros(0)
        self.Rw = _weights(config.R, n_in, "R")
        # estimator
        self.estimator = None
        if estimator_config.kind == "kalman":
            self.estimator = NonlinearKalman(lm, estimator_config, resolution, config.disturbance_noise)
        # the plan and the work arrays (no allocation in step)
        self.X = np.zeros((N + 1, nx))
        self.Um = np.zeros((nM, n_in))
        self.TAU = np.zeros((N, n))
        self.ACC = np.zeros((N, n))
        self.DQ = np.zeros((N, n, n))
        self.DV = np.zeros((N, n, n))
        self.MI = np.zeros((N, n, n))
        self.Y = np.zeros((N, n_out))
        self.CJ = np.zeros((N, n_out, n))
        self.Ypred = np.zeros((N, n_out))
        self.Xaff = np.zeros((N + 1, nx))
        self.S = np.zeros((N + 1, nx, nU))
        self.H = np.zeros((nU, nU))
        self.g = np.zeros(nU)
        self._Hs, self._gs = np.zeros((nU, nU)), np.zeros(nU)  # the QP, scaled
        self.dU = np.zeros(nU)
        self._Lw = np.zeros((nU, nU))
        self._lo, self._hi = np.zeros(nU), np.zeros(nU)
        self._grow = np.zeros(nU)
        self._work = tuple(np.zeros((nx, nx)) for _ in range(5)) + (np.zeros((nx, n_in)), np.zeros(nx))
        self.u = np.zeros(n_in)
        self.u_prev = np.zeros(n_in)
        self.dhat = np.zeros(n_in)
        self.xhat = np.zeros(nx)
        self._u_min_c, self._u_max_c = np.ascontiguousarray(self.u_min), np.ascontiguousarray(self.u_max)
        # Pinocchio: one data per node, read through views fixed at set-up
        self.model = robot.model
        self._datas = [robot.model.createData() for _ in range(N + 1)]
        self._views = [(d.ddq, d.ddq_dq, d.ddq_dv, d.Minv) for d in self._datas]
        self._cabad = pin.computeABADerivatives
        self._place = pin.updateFramePlacement
        self._jac = pin.getFrameJacobian
        self._jj = pin.computeJointJacobians
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._out_frames = []  # (frame id, [(output row, axis)])
        for row, (f, a) in enumerate(zip(robot.output_frame_ids, robot.output_axes)):
            for entry in self._out_frames:
                if entry[0] == f:
                    entry[1].append((row, a))
                    break
            else:
                self._out_frames.append((f, [(row, a)]))
        self._Xq = [self.X[j, :n] for j in range(N + 1)]
        self._Xv = [self.X[j, n:] for j in range(N + 1)]
        self._TAUv = [self.TAU[j] for j in range(N)]
        self._qp = None
        self._perf = time.perf_counter_ns
        self.log = StepLog.empty(0)
        self._horizon_every = 0
        self._k = 0
        self._max_abs_dU = 0.0

    # ------------------------------------------------------------------ linearisation
    def _evaluate(self) -> None:
        """Pinocchio at every node: ABA derivatives of the intervals, outputs of nodes 1..N."""
        kn = self._kn
        d = self.dhat
        kn.nmpc_torques(self.X, self.Um, self.blk, d, self.act, self.K, self.D, self.c, self.TAU)
        model, cabad, place, jac, lwa = self.model, self._cabad, self._place, self._jac, self._lwa
        ACC, DQ, DV, MI, Y, CJ = self.ACC, self.DQ, self.DV, self.MI, self.Y, self.CJ
        frames = self._out_frames
        N = self.N
        for j in range(N):
            data = self._datas[j]
            cabad(model, data, self._Xq[j], self._Xv[j], self._TAUv[j])
            acc, dq, dv, mi = self._views[j]
            ACC[j] = acc
            DQ[j] = dq
            DV[j] = dv
            MI[j] = mi
            if j:
                for f, pairs in frames:
                    t = place(model, data, f).translation
                    J = jac(model, data, f, lwa)
                    for row, a in pairs:
                        Y[j - 1, row] = t[a]
                        CJ[j - 1, row] = J[a]
        data = self._datas[N]
        self._jj(model, data, self._Xq[N])
        for f, pairs in frames:
            t = place(model, data, f).translation
            J = jac(model, data, f, lwa)
            for row, a in pairs:
                Y[N - 1, row] = t[a]
                CJ[N - 1, row] = J[a]

    def _rest_weights(self, k: int) -> None:
        """Wq: the rest-angle weight on the nodes at or after the plan's final rest."""
        if not self._angle_weighted:
            return
        first = max(0, -(-(self._rest_start - k) // self.m) - 1)  # node i (1-based) at step k + i m
        self.Wq[:first] = 0.0
        self.Wq[first:] = self._wa

    def iterate(self, k: int, reference: np.ndarray | None = None) -> tuple[int, int]:
        """One Gauss-Newton iteration about the current plan; (status, QP iterations).
        reference: the reference at the nodes (N x n_out) instead of step k's."""
        kn = self._kn
        ref = self._RG[min(k, self._RG.shape[0] - 1)] if reference is None else reference
        self._evaluate()
        A, T, Psi, Ad, Bd, F = self._work[0], self._work[1], self._work[2], self._work[3], self._work[5], self._work[6]
        kn.nmpc_condense(self.X, self.Um, self.blk, self.ACC, self.DQ, self.DV, self.MI, self.Y, self.CJ,
                         ref, self.Qw, self.pas, self.Wp, self.Wq, self.q_rest,
                         self.Rw, self.u_prev, self.act, self.K, self.D, self.dt, self.config.order, self.Xaff,
                         self.S, self.H, self.g, A, T, Psi, Ad, Bd, F, self._grow)
        kn.nmpc_box(self.Um, self._u_min_c, self._u_max_c, self._lo, self._hi)
        status, iters = FAST_PATH, 0
        if not kn.nmpc_newton(self.H, self.g, self._Lw, self.dU, self._lo, self._hi):
            if not (np.isfinite(self.H).all() and np.isfinite(self.g).all()) or \
                    np.abs(self.X).max() > PLAN_BOUND:
                # a plan gone non-finite or out of any arm's reach: restart it from the
                # estimate, holding u(k-1) (ProxSuite took 300 000 iterations on such a QP)
                self.X[:] = self.X[0] if np.isfinite(self.X[0]).all() else 0.0
                self.Um[:] = self.u_prev
                self.dU[:] = 0.0
                self.Xaff[:] = 0.0
                self.S[:] = 0.0
                return FALLBACK, 0
            status, iters = self._solve_qp()
        kn.nmpc_update(self.X, self.Um, self.Xaff, self.S, self.dU, self.Y, self.CJ, self.Ypred)
        return status, iters

    def _solve_qp(self) -> tuple[int, int]:
        """The box-constrained QP by ProxSuite (dense, box bounds), warm-started."""
        import proxsuite

        qp = self._qp
        # the cost normalised by max diag(H), as mbctl.qp does: eps_abs is on that scale
        scale = 1.0 / max(float(np.max(np.diag(self.H))), 1e-300)
        np.multiply(self.H, scale, out=self._Hs)
        np.multiply(self.g, scale, out=self._gs)
        if qp is None:
            qp = self._qp = proxsuite.proxqp.dense.QP(self.nU, 0, 0, True)
            qp.settings.eps_abs = self.config.eps_abs
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = self.config.max_iter
            qp.settings.max_iter_in = self.config.max_iter
            qp.settings.verbose = False
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            qp.init(self._Hs, self._gs, None, None, None, None, None, self._lo, self._hi)
        else:
            qp.update(H=self._Hs, g=self._gs, l_box=self._lo, u_box=self._hi)
        qp.solve()
        ok = qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        if not ok:
            np.clip(self.dU, self._lo, self._hi, out=self.dU)  # the Newton step, clipped to the box
            return FALLBACK, int(qp.results.info.iter)
        self.dU[:] = qp.results.x
        return QP_SOLVED, int(qp.results.info.iter)

    # ------------------------------------------------------------------ linearisation at q0
    def linear_law(self, eps: float = 1e-6):
        """(K_x, K_u, K_d): the real-time iteration at rest at q0, linearised,

            u(k) - u0 = K_x (x_hat(k) - x0) + K_u (u(k-1) - u0) + K_d d_hat(k)

        with the reference held at y0 (its part is a feedforward outside the loop) and the
        plan at rest. Read off by central differences of :meth:`iterate` itself: about an
        equilibrium the plan enters only at second order, so this is the controller's
        linearisation, the box inactive."""
        lm, n, n_in = self.lm, self.n, self.n_in
        saved = (self.X.copy(), self.Um.copy(), self.u_prev.copy(), self.dhat.copy(), self.Wq.copy())
        x0 = np.concatenate([lm.q0, np.zeros(n)])
        ref = np.tile(lm.y0, (self.N, 1))
        self.Wq[:] = 0.0

        def u_of(dx, du, dd):
            self.X[:] = x0
            self.X[0] += dx
            self.Um[:] = lm.u0
            self.u_prev[:] = lm.u0 + du
            self.dhat[:] = dd
            self.iterate(0, ref)
            return self.Um[0].copy()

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
            self.X[:], self.Um[:], self.u_prev[:], self.dhat[:], self.Wq[:] = saved
        return K_x, K_u, K_d

    def closed_loop(self, sensors, actuator_tau: float, plant_lm=None):
        """The linear closed loop at q0 (an :class:`mbctl.analysis.ClosedLoop`): the plant
        (``plant_lm``, default the model at q0) with the actuator lag, the encoders, the
        speed estimate (the sensors' filtered derivative, or this controller's Kalman
        filter linearised: Ad, Bd of the model at q0, with the disturbance state) and
        :meth:`linear_law`."""
        lm = self.lm
        plm = lm if plant_lm is None else plant_lm
        n, m, ts = lm.n, lm.n_in, lm.ts
        K_x, K_u, K_d = self.linear_law()
        kalman = self.estimator
        filt = sensors.filter
        lag = actuator_tau > 0
        if lag:
            Ap = np.block([[plm.Ac, plm.Bc], [np.zeros((m, 2 * n)), -np.eye(m) / actuator_tau]])
            Bp = np.vstack([np.zeros((2 * n, m)), np.eye(m) / actuator_tau])
            Phi, Gam = zoh(Ap, Bp, ts)
        else:
            Phi, Gam = plm.Ad, plm.Bd
        nf = 0 if (kalman is not None or filt.passthrough) else filt.z.shape[0]
        sizes = [("x_d", 2 * n), ("tau", m if lag else 0), ("q_prev", n if kalman is None else 0),
                 ("filter", nf * n), ("x_hat", 2 * n if kalman is not None else 0),
                 ("d_hat", m if kalman is not None else 0), ("u_prev", m)]
        idx, start = {}, 0
        for key, size in sizes:
            idx[key] = slice(start, start + size)
            start += size
        ns = start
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
            plant = np.concatenate([xd_plant, s[idx["tau"]]]) if lag else xd_plant
            plant_next = Phi @ plant + Gam @ u
            nxt[idx["x_d"]] = plant_next[: 2 * n]
            if lag:
                nxt[idx["tau"]] = plant_next[2 * n :]
            nxt[idx["u_prev"]] = u
            return nxt, u

        return tabulate_loop(step, ns, n, m, idx["tau"] if lag else None, ts)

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
        self.u_prev[:] = self.lm.u0 if u_prev is None else u_prev
        self.xhat[: self.n] = q_meas
        self.xhat[self.n :] = v_est
        if self.estimator is not None:
            self.estimator.reset(q_meas)
            self.xhat[self.n :] = 0.0
        self.dhat[:] = 0.0
        self.X[:] = self.xhat
        self.Um[:] = self.u_prev
        self.log = StepLog.empty(n_steps, horizon_every, self.n_out * self.reference.Np)
        self._horizon_every = horizon_every
        self._qp = None

    def step(self, k: int, q_meas, v_est):
        """One control period: the estimate, one (or ``iterations``) RTI step(s), u(k)."""
        t0 = self._perf()
        if self.estimator is not None:
            self.xhat[:] = self.estimator.update(q_meas, self.u_prev)
            self.dhat[:] = self.estimator.d
        else:
            self.xhat[: self.n] = q_meas
            self.xhat[self.n :] = v_est
        self.X[0] = self.xhat
        self._k = k
        self._rest_weights(k)
        iters = 0
        status = FAST_PATH
        for _ in range(self.config.iterations):
            s, it = self.iterate(k)
            status, iters = max(status, s), iters + it
        np.copyto(self.u, self.Um[0])
        self.u_prev[:] = self.u
        t1 = self._perf()
        log = self.log
        if k < log.status.size:
            log.solve_us[k] = (t1 - t0) * 1e-3
            log.iterations[k] = iters
            log.status[k] = status
            if self._horizon_every and k % self._horizon_every == 0:
                self._snapshot(k // self._horizon_every)
        self._kn.nmpc_shift(self.X, self.Um, 1.0 / self.m)
        return self.u

    def _snapshot(self, j: int) -> None:
        """r_J(k) and the predicted output over the horizon, at every period (the nodes'
        predictions interpolated linearly between the nodes, from y(k) at the start)."""
        log = self.log
        np.dot(self.reference.N, self.reference.state(self._k), out=log.horizon_ref[j])
        y0 = self.robot.outputs(self.xhat[: self.n])
        nodes = np.vstack([y0, self.Ypred])  # (N + 1, n_out) at i m periods ahead
        t_nodes = np.arange(self.N + 1) * self.m
        t = np.arange(1, self.reference.Np + 1)
        pred = np.column_stack([np.interp(t, t_nodes, nodes[:, o]) for o in range(self.n_out)])
        log.horizon_pred[j] = pred.ravel()
