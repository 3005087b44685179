"""The design rules of mbctl, in one place: what a design must meet, and how the searched
values are scaled to the arm. :mod:`mbctl.defaults` (the derived study), :mod:`mbctl.tune`
and ``mbctl analyze``'s suggestion (:func:`mbctl.analysis.suggest`) all use these.

**Acceptance on the linear closed loop** (:mod:`mbctl.analysis`, the study's controller,
sensors and actuator lag; std, erd and preview share it). A design is accepted when

- ``stable``: the loop is stable (every pole inside the unit circle, not marginal);
- ``decay``: its slowest pole decays at ``MIN_DECAY`` /s or faster;
- ``quant_torque``: the torque that encoder quantisation alone causes, as applied (after
  the actuator lag), is at most ``QUANT_PCT`` % of every effort limit; above 100 % the input
  box would clip it, and the loop the analysis models is no longer the one that runs;
- ``quant_angle``: the RMS angle that quantisation alone causes on each passive joint is
  at most ``QUANT_ANGLE_FRACTION`` = 1/8 of the passive swing bound (``SWING_BOUND``): noise
  of RMS sigma swung 5.6-7.9 sigma peak to peak at rest on six arms (the measure of the
  swing bound), so a loop that passes the encoder's noise on as more motion cannot hold the
  arm still. Measured on
  the 8-link chain: a design at 0.029 rad RMS (the 0.6 of the bound used before) diverged on
  the nonlinear plant within 0.3 s, with the torque far from its limit; one at 0.008 rad
  ran. On the 16-link chain a design at 0.0084 rad swung 0.054 rad at rest, one at 0.0067
  0.038 rad. The driven joints do not count (:func:`passive_quant_angle`);
- ``robust``: the loop stays stable with every spring's stiffness ``ROBUST_STIFFNESS`` off
  nominal, both ways (:mod:`mbctl.robustness`): a loop stable only at the nominal springs
  does not run on the nonlinear plant (the 16-link chain's design that met the other rules,
  stable within 1 % of its springs, diverged in 1.5-3.8 s).

**Acceptance on the plant** (``mbctl tune``'s second pass): every run "ok", the passive
swing at rest at most ``SWING_BOUND``, the largest torque under ``TAU_MARGIN`` times the
effort limit, and the tuned controller's RMS error at most ``STD_RATIO`` times std's.

**Tracking on the linear model** (:mod:`mbctl.tracking`): the tip error the linear closed
loop predicts for erd's feedforward is at most ``TRACK_RATIO`` times std's, over the
study's own reference (issue 17's rule on the plant, "erd's RMS <= std's / 5"). The poles
and the noise figures do not see it: a design that meets them can be so soft that erd's
preview buys little (the hanging pendubot: Np 1116, R 2349, erd/std 0.27 on the plant and
on the linear model). The derived design searches for it after the polish
(:mod:`mbctl.defaults`), aiming at ``TRACK_TARGET``, under the plant's figure by a margin.

**The horizon** (:func:`horizons`). With Nc = 1 the gain is proportional to the horizon sum
of the tip's step response, which for a non-minimum-phase arm starts with the wrong sign:
Np is at least ``NP_MARGINS[0]`` times the step at which it takes its final sign. That
alone gives Np = 1 on a minimum-phase or an upright arm, whose sum has its final sign at
once; so Np also covers the dynamics that matter: at least ``MIN_PERIODS`` periods of the
slowest vibration mode and ``MIN_TIME_CONSTANTS`` time constants of the slowest unstable
open-loop pole. The candidates run from that floor through ``NP_MARGINS`` times the sign
step, ``PERIOD_MULTIPLES`` periods and ``TIME_CONSTANT_MULTIPLES`` time constants (the
upright pendubot, by hand: 600 ms, three time constants of its 5 /s pole), shortest
first, at most ``NP_MAX_S`` s.

**The control horizon** (:func:`control_horizons`, the second pass). An arm with an unstable
open-loop pole needs moves that span the pole's growth: with Nc moves and the input held
after them, the prediction of an upright arm diverges for the rest of the horizon, and the
few moves that must undo it get gains whose quantisation torque is 8 to 80 times the
effort limit (the upright pendubot, Nc = 4, Np 600). Nc is ``NC_TIME_CONSTANTS`` of the
fastest unstable pole's time constant (44 and 131 samples on the upright pendubot, whose
fastest pole is +5.7 /s), else ``NC_STABLE``. With them the upright pendubot and
cart-pole balance, and their loops meet the linear rules (docs/arms.md).

**The weights.** R is dimensionless against the tracking part of the Hessian:
R = rho * sum_i |s(i)|^2 per input over the candidate's horizon, s(i) the tip's response to
one held increment (:func:`r_scale`), so the same rho means the same balance on any arm, in
any units, at any Np. ``mpc.passive_weight`` is measured against the tip cost it competes
with (:func:`passive_weight_scale`), ``mpc.passive_angle_weight`` likewise
(:func:`passive_angle_weight_scale`).

**R's floor** (:func:`r_floor`): explicit in the effort limit and the encoder resolution.
Below it a tip error of one encoder count alone asks for moves above ``QUANT_PCT`` % of
the effort limit; the searches skip such candidates (they fail the quantisation rule).

**The speed estimate.** ``SPEED_ESTIMATES``: the differentiator's low-pass filter at a few
cut-offs, then a Kalman filter at two process noises (:func:`estimate_keys` turns one into
study keys). The second pass's ``SECOND_ESTIMATES`` add, on an arm with an unstable open-loop pole, ``BALANCE_ESTIMATE`` (first), a
Kalman filter of low process noise (0.2 rad/s^2): a balancing loop's gain on the passive
angles is high, and it is the estimator's bandwidth that decides how much of the encoder's
noise reaches the motor (upright pendubot, Np 1000, Nc 50: 7.5 % of the effort limit with
1 rad/s^2, 2.4 % with 0.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mbctl.velocity import horizon_sum

# --- acceptance on the linear closed loop
MIN_DECAY = 0.5  # the slowest closed-loop pole must decay at least this fast [1/s]
QUANT_PCT = 3.0  # applied quantisation torque [% of the effort limit]
SWING_BOUND = 0.05  # passive swing at rest [rad]
# quantisation RMS passive angle / swing bound [-]: the swing at rest measured over the
# predicted RMS angle, on the derived designs (mbctl study <arm>, 4000 ppr): threelink 5.6,
# fourlink 6.6, chain8 7.0, chain16 7.3, chain32 7.3, hanging3 7.9; 1/6 let the 32-link
# chain swing 0.054-0.060 rad at rest (0.0082 rad RMS predicted)
QUANT_ANGLE_FRACTION = 1.0 / 8.0
QUANT_ANGLE = QUANT_ANGLE_FRACTION * SWING_BOUND  # [rad]
QUANT_WARN_PCT = 10.0  # a warning (not a rule): quantisation torque above this % of the effort limit
# ``robust``: the loop stays stable with every spring's stiffness scaled by 1 -+ this
# (:mod:`mbctl.robustness`). The 16-link chain's design that met every other rule was
# stable only within 1 % of the nominal springs and diverged on the plant; every design
# that met the rules and ran on the shelf stays stable at 1 -+ 0.1.
ROBUST_STIFFNESS = 0.05  # [-]
# --- tracking on the linear model (mbctl.tracking)
TRACK_RATIO = 0.2  # erd's RMS tip error / std's [-]
TRACK_TARGET = 0.15  # what the derived design's search aims at, below TRACK_RATIO [-]
# --- acceptance on the plant (mbctl tune)
TAU_MARGIN = 0.99  # tau_max / effort limit [-]
STD_RATIO = 0.1  # the tuned controller's RMS error / std's, on the same tuning [-]

# --- the horizon
NP_MIN = 20  # [samples]
NP_MARGINS = (1.5, 2.5, 4.0)  # times the step at which the horizon sum takes its final sign
MIN_PERIODS = 0.25  # the horizon covers at least this many periods of the slowest mode
MIN_TIME_CONSTANTS = 0.5  # .. and this many time constants of the slowest unstable pole
PERIOD_MULTIPLES = (0.5, 1.0, 2.0)  # further candidates [periods of the slowest mode]
TIME_CONSTANT_MULTIPLES = (1.5, 3.0, 6.0)  # [time constants of the slowest unstable pole]
NP_MAX_S = 2.0  # the longest horizon searched [s]
# --- the control horizon of the second pass
NC_STABLE = (4, 20)  # an arm without an unstable open-loop pole [samples]
NC_TIME_CONSTANTS = (0.25, 0.75)  # an upright arm: Nc in time constants of its fastest unstable pole

# --- the weights and the speed estimate
RHO_CANDIDATES = tuple(float(f"{v:.3g}") for v in np.logspace(-3, 3, 13))  # 2 a decade [-]
# (estimator kind, speed filter cut-off [Hz] or Kalman process noise [rad/s^2])
SPEED_ESTIMATES = (("differentiator", 50.0), ("differentiator", 30.0), ("differentiator", 20.0),
                   ("kalman", 20.0), ("kalman", 5.0))
# the second pass's: Kalman filters of lower process noise, and on an arm with an unstable
# open-loop pole the balancing one (first)
BALANCE_ESTIMATE = ("kalman", 0.2)
SECOND_ESTIMATES = (("kalman", 5.0), ("kalman", 1.0), ("differentiator", 20.0), BALANCE_ESTIMATE)


# ------------------------------------------------------------------------------ acceptance
@dataclass(frozen=True)
class Unmet:
    """One acceptance rule a design fails: its name, the design's value and the bound."""

    rule: str  # "stable", "decay", "quant_torque", "quant_angle"
    value: float
    bound: float

    def text(self) -> str:
        if self.rule == "stable":  # value: the growth rate; < 0 for a marginal loop
            what = "marginal" if self.value < 0 else "unstable"
            return (f"the closed loop is {what} (growth rate {self.value:+.3g} /s)"
                    if math.isfinite(self.value) else "the closed loop is not stable")
        if self.rule == "decay":
            return f"the closed loop decays at {-self.value:.3g} /s, slower than {self.bound:g} /s"
        if self.rule == "quant_torque":
            return (f"quantisation torque {self.value:.3g} % of the effort limit, above {self.bound:g} %"
                    if math.isfinite(self.value) else "quantisation torque unbounded")
        if self.rule == "stabilisable":  # value: the real part of the mode's open-loop pole
            return (f"the arm has a mode that no input moves (open-loop pole {self.value:+.3g} /s, at rest or "
                    f"growing): no design can stabilise it (a passive joint with neither spring nor gravity? "
                    f"give it a stiffness, or drive it)")
        if self.rule == "tracking":
            return (f"erd's RMS tip error on the linear model is {self.value:.3g} of std's, above "
                    f"{self.bound:g}")
        if self.rule == "quant_angle":
            return f"quantisation-driven joint angle {self.value:.3g} rad RMS, above {self.bound:.3g} rad"
        if self.rule == "robust":  # value: the growth rate with the springs off nominal
            return (f"the closed loop is not robust: with every spring {100 * ROBUST_STIFFNESS:g} % off nominal it "
                    f"grows at {self.value:+.3g} /s")
        return f"{self.rule} {self.value:.3g} (bound {self.bound:g})"


