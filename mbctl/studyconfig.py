"""A study file, read and checked: :class:`StudyConfig` and its sections (see
:mod:`mbctl.study` for the sections and their keys).

Study files are TOML (``studies/*.toml``). Every key has a default equal to the paper's
value; an unknown key is an error that names it.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

from mbctl import schema
from mbctl._util import read_toml
from mbctl.controllers import controller_sections, resolve_section
from mbctl.costs import cost_sections
from mbctl.errors import ConfigError, MbctlError
from mbctl.estimators import EstimatorConfig
from mbctl.limits import check_steps
from mbctl.mpc import MPCConfig
from mbctl.plant import PlantConfig, SensorConfig
from mbctl.rundir import check_name_text
from mbctl.trajectories import make_trajectory

KERNELS = ("auto", "python", "numba")  # study.kernels (see mbctl.simulate.resolve_kernels)


DEFAULT_CONTROLLERS = ("std", "erd")


@dataclass(frozen=True)
@schema.bounded("record", horizon_every=schema.at_least(0), arm_every=schema.at_least(1))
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
    # The derived design's verdict (mbctl.defaults.Design) of a bare URDF, else None: run_study
    # refuses a derived design that meets no rule set (mbctl.defaults.refusal).
    design: object = field(default=None, repr=False, compare=False)
    # the sections owned by controllers (erd, bench2, plugins'): name -> config dataclass
    controller_sections: dict = field(default_factory=dict)

    def section(self, name: str):
        """The resolved config of a core or controller section (defaults when not given)."""
        if name in CORE_SECTIONS:
            return getattr(self, name)
        try:
            return resolve_section(name, self.controller_sections, "")
        except MbctlError:
            raise ConfigError(f"no section [{name}]; sections are {', '.join(sorted(all_sections()))}") from None

    def __getattr__(self, name: str):  # config.bench2, config.erd: controller sections
        if name.startswith("_") or name == "controller_sections":
            raise AttributeError(name)
        if name in plugin_sections():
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
    those the registered controllers and cost terms own (built in and plugins), name -> dataclass."""
    return {**CORE_SECTIONS, **plugin_sections()}


def plugin_sections() -> dict:
    """The sections that registered controllers and plugin cost terms own."""
    return {**controller_sections(), **cost_sections()}


# The [study] table (the sections above derive theirs from their dataclasses).
STUDY_SCHEMA = {
    "robot": schema.Str(),
    "sidecar": schema.Str(),
    "name": schema.Str(),
    "controllers": schema.StrList(),
    "ts": schema.limited(schema.Float(), schema.above(0.0, unit="s")),
    "duration": schema.limited(schema.Float(), schema.at_least(0.0, unit="s")),
    "q0": schema.NumberList(),
    "find_equilibrium": schema.Bool(),
    "kernels": schema.limited(schema.Str(), KERNELS),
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
    check_name_text(name, what)  # printable, one line
    return name


def load_study(path: str | Path, overrides: dict | None = None) -> StudyConfig:
    """Load a study file; ``overrides`` maps "section.key" to a value (for sweeps)."""
    path = Path(path)
    return study_from_dict(read_study_toml(path), path, overrides)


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
        # absolute: study.toml in a run dir re-runs anywhere (links kept: see study_for_urdf)
        robot = os.path.abspath(base / robot)
    sidecar = study.get("sidecar")
    if sidecar and not Path(sidecar).is_absolute():
        sidecar = str((base / sidecar).resolve())
    controllers = study.get("controllers", list(DEFAULT_CONTROLLERS))
    ts = study.get("ts", 0.001)
    duration = study.get("duration", 0.0)
    q0 = study.get("q0")
    if q0 is not None:
        q0 = tuple(q0)
    find_eq = study.get("find_equilibrium", False)
    kernels = study.get("kernels", "auto")
    reference = raw.get("reference", {})
    if not isinstance(reference, dict):
        raise ConfigError(f"{label}[reference] must be a table")
    # Validate the reference now, so a bad key fails before any simulation.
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
