"""Standard velocity-form MPC: the reference is held over the horizon (eq. 9)."""

from mbctl.controllers import ControllerContext, mpc_with_reference, register


@register("std", "velocity-form MPC, reference held over the horizon (eq. 9)", baseline=True)
def build(ctx: ControllerContext):
    return mpc_with_reference(ctx, "std")
