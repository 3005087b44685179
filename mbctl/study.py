"""Stage 9: a study is a robot, a reference, controllers, a plant and sensors.

Study files are TOML (``studies/*.toml``). Every key has a default equal to the paper's
value; an unknown key is an error that names it. Sections:

    [study]      robot (required in a file), sidecar, name, controllers, ts [s],
                 duration [s] (0: the reference's length), q0 [rad] (linearisation point),
                 find_equilibrium (solve the passive joints of q0 for balance)
    [reference]  kind = "quintic" | "pick_place" | "sine", and that kind's keys
    [mpc]        Np, Nc, Q, R, S, u_max, u_min, fast_path, warm_start, eps_abs, max_iter,
                 output, passive_weight, passive_rest_weight, relinearize_every, solver
    [estimator]  kind = "differentiator" | "kalman", accel_noise, angle_noise
    [plant]      substeps, actuator_tau, payload_delta, payload_scale, stiffness_scale
    [sensors]    encoder_ppr, angle_noise, speed_filter_hz, speed_filter_order, seed
    [record]     enabled, horizon_every, arm_every

and one section per controller that owns one (the registry, :mod:`mbctl.controllers`):

    [erd]        ns, window_start, rcond
    [bench2]     band, first_step, last_step, stride, reference, slack, penalty, slack_weight,
                 warm_start
    [<plugin>]   the keys of the plugin's config dataclass
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl import limits, schema
from mbctl._util import atomic_write, read_toml
from mbctl.errors import ConfigError, MbctlError
from mbctl.estimators import EstimatorConfig
from mbctl.mpc import MPCConfig
from mbctl.plant import PlantConfig, SensorConfig


DEFAULT_CONTROLLERS = ("std", "erd")


@dataclass(frozen=True)
class RecordConfig:
    """Rerun recording.

    enabled: write one ``<controller>.rrd`` per controller.
    horizon_every: log the horizon the controller sees (reference model and predicted
        output) every this many control steps [-]; 0 logs none.
    arm_every: log the 3D arm pose every this many control steps [-] (>= 1).
    """

    enabled: bool = True
    horizon_every: int = 50
    arm_every: int = 10

    def __post_init__(self):
        if self.horizon_every < 0:
            raise ConfigError(f"record.horizon_every = {self.horizon_every}; expected >= 0")
        if self.arm_every < 1:
            raise ConfigError(f"record.arm_every = {self.arm_every}; expected >= 1")


@dataclass(frozen=True)
class StudyConfig:
    """A whole study, fully resolved. The keys of its ``[study]`` table:

    robot: the URDF of the arm, relative to the study file, or
        ``example-robot-data:<dir>/urdf/<file>.urdf`` (required).
    sidecar: the actuation sidecar, relative to the study file [default: the URDF's name
        with .toml].
    name: the run's name; the run directory is runs/<name> [default: the study file's
        name].
    controllers: the controllers to run, by registered name.
    ts: the control period Ts [s], > 0.
    duration: the simulated time [s]; 0 means the reference's length (plan and rest).
    q0: the linearisation pose [rad] (or [m] for a prismatic joint), one value per joint
        [default: the sidecar's linearization.q0, else the springs' rest positions].
    find_equilibrium: solve the passive joints of q0 for static balance under gravity
        and the springs.
    kernels: how the closed loop runs: "python" (numpy), "numba" (compiled kernels,
        about 2.5x faster a step; needs numba) or "auto" (numba for runs of at least
        20000 RK4 substeps, when it is installed). The two agree to round-off.
    """

    robot: str
    sidecar: str | None = None
    name: str = ""
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    ts: float = 0.001
    duration: float = 0.0
    q0: tuple[float, ...] | None = None
    find_equilibrium: bool = False
    kernels: str = "auto"
    reference: dict = field(default_factory=dict)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    source: str = ""  # the study file, or "" for a bare URDF
    # The URDF and sidecar contents, when they travel with the study (a sweep ships them to
    # workers that share no file system); None reads the files named by robot and sidecar.
    robot_text: str | None = field(default=None, repr=False, compare=False)
    sidecar_text: str | None = field(default=None, repr=False, compare=False)
    # the sections owned by controllers (erd, bench2, plugins'): name -> config dataclass
    controller_sections: dict = field(default_factory=dict)

    def section(self, name: str):
        """The resolved config of a core or controller section (defaults when not given)."""
        if name in CORE_SECTIONS:
            return getattr(self, name)
        from mbctl.controllers import resolve_section

        try:
            return resolve_section(name, self.controller_sections, "")
        except MbctlError:
            raise ConfigError(f"no section [{name}]; sections are {', '.join(sorted(all_sections()))}") from None

    def __getattr__(self, name: str):  # config.bench2, config.erd: controller sections
        if name.startswith("_") or name == "controller_sections":
            raise AttributeError(name)
        from mbctl.controllers import controller_sections

        if name in controller_sections():
            return self.section(name)
        raise AttributeError(f"StudyConfig has no attribute {name!r}")

    def to_dict(self) -> dict:
        d = {
            "study": {
                "robot": self.robot,
                "name": self.name,
                "controllers": list(self.controllers),
                "ts": self.ts,
                "duration": self.duration,
            },
            "reference": resolved_reference(self.reference),
        }
        if self.sidecar:
            d["study"]["sidecar"] = self.sidecar
        if self.q0 is not None:
            d["study"]["q0"] = list(self.q0)
        if self.find_equilibrium:
            d["study"]["find_equilibrium"] = True
        if self.kernels != "auto":
            d["study"]["kernels"] = self.kernels
        for key in all_sections():
            d[key] = {k: v for k, v in dataclasses.asdict(self.section(key)).items() if v is not None}
        return d


def resolved_reference(table: dict) -> dict:
    """The [reference] table with every key, defaults filled in."""
    from mbctl.trajectories import make_trajectory

    traj = make_trajectory(table)
    out = {"kind": traj.kind}
    for f in dataclasses.fields(traj):
        value = getattr(traj, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


CORE_SECTIONS = {
    "mpc": MPCConfig,
    "estimator": EstimatorConfig,
    "plant": PlantConfig,
    "sensors": SensorConfig,
    "record": RecordConfig,
}


def all_sections() -> dict:
    """Every section of a study file but [study] and [reference]: the core ones, then
    those the registered controllers own (built in and plugins), name -> dataclass."""
    from mbctl.controllers import controller_sections

    return {**CORE_SECTIONS, **controller_sections()}


# The [study] table (the sections above derive theirs from their dataclasses).
STUDY_SCHEMA = {
    "robot": schema.Str(),
    "sidecar": schema.Str(),
    "name": schema.Str(),
    "controllers": schema.StrList(),
    "ts": schema.Float(),
    "duration": schema.Float(),
    "q0": schema.NumberList(),
    "find_equilibrium": schema.Bool(),
    "kernels": schema.Str(),
}


def build_section(cls, table: dict, where: str):
    """A frozen dataclass from a TOML table: unknown keys, wrong types and non-finite
    numbers are errors (the shared schema), ranges are checked by the dataclass."""
    return schema.build(cls, table, where)


def check_run_name(name: str, what: str = "study.name") -> str:
    """A run directory's name must be a plain name: it is created under runs/."""
    if (not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name
            or len(name) > 200):
        raise ConfigError(
            f"{what} = {name!r}; expected a plain name (no '/', not '.' or '..', at most 200 "
            "characters): the run directory is runs/<name> (use --out for another place)"
        )
    from mbctl.rundir import check_name_text

    check_name_text(name, what)  # printable, one line, a file name in this locale
    return name


