"""MPC-ERD: the reference over the horizon from a DMD-fitted autonomous model (eq. 10-15)."""

from mbctl.controllers import ControllerContext, make_estimator, register
from mbctl.mpc import MPCController
from mbctl.references import make_reference


@register("erd", "MPC with embedded reference dynamics, A_r fitted by DMD (eq. 10-15)")
def build(ctx: ControllerContext) -> MPCController:
    ref = make_reference("erd", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps, config=ctx.erd)
    return MPCController(ctx.lm, ref, ctx.mpc, estimator=make_estimator(ctx))
