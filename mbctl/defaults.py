"""Arm-derived defaults: a study for any URDF, sized and tuned from its linear model.

`mbctl study robots/<arm>.urdf` with no study file uses, in this order:

1. the study its sidecar names (``[defaults] study = "..."``): robots/twolink.toml names
   the paper's Table 1 study, so the paper's arm keeps the paper;
2. otherwise a study derived here from the arm itself, by these documented rules:

- **Reference.** A quintic rest-to-rest move of every output, centred on the outputs at
  q0, of total travel ``TRAVEL_FRACTION`` of the arm's reach (the summed distances from
  the first joint through every joint to the first output frame), shared equally among the
  outputs, shrunk if needed so that holding either end needs at most ``HOLD_FRACTION`` of
  the effort limit (gravity on an upright or a hanging arm). It lasts ``MOVE_PERIODS`` periods of the slowest vibration mode (within
  ``MOVE_TIME_RANGE``), and is followed by a rest of ``REST_PERIODS`` such periods (at
  least ``MIN_REST`` s, at most ``MAX_REST`` s), long enough to see a passive joint swing.
- **The design** (:mod:`mbctl.rules`: the horizon rule, the weight scaling, the speed
  estimates and the acceptance rules). First pass, Nc = 1: the horizons of
  :func:`mbctl.rules.horizons` (shortest first), for each the dimensionless weight rho of
  ``rules.RHO_CANDIDATES`` from the most aggressive, for each the speed estimates of
  ``rules.SPEED_ESTIMATES``; the first candidate that meets every acceptance rule of
  :func:`mbctl.rules.linear_unmet` is taken (within ``FIRST_PASS_BUDGET_S`` s of wall time).
- **When none does**, a second pass (a bounded automatic tune on the linear analysis, its
  budget ``SECOND_PASS_BUDGET_S`` s printed): a coordinate search (one key at a time, in
  the order ``SEARCH_AXES``, each key's best value kept, until a candidate meets every rule
  or no key improves :func:`mbctl.rules.shortfall`). It starts from the nearest first-pass
  candidate, then (on an arm without an unstable open-loop pole) from that candidate with
  the passive joints weighted (:func:`_damped_seed`, the long chains' designs), and, on an
  arm with an unstable open-loop pole, first from a balancing seed: the
  longest horizon, Nc the first of :func:`mbctl.rules.control_horizons` (a fraction of that
  pole's time constant) and the low-noise Kalman filter ``rules.BALANCE_ESTIMATE``. The
  keys: Np of the rules' horizons; Nc 1 or :func:`mbctl.rules.control_horizons`; rho of
  ``SECOND_RHO`` and ``R_ABSOLUTE_DECADES`` decades below it; the passive-speed weight at
  ``PASSIVE_FACTORS`` (up to 100) of its arm scale (:func:`mbctl.rules.passive_weight_scale`);
  the passive-angle weight at ``ANGLE_FACTORS`` of its own
  (:func:`mbctl.rules.passive_angle_weight_scale`; in the velocity form it is fed back
  integrated, u(k) = u(k-1) - K_o q_p - ..., and on the upright pendubot every design with
  it grew at +1.4 to +2.1 /s, so it is searched last); every speed estimate of
  ``rules.SPEED_ESTIMATES`` and ``rules.SECOND_ESTIMATES``.
- **The polish.** The first candidate that meets the rules is the least aggressive one that
  does (its decay near ``rules.MIN_DECAY``). From it, a coordinate search over
  ``POLISH_AXES`` (within ``POLISH_BUDGET_S`` s) keeps the design that meets every rule and
  decays fastest (each move at least ``POLISH_GAIN`` faster, its quantisation torque and
  angle at most the start's or ``POLISH_QUANT_SHARE`` of their bounds): a loop that settles faster
  tracks better (finger_edu: -0.62 /s and erd/std 0.30 before, -6.5 /s and 0.09 after, on
  the plant). ``mbctl tune``, which searches that space itself, gets the design unpolished.
- **When no candidate meets the rules**, the design returned is the one nearest to them
  (:func:`mbctl.rules.shortfall`), marked as failing: ``mbctl study`` then stops with exit
  status 1 and one message naming each unmet rule, the best value found and the command to
  run next (:func:`refusal`); ``mbctl analyze`` and ``mbctl tune`` start from it. A user
  who sets mpc.Np or mpc.R (``--set``) owns the design: it then runs, with the pre-flight's
  warnings.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from mbctl import rules
from mbctl.build import controller_context, prepare
from mbctl.controllers import make_controller
from mbctl.errors import MbctlError
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig
from mbctl.plant import Sensors
from mbctl.preflight import analyze_study
from mbctl.robot import Robot
from mbctl.studyconfig import study_from_dict
from mbctl.tracking import tracking_rms
from mbctl.velocity import VelocityForm, final_sign_step, horizon_sum

TRAVEL_FRACTION = 0.2  # total travel of the outputs / reach [-]
MOVE_PERIODS = 10.0  # move time in periods of the slowest vibration mode [-]
MOVE_TIME_RANGE = (1.0, 5.0)  # [s]
REST_PERIODS = 5.0
# Holding either end of the move may need at most this share of the effort limit, above
# the torque that holds q0: a fifth is the torque RMS bound of issue 17's rules, and half
# of it stays for the move and the balance. Measured on the upright pendubot: 20 % of the
# reach (0.6 m) needs 4.4 N m (22 % of its 20 N m) to hold each end, and every design
# found ran at 19.5-20.6 % RMS torque.
HOLD_FRACTION = 0.1
MIN_REST = 0.5  # [s]
# An open-loop mode of the driven joints (no spring: the motors hold them in closed loop)
# can be very slow: the UR5 with three inputs (robots/ur5_3in.toml) has one at 0.068 Hz,
# which gave a 73 s rest. The passive swing shows within a few seconds of rest.
MAX_REST = 5.0  # [s]
FIRST_PASS_BUDGET_S = 60.0  # wall-time budget of the first pass [s]
SECOND_PASS_BUDGET_S = 90.0  # wall-time budget of the second pass [s]
SECOND_RHO = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
R_ABSOLUTE_DECADES = 6  # the second pass also tries rho down to 10^-6 of SECOND_RHO[0]
# the passive-speed weight / its arm scale: up to 100, what the UR5's stiff elbow needed
# (Np 875, Nc 20: -0.54 /s; at 10 it decayed at 0.35 /s at best)
PASSIVE_FACTORS = (0.0, 0.1, 1.0, 10.0, 100.0)
ANGLE_FACTORS = (0.0, 0.1, 1.0)  # the passive-angle weight / its arm scale
DAMPED_SEED = (1.0, 0.1)  # the damped seed's passive-speed and passive-angle factors (see _damped_seed)
# the second pass's coordinate search: one key at a time, in this order
SEARCH_AXES = ("Nc", "pw", "est", "rho", "Np", "pa")
SEARCH_ORDER = ("Np", "Nc", "rho", "est", "pw", "pa")  # a candidate's keys, as trial_of takes them
# the polish of a design that meets the rules: the keys it varies, its budget, and the
# relative gain in decay rate a move must bring
POLISH_AXES = ("Nc", "est", "rho", "pw")
POLISH_BUDGET_S = 20.0
POLISH_GAIN = 0.05
# a move of the polish keeps the quantisation torque and angle at most the start's, or this
# share of their bounds: faster decay bought with encoder noise tracked worse on the plant
# (the upright pendubot: -1.36 -> -1.45 /s, quantisation 0.8 -> 2.8 %, erd/std 0.27 -> 0.37)
POLISH_QUANT_SHARE = 0.5
# the tracking search after the polish (_track_search): the keys it varies, in this order
# ("ms": the Nc moves consecutive or spread over the horizon), and its budget
TRACK_AXES = ("rho", "est", "Nc", "ms", "pw", "Np")
TRACK_BUDGET_S = 45.0
# the tracking search ends by this many seconds from the derivation's start, so that a
# study stays within 3 minutes on 2 cores (the first and second passes use up to 150 s)
DERIVE_BUDGET_S = 150.0
# kept for the names other modules import
MIN_DECAY = rules.MIN_DECAY
QUANT_PCT = rules.QUANT_PCT
QUANT_ANGLE = rules.QUANT_ANGLE


@dataclass
class Design:
    """What the derivation found: the raw study, and when no candidate met the rules, the
    unmet rules of the nearest one (``unmet`` empty: the design meets every rule)."""

    raw: dict
    unmet: list = field(default_factory=list)  # of rules.Unmet, of the design returned
    tried: int = 0
    searched: bool = True  # False when the user's keys left nothing to search
    wall_s: float = 0.0
    robot_spec: str = ""
    overrides: dict = field(default_factory=dict)


def reach(robot, q0: np.ndarray) -> float:
    """Summed distances from joint to joint to the first output frame at ``q0`` [m]."""
    import pinocchio as pin

    model, data = robot.model, robot.new_data()
    pin.forwardKinematics(model, data, q0)
    pin.updateFramePlacements(model, data)
    points = [data.oMi[j].translation.copy() for j in range(1, model.njoints)]
    points.append(data.oMf[robot.output_frame_ids[0]].translation.copy())
    return float(sum(np.linalg.norm(b - a) for a, b in zip(points, points[1:])))


def derived_reference(robot, lm) -> dict:
    """The [reference] table of the derived study (see the module docstring)."""
    modes = lm.modes()
    f_slow = modes[0].freq_hz if modes else 1.0
    period = 1.0 / f_slow
    lo, hi = MOVE_TIME_RANGE
    move = float(np.clip(MOVE_PERIODS * period, lo, hi))
    rest = float(np.clip(REST_PERIODS * period, MIN_REST, MAX_REST))
    half = hold_limited_half_travel(robot, lm, 0.5 * TRAVEL_FRACTION * reach(robot, lm.q0) / np.sqrt(lm.n_out))
    y0 = lm.y0
    start = [float(round(v, 6)) for v in y0 - half]
    stop = [float(round(v, 6)) for v in y0 + half]
    return {
        "kind": "quintic",
        "start": start if len(start) > 1 else start[0],
        "stop": stop if len(stop) > 1 else stop[0],
        "move_time": round(move, 3),
        "rest_time": round(rest, 3),
    }


def hold_torque_share(robot, lm, half: float) -> float:
    """The largest share of an effort limit [-] that holding the outputs at y0 -+ ``half``
    (static poses, passive joints in balance) needs above the torque that holds q0."""
    effort = np.asarray(robot.effort_limit, float)
    u_q0, _ = robot.static_residual(lm.q0)
    share = 0.0
    for sign in (-1.0, 1.0):
        q = robot.pose_for_output(lm.y0 + sign * half, lm.q0)
        u, _ = robot.static_residual(q)
        share = max(share, float(np.max(np.abs(u - u_q0) / effort)))
    return share


def hold_limited_half_travel(robot, lm, half: float) -> float:
    """``half`` [m], shrunk (if needed) until holding either end needs at most
    ``HOLD_FRACTION`` of the effort limit (:func:`hold_torque_share`); an end that no
    static pose reaches is left to the study's own check."""
    for _ in range(4):
        try:
            share = hold_torque_share(robot, lm, half)
        except MbctlError:
            return half
        if share <= HOLD_FRACTION * (1 + 1e-3):
            return half
        half *= 0.98 * HOLD_FRACTION / share  # the holding torque is nearly linear in the travel
    return half