def load_study(path: str | Path, overrides: dict | None = None) -> StudyConfig:
    """Load a study file; ``overrides`` maps "section.key" to a value (for sweeps)."""
    path = Path(path)
    return study_from_dict(read_study_toml(path), path, overrides)


def study_for_urdf(robot: str, overrides: dict | None = None) -> StudyConfig:
    """The study `mbctl study <urdf>` runs: the one the arm's sidecar names in
    ``[defaults] study``, or else one derived from the arm (:mod:`mbctl.defaults`).
    ``overrides`` (section.key -> value) win over both."""
    from mbctl.robot import Sidecar, default_sidecar_path, resolve_urdf

    overrides = dict(overrides or {})
    spec = robot if robot.startswith("example-robot-data:") else str(Path(robot).resolve())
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
        from mbctl.robot import Robot

        Robot.load(robot, sidecar)
    from mbctl.defaults import derive_study

    raw = derive_study(spec, str(Path(sidecar).resolve()) if sidecar else None, overrides)
    raw["study"]["name"] = name
    return study_from_dict(raw, None, overrides)


def read_study_toml(path: str | Path) -> dict:
    """The raw table of a study file, with one-line errors for unreadable files."""
    return read_toml(Path(path), ConfigError, "study file")


def study_from_dict(raw: dict, path: Path | None, overrides: dict | None = None) -> StudyConfig:
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for dotted, value in (overrides or {}).items():
        section, _, key = dotted.partition(".")
        if not key:
            raise ConfigError(f"override {dotted!r}; expected section.key, e.g. mpc.Np")
        table = raw.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"override {dotted!r}: {section} is not a table in the study file")
        table[key] = value
    label = f"{path}: " if path else ""
    section_classes = all_sections()
    allowed = set(section_classes) | {"study", "reference"}
    for section in raw:
        if section not in allowed:
            raise ConfigError(
                f"{label}unknown section [{section}]; expected one of {', '.join(sorted(allowed))}"
            )
    study = raw.get("study", {})
    try:
        study = schema.check_table(study, STUDY_SCHEMA, "study.", required=("robot",),
                                   hints={"robot": "the URDF of the arm"})
    except ConfigError as exc:
        raise ConfigError(f"{label}{exc}") from None
    robot = study["robot"]
    base = path.parent if path else Path(".")
    if not robot.startswith("example-robot-data:") and not Path(robot).is_absolute():
        robot = str((base / robot).resolve())  # absolute: study.toml in a run dir re-runs anywhere
    sidecar = study.get("sidecar")
    if sidecar and not Path(sidecar).is_absolute():
        sidecar = str((base / sidecar).resolve())
    controllers = study.get("controllers", list(DEFAULT_CONTROLLERS))
    ts = study.get("ts", 0.001)
    if not ts > 0:
        raise ConfigError(f"{label}study.ts = {ts} s; expected > 0")
    duration = study.get("duration", 0.0)
    if duration < 0:
        raise ConfigError(f"{label}study.duration = {duration} s; expected >= 0")
    q0 = study.get("q0")
    if q0 is not None:
        q0 = tuple(q0)
    find_eq = study.get("find_equilibrium", False)
    from mbctl.simulate import KERNELS

    kernels = study.get("kernels", "auto")
    if kernels not in KERNELS:
        raise ConfigError(f"{label}study.kernels = {kernels!r}; expected one of {', '.join(KERNELS)}")
    reference = raw.get("reference", {})
    if not isinstance(reference, dict):
        raise ConfigError(f"{label}[reference] must be a table")
    # Validate the reference now, so a bad key fails before any simulation.
    from mbctl.trajectories import make_trajectory

    try:
        traj = make_trajectory(reference)
    except ConfigError as exc:
        raise ConfigError(f"{label}{exc}") from None
    sections = {}
    for key, cls in section_classes.items():
        try:
            sections[key] = build_section(cls, raw.get(key, {}), f"{key}.")
        except ConfigError as exc:
            raise ConfigError(f"{label}{exc}") from None
    # Only the controller sections the study sets travel with it (the others resolve to
    # their defaults on use): a sweep's tasks then name no plugin the study does not use,
    # and a worker without that plugin still runs them.
    owned = {key: sections.pop(key) for key in list(sections) if key not in CORE_SECTIONS}
    owned = {key: cfg for key, cfg in owned.items() if key in raw}
    if study.get("name"):
        name = check_run_name(study["name"], f"{label}study.name")
    else:
        name = path.stem if path else Path(robot).stem
    # Bounded work, before anything is built: the number of control and RK4 steps.
    from mbctl.limits import check_steps

    try:
        check_steps(duration or traj.duration, ts, sections["plant"].substeps,
                    len(controllers), "study.duration" if duration else "the reference's length")
    except ConfigError as exc:
        raise ConfigError(f"{label}{exc}") from None
    return StudyConfig(
        robot=robot,
        sidecar=sidecar,
        name=str(name),
        controllers=tuple(controllers),
        ts=ts,
        duration=duration,
        q0=q0,
        find_equilibrium=find_eq,
        kernels=kernels,
        reference=reference,
        source=str(path) if path else "",
        controller_sections=owned,
        **sections,
    )


