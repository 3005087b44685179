"""Stage 9: a study is a robot, a reference, controllers, a plant and sensors.

Study files are TOML (``studies/*.toml``). Every key has a default equal to the paper's
value; an unknown key is an error that names it. Sections:

    [study]      robot (required in a file), sidecar, name, controllers, ts [s],
                 duration [s] (0: the reference's length), q0 [rad] (linearisation point),
                 find_equilibrium (solve the passive joints of q0 for balance)
    [reference]  kind = "quintic" | "pick_place" | "sine", and that kind's keys
    [mpc]        Np, Nc, Q, R, S, u_max, u_min, fast_path, warm_start, eps_abs, max_iter,
                 output, passive_weight, passive_rest_weight, passive_rest_angle_weight,
                 passive_angle_weight, relinearize_every, solver
    [estimator]  kind = "differentiator" | "kalman", accel_noise, angle_noise
    [plant]      integrator, substeps, actuator_tau, payload_delta, payload_scale, stiffness_scale
    [sensors]    encoder_ppr, angle_noise, speed_filter_hz, speed_filter_order, seed
    [record]     enabled, horizon_every, arm_every

and one section per controller that owns one (the registry, :mod:`mbctl.controllers`):

    [erd]        ns, window_start, rcond
    [bench2]     band, first_step, last_step, stride, reference, slack, penalty, slack_weight,
                 warm_start
    [<plugin>]   the keys of the plugin's config dataclass (a controller's, or a cost
                 term's: :mod:`mbctl.costs`)

The stages live in three modules: :mod:`mbctl.studyconfig` (the study file, read and
checked), :mod:`mbctl.build` (the robots, linear model and reference it builds) and this
one (running it); the pre-flight analysis is :mod:`mbctl.preflight`. The names of the
first two are re-exported here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mbctl import limits
from mbctl._util import atomic_write
from mbctl.build import Prepared, check_controllers, check_work, controller_context, prepare
from mbctl.controllers import ControllerFailed, plugin_of
from mbctl.defaults import derive_design, refusal
from mbctl.errors import ConfigError, MbctlError
from mbctl.plant import plant_scheme
from mbctl.preflight import preflight
from mbctl.recording import write_recording
from mbctl.robot import Robot, Sidecar, default_sidecar_path, resolve_urdf
from mbctl.rundir import RunDirectory, RunDirectoryError, interrupted
from mbctl.simulate import build_controller, failed_run, run_closed_loop, stdout_to_stderr
from mbctl.studyconfig import (  # noqa: F401 - re-exported: the study's config stage
    CORE_SECTIONS,
    DEFAULT_CONTROLLERS,
    STUDY_SCHEMA,
    RecordConfig,
    StudyConfig,
    all_sections,
    build_section,
    check_run_name,
    controller_side_key,
    load_study,
    plugin_sections,
    read_study_toml,
    resolved_reference,
    study_from_dict,
)

__all__ = ["Prepared", "Simulation", "StudyConfig", "StudyResult", "controller_context", "load_study", "prepare", "run_study",
           "simulate", "study_for_urdf", "study_from_dict"]


def study_for_urdf(robot: str, overrides: dict | None = None, second_pass: bool = True) -> StudyConfig:
    """The study `mbctl study <urdf>` runs: the one the arm's sidecar names in
    ``[defaults] study``, or else one derived from the arm (:mod:`mbctl.defaults`).
    ``overrides`` (section.key -> value) win over both."""

    overrides = dict(overrides or {})
    # absolute, but a link stays a link: a linked URDF's sidecar is the one beside the link
    spec = robot if robot.startswith("example-robot-data:") else os.path.abspath(robot)
    sidecar = overrides.pop("study.sidecar", None)
    sidecar_path = Path(sidecar) if sidecar else default_sidecar_path(resolve_urdf(robot), robot)
    side = Sidecar.load(sidecar_path) if sidecar_path.is_file() else None
    name = Path(robot).stem
    if side is not None and side.default_study is not None:
        if not side.default_study.is_file():
            raise ConfigError(f"{side.path}: defaults.study names {side.default_study}, which does not exist; "
                              "fix the path or remove [defaults] to derive a study from the arm")
        raw = read_study_toml(side.default_study)
        raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
        raw["study"] = {**raw.get("study", {}), "robot": spec, "name": name}
        if sidecar:
            raw["study"]["sidecar"] = str(Path(sidecar).resolve())
        raw["study"].pop("sidecar", None) if not sidecar else None
        return study_from_dict(raw, side.default_study, overrides)
    if side is None:  # Robot.load gives the one-line error that says what to create
        Robot.load(robot, sidecar)
    design = derive_design(spec, str(Path(sidecar).resolve()) if sidecar else None, overrides,
                           second_pass=second_pass)
    raw = design.raw
    raw["study"]["name"] = name
    return dataclasses.replace(study_from_dict(raw, None, overrides), design=design)



# ------------------------------------------------------------------------------ running
class Simulation(NamedTuple):
    """What :func:`simulate` returns: ``results`` (controller name -> RunResult) and the
    ``plant_robot`` they ran on (a named tuple: ``results, robot = simulate(...)`` reads it too)."""

    results: dict
    plant_robot: Robot


@dataclass
class StudyResult:
    config: StudyConfig
    out_dir: Path
    results: dict  # name -> RunResult
    recordings: dict  # name -> Path
    wall_s: dict  # name -> seconds
    analysis: object = None  # the pre-flight mbctl.analysis.Analysis, or None

    def summary(self) -> dict:
        return {name: res.metrics for name, res in self.results.items()}


def simulate(config: StudyConfig, controllers: list[str] | None = None, *, horizon_every: int = 0,
             echo=None, on_result=None, on_prepared=None, on_analysis=None, reuse: dict | None = None):
    """Run every controller of a study on the same plant and sensors, in memory.

    Returns a :class:`Simulation` (results: name -> RunResult, and the plant_robot). ``on_result(name, res, plant_robot)``
    is called as each controller finishes (the run directory writer uses it);
    ``on_prepared()`` once every input is validated, before the first controller runs.
    ``on_analysis(analysis)`` is called with the pre-flight closed-loop analysis
    (:func:`mbctl.analysis.analyze_study`, or None for a controller it cannot model) before
    any simulation; ``echo.warn`` gets one line per warning of it.

    reuse: a dict that keeps, per :func:`controller_side_key`, the model side of
    ``prepare`` and the controllers built, for the next study with the same key (a sweep's
    worker: cases that change only plant.* or sensors.* keys). A controller is reset at the
    start of every run, so a reused one runs exactly as a new one. Not thread-safe: one
    dict per thread.
    """
    controllers = check_controllers(config, controllers)
    entry = None
    if reuse is not None:
        key = controller_side_key(config)
        entry = reuse.get(key)
    prepared = prepare(config, entry["model"] if entry is not None else None)
    model_robot, plant_robot, n_steps = prepared.model_robot, prepared.plant_robot, prepared.n_steps
    if reuse is not None and entry is None:
        entry = reuse[key] = {"model": prepared, "ctrls": {}, "ctx": None}
    check_work(config, controllers, model_robot, n_steps, horizon_every)
    for note in model_robot.notes if echo is not None else ():  # joints locked by default, ...
        echo.warn(note)
    # the plant's substeps are a property of the arm: resolved once, not per controller
    plant_config = config.plant
    if not plant_config.substeps or plant_config.integrator == "auto":
        integrator, substeps = plant_scheme(plant_robot, config.ts, plant_config)
        if not plant_config.substeps:
            limits.check_substeps(substeps, config.ts, n_steps, len(controllers), plant_robot.n)
        plant_config = dataclasses.replace(plant_config, integrator=integrator, substeps=substeps)
    if entry is not None:
        ctx = entry["ctx"] = entry["ctx"] or controller_context(config, prepared)
    else:
        ctx = controller_context(config, prepared)
    # controllers already built (by the pre-flight, or for an earlier study of the same
    # controller side), run as they are: a run starts with ctrl.reset
    built: dict = entry["ctrls"] if entry is not None else {}
    if on_analysis is not None or echo is not None:
        # the concrete (Np, R) search is `mbctl analyze`'s: it would cost the run start-up
        analysis = preflight(config, controllers, prepared, built, hint=False)
        if echo is not None and analysis is not None:
            for line in analysis.warnings():
                # facts only; a change to try is `mbctl analyze`'s, which checks it first
                more = ["`mbctl analyze` on this study searches for a --set that it checks"] \
                    if analysis.status != "stable" else []
                hint = "; ".join(analysis.diagnosis + analysis.hints + more)
                echo.warn(f"pre-flight: {line}" + (f" ({hint})" if hint else ""))
        if on_analysis is not None:
            on_analysis(analysis)
    if on_prepared is not None:
        on_prepared()
    results = {}
    for name in controllers:
        t0 = time.perf_counter()
        ctrl = built.get(name) if entry is not None else built.pop(name, None)
        progress = echo.progress(name, n_steps) if echo is not None else None
        # what a plugin prints goes to stderr: mbctl's stdout is its table or its JSON
        quiet = stdout_to_stderr() if plugin_of(name) else contextlib.nullcontext()
        try:
            with quiet:
                if ctrl is None:  # a plugin's factory under the step limit too
                    ctrl = build_controller(name, ctx)
                    if entry is not None:
                        built[name] = ctrl
                res = run_closed_loop(
                    ctrl, plant_robot, prepared.r, config.ts, n_steps, prepared.q_init, plant_config,
                    config.sensors, progress=progress, horizon_every=horizon_every, kernels=config.kernels,
                )
        except ControllerFailed as exc:  # a plugin that broke its contract: its own outcome
            res = failed_run(name, str(exc), plant_robot, prepared.r, config.ts)
        if echo is not None:
            echo.done(name)
        res.metrics["wall_s"] = time.perf_counter() - t0
        results[name] = res
        if on_result is not None:
            on_result(name, res, plant_robot)
    return Simulation(results, plant_robot)


def default_out_dir(config: StudyConfig) -> Path:
    """runs/<study name>, under the current directory."""
    return Path("runs") / check_run_name(config.name)


def _write_failure(exc: Exception, where: Path) -> str:
    """Why a write failed, in a few words (a full disk is named even when the writer only
    says that its thread stopped)."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    try:
        if shutil.disk_usage(where).free < 1 << 20:
            return "No space left on device"
    except OSError:
        pass
    return str(exc) or type(exc).__name__


