"""Figures and a Markdown summary of a finished run directory.

``write_report(run_dir)`` reads what :func:`mbctl.study.run_study` wrote (``summary.json``,
``study.toml`` and one ``<ctrl>.npz`` per controller) and writes into the same directory:

    tracking.png  the paper's Figure 2: tip output(s) vs reference, and the tracking error
    torque.png    the paper's Figure 3: applied motor torque tau of each controller
    band.png      the paper's Figure 4, only when a controller ran with an error band
                  (bench2): its tracking, its error with the +-band lines, and its torque
    report.md     the metrics table, the improvement over ``std``, the figures, and the
                  command that reproduces the run

Figures are drawn with matplotlib's Agg canvas on ``matplotlib.figure.Figure`` objects (no
pyplot, no global state, no display needed). matplotlib is imported only when a report is
written, so ``import mbctl`` stays light. Units: time s, outputs and errors mm, torque N m
(a prismatic joint's force N, from summary.json's ``effort_units``).
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl._util import atomic_write
from mbctl.controllers import baseline
from mbctl.errors import ConfigError, MbctlError
from mbctl.rundir import RunDirectory, is_inside

FIGSIZE = (10.0, 7.0)  # inches
DPI = 120  # -> 1200 x 840 pixels

# Arrays every <ctrl>.npz of a finished run holds (see mbctl.study.save_npz).
NPZ_KEYS = (
    "t", "q", "v", "q_meas", "v_est", "r", "y", "y_meas", "u_cmd", "tau",
    "solve_us", "iterations", "status", "slack", "band",
)

# (summary.json key, column header, format) of the metrics table in report.md
TABLE_COLUMNS = (
    ("e_max_mm", "max abs e [mm]", "{:.2f}"),
    ("e_rms_mm", "RMS e [mm]", "{:.2f}"),
    ("tau_max_nm", "max abs tau [N m]", "{:.3f}"),
    ("tau_rms_nm", "RMS tau [N m]", "{:.4f}"),
    ("solve_us_median", "solve median [us]", "{:.1f}"),
    ("solve_us_p99", "solve p99 [us]", "{:.1f}"),
    ("fallbacks", "fallbacks", "{:d}"),
    ("band_violations", "band violations", "{:d}"),
    ("passive_swing_rad", "passive swing at rest [rad]", "{:.3f}"),
    ("tip_vibration_mm", "tip vibration at rest [mm]", "{:.2f}"),
)

FIGURE_CAPTIONS = {
    "tracking.png": "tip output vs reference, and the tracking error (paper Figure 2)",
    "torque.png": "applied motor torque of each controller (paper Figure 3)",
    "passive.png": "the passive joints' angles, which the tip hardly shows, with the final rest shaded",
    "band.png": "the band-constrained controller: tracking, error with the ±band lines, "
    "and torque (paper Figure 4)",
}


@dataclass
class ControllerRun:
    """The time series of one controller, as read back from ``<name>.npz``."""

    name: str
    t: np.ndarray  # [s], (N,)
    r: np.ndarray  # reference [m], (N, n_out)
    y: np.ndarray  # true outputs [m], (N, n_out)
    tau: np.ndarray  # applied torque [N m], (N, n_in)
    band: float | None  # half-width of the error band [m], None when the controller has none
    metrics: dict = field(default_factory=dict)
    q: np.ndarray | None = None  # true joint angles [rad], (N, n)
    joint_names: tuple = ()
    passive: tuple = ()  # indices of the passive joints in q

    @property
    def e(self) -> np.ndarray:
        """Tracking error r - y [m], (N, n_out)."""
        return self.r - self.y


@dataclass
class Run:
    """A finished run directory: its summary, resolved study and controllers' series."""

    run_dir: Path
    summary: dict
    study: dict | None  # the parsed study.toml, None when it is missing or unreadable
    controllers: dict  # name -> ControllerRun, in the run's order
    output_labels: tuple[str, ...]

    @property
    def n_out(self) -> int:
        return len(self.output_labels)

    def effort_unit(self, i: int) -> str:
        """The unit of input ``i``: "N m" (a revolute joint's motor) or "N" (a prismatic
        one's), from summary.json (older runs: the analysis' record, else "N m")."""
        units = self.summary.get("effort_units") or (self.summary.get("analysis") or {}).get("effort_units") or []
        return units[i] if i < len(units) else "N m"

    def effort_label(self) -> str:
        """The unit of the torque metrics (the largest over every input): "N m", "N", or
        "N m or N" for an arm with both kinds of inputs."""
        n_in = next(iter(self.controllers.values())).tau.shape[1]
        units = {self.effort_unit(i) for i in range(n_in)} or {"N m"}
        return units.pop() if len(units) == 1 else "N m or N"

    def joint_unit(self, i: int) -> str:
        """The unit of coordinate ``i``: "rad", or "m" on a prismatic joint."""
        units = self.summary.get("joint_units") or []
        return units[i] if i < len(units) else "rad"


