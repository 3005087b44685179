"""Arm-derived defaults: a study for any URDF, sized and tuned from its linear model.

`mbctl study robots/<arm>.urdf` with no study file uses, in this order:

1. the study its sidecar names (``[defaults] study = "..."``): robots/twolink.toml names
   the paper's Table 1 study, so the paper's arm keeps the paper;
2. otherwise a study derived here from the arm itself, by these documented rules:

- **Reference.** A quintic rest-to-rest move of every output, centred on the outputs at
  q0, of total travel ``TRAVEL_FRACTION`` of the arm's reach (the summed distances from
  the first joint through every joint to the first output frame), shared equally among the
  outputs. It lasts ``MOVE_PERIODS`` periods of the slowest vibration mode (within
  ``MOVE_TIME_RANGE``), and is followed by a rest of ``REST_PERIODS`` such periods (at
  least ``MIN_REST`` s), long enough to see a passive joint swing.
- **Horizon.** With Nc = 1 the gain is proportional to the horizon sum of the tip's step
  response; a non-minimum-phase arm's sum starts with the wrong sign. Np is one of
  ``NP_MARGINS`` times the step at which it takes its final sign (at least ``NP_MIN``),
  the shortest that admits a weight and speed estimate meeting the rules below.
- **Weights.** Q = S = 1 per output [1/m^2]. R is made dimensionless against the squared
  horizon sum: R = rho * sum_i s(i)^2, the tracking part of H for Nc = 1, so the weights do
  not depend on units or on Np. rho runs through ``RHO_CANDIDATES`` (from the most
  aggressive), and for each the speed estimate through ``SPEED_ESTIMATES``; the first pair whose
  closed loop (:mod:`mbctl.analysis`) decays at ``MIN_DECAY`` /s or faster, whose
  quantisation torque stays under ``QUANT_PCT`` % of every effort limit, and whose
  quantisation-driven joint motion stays under ``QUANT_ANGLE`` rad RMS is taken.
"""

from __future__ import annotations

import numpy as np

from mbctl.build import prepare
from mbctl.linear import linearize
from mbctl.preflight import analyze_study
from mbctl.robot import Robot
from mbctl.studyconfig import study_from_dict
from mbctl.velocity import VelocityForm, final_sign_step, horizon_sum

TRAVEL_FRACTION = 0.2  # total travel of the outputs / reach [-]
MOVE_PERIODS = 10.0  # move time in periods of the slowest vibration mode [-]
MOVE_TIME_RANGE = (1.0, 5.0)  # [s]
REST_PERIODS = 5.0
MIN_REST = 0.5  # [s]
NP_MARGINS = (1.5, 2.5, 4.0)
NP_MIN = 20
RHO_CANDIDATES = tuple(float(f"{v:.3g}") for v in np.logspace(-3, 3, 13))  # 2 a decade
# (estimator kind, speed filter cut-off [Hz] or Kalman process noise [rad/s^2])
SPEED_ESTIMATES = (("differentiator", 50.0), ("differentiator", 30.0), ("differentiator", 20.0),
                   ("kalman", 20.0), ("kalman", 5.0))
MIN_DECAY = 0.2  # the slowest closed-loop pole must decay at least this fast [1/s]
QUANT_PCT = 3.0  # [% of the effort limit]
QUANT_ANGLE = 0.03  # RMS joint angle that quantisation alone may cause [rad]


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
    rest = float(max(MIN_REST, REST_PERIODS * period))
    half = 0.5 * TRAVEL_FRACTION * reach(robot, lm.q0) / np.sqrt(lm.n_out)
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


def derive_study(robot_spec: str, sidecar: str | None, overrides: dict | None = None) -> dict:
    """The raw study table for a URDF with no study of its own. A user's ``overrides``
    (section.key -> value) of the searched keys (mpc.Np, mpc.R, the speed estimate) are
    kept and taken out of the search; the caller applies every override on top."""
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
    user_estimate = any(k.startswith(("estimator.", "sensors.speed_filter")) for k in design)
    estimates = [None] if user_estimate else SPEED_ESTIMATES
    rhos = [None] if "mpc.R" in design else RHO_CANDIDATES
    n_sign = final_sign_step(horizon_sum(VelocityForm(lm), int(round(2.0 / base.ts))))
    horizons = ([None] if "mpc.Np" in design
                else sorted({max(NP_MIN, int(np.ceil(f * n_sign))) for f in NP_MARGINS}))
    prepared = None
    best = None  # when no candidate meets every rule: the fastest-decaying stable one
    for Np in horizons:  # the shortest horizon first, then the most aggressive weight
        mpc = {} if Np is None else {"Np": Np}
        if rhos != [None]:
            vf = VelocityForm(lm)
            H = horizon_sum(vf, Np or base.mpc.Np)
            steps = np.diff(np.concatenate([np.zeros((1, *H.shape[1:])), H]), axis=0)  # s(i)
            sq = np.einsum("ioj,ioj->j", steps, steps)  # per input: sum_i |s(i)|^2
        for rho in rhos:
            for est in estimates:
                trial = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
                trial["mpc"] = dict(mpc)
                if rho is not None:
                    R = [float(f"{rho * v:.4g}") for v in sq]
                    trial["mpc"]["R"] = R if len(R) > 1 else R[0]
                if est is not None:
                    kind, value = est
                    trial["estimator"] = {"kind": kind}
                    if kind == "differentiator":
                        trial["sensors"] = {"speed_filter_hz": value}
                    else:
                        trial["estimator"]["accel_noise"] = value
                config = study_from_dict(trial, None, design)
                # the candidates differ only in the controller and the speed estimate
                prepared = prepared or prepare(config)
                res = analyze_study(config, "std", prepared)
                if (res.stable and res.growth_rate_per_s <= -MIN_DECAY
                        and max(res.quantization_torque_pct) <= QUANT_PCT
                        and max(res.quantization_angle_rms_rad.values()) <= QUANT_ANGLE):
                    return trial
                score = res.growth_rate_per_s if res.stable else np.inf
                if best is None or score < best[0]:
                    best = (score, trial)
    return best[1]