# ------------------------------------------------------------------------------ running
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


def controller_side_key(config: StudyConfig) -> str:
    """What the controllers of a study are built from, as a string: every key but the
    plant's and the sensors' (except sensors.encoder_ppr, which the Kalman filter and the
    controller context see), and the robot text. Two studies with the same key have the
    same model robot, linear model, reference and controllers (see ``simulate(reuse=)``)."""
    d = config.to_dict()
    d.pop("plant", None)
    d.pop("record", None)
    d["sensors"] = {"encoder_ppr": config.sensors.encoder_ppr}
    d["study"].pop("name", None)
    return repr((d, config.robot_text, config.sidecar_text))


def prepare(config: StudyConfig, model=None):
    """Build what every controller of a study shares: robots, linear model, reference.

    model: (model_robot, lm, traj, n_steps, r) of a study with the same
    :func:`controller_side_key`, already built and checked: only the plant side is built."""
    from mbctl.linear import linearize
    from mbctl.robot import Robot
    from mbctl.trajectories import make_trajectory

    texts = {"urdf_text": config.robot_text, "sidecar_text": config.sidecar_text}
    # the simulated arm, with the plant.* mismatch (the model side may be reused)
    plant_robot = Robot.load(
        config.robot,
        config.sidecar,
        **texts,
        payload_delta=config.plant.payload_delta,
        payload_scale=config.plant.payload_scale,
        stiffness_scale=config.plant.stiffness_scale,
    )
    if model is not None:
        model_robot, lm, traj, n_steps, r = model
        q_init = plant_robot.pose_for_output(r[0], lm.q0)
        return model_robot, plant_robot, lm, traj, n_steps, r, q_init
    model_robot = Robot.load(config.robot, config.sidecar, **texts)
    label = f"{config.source}: " if config.source else ""
    sizes = {"Q": model_robot.n_out, "S": model_robot.n_out, "R": model_robot.n_in,
             "u_max": model_robot.n_in, "u_min": model_robot.n_in}
    for key, size in sizes.items():
        value = getattr(config.mpc, key)
        count = np.atleast_1d(value).size if value is not None else 1
        if count not in (1, size):
            raise ConfigError(
                f"{label}mpc.{key} has {count} values; {Path(config.robot).name} has {size} "
                f"{'outputs' if key in ('Q', 'S') else 'inputs'}: give 1 or {size}"
            )
    try:
        lm = linearize(model_robot, config.q0, config.ts, find_equilibrium=config.find_equilibrium)
    except MbctlError as exc:
        if config.q0 is not None and "not an equilibrium" in str(exc):
            raise ConfigError(f"{label}study.q0: {exc}") from None
        raise
    traj = make_trajectory(config.reference)
    if traj.n_out != model_robot.n_out:
        if traj.n_out == 1:
            raise ConfigError(
                f"the reference has 1 output but {Path(config.robot).name} has "
                f"{model_robot.n_out} ({', '.join(model_robot.output_labels)}); give one "
                "value per output in [reference]"
            )
        raise ConfigError(
            f"the reference has {traj.n_out} outputs; {Path(config.robot).name} has {model_robot.n_out}"
        )
    duration = config.duration or traj.duration
    n_steps = int(round(duration / config.ts))
    if n_steps < 2:
        raise ConfigError(f"study.duration = {duration} s is shorter than two periods of {config.ts} s")
    r = traj.sample(np.arange(n_steps) * config.ts)[0]
    q_init = plant_robot.pose_for_output(r[0], lm.q0)
    return model_robot, plant_robot, lm, traj, n_steps, r, q_init


