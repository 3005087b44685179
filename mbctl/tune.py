"""`mbctl tune`: search Np, R, the passive-joint damping weight and the speed estimate.

The search runs in two passes over an arm-derived grid of candidates.

**The grid** (every axis a key of the study; a key the user fixes with ``--set`` is taken
out of its axis):

- ``mpc.Np``: the horizons of the rules (:func:`mbctl.rules.horizons`: the sign-change
  rule, and multiples of the slowest mode's period and of the unstable pole's time
  constant, up to ``rules.NP_MAX_S``), plus the study's own Np, plus the geometric mean of
  neighbouring horizons more than ``MID_RATIO`` apart (:func:`with_midpoints`);
- ``mpc.R``: dimensionless as in :mod:`mbctl.rules`, R = rho * sum_i s(i)^2 per input
  over the candidate's horizon, with rho in ``RHO_GRID`` (one a decade, down to 1e-6 for
  Nc > 1: an upright arm's unstable pole inflates the squared sum);
- ``mpc.passive_weight``: ``PW_FACTORS`` times, per passive joint p,
  w0_p = sum_o Q_o c_op^2 / w1^2 (:func:`mbctl.rules.passive_weight_scale`): a passive
  speed of v costs w0_p v^2, the same as the tip error that a swing of that joint of
  amplitude v / w1 would cause;
- ``mpc.passive_angle_weight`` (when the build has the term): ``PA_FACTORS`` times
  a0_p = sum_o Q_o c_op^2 (:func:`mbctl.rules.passive_angle_weight_scale`);
- the speed estimate: ``TUNE_SPEED_ESTIMATES``, the ``SPEED_ESTIMATES`` of
  :mod:`mbctl.rules` (the differentiator's filter cut-off ``sensors.speed_filter_hz``,
  or ``estimator.kind = "kalman"`` with ``estimator.accel_noise``) and a Kalman filter of
  lower process noise, ``LOW_ACCEL_NOISE``: on hanging3 and threelink_2in the passive
  swing at rest is the encoder quantisation the loop passes on (with an ideal encoder it
  falls from 0.048 to 0.0007 rad and from 0.074 to 0.005 rad), and a Kalman filter that
  trusts the model more passes on less of it (measurements in docs/results.md);
- ``mpc.Nc`` in ``NC_GRID``.

On an arm with an unstable open-loop pole (an upright arm) the grid starts from Nc = 4 and
the Kalman estimates, lowest process noise first (measured on the upright pendubot: no
candidate with Nc = 1 or a differentiator was stable).

The study's own tuning is one more candidate (``source = "study"``). The grid is walked
round-robin over the horizons (every horizon's first candidates before any horizon's
later ones), each horizon's coarse to fine (every (Nc, rho) with no passive weight and
the first speed estimate, then the candidates one axis away from that, and so on), within the linear pass's wall-time budget (``LINEAR_BUDGET_S``, printed);
candidates the budget leaves out are marked ``screen = "budget"``.

**The nonlinear MPC** (``--ctrl nmpc``, ``nmpc_std``, ``nmpc_preview``) has its own grid over
its ``[nmpc]`` keys (:func:`nmpc_candidate_grid`): ``nmpc.R`` in ``NMPC_R_GRID``,
``nmpc.passive_rest_angle_weight`` in ``NMPC_REST_GRID`` and ``nmpc.moves`` in
``NMPC_MOVES_GRID``, with its Kalman estimator. Its first pass analyses the nonlinear MPC
itself, linearised at q0 (:meth:`mbctl.nmpc.NMPCController.linear_feedback`); there are no
relinearised twins (the controller predicts with the arm itself).

**Relinearised twins.** When no candidate of the plant pass meets every constraint,
up to ``RELIN_TWINS`` of them are run once more with the prediction model relinearised
along the plan (``mpc.relinearize_every``, one model per ``1/RELIN_SEGMENTS`` of the move;
``source = "relin"``): those that met the swing and torque bounds and failed only on the
RMS ratio (or on nothing), best objective first, then the smallest swing. Each twin passes
the first pass again (its frozen loops included) before it runs. The fixed model at q0
limits erd on an arm that moves far from it: on threelink_2in the fixed-model candidates
that meet the swing bound reach erd/std = 0.173 at best, their twins 0.043 (docs/results.md).

**First pass, on the linear analysis** (:func:`mbctl.preflight.analyze_study`, the loop of
the study's own controller, sensors and actuator lag; std, erd and preview share it), on
the parallel pre-screen (:mod:`mbctl.prescreen`: forked processes, one per core or
``--workers``, each candidate's figures and unmet rules sent back), in stages
(:func:`screen_stages`): the grid, within 1 - ``REFINE_SHARE`` of ``LINEAR_BUDGET_S``; then
the *refinement* (:func:`refinement_candidates`): every gain set that failed only a
quantisation rule, again with Kalman estimates of lower process noise
(``REFINE_BANDWIDTHS``, scaled to the encoder by :func:`kalman_noise_for`;
``source = "refine"``); then what the budget left out of the grid, in the time left. The
pass stops once ``ENOUGH_FACTOR`` times ``--budget`` distinct gain sets have passed (the
rest: ``screen = "enough"``), so an arm with many good designs is tuned quickly.
A candidate survives when it meets every acceptance rule of :func:`mbctl.rules.linear_unmet`
(stable, decaying at ``MIN_DECAY`` /s or faster, applied quantisation torque at most
``QUANT_PCT`` % of every effort limit, quantisation-driven RMS joint angle at most
``QUANT_ANGLE_FRACTION`` of the swing bound). Of each
(Np, Nc, R, passive_weight) only the speed estimate whose loop decays fastest stays. The
decay rate (the slowest pole's) ranks how well a candidate damps, rho how tightly it
tracks; so the ``budget`` candidates that go on are taken round-robin over the (Np, R)
groups, from the smallest rho (the most aggressive weight) to the largest, the
fastest-decaying candidate of each group first. The study's own tuning goes on too when
it survives.

**Second pass, on the nonlinear plant** (the sweep machinery, :func:`mbctl.sweep.run_sweep`:
each (candidate, seed) is a sweep case). Seed 0 runs the study's own sensors, so that
``tuned.toml`` reproduces it exactly; seeds 1 .. K-1 add white angle noise of
``SEED_ANGLE_NOISE`` rad (or keep the study's, when it has some) with ``sensors.seed = k``.

**Objective** (smaller is better), of the tuned controller (``--ctrl``, default erd):

    J = mean over seeds of e_rms_mm + MAX_WEIGHT * mean over seeds of e_max_mm

subject to: status "ok" on every seed; the stability margin of the first pass;
``passive_swing_rad`` <= the swing bound (default ``SWING_BOUND``) on every seed; and
``tau_max_nm`` <= ``TAU_MARGIN`` times the smallest effort limit on every seed (a run that
reaches the input box has left the linear design the first pass checked); and, when the
tuned controller is not std, its mean RMS error at most ``STD_RATIO`` times std's on the
same candidate and seeds (issue 9's criterion for new arms; std runs alongside in the
plant pass, ``--std-ratio 0`` drops it and std's runs).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl import prescreen, rules
from mbctl.build import check_controllers, prepare
from mbctl.defaults import analyze_candidate
from mbctl.errors import ConfigError, MbctlError
from mbctl.mpc import MPCConfig
from mbctl.robot import Robot
from mbctl.study import to_toml
from mbctl.studyconfig import study_from_dict
from mbctl.sweep import SweepPlan, case_configs, run_sweep
from mbctl.velocity import VelocityForm, final_sign_step, horizon_sum
from mbctl.rules import (MIN_DECAY, QUANT_ANGLE_FRACTION, QUANT_PCT, SPEED_ESTIMATES, STD_RATIO, SWING_BOUND,
                         TAU_MARGIN)

RHO_GRID = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)  # R / sum s(i)^2 [-]
RHO_GRID_LOW = (1e-6, 1e-5, 1e-4)  # further rho for Nc > 1 [-]
PW_FACTORS = (0.0, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0)  # passive_weight / w0 [-]
PA_FACTORS = (0.0, 0.1, 1.0, 10.0)  # passive_angle_weight / a0 [-]
# The refinement of the linear pass: Kalman bandwidths [rad/s] of the low-noise estimates
# tried on the candidates that fail only a quantisation rule (see refinement_candidates)
REFINE_BANDWIDTHS = (4.0, 1.5, 0.5)
REFINE_SHARE = 0.3  # the refinement's share of the linear pass's wall-time budget [-]
ENOUGH_FACTOR = 4  # the linear pass stops when this many times --budget distinct gain sets passed [-]
NC_GRID = (1, 4)
MID_RATIO = 1.5  # neighbouring horizons further apart than this get their geometric mean between them
LINEAR_BUDGET_S = 150.0  # wall-time budget of the linear pass [s]
MAX_WEIGHT = 0.25  # weight of the max error in the objective [-]
SEED_ANGLE_NOISE = 1e-5  # [rad]
LOW_ACCEL_NOISE = 1.0  # the extra Kalman estimate's process noise [rad/s^2]


def _interleaved(estimates) -> tuple:
    """Differentiators (fastest filter first) and Kalman filters (lowest noise first), in
    turn."""
    diff = sorted((e for e in estimates if e[0] == "differentiator"), key=lambda e: -e[1])
    kal = sorted((e for e in estimates if e[0] == "kalman"), key=lambda e: e[1])
    out = []
    for i in range(max(len(diff), len(kal))):
        out += [x[i] for x in (diff, kal) if i < len(x)]
    return tuple(out)


# The rules' estimates and the low-noise Kalman filter, interleaved by kind (the 50 Hz
# differentiator, the lowest-noise Kalman filter, the next differentiator, ...): the grid is
# walked coarse to fine, one axis step at a time, and the linear pass may stop early
# (ENOUGH_FACTOR), so the first step along this axis must reach a Kalman filter. In the
# rules' order (the three differentiators first) the two-link arm's tune stopped with
# differentiators only, and 15 of its 16 plant candidates swung at rest above the bound.
TUNE_SPEED_ESTIMATES = _interleaved(tuple(SPEED_ESTIMATES) + (("kalman", LOW_ACCEL_NOISE),))
RELIN_TWINS = 4  # relinearised twins of a plant pass with no feasible candidate
RELIN_SEGMENTS = 50  # models along the move of a relinearised twin [-]
DEFAULT_BUDGET = 12
DEFAULT_SEEDS = 3

# The nonlinear MPC's own grid (its [nmpc] keys; the linear pass analyses it through its
# linearisation at q0): R on the moves' increments, the rest-angle weight, the moves.
NMPC_CONTROLLERS = ("nmpc", "nmpc_std", "nmpc_preview")
NMPC_R_GRID = (1e-5, 1e-4, 1e-3)
NMPC_REST_GRID = (0.0, 3e-3, 1e-2, 3e-2)
NMPC_MOVES_GRID = (4, 8)
# The rules the nonlinear MPC's linear pass leaves to its plant pass. Its analysis is of
# the real-time iteration linearised at q0 without its rest-angle weight
# (NMPCController.linear_law zeroes Wq), i.e. of the law of the move, while the
# quantisation-angle rule is about holding the arm still at rest, where the weight is on.
# Measured on studies/paper_nmpc.toml: the move's law gives 0.0209 rad RMS on joint_B
# (the rule: 0.0083), the same law with the rest weight on every node 0.0022 rad RMS, and
# the plant 0.014 rad peak to peak at rest (about 6 x 0.0022). The plant pass measures the
# swing at rest itself (the swing bound), so that is where nmpc is judged on it.
NMPC_PLANT_RULES = ("quant_angle",)
SEARCH_KEYS = ("mpc.Np", "mpc.Nc", "mpc.move_steps", "mpc.R", "mpc.passive_weight", "mpc.passive_angle_weight", "estimator.kind",
               "nmpc.R", "nmpc.passive_rest_angle_weight", "nmpc.moves",
               "sensors.speed_filter_hz", "estimator.accel_noise", "mpc.relinearize_every")


@dataclass
class Candidate:
    id: int
    keys: dict  # section.key -> value: the overrides of the study
    source: str = "grid"  # "grid", "study" (the study's own tuning), "refine", "relin" (a relinearised twin) or "angle" (angle_tier)
    rho: float | None = None  # R / sum s(i)^2 of a grid candidate
    pw_factor: float | None = None  # passive_weight / w0 of a grid candidate
    pa_factor: float | None = None  # passive_angle_weight / a0 of a grid candidate
    linear: dict = field(default_factory=dict)
    unmet: list = field(default_factory=list)  # the rules.Unmet of the linear pass
    screen: str = ""  # "" when it passed the first pass, else the reason
    plant: dict | None = None  # aggregated over seeds, when run on the plant
    verdict: str = ""  # "" when it met every constraint on the plant, else the reason
    objective: float = math.nan
    chosen: bool = False


@dataclass
class TuneResult:
    config: object  # the target's StudyConfig
    controller: str
    candidates: list
    kept: list  # the candidates run on the plant
    chosen: Candidate | None
    tuned: object | None  # the chosen candidate's StudyConfig
    seeds: int
    swing_bound: float
    effort: float
    std_ratio: float = STD_RATIO
    wall_s: float = 0.0
    workers: int = 0
    best: Candidate | None = None  # the chosen candidate, or the nearest to the rules when none met them


def _round(v: float, digits: int = 4) -> float:
    return float(f"{v:.{digits}g}")


def _scalar_or_list(values):
    values = [_round(v) for v in values]
    return values if len(values) > 1 else values[0]


def effort_limit(config, robot) -> float:
    """The smallest torque limit of the study's inputs [N m]."""
    n_in = robot.n_in
    u_max = np.broadcast_to(np.asarray(robot.effort_limit if config.mpc.u_max is None else config.mpc.u_max,
                                       float), (n_in,))
    u_min = -u_max if config.mpc.u_min is None else np.broadcast_to(np.asarray(config.mpc.u_min, float), (n_in,))
    return float(min(np.min(u_max), np.min(-u_min)))