LINEAR_RULES = ("stable", "decay", "quant_torque", "quant_angle", "robust")


def linear_unmet(res, swing_bound: float = SWING_BOUND) -> list[Unmet]:
    """Every acceptance rule on the linear closed loop that the analysis ``res``
    (a :class:`mbctl.analysis.Analysis`) fails; empty when the design is accepted."""
    out = []
    if res.status != "stable":
        out.append(Unmet("stable", res.growth_rate_per_s, 0.0))
        return out  # an unstable loop has no decay rate nor noise figures to speak of
    if res.growth_rate_per_s > -MIN_DECAY:
        out.append(Unmet("decay", res.growth_rate_per_s, MIN_DECAY))
    q = max(res.quantization_torque_applied_pct)
    if not q <= QUANT_PCT:
        out.append(Unmet("quant_torque", q, QUANT_PCT))
    a = passive_quant_angle(res)
    if not a <= QUANT_ANGLE_FRACTION * swing_bound:
        out.append(Unmet("quant_angle", a, QUANT_ANGLE_FRACTION * swing_bound))
    out.extend(robust_unmet(res))
    return out


def passive_quant_angle(res) -> float:
    """The ``quant_angle`` rule's figure: the largest quantisation-driven RMS angle of a
    passive joint [rad]. The driven joints' do not count: the swing bound is the passive
    joints', and a light rotor's jitter is its torque's, which ``quant_torque`` bounds.
    Measured on the 16-link chain (differentiator at 20 Hz, Nc 20): joint_1 (the rotor)
    0.0104 rad RMS, the passive joints at most 0.0067: it ran on the plant, every
    controller ok, the passive swing at rest 0.038 rad."""
    passive = getattr(res, "passive_quantization_angle_rms_rad", None)
    return float(passive) if passive is not None else max(res.quantization_angle_rms_rad.values(), default=0.0)


