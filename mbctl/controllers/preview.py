"""Oracle: the true future reference samples over the horizon (not in the paper)."""

from mbctl.controllers import ControllerContext, mpc_with_reference, register


@register("preview", "oracle: the true future reference over the horizon (the bound)")
def build(ctx: ControllerContext):
    return mpc_with_reference(ctx, "preview")
