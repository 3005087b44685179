"""Stage 9: a study is a robot, a reference, controllers, a plant and sensors.

Study files are TOML (``studies/*.toml``). Every key has a default equal to the paper's
value; an unknown key is an error that names it. Sections:

    [study]      robot (required in a file), sidecar, name, controllers, ts [s],
                 duration [s] (0: the reference's length), q0 [rad] (linearisation point)
    [reference]  kind = "quintic" | "pick_place" | "sine", and that kind's keys
    [mpc]        Np, Nc, Q, R, S, u_max, u_min, fast_path, eps_abs, max_iter, output
    [erd]        ns, window_start, rcond
    [mpc]        (also) warm_start
    [bench2]     band, first_step, last_step, stride, reference, slack, penalty, slack_weight,
                 warm_start
    [estimator]  kind = "differentiator" | "kalman", accel_noise, angle_noise
    [plant]      substeps, actuator_tau, payload_delta, payload_scale, stiffness_scale
    [sensors]    encoder_ppr, angle_noise, speed_filter_hz, speed_filter_order, seed
    [record]     enabled, horizon_every, arm_every
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl._util import atomic_write, is_number_list, read_toml
from mbctl.errors import ConfigError, MbctlError
from mbctl.estimators import EstimatorConfig
from mbctl.mpc import BandConfig, MPCConfig
from mbctl.plant import PlantConfig, SensorConfig
from mbctl.references import ErdConfig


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
    """A whole study, fully resolved."""

    robot: str
    sidecar: str | None = None
    name: str = ""
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    ts: float = 0.001
    duration: float = 0.0
    q0: tuple[float, ...] | None = None
    reference: dict = field(default_factory=dict)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    erd: ErdConfig = field(default_factory=ErdConfig)
    bench2: BandConfig = field(default_factory=BandConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    source: str = ""  # the study file, or "" for a bare URDF
    # The URDF and sidecar contents, when they travel with the study (a sweep ships them to
    # workers that share no file system); None reads the files named by robot and sidecar.
    robot_text: str | None = field(default=None, repr=False, compare=False)
    sidecar_text: str | None = field(default=None, repr=False, compare=False)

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
        for key in ("mpc", "erd", "bench2", "estimator", "plant", "sensors", "record"):
            d[key] = {k: v for k, v in dataclasses.asdict(getattr(self, key)).items() if v is not None}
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


SECTIONS = {
    "mpc": MPCConfig,
    "erd": ErdConfig,
    "bench2": BandConfig,
    "estimator": EstimatorConfig,
    "plant": PlantConfig,
    "sensors": SensorConfig,
    "record": RecordConfig,
}
_STUDY_KEYS = {"robot", "sidecar", "name", "controllers", "ts", "duration", "q0"}


def _check_type(where: str, key: str, value, default):
    """Values must have the type of their default (an int is accepted for a float)."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
        expected = "true or false"
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        expected = "an integer"
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        expected = "a number"
    elif isinstance(default, str):
        ok = isinstance(value, str)
        expected = "a string"
    else:  # None or list defaults: a number or a list of numbers
        ok = (isinstance(value, (int, float)) and not isinstance(value, bool)) or (
            isinstance(value, list) and all(isinstance(v, (int, float)) for v in value)
        )
        expected = "a number or a list of numbers"
    if not ok:
        raise ConfigError(f"{where}{key} = {value!r}; expected {expected}")
    return float(value) if isinstance(default, float) else value