def passive_weight_scale(config, lm) -> np.ndarray:
    """w0_p per passive joint (:func:`mbctl.rules.passive_weight_scale`)."""
    return rules.passive_weight_scale(config.mpc.Q, lm)


def _has_angle_weight() -> bool:
    return any(f.name == "passive_angle_weight" for f in dataclasses.fields(MPCConfig))


def with_midpoints(horizons, own: int) -> list[int]:
    """The rules' horizons, the study's own, and the geometric mean of each neighbouring
    pair more than ``MID_RATIO`` apart: the rules' multiples are a factor of two apart. On
    the upright pendubot (Nc 4, rho 1e-5, Kalman 1.1e-4) Np 900, between the rules' 673 and
    1345, decays at 1.13 /s with 0.64 % quantisation torque, against 0.84 /s and 2.3 % at
    673 (on the plant, though, the midpoint 951's candidates tracked worse than 673's)."""
    hs = sorted(set(int(h) for h in horizons))
    out = set(hs) | {int(own)}
    for a, b in zip(hs, hs[1:]):
        if b > MID_RATIO * a:
            out.add(int(round(math.sqrt(a * b))))
    return sorted(out)


def candidate_grid(config, prepared, fixed: set) -> list[Candidate]:
    """The study's own tuning, then the grid of the module docstring, round-robin over the
    horizons."""
    lm = prepared.lm
    vf = VelocityForm(lm)
    ts = config.ts
    n_sign = final_sign_step(horizon_sum(vf, int(round(2.0 / ts))))
    horizons = [config.mpc.Np] if "mpc.Np" in fixed else with_midpoints(rules.horizons(lm, n_sign), config.mpc.Np)
    w0 = passive_weight_scale(config, lm)
    factors = [None] if ("mpc.passive_weight" in fixed or w0.size == 0) else list(PW_FACTORS)
    a0 = rules.passive_angle_weight_scale(config.mpc.Q, lm)
    estimates = [None] if rules.user_estimate(fixed) else list(TUNE_SPEED_ESTIMATES)
    angle = [None] if ("mpc.passive_angle_weight" in fixed or a0.size == 0 or not _has_angle_weight()) \
        else list(PA_FACTORS)
    unstable = rules.unstable_time_constant(lm) is not None
    if unstable:
        # an upright arm: the encoder noise through a balancing gain is what decides its
        # designs, so the grid starts from the Kalman estimates, the lowest process noise
        # first. (Not from the strongest angle weight: on the upright pendubot none of
        # 1765 candidates with 1 or 10 a0 was stable, against 165 of 603 with 0 or 0.1 a0;
        # nor with Nc 1: 0 of 701.)
        if estimates != [None]:
            estimates = sorted(estimates, key=lambda e: (e[0] != "kalman", e[1] if e[0] == "kalman" else -e[1]))
    ncs = [None] if "mpc.Nc" in fixed else list(NC_GRID)
    if unstable and ncs != [None]:
        ncs = sorted(ncs, reverse=True)  # the designs nearest to the rules on every upright arm had Nc 4
    per_np: dict = {}
    for Np in horizons:
        sq = rules.r_scale(vf, Np)
        rows = per_np[Np] = []
        for Nc in ncs:
            if Nc is not None and Nc > Np:
                continue
            rhos = [None] if "mpc.R" in fixed else (list(RHO_GRID) if (Nc or config.mpc.Nc) <= 1
                                                    else list(RHO_GRID_LOW) + list(RHO_GRID))
            for rho in rhos:
                for ia, pa in enumerate(angle):
                    for iw, factor in enumerate(factors):
                        for ie, est in enumerate(estimates):
                            keys = {"mpc.Np": int(Np)}
                            if Nc is not None:
                                keys["mpc.Nc"] = int(Nc)
                            if rho is not None:
                                keys["mpc.R"] = _scalar_or_list(rho * sq)
                            if factor is not None:
                                keys["mpc.passive_weight"] = _scalar_or_list(factor * w0) if factor else 0.0
                            if pa is not None:
                                keys["mpc.passive_angle_weight"] = _scalar_or_list(pa * a0) if pa else 0.0
                            if est is not None:
                                keys.update(rules.estimate_keys(est))
                            rows.append((ia + iw + ie, len(rows), keys, rho, factor, pa))
        # coarse to fine: every (Nc, rho) with no passive weight and the first estimate, then
        # those one axis away from it, and so on (what a time budget cuts is the fine end)
        rows.sort(key=lambda row: row[:2])
    out = [Candidate(0, {}, source="study")]
    depth = 0
    while any(len(rows) > depth for rows in per_np.values()):
        for Np in horizons:
            if len(per_np[Np]) > depth:
                _rank, _i, keys, rho, factor, pa = per_np[Np][depth]
                out.append(Candidate(len(out), keys, rho=rho, pw_factor=factor, pa_factor=pa))
        depth += 1
    return out


