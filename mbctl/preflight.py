"""The pre-flight: the closed-loop analysis of a study's controller, built exactly as
``mbctl study`` builds it (``mbctl analyze``, the warnings before a run, the design rules'
candidates and ``mbctl tune``'s linear pass).

:mod:`mbctl.analysis` works on built objects (a controller's
:class:`mbctl.feedback.LinearFeedback`, the sensors, the actuator lag); this module builds
them from a study.
"""

from __future__ import annotations

from mbctl import rules
from mbctl.analysis import Analysis, analyze_feedback, suggest
from mbctl.build import Prepared, controller_context, prepare
from mbctl.errors import ConfigError, MbctlError
from mbctl.feedback import LinearController
from mbctl.linear import linearize
from mbctl.plant import Sensors
from mbctl.robustness import perturbed_plants, robust_growth
from mbctl.simulate import build_controller


def analyze_study(config, controller: str | None = None, prepared: Prepared | None = None, hint: bool = False,
                  ctrl=None, robust: bool | None = None, skip_noise=None) -> Analysis:
    """The analysis of ``controller`` (default: the study's first controller but bench2) in
    the study ``config``, built exactly as ``mbctl study`` builds it. ``hint`` (off by
    default; ``mbctl analyze`` sets it): for a loop that fails a rule of :mod:`mbctl.rules`,
    search a concrete --set that meets them all (:func:`mbctl.analysis.suggest`). ``ctrl``: that
    controller already built from ``prepared`` (``mbctl study`` then runs the same object).
    ``robust``: check the ``robust`` rule (:mod:`mbctl.robustness`); None (the default):
    when the loop meets every other rule and the plant is the nominal arm. ``skip_noise``:
    see :func:`mbctl.analysis.analyze_loop` (a design search's cheap necessary test).

    The controller must implement the linear-feedback contract
    (:class:`mbctl.feedback.LinearController`); one that does not is a ConfigError."""
    prepared = prepared or prepare(config)
    ctx = controller_context(config, prepared)
    names = [controller] if controller else list(config.controllers)
    name = next((c for c in names if c != "bench2"), names[0])
    if ctrl is None:
        ctrl = build_controller(name, ctx)  # a plugin's factory under the step limit
    if not isinstance(ctrl, LinearController):
        raise ConfigError(f"controller {name!r} exposes no linear feedback (linear_feedback(), see "
                          "mbctl.feedback); mbctl analyze cannot model it")
    fb = ctrl.linear_feedback()
    sensors = Sensors(config.sensors, config.ts, ctx.lm.n, config.sensors.resolutions(ctx.lm.robot))
    plant_lm = plant_at = None
    p = config.plant
    if p.payload_scale != 1.0 or p.payload_delta != 0.0 or p.stiffness_scale != 1.0:
        # the simulated arm differs from the controller's model: linearise it where it rests
        plant_lm = linearize(prepared.plant_robot, ctx.lm.q0, config.ts, find_equilibrium=True)

        def plant_at(lm_j):  # the simulated arm at a segment's pose
            return linearize(prepared.plant_robot, lm_j.q0, config.ts, find_equilibrium=True)

    res = analyze_feedback(name, fb, sensors, config.plant.actuator_tau, sensors.resolution, plant_lm,
                           plant_at, skip_noise=skip_noise)
    if res.noise_skipped:  # a design search's candidate that its cheap test ruled out
        return res
    if robust or (robust is None and plant_lm is None and rules.meets(res)):
        check_robustness(res, fb, sensors, config.plant.actuator_tau, ctx.lm)
    if plant_lm is not None:
        res.notes.append("the plant part is the simulated arm (plant.* mismatch), the controller the nominal model")
    if name == "bench2":
        res.notes.append("bench2: the poles are those of std; its output band, when active, is outside this analysis")
    if hint and not rules.meets(res):  # a hint is a --set the analysis checked, or says none was found
        res.hints.append(suggest(config, prepared, name, _trial))
    return res


def check_robustness(res: Analysis, fb, sensors, actuator_tau: float, lm) -> None:
    """Fill ``res.robust_growth_per_s`` and ``res.robust_hz`` (the ``robust`` rule) for a
    stable loop of the law ``fb`` on the arm of ``lm``; nothing for an arm without springs."""
    if res.status == "unstable":
        return
    worst = robust_growth(fb, sensors, actuator_tau, perturbed_plants(lm))
    if worst is not None:
        res.robust_growth_per_s, res.robust_hz = worst


def _trial(config, name: str, prepared: Prepared) -> Analysis:
    return analyze_study(config, name, prepared, hint=False)


def preflight(config, controllers: list[str], prepared: Prepared, built: dict | None = None,
              hint: bool = False) -> Analysis | None:
    """The closed-loop analysis of the study's first controller that exposes a linear
    feedback (std, erd and preview share their poles), or None when none does.

    built: name -> controller built from ``prepared``; a controller the analysis builds is
    added to it, so the run that follows uses that object rather than building it again.
    hint: search a concrete (Np, R) for an unstable loop (for a person; sweeps skip it)."""
    for name in controllers:
        try:
            ctrl = None
            if built is not None:
                ctrl = built.get(name) or built.setdefault(
                    name, build_controller(name, controller_context(config, prepared)))
            return analyze_study(config, name, prepared, hint=hint, ctrl=ctrl)
        except MbctlError:
            continue
    return None