def derive_study(robot_spec: str, sidecar: str | None, overrides: dict | None = None) -> dict:
    """The raw study table for a URDF with no study of its own (see :func:`derive_design`)."""
    return derive_design(robot_spec, sidecar, overrides).raw


def _has_key(section_cls, key: str) -> bool:
    import dataclasses

    return any(f.name == key for f in dataclasses.fields(section_cls))


def derive_design(robot_spec: str, sidecar: str | None, overrides: dict | None = None, echo=None,
                  second_pass: bool = True) -> Design:
    """The derived design of the module docstring. A user's ``overrides`` (section.key ->
    value) of the searched keys (mpc.Np, mpc.Nc, mpc.R, the weights, the speed estimate)
    are kept and taken out of the search; the caller applies every override on top.
    ``echo(line)``: where the second pass announces its budget (default: standard error).
    ``second_pass``: False stops after the first pass (``mbctl tune`` searches that space
    itself)."""
    t0 = time.perf_counter()
    overrides = dict(overrides or {})
    # The tuning is designed for the nominal plant and the default sensors: a --set of
    # plant.* or sensors.* (an ideal encoder, say) changes the run, not the design, except
    # for the speed filter, which is part of the design.
    design = {k: v for k, v in overrides.items()
              if not k.startswith("plant.") and not (k.startswith("sensors.") and "speed_filter" not in k)}
    study = {"robot": robot_spec}
    if sidecar:
        study["sidecar"] = sidecar
    raw = {"study": study}
    base = study_from_dict(raw, None, design)
    robot = Robot.load(base.robot, base.sidecar)
    lm = linearize(robot, base.q0, base.ts, find_equilibrium=base.find_equilibrium)
    if overrides.get("reference.kind", "quintic") == "quintic":  # --set reference.* applies on top
        raw["reference"] = derived_reference(robot, lm)
    stuck = rules.unstabilisable_poles(lm)
    if stuck and not ("mpc.Np" in design or "mpc.R" in design):  # no design can: say so at once
        d = Design(raw=raw, robot_spec=robot_spec, overrides=overrides, wall_s=time.perf_counter() - t0)
        d.unmet = [rules.Unmet("stabilisable", max(p.real for p in stuck), 0.0)]
        return d
    vf = VelocityForm(lm)
    n_sign = final_sign_step(horizon_sum(vf, int(round(2.0 / base.ts))))
    fixed_np = "mpc.Np" in design
    horizons = [int(design["mpc.Np"])] if fixed_np else rules.horizons(lm, n_sign)
    fixed_est = rules.user_estimate(design)
    fixed_r = "mpc.R" in design
    has_angle = _has_key(MPCConfig, "passive_angle_weight")
    result = Design(raw=raw, robot_spec=robot_spec, overrides=overrides)
    state = {"prepared": None, "best": None, "tried": 0, "ctrls": {}}
    scales: dict = {}

    def trial_of(Np, Nc, rho, est, pw, pa) -> dict:
        trial = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
        mpc = trial["mpc"] = {}
        if not fixed_np:
            mpc["Np"] = int(Np)
        if Nc is not None and "mpc.Nc" not in design:
            mpc["Nc"] = int(min(Nc, Np))
        if rho is not None and not fixed_r:
            if Np not in scales:
                scales[Np] = rules.r_scale(vf, Np)
            mpc["R"] = rules.scalar_or_list(rho * scales[Np])
        if pw is not None and "mpc.passive_weight" not in design and len(robot.passive):
            mpc["passive_weight"] = rules.scalar_or_list(pw * rules.passive_weight_scale(base.mpc.Q, lm)) if pw else 0.0
        if pa is not None and has_angle and "mpc.passive_angle_weight" not in design and len(robot.passive):
            mpc["passive_angle_weight"] = (rules.scalar_or_list(pa * rules.passive_angle_weight_scale(base.mpc.Q, lm))
                                           if pa else 0.0)
        if est is not None and not fixed_est:
            for section, table in rules.estimate_tables(est).items():
                trial.setdefault(section, {}).update(table)
        return trial

    def judge(trial, cand=None) -> bool:
        """Analyse one candidate; True when it meets every rule."""
        return score_of(trial, cand, state["best"][0] if state["best"] is not None else math.inf) == 0.0

    effort = np.asarray(robot.effort_limit, float)
    resolution = base.sensors.resolutions(robot)

    def below_floor(trial) -> bool:
        """True when every input's R is under rules.r_floor (a one-count tip error alone
        would ask for moves above the quantisation rule): not worth an analysis."""
        mpc = trial.get("mpc", {})
        if fixed_r or "R" not in mpc:
            return False
        Np, Nc = mpc.get("Np", base.mpc.Np), mpc.get("Nc", 1)
        floor = rules.r_floor(lm, resolution, effort, base.mpc.Q, Np, Nc)
        return bool(np.all(np.broadcast_to(np.asarray(mpc["R"], float), floor.shape) < floor))

    def score_of(trial, cand=None, cutoff: float = math.inf) -> float:
        """The candidate's rules.shortfall (0: it meets every rule; inf: it cannot be built,
        or its R is under the floor). ``cutoff``: the caller only needs to know whether the
        shortfall is below it; a stable loop whose decay shortfall alone reaches it is not
        given the noise analysis, and that lower bound is returned (never below the cutoff,
        so no decision and no nearest design changes)."""
        if below_floor(trial):
            state["skipped"] = state.get("skipped", 0) + 1
            return math.inf
        state["tried"] += 1
        try:
            config = study_from_dict(trial, None, design)
            # the candidates differ only in the controller and the speed estimate
            state["prepared"] = state["prepared"] or prepare(config)
            res = analyze_candidate(config, state["prepared"], state["ctrls"],
                                    skip_noise=_decay_bound_test(cutoff) if math.isfinite(cutoff) else None)
        except (MbctlError, np.linalg.LinAlgError):  # a candidate that cannot be built
            return math.inf
        if res.noise_skipped:  # its shortfall is at least the cutoff: say the cutoff (a lower bound)
            return max(cutoff, _decay_shortfall(res.growth_rate_per_s))
        score = rules.shortfall(res)
        state["growth"] = res.growth_rate_per_s
        state["quant"] = (max(res.quantization_torque_applied_pct, default=0.0),
                          rules.passive_quant_angle(res))
        if state["best"] is None or score < state["best"][0]:
            state["best"] = (score, trial, rules.linear_unmet(res))
            state["best_cand"] = cand
        return score

    rhos = [None] if fixed_r else list(rules.RHO_CANDIDATES)
    estimates = [None] if fixed_est else list(rules.SPEED_ESTIMATES)
    first = [(Np, None, rho, est, None, None) for Np in horizons for rho in rhos for est in estimates]
    result.searched = not (fixed_np or fixed_r)  # a user who sets Np or R owns the design
    for cand in first:  # the shortest horizon first, then the most aggressive weight
        if time.perf_counter() - t0 > FIRST_PASS_BUDGET_S:
            break
        trial = trial_of(*cand)
        if judge(trial, cand):
            if result.searched and second_pass:
                axes = _axes(lm, robot, design, horizons, fixed_r, fixed_est, has_angle)
                trial = _polish(dict(zip(SEARCH_ORDER, cand)), axes, state, trial_of, score_of)
                trial = _track_search(state["polished"], axes, design, state, trial_of, score_of, echo or _stderr,
                                      t0 + DERIVE_BUDGET_S)
            result.raw, result.tried = trial, state["tried"]
            result.wall_s = time.perf_counter() - t0
            return result
    if result.searched and second_pass:
        found = _second_pass(lm, robot, design, horizons, fixed_r, fixed_est, has_angle, state, trial_of,
                             score_of, echo or _stderr)
        if found is not None:
            axes = _axes(lm, robot, design, horizons, fixed_r, fixed_est, has_angle)
            found = _polish(found, axes, state, trial_of, score_of)
            found = _track_search(state["polished"], axes, design, state, trial_of, score_of, echo or _stderr,
                                      t0 + DERIVE_BUDGET_S)
            result.raw, result.tried = found, state["tried"]
            result.wall_s = time.perf_counter() - t0
            return result
    result.tried = state["tried"]
    result.wall_s = time.perf_counter() - t0
    if state["best"] is not None:
        _score, trial, unmet = state["best"]
        result.raw, result.unmet = trial, unmet
    else:
        result.raw = trial_of(horizons[0], None, rhos[0], estimates[0], None, None)
        result.unmet = [rules.Unmet("stable", math.inf, 0.0)]
    return result


