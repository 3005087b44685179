"""MPC-ERD: the reference over the horizon from a DMD-fitted autonomous model (eq. 10-15)."""

from mbctl.controllers import ControllerContext, mpc_with_reference, register
from mbctl.references import ErdConfig


@register("erd", "MPC with embedded reference dynamics, A_r fitted by DMD (eq. 10-15)",
          section="erd", config=ErdConfig)
def build(ctx: ControllerContext):
    return mpc_with_reference(ctx, "erd", config=ctx.section("erd"))