def run_study(
    config: StudyConfig,
    controllers: list[str] | None = None,
    out_dir: Path | None = None,
    *,
    record: bool | None = None,
    echo=None,
) -> StudyResult:
    """Run every controller on the same plant and sensors; write the run directory.

    The run directory holds ``summary.json``, ``study.toml`` (the resolved study),
    ``<ctrl>.npz`` (time series) and ``<ctrl>.rrd`` (Rerun). Everything is written into a
    sibling temporary directory that replaces the run directory only when the run is
    complete (see :mod:`mbctl.rundir`): a failing or interrupted run leaves an earlier
    run there untouched, and a second run into the same directory at once is refused.
    """
    controllers = check_controllers(config, controllers)
    for name in controllers:  # each names files in the run directory
        check_run_name(name, "controller name")
    why = refusal(config.design, config.design.robot_spec) if config.design is not None else None
    if why:  # a derived design that meets no rule set does not run (mbctl.defaults)
        raise ConfigError(why)
    record = config.record.enabled if record is None else record
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(config)
    rundir = RunDirectory(out_dir)
    rundir.check()  # nothing is written before every input is validated
    config = dataclasses.replace(config, controllers=tuple(controllers))
    recordings = {}

    def _write(path: Path, write) -> None:
        try:
            atomic_write(path, write)
        except (OSError, RuntimeError) as exc:  # rerun's file writer raises RuntimeError
            raise RunDirectoryError(
                f"{out_dir}: cannot write {path.name} ({_write_failure(exc, path.parent)}); "
                "the directory is unchanged"
            ) from None

    analysis = []
    finished: dict = {}  # name -> metrics, as each controller finishes
    units: dict = {}  # each input's effort unit and each joint's coordinate unit (for report)

    def summary_of(metrics: dict, n_steps: int) -> dict:
        return {
            "study": config.name,
            "source": config.source,
            "robot": config.robot,
            "n_steps": n_steps,
            "ts": config.ts,
            "controllers": metrics,
            "analysis": analysis[0].to_dict() if analysis and analysis[0] is not None else None,
            **units,
        }

    def write(name, res, plant_robot):
        if not units:  # N m and rad on a revolute joint, N and m on a prismatic one
            units["effort_units"] = [plant_robot.unit(int(i), "effort") for i in plant_robot.actuated]
            units["joint_units"] = [plant_robot.unit(i, "q") for i in range(plant_robot.n)]
        _write(rundir.staging / f"{name}.npz", lambda p: save_npz(res, p))
        if record:
            _write(rundir.staging / f"{name}.rrd", lambda p: write_recording(res, p, config, plant_robot))
            recordings[name] = out_dir / f"{name}.rrd"
        # what an interrupt or a kill keeps (mbctl.rundir): the controllers finished so far.
        # `finished` names a controller only once the summary on disk lists it, so an
        # interrupt between the two writes keeps a partial result that says what it holds.
        done = {**finished, name: res.metrics}
        partial = {**summary_of(done, res.t.size), "complete": False,
                   "unfinished": [c for c in controllers if c not in done]}
        if not finished:
            _write(rundir.staging / "study.toml", lambda p: p.write_text(to_toml(config.to_dict())))
        _write(rundir.staging / "summary.json", lambda p: p.write_text(json.dumps(partial, indent=2)))
        finished[name] = res.metrics

    with rundir:
        try:
            results = simulate(
                config, controllers, horizon_every=config.record.horizon_every if record else 0,
                echo=echo, on_result=write, on_prepared=rundir.open, on_analysis=analysis.append,
            ).results
        except KeyboardInterrupt:
            raise interrupted(rundir, list(finished), "controller") from None
        n_steps = next(iter(results.values())).t.size
        summary = summary_of({name: res.metrics for name, res in results.items()}, n_steps)
        _write(rundir.staging / "study.toml", lambda p: p.write_text(to_toml(config.to_dict())))
        _write(rundir.staging / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
        rundir.commit()
    wall = {name: res.metrics["wall_s"] for name, res in results.items()}
    return StudyResult(config, out_dir, results, recordings, wall, analysis[0] if analysis else None)


def save_npz(res, path: Path) -> None:
    with open(path, "wb") as fh:
        np.savez(
            fh,
            t=res.t, q=res.q, v=res.v, q_meas=res.q_meas, v_est=res.v_est, r=res.r, y=res.y,
            y_meas=res.y_meas, u_cmd=res.u_cmd, tau=res.tau, solve_us=res.log.solve_us,
            iterations=res.log.iterations, status=res.log.status, slack=res.log.slack,
            band=np.array(np.nan if res.band is None else res.band),
            joint_names=np.array(res.joint_names), passive=np.array(res.passive, dtype=np.int64),
        )


def to_toml(d: dict) -> str:
    """A minimal TOML writer for the resolved study (tables of scalars and lists)."""

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        raise MbctlError(f"cannot write {v!r} to TOML")

    lines = []
    for section, table in d.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            lines.append(f"{k} = {fmt(v)}")
        lines.append("")
    return "\n".join(lines)