def controller_context(config: StudyConfig, prepared):
    """The :class:`ControllerContext` of a prepared study (see ``prepare``)."""
    from mbctl.controllers import ControllerContext

    _model_robot, _plant_robot, lm, traj, n_steps, _r, _q_init = prepared
    return ControllerContext(
        lm=lm, trajectory=traj, n_steps=n_steps, mpc=config.mpc, estimator=config.estimator,
        encoder_resolution=config.sensors.resolution, sections=dict(config.controller_sections),
    )


def preflight(config: StudyConfig, controllers: list[str], prepared, built: dict | None = None,
              hint: bool = False):
    """The closed-loop analysis of the study's first linear MPC controller (std, erd and
    preview share their poles), or None when no controller of the study is one.

    built: name -> controller built from ``prepared``; a controller the analysis builds is
    added to it, so the run that follows uses that object rather than building it again.
    hint: search a concrete (Np, R) for an unstable loop (for a person; sweeps skip it)."""
    from mbctl.analysis import analyze_study
    from mbctl.errors import MbctlError

    for name in controllers:
        try:
            ctrl = None
            if built is not None:
                from mbctl.controllers import make_controller

                ctrl = built.get(name) or built.setdefault(
                    name, make_controller(name, controller_context(config, prepared)))
            return analyze_study(config, name, prepared, hint=hint, ctrl=ctrl)
        except MbctlError:
            continue
    return None