# ------------------------------------------------------------------------------ reading
def _not_a_run(run_dir: Path, why: str) -> ConfigError:
    return ConfigError(f"{run_dir}: not a finished run directory ({why}); run `mbctl study` first")


def _as_2d(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    return a.reshape(-1, 1) if a.ndim == 1 else a


def _output_labels(metrics: dict, n_out: int) -> tuple[str, ...]:
    """Output names from the per-output metric keys ``e_max_mm[<label>]``, else y1, y2..."""
    labels = [k[len("e_max_mm["):-1] for k in metrics if k.startswith("e_max_mm[") and k.endswith("]")]
    if len(labels) == n_out:
        return tuple(labels)
    return ("y",) if n_out == 1 else tuple(f"y{j + 1}" for j in range(n_out))


EFFORT_UNITS = ("N m", "N")  # a revolute joint's motor torque, a prismatic joint's force


MAX_NAME_BYTES = 200  # a controller's name names its files: <name>.npz, <name>.rrd


def check_file_name(name, what: str) -> str | None:
    """Why ``name`` cannot name a file of a run directory (None: it can): a plain,
    printable, one-line name of at most MAX_NAME_BYTES bytes."""
    if not isinstance(name, str) or not name:
        return f"{what} {name!r} is not a name"
    if name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        return f"{what} {name!r}, not a plain name"
    if not name.isprintable():
        return f"{what} {name!r} has a control character (a newline, an escape); expected a printable name"
    if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        return f"{what} of {len(name)} characters; expected at most {MAX_NAME_BYTES} bytes (it names a file)"
    return None


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# summary.json: key -> (what it must be, a check); a missing key is allowed (older runs)
_SUMMARY_FIELDS = {
    "study": ("a printable one-line name", lambda v: isinstance(v, str) and v.isprintable()),
    "source": ("a string or null", lambda v: v is None or isinstance(v, str)),
    "robot": ("a string or null", lambda v: v is None or isinstance(v, str)),
    "n_steps": ("an integer >= 0", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0),
    "ts": ("a finite number > 0", lambda v: _is_number(v) and np.isfinite(v) and v > 0),
    "complete": ("true or false", lambda v: isinstance(v, bool)),
    "unfinished": ("a list of names", lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v)),
    "analysis": ("an object or null", lambda v: v is None or isinstance(v, dict)),
    "effort_units": ('a list of "N m" or "N"', lambda v: isinstance(v, list) and all(x in EFFORT_UNITS for x in v)),
    "joint_units": ('a list of "rad" or "m"', lambda v: isinstance(v, list) and all(x in ("rad", "m") for x in v)),
}
_ANALYSIS_FIELDS = {
    "controller": ("a string", lambda v: isinstance(v, str)),
    "status": ('"stable", "marginal" or "unstable"', lambda v: v in ("stable", "marginal", "unstable")),
    "stable": ("true or false", lambda v: isinstance(v, bool)),
    "marginal": ("true or false", lambda v: isinstance(v, bool)),
    "hints": ("a list of strings", lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v)),
    "spectral_radius": ("a number or null", lambda v: v is None or _is_number(v)),
    "dominant_hz": ("a number or null", lambda v: v is None or _is_number(v)),
    "growth_rate_per_s": ("a number or null", lambda v: v is None or _is_number(v)),
    "effort_units": ('a list of "N m" or "N"', lambda v: isinstance(v, list) and all(x in EFFORT_UNITS for x in v)),
}


