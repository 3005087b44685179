"""Every config key that changes a number is heard: changing it changes the numbers.

The list of keys is generated from the schema (:func:`mbctl.docs.sections`: [study], each
built-in [reference] kind, the core sections and the built-in controllers' sections), so a
new numeric key fails :func:`test_every_numeric_key_is_covered` until it gets a
perturbation here. For each key, a short closed loop of the two-link arm (about 0.1 s; std
and erd, or the key's own controller (bench2, erd, nmpc): see ``_controllers``) runs at a base study and at the
base study with that one key changed;
the fingerprint of a run is everything it produces: the plant's true trajectory (q, q'),
the sensors' output (encoder angles, speed estimate, measured tip), the controllers'
commands, the applied torque and every metric. The run is deterministic, so an ignored key
gives a bit-identical fingerprint, and the test asks for a difference above 1e-12.

Some keys change the numbers only in a regime the base study is not in (the seed of a
noise that is off, the Kalman filter's noises when the differentiator estimates the speed,
the QP tolerance when the QP is inactive). Those keys carry an explicit *context*: the
other keys, set in both runs, that put the study in the regime where the key matters. They
are listed in ``CONTEXT`` with the reason.

Keys that legitimately change no number of a run are exempt, one by one, in ``EXEMPT``,
each with its reason and the test that covers it instead. There is no blanket skip.

The sidecar's numeric keys (joint stiffness, rest, damping, armature, effort, the
linearisation pose and the extra frames' offsets) are checked the same way on the robot and
its linear model in :func:`test_every_numeric_sidecar_key_changes_the_model`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mbctl import docs, schema
from mbctl.study import simulate, study_from_dict

ROOT = Path(__file__).resolve().parents[1]
TWOLINK = ROOT / "robots" / "twolink.urdf"

BASE = {
    "study": {"robot": str(TWOLINK), "controllers": ["std", "erd", "bench2"]},
    "reference": {"kind": "quintic", "start": -0.02, "stop": 0.02, "move_time": 0.08, "rest_time": 0.02},
    "mpc": {"Np": 30},
    "bench2": {"band": 0.002, "first_step": 5},
}
# the base table of every reference kind (short moves: the runs stay about 0.1 s long)
REFERENCES = {
    "quintic": BASE["reference"],
    "pick_place": {"kind": "pick_place", "waypoints": [-0.02, 0.02, 0.0], "move_time": 0.04, "rest_time": 0.01},
    "sine": {"kind": "sine", "center": 0.0, "amplitude": 0.02, "period": 0.05, "cycles": 1.5, "rest_time": 0.01},
}

SATURATED = {"mpc.Nc": 3, "mpc.u_max": 0.004}  # the input box binds: the QP is solved each step

# section.key (reference keys as reference[kind].key) -> the changed value
PERTURB = {
    "study.ts": 0.002,
    "study.duration": 0.06,
    "study.q0": [0.1, 0.0],
    "mpc.Np": 35,
    "mpc.Nc": 2,
    "mpc.move_steps": 5,
    "mpc.Q": 3.0,
    "mpc.R": 0.3,
    "mpc.S": 5.0,
    "mpc.u_max": 0.003,
    "mpc.u_min": 0.0035,  # binds: bench2's commands in the SATURATED run span 0.0030 .. 0.0040 N m
    "mpc.eps_abs": 1e-3,
    "mpc.max_iter": 1,
    "mpc.passive_weight": 1e-3,
    "mpc.passive_rest_weight": 1e-3,
    "mpc.passive_rest_angle_weight": 1.0,
    "mpc.passive_angle_weight": 1.0,
    "mpc.relinearize_every": 20,
    "estimator.accel_noise": 200.0,
    "estimator.angle_noise": 1e-3,
    "plant.substeps": 4,
    "plant.actuator_tau": 0.002,
    "plant.payload_delta": 0.02,
    "plant.payload_scale": 1.2,
    "plant.stiffness_scale": 1.3,
    "sensors.encoder_ppr": 1000,
    "sensors.angle_noise": 1e-4,
    "sensors.speed_filter_hz": 20.0,
    "sensors.speed_filter_order": 2,
    "sensors.seed": 7,
    "erd.ns": 40,
    "erd.window_start": 0.03,
    "erd.rcond": 0.05,
    "bench2.band": 0.001,
    "bench2.first_step": 10,
    "bench2.last_step": 20,
    "bench2.stride": 3,
    "bench2.penalty": 0.5,
    "bench2.slack_weight": 1.0,
    "nmpc.intervals": 10,
    "nmpc.interval_steps": 5,
    "nmpc.moves": 5,
    "nmpc.Q": 3.0,
    "nmpc.R": 3e-3,
    "nmpc.S": 5.0,
    "nmpc.passive_weight": 1e-4,  # the default is 1e-6
    "nmpc.passive_rest_weight": 1e-1,  # the default is derived from the arm
    "nmpc.passive_rest_angle_weight": 1e-1,
    "nmpc.iterations": 2,
    "nmpc.order": 2,
    "nmpc.disturbance_noise": 1.0,
    "nmpc.eps_abs": 1e-3,
    "nmpc.max_iter": 1,
    "reference[quintic].start": -0.03,
    "reference[quintic].stop": 0.03,
    "reference[quintic].move_time": 0.06,
    "reference[quintic].rest_time": 0.03,
    "reference[quintic].delay": 0.01,
    "reference[pick_place].waypoints": [-0.02, 0.01, 0.0],
    "reference[pick_place].move_time": 0.03,
    "reference[pick_place].rest_time": 0.02,
    "reference[sine].center": 0.01,
    "reference[sine].amplitude": 0.03,
    "reference[sine].period": 0.04,
    "reference[sine].cycles": 2.0,
    "reference[sine].phase": 0.5,
    "reference[sine].rest_time": 0.02,
}

# key -> (the other keys, set in both runs, that make the key matter; why)
CONTEXT = {
    "sensors.seed": ({"sensors.angle_noise": 1e-4}, "the seed draws the angle noise, which is off by default"),
    "estimator.accel_noise": ({"estimator.kind": "kalman"}, "a Kalman filter's noise; the default estimator is the differentiator"),
    "estimator.angle_noise": ({"estimator.kind": "kalman"}, "a Kalman filter's noise; the default estimator is the differentiator"),
    "mpc.eps_abs": ({**SATURATED, "mpc.solver": "proxsuite"},
                    "the QP tolerance matters only when the QP is solved (a binding box), and only to "
                    "ProxSuite and PIQP: DAQP (solver = auto's choice with the [solvers] extra) works to its own"),
    "mpc.max_iter": (SATURATED, "the iteration limit matters only when the QP is solved (a binding box)"),
    "mpc.u_max": ({"mpc.Nc": 3}, "the box must bind somewhere in the run"),
    "mpc.move_steps": ({"mpc.Nc": 3}, "blocking moves only a plan of more than one move"),
    "nmpc.disturbance_noise": ({"estimator.kind": "kalman"}, "the disturbance state is the Kalman filter's"),
    "nmpc.eps_abs": (SATURATED, "the QP tolerance matters only when the QP is solved (a binding box)"),
    "nmpc.max_iter": (SATURATED, "the iteration limit matters only when the QP is solved (a binding box)"),
    "mpc.u_min": ({**SATURATED}, "the lower bound must bind somewhere in the run (an exact QP solver such as "
                                 "DAQP, the default with the [solvers] extra, ignores a bound that never binds)"),
    "mpc.relinearize_every": ({"study.controllers": ["std", "erd"]},
                              "bench2's band does not support a relinearised model (a ConfigError)"),
    "mpc.passive_rest_weight": ({"study.controllers": ["std", "erd"]},
                                "bench2's band does not support the rest weights' gain schedule (a ConfigError)"),
    "mpc.passive_rest_angle_weight": ({"study.controllers": ["std", "erd"]},
                                      "bench2's band does not support the rest weights' gain schedule (a ConfigError)"),
    "mpc.passive_angle_weight": ({"study.controllers": ["std", "erd"]},
                                 "bench2's band does not support the angle terms' offset (a ConfigError)"),
    "bench2.penalty": ({"bench2.band": 0.0005}, "the slack penalty matters only when the band is relaxed"),
    "bench2.slack_weight": ({"bench2.band": 0.0005}, "the slack weight matters only when the band is relaxed"),
}

# key -> why it changes no number of a run, and which test covers it instead
EXEMPT = {
    "record.horizon_every": "what is written to the Rerun recording, no number of the run "
                            "(tests/test_study.py::test_every_controller_on_every_robot_gives_finite_values "
                            "checks the logged horizons)",
    "record.arm_every": "what is written to the Rerun recording, no number of the run (ditto)",
    "sensors.linear_resolution": "the encoder count of a prismatic joint, and the base arm has none "
                                 "(tests/test_sensors.py quantises a cart-pole's cart with it)",
}


def _numeric(kind) -> bool:
    inner = kind.inner if isinstance(kind, schema.Optional) else kind
    return isinstance(inner, (schema.Int, schema.Float, schema.NumberOrList, schema.NumberList, schema.Points))


def numeric_keys() -> list[str]:
    """Every numeric key a study file can hold, from the schema."""
    keys = []
    for title, _cls, kinds, _defaults in docs.sections():
        if title.startswith("[reference]"):
            prefix = "reference[" + title.split('"')[1] + "]"
        else:
            prefix = title.split("]")[0].lstrip("[")
        keys += [f"{prefix}.{key}" for key, kind in kinds.items() if _numeric(kind)]
    return keys


def test_every_numeric_key_is_covered():
    keys = numeric_keys()
    assert len(keys) > 40
    missing = [k for k in keys if k not in PERTURB and k not in EXEMPT]
    assert not missing, f"numeric keys without a perturbation in PERTURB or a reason in EXEMPT: {missing}"
    stale = [k for k in [*PERTURB, *EXEMPT, *CONTEXT] if k not in keys]
    assert not stale, f"keys that the schema no longer has: {stale}"


def _raw(overrides: dict) -> dict:
    raw = {k: dict(v) for k, v in BASE.items()}
    for dotted, value in overrides.items():
        section, key = dotted.split(".", 1)
        if section.startswith("reference["):
            kind = section[len("reference["):-1]
            if raw["reference"].get("kind") != kind:
                raw["reference"] = dict(REFERENCES[kind])
            raw["reference"][key] = value
        else:
            raw.setdefault(section, {})[key] = value
    return raw


def fingerprint(overrides: dict, metrics: bool = True) -> list[np.ndarray]:
    """What a run produces; ``metrics=False`` leaves out the metrics (computed from the
    trajectories and the config: a key that only a metric reads, such as a band that the
    metrics compare against but the QP ignores, must not count as heard)."""
    results, _plant = simulate(study_from_dict(_raw(overrides), None))
    parts = []
    for name in sorted(results):
        res = results[name]
        parts += [res.q, res.v, res.q_meas, res.v_est, res.y_meas, res.u_cmd, res.tau, res.r]
        if metrics:
            parts.append(np.array([v for k, v in sorted(res.metrics.items())
                                   if k not in WALL_CLOCK and isinstance(v, (int, float))
                                   and not isinstance(v, bool) and math.isfinite(v)], float))
        parts += [res.log.status.astype(float), res.log.iterations.astype(float), res.log.slack]
    return parts


# metrics measured on the wall clock: they differ from run to run, whatever the keys
WALL_CLOCK = {"solve_us_median", "solve_us_p99", "wall_s"}


def test_the_fingerprint_is_deterministic():
    """The premise of the key tests: two runs of the same study give the same fingerprint
    bit for bit (a fingerprint that held a timing would make every key test pass)."""
    assert _differ(fingerprint({}), fingerprint({})) == 0.0
    assert _differ(fingerprint(CONTEXT["sensors.seed"][0]), fingerprint(CONTEXT["sensors.seed"][0])) == 0.0


def _differ(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    """The largest difference between two fingerprints (inf when their shapes differ)."""
    if len(a) != len(b):
        return math.inf
    worst = 0.0
    for x, y in zip(a, b):
        if x.shape != y.shape:
            return math.inf
        if x.size:
            worst = max(worst, float(np.max(np.abs(x - y))))
    return worst


_BASES: dict = {}


def _base(context: dict) -> list[np.ndarray]:
    key = repr(sorted(context.items()))
    if key not in _BASES:
        _BASES[key] = fingerprint(context, metrics=False)
    return _BASES[key]


def _controllers(key: str) -> list[str]:
    """The controllers a key's two runs use. A key passes when *any* number changes, so a
    controller that is not the key's own adds no power, only time: bench2 (a band QP each
    step) runs for its own section only, erd alone for its own; every other key runs std
    and erd. Dropping a controller can only make a key test fail, never pass."""
    if key == "mpc.u_min":  # in the saturated base study only bench2's torque reaches the lower bound
        return ["bench2"]
    section = key.split(".", 1)[0]
    return {"bench2": ["bench2"], "erd": ["erd"], "nmpc": ["nmpc"]}.get(section, ["std", "erd"])


@pytest.mark.parametrize("key", [k for k in numeric_keys() if k in PERTURB])
def test_changing_a_key_changes_the_numbers(key):
    context, _why = CONTEXT.get(key, ({}, ""))
    context = {"study.controllers": _controllers(key), **context}
    if key.startswith("reference["):  # the base of a reference key is its kind's base table
        kind = key[len("reference["):].split("]")[0]
        context = {**context, **{f"reference[{kind}].{k}": v for k, v in REFERENCES[kind].items() if k != "kind"}}
    base = _base(context)
    changed = fingerprint({**context, key: PERTURB[key]}, metrics=False)  # the run itself, not only its metrics
    assert _differ(base, changed) > 1e-12, f"{key} = {PERTURB[key]!r} changed no number of the run: is it ignored?"


def test_the_feedforward_is_heard_by_erd_and_not_by_std():
    """mpc.feedforward (a choice, not a number, so not in PERTURB): "regulator" changes erd's
    run and leaves std's (the held reference plans no increment) bit for bit."""
    context = {"study.controllers": ["std"]}
    assert _differ(_base(context), fingerprint({**context, "mpc.feedforward": "regulator"}, metrics=False)) == 0.0
    context = {"study.controllers": ["erd"]}
    assert _differ(_base(context), fingerprint({**context, "mpc.feedforward": "regulator"}, metrics=False)) > 1e-12