def check_controllers(config: StudyConfig, controllers: list[str] | None) -> list[str]:
    from mbctl.controllers import entries, unknown_controller

    controllers = list(controllers or config.controllers)
    registered = entries()
    for name in controllers:
        if name not in registered:
            raise ConfigError(unknown_controller(name))
    for name in controllers:  # each controller's own check of the study, before any runs
        if registered[name].check is not None:
            registered[name].check(config)
    return controllers


def check_work(config: StudyConfig, controllers, robot, n_steps: int, horizon_every: int = 0) -> None:
    """Refuse up front a study whose dense matrices or time series would not fit in memory
    (see :mod:`mbctl.limits`)."""
    label = f"{config.source}: " if config.source else ""
    try:
        limits.check_memory(
            controllers, n=robot.n, n_in=robot.n_in, n_out=robot.n_out, Np=config.mpc.Np,
            Nc=config.mpc.Nc, n_steps=n_steps, band=config.bench2, horizon_every=horizon_every,
        )
    except ConfigError as exc:
        raise ConfigError(f"{label}{exc}") from None


def simulate(config: StudyConfig, controllers: list[str] | None = None, *, horizon_every: int = 0,
             echo=None, on_result=None, on_prepared=None, on_analysis=None, reuse: dict | None = None):
    """Run every controller of a study on the same plant and sensors, in memory.

    Returns (results, plant_robot): name -> RunResult. ``on_result(name, res, plant_robot)``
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
    from mbctl.controllers import ControllerFailed, make_controller
    from mbctl.simulate import run_closed_loop

    from mbctl.plant import auto_substeps

    controllers = check_controllers(config, controllers)
    entry = None
    if reuse is not None:
        key = controller_side_key(config)
        entry = reuse.get(key)
    prepared = prepare(config, entry["model"] if entry is not None else None)
    model_robot, plant_robot, lm, traj, n_steps, r, q_init = prepared
    if reuse is not None and entry is None:
        entry = reuse[key] = {"model": (model_robot, lm, traj, n_steps, r), "ctrls": {}, "ctx": None}
    check_work(config, controllers, model_robot, n_steps, horizon_every)
    # the plant's substeps are a property of the arm: resolved once, not per controller
    plant_config = config.plant
    if not plant_config.substeps:
        substeps = auto_substeps(plant_robot, config.ts)
        limits.check_substeps(substeps, config.ts, n_steps, len(controllers))
        plant_config = dataclasses.replace(plant_config, substeps=substeps)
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
                more = ["`mbctl analyze` on this study suggests a concrete --set"] \
                    if not analysis.stable or analysis.marginal else []
                hint = "; ".join(analysis.hints + more)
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
        try:
            if ctrl is None:
                ctrl = make_controller(name, ctx)
                if entry is not None:
                    built[name] = ctrl
            res = run_closed_loop(
                ctrl, plant_robot, r, config.ts, n_steps, q_init, plant_config, config.sensors,
                progress=progress, horizon_every=horizon_every, kernels=config.kernels,
            )
        except ControllerFailed as exc:  # a plugin that broke its contract: its own outcome
            from mbctl.simulate import failed_run

            res = failed_run(name, str(exc), plant_robot, r, config.ts)
        if echo is not None:
            echo.done(name)
        res.metrics["wall_s"] = time.perf_counter() - t0
        results[name] = res
        if on_result is not None:
            on_result(name, res, plant_robot)
    return results, plant_robot


def default_out_dir(config: StudyConfig) -> Path:
    """runs/<study name>, under the current directory."""
    return Path("runs") / check_run_name(config.name)


def _write_failure(exc: Exception, where: Path) -> str:
    """Why a write failed, in a few words (a full disk is named even when the writer only
    says that its thread stopped)."""
    import shutil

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
    from mbctl.rundir import RunDirectory, RunDirectoryError

    controllers = check_controllers(config, controllers)
    for name in controllers:  # each names files in the run directory
        check_run_name(name, "controller name")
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

    def summary_of(metrics: dict, n_steps: int) -> dict:
        return {
            "study": config.name,
            "source": config.source,
            "robot": config.robot,
            "n_steps": n_steps,
            "ts": config.ts,
            "controllers": metrics,
            "analysis": analysis[0].to_dict() if analysis and analysis[0] is not None else None,
        }

    def write(name, res, plant_robot):
        _write(rundir.staging / f"{name}.npz", lambda p: save_npz(res, p))
        if record:
            from mbctl.recording import write_recording

            _write(rundir.staging / f"{name}.rrd", lambda p: write_recording(res, p, config, plant_robot))
            recordings[name] = out_dir / f"{name}.rrd"
        # what an interrupt or a kill keeps (mbctl.rundir): the controllers finished so far
        finished[name] = res.metrics
        partial = {**summary_of(dict(finished), res.t.size), "complete": False,
                   "unfinished": [c for c in controllers if c not in finished]}
        if len(finished) == 1:
            _write(rundir.staging / "study.toml", lambda p: p.write_text(to_toml(config.to_dict())))
        _write(rundir.staging / "summary.json", lambda p: p.write_text(json.dumps(partial, indent=2)))

    with rundir:
        try:
            results, _ = simulate(
                config, controllers, horizon_every=config.record.horizon_every if record else 0,
                echo=echo, on_result=write, on_prepared=rundir.open, on_analysis=analysis.append,
            )
        except KeyboardInterrupt:
            from mbctl.rundir import interrupted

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