def _axes(lm, robot, design, horizons, fixed_r, fixed_est, has_angle) -> dict:
    """The values each key of the second pass and the polish takes ([None]: the user's).
    The balancing estimate only on an arm with an unstable open-loop pole: on the 16-link
    chain a design with it that the analysis found stable (-0.71 /s, quantisation 0.01 %)
    diverged on the plant within 1 s, and ran with an ideal encoder: with so slow an
    estimator the quantisation error is no longer the white noise the analysis models."""
    lo = SECOND_RHO[0]
    unstable = rules.unstable_time_constant(lm) is not None
    return {
        "Nc": [None] if "mpc.Nc" in design else [1, *rules.control_horizons(lm)],
        "pw": [None] if ("mpc.passive_weight" in design or len(robot.passive) == 0) else list(PASSIVE_FACTORS),
        "est": [None] if fixed_est else [e for e in dict.fromkeys([*rules.SPEED_ESTIMATES, *rules.SECOND_ESTIMATES])
                                         if unstable or e != rules.BALANCE_ESTIMATE],
        "rho": [None] if fixed_r else sorted({*SECOND_RHO, *(lo * 10.0**-k for k in range(1, R_ABSOLUTE_DECADES + 1))}),
        "Np": list(horizons),
        "pa": [None] if (not has_angle or "mpc.passive_angle_weight" in design or len(robot.passive) == 0)
        else list(ANGLE_FACTORS),
    }


