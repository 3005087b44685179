"""The controller registry and the plugin contract: ``--ctrl NAME`` picks a factory here.

A controller is a factory decorated with ``@register("name", ...)``: a module in this
package, or a plugin outside it, found through the entry-point group
``mbctl.controllers`` (see :class:`mbctl._util.Registry`)::

    # the plugin's pyproject.toml
    [project.entry-points."mbctl.controllers"]
    lqr = "mbctl_lqr"        # importing the module runs its @register("lqr", ...)

The factory takes a :class:`ControllerContext` and returns an object that satisfies the
:class:`Controller` protocol (checked when it is built). A controller that owns a study
section declares it: ``@register("bench2", section="bench2", config=BandConfig)`` makes
``[bench2]`` a valid section of a study file (its keys come from the dataclass's fields,
see :mod:`mbctl.schema`), and the factory reads the resolved dataclass as
``ctx.section("bench2")``.

See ``examples/lqr_plugin/`` for a complete plugin.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from mbctl._util import Registry
from mbctl.costs import cost_sections, cost_terms
from mbctl.errors import MbctlError, RegistryError
from mbctl.estimators import EstimatorConfig, KalmanEstimator
from mbctl.mpc import MPCConfig, MPCController
from mbctl.references import make_reference


@runtime_checkable
class Controller(Protocol):
    """What the closed loop (:func:`mbctl.simulate.run_closed_loop`) asks of a controller.

    name: the registered name (set by :func:`make_controller`).
    log: a :class:`mbctl.mpc.StepLog` with one entry per step of the last reset(); the
        loop may replace it with ``log.truncated(n)`` when the run ends early.
    reset(q_meas, v_est, u_prev=None, n_steps=0, horizon_every=0): start a run from the
        encoder angles [rad] and the speed estimate [rad/s] at rest, with u(-1) = u_prev
        [N m]; allocate the log for n_steps; keep the horizon every horizon_every steps
        (0: never) when the controller has one. A second reset repeats the first run.
    step(k, q_meas, v_est) -> u(k): the torque command [N m], shape (n_in,), within the
        controller's input bounds; it may return the same buffer at every step.
    """

    name: str
    log: object

    def reset(self, q_meas: np.ndarray, v_est: np.ndarray, u_prev: np.ndarray | None = None,
              n_steps: int = 0, horizon_every: int = 0) -> None: ...

    def step(self, k: int, q_meas: np.ndarray, v_est: np.ndarray) -> np.ndarray: ...


class ControllerContext:
    """Everything a controller factory may use.

    lm: the linear model (:class:`mbctl.linear.LinearModel`); trajectory: the planned
    reference; n_steps: control steps of the run; mpc: the shared [mpc] tuning; estimator:
    the [estimator] settings; encoder_resolution: one encoder count per joint [rad or m] (for the Kalman
    filter); sections: the resolved study sections owned by controllers (name ->
    dataclass). A section not given is its dataclass's defaults. ``ctx.bench2`` reads
    as ``ctx.section("bench2")``.
    """

    def __init__(self, lm, trajectory, n_steps: int, mpc=None, estimator=None,
                 encoder_resolution: float = 0.0, sections: dict | None = None, **section_configs):
        self.lm, self.trajectory, self.n_steps = lm, trajectory, n_steps
        self.mpc = mpc if mpc is not None else MPCConfig()
        self.estimator = estimator if estimator is not None else EstimatorConfig()
        self.encoder_resolution = encoder_resolution
        self.sections = {**(sections or {}), **section_configs}
        owned = {**controller_sections(), **cost_sections()}
        unknown = [key for key in self.sections if key not in owned]
        if unknown:
            raise RegistryError(
                f"no controller or cost term owns the section [{unknown[0]}]; their sections are "
                f"{', '.join(sorted(owned)) or 'none'}"
            )

    def cost_terms(self) -> list:
        """The MPC's cost terms (:func:`mbctl.costs.cost_terms`): the [mpc] ones, and the
        plugin terms whose sections switch them on."""
        return cost_terms(self.mpc, self.sections)

    def section(self, name: str):
        """The resolved config dataclass of the controller section ``name``."""
        return resolve_section(name, self.sections, f"no controller owns the section [{name}]")

    def __getattr__(self, name: str):
        if name.startswith("_") or name == "sections":
            raise AttributeError(name)
        if name in controller_sections() or name in cost_sections():
            return self.section(name)
        raise AttributeError(f"ControllerContext has no attribute {name!r}")


def make_estimator(ctx: ControllerContext):
    """The controller-side state estimator of ``ctx.estimator`` (None: the sensors')."""
    if ctx.estimator.kind == "kalman":
        return KalmanEstimator(ctx.lm, ctx.estimator, ctx.encoder_resolution)
    return None


@dataclass(frozen=True)
class ControllerEntry:
    """A registered controller.

    factory: ControllerContext -> Controller. summary: one line for listings.
    section, config: the study section the controller owns and its frozen config
        dataclass (keys, types and defaults from its fields), or None.
    baseline: the controller the others are compared with in summaries and reports
        (std: "improvement over std").
    check: an optional check of a whole study before any controller runs,
        check(study_config) raising :class:`mbctl.errors.ConfigError`.
    """

    name: str
    factory: Callable[[ControllerContext], Controller]
    summary: str = ""
    section: str | None = None
    config: type | None = None
    baseline: bool = False
    check: Callable | None = None


def _builtins() -> None:
    for info in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{info.name}")


def _wrap(name: str, obj) -> ControllerEntry:
    """A bare factory from an entry point ``name = "module:factory"``."""
    if isinstance(obj, ControllerEntry):
        return obj
    if not callable(obj):
        raise RegistryError(f"plugin controller {name!r}: the entry point names {obj!r}, not a factory")
    return ControllerEntry(name, obj, (obj.__doc__ or "").strip().splitlines()[0] if obj.__doc__ else "")


CONTROLLERS = Registry("controller", "mbctl.controllers", builtins=_builtins, wrap=_wrap)


def register(name: str, summary: str = "", *, section: str | None = None, config: type | None = None,
             baseline: bool = False, check: Callable | None = None):
    """Register a controller factory under ``name``; a duplicate name is an error, and so
    is a section that another controller already owns or that names a core section."""
    if (section is None) != (config is None):
        raise RegistryError(f"controller {name!r}: give both section and config, or neither")

    def deco(factory):
        if section is not None:
            core = _core_sections()
            if section in core:
                raise RegistryError(f"controller {name!r} claims the core study section [{section}]")
            for other in CONTROLLERS.table.values():
                if other.section == section:
                    raise RegistryError(f"controllers {other.name!r} and {name!r} both claim the section [{section}]")
        entry = ControllerEntry(name, factory, summary or (factory.__doc__ or "").strip(), section, config,
                                baseline, check)
        CONTROLLERS.add(name, entry)
        return factory

    return deco


def _core_sections() -> set[str]:
    return {"study", "reference", "mpc", "estimator", "plant", "sensors", "record"}


def controller_sections() -> dict[str, type]:
    """Section name -> config dataclass, for every controller that owns one."""
    return {e.section: e.config for _, e in CONTROLLERS.items() if e.section is not None}


def resolve_section(name: str, given: dict, missing: str):
    """The config of the controller section ``name``: the one in ``given`` (name -> config),
    or the owning controller's defaults; ``missing`` is the error text for a section no
    controller owns. One lookup for the study and the controller context."""
    if name in given:
        return given[name]
    owned = {**controller_sections(), **cost_sections()}  # plugin cost terms' sections too
    if name not in owned:
        raise RegistryError(missing)
    return owned[name]()


def entries() -> dict[str, ControllerEntry]:
    return dict(CONTROLLERS.items())


def baseline() -> str | None:
    """The name of the baseline controller (std), or None."""
    return next((name for name, e in sorted(CONTROLLERS.items()) if e.baseline), None)


def mpc_with_reference(ctx: ControllerContext, reference: str, **options):
    """The shared velocity-form MPC with the named reference model (see references.py)."""
    ref = make_reference(reference, ctx.trajectory, ctx.lm.ts, ctx.mpc.Np, ctx.n_steps, **options)
    return MPCController(ctx.lm, ref, ctx.mpc, estimator=make_estimator(ctx), terms=ctx.cost_terms())


def names() -> list[str]:
    return CONTROLLERS.names()


def unknown_controller(name: str) -> str:
    return CONTROLLERS.unknown(name, f"unknown controller {name!r}; valid controllers are {', '.join(names())}")


class ControllerFailed(RegistryError):
    """A plugin controller broke its contract (its factory raised, or returned something
    that is no controller): that controller's failed outcome, the plugin named."""


def plugin_of(name: str) -> str | None:
    """How to name the plugin behind controller ``name`` in a message ("plugin controller
    'lqr' (entry point lqr = 'mbctl_lqr')"), or None for a controller of mbctl itself.
    A plugin's controller runs sandboxed (see :func:`mbctl.simulate.guard_step`)."""
    if name not in CONTROLLERS:
        return None
    origin = CONTROLLERS.origin.get(name)
    module = getattr(CONTROLLERS[name].factory, "__module__", "") or ""
    if origin is None and (module == "mbctl" or module.startswith("mbctl.")):
        return None
    return f"plugin controller {name!r} ({'entry point ' + origin if origin else 'module ' + module})"


def make_controller(name: str, ctx: ControllerContext) -> Controller:
    if name not in CONTROLLERS:
        raise RegistryError(unknown_controller(name))
    plugin = plugin_of(name)
    if plugin is None:
        ctrl = CONTROLLERS[name].factory(ctx)
    else:
        try:
            ctrl = CONTROLLERS[name].factory(ctx)
        except (KeyboardInterrupt, MbctlError):
            raise
        except BaseException as exc:  # noqa: BLE001 - a plugin's bug (or sys.exit) is its own outcome
            raise ControllerFailed(f"{plugin}: its factory raised {_exc_text(exc)}") from None
    if not _has_contract(ctrl):
        missing = [m for m in ("reset", "step", "log") if not hasattr(ctrl, m)]
        raise (ControllerFailed if plugin else RegistryError)(
            f"{plugin or f'controller {name!r}'}: its factory returned a {type(ctrl).__name__} without "
            f"{', '.join(missing)}; a controller needs reset(), step() and log (mbctl.controllers.Controller)"
        )
    try:
        ctrl.name = name
    except Exception as exc:  # noqa: BLE001 - a read-only object
        raise ControllerFailed(f"{plugin or f'controller {name!r}'}: cannot set its name ({_exc_text(exc)})") from None
    return ctrl


def _exc_text(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"SystemExit (sys.exit({exc.code!r}))"
    return " ".join(f"{type(exc).__name__}: {exc}".split())[:300]


def _has_contract(ctrl) -> bool:
    """reset, step and log, before ``name`` is set."""
    return all(hasattr(ctrl, m) for m in ("reset", "step", "log"))
