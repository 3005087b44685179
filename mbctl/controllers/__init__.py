"""The controller registry: ``--ctrl NAME`` picks a factory registered here.

A controller is one file in this package that decorates a factory with
``@register("name")``. The factory takes a :class:`ControllerContext` and returns an
object with ``reset(q_meas, v_est, u_prev, n_steps)`` and
``step(k, q_meas, v_est) -> u``; all current ones are :class:`mbctl.mpc.MPCController`.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field
from typing import Callable

from mbctl.errors import RegistryError
from mbctl.linear import LinearModel
from mbctl.mpc import BandConfig, MPCConfig
from mbctl.estimators import EstimatorConfig
from mbctl.references import ErdConfig
from mbctl.trajectories import Trajectory


@dataclass(frozen=True)
class ControllerContext:
    """Everything a controller factory may use."""

    lm: LinearModel
    trajectory: Trajectory
    n_steps: int
    mpc: MPCConfig = field(default_factory=MPCConfig)
    erd: ErdConfig = field(default_factory=ErdConfig)
    bench2: BandConfig = field(default_factory=BandConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    encoder_resolution: float = 0.0  # one encoder count [rad], for the Kalman filter


def make_estimator(ctx: ControllerContext):
    """The controller-side state estimator of ``ctx.estimator`` (None: the sensors')."""
    if ctx.estimator.kind == "kalman":
        from mbctl.estimators import KalmanEstimator

        return KalmanEstimator(ctx.lm, ctx.estimator, ctx.encoder_resolution)
    return None


@dataclass(frozen=True)
class ControllerEntry:
    name: str
    factory: Callable[[ControllerContext], object]
    summary: str


CONTROLLERS: dict[str, ControllerEntry] = {}


def register(name: str, summary: str = ""):
    """Register a controller factory under ``name``; a duplicate name is an error."""

    def deco(factory):
        if name in CONTROLLERS:
            raise RegistryError(f"controller {name!r} is registered twice")
        CONTROLLERS[name] = ControllerEntry(name, factory, summary or (factory.__doc__ or "").strip())
        return factory

    return deco


def mpc_with_reference(ctx: ControllerContext, reference: str, **options):
    """The shared velocity-form MPC with the named reference model (see references.py)."""
    from mbctl.mpc import MPCController
    from mbctl.references import make_reference

    ref = make_reference(reference, ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps, **options)
    return MPCController(ctx.lm, ref, ctx.mpc, estimator=make_estimator(ctx))


def _discover() -> None:
    for info in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{info.name}")


def names() -> list[str]:
    _discover()
    return sorted(CONTROLLERS)


def make_controller(name: str, ctx: ControllerContext):
    _discover()
    if name not in CONTROLLERS:
        raise RegistryError(
            f"unknown controller {name!r}; valid controllers are {', '.join(sorted(CONTROLLERS))}"
        )
    ctrl = CONTROLLERS[name].factory(ctx)
    ctrl.name = name
    return ctrl