def _second_pass(lm, robot, design, horizons, fixed_r, fixed_est, has_angle, state, trial_of, score_of, say):
    """The second pass (see the module docstring): a coordinate search from the nearest
    first-pass candidate (and, on an arm with an unstable open-loop pole, from the
    balancing seed); the first candidate meeting every rule (its keys), or None."""
    unstable = rules.unstable_time_constant(lm) is not None
    lo = SECOND_RHO[0]
    axes = _axes(lm, robot, design, horizons, fixed_r, fixed_est, has_angle)
    order = SEARCH_ORDER
    seeds = []
    if state.get("best_cand") is not None:
        first = dict(zip(order, state["best_cand"]))
        seeds.append({k: (first[k] if first[k] is not None else axes[k][0]) for k in order})
    if seeds and not unstable and len(axes["pa"]) > 1 and len(axes["pw"]) > 1:
        seeds.append(_damped_seed(seeds[0], axes))
    if unstable:  # balance first: the longest horizon, moves spanning the pole, low-noise Kalman
        seeds.insert(0, {"Np": max(horizons), "Nc": axes["Nc"][1] if len(axes["Nc"]) > 1 else axes["Nc"][0],
                         "rho": lo if not fixed_r else None, "est": rules.BALANCE_ESTIMATE if not fixed_est else None,
                         "pw": axes["pw"][0], "pa": axes["pa"][0]})
    if not seeds:
        return None
    size = int(np.prod([len(v) for v in axes.values()]))
    say(f"mbctl: derived design: none of {state['tried']} first-pass candidates meets the rules; "
        f"second pass: a coordinate search over {size} candidates (Np, Nc, R, passive weights, estimates), "
        f"budget {SECOND_PASS_BUDGET_S:g} s")
    t1 = time.perf_counter()
    seen: dict = {}

    def score(c, cutoff: float = math.inf) -> float:
        """The shortfall of c, exact when below ``cutoff`` (else a bound at least the cutoff)."""
        key = tuple(c[k] for k in order)
        hit = seen.get(key)
        if hit is not None and (hit[1] or hit[0] >= cutoff):
            return hit[0]
        v = score_of(trial_of(*key), key, cutoff)
        seen[key] = (v, v < cutoff or cutoff == math.inf)
        return v

    for seed in seeds:
        if time.perf_counter() - t1 > SECOND_PASS_BUDGET_S:
            return None
        current, current_score = seed, score(seed)
        if current_score == 0.0:
            return current
        while time.perf_counter() - t1 <= SECOND_PASS_BUDGET_S:
            moved = False
            for axis in SEARCH_AXES:  # one key at a time, the best value kept
                for v in axes[axis]:
                    if time.perf_counter() - t1 > SECOND_PASS_BUDGET_S:
                        return None
                    if v == current[axis]:
                        continue
                    cand = {**current, axis: v}
                    s = score(cand, current_score)
                    if s == 0.0:
                        return cand
                    if s < current_score:
                        current, current_score, moved = cand, s, True
            if not moved:
                break
    # the search stalled (every neighbour as far from the rules): the rest of the grid, in
    # the seed's order of preference, for the remaining budget (the upright acrobot: every
    # neighbour of its seed is unstable, a design two keys away balances)
    first = (lambda v: v in SECOND_RHO) if unstable else (lambda v: True)  # SECOND_RHO before the decades below
    grid_order = {"Np": sorted(axes["Np"], reverse=unstable),
                  "Nc": [*axes["Nc"][1:], *axes["Nc"][:1]] if unstable else axes["Nc"],
                  "rho": sorted(axes["rho"], key=lambda v: v is not None and not first(v)),
                  "est": sorted(axes["est"], key=lambda e: unstable and e != rules.BALANCE_ESTIMATE),
                  "pw": axes["pw"], "pa": axes["pa"]}
    for pa, Nc, Np, rho, pw, est in itertools.product(grid_order["pa"], grid_order["Nc"], grid_order["Np"],
                                                      grid_order["rho"], grid_order["pw"], grid_order["est"]):
        if time.perf_counter() - t1 > SECOND_PASS_BUDGET_S:
            return None
        cand = {"Np": Np, "Nc": Nc, "rho": rho, "est": est, "pw": pw, "pa": pa}
        if score(cand, state["best"][0] if state["best"] is not None else math.inf) == 0.0:
            return cand
    return None