def robust_unmet(res) -> list[Unmet]:
    """The ``robust`` rule (see ``ROBUST_STIFFNESS``) when the analysis checked it
    (``res.robust_growth_per_s`` not None) and the loop with the springs off nominal is not
    stable."""
    g = getattr(res, "robust_growth_per_s", None)
    return [Unmet("robust", g, 0.0)] if g is not None and not g < 0.0 else []
def tracking_unmet(ratio: float | None) -> list[Unmet]:
    """The tracking rule (erd's RMS / std's on the linear model, :mod:`mbctl.tracking`)
    when ``ratio`` fails it; empty when it meets it or was not computed (None)."""
    if ratio is None or ratio <= TRACK_RATIO:
        return []
    return [Unmet("tracking", ratio, TRACK_RATIO)]


def meets(res, swing_bound: float = SWING_BOUND) -> bool:
    """True when the analysis ``res`` meets every linear acceptance rule."""
    return not linear_unmet(res, swing_bound)


def shortfall(res, swing_bound: float = SWING_BOUND) -> float:
    """How far ``res`` is from acceptance, one number to rank designs that fail (0 when it
    meets every rule; an unstable loop ranks after every stable one, by its growth rate)."""
    if res.status != "stable":
        g = res.growth_rate_per_s
        return 1e6 + (g if math.isfinite(g) else 1e6)
    total = 0.0
    for u in linear_unmet(res, swing_bound):
        if u.rule == "decay":
            total += (MIN_DECAY + res.growth_rate_per_s) / MIN_DECAY
        elif u.rule == "robust":  # as a decay rule at the perturbed arms, with a bound of 0 /s
            total += 1.0 + u.value / MIN_DECAY if math.isfinite(u.value) else 1e3
        elif math.isfinite(u.value):
            total += math.log(u.value / u.bound)
        else:
            total += 1e3
    return total


