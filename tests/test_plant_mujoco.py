"""The MuJoCo plant (plant.engine = "mujoco", mbctl/plant_mujoco.py) against Pinocchio's.

MuJoCo compiles the same URDF with its own parser; the sidecar's springs, damping,
armature and the actuators are written onto its spec. Its linearisation (read from
``mujoco.mjd_transitionFD``) and modes must agree with Pinocchio's, and a free response
with the actuator lag with the Pinocchio plant's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mbctl.errors import ConfigError
from mbctl.linear import linearize
from mbctl.plant import Plant, PlantConfig
from mbctl.simulate import make_plant
from mbctl.robot import Robot

mujoco = pytest.importorskip("mujoco")

ROBOTS = Path(__file__).resolve().parent.parent / "robots"


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.parametrize("arm, q_a", [("twolink", 0.0), ("twolink", 0.6), ("threelink", 0.3)])
def test_linearisation_and_modes_match_pinocchio(arm, q_a):
    robot = Robot.load(ROBOTS / f"{arm}.urdf")
    q = robot.find_equilibrium(np.r_[q_a, np.zeros(robot.n - 1)])
    lm = linearize(robot, q, 1e-3)
    plant = make_plant(robot, PlantConfig(engine="mujoco"), 1e-3)
    Ac, Bc = plant.linearize(q, lm.u0)
    assert _rel(Ac, lm.Ac) < 1e-6
    assert _rel(Bc, lm.Bc) < 1e-6
    lam_p = np.linalg.eigvals(lm.Ac)
    lam_m = np.linalg.eigvals(Ac)
    lam_p, lam_m = lam_p[np.lexsort((lam_p.imag, lam_p.real))], lam_m[np.lexsort((lam_m.imag, lam_m.real))]
    assert np.abs(lam_m - lam_p).max() <= 1e-6 * np.abs(lam_p).max()


@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_payload_scale_compiles_the_same_arm(scale):
    """plant.payload_scale: MuJoCo's point mass at the output frame gives Pinocchio's
    payload-scaled linearisation."""
    robot = Robot.load(ROBOTS / "twolink.urdf", payload_scale=scale)
    lm = linearize(robot, np.zeros(2), 1e-3)
    plant = make_plant(robot, PlantConfig(engine="mujoco", payload_scale=scale), 1e-3)
    Ac, Bc = plant.linearize(np.zeros(2), lm.u0)
    assert _rel(Ac, lm.Ac) < 1e-6 and _rel(Bc, lm.Bc) < 1e-6
    assert abs(plant.mj_model.body_mass.sum() - (0.05 + 0.021 + 0.25 * scale)) < 1e-12


def test_free_response_with_actuator_lag_matches_pinocchio_plant():
    """A sine torque through the 0.5 ms lag for 0.5 s: the states agree to 1e-6 with the
    Pinocchio plant at 8 RK4 substeps (its default of one substep per 1 ms period is off
    by about 1e-4 rad/s here: RK4 samples the lag's exponential only at t, t + h/2, t + h)."""
    robot = Robot.load(ROBOTS / "twolink.urdf")
    cfg = PlantConfig(substeps=8)
    pin_plant = Plant(robot, cfg, 1e-3)
    mj_plant = make_plant(robot, dataclasses.replace(cfg, engine="mujoco"), 1e-3)
    q0 = np.array([0.3, 0.2])
    pin_plant.reset(q0)
    mj_plant.reset(q0)
    for k in range(500):
        u = np.array([0.05 * np.sin(0.01 * k)])
        pin_plant.step(u)
        mj_plant.step(u)
    assert np.abs(pin_plant.s - mj_plant.s).max() < 1e-6
    assert np.abs(pin_plant.tau - mj_plant.tau).max() < 1e-9


def test_divergence_is_reported_as_by_the_pinocchio_plant():
    from mbctl.errors import SimulationError

    robot = Robot.load(ROBOTS / "twolink.urdf")
    plant = make_plant(robot, PlantConfig(engine="mujoco"), 1e-3)
    plant.reset(np.zeros(2))
    with pytest.raises(SimulationError, match="joint_"):
        for _ in range(5000):
            plant.step(np.array([3.2]))


def test_study_on_the_mujoco_plant(tmp_path):
    from mbctl.study import load_study, simulate

    study = tmp_path / "s.toml"
    study.write_text(f"""
[study]
robot = "{ROBOTS / 'twolink.urdf'}"
controllers = ["erd"]
duration = 0.4
[reference]
kind = "quintic"
start = -0.137
stop = -0.12
move_time = 0.3
rest_time = 0.1
[plant]
engine = "mujoco"
""")
    res, _ = simulate(load_study(study))
    assert res["erd"].metrics["status"] == "ok"
    assert res["erd"].metrics["e_max_mm"] < 5.0


def test_unknown_engine_is_one_clear_error():
    with pytest.raises(ConfigError, match=r"plant.engine = 'bullet'; expected 'pinocchio' or 'mujoco'"):
        PlantConfig(engine="bullet")
