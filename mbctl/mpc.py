"""Stages 3-5: the MPC's settings and the controller's step.

The stages it rests on live in their own modules: the velocity form and its state
(:mod:`mbctl.velocity`), the cost as a sum of terms (:mod:`mbctl.costs`), the gains and
their schedule (:mod:`mbctl.law`), the QP (:mod:`mbctl.qp`) and the compiled step
(:mod:`mbctl.compiled`); their names used here are re-exported.

    x(k) = [dx_d(k); y(k)],  x(k+1) = A x(k) + B du(k),  y(k) = C x(k)         (eq. 4-5)
    Y = F x(k) + Phi dU,  J = (r_J - Y)' W_y (r_J - Y) + dU' W_du dU            (eq. 6-7)
    u_min <= u(k-1) + sum_{j<=i} du(k+j) <= u_max,  i = 0 .. Nc-1                (eq. 8)

The QP in dU is  min 1/2 dU' H dU + g' dU  with H = Phi' W_y Phi + W_du (+ the other cost
terms' blocks) and g = -Phi' W_y (r_J - F x) = -(G_z z - G_x x), since r_J = N z (see
``references``).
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

from mbctl import schema
from mbctl.costs import Prediction, channel_weights, cost_terms
from mbctl.errors import ConfigError
from mbctl.feedback import LinearFeedback
from mbctl.law import MPCLaw, Segment, rest_start
from mbctl.linear import LinearModel
from mbctl.qp import SOLVERS, BandRows, MPCQP, SolverSettings
from mbctl.references import ReferenceModel
from mbctl.velocity import VelocityForm, VelocityState, predict_rows

__all__ = ["BandConfig", "FALLBACK", "FAST_PATH", "MPCConfig", "MPCController", "Prediction", "QP_SOLVED",
           "Segment", "StepLog", "VelocityForm", "predict_rows"]

# Per-step outcome codes in ``MPCController.status``
FAST_PATH, QP_SOLVED, FALLBACK = 0, 1, 2


WEIGHTS = schema.at_least(0.0, noun="weights")


@dataclass(frozen=True)
@schema.bounded("mpc", Np=schema.at_least(1), Nc=schema.at_least(1), move_steps=schema.at_least(1),
                Q=WEIGHTS, R=schema.above(0.0, noun="weights"),
                S=WEIGHTS, eps_abs=schema.above(0.0), max_iter=schema.at_least(1), output=("kinematic", "linear"),
                passive_weight=WEIGHTS, passive_rest_weight=WEIGHTS, passive_rest_angle_weight=WEIGHTS,
                passive_angle_weight=WEIGHTS, relinearize_every=schema.at_least(0),
                feedforward=("none", "regulator"))
class MPCConfig:
    """Tuning of the velocity-form MPC (paper Table 1 by default).

    Np: prediction horizon [samples]. Nc: control horizon, the number of moves [-], 1 <= Nc <= Np.
    move_steps: samples each move's input is held [samples] (move blocking; beyond the
        paper): move j is applied at step k + j * move_steps, so the Nc moves span
        Nc * move_steps <= Np samples, the last held to the horizon's end; R weighs each
        move's increment, as the box bounds the input each move holds. 1 (the default, the
        paper's) gives Nc consecutive moves; only the first move is ever applied, so the law
        stays u(k) = u(k-1) + dU_0 and the closed-loop analysis is the same.
    Q, R, S: weights on the tracking error [1/m^2], the input increment [1/(N m)^2] and
        the terminal error [1/m^2]; a number, or a list with one value per output/input.
    u_max, u_min: torque bounds [N m]; default the URDF effort limit, and -u_max.
    fast_path: skip the QP when the unconstrained optimum already meets the input box.
    warm_start: start each ProxSuite solve from the previous step's solution
        (WARM_START_WITH_PREVIOUS_RESULT, its proximal parameter set back: see
        :class:`mbctl.qp.ProxSuiteSolver`); false solves each step from scratch. Measured
        on the saturating input-box QP (Nc = 3): 3.9 iterations against 10.1. The band QP
        of bench2 has its own setting (bench2.warm_start).
    eps_abs: the QP solver's absolute tolerance on the scaled problem (H normalised to 1).
    max_iter: the QP solver's iteration limit per solve.
    solver: the QP solver (see :mod:`mbctl.qp`): "auto" (the default: DAQP when the
        optional extra ``mbctl[solvers]`` is installed, with ProxSuite solving any step DAQP
        does not, else ProxSuite; the run's header says which), "proxsuite", or, with the
        extra, "piqp" or "daqp". Measured on bench2's soft-band QP (Nc = 10, 220 band rows)
        and on the saturating box QP, DAQP is several times faster than ProxSuite
        (``benchmarks/run.py``: bench2.mbctl_default_vs_fastest, box.mbctl_default_vs_daqp).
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
    feedforward: the reference's part of the law (beyond the paper): "none" (the default,
        the paper's) or "regulator". With "regulator", every cost term is measured from the
        reference's own motion instead of from rest: the regulator (Francis) equations of
        the velocity-form model and the reference model z(k+1) = A_z z(k), r(k) = C_z z(k)
        (erd's DMD model), Pi A_z = A Pi + B Gamma, C Pi = C_z, give the state x = Pi z
        and the increments du = Gamma z along which the model's output is the reference
        exactly; the moves' plan is dU_plan = P z (move j: the increments Gamma A_z^i z of
        the samples it holds, :func:`mbctl.law.regulator_plan`). The tip's target becomes
        F Pi z + Phi P z, R weighs dU - P z and the passive speeds are weighed about the
        reference's, so the optimum is dU* = P z - K_x (x - Pi z): H and K_x, and so the
        poles, the decay and the quantisation, are those of "none"; only the gain on z
        changes (G_z = G_x Pi + H P). The angle terms keep their fixed pose. The held
        reference (std: Gamma = 0) and the preview's window (no autonomous model) keep the
        paper's law. Measured on the hanging acrobot and the UR5, whose tips have lightly
        damped zeros: erd's RMS tip error 18.45 -> 1.84 mm and 5.95 -> 1.73 mm on the
        plant, the same designs (docs/arms.md).
    """

    Np: int = 110
    Nc: int = 1
    move_steps: int = 1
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
    solver: str = "auto"
    feedforward: str = "none"

    def __post_init__(self):  # the keys' ranges: @bounded above (the schema checks them)
        if self.Nc > self.Np:
            raise ConfigError(f"mpc.Nc = {self.Nc} exceeds mpc.Np = {self.Np}; expected Nc <= Np")
        if self.Nc * self.move_steps > self.Np:
            raise ConfigError(f"mpc.Nc = {self.Nc} moves of mpc.move_steps = {self.move_steps} samples span "
                              f"{self.Nc * self.move_steps} samples, beyond mpc.Np = {self.Np}; expected "
                              f"Nc * move_steps <= Np")
        if self.solver not in SOLVERS:
            raise ConfigError(f"mpc.solver = {self.solver!r}; expected one of {', '.join(SOLVERS.names())}")


@dataclass(frozen=True)
@schema.bounded("bench2", band=schema.above(0.0, unit="m"), first_step=schema.at_least(1),
                last_step=schema.at_least(0), stride=schema.at_least(1), reference=("held", "plan"),
                slack=("single", "per_row"), penalty=schema.above(0.0), slack_weight=schema.above(0.0))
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
    warm_start: start each solve from the previous result (ProxSuite: its proximal
        parameter mu_in set back at each step, and a solve that has not converged after 20
        iterations solved again from no initial guess, :class:`mbctl.qp.ProxSuiteSolver`;
        DAQP: the previous active set). Off by default: with DAQP (solver "auto" with the
        extra) a warm start costs on this QP (measured on bench2's window: 44 steps of 150
        handed to ProxSuite against 30, a mean solve of 4.0 ms against 2.9). With solver =
        "proxsuite" it pays: 0.68 of the mean iterations of a start from scratch with the
        band on every horizon step (Nc = 10, its own closed loop), 0.81 on erd's states
        (benchmarks/run.py, bench2.warm_vs_cold_iterations), 0.89 over paper_fig4's 2500
        steps, du within 7.5e-9 N m; with ProxSuite's mu carried from the previous solve (before)
        it took 4 times as many.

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


_weights = channel_weights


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
    band: float | None = None  # the output band's half-width [m] (bench2), None without one

    def truncated(self, n: int) -> "StepLog":
        """The first ``n`` steps (a run that ended early)."""
        snaps = (n + self.horizon_every - 1) // self.horizon_every if self.horizon_every > 0 else 0
        return StepLog(
            solve_us=self.solve_us[:n], iterations=self.iterations[:n], status=self.status[:n],
            slack=self.slack[:n], band_active=self.band_active[:n], horizon_every=self.horizon_every,
            horizon_ref=None if self.horizon_ref is None else self.horizon_ref[:snaps],
            horizon_pred=None if self.horizon_pred is None else self.horizon_pred[:snaps], band=self.band,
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
    Three parts: the law (``self.law``, :class:`mbctl.law.MPCLaw`: the gains and their
    schedule), the velocity-form state (``self.state``, :class:`mbctl.velocity.VelocityState`)
    and the QP (``self.qp``, :class:`mbctl.qp.MPCQP`). A step turns the measurement into
    x(k), takes the law's unconstrained optimum, solves the QP when it leaves the box (or
    always, with a band), falls back to the clipped optimum when the QP fails, and
    accumulates u. The compiled step is :func:`mbctl.compiled.controller_step`.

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
        if reference.Np != config.Np or reference.n_out != lm.n_out:
            raise ConfigError(
                f"reference model has Np = {reference.Np}, n_out = {reference.n_out}; the "
                f"controller expects Np = {config.Np}, n_out = {lm.n_out}"
            )
        n, n_in, n_out = lm.n, lm.n_in, lm.n_out
        Nc = config.Nc
        self.n, self.n_in, self.n_out = n, n_in, n_out
        self.nU = nU = n_in * Nc
        u_max = _weights(lm.robot.effort_limit if config.u_max is None else config.u_max, n_in, "u_max")
        u_min = -u_max if config.u_min is None else _weights(config.u_min, n_in, "u_min")
        if np.any(u_min >= u_max):
            raise ConfigError(f"mpc.u_min = {u_min.tolist()} must be below mpc.u_max = {u_max.tolist()}")
        self.u_max, self.u_min = u_max, u_min

        # -- the law: gains and schedule (built once) ---------------------------------
        self.terms = cost_terms(config) if terms is None else list(terms)
        law = self.law = MPCLaw(lm, reference, config, self.terms, banded=band is not None)
        self.vf, self.pred, self.schedule = law.vf, law.pred, law.schedule
        self.K_x, self.K_z, self.K_o, self.G_x, self.G_z = law.K_x, law.K_z, law.K_o, law.G_x, law.G_z
        self.offset_joints = law.offset_joints
        self._neg_K_x, self._KzZ, self._every, self._offset = law.neg_K_x, law.KzZ, law.every, law.offset

        # -- the QP (matrices once, vectors per step) ---------------------------------
        self._u_max_rep = np.tile(u_max, Nc)
        self._u_min_rep = np.tile(u_min, Nc)
        self._u_max_1, self._u_min_1 = float(u_max[0]), float(u_min[0])  # (one input)
        self._L = np.kron(np.tril(np.ones((Nc, Nc))), np.eye(n_in))  # cumulative sums of du
        warm = band.warm_start if band is not None else config.warm_start
        solver = SolverSettings(config.solver, config.eps_abs, config.max_iter, warm)
        self.qp = MPCQP(self.pred.H, self.G_x, law.GzZ, u_min, u_max, Nc, self._band_rows(), solver)
        if self._every:
            self.qp.schedule(law.seg_of, self._every, [s.H for s in self.schedule], [s.G_x for s in self.schedule])
        self.scale = self.qp.scale

        # -- the state and the per-step buffers (no allocation inside step) ------------
        # the step's vectors are views of one buffer, which the compiled kernels take as
        # one argument (mbctl.compiled; see mbctl.kernels_layout.MPCLayout)
        state = self.state = VelocityState(lm, nU, estimator, config.output)
        L, B = state.layout, state.B
        self._B, self.x = B, state.x
        self.dU = B[L.dU : L.dU + nU]
        self.u = B[L.u : L.u + n_in]
        self.u_prev = B[L.u_prev : L.u_prev + n_in]
        B[L.u_min : L.u_min + n_in] = u_min
        B[L.u_max : L.u_max + n_in] = u_max
        self._update_state, self.measure_output = state.update, state.measure_output
        self._cum = np.zeros(nU)
        self._always_qp = band is not None or not config.fast_path
        self._lo_rep = np.zeros(nU)
        self.log = StepLog.empty(0)
        self._horizon_every = 0
        self._perf = time.perf_counter_ns
        self._dU_first = self.dU[:n_in]
        # -K_x x of a step: numpy adds in place on a one-element array (the paper's dU) at
        # three times the cost of adding into another array
        self._neg_K_x_x = np.zeros(nU)
        n_o = self.offset_joints.size
        self._o = np.zeros(n_o)  # o(k) = q(k)[offset_joints] - o_ref
        self._q_o = np.zeros(n_o)
        self._Ko_o = np.zeros(nU)  # -K_o o(k) of a step
        self._G_o_o = np.zeros(nU)  # its gradient term in the QP (qp.extra_g)

    def _band_rows(self) -> BandRows | None:
        """bench2's band rows of the QP, or None without a band."""
        band, Np, n_out, pred = self.band, self.config.Np, self.n_out, self.pred
        if band is None:
            return None
        last = band.last_step or Np
        if not band.first_step <= last <= Np:
            raise ConfigError(f"bench2 band steps {band.first_step}..{last} are outside the horizon 1..{Np}")
        steps = np.arange(band.first_step - 1, last, band.stride)
        sel = (steps[:, None] * n_out + np.arange(n_out)[None, :]).ravel()
        band_ref = self.band_reference or self.reference
        return BandRows(
            rows=sel, Phi=pred.Phi[sel], F=pred.F[sel], NZ=band_ref.Z @ band_ref.N[sel].T,
            band=band.band, slack=band.slack, penalty=band.penalty, slack_weight=band.slack_weight,
        )

    @property
    def q_final(self):
        """The arm's static balance at the plan's final output (a scheduled law), or None."""
        return self.law.q_final

    rest_start = staticmethod(rest_start)

    def linear_feedback(self) -> LinearFeedback:
        """The controller's law with the input box inactive (:mod:`mbctl.feedback`): the
        gains at the model's q0, and those of every distinct segment of a schedule (a
        relinearised model, a rest term's per-step gains)."""
        return self.law.linear_feedback(self.u_max, self.estimator)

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
        self.state.reset(q_meas, v_est)
        self.u_prev[:] = self.lm.u0 if u_prev is None else u_prev
        self.log = StepLog.empty(n_steps, horizon_every, self.n_out * self.config.Np)
        self.log.band = None if self.band is None else self.band.band
        self._horizon_every = horizon_every
        self.dU[:] = 0.0
        self.qp.reset()  # a fresh problem and warm start for every run

    def step(self, k: int, q_meas: np.ndarray, v_est: np.ndarray) -> np.ndarray:
        """One control period: measurements in, torque command u(k) [N m] out."""
        x, dU, law = self.x, self.dU, self.law
        q_out = self._update_state(q_meas, v_est, self.u_prev)  # x(k) (eq. 4-5)
        self._k = k

        t0 = self._perf()
        neg_K_x = self._neg_K_x if not self._every else law.neg_K_x_views[law.seg_list[k // self._every]]
        np.dot(neg_K_x, x, out=self._neg_K_x_x)  # unconstrained optimum dU* = K_z z - K_x x
        np.add(self._neg_K_x_x, self._KzZ[k], out=dU)
        if self._offset:  # - K_o o(k), the angle terms (o = q[offset_joints] - o_ref)
            seg = law.seg_list[k // self._every] if self._every else 0
            o = self._o
            np.take(q_out, self.offset_joints, out=self._q_o)
            np.subtract(self._q_o, law.o_ref_views[seg], out=o)
            np.dot(law.neg_K_o_views[seg], o, out=self._Ko_o)
            dU += self._Ko_o
            np.dot(law.G_o_views[seg], o, out=self._G_o_o)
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
