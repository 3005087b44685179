"""Oracle: the true future reference samples over the horizon (not in the paper)."""

from mbctl.controllers import ControllerContext, make_estimator, register
from mbctl.mpc import MPCController
from mbctl.references import make_reference


@register("preview", "oracle: the true future reference over the horizon (the bound)")
def build(ctx: ControllerContext) -> MPCController:
    ref = make_reference("preview", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps)
    return MPCController(ctx.lm, ref, ctx.mpc, estimator=make_estimator(ctx))