def nmpc_candidate_grid(config, fixed: set, has_passive: bool = True) -> list[Candidate]:
    """The nonlinear MPC's grid: NMPC_R_GRID x NMPC_REST_GRID x NMPC_MOVES_GRID over its
    [nmpc] keys (a key fixed with --set is taken out), with its Kalman estimator; the
    study's own tuning first."""
    rs = [None] if "nmpc.R" in fixed else list(NMPC_R_GRID)
    rests = [None] if ("nmpc.passive_rest_angle_weight" in fixed or not has_passive) else list(NMPC_REST_GRID)
    moves = [None] if "nmpc.moves" in fixed else [m for m in NMPC_MOVES_GRID if m <= config.section("nmpc").intervals]
    out = [Candidate(0, {}, source="study")]
    for R in rs:
        for rest in rests:
            for mv in moves:
                keys = {} if any(k.startswith("estimator.") for k in fixed) else {"estimator.kind": "kalman"}
                if R is not None:
                    keys["nmpc.R"] = float(R)
                if rest is not None:
                    keys["nmpc.passive_rest_angle_weight"] = float(rest)
                if mv is not None:
                    keys["nmpc.moves"] = int(mv)
                out.append(Candidate(len(out), keys))
    return out


def kalman_noise_for(config, prepared, bandwidth: float) -> float:
    """The Kalman process noise [rad/s^2] whose filter has about the ``bandwidth`` [rad/s]
    on the arm's encoders: a = sigma_q w^2, sigma_q = one count / sqrt(12) of the passive
    joints (the noisiest; every joint when none is passive). For a position-and-speed
    Kalman filter of acceleration noise a and angle noise sigma the bandwidth is about
    sqrt(a / sigma)."""
    res = np.broadcast_to(np.asarray(config.sensors.resolutions(prepared.model_robot), float),
                          (prepared.lm.n,))
    passive = list(prepared.lm.robot.passive)
    sigma = float(np.max(res[passive] if passive else res)) / math.sqrt(12.0)
    return _round(max(sigma, 1e-12) * bandwidth**2, 3)


QUANT_RULES = {"quant_torque", "quant_angle"}


