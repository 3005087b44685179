"""The nonlinear MPC's horizon problem (:mod:`mbctl.nmpc`): the plan (shooting nodes and
moves), Pinocchio at the nodes, and one real-time iteration split into its two phases.

- :meth:`Horizon.prepare` (before the measurement): Pinocchio at every node of the plan,
  whose first node is the *predicted* state; the condensed Gauss-Newton QP in the moves'
  increments dU, with its gradient's dependence on the correction (dx0, dd) of the first
  node and of the input disturbance that the measurement will bring; the Cholesky factor
  of its Hessian and the input box. Everything of the step that is not the measurement's.
- :meth:`Horizon.feedback` (after it): the gradient at the measured state,
  g + G [dx0; dd], and dU by two triangular solves on the factor; ProxSuite's dense
  box-constrained solver only when that step leaves the box. A bounded amount of work: no
  Pinocchio call, no iteration unless the box binds.
- :meth:`Horizon.commit`: the full step on the plan (the nodes by their linear
  prediction, X[0] by dx0), then :meth:`Horizon.shift` one period ahead.

Every stage weight is multiplied by interval_steps, so that the sum over the N nodes
approximates the linear MPC's sum over its N interval_steps steps.
"""

from __future__ import annotations

import numpy as np

from mbctl.errors import ConfigError
from mbctl.mpc import FALLBACK, FAST_PATH, QP_SOLVED, MPCController, _weights
from mbctl.nmpc_config import model_terms, passive_weights, squarings

PLAN_BOUND = 1e3  # [rad, rad/s, m, m/s]: a plan node beyond this has diverged (restarted)