# the metrics the report reads (its table, the rest window): numbers or null, nothing else
_READ_METRICS = {key for key, _, _ in TABLE_COLUMNS} | {"rest_s"}


def check_summary(summary, run_dir: Path) -> None:
    """Every field of summary.json that the report reads has the right type; the error
    names the field."""
    if not isinstance(summary, dict):
        raise _not_a_run(run_dir, "summary.json is not a JSON object")
    for table, fields, where in ((summary, _SUMMARY_FIELDS, ""),
                                 (summary.get("analysis") or {}, _ANALYSIS_FIELDS, "analysis.")):
        for key, (what, ok) in fields.items():
            if key in table and not ok(table[key]):
                raise _not_a_run(run_dir, f"summary.json {where}{key} = {_short(table[key])}; expected {what}")
    controllers = summary.get("controllers")
    if controllers is not None and not isinstance(controllers, dict):
        raise _not_a_run(run_dir, f"summary.json controllers = {_short(controllers)}; expected an object of "
                         "controller name -> metrics")
    if not controllers:
        raise _not_a_run(run_dir, "summary.json lists no controllers")
    for name, metrics in controllers.items():
        why = check_file_name(name, "summary.json names a controller")
        if why:
            raise _not_a_run(run_dir, why)
        if not isinstance(metrics, dict):
            raise _not_a_run(run_dir, f"summary.json controllers.{name} is not an object of metrics")
        for key, value in metrics.items():
            if key in ("status", "message", "diverged_joint"):
                if value is not None and not isinstance(value, str):
                    raise _not_a_run(run_dir, f"summary.json controllers.{name}.{key} = {_short(value)}; "
                                     "expected a string")
            elif value is not None and not _is_number(value) and (
                    key in _READ_METRICS or key.startswith(("e_max_mm[", "e_rms_mm[")) or not isinstance(value, (bool, str))):
                raise _not_a_run(run_dir, f"summary.json controllers.{name}.{key} = {_short(value)}; "
                                 "expected a number or null")


def _short(value) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _array(z, key: str, name: str, run_dir: Path, ndims=(1, 2), kinds="fiu") -> np.ndarray:
    a = z[key]
    if a.dtype.kind not in kinds or a.ndim not in ndims:
        raise _not_a_run(run_dir, f"{name}.npz {key} has shape {a.shape} and dtype {a.dtype}; expected "
                         f"{' or '.join(f'{d}-D' for d in ndims)} numbers")
    return a