def refinement_candidates(candidates, config, prepared, fixed: set, first_id: int) -> list[Candidate]:
    """The second stage of the linear pass: the candidates that fail only a quantisation
    rule (stable, decaying fast enough), each once more with a Kalman estimate of lower
    process noise (``REFINE_BANDWIDTHS``, :func:`kalman_noise_for`): with the model's own
    Kalman filter the loop's poles are the controller's and the filter's (separation), and
    a filter that trusts the model more passes on less encoder noise through a balancing
    gain. On the upright pendubot (Np 600, Nc 4, R 1e-3, passive weight 1e-3): process noise
    1, 0.1, 0.01, 0.001 rad/s^2 give 125, 17, 3.4 and 1.8 % quantisation torque at the same
    decay (-0.96 /s). One new candidate per gain set (Np, Nc, R, the weights) and noise, the
    nearest to the rules (by shortfall) first; none when the user fixed the estimate."""
    if rules.user_estimate(fixed):
        return []
    near = sorted((c for c in candidates if c.unmet and c.linear.get("stable")
                   and {u.rule for u in c.unmet} <= QUANT_RULES),
                  key=lambda c: c.linear.get("shortfall", math.inf))
    noises = [kalman_noise_for(config, prepared, w) for w in REFINE_BANDWIDTHS]
    seen, out = set(), []
    for c in near:
        gains = {k: v for k, v in c.keys.items() if not k.startswith(("estimator.", "sensors."))}
        sig = repr(sorted(gains.items()))
        if sig in seen:
            continue
        seen.add(sig)
        for a in noises:
            keys = {**gains, "estimator.kind": "kalman", "estimator.accel_noise": a}
            out.append(Candidate(first_id + len(out), keys, source="refine", rho=c.rho, pw_factor=c.pw_factor,
                                 pa_factor=c.pa_factor))
    return out


def screen(res, swing_bound: float) -> str:
    """Why a candidate fails the first pass ("" when it passes): the first unmet rule of
    :func:`mbctl.rules.linear_unmet` ("unstable" for the stability rule)."""
    unmet = rules.linear_unmet(res, swing_bound)
    if not unmet:
        return ""
    return "unstable" if unmet[0].rule == "stable" else unmet[0].rule


SCREEN_TEXT = {
    "unstable": "an unstable (or marginal) linear closed loop",
    "decay": f"a closed loop decaying slower than {MIN_DECAY} /s",
    "quant_torque": f"applied quantisation torque above {QUANT_PCT:g} % of the effort limit",
    "quant_angle": "quantisation-driven passive joint angle above {:.3g} rad RMS",
    "robust": f"a closed loop unstable with every spring {100 * rules.ROBUST_STIFFNESS:g} % off nominal",
    "failed": "a controller that cannot be built",
    "budget": "left out by the linear pass's time budget",
    "enough": "not analysed: the linear pass had found enough survivors",
}


def gain_signature(cand: Candidate) -> tuple:
    """The controller's keys of a candidate (its speed estimate left out)."""
    return tuple(str(cand.keys.get(k)) for k in ("mpc.Np", "mpc.Nc", "mpc.move_steps", "mpc.R", "mpc.passive_weight",
                                                  "mpc.passive_angle_weight", "mpc.relinearize_every",
                                                  "nmpc.R", "nmpc.passive_rest_angle_weight", "nmpc.moves"))


def passed_gain_sets(candidates) -> int:
    """How many distinct gain sets passed the linear pass."""
    return len({gain_signature(c) for c in candidates if not c.screen and c.linear})


def survivors_counter(budget: int, already=()):
    """``enough(cand)`` for :func:`linear_pass`: True once ``ENOUGH_FACTOR * budget``
    distinct gain sets (:func:`gain_signature`) have passed, counting ``already``."""
    seen = {gain_signature(c) for c in already if not c.screen and c.linear}
    need = ENOUGH_FACTOR * budget

    def enough(cand: Candidate) -> bool:
        if not cand.screen and cand.linear:
            seen.add(gain_signature(cand))
        return len(seen) >= need

    return enough


def linear_pass(raw: dict, config, candidates, prepared, swing_bound: float, progress=None,
                budget_s: float | None = None, analysed: str = "std", stop=None, enough=None) -> None:
    """Fill ``linear``, ``unmet`` and ``screen`` of every candidate (within ``budget_s`` of
    wall time: the rest get screen "budget"); ``analysed``: the controller whose loop is
    analysed (std, erd and preview share theirs; nmpc has its own). ``enough(cand)``,
    called after each candidate, True when the pass has found enough (the rest get screen
    "enough"); ``stop()`` the same without a candidate (mbctl.prescreen's shared flag)."""
    import time

    t0 = time.perf_counter()
    ctrls: dict = {}  # controllers shared by the candidates that differ only in the speed filter
    done = False
    for i, cand in enumerate(candidates):
        done = done or (stop is not None and stop())
        if done:
            cand.screen = "enough"
        elif budget_s is not None and time.perf_counter() - t0 > budget_s:
            cand.screen = "budget"
        else:
            try:
                cfg = study_from_dict(raw, None, cand.keys)
                res = analyze_candidate(cfg, prepared, ctrls, analysed)
            except (MbctlError, np.linalg.LinAlgError, ValueError) as exc:
                # (scipy's Riccati solver raises ValueError on an ill-conditioned pair: a
                # Kalman filter of very low process noise on the 16-link chain)
                cand.screen = "failed"
                cand.linear = {"error": str(exc)}
            else:
                cand.linear = {
                    "stable": res.status == "stable",
                    "growth_rate_per_s": float(res.growth_rate_per_s),
                    "dominant_hz": float(res.dominant_hz),
                    "quant_torque_pct": float(max(res.quantization_torque_applied_pct)),
                    "quant_angle_rms_rad": rules.passive_quant_angle(res),
                    "shortfall": rules.shortfall(res, swing_bound),
                }
                cand.unmet = rules.linear_unmet(res, swing_bound)
                if analysed in NMPC_CONTROLLERS:  # see NMPC_PLANT_RULES
                    cand.unmet = [u for u in cand.unmet if u.rule not in NMPC_PLANT_RULES]
                cand.screen = "" if not cand.unmet else ("unstable" if cand.unmet[0].rule == "stable"
                                                         else cand.unmet[0].rule)
            done = enough is not None and enough(cand)
        if progress is not None:
            progress(i + 1, len(candidates))