def unstabilisable_poles(lm, tol: float = 1e-8) -> list[complex]:
    """The open-loop poles (of Ac) with Re >= 0 that the inputs cannot move (the PBH test:
    [Ac - p I, Bc] loses rank), e.g. the free rigid mode of a passive joint with neither
    spring nor gravity. No feedback moves such a pole, so no design meets ``stable``."""
    A, B = np.asarray(lm.Ac, float), np.asarray(lm.Bc, float)
    n = A.shape[0]
    scale = max(1.0, float(np.linalg.norm(A, 2)), float(np.linalg.norm(B, 2)))
    out = []
    for p in np.linalg.eigvals(A):
        if p.real < -1e-9 * scale:
            continue
        sv = np.linalg.svd(np.hstack([A - p * np.eye(n), B]), compute_uv=False)
        if sv[-1] < tol * scale:
            out.append(complex(p))
    return out


# ------------------------------------------------------------------------------ the horizon
def slowest_period(lm) -> float | None:
    """The period of the slowest vibration mode of the linear model [s], or None."""
    modes = lm.modes()
    return 1.0 / modes[0].freq_hz if modes and modes[0].freq_hz > 0 else None


def unstable_time_constant(lm) -> float | None:
    """The time constant 1 / Re(p) of the slowest unstable open-loop pole [s], or None."""
    p = lm.poles()
    scale = max(1.0, float(np.abs(p).max(initial=1.0)))
    re = p.real[p.real > 1e-9 * scale]
    return 1.0 / float(re.min()) if re.size else None