def _damped_seed(nearest: dict, axes: dict) -> dict:
    """The second pass's last seed on an arm without an unstable open-loop pole: the nearest
    first-pass candidate with the passive joints weighted (``DAMPED_SEED``: the speed and
    the angle weight at their arm scales' factors, the longest control horizon). The
    coordinate search from the nearest candidate alone searches the angle weight last and
    stalls without it on a long chain: on the 16-link chain every candidate it reached had
    none, the nearest decaying at 0.491 /s; with Nc 20, the weights at 1 and 0.1 of their
    scales and the 20 Hz differentiator its design meets every rule."""
    seed = dict(nearest)
    seed["Nc"] = max(v for v in axes["Nc"] if v is not None) if axes["Nc"][0] is not None else None
    seed["pw"], seed["pa"] = DAMPED_SEED
    return seed


def _polish(start: dict, axes: dict, state, trial_of, score_of) -> dict:
    """From a candidate that meets every rule, a coordinate search for the one that meets
    them all and decays fastest (within ``POLISH_BUDGET_S`` s): the first candidate found is
    the least aggressive that passes (its decay near ``rules.MIN_DECAY``), and a loop that
    settles faster tracks better (finger_edu: -0.62 /s, erd/std 0.30 on the plant; a
    neighbour at -5.7 /s, 0.14). Returns the raw study of the design kept."""
    t0 = time.perf_counter()
    start = {k: (start[k] if start[k] is not None else axes[k][0]) for k in SEARCH_ORDER}
    seen: dict = {}

    limits = [math.inf, math.inf]  # the quantisation figures a move may not exceed

    def decay(c) -> float:  # its decay rate [1/s] if it meets every rule and the limits, else -inf
        key = tuple(c[k] for k in SEARCH_ORDER)
        if key not in seen:
            ok = score_of(trial_of(*key), key, 0.0) == 0.0
            q, a = state["quant"] if ok else (math.inf, math.inf)
            seen[key] = -state["growth"] if ok and q <= limits[0] and a <= limits[1] else -math.inf
        return seen[key]

    current, best = start, decay(start)
    if best > -math.inf:  # no move may raise the noise above the start's, or half its bound
        q, a = state["quant"]
        limits[:] = [max(q, POLISH_QUANT_SHARE * rules.QUANT_PCT), max(a, POLISH_QUANT_SHARE * rules.QUANT_ANGLE)]
    moved = True
    while moved and time.perf_counter() - t0 <= POLISH_BUDGET_S:
        moved = False
        for axis in POLISH_AXES:
            for v in axes[axis]:
                if time.perf_counter() - t0 > POLISH_BUDGET_S:
                    break
                if v == current[axis]:
                    continue
                cand = {**current, axis: v}
                d = decay(cand)
                if d > best * (1.0 + POLISH_GAIN):
                    current, best, moved = cand, d, True
    state["polished"] = current
    return trial_of(*(current[k] for k in SEARCH_ORDER))