def screen_stages(raw, base, candidates, prepared, swing_bound: float, budget: int, t0: float,
                  linear_budget_s: float, *, workers: int, analysed: str, fixed: set, progress=None,
                  echo=None) -> None:
    """The linear pass in its stages, on the parallel pre-screen (:mod:`mbctl.prescreen`),
    within ``linear_budget_s`` from ``t0`` and until ``ENOUGH_FACTOR * budget`` distinct
    gain sets passed: the grid (1 - ``REFINE_SHARE`` of the budget); the refinement of the
    quantisation-only failures (:func:`refinement_candidates`); then the grid's candidates
    that the budget left out, with the time that is left."""
    import time

    def run(cands, budget_s):
        prescreen.linear_pass_parallel(raw, base, cands, prepared, swing_bound, progress, workers=workers,
                                       serial=linear_pass, budget_s=budget_s, analysed=analysed,
                                       enough=survivors_counter(budget, candidates))

    need = ENOUGH_FACTOR * budget
    run(candidates, linear_budget_s * (1.0 - REFINE_SHARE))
    if passed_gain_sets(candidates) >= need:
        return
    refine = [] if analysed != "std" else refinement_candidates(candidates, base, prepared, fixed, len(candidates))
    if refine:
        left = max(0.0, linear_budget_s - (time.perf_counter() - t0))
        if echo:
            n_q = len({gain_signature(c) for c in refine})
            echo(f"tune: {n_q} gain sets fail only a quantisation rule; {len(refine)} candidates with a "
                 f"lower-noise Kalman estimate (budget {left:.0f} s)")
        candidates.extend(refine)
        run(refine, left)
        if passed_gain_sets(candidates) >= need:
            return
    # what the budget left out of the grid gets the time the refinement did not use
    rest = [c for c in candidates if c.screen == "budget" and c.source != "refine"]
    left = linear_budget_s - (time.perf_counter() - t0)
    if rest and left > 1.0:
        run(rest, left)


def select(candidates, budget: int) -> list[Candidate]:
    """The study's own tuning if it survived, then ``budget`` survivors round-robin over
    the (Np, R) groups, smallest rho first, fastest decay first within a group (see the
    module docstring)."""
    survivors = sorted((c for c in candidates if not c.screen), key=lambda c: c.linear["growth_rate_per_s"])
    study = [c for c in survivors if c.source == "study"]
    seen, groups = set(), {}
    for c in survivors:
        if c.source == "study":
            continue
        sig = tuple(str(c.keys.get(k)) for k in ("mpc.Np", "mpc.Nc", "mpc.move_steps", "mpc.R", "mpc.passive_weight",
                                                  "mpc.passive_angle_weight"))
        if sig in seen:  # another speed estimate of the same weights: the faster-decaying one stays
            continue
        seen.add(sig)
        groups.setdefault((c.keys.get("mpc.Np"), c.rho), []).append(c)
    order = sorted(groups, key=lambda g: (g[1] if g[1] is not None else 0.0, g[0] or 0))
    kept = []
    depth = 0
    while len(kept) < budget and any(len(groups[g]) > depth for g in order):
        for g in order:
            if len(groups[g]) > depth and len(kept) < budget:
                kept.append(groups[g][depth])
        depth += 1
    return study + kept


def seed_keys(config, seeds: int) -> list[dict]:
    """Seed 0: the study's own sensors; seed k >= 1: angle noise with sensors.seed."""
    noise = config.sensors.angle_noise or SEED_ANGLE_NOISE
    return [{}] + [{"sensors.seed": config.sensors.seed + k, "sensors.angle_noise": noise}
                   for k in range(1, seeds)]


def objective(e_rms: float, e_max: float) -> float:
    return e_rms + MAX_WEIGHT * e_max


def plant_pass(raw: dict, kept, controller: str, seeds: int, swing_bound: float, effort: float, *,
               std_ratio: float = 0.0, scheduler=None, workers=None, progress=None):
    """Run every kept candidate with every seed through the sweep machinery; fill
    ``plant``, ``verdict`` and ``objective``. Returns the sweep's result."""
    seed_sets = seed_keys(_config_of(raw), seeds)
    cases, owner = [], []
    for cand in kept:
        for s, extra in enumerate(seed_sets):
            cases.append({**cand.keys, **extra})
            owner.append((cand, s))
    keys = list(dict.fromkeys(k for case in cases for k in case))
    plan = SweepPlan(keys=keys, cases=cases)
    configs = case_configs(raw, "", plan)
    with_std = std_ratio > 0 and controller != "std"
    controllers = [controller, "std"] if with_std else [controller]
    result = run_sweep(raw, "", plan, controllers, scheduler=scheduler, workers=workers,
                       progress=progress, configs=configs)
    rows = {r["case"]: r for r in result.rows if r["controller"] == controller}
    std_rows = {r["case"]: r for r in result.rows if r["controller"] == "std"}
    per: dict = {}
    per_std: dict = {}
    for i, (cand, _s) in enumerate(owner):
        per.setdefault(cand.id, []).append(rows.get(i, {"status": "failed", "error": "no result"}))
        if i in std_rows:
            per_std.setdefault(cand.id, []).append(std_rows[i])
    for cand in kept:
        runs = per[cand.id]
        ok = [r for r in runs if r["status"] == "ok"]

        def vals(key, rs=ok):
            return [float(r[key]) for r in rs if r.get(key) is not None]

        plant = {"seeds_ok": len(ok), "seeds": len(runs)}
        if ok:
            plant.update({
                "e_rms_mm": float(np.mean(vals("e_rms_mm"))),
                "e_max_mm": float(np.mean(vals("e_max_mm"))),
                "e_max_worst_mm": float(np.max(vals("e_max_mm"))),
                "e_rms_worst_mm": float(np.max(vals("e_rms_mm"))),
                "tau_rms_nm": float(np.mean(vals("tau_rms_nm"))),
                "tau_max_nm": float(np.max(vals("tau_max_nm"))),
                "passive_swing_rad": float(np.max(vals("passive_swing_rad"))),
                "tip_vibration_mm": float(np.max(vals("tip_vibration_mm"))),
            })
            cand.objective = objective(plant["e_rms_mm"], plant["e_max_mm"])
            std_ok = [float(r["e_rms_mm"]) for r in per_std.get(cand.id, [])
                      if r["status"] == "ok" and r.get("e_rms_mm") is not None]
            if std_ok:
                plant["std_e_rms_mm"] = float(np.mean(std_ok))
                plant["std_ratio"] = plant["e_rms_mm"] / plant["std_e_rms_mm"]
        bad = [r for r in runs if r["status"] != "ok"]
        if bad:
            cand.verdict = f"{bad[0]['status']} on {len(bad)} of {len(runs)} seeds ({bad[0].get('error', '')})"
        elif plant["passive_swing_rad"] > swing_bound:
            cand.verdict = f"passive swing {plant['passive_swing_rad']:.3g} rad > {swing_bound:g}"
        elif plant["tau_max_nm"] > TAU_MARGIN * effort:
            cand.verdict = f"tau_max {plant['tau_max_nm']:.3g} N m reaches the effort limit {effort:g}"
        elif with_std and plant.get("std_ratio", 0.0) > std_ratio:
            cand.verdict = f"{controller}/std RMS ratio {plant['std_ratio']:.3g} > {std_ratio:g}"
        cand.plant = plant
    return result


def relin_every(prepared) -> int:
    """Steps between relinearisations of a twin: ``RELIN_SEGMENTS`` models along the move."""
    r = np.asarray(prepared.r)
    moving = np.flatnonzero(np.any(np.abs(r - r[-1]) > 1e-12, axis=1))
    move_steps = int(moving[-1]) + 1 if moving.size else r.shape[0]
    return max(1, int(np.ceil(move_steps / RELIN_SEGMENTS)))


