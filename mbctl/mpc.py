"""Stages 3-5: velocity form, prediction, cost and constraints; the controller's step.

    x(k) = [dx_d(k); y(k)],  x(k+1) = A x(k) + B du(k),  y(k) = C x(k)         (eq. 4-5)
    Y = F x(k) + Phi dU,  J = (r_J - Y)' W_y (r_J - Y) + dU' W_du dU            (eq. 6-7)
    u_min <= u(k-1) + sum_{j<=i} du(k+j) <= u_max,  i = 0 .. Nc-1                (eq. 8)

The QP in dU is  min 1/2 dU' H dU + g' dU  with H = Phi' W_y Phi + W_du and
g = -Phi' W_y (r_J - F x) = -(G_z z - G_x x), since r_J = N z (see ``references``).
H, G_z, G_x and the constraint matrix depend only on the model, so they are built once;
each step updates only the vectors g, l, u of the QP (:class:`mbctl.qp.MPCQP`, which owns
the box and band rows, the scaling and the solver), warm-started from the previous result.

Exact fast path: when only the input box is present, the unconstrained minimiser
dU* = K_z z - K_x x is computed first. If it satisfies the box it *is* the QP's solution
(the problem is strictly convex), and the QP is skipped. Otherwise the QP solver solves it;
a failed solve falls back to the unconstrained optimum clipped to the box.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mbctl.costs import Prediction, channel_weights, cost_terms
from mbctl.errors import ConfigError
from mbctl.feedback import Gains, LinearFeedback
from mbctl.kernels_layout import MPCLayout
from mbctl.linear import LinearModel, linearize
from mbctl.qp import SOLVERS, BandRows, MPCQP, SolverSettings
from mbctl.references import ReferenceModel
from mbctl.velocity import VelocityForm, predict_rows

__all__ = ["BandConfig", "FALLBACK", "FAST_PATH", "MPCConfig", "MPCController", "Prediction", "QP_SOLVED",
           "Segment", "StepLog", "VelocityForm", "predict_rows"]

# Per-step outcome codes in ``MPCController.status``
FAST_PATH, QP_SOLVED, FALLBACK = 0, 1, 2


@dataclass(frozen=True)
class MPCConfig:
    """Tuning of the velocity-form MPC (paper Table 1 by default).

    Np: prediction horizon [samples]. Nc: control horizon [samples], 1 <= Nc <= Np.
    Q, R, S: weights on the tracking error [1/m^2], the input increment [1/(N m)^2] and
        the terminal error [1/m^2]; a number, or a list with one value per output/input.
    u_max, u_min: torque bounds [N m]; default the URDF effort limit, and -u_max.
    fast_path: skip the QP when the unconstrained optimum already meets the input box.
    warm_start: start each ProxSuite solve from the previous step's solution
        (WARM_START_WITH_PREVIOUS_RESULT); false solves each step from scratch. Measured
        on the saturating input-box QP (Nc = 3): 4.1 iterations against 9.5. The band QP
        of bench2 has its own setting (bench2.warm_start).
    eps_abs: the QP solver's absolute tolerance on the scaled problem (H normalised to 1).
    max_iter: the QP solver's iteration limit per solve.
    solver: the QP solver (see :mod:`mbctl.qp`): "proxsuite" (the default), or, with the
        optional extra ``mbctl[solvers]``, "piqp" or "daqp". Measured on bench2's soft-band
        QP (Nc = 10, 220 band rows) and on the saturating box QP, PIQP and DAQP are several
        times faster than ProxSuite (``benchmarks/run.py``: bench2.mbctl_vs_fastest,
        box.mbctl_vs_daqp).
    output: how the controller measures y(k): "kinematic" (forward kinematics of the
        encoder angles, or of the estimated angles when a state estimator is used) or
        "linear" (y0 + Cd x_d).
    passive_weight: weight on the passive joints' predicted speeds over the horizon
        [1/(rad/s)^2] (beyond the paper; 0 keeps the paper's tip-only cost): a number, or
        one value per passive joint. The speed is dq_p(k+i) / Ts, the passive rows of the
        velocity-form state, with a zero reference: a damping term for the modes that the
        tip hardly sees.
    passive_rest_weight: an extra weight on the same passive speeds, only at the predicted
        steps that fall in the plan's final rest, after the end of the move [1/(rad/s)^2]
        (beyond the paper; 0 keeps the paper's cost): a number, or one value per passive
        joint. The move's passive motion (the quasi-static deflection it needs) is left to
        passive_weight; this term asks the arm to arrive at rest with the passive joints
        still. The plan is known in advance (like the relinearised model's poses), so the
        gains of every step are tabulated before the run, per segment of
        relinearize_every steps (every step when relinearize_every = 0, the model then
        staying the fixed one at q0).
    passive_rest_angle_weight: a weight on the passive joints' predicted angles, at the
        same rest steps, about their static balance at the plan's final pose [1/rad^2]
        (beyond the paper; 0 keeps the paper's cost): a number, or one value per passive
        joint. The angle q_p(k+i) = q_p(k) + the predicted increments, so the optimum gets
        a term -K_o (q_p(k) - q_p,rest) on the measured (or estimated) passive angles.
        Unlike a speed weight, which an optimum can meet by slowing a mode's oscillation
        down, it asks for a smaller amplitude. Tabulated like passive_rest_weight.
    passive_angle_weight: a weight on the passive joints' predicted angles over the whole
        horizon (rows i = 1 .. Np), about the linearisation pose's passive angles (the
        segment's planned pose when relinearize_every > 0) [1/rad^2] (beyond the paper; 0
        keeps the paper's cost): a number, or one value per passive joint. A regulation
        term on the passive state, like LQR's for balancing an upright acrobot or cart-pole;
        the optimum gets a term -K_o (q_p(k) - q_p,lin).
    relinearize_every: steps between relinearisations of the prediction model along the
        planned trajectory [-] (beyond the paper; 0 keeps the paper's fixed model at q0).
        Segment j uses the arm linearised (Pinocchio RNEA derivatives) at the planned pose
        of step j * relinearize_every + Np // 2, the passive joints in static balance; its
        gains and QP matrices are tabulated before the run, so a step only looks them up.
        The velocity-form state (increments and the measured output) needs no change of
        operating point.
    """

    Np: int = 110
    Nc: int = 1
    Q: float | list = 1.0
    R: float | list = 1.0
    S: float | list = 1.0
    u_max: float | list | None = None
    u_min: float | list | None = None
    fast_path: bool = True
    warm_start: bool = True
    eps_abs: float = 1e-10
    max_iter: int = 1000
    output: str = "kinematic"
    passive_weight: float | list = 0.0
    passive_rest_weight: float | list = 0.0
    passive_rest_angle_weight: float | list = 0.0
    passive_angle_weight: float | list = 0.0
    relinearize_every: int = 0
    solver: str = "proxsuite"

    def __post_init__(self):
        if not isinstance(self.relinearize_every, int) or isinstance(self.relinearize_every, bool) \
                or self.relinearize_every < 0:
            raise ConfigError(f"mpc.relinearize_every = {self.relinearize_every!r}; expected an integer >= 0 "
                              "(0: the fixed model at q0)")
        for key in ("Np", "Nc", "max_iter"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"mpc.{key} = {value!r}; expected an integer >= 1")
        if self.Nc > self.Np:
            raise ConfigError(f"mpc.Nc = {self.Nc} exceeds mpc.Np = {self.Np}; expected Nc <= Np")
        for key in ("Q", "S", "passive_weight", "passive_rest_weight", "passive_rest_angle_weight",
                    "passive_angle_weight"):
            if np.any(np.asarray(getattr(self, key), float) < 0):
                raise ConfigError(f"mpc.{key} = {getattr(self, key)}; expected weights >= 0")
        if np.any(np.asarray(self.R, float) <= 0):
            raise ConfigError(f"mpc.R = {self.R}; expected weights > 0 (the QP must be strictly convex)")
        if self.output not in ("kinematic", "linear"):
            raise ConfigError(f"mpc.output = {self.output!r}; expected 'kinematic' or 'linear'")
        if not self.eps_abs > 0:
            raise ConfigError(f"mpc.eps_abs = {self.eps_abs}; expected > 0")
        if self.solver not in SOLVERS:
            raise ConfigError(f"mpc.solver = {self.solver!r}; expected one of {', '.join(SOLVERS.names())}")


@dataclass(frozen=True)
class BandConfig:
    """Benchmark 2: the soft output-error band |r_i - y(k+i|k)| <= band over the horizon.

    band: half-width of the admissible error band [m] (paper: 16.88 mm).
    first_step, last_step, stride: the horizon steps i (1-based) that carry band rows:
        first_step, first_step + stride, ... up to last_step (0 means Np).
    reference: what the band is around: "held" (the controller's own r_J, i.e. r(k) for
        standard MPC: the paper's literal Benchmark 2) or "plan" (the planned trajectory
        r(k+i): a time-varying output constraint, known in advance).
    slack: "single" (one slack for every row) or "per_row" (one slack per band row).
    penalty: exact (L1) penalty on each slack [scaled cost per metre]; the QP cost is
        normalised by max diag(H), and a penalty above the largest band multiplier makes
        the soft band exact whenever it is feasible.
    slack_weight: small quadratic weight on the slacks, which keeps the QP strictly convex.
    warm_start: start each solve from the previous result. Off by default: on this QP it
        was measured to need more iterations (mean 57 against 19 over 1 s of the paper's
        study) and to fail more often (26 fallbacks against 2) than a start from scratch.

    The defaults are the tuning that reproduces the paper's Figure 4 qualitatively (less
    error than std at a far higher torque); the literal reading (reference = "held",
    first_step = 1) loses stability on the nonlinear plant. See docs/results.md.
    """

    band: float = 0.01688
    first_step: int = 60
    last_step: int = 0
    stride: int = 1
    reference: str = "plan"
    slack: str = "single"
    penalty: float = 100.0
    slack_weight: float = 1e-6
    warm_start: bool = False

    def __post_init__(self):
        if not self.band > 0:
            raise ConfigError(f"bench2.band = {self.band} m; expected > 0")
        if self.first_step < 1 or self.last_step < 0 or self.stride < 1:
            raise ConfigError("bench2.first_step and bench2.stride must be >= 1, bench2.last_step >= 0")
        if self.penalty <= 0 or self.slack_weight <= 0:
            raise ConfigError("bench2.penalty and bench2.slack_weight must be > 0")
        if self.reference not in ("held", "plan"):
            raise ConfigError(f"bench2.reference = {self.reference!r}; expected 'held' or 'plan'")
        if self.slack not in ("single", "per_row"):
            raise ConfigError(f"bench2.slack = {self.slack!r}; expected 'single' or 'per_row'")


_weights = channel_weights


@dataclass(frozen=True)
class Segment:
    """The law of one segment of a scheduled controller (see ``MPCConfig.relinearize_every``):
    its linear model, the gains of dU* = K_z z - K_x x - K_o o and the QP's H, G_x, G_z and
    G_o (unscaled), with o = q[offset_joints] - o_ref (the angle terms' offsets)."""

    lm: LinearModel
    K_x: np.ndarray
    K_z: np.ndarray
    H: np.ndarray
    G_x: np.ndarray
    G_z: np.ndarray
    K_o: np.ndarray
    G_o: np.ndarray
    o_ref: np.ndarray


@dataclass
class StepLog:
    """What the controller did at each step (preallocated)."""

    solve_us: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    slack: np.ndarray
    band_active: np.ndarray
    # Every ``horizon_every`` steps: the horizon as the controller saw it at step k.
    horizon_every: int = 0
    horizon_ref: np.ndarray | None = None  # r_J(k), (snapshots, Np * n_out) [m]
    horizon_pred: np.ndarray | None = None  # Y = F x + Phi dU, (snapshots, Np * n_out) [m]

    def truncated(self, n: int) -> "StepLog":
        """The first ``n`` steps (a run that ended early)."""
        snaps = (n + self.horizon_every - 1) // self.horizon_every if self.horizon_every > 0 else 0
        return StepLog(
            solve_us=self.solve_us[:n], iterations=self.iterations[:n], status=self.status[:n],
            slack=self.slack[:n], band_active=self.band_active[:n], horizon_every=self.horizon_every,
            horizon_ref=None if self.horizon_ref is None else self.horizon_ref[:snaps],
            horizon_pred=None if self.horizon_pred is None else self.horizon_pred[:snaps],
        )

    @classmethod
    def empty(cls, n: int, horizon_every: int = 0, horizon_size: int = 0) -> "StepLog":
        snaps = (n + horizon_every - 1) // horizon_every if horizon_every > 0 else 0
        return cls(
            solve_us=np.zeros(n),
            iterations=np.zeros(n, dtype=np.int32),
            status=np.zeros(n, dtype=np.int8),
            slack=np.zeros(n),
            band_active=np.zeros(n, dtype=bool),
            horizon_every=horizon_every,
            horizon_ref=np.zeros((snaps, horizon_size)),
            horizon_pred=np.zeros((snaps, horizon_size)),
        )


class MPCController:
    """The velocity-form MPC shared by every registered MPC controller.

    The reference model (std, erd, preview, ...) and the optional output band are the
    only things that differ between controllers; the step is the same (template method).
    The controller turns the measurement into x(k), runs the fast path, the QP
    (``self.qp``, an :class:`mbctl.qp.MPCQP`) and the fallback, and accumulates u.

    For the closed-loop analysis (:mod:`mbctl.analysis`) it implements the linear-feedback
    contract, :meth:`linear_feedback` (:mod:`mbctl.feedback`).
    """

    name = "mpc"

    def __init__(
        self,
        lm: LinearModel,
        reference: ReferenceModel,
        config: MPCConfig,
        band: BandConfig | None = None,
        band_reference: ReferenceModel | None = None,
        estimator=None,
        terms: list | None = None,
    ):
        """band_reference: the reference model the band is drawn around (default: the
        controller's own); it must lift to r_J like ``reference`` (n_out Np rows).
        estimator: an object with reset(q_meas) and update(q_meas, u_prev) -> x_d, e.g. a
        :class:`mbctl.estimators.KalmanEstimator`; None uses the sensors' estimate.
        terms: the cost terms (:mod:`mbctl.costs`); default those of ``config`` (no plugin's)."""
        self.lm, self.reference, self.config, self.band = lm, reference, config, band
        self.band_reference = band_reference
        self.estimator = estimator  # None: use the sensors' angles and speed estimate
        self._k = 0
        robot = lm.robot
        if reference.Np != config.Np or reference.n_out != lm.n_out:
            raise ConfigError(
                f"reference model has Np = {reference.Np}, n_out = {reference.n_out}; the "
                f"controller expects Np = {config.Np}, n_out = {lm.n_out}"
            )
        self.vf = VelocityForm(lm)
        self.terms = cost_terms(config) if terms is None else list(terms)
        self.pred = Prediction(self.vf, config, terms=self.terms)
        n, n_in, n_out = lm.n, lm.n_in, lm.n_out
        Np, Nc = config.Np, config.Nc
        self.n, self.n_in, self.n_out = n, n_in, n_out
        nU = n_in * Nc
        self.nU = nU
        u_max = _weights(robot.effort_limit if config.u_max is None else config.u_max, n_in, "u_max")
        u_min = -u_max if config.u_min is None else _weights(config.u_min, n_in, "u_min")
        if np.any(u_min >= u_max):
            raise ConfigError(f"mpc.u_min = {u_min.tolist()} must be below mpc.u_max = {u_max.tolist()}")
        self.u_max, self.u_min = u_max, u_min

        # -- constant matrices (built once) ------------------------------------------
        pred = self.pred
        self.G_z = pred.G_r @ reference.N  # g = -(G_z z - G_x x), G_r = Phi' W_y
        self.G_x = pred.HxF  # the terms' sum: Phi' W_y F (+ the passive terms')
        Hinv = np.linalg.inv(pred.H)
        self.K_z = Hinv @ self.G_z  # unconstrained optimum dU* = K_z z - K_x x
        self.K_x = Hinv @ self.G_x
        # The reference state z(k) of every step is known before the run, so its part of
        # the optimum and of the gradient is tabulated once: per step only x changes.
        #   dU*(k) = K_z z(k) - K_x x(k);   g(k) = (G_x x(k) - G_z z(k)) / scale
        self._neg_K_x = np.ascontiguousarray(-self.K_x)
        self._KzZ = np.ascontiguousarray(reference.Z @ self.K_z.T)
        GzZ = -(reference.Z @ self.G_z.T)
        # Beyond the paper: a prediction model relinearised along the plan, as tables of
        # gains per segment (the per-step tables then hold each step's segment).
        self._every = config.relinearize_every
        self._rest_weighted = any(t.scheduled for t in self.terms)
        # an angle term's offset o(k) = q(k)[offset_joints] - o_ref: dU* gets -K_o o(k)
        self._offset = any(t.offset for t in self.terms)
        self.K_o = Hinv @ pred.G_o  # the optimum's gain on o(k) (no column without an angle term)
        self.offset_joints = pred.offset_joints
        if self._rest_weighted and not self._every:
            self._every = 1  # the rest weight's gains change every step; the model stays at q0
        self.schedule: list[Segment] = []  # per distinct segment of a scheduled controller
        if self._every:
            if band is not None:
                raise ConfigError("mpc.relinearize_every and mpc.passive_rest_weight are not supported with "
                                  "bench2's output band; set them to 0")
            GzZ = self._tabulate_schedule(reference, config)
        if self._offset and band is not None:
            raise ConfigError("mpc.passive_angle_weight and mpc.passive_rest_angle_weight are not supported "
                              "with bench2's output band; set them to 0")
        self._u_max_rep = np.tile(u_max, Nc)
        self._u_min_rep = np.tile(u_min, Nc)
        self._u_max_1, self._u_min_1 = float(u_max[0]), float(u_min[0])  # (one input)
        self._L = np.kron(np.tril(np.ones((Nc, Nc))), np.eye(n_in))  # cumulative sums of du

        band_rows = None
        if band is not None:
            last = band.last_step or Np
            if not band.first_step <= last <= Np:
                raise ConfigError(
                    f"bench2 band steps {band.first_step}..{last} are outside the horizon 1..{Np}"
                )
            steps = np.arange(band.first_step - 1, last, band.stride)
            sel = (steps[:, None] * n_out + np.arange(n_out)[None, :]).ravel()
            band_ref = band_reference or reference
            band_rows = BandRows(
                rows=sel, Phi=pred.Phi[sel], F=pred.F[sel], NZ=band_ref.Z @ band_ref.N[sel].T,
                band=band.band, slack=band.slack, penalty=band.penalty, slack_weight=band.slack_weight,
            )
        warm = band.warm_start if band is not None else config.warm_start
        solver = SolverSettings(config.solver, config.eps_abs, config.max_iter, warm)
        self.qp = MPCQP(pred.H, self.G_x, GzZ, u_min, u_max, Nc, band_rows, solver)
        if self._every:
            self.qp.schedule(self._seg_of, self._every, [s.H for s in self.schedule], [s.G_x for s in self.schedule])
        self.scale = self.qp.scale

        # -- per-step buffers (no allocation inside step) ------------------------------
        # the step's vectors are views of one buffer, which the compiled kernels take as
        # one argument (mbctl.kernels; see mbctl.kernels_layout.MPCLayout)
        L = MPCLayout(n, n_in, nU, self.vf.n_aug)
        B = self._B = L.buffer()
        self._xd = B[L.xd : L.xd + 2 * n]
        self._q_hat = np.zeros(n)
        self._xd_prev = B[L.xd_prev : L.xd_prev + 2 * n]
        self.x = B[L.x : L.x + L.n_aug]
        self.dU = B[L.dU : L.dU + nU]
        self._cum = np.zeros(nU)
        self.u = B[L.u : L.u + n_in]
        self.u_prev = B[L.u_prev : L.u_prev + n_in]
        B[L.u_min : L.u_min + n_in] = u_min
        B[L.u_max : L.u_max + n_in] = u_max
        self._q0 = B[L.q0 : L.q0 + n]
        self._q0[:] = lm.q0
        self._Cq = lm.Cd[:, :n].copy()
        self._y0 = lm.y0
        self._data = robot.new_data()
        self._always_qp = band is not None or not config.fast_path
        self._y_out = self.x[2 * n : 2 * n + n_out]  # y(k) is written straight into x
        self._robot = robot
        self._lo_rep = np.zeros(nU)
        self.log = StepLog.empty(0)
        self._horizon_every = 0
        self._perf = time.perf_counter_ns
        # fixed views for the step (a slice costs per call otherwise)
        self._xd_q, self._xd_v, self._x_d = self._xd[:n], self._xd[n:], self.x[: 2 * n]
        self._dU_first = self.dU[:n_in]
        # -K_x x of a step: numpy adds in place on a one-element array (the paper's dU) at
        # three times the cost of adding into another array
        self._neg_K_x_x = np.zeros(nU)
        n_o = self.offset_joints.size
        self._o = np.zeros(n_o)  # o(k) = q(k)[offset_joints] - o_ref
        self._q_o = np.zeros(n_o)
        self._Ko_o = np.zeros(nU)  # -K_o o(k) of a step
        self._G_o_o = np.zeros(nU)  # its gradient term in the QP (qp.extra_g)
        if not self.schedule:  # one law: the offset's tables hold one segment
            self._seg_list = [0]
            self._neg_K_o_views = (np.ascontiguousarray(-self.K_o),)
            self._G_o_views = (np.ascontiguousarray(pred.G_o),)
            self._o_ref_views = (np.ascontiguousarray(pred.offset_ref),)

    def _tabulate_schedule(self, reference: ReferenceModel, config: MPCConfig) -> np.ndarray:
        """Gains of every segment of relinearize_every steps (see MPCConfig); fills the
        per-step feedforward table and returns the QP's per-step -G_z z(k) (unscaled)."""
        every, Np, lm = self._every, config.Np, self.lm
        robot = lm.robot
        relin = config.relinearize_every > 0
        n_seg = reference.n_steps // every + 1
        by_target: dict = {}
        seg_of: list = []
        q = lm.q0
        rest_start = self.rest_start(reference) if self._rest_weighted else None
        # the arm's static balance at the plan's final pose (the model's arm)
        self.q_final = robot.pose_for_output(reference.r[-1], lm.q0)
        for j in range(n_seg):
            target = reference.r[min(j * every + Np // 2, reference.r.shape[0] - 1)] if relin else lm.y0
            # the segment's first step k = j * every: horizon row i predicts step k + i + 1
            rest_from = None if rest_start is None else int(np.clip(rest_start - j * every - 1, 0, Np))
            key = (tuple(np.round(np.atleast_1d(target), 12)), rest_from)
            if key not in by_target:
                if relin:
                    q = robot.pose_for_output(target, q)
                    lm_j = linearize(robot, q, lm.ts)
                else:
                    lm_j = lm
                pred_j = Prediction(VelocityForm(lm_j), config, rest_from, terms=self.terms, q_lin=lm_j.q0,
                                    q_final=self.q_final)
                G_z = pred_j.G_r @ reference.N
                Hinv = np.linalg.inv(pred_j.H)
                by_target[key] = len(self.schedule)
                self.schedule.append(Segment(lm_j, Hinv @ pred_j.HxF, Hinv @ G_z, pred_j.H, pred_j.HxF, G_z,
                                             Hinv @ pred_j.G_o, pred_j.G_o, pred_j.offset_ref))
            seg_of.append(by_target[key])
        self._seg_of = np.array(seg_of)
        self._neg_K_x_tab = np.ascontiguousarray(np.stack([-s.K_x for s in self.schedule]))
        # fixed views and a plain list, so a step picks its gains without allocating
        self._neg_K_x_views = tuple(self._neg_K_x_tab[i] for i in range(len(self.schedule)))
        self._seg_list = [int(i) for i in seg_of]
        self._neg_K_o_views = tuple(np.ascontiguousarray(-s.K_o) for s in self.schedule)
        self._G_o_views = tuple(np.ascontiguousarray(s.G_o) for s in self.schedule)
        self._o_ref_views = tuple(np.ascontiguousarray(s.o_ref) for s in self.schedule)
        GzZ = np.empty((reference.Z.shape[0], self.nU))
        for j, i in enumerate(seg_of):  # the reference's part, per step, with its segment's gains
            rows = slice(j * every, min((j + 1) * every, reference.Z.shape[0]))
            seg = self.schedule[i]
            self._KzZ[rows] = reference.Z[rows] @ seg.K_z.T
            GzZ[rows] = -(reference.Z[rows] @ seg.G_z.T)
        return GzZ

    @staticmethod
    def rest_start(reference: ReferenceModel) -> int:
        """The first step of the plan's final rest: r(k) equals the final value for every
        k >= it (the plan is sampled past the run's end, so the rest is always seen)."""
        r = reference.r.reshape(reference.r.shape[0], -1)
        moving = np.flatnonzero(np.any(np.abs(r - r[-1]) > 1e-12, axis=1))
        return int(moving[-1]) + 1 if moving.size else 0

    def linear_feedback(self) -> LinearFeedback:
        """The controller's law with the input box inactive (:mod:`mbctl.feedback`): the
        gains at the model's q0, and those of every distinct segment of a schedule (a
        relinearised model, a rest term's per-step gains)."""
        joints = tuple(self.offset_joints.tolist())
        frozen = tuple(Gains(s.lm, s.K_x, s.K_o, joints) for s in self.schedule)
        return LinearFeedback(Gains(self.lm, self.K_x, self.K_o, joints), u_max=self.u_max,
                              estimator=self.estimator, Np=self.config.Np, frozen=frozen)

    # ---------------------------------------------------------------------------- API
    def reset(
        self,
        q_meas: np.ndarray,
        v_est: np.ndarray,
        u_prev: np.ndarray | None = None,
        n_steps: int = 0,
        horizon_every: int = 0,
    ):
        """Start from a measured state at rest; ``u_prev`` is u(-1) [N m].

        n_steps: steps to log. horizon_every: keep the horizon (r_J and the predicted
        output) every this many steps, for the recording; 0 keeps none.
        """
        np.subtract(q_meas, self._q0, out=self._xd_prev[: self.n])
        self._xd_prev[self.n :] = v_est
        if self.estimator is not None:
            self.estimator.reset(q_meas)
        self.u_prev[:] = self.lm.u0 if u_prev is None else u_prev
        self.log = StepLog.empty(n_steps, horizon_every, self.n_out * self.config.Np)
        self._horizon_every = horizon_every
        self.dU[:] = 0.0
        self.qp.reset()  # a fresh problem and warm start for every run

    def measure_output(self, q_meas: np.ndarray) -> np.ndarray:
        """y(k) [m] from the encoder angles, written into the state x(k)."""
        y = self._y_out
        if self.config.output == "linear":
            np.dot(self._Cq, self._xd[: self.n], out=y)
            y += self._y0
        else:
            self._robot.outputs(q_meas, self._data, y)
        return y

    def step(self, k: int, q_meas: np.ndarray, v_est: np.ndarray) -> np.ndarray:
        """One control period: measurements in, torque command u(k) [N m] out."""
        x, dU = self.x, self.dU
        # x(k) = [x_d(k) - x_d(k-1); y(k)]  (eq. 4-5)
        xd = self._xd
        if self.estimator is None:  # the sensors' angles and filtered derivative
            np.subtract(q_meas, self._q0, out=self._xd_q)
            self._xd_v[:] = v_est
            q_out = q_meas
        else:  # a model-based estimate from the angles and the last command
            xd[:] = self.estimator.update(q_meas, self.u_prev)
            q_out = np.add(self._xd_q, self._q0, out=self._q_hat)
        np.subtract(xd, self._xd_prev, out=self._x_d)
        self._xd_prev[:] = xd
        self.measure_output(q_out)
        self._k = k

        t0 = self._perf()
        neg_K_x = self._neg_K_x if not self._every else self._neg_K_x_views[self._seg_list[k // self._every]]
        np.dot(neg_K_x, x, out=self._neg_K_x_x)  # unconstrained optimum dU* = K_z z - K_x x
        np.add(self._neg_K_x_x, self._KzZ[k], out=dU)
        if self._offset:  # - K_o o(k), the angle terms (o = q[offset_joints] - o_ref)
            seg = self._seg_list[k // self._every] if self._every else 0
            o = self._o
            np.take(q_out, self.offset_joints, out=self._q_o)
            np.subtract(self._q_o, self._o_ref_views[seg], out=o)
            np.dot(self._neg_K_o_views[seg], o, out=self._Ko_o)
            dU += self._Ko_o
            np.dot(self._G_o_views[seg], o, out=self._G_o_o)
            self.qp.extra_g = self._G_o_o
        status, iters, slack, active = FAST_PATH, 0, 0.0, False
        if self._always_qp or not self._box_ok(dU):
            status, iters, slack, active = self._solve_qp(k)
        t1 = self._perf()

        np.add(self.u_prev, self._dU_first, out=self.u)
        self.u_prev[:] = self.u
        log = self.log
        if k < log.status.size:
            log.solve_us[k] = (t1 - t0) * 1e-3
            log.iterations[k] = iters
            log.status[k] = status
            log.slack[k] = slack
            log.band_active[k] = active
            if self._horizon_every and k % self._horizon_every == 0:
                self._snapshot(k // self._horizon_every)
        return self.u

    def compiled_step(self):
        """``step`` with its arithmetic in compiled calls (:mod:`mbctl.kernels`): the
        velocity-form state, the unconstrained optimum and its box test; the output's
        kinematics stay Pinocchio's and a step whose optimum leaves the box solves the QP
        as :meth:`step` does. The same numbers to round-off. Plain :meth:`step` where
        the kernels do not apply (a model-based estimator, an angle term's offset)."""
        if self.estimator is not None or self._offset:
            return self.step
        from mbctl.kernels import mpc_fast, mpc_optimum, mpc_state  # lazy: numba, ~0.5 s to import with the cached kernels

        B, u, KzZ = self._B, self.u, self._KzZ
        measure_output, perf = self.measure_output, self._perf
        always_qp = self._always_qp
        qp = self.qp
        prepare = None
        if always_qp and not self._every and not qp._every:
            from mbctl.kernels import mpc_qp_prepare as prepare  # lazy: numba, ~0.5 s to import with the cached kernels

            F_s, NZ_s = qp.compiled_band_rows()
            qp_args = (qp._G_x_s, F_s, qp._GzZ_s, NZ_s, qp._P)
        solve_qp = self._compiled_solve_qp(updated=prepare is not None)
        every = self._every
        neg_K_x = self._neg_K_x
        views, segs = (self._neg_K_x_views, self._seg_list) if every else ((), [])
        log = self.log
        status_log, us_log, it_log, slack_log, band_log = log.status, log.solve_us, log.iterations, log.slack, log.band_active
        n_log, horizon_every, snapshot = status_log.size, self._horizon_every, self._snapshot

        def step(k, q_meas, v_est):
            mpc_state(q_meas, v_est, B)
            measure_output(q_meas)
            self._k = k
            t0 = perf()
            if always_qp:
                if prepare is not None:  # the optimum and the QP's vectors in one call
                    prepare(neg_K_x, KzZ, k, B, *qp_args)
                else:
                    mpc_optimum(views[segs[k // every]] if every else neg_K_x, KzZ, k, B)
            if not always_qp and mpc_fast(views[segs[k // every]] if every else neg_K_x, KzZ, k, B):
                t1 = perf()
                status, iters, slack, active = FAST_PATH, 0, 0.0, False
            else:  # u(k) too: the fast path's kernel and solve_qp write it
                status, iters, slack, active = solve_qp(k)
                t1 = perf()
            if k < n_log:
                us_log[k] = (t1 - t0) * 1e-3
                it_log[k] = iters
                status_log[k] = status
                slack_log[k] = slack
                band_log[k] = active
                if horizon_every and k % horizon_every == 0:
                    snapshot(k // horizon_every)
            return u

        return step

    def _compiled_solve_qp(self, updated: bool = False):
        """:meth:`_solve_qp` and the step's u(k) = u(k-1) + dU_0, with the QP's update, the
        copy of its solution, the slack and the band test compiled; ``updated``: the step
        has written the QP's vectors already (mbctl.kernels.mpc_qp_prepare)."""
        qp, clip, u, dU_first = self.qp, self._clip_to_box, self.u, self._dU_first
        update, accept, x, u_prev = qp.compiled_update(), qp.compiled_accept(self._B), self.x, self.u_prev

        def solve_qp(k):
            if not updated:
                update(k, x, u_prev)
            if not qp.solve():
                clip()  # the fallback: the unconstrained optimum (already in dU), clipped to the box
                np.add(u_prev, dU_first, out=u)
                u_prev[:] = u
                return FALLBACK, qp.iterations, 0.0, False
            slack, active = accept(qp.solver.x)
            return QP_SOLVED, qp.iterations, slack, active

        return solve_qp

    def _snapshot(self, j: int) -> None:
        """Store r_J(k) and the predicted output Y = F x + Phi dU over the horizon."""
        log = self.log
        np.dot(self.reference.N, self.reference.state(self._k), out=log.horizon_ref[j])
        np.dot(self.pred.F, self.x, out=log.horizon_pred[j])
        log.horizon_pred[j] += self.pred.Phi @ self.dU

    # ---------------------------------------------------------------------- internals
    def _box_ok(self, dU: np.ndarray) -> bool:
        """u_min <= u(k-1) + cumsum(dU) <= u_max over the control horizon (eq. 8)."""
        if self.nU == 1:  # the paper's case: one scalar test
            u = self.u_prev[0] + dU[0]
            return self._u_min_rep[0] <= u <= self._u_max_rep[0]
        cum = self._cum
        np.dot(self._L, dU, out=cum)
        if self.n_in == 1:  # one input: the same sums and tests, on Python floats
            up, lo, hi = float(self.u_prev[0]), self._u_min_1, self._u_max_1
            for c in cum.tolist():
                if not lo <= c + up <= hi:  # NaN fails too
                    return False
            return True
        cum += self._u_prev_rep()
        return bool(np.all(cum <= self._u_max_rep) and np.all(cum >= self._u_min_rep))

    def _u_prev_rep(self) -> np.ndarray:
        """u(k-1) repeated over the control horizon (a reused buffer)."""
        rep = self._lo_rep
        rep.reshape(self.config.Nc, self.n_in)[:] = self.u_prev
        return rep

    def _solve_qp(self, k: int):
        qp = self.qp
        qp.update(k, self.x, self.u_prev)
        if not qp.solve():
            # Fallback: the unconstrained optimum (already in dU), clipped to the box.
            self._clip_to_box()
            return FALLBACK, qp.iterations, 0.0, False
        self.dU[:] = qp.dU
        if self.band is None:  # no band: no slack, no band row
            return QP_SOLVED, qp.iterations, 0.0, False
        return QP_SOLVED, qp.iterations, qp.slack(), qp.band_active()

    def _clip_to_box(self) -> None:
        n_in = self.n_in
        acc = self.u_prev.copy()
        for j in range(self.config.Nc):
            seg = slice(j * n_in, (j + 1) * n_in)
            target = np.clip(acc + self.dU[seg], self.u_min, self.u_max)
            self.dU[seg] = target - acc
            acc = target
