"""Nonlinear MPC on the multibody model (real-time iteration SQP, :mod:`mbctl.nmpc`), with
the reference over the horizon from the same models as erd, std and preview."""

import dataclasses

import numpy as np

from mbctl.controllers import ControllerContext, register
from mbctl.errors import ConfigError
from mbctl.mpc import _weights
from mbctl.nmpc import NMPCConfig, NMPCController
from mbctl.nmpc_config import NMPC_CONTROLLERS, derived_interval_steps
from mbctl.references import make_reference


def _build(ctx: ControllerContext, reference: str, **options):
    config = ctx.section("nmpc")
    lm = ctx.lm
    if config.interval_steps == 0:  # derived from the arm: a horizon of 2 [mpc] Np
        steps = derived_interval_steps(config.intervals, ctx.mpc.Np, lm)
        config = dataclasses.replace(config, interval_steps=steps)
    ref = make_reference(reference, ctx.trajectory, lm.ts, config.horizon_steps, ctx.n_steps, **options)
    robot = lm.robot
    u_max = _weights(robot.effort_limit if ctx.mpc.u_max is None else ctx.mpc.u_max, lm.n_in, "u_max")
    u_min = -u_max if ctx.mpc.u_min is None else _weights(ctx.mpc.u_min, lm.n_in, "u_min")
    if np.any(u_min >= u_max):
        raise ConfigError(f"mpc.u_min = {u_min.tolist()} must be below mpc.u_max = {u_max.tolist()}")
    return NMPCController(lm, ref, config, u_min, u_max, ctx.estimator, ctx.encoder_resolution)


@register(NMPC_CONTROLLERS[0], "nonlinear MPC (RTI Gauss-Newton SQP on the Pinocchio model) with the DMD reference model of erd",
          section="nmpc", config=NMPCConfig)
def build_erd(ctx: ControllerContext):
    return _build(ctx, "erd", config=ctx.section("erd"))


@register(NMPC_CONTROLLERS[1], "nonlinear MPC with the reference held over the horizon (as std)")
def build_std(ctx: ControllerContext):
    return _build(ctx, "std")


@register(NMPC_CONTROLLERS[2], "nonlinear MPC with the true future reference (as preview, the oracle)")
def build_preview(ctx: ControllerContext):
    return _build(ctx, "preview")