def relin_twins(kept, every: int, first_id: int, n: int = RELIN_TWINS) -> list[Candidate]:
    """The relinearised twins of the module docstring: of the candidates run on every seed
    without failing, those within the swing and torque bounds (verdict "" or the RMS ratio)
    by objective, then the others by swing."""
    ran = [c for c in kept if c.plant and c.plant.get("seeds_ok") == c.plant.get("seeds")
           and math.isfinite(c.objective)]
    ratio_only = sorted((c for c in ran if not c.verdict or "RMS ratio" in c.verdict), key=lambda c: c.objective)
    rest = sorted((c for c in ran if c not in ratio_only), key=lambda c: c.plant["passive_swing_rad"])
    out = []
    for c in (ratio_only + rest)[:n]:
        out.append(Candidate(first_id + len(out), {**c.keys, "mpc.relinearize_every": int(every)}, source="relin",
                             rho=c.rho, pw_factor=c.pw_factor))
    return out


def _config_of(raw: dict):
    return study_from_dict(raw, None)


def tune(config, controller: str = "erd", *, budget: int = DEFAULT_BUDGET, seeds: int = DEFAULT_SEEDS,
         swing_bound: float = SWING_BOUND, std_ratio: float = STD_RATIO, fixed: set | None = None,
         scheduler=None, workers=None, linear_budget_s: float = LINEAR_BUDGET_S,
         progress_linear=None, progress_plant=None, echo=None) -> TuneResult:
    """The two passes of the module docstring on the study ``config`` (resolved)."""
    import time

    if budget < 1:
        raise ConfigError(f"--budget {budget}; expected >= 1")
    if seeds < 1:
        raise ConfigError(f"--seeds {seeds}; expected >= 1")
    if not swing_bound > 0:
        raise ConfigError(f"--swing-bound {swing_bound}; expected > 0 rad")
    if not std_ratio >= 0:
        raise ConfigError(f"--std-ratio {std_ratio}; expected >= 0 (0 drops the check)")
    check_controllers(config, [controller])
    if controller == "bench2":
        raise ConfigError("mbctl tune tunes std, erd or preview; bench2's band is outside the linear first pass")
    t0 = time.perf_counter()
    raw = study_table(config)
    base = _config_of(raw)
    prepared = prepare(base)
    robot = prepared.model_robot
    effort = effort_limit(base, robot)
    nonlinear = controller in NMPC_CONTROLLERS
    if nonlinear:
        candidates = nmpc_candidate_grid(base, set(fixed or ()), has_passive=bool(len(robot.passive)))
    else:
        candidates = candidate_grid(base, prepared, set(fixed or ()))
    screen_workers = prescreen.default_workers() if workers is None else int(workers)
    if echo:
        echo(f"tune: first pass, {len(candidates)} candidates on the linear analysis "
             f"(budget {linear_budget_s:g} s, {screen_workers} processes; it stops at "
             f"{ENOUGH_FACTOR * budget} passing gain sets)")
    screen_stages(raw, base, candidates, prepared, swing_bound, budget, t0, linear_budget_s,
                  workers=screen_workers, analysed=controller if nonlinear else "std", fixed=set(fixed or ()),
                  progress=progress_linear, echo=echo)
    kept = select(candidates, budget)
    result = TuneResult(base, controller, candidates, kept, None, None, seeds, swing_bound, effort, std_ratio)
    if not kept:
        result.best = best_candidate(result)
        if result.best is not None:
            result.tuned = study_from_dict(raw, None, result.best.keys)
        result.wall_s = time.perf_counter() - t0
        return result
    if echo:
        n_pass = sum(1 for c in candidates if not c.screen)
        with_std = " (and std)" if std_ratio > 0 and controller != "std" else ""
        echo(f"tune: {n_pass} passed; plant pass, {len(kept)} candidates x {seeds} seeds of {controller}{with_std} "
             f"on {scheduler or 'a local cluster'}")
    sweep = plant_pass(raw, kept, controller, seeds, swing_bound, effort, std_ratio=std_ratio, scheduler=scheduler,
                       workers=workers, progress=progress_plant)
    result.workers = sweep.workers
    feasible = [c for c in kept if not c.verdict and math.isfinite(c.objective)]
    if not feasible and not nonlinear and "mpc.relinearize_every" not in (fixed or ()) \
            and base.mpc.relinearize_every == 0:
        twins = relin_twins(kept, relin_every(prepared), len(candidates))
        if twins:
            candidates.extend(twins)
            if echo:
                echo(f"tune: no candidate met every constraint; relinearised twins of {len(twins)} "
                     f"(mpc.relinearize_every = {twins[0].keys['mpc.relinearize_every']}) on the linear analysis")
            prescreen.linear_pass_parallel(raw, base, twins, prepared, swing_bound, progress_linear,
                                           workers=screen_workers, serial=linear_pass)
            passed = [c for c in twins if not c.screen]
            if passed:
                if echo:
                    echo(f"tune: plant pass, {len(passed)} relinearised twins x {seeds} seeds")
                plant_pass(raw, passed, controller, seeds, swing_bound, effort, std_ratio=std_ratio,
                           scheduler=scheduler, workers=workers, progress=progress_plant)
                kept.extend(passed)
                feasible = [c for c in passed if not c.verdict and math.isfinite(c.objective)]
    if not feasible and not nonlinear:
        tier = angle_tier(candidates, budget)
        if tier:
            if echo:
                echo(f"tune: no candidate met every constraint; plant pass, {len(tier)} designs that failed only "
                     f"the quantisation-angle rule (the lowest predicted angle first) x {seeds} seeds, judged "
                     "by the swing at rest measured on the plant")
            for c in tier:
                c.screen, c.unmet, c.source = "", [], "angle"
            plant_pass(raw, tier, controller, seeds, swing_bound, effort, std_ratio=std_ratio,
                       scheduler=scheduler, workers=workers, progress=progress_plant)
            kept.extend(tier)
            feasible = [c for c in tier if not c.verdict and math.isfinite(c.objective)]
    if feasible:
        best = min(feasible, key=lambda c: c.objective)
        best.chosen = True
        result.chosen = best
    result.best = result.chosen or best_candidate(result)
    if result.best is not None:
        result.tuned = study_from_dict(raw, None, result.best.keys)
    result.wall_s = time.perf_counter() - t0
    return result


def angle_tier(candidates, budget: int) -> list[Candidate]:
    """The plant pass's last tier: when no design that met every linear rule met every
    plant constraint, the ``budget`` designs (distinct gain sets) whose only unmet linear
    rule is ``quant_angle``, the lowest predicted angle first. That rule predicts the swing
    at rest from the loop's quantisation noise by a fixed ratio (rules.QUANT_ANGLE_FRACTION,
    1/8: the largest swing over RMS angle measured on six arms), which the derived defaults
    need because they never run the plant; the plant pass measures that swing against the
    same bound. Measured: at 1/8 the linear pass eliminated the design tune chose on
    robots/twolink.urdf at 1/6 (0.0075 rad RMS predicted, 0.041 rad swing on the plant)."""
    only = [c for c in candidates if c.unmet and all(u.rule == "quant_angle" for u in c.unmet)]
    only.sort(key=lambda c: c.linear.get("quant_angle_rms_rad", math.inf))
    out, seen = [], set()
    for c in only:
        sig = gain_signature(c)
        if sig not in seen:
            seen.add(sig)
            out.append(c)
        if len(out) == budget:
            break
    return out