def fastest_unstable_time_constant(lm) -> float | None:
    """The time constant 1 / Re(p) of the fastest unstable open-loop pole [s], or None."""
    p = lm.poles()
    scale = max(1.0, float(np.abs(p).max(initial=1.0)))
    re = p.real[p.real > 1e-9 * scale]
    return 1.0 / float(re.max()) if re.size else None


def control_horizons(lm) -> list[int]:
    """The Nc candidates of the second pass [samples] (see the module docstring): on an arm
    with an unstable open-loop pole, ``NC_TIME_CONSTANTS`` of its fastest unstable pole's
    time constant; on the others ``NC_STABLE``."""
    tau = fastest_unstable_time_constant(lm)
    if tau is None:
        return list(NC_STABLE)
    return sorted({max(NC_STABLE[0], int(math.ceil(f * tau / lm.ts))) for f in NC_TIME_CONSTANTS})


def horizon_floor(lm, n_sign: int) -> int:
    """The shortest horizon the rules allow [samples] (see the module docstring)."""
    ts = lm.ts
    floor = max(NP_MIN, int(math.ceil(NP_MARGINS[0] * n_sign)))
    T = slowest_period(lm)
    if T is not None:
        floor = max(floor, int(math.ceil(MIN_PERIODS * T / ts)))
    tau = unstable_time_constant(lm)
    if tau is not None:
        floor = max(floor, int(math.ceil(MIN_TIME_CONSTANTS * tau / ts)))
    return min(floor, max(NP_MIN, int(round(NP_MAX_S / ts))))


def horizons(lm, n_sign: int) -> list[int]:
    """The horizon candidates [samples], shortest first (see the module docstring)."""
    ts = lm.ts
    floor = horizon_floor(lm, n_sign)
    top = max(floor, int(round(NP_MAX_S / ts)))
    out = {floor}
    out |= {int(math.ceil(f * n_sign)) for f in NP_MARGINS}
    T = slowest_period(lm)
    if T is not None:
        out |= {int(math.ceil(f * T / ts)) for f in PERIOD_MULTIPLES}
    tau = unstable_time_constant(lm)
    if tau is not None:
        out |= {int(math.ceil(f * tau / ts)) for f in TIME_CONSTANT_MULTIPLES}
    return sorted(n for n in out if floor <= n <= top)


# ------------------------------------------------------------------------------ the weights
def r_scale(vf, Np: int) -> np.ndarray:
    """sum_i |s(i)|^2 per input over Np steps, s(i) the outputs' response to one held input
    increment: the tracking part of the Hessian for Nc = 1 (R = rho times this)."""
    H = horizon_sum(vf, Np)
    steps = np.diff(np.concatenate([np.zeros((1, *H.shape[1:])), H]), axis=0)  # s(i)
    return np.einsum("ioj,ioj->j", steps, steps)


def tip_count(lm, resolution, Q) -> float:
    """The tip error [m] (weighted by Q) of one encoder count on every joint at once, summed
    in quadrature: sqrt(sum_j sum_o Q_o (dy_o/dq_j)^2 res_j^2), res_j in rad or m."""
    res = np.broadcast_to(np.asarray(resolution, float), (lm.n,))
    return float(np.sqrt(np.sum(tip_sensitivity2(lm, Q) * res**2)))