def _with_blocking(trial: dict, design: dict) -> dict:
    """The candidate ``trial`` with its Nc moves spread over its horizon (move blocking:
    mpc.move_steps = Np // Nc); a candidate of one move is left as it is."""
    mpc = trial.setdefault("mpc", {})
    Np = int(mpc.get("Np", design.get("mpc.Np", MPCConfig.Np)))
    Nc = int(mpc.get("Nc", design.get("mpc.Nc", 1)))
    if Nc > 1:
        mpc["move_steps"] = max(1, Np // Nc)
    return trial


def tracking_ratio(trial: dict, design: dict, state: dict) -> float | None:
    """erd's RMS tip error over std's on the linear closed loop (:mod:`mbctl.tracking`) of
    the candidate ``trial`` (the user's ``design`` keys on top), or None when the linear
    model does not cover its law. std comes from the analysis's cache (``state``)."""
    config = study_from_dict(trial, None, design)
    prepared = state["prepared"] = state["prepared"] or prepare(config)
    ctx = controller_context(config, prepared)
    std = state["ctrls"].get((repr(config.mpc), repr(config.estimator))) or make_controller("std", ctx)
    lm = prepared.lm
    sensors = Sensors(config.sensors, config.ts, lm.n, config.sensors.resolutions(lm.robot))
    e_std = tracking_rms(std, sensors, config.plant.actuator_tau, prepared.r)
    if e_std is None or not e_std > 0:
        return None
    e_erd = tracking_rms(make_controller("erd", ctx), sensors, config.plant.actuator_tau, prepared.r)
    return None if e_erd is None else e_erd / e_std


def _track_search(start: dict, axes: dict, design: dict, state, trial_of, score_of, say,
                  deadline: float = math.inf) -> dict:
    """From the polished design ``start`` (it meets every linear rule), a coordinate search
    over ``TRACK_AXES`` (within ``TRACK_BUDGET_S`` s, and before ``deadline``, a
    ``time.perf_counter()`` value: the derivation's ``DERIVE_BUDGET_S``) for the design
    that meets every rule and whose erd / std tip error on the linear model is lowest, until it is at most
    ``rules.TRACK_TARGET``; a design already there is kept as it is. Returns the raw study
    of the design kept, and says so when it is above ``rules.TRACK_RATIO``.

    The axes are the polish's and the second pass's, R down to the first pass's most
    aggressive rho, and move blocking (the Nc moves consecutive or spread over the horizon).
    Measured on the hanging pendubot: the polished design (Np 1116, Nc 1, R 2349, Kalman
    5 rad/s^2; -0.83 /s) has erd/std 0.27 on the plant; R 743 and the Kalman filter at
    1 rad/s^2, 0.18, and with Nc 20 0.12, every linear rule met.

    When that search ends above ``rules.TRACK_RATIO`` (and the user did not set
    mpc.feedforward), it goes on with ``mpc.feedforward = "regulator"`` (R weighs the
    moves against the reference's own increments; the same H and K_x), from the design it
    reached and from ``start``: a design that meets the ratio without it is kept as it was.
    Measured on the hanging acrobot (its tip's zeros -0.043 +- 2.898j rad/s): 0.765 ->
    0.055 on the linear model, the same poles."""
    t0 = time.perf_counter()
    blocking = "mpc.move_steps" not in design
    rho = axes["rho"] if axes["rho"] == [None] else sorted({*axes["rho"], *rules.RHO_CANDIDATES})
    regulator = "mpc.feedforward" not in design
    values = {**axes, "rho": rho, "ms": [False, True] if blocking else [None], "ff": [None]}
    order = (*SEARCH_ORDER, "ms", "ff")
    seen: dict = {}

    def build(c) -> dict:
        trial = trial_of(*(c[k] for k in SEARCH_ORDER))
        trial = _with_blocking(trial, design) if c["ms"] else trial
        if c["ff"]:
            trial.setdefault("mpc", {})["feedforward"] = "regulator"
        return trial

    def ratio(c) -> float:
        key = tuple(c[k] for k in order)
        if key not in seen:
            trial = build(c)
            r = None
            if score_of(trial, None) == 0.0:
                try:
                    r = tracking_ratio(trial, design, state)
                except (MbctlError, np.linalg.LinAlgError):
                    r = None
            seen[key] = math.inf if r is None else r
        return seen[key]

    def over() -> bool:
        now = time.perf_counter()
        return best <= rules.TRACK_TARGET or now - t0 > TRACK_BUDGET_S or now > deadline

    def coordinate() -> None:
        nonlocal current, best
        moved = math.isfinite(best)
        while moved and not over():
            moved = False
            for axis in TRACK_AXES:  # one key at a time
                for v in values[axis]:
                    if over():
                        break
                    if v == current[axis]:
                        continue
                    cand = {**current, axis: v}
                    r = ratio(cand)
                    if r < best:
                        current, best, moved = cand, r, True
            if not moved:  # stalled: two keys at a time (a lower R needs, say, a quieter estimate)
                for a1, a2 in itertools.combinations(TRACK_AXES, 2):
                    for v1, v2 in itertools.product(values[a1], values[a2]):
                        if over() or moved:
                            break
                        if v1 == current[a1] or v2 == current[a2]:
                            continue
                        cand = {**current, a1: v1, a2: v2}
                        r = ratio(cand)
                        if r < best:
                            current, best, moved = cand, r, True

    current = {**start, "ms": False if blocking else None, "ff": None}
    best = ratio(current)
    coordinate()
    if regulator and best > rules.TRACK_RATIO and not over():
        # the paper's feedforward cannot reach the rule: R weighs the moves against the
        # reference's own increments instead (mpc.feedforward = "regulator": the same H and
        # K_x, so the same poles, decay and quantisation; only the gain on z changes)
        values["ff"] = [True]
        tries = [{**current, "ff": True}, {**start, "ms": False if blocking else None, "ff": True}]
        for cand in tries:
            r = ratio(cand)
            if r < best:
                current, best = cand, r
        coordinate()
    state["tracking"] = best if math.isfinite(best) else None
    if math.isfinite(best) and best > rules.TRACK_RATIO:
        say(f"mbctl: derived design: {rules.tracking_unmet(best)[0].text()}; the lowest of {len(seen)} designs "
            f"searched in {time.perf_counter() - t0:.0f} s that meet the linear rules")
    return build(current)


def _decay_shortfall(growth: float) -> float:
    """The decay rule's part of rules.shortfall for a stable loop growing at ``growth``
    [1/s] (0 when it decays fast enough): a lower bound of the whole shortfall."""
    return max(0.0, (rules.MIN_DECAY + growth) / rules.MIN_DECAY)


def _decay_bound_test(cutoff: float):
    """The cheap necessary test of a candidate (analysis.analyze_loop's skip_noise): True
    when a lower bound of its rules.shortfall already reaches ``cutoff``: the decay rule's
    part alone, then (called again with the noise covariance's partial sums, lower bounds
    of the final figures) with the quantisation rules' parts added."""
    def skip(growth: float, pct=None, angle=None) -> bool:
        lb = _decay_shortfall(growth)
        if pct is not None:
            q = float(np.max(pct, initial=0.0))
            lb += math.log(q / rules.QUANT_PCT) if q > rules.QUANT_PCT else 0.0
            lb += math.log(angle / rules.QUANT_ANGLE) if angle > rules.QUANT_ANGLE else 0.0
        return lb > 0.0 and lb >= cutoff  # (a cutoff of 0 asks whether it meets every rule)
    return skip


def analyze_candidate(config, prepared, cache: dict, name: str = "std", skip_noise=None):
    """The pre-flight analysis of std in a candidate study, its controller reused from
    ``cache`` when an earlier candidate had the same mpc and estimator sections (the
    candidates that differ only in the speed filter share their gains). Another
    controller ``name`` (nmpc's own grid) is built for each candidate."""
    if name != "std":
        return analyze_study(config, name, prepared, skip_noise=skip_noise)
    key = (repr(config.mpc), repr(config.estimator))
    ctrl = cache.get(key)
    if ctrl is None:
        if len(cache) > 64:  # a bounded cache: the candidates come grouped by horizon and weight
            cache.clear()
        ctrl = cache[key] = make_controller("std", controller_context(config, prepared))
    return analyze_study(config, "std", prepared, ctrl=ctrl, skip_noise=skip_noise)


def _stderr(line: str) -> None:
    import sys

    print(line, file=sys.stderr, flush=True)


def refusal(design: Design, target: str) -> str | None:
    """The one message of ``mbctl study`` when the derived design meets no rule set (None
    when it meets every rule, or when the user fixed every searched key)."""
    if not design.unmet or not design.searched:
        return None
    mpc = design.raw.get("mpc", {})
    keys = {f"mpc.{k}": v for k, v in mpc.items()}
    keys.update({f"estimator.{k}": v for k, v in design.raw.get("estimator", {}).items()})
    keys.update({f"sensors.{k}": v for k, v in design.raw.get("sensors", {}).items()})
    best = ", ".join(f"{k}={v}" for k, v in keys.items())
    unmet = "; ".join(u.text() for u in design.unmet)
    if any(u.rule == "stabilisable" for u in design.unmet):  # decided before any search
        return f"{target}: no derived design: {unmet}. Next: `mbctl info {target}` shows its modes"
    return (f"{target}: no derived design meets the rules ({design.tried} candidates on the linear analysis, "
            f"{design.wall_s:.0f} s); the nearest ({best}) fails: {unmet}. Next: `mbctl tune {target}` "
            f"(a search on the nonlinear plant), or `mbctl analyze {target} --set ...` to try a design by hand")
