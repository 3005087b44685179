"""The ``[nmpc]`` section (:class:`NMPCConfig`) and the arm's terms that every part of the
nonlinear MPC shares (:mod:`mbctl.nmpc`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl import rules
from mbctl.costs import channel_weights
from mbctl.errors import ConfigError

NMPC_CONTROLLERS = ("nmpc", "nmpc_std", "nmpc_preview")  # the controllers that read [nmpc]

@dataclass(frozen=True)
class NMPCConfig:
    """Tuning of the nonlinear MPC (the ``[nmpc]`` section; see :mod:`mbctl.nmpc`).

    intervals: shooting intervals N over the horizon [-].
    interval_steps: control periods per interval [-]: dt = interval_steps Ts, and the
        horizon is intervals * interval_steps periods. 0 (the default) derives it from the
        arm (:func:`derived_interval_steps`): a horizon of twice [mpc] Np (the linear
        design's, derived from the arm's slowest mode for a URDF target), at least 10
        periods an interval (an interval long against the arm's fastest mode is discretised
        by scaling and squaring, :func:`squarings`).
    moves: distinct control moves (move blocking) [-]: interval j uses move min(j, moves - 1);
        0 means one move per interval.
    Q, S: weights on the tip error per control period and on the last node [1/m^2].
    R: weight on each move's increment from the move before (the first from u(k-1))
        [1/(N m)^2].
    passive_weight: weight on the passive joints' predicted speeds per control period, on
        every node [1/(rad/s)^2]. The defaults (R = 1e-3, passive_weight = 1e-6) are the ones
        that ran every arm of docs/results.md's table of arms nobody tuned for: with a
        tip-only cost and a small R the passive joints' motion is nearly free, and nmpc
        diverged on two of them (R = 1e-4, passive_weight = 0).
    passive_rest_weight: an extra weight on the same passive speeds, on the nodes in the
        plan's final rest, per control period [1/(rad/s)^2] (the linear MPC's
        ``mpc.passive_rest_weight``, the same term): it asks the plan to arrive at rest with
        the passive joints still, and leaves the move free. Default (none given): derived
        from the arm, PASSIVE_SPEED_FACTOR times :func:`mbctl.rules.passive_weight_scale`
        (a passive speed v costs what the tip error of a swing of amplitude v / w1 of that
        joint costs, w1 the slowest vibration mode), as the linear design scales its
        passive weights (:func:`passive_weights`). Without it chain8 swung 0.10 rad at rest.
    passive_rest_angle_weight: weight on the passive joints' predicted angles about their
        static balance at the plan's final pose, on the nodes in the plan's final rest, per
        control period [1/rad^2] (the linear MPC's ``mpc.passive_rest_angle_weight``, the
        same term). Default (none given): derived from the arm, REST_ANGLE_FACTOR times
        :func:`mbctl.rules.passive_angle_weight_scale` (an angle error of the passive joint
        costs what the tip error it causes costs). Without it the upright pendubot swung
        0.32 rad at rest.
    iterations: Gauss-Newton (SQP) iterations per control step [-]; 1 is the real-time
        iteration.
    order: terms of the exponential-Euler series phi_1 per interval (per sub-step when
        the interval is scaled and squared, :func:`squarings`) [-].
    disturbance_noise: random-walk intensity of the input disturbance in the Kalman filter
        [N m / sqrt(s)]; 0 estimates no disturbance (no offset-free action).
    split: the real-time iteration split into a preparation phase before the measurement
        (linearised about the Kalman filter's prediction x(k|k-1)) and a short feedback
        phase after it (the correction entering the QP linearly): :mod:`mbctl.nmpc_horizon`.
        false (the default): the whole iteration after the measurement, linearised at
        x_hat(k|k). The split changes the figures at second order in the correction; on the
        paper's arm at R = 1e-4 that is not small (docs/results.md, "Nonlinear MPC").
    eps_abs, max_iter: ProxSuite's tolerance (on the QP normalised by max diag H) and its
        iteration limits (outer and inner) when the box is active.
    """

    intervals: int = 20
    interval_steps: int = 0
    moves: int = 0
    Q: float | list = 1.0
    R: float | list = 1e-3
    S: float | list = 1.0
    passive_weight: float | list = 1e-6
    passive_rest_weight: float | list | None = None
    passive_rest_angle_weight: float | list | None = None
    iterations: int = 1
    order: int = 4
    disturbance_noise: float = 0.1
    eps_abs: float = 1e-9
    max_iter: int = 200
    split: bool = False

    def __post_init__(self):
        for key in ("intervals", "iterations", "order", "max_iter"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"nmpc.{key} = {value!r}; expected an integer >= 1")
        value = self.interval_steps
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ConfigError(f"nmpc.interval_steps = {value!r}; expected an integer >= 1, or 0 to derive it")
        if not isinstance(self.moves, int) or isinstance(self.moves, bool) or not 0 <= self.moves <= self.intervals:
            raise ConfigError(f"nmpc.moves = {self.moves!r}; expected an integer in 0 .. nmpc.intervals "
                              f"({self.intervals}); 0 means one move per interval")
        for key in ("Q", "S", "passive_weight", "passive_rest_weight", "passive_rest_angle_weight"):
            if getattr(self, key) is not None and np.any(np.asarray(getattr(self, key), float) < 0):
                raise ConfigError(f"nmpc.{key} = {getattr(self, key)}; expected weights >= 0")
        if np.any(np.asarray(self.R, float) <= 0):
            raise ConfigError(f"nmpc.R = {self.R}; expected weights > 0 (the QP must be strictly convex)")
        if self.disturbance_noise < 0:
            raise ConfigError(f"nmpc.disturbance_noise = {self.disturbance_noise}; expected >= 0")
        if not isinstance(self.split, bool):
            raise ConfigError(f"nmpc.split = {self.split!r}; expected true or false")
        if not self.eps_abs > 0:
            raise ConfigError(f"nmpc.eps_abs = {self.eps_abs}; expected > 0")

    @property
    def horizon_steps(self) -> int:
        """The horizon in control periods."""
        return self.intervals * self.interval_steps

    def describe(self, ts: float) -> str:
        """The study header's words for the design: the horizon, the moves and the weights."""
        moves = f"{self.moves} moves" if self.moves else "one move per interval"
        its = "1 Gauss-Newton iteration" if self.iterations == 1 else f"{self.iterations} Gauss-Newton iterations"
        grid = (f"{self.intervals} intervals x {self.interval_steps * ts * 1e3:g} ms "
                f"(horizon {self.horizon_steps * ts * 1e3:g} ms)") if self.interval_steps else \
            f"{self.intervals} intervals of a derived length (a horizon of 2 [mpc] Np, within the tip's modes)"
        return (f"{grid}, "
                f"{moves}, Q = {self.Q}, R = {self.R}, S = {self.S}, {its} per step"
                + (", split into preparation and feedback" if self.split else ""))


MIN_INTERVAL_STEPS = 10  # [periods]: the shortest derived interval (paper_nmpc's 10 ms)
# [-]: the largest |lambda| dt (the fastest pole of the arm at q0 times the interval) that the
# exponential-Euler series takes alone. Measured: every arm of docs/results.md's tables ran
# with the series alone at <= 1.90 (double_pendulum_simple 1.90, ur5 1.71); on chain8 at
# 6.95 (695 rad/s, 10 ms) the series diverged (a Hessian with entries of 1e76). A longer
# interval is discretised by scaling and squaring (:func:`squarings`).
STIFFNESS_LIMIT = 2.0
# [-]: |lambda| h of the sub-step the series is summed over when it is scaled and squared
# (its truncation at order 4 there: (1/2)^6 / 6! = 2e-5 of the sub-step's exponential).
SQUARING_STEP = 0.5


def squarings(fastest: float, dt: float) -> int:
    """s, the doublings of the exponential-Euler step over an interval dt [s] for an arm
    whose fastest pole at q0 is ``fastest`` [rad/s] (:mod:`mbctl.kernels_nmpc`): 0 (the
    series alone) when |lambda| dt <= STIFFNESS_LIMIT, else the fewest with
    |lambda| dt / 2^s <= SQUARING_STEP."""
    z = float(fastest) * float(dt)
    if not z > STIFFNESS_LIMIT:
        return 0
    return max(1, int(np.ceil(np.log2(z / SQUARING_STEP))))


# The tip's vibration modes that the shooting grid resolves: every oscillatory mode whose
# share of the tip's static response to the inputs is at least RESOLVED_SHARE gets at least
# 1 / RESOLVED_FRACTION intervals a period. Measured on chain8 (docs/results.md, "Nonlinear
# MPC"): its second mode (9.62 Hz, 6.6 % of the tip's static response) went unstable in the
# linearised loop with 20 intervals of 42 or 84 ms (0.40 and 0.81 of its period; +3.9
# and +2.1 /s) and decayed at -6.4 /s with 26 ms (a quarter period); its third mode (20.3
# Hz) has 1.1 %, its higher modes under 0.2 %.
RESOLVED_SHARE = 0.02
RESOLVED_FRACTION = 0.25


def resolved_interval(lm) -> tuple[float, float] | None:
    """(interval [s], mode [Hz]): RESOLVED_FRACTION of the period of the fastest
    oscillatory mode at q0 whose share of the tip's static response (the sum over the modes
    of |residue / pole|, largest over the outputs and inputs) is at least RESOLVED_SHARE;
    None when the arm has no such mode."""
    lam, V = np.linalg.eig(lm.Ac)
    W = np.linalg.inv(V)
    modes = []
    for k, value in enumerate(lam):
        if value.imag <= 1e-9:
            continue  # one of each complex pair; real poles have no period
        residue = np.outer(lm.Cc @ V[:, k], W[k] @ lm.Bc)
        modes.append((abs(value.imag), float(np.abs(residue / value).max())))
    total = sum(share for _, share in modes)
    fast = [w for w, share in modes if total > 0 and share >= RESOLVED_SHARE * total]
    if not fast:
        return None
    w = max(fast)
    return RESOLVED_FRACTION * 2 * np.pi / w, w / (2 * np.pi)


def derived_interval_steps(intervals: int, Np: int, lm=None) -> int:
    """nmpc.interval_steps = 0 resolved: a horizon of 2 Np periods over ``intervals``, at
    least MIN_INTERVAL_STEPS periods an interval, and no longer than resolves the tip's
    vibration modes (:func:`resolved_interval` of the linear model ``lm``; the horizon is
    then shorter than 2 Np). The arm's fastest mode does not shorten it: an interval long
    against that mode is scaled and squared (:func:`squarings`).

    Measured (docs/results.md, "Nonlinear MPC"): the fixed 200 ms horizon diverged on the
    hanging cart-pole and pendubot, whose slowest modes are ~1 s (derived Np 1097 and
    1116); 20 intervals of 100 ms gave 0.90 and 3.72 mm RMS against std's 36.6 and 119.
    Capping the interval at |lambda| dt <= 2 instead gave chain8 (695 rad/s) 2 ms
    intervals, a 40 ms horizon ending before its tip's step response takes its final sign
    (209 ms): its linearised loop was unstable and nmpc diverged; 2 Np alone (84 ms
    intervals) left its 9.62 Hz mode unresolved, and that loop was unstable too."""
    want = max(MIN_INTERVAL_STEPS, -(-2 * int(Np) // int(intervals)))
    resolved = resolved_interval(lm) if lm is not None else None
    if resolved is not None:
        want = min(want, int(resolved[0] / lm.ts + 1e-9))
    return max(1, want)


# [-]: the default rest weights, as multiples of the arm's scales (mbctl.rules). Measured
# (docs/results.md, "Nonlinear MPC"): on the upright pendubot 0.01 x the angle scale gave a
# swing of 0.028 rad at rest (0.1 x: 0.035; none: 0.323). With it, the rest-speed weight at
# 0.1 / 0.03 / 0.01 / 0 x the speed scale: chain8 swung 0.026 / 0.037 / 0.052 / 0.071 rad
# at rest, and the hanging acrobot tracked at 2.14 / 1.37 / 0.98 / 0.75 mm RMS (std 22.4).
# The same weight on every node (as nmpc.passive_weight) held chain8 (0.1 x: 0.036 rad) but
# slowed the acrobot's move (6.46 mm): its passive shoulder must move for the tip to.
PASSIVE_SPEED_FACTOR = 0.03
REST_ANGLE_FACTOR = 0.01


def passive_weights(config: NMPCConfig, lm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(speed, rest speed, rest angle) weights per passive joint per control period: the
    [nmpc] keys given, else (the rest ones) derived from the arm at q0:
    PASSIVE_SPEED_FACTOR of :func:`mbctl.rules.passive_weight_scale` and REST_ANGLE_FACTOR
    of :func:`mbctl.rules.passive_angle_weight_scale`, with nmpc.Q. An arm without a
    passive joint gets none (a weight given for it is the caller's error)."""
    n_p = len(lm.robot.passive)
    if n_p == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    speed = channel_weights(config.passive_weight, n_p, "passive_weight")
    rest = PASSIVE_SPEED_FACTOR * rules.passive_weight_scale(config.Q, lm) if config.passive_rest_weight is None \
        else channel_weights(config.passive_rest_weight, n_p, "passive_rest_weight")
    angle = REST_ANGLE_FACTOR * rules.passive_angle_weight_scale(config.Q, lm) \
        if config.passive_rest_angle_weight is None \
        else channel_weights(config.passive_rest_angle_weight, n_p, "passive_rest_angle_weight")
    return np.asarray(speed, float), np.asarray(rest, float), np.asarray(angle, float)


def model_terms(robot):
    """(act, K, D, c): the actuated joints' indices, the springs, the damping and
    c = K q_rest of the generalised force c + P u - K q - D v."""
    act = np.array(robot.actuated, dtype=np.int64)
    return act, np.ascontiguousarray(robot.K), np.ascontiguousarray(robot.D), np.ascontiguousarray(robot.K @ robot.q_rest)