# ------------------------------------------------------------------------------ the sidecar
SIDECAR = (ROOT / "robots" / "twolink.toml").read_text()
# sidecar key -> (the TOML line in robots/twolink.toml, its replacement)
SIDECAR_PERTURB = {
    "joints.joint_A.armature": ("armature = 2.7e-5", "armature = 5.0e-5"),
    "joints.joint_A.damping": ("damping = 0.0 ", "damping = 0.01 "),
    "joints.joint_A.effort": ("[joints.joint_A]\n", "[joints.joint_A]\neffort = 1.5\n"),
    "joints.joint_B.stiffness": ("stiffness = 0.1772", "stiffness = 0.25"),
    "joints.joint_B.rest": ("rest = 0.0 ", "rest = 0.2 "),
    "joints.joint_B.damping": ("damping = 2.0e-4", "damping = 1.0e-3"),
    "linearization.q0": ("q0 = [0.0, 0.0]", "q0 = [0.3, 0.0]"),
    "joints.joint_A.resolution": ("[joints.joint_A]\n", "[joints.joint_A]\nresolution = 1.0e-4\n"),
    # an extra frame 1 cm beyond the tip, made the output
    "frames.<name>.xyz": ('frames = ["tip"]\naxes = ["x"]\n',
                          'frames = ["mark"]\naxes = ["x"]\n\n[frames.mark]\nparent = "tip"\nxyz = [0.0, 0.01, 0.0]\n'),
}