class Horizon:
    """The plan and the work arrays of one real-time iteration (no allocation per step).

    X: (N + 1, 2n) shooting nodes; Um: (nM, n_in) moves (interval j uses Um[blk[j]]);
    z = [dU; dx0; dd]; after :meth:`prepare`, H (nU x nZ) and g define the QP."""

    def __init__(self, lm, reference, config, u_min, u_max):
        import pinocchio as pin

        from mbctl import kernels_nmpc as kn  # lazy: numba, ~0.5 s to import with the cached kernels

        robot = lm.robot
        self.lm, self.reference, self.config, self.robot = lm, reference, config, robot
        n, n_in, n_out = lm.n, lm.n_in, lm.n_out
        N, m = config.intervals, config.interval_steps
        nM = config.moves or N
        if m == 0:
            raise ConfigError("nmpc.interval_steps = 0 (derived from the arm) is resolved by the controller's "
                              "factory (mbctl.controllers.nmpc); give it explicitly to build the controller directly")
        if reference.Np != N * m:
            raise ConfigError(f"the reference model has Np = {reference.Np}; the nmpc horizon is "
                              f"{N} x {m} = {N * m} periods")
        self.n, self.n_in, self.n_out, self.N, self.m, self.nM = n, n_in, n_out, N, m, nM
        nx, nU = 2 * n, nM * n_in
        nZ = nU + nx + n_in
        self.nU, self.nZ = nU, nZ
        self.dt = m * lm.ts
        self.fastest = float(np.abs(np.linalg.eigvals(lm.Ac)).max())
        self.squarings = squarings(self.fastest, self.dt)  # 0: the series alone
        self._kn = kn
        self.act, self.K, self.D, self.c = model_terms(robot)
        self.blk = np.minimum(np.arange(N), nM - 1).astype(np.int64)
        # the reference at the nodes: r_J rows of steps k + i m, i = 1 .. N
        rows = ((np.arange(1, N + 1) * m - 1)[:, None] * n_out + np.arange(n_out)[None, :]).ravel()
        self._RG = np.ascontiguousarray(reference.Z @ reference.N[rows].T).reshape(-1, N, n_out)
        # weights per node (stage weights x m, S on the last node)
        self.Qw = np.tile(_weights(config.Q, n_out, "Q") * m, (N, 1))
        self.Qw[-1] = _weights(config.S, n_out, "S")
        self.pas = np.array(robot.passive, dtype=np.int64)
        n_p = self.pas.size
        given = (config.passive_weight, config.passive_rest_weight, config.passive_rest_angle_weight)
        if n_p == 0 and any(v is not None and np.any(np.asarray(v, float) > 0) for v in given):
            raise ConfigError("nmpc.passive_weight / nmpc.passive_rest_weight / nmpc.passive_rest_angle_weight: "
                              "the arm has no passive joint")
        speed, rest, angle = passive_weights(config, lm)
        self._wp, self._wr, self._wa = speed * m, rest * m, angle * m
        self.Wp = np.tile(self._wp, (N, 1))
        self.Wq = np.zeros((N, n_p))
        self._rest_weighted = bool(np.any(self._wa > 0) or np.any(self._wr > 0))
        self._rest_start = MPCController.rest_start(reference)
        self.q_rest = robot.pose_for_output(reference.r[-1], lm.q0)[list(robot.passive)] if n_p else np.zeros(0)
        self.Rw = _weights(config.R, n_in, "R")
        self.u_min = np.ascontiguousarray(np.asarray(u_min, float))
        self.u_max = np.ascontiguousarray(np.asarray(u_max, float))
        # the plan, the linearisation and the QP
        self.X = np.zeros((N + 1, nx))
        self.Um = np.zeros((nM, n_in))
        self.u_prev = np.zeros(n_in)
        self.dhat = np.zeros(n_in)
        self.TAU = np.zeros((N, n))
        self.ACC = np.zeros((N, n))
        self.DQ, self.DV, self.MI = np.zeros((N, n, n)), np.zeros((N, n, n)), np.zeros((N, n, n))
        self.Y = np.zeros((N, n_out))
        self.CJ = np.zeros((N, n_out, n))
        self.Ypred = np.zeros((N, n_out))
        self.Xaff = np.zeros((N + 1, nx))
        self.S = np.zeros((N + 1, nx, nZ))
        self.H = np.zeros((nU, nZ))
        self.g = np.zeros(nU)
        self.gf = np.zeros(nU)  # the gradient at the measured state
        self.z = np.zeros(nZ)
        self.dU = self.z[:nU]
        self._Hs, self._gs = np.zeros((nU, nU)), np.zeros(nU)  # the QP, scaled, for ProxSuite
        self._Lw = np.zeros((nU, nU))
        self._lo, self._hi = np.zeros(nU), np.zeros(nU)
        self._grow = np.zeros(nZ)
        self._work = tuple(np.zeros((nx, nx)) for _ in range(5)) + (np.zeros((nx, n_in)), np.zeros(nx))
        self._factored = False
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
        self.qp = None

    def evaluate(self) -> None:
        """Pinocchio at every node: ABA derivatives of the intervals, outputs of nodes 1..N."""
        self._kn.nmpc_torques(self.X, self.Um, self.blk, self.dhat, self.act, self.K, self.D, self.c, self.TAU)
        model, cabad, place, jac, lwa = self.model, self._cabad, self._place, self._jac, self._lwa
        ACC, DQ, DV, MI, Y, CJ = self.ACC, self.DQ, self.DV, self.MI, self.Y, self.CJ
        frames, N = self._out_frames, self.N
        for j in range(N + 1):
            data = self._datas[j]
            if j < N:
                cabad(model, data, self._Xq[j], self._Xv[j], self._TAUv[j])
                acc, dq, dv, mi = self._views[j]
                ACC[j] = acc
                DQ[j] = dq
                DV[j] = dv
                MI[j] = mi
            else:
                self._jj(model, data, self._Xq[N])
            if j:
                for f, pairs in frames:
                    t = place(model, data, f).translation
                    J = jac(model, data, f, lwa)
                    for row, a in pairs:
                        Y[j - 1, row] = t[a]
                        CJ[j - 1, row] = J[a]

    def rest_weights(self, k: int) -> None:
        """Wq, Wp: the rest-angle weight and the rest-speed weight (on top of the speed
        weight of every node) on the nodes at or after the plan's final rest."""
        if not self._rest_weighted:
            return
        first = max(0, -(-(self._rest_start - k) // self.m) - 1)  # node i (1-based) at step k + i m
        self.Wq[:first] = 0.0
        self.Wq[first:] = self._wa
        self.Wp[:first] = self._wp
        self.Wp[first:] = self._wp
        self.Wp[first:] += self._wr

    def prepare(self, k: int, reference: np.ndarray | None = None) -> bool:
        """The preparation phase of step k about the plan (X[0] the predicted state):
        linearise, condense, factor. reference: the reference at the nodes (N x n_out)
        instead of step k's. False when the QP is not positive definite (or not finite)."""
        kn = self._kn
        ref = self._RG[min(k, self._RG.shape[0] - 1)] if reference is None else reference
        self.evaluate()
        A, T, Psi, Ad, Bd, F = self._work[0], self._work[1], self._work[2], self._work[3], self._work[5], self._work[6]
        kn.nmpc_condense(self.X, self.Um, self.blk, self.ACC, self.DQ, self.DV, self.MI, self.Y, self.CJ,
                         ref, self.Qw, self.pas, self.Wp, self.Wq, self.q_rest,
                         self.Rw, self.u_prev, self.act, self.K, self.D, self.dt, self.config.order, self.squarings, self.Xaff,
                         self.S, self.H, self.g, A, T, Psi, Ad, Bd, F, self._grow)
        kn.nmpc_box(self.Um, self.u_min, self.u_max, self._lo, self._hi)
        self._factored = kn.nmpc_factor(self.H, self._Lw)
        return self._factored

    def feedback(self, dx0: np.ndarray, dd: np.ndarray) -> tuple[int, int]:
        """The feedback phase: dU for the corrections (dx0, dd) of X[0] and of the
        disturbance; (status, QP iterations). The plan is unchanged until :meth:`commit`."""
        nU, nx = self.nU, 2 * self.n
        self.z[nU : nU + nx] = dx0
        self.z[nU + nx :] = dd
        if self._factored:
            if self._kn.nmpc_feedback(self.H, self.g, self._Lw, self.z, self.gf, self._lo, self._hi):
                return FAST_PATH, 0
        else:  # not positive definite as computed: ProxSuite from zero (rare)
            with np.errstate(all="ignore"):  # a diverged plan's H may hold inf or nan: restarted below
                np.dot(self.H[:, nU:], self.z[nU:], out=self.gf)
                self.gf += self.g
            self.dU[:] = 0.0
        if not (np.isfinite(self.H).all() and np.isfinite(self.gf).all() and np.abs(self.X).max() <= PLAN_BOUND):
            # a plan gone non-finite or out of any arm's reach: restart it from the
            # estimate, holding u(k-1) (ProxSuite took 300 000 iterations on such a QP)
            return FALLBACK, -1
        return self._solve_qp()

    def restart(self, x0: np.ndarray) -> None:
        """The plan held at x0 (the estimate) and u(k-1) over the horizon."""
        self.X[:] = x0 if np.isfinite(x0).all() else 0.0
        self.Um[:] = self.u_prev
        self.z[:] = 0.0
        self.Xaff[:] = 0.0
        self.S[:] = 0.0

    def _solve_qp(self) -> tuple[int, int]:
        """The box-constrained QP by ProxSuite (dense, box bounds), warm-started."""
        import proxsuite

        qp = self.qp
        # the cost normalised by max diag(H), as mbctl.qp does: eps_abs is on that scale
        Hu = self.H[:, : self.nU]
        scale = 1.0 / max(float(np.max(np.diag(Hu))), 1e-300)
        np.multiply(Hu, scale, out=self._Hs)
        np.multiply(self.gf, scale, out=self._gs)
        if qp is None:
            qp = self.qp = proxsuite.proxqp.dense.QP(self.nU, 0, 0, True)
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
        if qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
            np.clip(self.dU, self._lo, self._hi, out=self.dU)  # the Newton step, clipped to the box
            return FALLBACK, int(qp.results.info.iter)
        self.dU[:] = qp.results.x
        exact_on_active_set(self._Hs, self._gs, self._lo, self._hi, self.dU, qp.results.z)
        return QP_SOLVED, int(qp.results.info.iter)

    def commit(self) -> None:
        """The full Gauss-Newton step z on the plan (and Ypred, the predicted outputs)."""
        self._kn.nmpc_update(self.X, self.Um, self.Xaff, self.S, self.z, self.Y, self.CJ, self.Ypred)

    def shift(self) -> None:
        """Warm start of the next step, one control period ahead."""
        self._kn.nmpc_shift(self.X, self.Um, 1.0 / self.m)

    def iterate(self, k: int, reference: np.ndarray | None = None) -> tuple[int, int]:
        """One whole Gauss-Newton iteration about the plan as it is (X[0] already the
        estimate: no correction): prepare, feedback at (0, 0), commit."""
        self.prepare(k, reference)
        status, iters = self.feedback(np.zeros(2 * self.n), np.zeros(self.n_in))
        if iters < 0:
            self.restart(self.X[0].copy())
            return status, 0
        self.commit()
        return status, iters


def exact_on_active_set(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, x: np.ndarray,
                        z: np.ndarray | None = None) -> bool:
    """ProxSuite's box-QP answer x (and its box multipliers z, > 0 on an upper bound, < 0
    on a lower one), made the exact minimiser of 1/2 x'Hx + g'x on the box for the active
    set they show (in place; False, x unchanged, where the exact point of that set does not
    meet the KKT conditions). ProxSuite stops within eps_abs, which on a poorly conditioned
    H leaves x 1e-5 inside a bound, and its last digits differ between identical solves
    (seen: 7.8e-16 on bit-identical QPs, then 5e-3 N m after 40 saturated steps of
    nmpc_std): the exact point depends on the QP alone. Only on the steps that leave the
    box (the others are Cholesky's)."""
    width = np.maximum(hi - lo, 1e-300)
    scale = max(1.0, float(np.max(np.abs(g))), float(np.max(np.abs(np.diag(H)))))
    tol = 1e-9 * scale
    pushed_hi = pushed_lo = np.zeros(len(x), bool)
    if z is not None and len(z) == len(x):
        pushed_hi, pushed_lo = z > 1e-7 * scale, z < -1e-7 * scale
    for near in (1e-6, 1e-4):  # how near a bound counts as on it, in box widths
        at_lo = (x - lo <= near * width) | pushed_lo
        at_hi = ((hi - x <= near * width) | pushed_hi) & ~at_lo
        free = ~(at_lo | at_hi)
        xa = np.where(at_lo, lo, np.where(at_hi, hi, x))
        if free.any():
            try:
                xa[free] = np.linalg.solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, ~free)] @ xa[~free]))
            except np.linalg.LinAlgError:
                return False
        grad = H @ xa + g
        if (np.all(xa >= lo - 1e-12 * width) and np.all(xa <= hi + 1e-12 * width)
                and np.all(grad[at_lo] >= -tol) and np.all(grad[at_hi] <= tol)):
            np.clip(xa, lo, hi, out=x)
            return True
    return False