def r_floor(lm, resolution, effort, Q, Np: int, Nc: int) -> np.ndarray:
    """The smallest R worth searching, per input [1/(N m)^2 or 1/N^2]: explicit in the
    effort limit and the encoder resolution (Bryson's rule on one count). A tip error of one
    encoder count (:func:`tip_count`) held over the Np rows costs Np e^2; Nc moves of
    QUANT_PCT % of the effort limit cost Nc R du^2. Below R = Np e^2 / (Nc du^2) a one-count
    error alone is worth moves larger than the quantisation rule allows, so the search
    skips it (a candidate with every input under its floor is not analysed)."""
    e = tip_count(lm, resolution, Q)
    du = QUANT_PCT / 100.0 * np.asarray(effort, float)
    return Np * e**2 / (max(int(Nc), 1) * du**2)


def scalar_or_list(values, digits: int = 4):
    values = [float(f"{float(v):.{digits}g}") for v in np.atleast_1d(values)]
    return values if len(values) > 1 else values[0]


def r_value(vf, Np: int, rho: float):
    """mpc.R for the dimensionless weight ``rho`` at horizon ``Np`` (a number or a list)."""
    return scalar_or_list(rho * r_scale(vf, Np))


def tip_sensitivity2(lm, Q) -> np.ndarray:
    """sum_o Q_o (dy_o/dq_j)^2 per joint at q0 [1/rad^2], floored at 1e-6 of the largest
    (a joint the tip cannot see at q0)."""
    Cy = lm.Cd[:, : lm.n]
    Qv = np.broadcast_to(np.asarray(Q, float), (lm.n_out,))
    c2 = (Qv[:, None] * Cy**2).sum(axis=0)
    return np.maximum(c2, 1e-6 * max(float(c2.max(initial=0.0)), 1e-30))


def passive_weight_scale(Q, lm) -> np.ndarray:
    """w0_p = sum_o Q_o c_op^2 / w1^2 per passive joint, c_op = dy_o/dq_p at q0 [m/rad] and
    w1 the slowest vibration mode [rad/s] (1 Hz when it has none): a passive speed v costs
    w0_p v^2, the same as the tip error that a swing of amplitude v / w1 of that joint
    would cause."""
    passive = list(lm.robot.passive)
    if not passive:
        return np.zeros(0)
    T = slowest_period(lm)
    w1 = 2 * np.pi / (T if T is not None else 1.0)
    return tip_sensitivity2(lm, Q)[passive] / w1**2


def passive_angle_weight_scale(Q, lm) -> np.ndarray:
    """a0_p = sum_o Q_o c_op^2 per passive joint [1/rad^2]: an angle error of the passive
    joint costs what the tip error it causes costs."""
    passive = list(lm.robot.passive)
    if not passive:
        return np.zeros(0)
    return tip_sensitivity2(lm, Q)[passive]


# ------------------------------------------------------------------------------ estimates
def estimate_keys(est) -> dict:
    """The study keys (section.key -> value) of a speed estimate (kind, value)."""
    kind, value = est
    if kind == "differentiator":
        return {"estimator.kind": "differentiator", "sensors.speed_filter_hz": float(value)}
    return {"estimator.kind": "kalman", "estimator.accel_noise": float(value)}


def estimate_tables(est) -> dict:
    """The same as raw study tables: {"estimator": {...}, "sensors": {...}}."""
    out: dict = {}
    for dotted, v in estimate_keys(est).items():
        section, _, key = dotted.partition(".")
        out.setdefault(section, {})[key] = v
    return out


def user_estimate(keys) -> bool:
    """True when the user's keys fix the speed estimate (it is then not searched)."""
    return any(k.startswith(("estimator.", "sensors.speed_filter")) for k in keys)