def _model_numbers(sidecar_text: str) -> list[np.ndarray]:
    from mbctl.linear import linearize
    from mbctl.robot import Robot

    robot = Robot.load(TWOLINK, ROOT / "robots" / "twolink.toml", sidecar_text=sidecar_text)
    lm = linearize(robot, None, 0.001, find_equilibrium=True)  # a spring's rest moves the balance
    # the static residual at q0: the spring force the rest angle sets
    residual = robot.static_residual(lm.q0)[1]
    from mbctl.plant import SensorConfig

    return [robot.effort_limit, lm.q0, lm.u0, lm.y0, residual, lm.Ad, lm.Bd, lm.Cd, lm.Me, lm.De, lm.Ke,
            SensorConfig().resolutions(robot)]


# sidecar key -> why no perturbation of robots/twolink.toml covers it, and which test does
SIDECAR_EXEMPT = {
    "joints.<name>.locked": "removes the joint from the model (another model, not other numbers); "
                            "tests/test_locking.py checks it against the URDF edited to fixed",
}


def test_every_numeric_sidecar_key_is_covered():
    from mbctl.sidecar import FRAME_SCHEMA, JOINT_SCHEMA, LINEARIZATION_SCHEMA

    keys = {f"joints.<name>.{k}" for k, kind in JOINT_SCHEMA.items() if _numeric(kind)}
    keys |= {f"linearization.{k}" for k, kind in LINEARIZATION_SCHEMA.items() if _numeric(kind)}
    keys |= {f"frames.<name>.{k}" for k, kind in FRAME_SCHEMA.items() if _numeric(kind)}
    covered = {k.replace("joint_A", "<name>").replace("joint_B", "<name>") for k in SIDECAR_PERTURB}
    assert keys == covered | set(SIDECAR_EXEMPT)


@pytest.mark.parametrize("key", SIDECAR_PERTURB)
def test_every_numeric_sidecar_key_changes_the_model(key):
    old, new = SIDECAR_PERTURB[key]
    assert old in SIDECAR, f"robots/twolink.toml changed: {old!r} not found"
    changed = SIDECAR.replace(old, new, 1)
    assert _differ(_model_numbers(SIDECAR), _model_numbers(changed)) > 1e-12, f"{key} changed nothing"

