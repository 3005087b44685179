"""Build what every controller of a study shares, from a checked study
(:class:`mbctl.studyconfig.StudyConfig`): the robots, the linear model, the reference, and
the controller context; and the checks made before anything runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mbctl import limits
from mbctl.controllers import ControllerContext, entries, unknown_controller
from mbctl.errors import ConfigError, MbctlError
from mbctl.linear import LinearModel, linearize
from mbctl.robot import Robot
from mbctl.studyconfig import StudyConfig
from mbctl.trajectories import make_trajectory


@dataclass(frozen=True)
class Prepared:
    """What :func:`prepare` builds: model_robot (the controller's arm), plant_robot (the
    simulated arm, with the plant.* mismatch), lm (the linear model at q0), trajectory (the
    planned reference), n_steps (control steps of the run), r (r(k) of every step [m]) and
    q_init (the plant's initial pose [rad])."""

    model_robot: Robot
    plant_robot: Robot
    lm: LinearModel
    trajectory: object
    n_steps: int
    r: np.ndarray
    q_init: np.ndarray


def prepare(config: StudyConfig, model: Prepared | None = None) -> Prepared:
    """Build what every controller of a study shares: robots, linear model, reference.

    model: the :class:`Prepared` of a study with the same
    :func:`mbctl.studyconfig.controller_side_key`, already built and checked: only the
    plant side is built (its model_robot, lm, trajectory, n_steps and r are reused)."""
    texts = {"urdf_text": config.robot_text, "sidecar_text": config.sidecar_text}
    # the simulated arm, with the plant.* mismatch (the model side may be reused)
    plant_robot = Robot.load(
        config.robot,
        config.sidecar,
        **texts,
        payload_delta=config.plant.payload_delta,
        payload_scale=config.plant.payload_scale,
        stiffness_scale=config.plant.stiffness_scale,
    )
    if model is not None:
        q_init = plant_robot.pose_for_output(model.r[0], model.lm.q0)
        return Prepared(model.model_robot, plant_robot, model.lm, model.trajectory, model.n_steps, model.r, q_init)
    model_robot = Robot.load(config.robot, config.sidecar, **texts)
    label = f"{config.source}: " if config.source else ""
    sizes = {"Q": model_robot.n_out, "S": model_robot.n_out, "R": model_robot.n_in,
             "u_max": model_robot.n_in, "u_min": model_robot.n_in}
    for key, size in sizes.items():
        value = getattr(config.mpc, key)
        count = np.atleast_1d(value).size if value is not None else 1
        if count not in (1, size):
            raise ConfigError(
                f"{label}mpc.{key} has {count} values; {Path(config.robot).name} has {size} "
                f"{'outputs' if key in ('Q', 'S') else 'inputs'}: give 1 or {size}"
            )
    try:
        lm = linearize(model_robot, config.q0, config.ts, find_equilibrium=config.find_equilibrium)
    except MbctlError as exc:
        if config.q0 is not None and "not an equilibrium" in str(exc):
            raise ConfigError(f"{label}study.q0: {exc}") from None
        raise
    traj = make_trajectory(config.reference)
    if traj.n_out != model_robot.n_out:
        if traj.n_out == 1:
            raise ConfigError(
                f"the reference has 1 output but {Path(config.robot).name} has "
                f"{model_robot.n_out} ({', '.join(model_robot.output_labels)}); give one "
                "value per output in [reference]"
            )
        raise ConfigError(
            f"the reference has {traj.n_out} outputs; {Path(config.robot).name} has {model_robot.n_out}"
        )
    duration = config.duration or traj.duration
    n_steps = int(round(duration / config.ts))
    if n_steps < 2:
        raise ConfigError(f"study.duration = {duration} s is shorter than two periods of {config.ts} s")
    r = traj.sample(np.arange(n_steps) * config.ts)[0]
    q_init = plant_robot.pose_for_output(r[0], lm.q0)
    return Prepared(model_robot, plant_robot, lm, traj, n_steps, r, q_init)


def controller_context(config: StudyConfig, prepared: Prepared) -> ControllerContext:
    """The :class:`ControllerContext` of a prepared study (see ``prepare``)."""
    return ControllerContext(
        lm=prepared.lm, trajectory=prepared.trajectory, n_steps=prepared.n_steps, mpc=config.mpc, estimator=config.estimator,
        encoder_resolution=config.sensors.resolutions(prepared.model_robot), sections=dict(config.controller_sections),
    )


def check_controllers(config: StudyConfig, controllers: list[str] | None) -> list[str]:
    """The controllers to run (default the study's), each registered and each satisfied
    with the study (its entry's ``check``)."""
    controllers = list(controllers or config.controllers)
    registered = entries()
    for name in controllers:
        if name not in registered:
            raise ConfigError(unknown_controller(name))
    for name in controllers:  # each controller's own check of the study, before any runs
        if registered[name].check is not None:
            registered[name].check(config)
    return controllers


def check_work(config: StudyConfig, controllers, robot, n_steps: int, horizon_every: int = 0) -> None:
    """Refuse up front a study whose dense matrices or time series would not fit in memory
    (see :mod:`mbctl.limits`)."""
    label = f"{config.source}: " if config.source else ""
    try:
        limits.check_memory(
            controllers, n=robot.n, n_in=robot.n_in, n_out=robot.n_out, Np=config.mpc.Np,
            Nc=config.mpc.Nc, n_steps=n_steps, band=config.bench2, horizon_every=horizon_every,
        )
    except ConfigError as exc:
        raise ConfigError(f"{label}{exc}") from None