def best_candidate(result: TuneResult) -> Candidate | None:
    """The candidate nearest to every rule when none meets them all: of those run on the
    plant, the first by (seeds failed, verdict, objective); else the linear pass's by
    :func:`mbctl.rules.shortfall`."""
    if result.chosen is not None:
        return result.chosen
    ran = [c for c in result.kept if c.plant is not None]
    if ran:
        return min(ran, key=lambda c: (c.plant.get("seeds", 0) - c.plant.get("seeds_ok", 0),
                                       c.objective if math.isfinite(c.objective) else math.inf))
    judged = [c for c in result.candidates if "shortfall" in c.linear]
    return min(judged, key=lambda c: c.linear["shortfall"]) if judged else None


def study_table(config) -> dict:
    """The raw table of a resolved study, with the sidecar's absolute path, so that the
    study (and tuned.toml) runs from any directory."""
    raw = config.to_dict()
    robot = Robot.load(config.robot, config.sidecar, urdf_text=config.robot_text, sidecar_text=config.sidecar_text)
    if robot.sidecar.path is not None:
        raw["study"]["sidecar"] = str(Path(robot.sidecar.path).resolve())
    return raw


# ------------------------------------------------------------------------------ outputs
def failure_message(result: TuneResult) -> str:
    """Which constraint eliminated every candidate."""
    from collections import Counter

    if not result.kept:
        counts = Counter(c.screen for c in result.candidates)
        parts = []
        for reason, n in counts.most_common():
            text = SCREEN_TEXT.get(reason, reason)
            if reason == "quant_angle":
                text = text.format(QUANT_ANGLE_FRACTION * result.swing_bound)
            parts.append(f"{n} {text}")
        best = [c for c in result.candidates if c.linear.get("stable")]
        tail = ""
        if best:
            b = min(best, key=lambda c: c.linear["growth_rate_per_s"])
            tail = (f"; the fastest-decaying stable one decays at {b.linear['growth_rate_per_s']:+.2f} /s with "
                    f"{b.linear['quant_torque_pct']:.1f} % quantisation torque")
        judged = sum(1 for c in result.candidates if c.screen != "budget")
        return (f"no candidate passed the linear first pass ({judged} of {len(result.candidates)} analysed): "
                + ", ".join(parts) + tail)
    from collections import Counter as C2

    def kind(v: str) -> str:
        for word, label in (("passive swing", "passive swing over the bound"), ("tau_max", "reaching the effort limit"),
                            ("RMS ratio", "RMS error over the std ratio"), ("diverged", "diverged"), ("failed", "failed")):
            if word in v:
                return label
        return v

    kinds = C2(kind(c.verdict) for c in result.kept)
    swings = [c.plant.get("passive_swing_rad") for c in result.kept if c.plant and "passive_swing_rad" in c.plant]
    detail = ", ".join(f"{n} {k}" for k, n in kinds.most_common())
    tail = f"; the smallest passive swing was {min(swings):.3g} rad (bound {result.swing_bound:g})" if swings else ""
    ratios = [c.plant["std_ratio"] for c in result.kept if c.plant and "std_ratio" in c.plant]
    if ratios:
        tail += f"; the smallest {result.controller}/std RMS ratio was {min(ratios):.3g}"
    return (f"none of the {len(result.kept)} candidates run on the plant met every constraint ({detail})" + tail)


RULE_ROWS = (  # (rule, what it asks, the key of the value to minimise, where it is measured)
    ("stable", "a stable linear closed loop", "growth_rate_per_s", "linear"),
    ("decay", f"decay >= {MIN_DECAY:g} /s", "growth_rate_per_s", "linear"),
    ("quant_torque", f"applied quantisation torque <= {QUANT_PCT:g} % of the effort limit", "quant_torque_pct",
     "linear"),
    ("quant_angle", "quantisation-driven joint angle <= {:.3g} rad RMS", "quant_angle_rms_rad", "linear"),
    ("status", "status ok on every seed", "seeds_failed", "plant"),
    ("swing", "passive swing at rest <= {:g} rad", "passive_swing_rad", "plant"),
    ("tau_max", "tau_max <= {:g} x the effort limit", "tau_max_nm", "plant"),
    ("std_ratio", "RMS error <= {:g} x std's", "std_ratio", "plant"),
)


def rule_table(result: TuneResult) -> list[dict]:
    """Why each rule failed: per rule, how many candidates it eliminated and the best value
    any candidate reached (the smallest growth rate, quantisation figure, swing, ...)."""
    rows = []
    judged = [c for c in result.candidates if c.linear and "growth_rate_per_s" in c.linear]
    stable = [c for c in judged if c.linear.get("stable")]
    ran = [c for c in result.kept if c.plant is not None]
    for rule, text, key, where in RULE_ROWS:
        if rule == "quant_angle":
            text = text.format(QUANT_ANGLE_FRACTION * result.swing_bound)
        elif rule == "swing":
            text = text.format(result.swing_bound)
        elif rule == "tau_max":
            text = text.format(TAU_MARGIN)
        elif rule == "std_ratio":
            text = text.format(result.std_ratio)
        if where == "linear":
            failed = sum(1 for c in judged if any(u.rule == rule for u in c.unmet))
            pool = judged if rule == "stable" else stable
            vals = [c.linear[key] for c in pool if math.isfinite(c.linear.get(key, math.nan))]
        else:
            if rule == "status":
                failed = sum(1 for c in ran if c.plant.get("seeds_ok", 0) < c.plant.get("seeds", 0))
                vals = [c.plant.get("seeds", 0) - c.plant.get("seeds_ok", 0) for c in ran]
            else:
                word = {"swing": "passive swing", "tau_max": "tau_max", "std_ratio": "RMS ratio"}[rule]
                failed = sum(1 for c in ran if word in c.verdict)
                vals = [c.plant[key] for c in ran if key in c.plant]
        rows.append({"rule": rule, "asks": text, "where": where, "failed": failed,
                     "candidates": len(judged) if where == "linear" else len(ran),
                     "best": min(vals) if vals else None})
    return rows


def format_rule_table(result: TuneResult) -> str:
    lines = ["why each rule failed (candidates it eliminated, the best value any candidate reached):"]
    rows = rule_table(result)
    w = max(len(r["asks"]) for r in rows)
    for r in rows:
        best = "-" if r["best"] is None else f"{r['best']:.4g}"
        lines.append(f"  {r['asks'].ljust(w)}  {r['where']:6s}  failed {r['failed']:4d} of {r['candidates']:4d}  "
                     f"best {best}")
    return "\n".join(lines)


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.10g}"  # (6 digits lost 1e-6 of an RMS error)
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


