"""The paper's Benchmark 2: standard MPC plus a soft output-error band over the horizon."""

from mbctl.controllers import ControllerContext, make_estimator, register
from mbctl.errors import ConfigError
from mbctl.mpc import BandConfig, MPCController
from mbctl.references import make_reference


def check(config) -> None:
    """The band's horizon steps must lie within 1..Np (checked before any controller runs)."""
    band, Np = config.section("bench2"), config.mpc.Np
    last = band.last_step or Np
    if not band.first_step <= last <= Np:
        label = f"{config.source}: " if config.source else ""
        raise ConfigError(
            f"{label}bench2 band steps {band.first_step}..{last} lie outside the horizon "
            f"1..{Np} (mpc.Np); set bench2.first_step and bench2.last_step within it"
        )


@register("bench2", "std plus a soft output-error band |r - y(k+i|k)| <= band (Benchmark 2)",
          section="bench2", config=BandConfig, check=check)
def build(ctx: ControllerContext) -> MPCController:
    band = ctx.section("bench2")
    ref = make_reference("std", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps)
    band_ref = None
    if band.reference == "plan":  # a band around the planned path r(k+i)
        band_ref = make_reference("preview", ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps)
    return MPCController(ctx.lm, ref, ctx.mpc, band=band, band_reference=band_ref, estimator=make_estimator(ctx),
                         terms=ctx.cost_terms())
