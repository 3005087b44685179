"""The paper's Benchmark 2: standard MPC plus a soft output-error band over the horizon."""

from mbctl.controllers import ControllerContext, make_estimator, register
from mbctl.mpc import MPCController
from mbctl.references import make_reference

@register("bench2", "std plus a soft output-error band |r - y(k+i|k)| <= band (Benchmark 2)")
def build(ctx: ControllerContext) -> MPCController:
    ref = make_reference("std", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps)
    band_ref = None
    if ctx.bench2.reference == "plan":  # a band around the planned path r(k+i)
        band_ref = make_reference("preview", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps)
    return MPCController(ctx.lm, ref, ctx.mpc, band=ctx.bench2, band_reference=band_ref, estimator=make_estimator(ctx))