CSV_COLUMNS = ("id", "source", "Np", "Nc", "relinearize_every", "rho", "R", "pw_factor", "passive_weight",
               "pa_factor", "passive_angle_weight", "estimator", "speed_filter_hz", "accel_noise",
               "stable", "growth_rate_per_s", "dominant_hz", "quant_torque_pct", "quant_angle_rms_rad",
               "screen", "unmet", "plant_run", "seeds_ok", "e_rms_mm", "e_max_mm", "e_rms_worst_mm", "e_max_worst_mm",
               "tau_rms_nm", "tau_max_nm", "passive_swing_rad", "tip_vibration_mm", "std_e_rms_mm", "std_ratio",
               "objective", "verdict",
               "chosen")


def candidate_row(cand: Candidate, config) -> dict:
    """The resolved values of a candidate's keys (the study's where it sets none)."""
    k = cand.keys
    kind = k.get("estimator.kind", config.estimator.kind)
    row = {
        "id": cand.id, "source": cand.source, "rho": cand.rho, "pw_factor": cand.pw_factor,
        "Np": k.get("mpc.Np", config.mpc.Np), "Nc": k.get("mpc.Nc", config.mpc.Nc),
        "relinearize_every": k.get("mpc.relinearize_every", config.mpc.relinearize_every),
        "R": k.get("mpc.R", config.mpc.R), "passive_weight": k.get("mpc.passive_weight", config.mpc.passive_weight),
        "pa_factor": cand.pa_factor,
        "passive_angle_weight": k.get("mpc.passive_angle_weight", getattr(config.mpc, "passive_angle_weight", None)),
        "unmet": "; ".join(u.text() for u in cand.unmet),
        "estimator": kind,
        "speed_filter_hz": k.get("sensors.speed_filter_hz", config.sensors.speed_filter_hz)
        if kind == "differentiator" else None,
        "accel_noise": k.get("estimator.accel_noise", config.estimator.accel_noise) if kind == "kalman" else None,
        **{key: cand.linear.get(key) for key in ("stable", "growth_rate_per_s", "dominant_hz",
                                                  "quant_torque_pct", "quant_angle_rms_rad")},
        "screen": cand.screen or "pass",
        "plant_run": cand.plant is not None,
        "verdict": ("ok" if not cand.verdict else cand.verdict) if cand.plant is not None else "",
        "objective": cand.objective if cand.plant is not None else None,
        "chosen": cand.chosen,
    }
    for key in ("seeds_ok", "e_rms_mm", "e_max_mm", "e_rms_worst_mm", "e_max_worst_mm", "tau_rms_nm",
                "tau_max_nm", "passive_swing_rad", "tip_vibration_mm", "std_e_rms_mm", "std_ratio"):
        row[key] = (cand.plant or {}).get(key)
    return row


def write_candidates(result: TuneResult, path: Path) -> Path:
    tmp = path.with_name(f".{path.name}.part")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for cand in result.candidates:
            row = candidate_row(cand, result.config)
            writer.writerow({c: _fmt(row[c]) for c in CSV_COLUMNS})
    os.replace(tmp, path)
    return path


def plot_pareto(result: TuneResult, path: Path) -> Path:
    """Tip error (RMS and max) against RMS torque for every candidate run on the plant."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 7), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 1, sharex=True)
    run = [c for c in result.kept if c.plant and "e_rms_mm" in c.plant]
    for ax, key, label in ((axes[0], "e_rms_mm", "RMS tip error [mm]"), (axes[1], "e_max_mm", "max tip error [mm]")):
        ok = [c for c in run if not c.verdict]
        bad = [c for c in run if c.verdict]
        if bad:
            ax.scatter([c.plant["tau_rms_nm"] for c in bad], [c.plant[key] for c in bad], marker="x",
                       color="0.6", label="violates a constraint")
        if ok:
            ax.scatter([c.plant["tau_rms_nm"] for c in ok], [c.plant[key] for c in ok], marker="o",
                       color="tab:blue", label="meets every constraint")
            pts = sorted((c.plant["tau_rms_nm"], c.plant[key]) for c in ok)
            front, best = [], math.inf
            for x, y in pts:  # non-dominated: less torque or less error
                if y < best:
                    front.append((x, y))
                    best = y
            ax.plot(*zip(*front), color="tab:blue", alpha=0.5, drawstyle="steps-post", label="Pareto front")
        if result.chosen is not None:
            c = result.chosen
            ax.scatter([c.plant["tau_rms_nm"]], [c.plant[key]], marker="*", s=250, color="tab:red",
                       zorder=5, label=f"chosen (candidate {c.id})")
        for c in run:
            ax.annotate(str(c.id), (c.plant["tau_rms_nm"], c.plant[key]), fontsize=7, alpha=0.7,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # (every candidate diverged: nothing to label)
            ax.legend(fontsize=8)
    axes[1].set_xlabel("RMS torque [N m]")
    axes[0].set_title(f"mbctl tune {result.config.name}: {result.controller}, {len(run)} candidates x "
                      f"{result.seeds} seeds (means over seeds)")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.part.png")
    fig.savefig(tmp)
    os.replace(tmp, path)
    return path


def write_tuned(result: TuneResult, path: Path) -> Path:
    """The chosen candidate's complete study (study.to_toml of its resolved StudyConfig),
    or, when none met every rule, the best one (:func:`best_candidate`), its header naming
    what it fails."""
    tuned = result.tuned
    d = study_table(tuned)
    c = result.best if result.chosen is None else result.chosen
    ok = result.chosen is not None
    d["study"]["name"] = f"{result.config.name}-{'tuned' if ok else 'best'}"
    controllers = list(d["study"]["controllers"])
    if result.controller not in controllers:
        controllers.append(result.controller)
    d["study"]["controllers"] = controllers
    head = [f"# Written by mbctl tune (candidate {c.id} of {len(result.candidates)}"
            + (f", objective {c.objective:.4g} = RMS + {MAX_WEIGHT:g} max [mm] of {result.controller}, means over "
               f"{result.seeds} seeds)." if math.isfinite(c.objective) else ").")]
    if not ok:
        why = "; ".join(u.text() for u in c.unmet) or c.verdict or c.screen
        head.append(f"# NOT a design that meets every rule: the nearest candidate found ({why}).")
    if c.plant and "e_rms_mm" in c.plant:
        head.append(f"# Plant pass: {result.controller} e_rms {c.plant['e_rms_mm']:.4g} mm, e_max "
                    f"{c.plant['e_max_mm']:.4g} mm, passive swing <= {c.plant['passive_swing_rad']:.3g} rad; "
                    f"linear: {c.linear['growth_rate_per_s']:+.3g} /s.")
    elif "growth_rate_per_s" in c.linear:
        head.append(f"# Linear: {c.linear['growth_rate_per_s']:+.3g} /s (not run on the plant).")
    head += [f"# Tuned keys: {', '.join(f'{k} = {_fmt(v)}' for k, v in c.keys.items()) or 'the study’s own'}.", ""]
    text = "\n".join(head) + to_toml(d)
    tmp = path.with_name(f".{path.name}.part")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