def build_section(cls, table: dict, where: str):
    """A frozen dataclass from a TOML table; unknown keys and wrong types are errors."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where.rstrip('.')} must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(
                f"unknown key {where}{key}; expected one of {', '.join(sorted(fields))}"
            )
        default = fields[key].default
        if "list" in str(fields[key].type):  # "float | list": a number or one per channel
            default = None
        values[key] = _check_type(where, key, value, default)
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where.split(':')[0]}: {exc}" if ":" in where else str(exc)) from None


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
        raw.setdefault(section, {})[key] = value
    label = f"{path}: " if path else ""
    allowed = set(SECTIONS) | {"study", "reference"}
    for section in raw:
        if section not in allowed:
            raise ConfigError(
                f"{label}unknown section [{section}]; expected one of {', '.join(sorted(allowed))}"
            )
    study = raw.get("study", {})
    for key in study:
        if key not in _STUDY_KEYS:
            raise ConfigError(
                f"{label}unknown key study.{key}; expected one of {', '.join(sorted(_STUDY_KEYS))}"
            )
    if "robot" not in study:
        raise ConfigError(f"{label}missing key study.robot (the URDF of the arm)")
    robot = str(study["robot"])
    base = path.parent if path else Path(".")
    if not robot.startswith("example-robot-data:") and not Path(robot).is_absolute():
        robot = str((base / robot).resolve())  # absolute: study.toml in a run dir re-runs anywhere
    sidecar = study.get("sidecar")
    if sidecar and not Path(sidecar).is_absolute():
        sidecar = str((base / sidecar).resolve())
    controllers = study.get("controllers", list(DEFAULT_CONTROLLERS))
    if not isinstance(controllers, list) or not controllers or not all(isinstance(c, str) for c in controllers):
        raise ConfigError(f"{label}study.controllers = {controllers!r}; expected a non-empty list of names")
    ts = _check_type(f"{label}study.", "ts", study.get("ts", 0.001), 0.001)
    if not ts > 0:
        raise ConfigError(f"{label}study.ts = {ts} s; expected > 0")
    duration = _check_type(f"{label}study.", "duration", study.get("duration", 0.0), 0.0)
    if duration < 0:
        raise ConfigError(f"{label}study.duration = {duration} s; expected >= 0")
    q0 = study.get("q0")
    if q0 is not None:
        if not is_number_list(q0):
            raise ConfigError(f"{label}study.q0 = {q0!r}; expected a list of joint angles [rad]")
        q0 = tuple(float(v) for v in q0)
    reference = raw.get("reference", {})
    if not isinstance(reference, dict):
        raise ConfigError(f"{label}[reference] must be a table")
    # Validate the reference now, so a bad key fails before any simulation.
    from mbctl.trajectories import make_trajectory

    try:
        make_trajectory(reference)
    except ConfigError as exc:
        raise ConfigError(f"{label}{exc}") from None
    sections = {}
    for key, cls in SECTIONS.items():
        try:
            sections[key] = build_section(cls, raw.get(key, {}), f"{key}.")
        except ConfigError as exc:
            raise ConfigError(f"{label}{exc}") from None
    name = study.get("name") or (path.stem if path else Path(robot).stem)
    return StudyConfig(
        robot=robot,
        sidecar=sidecar,
        name=str(name),
        controllers=tuple(controllers),
        ts=ts,
        duration=duration,
        q0=q0,
        reference=reference,
        source=str(path) if path else "",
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

    def summary(self) -> dict:
        return {name: res.metrics for name, res in self.results.items()}


def prepare(config: StudyConfig):
    """Build what every controller of a study shares: robots, linear model, reference."""
    from mbctl.linear import linearize
    from mbctl.robot import Robot
    from mbctl.trajectories import make_trajectory

    texts = {"urdf_text": config.robot_text, "sidecar_text": config.sidecar_text}
    model_robot = Robot.load(config.robot, config.sidecar, **texts)
    plant_robot = Robot.load(
        config.robot,
        config.sidecar,
        **texts,
        payload_delta=config.plant.payload_delta,
        payload_scale=config.plant.payload_scale,
        stiffness_scale=config.plant.stiffness_scale,
    )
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
    lm = linearize(model_robot, config.q0, config.ts)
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


def check_controllers(config: StudyConfig, controllers: list[str] | None) -> list[str]:
    from mbctl.controllers import names

    controllers = list(controllers or config.controllers)
    valid = names()
    for name in controllers:
        if name not in valid:
            raise ConfigError(f"unknown controller {name!r}; valid controllers are {', '.join(valid)}")
    if "bench2" in controllers:  # checked before any controller runs
        band, Np = config.bench2, config.mpc.Np
        last = band.last_step or Np
        if not band.first_step <= last <= Np:
            label = f"{config.source}: " if config.source else ""
            raise ConfigError(
                f"{label}bench2 band steps {band.first_step}..{last} lie outside the horizon "
                f"1..{Np} (mpc.Np); set bench2.first_step and bench2.last_step within it"
            )
    return controllers


def simulate(config: StudyConfig, controllers: list[str] | None = None, *, horizon_every: int = 0,
             echo=None, on_result=None):
    """Run every controller of a study on the same plant and sensors, in memory.

    Returns (results, plant_robot): name -> RunResult. ``on_result(name, res, plant_robot)``
    is called as each controller finishes (the run directory writer uses it).
    """
    from mbctl.controllers import ControllerContext, make_controller
    from mbctl.simulate import run_closed_loop

    from mbctl.plant import auto_substeps

    controllers = check_controllers(config, controllers)
    model_robot, plant_robot, lm, traj, n_steps, r, q_init = prepare(config)
    # the plant's substeps are a property of the arm: resolved once, not per controller
    plant_config = config.plant
    if not plant_config.substeps:
        plant_config = dataclasses.replace(plant_config, substeps=auto_substeps(plant_robot, config.ts))
    ctx = ControllerContext(
        lm=lm, trajectory=traj, n_steps=n_steps, mpc=config.mpc, erd=config.erd, bench2=config.bench2,
        estimator=config.estimator, encoder_resolution=config.sensors.resolution,
    )
    results = {}
    for name in controllers:
        t0 = time.perf_counter()
        ctrl = make_controller(name, ctx)
        progress = echo.progress(name, n_steps) if echo is not None else None
        res = run_closed_loop(
            ctrl, plant_robot, r, config.ts, n_steps, q_init, plant_config, config.sensors,
            progress=progress, horizon_every=horizon_every,
        )
        if echo is not None:
            echo.done(name)
        res.metrics["wall_s"] = time.perf_counter() - t0
        results[name] = res
        if on_result is not None:
            on_result(name, res, plant_robot)
    return results, plant_robot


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
    ``<ctrl>.npz`` (time series) and ``<ctrl>.rrd`` (Rerun). Files are written under a
    temporary name and renamed, so nothing half-written looks complete; summary.json is
    written last, only when every controller has finished.
    """
    controllers = check_controllers(config, controllers)
    record = config.record.enabled if record is None else record
    out_dir = Path(out_dir) if out_dir is not None else Path("runs") / config.name
    out_dir.mkdir(parents=True, exist_ok=True)
    # A summary from an earlier run must not vouch for the files this run rewrites.
    (out_dir / "summary.json").unlink(missing_ok=True)
    config = dataclasses.replace(config, controllers=tuple(controllers))
    recordings = {}

    def write(name, res, plant_robot):
        atomic_write(out_dir / f"{name}.npz", lambda p: save_npz(res, p))
        if record:
            from mbctl.recording import write_recording

            path = out_dir / f"{name}.rrd"
            atomic_write(path, lambda p: write_recording(res, p, config, plant_robot))
            recordings[name] = path

    results, _ = simulate(
        config, controllers, horizon_every=config.record.horizon_every if record else 0,
        echo=echo, on_result=write,
    )
    n_steps = next(iter(results.values())).t.size
    summary = {
        "study": config.name,
        "source": config.source,
        "robot": config.robot,
        "n_steps": n_steps,
        "ts": config.ts,
        "controllers": {name: res.metrics for name, res in results.items()},
    }
    atomic_write(out_dir / "study.toml", lambda p: p.write_text(to_toml(config.to_dict())))
    atomic_write(out_dir / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
    wall = {name: res.metrics["wall_s"] for name, res in results.items()}
    return StudyResult(config, out_dir, results, recordings, wall)


def save_npz(res, path: Path) -> None:
    with open(path, "wb") as fh:
        np.savez(
            fh,
            t=res.t, q=res.q, v=res.v, q_meas=res.q_meas, v_est=res.v_est, r=res.r, y=res.y,
            y_meas=res.y_meas, u_cmd=res.u_cmd, tau=res.tau, solve_us=res.log.solve_us,
            iterations=res.log.iterations, status=res.log.status, slack=res.log.slack,
            band=np.array(np.nan if res.band is None else res.band),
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
