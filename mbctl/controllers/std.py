"""Standard velocity-form MPC: the reference is held over the horizon (eq. 9)."""

from mbctl.controllers import ControllerContext, make_estimator, register
from mbctl.mpc import MPCController
from mbctl.references import make_reference


@register("std", "velocity-form MPC, reference held over the horizon (eq. 9)")
def build(ctx: ControllerContext) -> MPCController:
    ref = make_reference("std", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps)
    return MPCController(ctx.lm, ref, ctx.mpc, estimator=make_estimator(ctx))