def _read_npz(path: Path, name: str, run_dir: Path) -> dict:
    """The arrays of one controller, every shape checked against ``t``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in NPZ_KEYS if k not in z.files]
            if missing:
                raise _not_a_run(run_dir, f"{name}.npz has no {', '.join(missing)}")
            t = _array(z, "t", name, run_dir, ndims=(1,))
            data = {"t": t}
            for key in ("r", "y", "tau"):
                data[key] = _array(z, key, name, run_dir)
            data["band"] = _array(z, "band", name, run_dir, ndims=(0, 1))
            if "q" in z.files:
                data["q"] = _array(z, "q", name, run_dir)
            if "passive" in z.files:
                data["passive"] = _array(z, "passive", name, run_dir, ndims=(1,), kinds="iu")
            if "joint_names" in z.files:
                data["joint_names"] = _array(z, "joint_names", name, run_dir, ndims=(1,), kinds="U")
    except MbctlError:
        raise
    except Exception as exc:  # a truncated or foreign file: zipfile, OSError, ValueError...
        raise _not_a_run(run_dir, f"{name}.npz is not readable: {exc}") from None
    n = t.shape[0]
    if not np.isfinite(t).all() or (n > 1 and not np.all(np.diff(t) > 0)):
        raise _not_a_run(run_dir, f"{name}.npz t is not finite and increasing (the time of each step)")
    for key in ("r", "y", "tau", "q"):
        if key in data and data[key].shape[0] != n:
            raise _not_a_run(run_dir, f"{name}.npz {key} has {data[key].shape[0]} rows; t has {n}")
    if _as_2d(data["r"]).shape != _as_2d(data["y"]).shape:
        raise _not_a_run(run_dir, f"{name}.npz r has shape {data['r'].shape}, y {data['y'].shape}; expected the same")
    if data["band"].size > 1:
        raise _not_a_run(run_dir, f"{name}.npz band has {data['band'].size} values; expected one")
    if "q" in data:
        n_q = _as_2d(data["q"]).shape[1]
        passive = data.get("passive", np.zeros(0, int))
        if passive.size and (passive.min() < 0 or passive.max() >= n_q):
            raise _not_a_run(run_dir, f"{name}.npz passive {passive.tolist()} names joints outside q's {n_q}")
        names = data.get("joint_names")
        if names is not None and names.size not in (0, n_q):
            raise _not_a_run(run_dir, f"{name}.npz joint_names has {names.size} names; q has {n_q} joints")
    return data


def load_run(run_dir: Path) -> Run:
    """Read a finished run directory, every field and array checked before anything is
    drawn; a :class:`ConfigError` names the run directory and the field if it is not one."""
    run_dir = Path(run_dir)
    try:
        run_dir.stat()
    except OSError as exc:
        raise _not_a_run(run_dir, "no such directory" if isinstance(exc, FileNotFoundError)
                         else f"cannot read it: {exc.strerror or exc}") from None
    if not run_dir.is_dir():
        raise _not_a_run(run_dir, "not a directory")
    summary_path = run_dir / "summary.json"
    for marker, kind in (("sweep.json", "sweep"), ("tune.json", "tune")):
        if not summary_path.exists() and (run_dir / marker).is_file():
            raise _not_a_run(run_dir, f"it holds a {kind} run ({marker}), not a study's; its figure is "
                             f"{'sweep.png' if kind == 'sweep' else 'pareto.png'}")
    if not summary_path.is_file():
        raise _not_a_run(run_dir, "summary.json is not a file" if summary_path.exists() else "no summary.json")
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _not_a_run(run_dir, f"summary.json is not readable JSON: {exc}") from None
    check_summary(summary, run_dir)

    controllers = {}
    for name, metrics in summary["controllers"].items():
        path = run_dir / f"{name}.npz"
        if not path.is_file():
            raise _not_a_run(run_dir, f"{name}.npz is not a file" if path.exists() else f"{name}.npz is missing")
        if not is_inside(path, run_dir):
            raise _not_a_run(run_dir, f"{name}.npz links outside the run directory")
        data = _read_npz(path, name, run_dir)
        band = float(np.asarray(data["band"], float).reshape(-1)[0]) if np.size(data["band"]) else np.nan
        controllers[name] = ControllerRun(
            name=name,
            t=np.asarray(data["t"], float).reshape(-1),
            r=_as_2d(data["r"]),
            y=_as_2d(data["y"]),
            tau=_as_2d(data["tau"]),
            band=band if np.isfinite(band) else None,
            metrics=metrics,
            q=_as_2d(data["q"]) if "q" in data else None,
            joint_names=tuple(str(v) for v in data.get("joint_names", ())),
            passive=tuple(int(i) for i in data.get("passive", ())),
        )
    first = next(iter(controllers.values()))
    for name, c in controllers.items():  # the figures draw every controller on the same axes
        for what, a, b in (("outputs", c.r.shape[1], first.r.shape[1]), ("inputs", c.tau.shape[1], first.tau.shape[1])):
            if a != b:
                raise _not_a_run(run_dir, f"{name}.npz has {a} {what}; {first.name}.npz has {b}")
        if (c.q is None) != (first.q is None) or (c.q is not None and c.q.shape[1] != first.q.shape[1]) \
                or c.passive != first.passive:
            raise _not_a_run(run_dir, f"{name}.npz has other joints than {first.name}.npz")
    for key, n in (("effort_units", first.tau.shape[1]), ("joint_units", None if first.q is None else first.q.shape[1])):
        units = summary.get(key)
        if units is not None and n is not None and len(units) != n:
            raise _not_a_run(run_dir, f"summary.json {key} has {len(units)} units; the run has {n} "
                             + ("inputs" if key == "effort_units" else "joints"))
    study = None
    study_path = run_dir / "study.toml"
    if study_path.is_file() and is_inside(study_path, run_dir):
        try:
            import tomllib
        except ModuleNotFoundError:  # pragma: no cover - Python 3.10
            import tomli as tomllib
        try:
            study = tomllib.loads(study_path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            study = None
    return Run(
        run_dir=run_dir,
        summary=summary,
        study=study,
        controllers=controllers,
        output_labels=_output_labels(first.metrics, first.r.shape[1]),
    )


# ------------------------------------------------------------------------------ figures
def _new_figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # a dependency, imported only here
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _colours(run: Run) -> dict:
    """One colour per controller, the same in every figure."""
    cycle = ["C0", "C1", "C2", "C3", "C4", "C5", "C6", "C8", "C9"]
    return {name: cycle[i % len(cycle)] for i, name in enumerate(run.controllers)}


def _title(run: Run, what: str) -> str:
    name = run.summary.get("study") or run.run_dir.name
    return f"{name}: {what}"


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=DPI))
    return path


def _plot_outputs(ax, run: Run, j: int, colours: dict, names=None) -> None:
    names = list(names or run.controllers)
    ref = run.controllers[names[0]]
    ax.plot(ref.t, ref.r[:, j] * 1e3, color="k", ls="--", lw=1.4, label="reference r")
    for name in names:
        c = run.controllers[name]
        ax.plot(c.t, c.y[:, j] * 1e3, color=colours[name], lw=1.2, label=f"{name}: y")
    label = run.output_labels[j]
    ax.set_ylabel(f"{label} [mm]" if run.n_out > 1 else "tip output y [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def plot_tracking(run: Run, path: Path) -> Path:
    """Figure 2: each output vs the reference, and the tracking error [mm] below."""
    fig = _new_figure()
    colours = _colours(run)
    n_rows = run.n_out + 1
    axes = fig.subplots(n_rows, 1, sharex=True, squeeze=False)[:, 0]
    for j in range(run.n_out):
        _plot_outputs(axes[j], run, j, colours)
    axes[0].set_title(_title(run, "tip tracking"))
    ax = axes[-1]
    for name, c in run.controllers.items():
        if run.n_out == 1:
            err = c.e[:, 0] * 1e3
        else:
            err = np.linalg.norm(c.e, axis=1) * 1e3
        ax.plot(c.t, err, color=colours[name], lw=1.2, label=name)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_ylabel("error r - y [mm]" if run.n_out == 1 else "Euclidean error |r - y| [mm]")
    ax.set_xlabel("time t [s]")
    ax.set_title("tracking error")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _plot_torque(ax, c: ControllerRun, i: int, colour, label: str) -> None:
    ax.plot(c.t, c.tau[:, i], color=colour, lw=1.2, label=label)


def plot_torque(run: Run, path: Path) -> Path:
    """Figure 3: the applied motor torque of each controller, one row per motor [N m]."""
    fig = _new_figure()
    colours = _colours(run)
    n_in = next(iter(run.controllers.values())).tau.shape[1]
    axes = fig.subplots(n_in, 1, sharex=True, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        for name, c in run.controllers.items():
            _plot_torque(ax, c, i, colours[name], name)
        ax.axhline(0.0, color="0.5", lw=0.8)
        unit = run.effort_unit(i)
        what = "motor torque τ" if unit == "N m" else "motor force F"
        ax.set_ylabel(f"{what} [{unit}]" if n_in == 1 else f"{'τ' if unit == 'N m' else 'F'}{i + 1} [{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[0].set_title(_title(run, "applied motor torque"))
    axes[-1].set_xlabel("time t [s]")
    return _save(fig, path)


def has_passive_joints(run: Run) -> bool:
    first = next(iter(run.controllers.values()))
    return first.q is not None and len(first.passive) > 0


def plot_passive(run: Run, path: Path) -> Path:
    """The passive joints' angles [rad], one row per passive joint, with the final rest
    (where passive_swing_rad is measured) shaded: the motion a tip-only metric hides."""
    fig = _new_figure()
    colours = _colours(run)
    first = next(iter(run.controllers.values()))
    axes = fig.subplots(len(first.passive), 1, sharex=True, squeeze=False)[:, 0]
    rest_s = first.metrics.get("rest_s")
    for row, (ax, i) in enumerate(zip(axes, first.passive)):
        for name, c in run.controllers.items():
            swing = c.metrics.get("passive_swing_rad")
            label = name + (f" (swing {swing:.3f} rad)" if isinstance(swing, (int, float)) and row == 0 else "")
            ax.plot(c.t, c.q[:, i], color=colours[name], lw=1.0, label=label)
        if isinstance(rest_s, (int, float)) and rest_s > 0 and first.t.size:
            ax.axvspan(first.t[-1] - rest_s, first.t[-1], color="0.9", zorder=0)
        joint = first.joint_names[i] if i < len(first.joint_names) else f"q{i}"
        ax.set_ylabel(f"{joint} [{run.joint_unit(i)}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[0].set_title(_title(run, "passive joints (final rest shaded)"))
    axes[-1].set_xlabel("time t [s]")
    return _save(fig, path)


def band_controllers(run: Run) -> list[str]:
    """The controllers that ran with a finite error band (bench2)."""
    return [name for name, c in run.controllers.items() if c.band is not None]


def plot_band(run: Run, path: Path) -> Path:
    """Figure 4: for each band controller (one column each): tracking, error with the
    +-band lines (per output, as the band is per output), and torque."""
    fig = _new_figure()
    colours = _colours(run)
    names = band_controllers(run)
    axes = fig.subplots(3, len(names), sharex=True, squeeze=False)
    for col, name in enumerate(names):
        c = run.controllers[name]
        band_mm = c.band * 1e3
        ax = axes[0, col]
        for j in range(run.n_out):
            ax.plot(c.t, c.r[:, j] * 1e3, color="k", ls="--", lw=1.4,
                    label="reference r" if run.n_out == 1 else f"r {run.output_labels[j]}")
            ax.plot(c.t, c.y[:, j] * 1e3, color=colours[name] if run.n_out == 1 else f"C{j}",
                    lw=1.2, label=f"{name}: y" if run.n_out == 1 else f"y {run.output_labels[j]}")
        ax.set_ylabel("tip output y [mm]" if run.n_out == 1 else "outputs [mm]")
        ax.set_title(_title(run, f"{name} with error band ±{band_mm:.2f} mm"))
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax = axes[1, col]
        for j in range(run.n_out):
            ax.plot(c.t, c.e[:, j] * 1e3, color=colours[name] if run.n_out == 1 else f"C{j}", lw=1.2,
                    label=f"{name}: r - y" if run.n_out == 1 else f"r - y {run.output_labels[j]}")
        ax.axhline(band_mm, color="C3", ls="--", lw=1.2, label=f"±band ({band_mm:.2f} mm)")
        ax.axhline(-band_mm, color="C3", ls="--", lw=1.2)
        ax.axhline(0.0, color="0.5", lw=0.8)
        viol = c.metrics.get("band_violations")
        ax.set_title("tracking error" + ("" if viol is None else f" ({viol} steps outside the band)"))
        ax.set_ylabel("error r - y [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax = axes[2, col]
        for i in range(c.tau.shape[1]):
            _plot_torque(ax, c, i, colours[name] if c.tau.shape[1] == 1 else f"C{i}",
                         f"{name}: τ" if c.tau.shape[1] == 1 else f"τ{i + 1}")
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_title("applied motor torque")
        ax.set_ylabel(f"motor torque τ [{run.effort_label()}]")
        ax.set_xlabel("time t [s]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


# ------------------------------------------------------------------------------ markdown
def _fmt(value, spec: str) -> str:
    if value is None:
        return "-"
    try:
        if spec == "{:d}":
            return f"{int(value):d}"
        v = float(value)
        return "nan" if not np.isfinite(v) else spec.format(v)
    except (TypeError, ValueError):
        return str(value)


def improvements(run: Run) -> dict:
    """name -> (max, RMS) improvement of the error over the baseline controller (the
    registry's, std) in %, 100 (1 - e / e_std); empty when the baseline is not in the run.
    None where the baseline's error is 0 or missing."""
    base_name = baseline()
    if base_name not in run.controllers:
        return {}
    base = run.controllers[base_name].metrics
    out = {}
    for name, c in run.controllers.items():
        if name == base_name:
            continue
        pair = []
        for key in ("e_max_mm", "e_rms_mm"):
            b, e = base.get(key), c.metrics.get(key)
            ok = isinstance(b, (int, float)) and isinstance(e, (int, float)) and b > 0
            pair.append(100.0 * (1.0 - e / b) if ok else None)
        out[name] = tuple(pair)
    return out


def reproduce_command(run: Run) -> str:
    """``mbctl study <run_dir>/study.toml``, plus ``--ctrl`` options when the run's
    controllers differ from the study file's and ``--no-record`` when it wrote no .rrd."""
    parts = ["mbctl", "study", shlex.quote(str(run.run_dir / "study.toml"))]
    names = list(run.controllers)
    study = (run.study or {}).get("study", {})
    if study.get("controllers") != names:
        for name in names:
            parts += ["--ctrl", shlex.quote(name)]
    record = (run.study or {}).get("record", {}).get("enabled", True)
    if record and not any((run.run_dir / f"{n}.rrd").is_file() for n in names):
        parts.append("--no-record")
    return " ".join(parts)


def render_markdown(run: Run, figures: list[str]) -> str:
    """The text of report.md; ``figures`` are the file names written next to it."""
    s = run.summary
    first = next(iter(run.controllers.values()))
    ts = s.get("ts")
    n_steps = s.get("n_steps", first.t.size)
    lines = [f"# Run report: {s.get('study') or run.run_dir.name}", ""]
    lines.append(f"- run directory: `{run.run_dir}`")
    if s.get("robot"):
        lines.append(f"- robot: `{s['robot']}`")
    if isinstance(ts, (int, float)):
        lines.append(f"- Ts = {ts * 1e3:g} ms, {n_steps} steps ({n_steps * ts:.3f} s)")
    lines.append(f"- outputs: {', '.join(run.output_labels)}; controllers: {', '.join(run.controllers)}")
    if s.get("complete") is False:
        left = ", ".join(s.get("unfinished") or []) or "the rest"
        lines.append(f"- **unfinished**: the run was interrupted before {left} finished; "
                     "only the controllers that finished are here")
    source = s.get("source") or ""
    lines.append(f"- source: `{source}`" if source else
                 "- source: none recorded (a bare URDF or a study built in code)")
    lines += ["", "## Metrics", ""]
    effort = run.effort_label()  # N m for motors on revolute joints, N for prismatic ones
    header = ["controller"] + [h.replace("[N m]", f"[{effort}]") for _, h, _ in TABLE_COLUMNS]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join([":---"] + ["---:"] * len(TABLE_COLUMNS)) + "|")
    for name, c in run.controllers.items():
        cells = [name] + [_fmt(c.metrics.get(key), spec) for key, _, spec in TABLE_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    if run.n_out > 1:
        lines.append("")
        lines.append("e is the Euclidean tip error over the outputs "
                     f"({', '.join(run.output_labels)}).")
    a = s.get("analysis")
    if isinstance(a, dict):
        # exactly one of stable / marginal / unstable (older runs have only "stable")
        status = a.get("status") if a.get("status") in ("stable", "marginal", "unstable") \
            else ("stable" if a.get("stable") else "unstable")
        verdict = {"stable": "stable", "marginal": "marginal (stable, near the unit circle)",
                   "unstable": "UNSTABLE"}[status]
        lines += ["", "## Closed-loop analysis (pre-flight)", "",
                  f"The linear closed loop of {a.get('controller')} is {verdict}: spectral radius "
                  f"{_fmt(a.get('spectral_radius'), '{:.5f}')}, dominant pole at "
                  f"{_fmt(a.get('dominant_hz'), '{:.2f}')} Hz growing at "
                  f"{_fmt(a.get('growth_rate_per_s'), '{:+.2f}')} /s (`mbctl analyze` on the same study)."]
        for hint in a.get("hints") or []:
            lines.append(f"- hint: {hint}")
    imp = improvements(run)
    if imp:
        base = baseline()
        lines += ["", f"## Improvement over {base}", "",
                  f"100 (1 - e / e_{base}); positive is a smaller error than {base}.", "",
                  "| controller | max abs e | RMS e |", "|:---|---:|---:|"]
        for name, (d_max, d_rms) in imp.items():
            lines.append(f"| {name} | {_fmt(d_max, '{:.1f}')} % | {_fmt(d_rms, '{:.1f}')} % |")
    lines += ["", "## Figures", ""]
    for fname in figures:
        lines.append(f"- [{fname}]({fname}): {FIGURE_CAPTIONS.get(fname, '')}".rstrip(": "))
    lines += ["", "## Reproduce", "",
              "`study.toml` in this directory is the resolved study; re-running it reproduces the run:",
              "", "```sh", reproduce_command(run), "```"]
    if run.study is None:
        lines += ["", "(study.toml is missing or unreadable in this run directory.)"]
    if source:
        lines += ["", f"The run was started from `{source}`."]
    lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ entry point
def write_report(run_dir: Path) -> list[Path]:
    """Write tracking.png, torque.png, passive.png (with passive joints), band.png (when a
    controller has a band) and report.md into ``run_dir``; return the written paths.

    Raises :class:`ConfigError` naming ``run_dir`` and the field when it is not a finished
    run directory; every field and array is checked before anything is written. The
    report is written as a run is (:mod:`mbctl.rundir`): under the run's lock, into a copy
    of the run (hard links), swapped in when every figure is written, so a report that
    fails leaves the run as it was."""
    run_dir = Path(run_dir)
    load_run(run_dir)  # every check, before the lock (a damaged run is refused at once)
    rundir = RunDirectory(run_dir, "study")
    rundir.check_existing()
    with rundir:
        staging = rundir.open(copy=True)
        run = load_run(run_dir)  # again under the lock: what the copy holds
        written = [plot_tracking(run, staging / "tracking.png"), plot_torque(run, staging / "torque.png")]
        if has_passive_joints(run):
            written.append(plot_passive(run, staging / "passive.png"))
        else:
            (staging / "passive.png").unlink(missing_ok=True)  # a stale figure from an earlier report
        if band_controllers(run):
            written.append(plot_band(run, staging / "band.png"))
        else:
            (staging / "band.png").unlink(missing_ok=True)
        md = render_markdown(run, [p.name for p in written])
        report = staging / "report.md"
        atomic_write(report, lambda p: p.write_text(md))
        written.append(report)
        rundir.commit()
    return [run_dir / p.name for p in written]
