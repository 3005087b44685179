"""The ``mbctl`` command line: study, analyze, sweep, tune, report, view, info, linearize.

Bad input never prints a traceback: every :class:`MbctlError` becomes one line on stderr
that names the file, key or value, and the exit status is 1.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

# Lazy imports: each command imports its stage (study, sweep, tune, report) inside its
# function, so that `mbctl --help` and argument errors load none of them: importing them at
# the top measured 1.9-2.5 s against 0.7-1.0 s for mbctl.cli alone (3 runs each, load 14,
# `python -c "import mbctl.study, mbctl.sweep, mbctl.tune, mbctl.report"`).
from mbctl.errors import MbctlError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts carry units in [brackets]: keep them literal
    help="Tip-tracking control of underactuated multibody chains (MPC-ERD and friends).",
)


def _fail(message: str) -> None:
    typer.echo(f"mbctl: error: {message}", err=True)
    raise typer.Exit(code=1)


def _interrupted(what: str = "") -> None:
    """Ctrl-C: one line, exit status 130 (128 + SIGINT), as shells report it."""
    sys.stderr.write("\n" if sys.stderr.isatty() else "")
    typer.echo(f"mbctl: interrupted{'; ' + what if what else ''}", err=True)
    raise typer.Exit(code=130) from None


@contextlib.contextmanager
def reported(interrupted=None, os_error=None):
    """The one error wrapper of every command: an :class:`MbctlError` becomes the line
    ``mbctl: error: <message>`` and exit status 1, Ctrl-C the line ``mbctl: interrupted[; ...]``
    and exit status 130.

    interrupted: a callable giving what the interrupt line adds (what is left unfinished),
        called only when an interrupt comes, so it can look at what the block got done.
    os_error: a callable turning an OSError into the error message, for commands whose
        OSErrors are the user's (an output directory that cannot be written); without it
        an OSError propagates.
    """
    try:
        yield
    except MbctlError as exc:
        _fail(str(exc))
    except KeyboardInterrupt as exc:
        message = getattr(exc, "message", None)  # mbctl.rundir.RunInterrupted: what was kept, and where
        _interrupted(message or (interrupted() if interrupted is not None else ""))
    except OSError as exc:
        if os_error is None:
            raise
        _fail(os_error(exc))


def _parse_floats(text: str, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        values = []
    if not values or not all(math.isfinite(v) for v in values):
        _fail(f"{what} = {text!r}; expected comma-separated finite numbers, e.g. 0.1,0.0")
    return values


def _positive_option(value: float, what: str, unit: str = "s") -> float:
    """A numeric option that must be a finite number > 0 (click accepts nan and inf)."""
    if not (math.isfinite(value) and value > 0):
        _fail(f"{what} = {value:g} {unit}; expected a finite number > 0")
    return value


def is_study_file(target: str) -> bool:
    """A study file ends in .toml, in any case (x.TOML too); anything else is a URDF."""
    return target.lower().endswith(".toml")


class Progress:
    """Progress of each controller's run on stderr: a bar on a terminal (mbctl._progress),
    a "done" line per controller."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self._bars: dict = {}

    def progress(self, name: str, total: int):
        if not self.enabled:
            return None
        from mbctl._progress import Bar

        bar = self._bars[name] = Bar(f"{name:>10s}", total, "steps", lines=False)
        return bar.update

    def warn(self, line: str) -> None:
        """A warning: always shown, one line on stderr."""
        sys.stderr.write(f"mbctl: warning: {line}\n")
        sys.stderr.flush()

    def done(self, name: str) -> None:
        bar = self._bars.pop(name, None)
        if bar is not None:
            bar.close()
        if self.enabled:
            sys.stderr.write(f"  {name:>10s}: done\n")
            sys.stderr.flush()


# ------------------------------------------------------------------------------ study
SetOption = Annotated[
    Optional[list[str]],
    typer.Option("--set", "-s", help="Override a study key, section.key=VALUE with a TOML value "
                 "(e.g. sensors.speed_filter_hz=30, 'reference.start=[0.04, 0.32]'); repeatable."),
]
FindEquilibriumOption = Annotated[
    bool, typer.Option("--find-equilibrium", help="Solve the passive joints of q0 for static balance "
                       "(the study key study.find_equilibrium).")
]

# Options and arguments that several commands share.
UrdfArgument = Annotated[str, typer.Argument(help="URDF path, or example-robot-data:<dir>/urdf/<file>.urdf")]
SidecarOption = Annotated[Optional[Path], typer.Option(
    help="Actuation sidecar [default: the study's study.sidecar, else <urdf>.toml beside the URDF "
         "(beside the link, for a linked URDF)].")]
RunDirArgument = Annotated[Path, typer.Argument(help="A run directory written by `mbctl study`.")]


def TsOption(what: str):  # noqa: N802 - an Annotated type, named like one
    return Annotated[float, typer.Option(help=f"Sample time {what} [s].")]


def load_target(target: str, set_: list[str] | None, find_equilibrium: bool = False,
                sidecar: Path | None = None, second_pass: bool = True):
    """The study of ``target``: a study TOML file, or a URDF with the arm's defaults
    (see :func:`mbctl.study.study_for_urdf`), with the --set overrides applied, and the
    --sidecar (the key study.sidecar) when given."""
    from mbctl.study import load_study, study_for_urdf

    overrides = {}
    if set_:
        from mbctl.sweep import parse_value  # (sweep and csv are not imported by a plain study)
    for item in set_ or []:
        key, sep, value = item.partition("=")
        if not sep or "." not in key or not value:
            raise MbctlError(f"--set {item!r}; expected section.key=VALUE, e.g. mpc.Np=60")
        overrides[key.strip()] = parse_value(value)
    if find_equilibrium:
        overrides["study.find_equilibrium"] = True
    if sidecar is not None:
        overrides["study.sidecar"] = os.path.abspath(sidecar)
    if is_study_file(target):
        return load_study(target, overrides)
    return study_for_urdf(target, overrides, second_pass=second_pass)


@app.command()
def study(
    target: Annotated[str, typer.Argument(help="A URDF (the paper's defaults) or a study TOML file.")],
    ctrl: Annotated[
        Optional[list[str]],
        typer.Option("--ctrl", "-c", help="Controller to run, by its registered name (built in or a plugin's; an unknown name lists them); repeat for several."),
    ] = None,
    out: Annotated[
        Optional[Path], typer.Option("--out", "-o", help="Run directory [default: runs/<study name>].")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    record: Annotated[
        Optional[bool], typer.Option("--record/--no-record", help="Write Rerun recordings [default: on].")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress lines.")] = False,
    report: Annotated[
        bool, typer.Option("--report", help="Write the figures and report.md into the run directory.")
    ] = False,
    spawn: Annotated[
        bool, typer.Option("--spawn", help="Open the recordings in the Rerun viewer (needs a display).")
    ] = False,
    set_: SetOption = None,
    find_equilibrium: FindEquilibriumOption = False,
    sidecar: SidecarOption = None,
):
    """Run a study: each controller on the same nonlinear plant and sensors.

    The closed-loop analysis runs first (see `mbctl analyze`) and warns of an unstable or
    marginal loop, or of a large quantisation torque; the run goes on regardless."""
    from mbctl.study import default_out_dir, run_study

    import os

    # rerun's file writer logs its own failures (a full disk) on stderr; mbctl reports them
    # in one line, so the Rust log is off unless the user asks for it.
    os.environ.setdefault("RUST_LOG", "off")
    config = None

    def unfinished() -> str:
        where = out if out is not None else (default_out_dir(config) if config is not None else None)
        return f"{where} is unfinished; nothing in it was changed" if where else ""

    with reported(interrupted=unfinished):
        config = load_target(target, set_, find_equilibrium, sidecar)
        result = run_study(config, ctrl, out, record=record, echo=Progress(not (quiet or as_json)))
    figures = []
    if report:
        from mbctl.report import write_report

        with reported():
            figures = write_report(result.out_dir)
    summary = result.summary()
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(format_summary(result))
        for path in figures:
            typer.echo(f"  wrote {path}")
        if spawn:
            if not result.recordings:
                _fail("--spawn: this run wrote no recordings (recording is off); run it without --no-record "
                      "(or record.enabled = true)")
            _open_viewer(list(result.recordings.values()))
    from mbctl.simulate import any_diverged

    if any_diverged(result.results):
        bad = [(r.metrics.get("status"), f"{n} ({r.metrics['message']})") for n, r in result.results.items()
               if r.metrics.get("status") != "ok"]
        kinds = " or ".join(sorted({k for k, _ in bad}))  # diverged, failed (a plugin that broke its contract)
        typer.echo(f"mbctl: error: {kinds}: {'; '.join(t for _, t in bad)}; every controller's outcome is in "
                   f"{result.out_dir / 'summary.json'}", err=True)
        raise typer.Exit(code=1)


@app.command()
def analyze(
    target: Annotated[str, typer.Argument(help="A URDF (the arm's defaults) or a study TOML file, as for `mbctl study`.")],
    ctrl: Annotated[
        Optional[str], typer.Option("--ctrl", "-c", help="Controller [default: the study's first MPC controller].")
    ] = None,
    set_: SetOption = None,
    find_equilibrium: FindEquilibriumOption = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the analysis as JSON.")] = False,
    sidecar: SidecarOption = None,
):
    """The closed loop on the linear model: poles, dominant mode, quantisation torque.

    Built from the study's own controller, sensors and actuator lag. std, erd and preview
    share their poles (only the feedforward differs). Active constraints (a saturated
    input box, bench2's output band) are outside this linear analysis."""
    from mbctl.preflight import analyze_study
    from mbctl.study import check_controllers

    with reported():
        config = load_target(target, set_, find_equilibrium, sidecar)
        if ctrl is not None:
            check_controllers(config, [ctrl])
        res = analyze_study(config, ctrl, hint=True, robust=True)
    if as_json:
        typer.echo(json.dumps(res.to_dict(), indent=2))
        return
    typer.echo(format_analysis(res, config))


def blocking_label(mpc) -> str:
    """The header's words for move blocking: ' (each held 35 samples)' when mpc.move_steps > 1, else ''."""
    steps = getattr(mpc, "move_steps", 1)
    return f" (each held {steps} samples)" if steps > 1 else ""


def format_analysis(res, config) -> str:
    verdict = {"stable": "stable", "marginal": "marginal", "unstable": "UNSTABLE"}[res.status]
    from mbctl.nmpc_config import NMPC_CONTROLLERS

    design = (f"[nmpc] {config.section('nmpc').describe(config.ts)}, " if res.controller in NMPC_CONTROLLERS
              else f"Np = {config.mpc.Np}, Nc = {config.mpc.Nc}{blocking_label(config.mpc)}, R = {config.mpc.R}, ")
    lines = [
        f"closed loop of {res.controller} on {Path(config.robot).name}: Ts = {config.ts * 1e3:g} ms, "
        + design + speed_estimate_label(config) + f", actuator lag {config.plant.actuator_tau * 1e3:g} ms",
        f"  {verdict}: spectral radius {res.spectral_radius:.6f}",
        f"  dominant pole: {res.dominant_hz:.3f} Hz, growth rate {res.growth_rate_per_s:+.3f} /s",
        "  dominant mode (relative joint amplitude): "
        + ", ".join(f"{j} {a:.2f}" for j, a in res.mode_shape.items())
        + f"; passive joints' share {100 * res.passive_share:.0f} %",
    ]
    for i, (t, pct) in enumerate(zip(res.quantization_torque_rms_nm, res.quantization_torque_pct)):
        if math.isfinite(t):
            lines.append(f"  quantisation torque, input {i}: {t:.4f} {res.effort_unit(i)} RMS "
                         f"({pct:.1f} % of the effort limit)")
        else:
            lines.append(f"  quantisation torque, input {i}: unbounded (the loop is unstable)")
    if res.robust_growth_per_s is not None:
        from mbctl.rules import ROBUST_STIFFNESS

        g = res.robust_growth_per_s
        lines.append(f"  springs {100 * ROBUST_STIFFNESS:g} % off nominal: "
                     + (f"stable, slowest pole {g:+.3f} /s" if g < 0 else f"UNSTABLE, {g:+.3f} /s")
                     + f" at {res.robust_hz:.2f} Hz")
    horizon = f"Np Ts = {1e3 * res.horizon_s:.0f} ms" if math.isfinite(res.horizon_s) else "infinite"
    lines.append(f"  horizon {horizon}; the tip step response's horizon sum "
                 f"takes its final sign at {1e3 * res.final_sign_s:.0f} ms")
    for d in res.diagnosis:
        lines.append(f"  why: {d}")
    for h in res.hints:
        lines.append(f"  hint: {h}")
    for note in res.notes:
        lines.append(f"  note: {note}")
    return "\n".join(lines)


@app.command()
def view(
    run_dir: RunDirArgument,
    ctrl: Annotated[Optional[list[str]], typer.Option("--ctrl", "-c", help="Only these controllers.")] = None,
):
    """Open a past run's recordings in the Rerun viewer (needs a display)."""
    from mbctl.recording import check_recording
    from mbctl.report import load_run
    from mbctl.rundir import is_inside

    with reported():
        run = load_run(Path(run_dir))  # every field and array of the run, before anything opens
        if ctrl:
            unknown = [c for c in ctrl if c not in run.controllers]
            if unknown:
                raise MbctlError(f"{run_dir}: no controller {unknown[0]!r} in this run; it has "
                                 f"{', '.join(run.controllers)}")
        # only recordings of the run's controllers, inside the run directory (a link to a
        # file elsewhere is not opened), each a whole Rerun recording
        paths = [Path(run_dir) / f"{name}.rrd" for name in (ctrl or run.controllers)]
        paths = [p for p in paths if p.is_file() and is_inside(p, Path(run_dir))]
        if not paths:
            raise MbctlError(f"{run_dir}: no .rrd recordings" + (f" for {', '.join(ctrl)}" if ctrl else "")
                             + "; run `mbctl study` with recording on")
        for path in paths:
            check_recording(path)
    _open_viewer(paths)


def has_display() -> bool:
    """A viewer window can open: always on macOS and Windows, with X11/Wayland on Linux."""
    import os

    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _open_viewer(paths: list[Path]) -> None:
    import shutil
    import subprocess

    files = " ".join(str(p) for p in paths)
    if not has_display():
        _fail(f"no display to open the Rerun viewer on; on a machine with one run `rerun {files}`, "
              f"or here `rerun --web-viewer {files}`")
    exe = shutil.which("rerun")
    if exe is None:
        _fail("the `rerun` viewer is not on PATH (it comes with rerun-sdk); pip install rerun-sdk")
    subprocess.Popen([exe, *map(str, paths)], start_new_session=True)
    typer.echo(f"opened the Rerun viewer on {files}")


@app.command()
def report(
    run_dir: RunDirArgument,
):
    """Figures (tracking, torque, output band) and report.md for a finished run."""
    from mbctl.report import write_report

    with reported():
        paths = write_report(run_dir)
    for path in paths:
        typer.echo(f"wrote {path}")


def speed_estimate_label(cfg) -> str:
    if cfg.estimator.kind == "kalman":
        return f"Kalman estimator (accel_noise {cfg.estimator.accel_noise:g} rad/s^2)"
    return f"speed filter {cfg.sensors.speed_filter_hz:g} Hz (order {cfg.sensors.speed_filter_order})"


def format_summary(result) -> str:
    from mbctl.qp import solver_label

    cfg = result.config
    # the inputs' effort unit: N m for motors on revolute joints, N for forces on prismatic ones
    units = set(getattr(result.analysis, "effort_units", ()) or ("N m",))
    tau = "N" if units == {"N"} else ("Nm" if units == {"N m"} else "Nm|N")
    rows = [
        ("controller", "status", "max|e| mm", "RMS e mm", "swing rad", "vib. mm", f"max|tau| {tau}", f"RMS tau {tau}",
         "solve med us", "solve p99 us", "fallbacks", "band viol."),
    ]
    for name, res in result.results.items():
        m = res.metrics

        def num(key, spec):  # "-" for a controller that failed before its first step
            return "-" if m.get(key) is None else format(m[key], spec)

        rows.append((
            name, m.get("status", "ok"), num("e_max_mm", ".2f"), num("e_rms_mm", ".2f"),
            num("passive_swing_rad", ".3f"), num("tip_vibration_mm", ".2f"), num("tau_max_nm", ".3f"),
            num("tau_rms_nm", ".4f"), num("solve_us_median", ".1f"), num("solve_us_p99", ".1f"),
            num("fallbacks", "d"), num("band_violations", "d"),
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    from mbctl.nmpc_config import NMPC_CONTROLLERS

    nonlinear = [name for name in result.results if name in NMPC_CONTROLLERS]
    linear = [name for name in result.results if name not in NMPC_CONTROLLERS]
    mpc_keys = f"Np = {cfg.mpc.Np}, Nc = {cfg.mpc.Nc}{blocking_label(cfg.mpc)}, R = {cfg.mpc.R}, "
    if nonlinear:  # [mpc]'s keys are the linear rows'; the nmpc rows' design is [nmpc]'s
        mpc_keys = f"{', '.join(linear)}: {mpc_keys}" if linear else ""
    lines = [f"study {cfg.name}: {Path(cfg.robot).name}, Ts = {cfg.ts * 1e3:g} ms, "
             f"{mpc_keys}encoder {cfg.sensors.encoder_ppr} ppr, "
             + speed_estimate_label(cfg) + (", " + solver_label(cfg.mpc.solver) if linear else "")]
    if nonlinear:
        lines.append(f"{', '.join(nonlinear)}: [nmpc] {cfg.section('nmpc').describe(cfg.ts)}")
    for i, r in enumerate(rows):
        lines.append("  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths))))
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    for name, res in result.results.items():
        m = res.metrics
        if m.get("band_violations") is not None:
            lines.append(
                f"{name}: output band +-{1e3 * res.band:.2f} mm active (binding in the QP) on "
                f"{m['band_active_steps']} steps, relaxed (slack > 0) on {m['band_slack_steps']}, "
                f"violated (|e| > band) on {m['band_violations']} of {res.t.size}"
            )
    rest_s = next(iter(result.results.values())).metrics.get("rest_s", 0.0)
    lines.append(f"(swing: largest peak-to-peak passive-joint angle, vib.: half the peak-to-peak tip "
                 f"error, both over the final {rest_s:.2f} s of rest)")
    for name, res in result.results.items():
        if res.metrics.get("status", "ok") != "ok":
            lines.append(f"{name}: {res.metrics['message']} (metrics cover the run up to there)")
    labels = next(iter(result.results.values())).output_labels
    if len(labels) > 1:
        lines.append("")
        lines.append("per output (max|e| / RMS e, mm):")
        for name, res in result.results.items():
            m = res.metrics
            if any(f"e_max_mm[{lab}]" not in m for lab in labels):
                continue  # failed before its first step
            per = ", ".join(
                f"{lab} {m[f'e_max_mm[{lab}]']:.2f} / {m[f'e_rms_mm[{lab}]']:.2f}" for lab in labels
            )
            lines.append(f"  {name}: {per}  (the table gives the Euclidean tip error)")
    ok = {n for n, r in result.results.items() if r.metrics.get("status", "ok") == "ok"}
    from mbctl.controllers import baseline

    base_name = baseline()  # the registry's baseline controller (std)
    if base_name in ok and len(ok) > 1:
        base = result.results[base_name].metrics
        lines.append("")
        lines.append(f"improvement over {base_name} (error):")
        for name, res in result.results.items():
            if name == base_name or name not in ok:
                continue
            m = res.metrics
            lines.append(
                f"  {name}: max {100 * (1 - m['e_max_mm'] / base['e_max_mm']):.1f} %, "
                f"RMS {100 * (1 - m['e_rms_mm'] / base['e_rms_mm']):.1f} %"
            )
    lines.append("")
    lines.append(f"run directory: {result.out_dir}")
    for name, path in result.recordings.items():
        lines.append(f"  rerun {path}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ sweep
@app.command()
def sweep(
    target: Annotated[str, typer.Argument(help="A study TOML file, or a URDF (the paper's defaults).")],
    vary: Annotated[
        Optional[list[str]],
        typer.Option("--vary", "-v", help="section.key=V1,V2,... (a grid axis); repeat for a grid."),
    ] = None,
    samples: Annotated[int, typer.Option(help="Monte Carlo draws per grid point (with --perturb).")] = 0,
    perturb: Annotated[
        Optional[list[str]],
        typer.Option(help="section.key=±PCT: draw uniformly in nominal*(1 ± PCT); repeat for several."),
    ] = None,
    ctrl: Annotated[Optional[list[str]], typer.Option("--ctrl", "-c", help="Controllers [default: the study's].")] = None,
    scheduler: Annotated[
        Optional[str], typer.Option(help="Address of an existing Dask scheduler, e.g. tcp://host:8786.")
    ] = None,
    workers: Annotated[
        Optional[int],
        typer.Option(help="Workers of the embedded local cluster [default: one per core]."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the Monte Carlo draws.")] = 0,
    timeout: Annotated[
        float, typer.Option(help="How long to wait for the Dask scheduler to answer [s].")
    ] = 10.0,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output directory [default: runs/<study>-sweep].")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print every row as JSON (strict: null for missing values).")] = False,
    yes: Annotated[bool, typer.Option("--yes", help="Run a sweep of more cases than mbctl runs unasked "
                                      "(mbctl.sweep.MAX_CASES).")] = False,
    sidecar: SidecarOption = None,
):
    """Run a grid or a Monte Carlo of variations of a study, for every controller, on Dask.

    plant.* keys change only the simulated arm: the controllers keep the nominal model.
    Keys of the controller side (mpc, erd, bench2, estimator, reference, study.q0, and
    sensors.encoder_ppr, which sets the Kalman filter's noise) change the controllers too. Writes sweep.csv (one row per case and
    controller) and sweep.png. Each task carries its study and the robot's URDF and
    sidecar text, so workers need no shared file system. The exit status is 1 when any
    (case, controller) failed or diverged; the CSV and the figure are written anyway.
    """
    from mbctl.rundir import RunDirectory, RunInterrupted, keep_message

    out_dir = None
    with reported(interrupted=lambda: f"{out_dir or 'the sweep'} is unfinished",
                  os_error=lambda exc: f"{out_dir}: cannot write the sweep ({exc.strerror or exc})"):
        from mbctl.study import check_controllers, study_from_dict
        from mbctl.sweep import (SchedulerLost, SweepWriter, case_configs, parse_perturb, parse_vary,
                                 plan_sweep, plot_sweep, run_sweep, strict_json)

        if workers is not None and workers < 1:
            raise MbctlError(f"--workers {workers}; expected >= 1 (or leave it out: one per core)")
        raw, source = _raw_study(target, sidecar)
        config = study_from_dict(raw, Path(source) if source else None)
        out_dir = out or Path("runs") / f"{config.name}-sweep"
        rundir = RunDirectory(out_dir, "sweep")
        rundir.check()  # before any work: a directory that is not a sweep's is refused
        controllers = check_controllers(config, ctrl)
        plan = plan_sweep(
            raw if not source else _with_source(raw, source),
            [parse_vary(v) for v in vary or []], samples, [parse_perturb(p) for p in perturb or []], seed,
            confirm=yes, estimate=_sweep_estimate(config, [v.partition("=")[0].strip() for v in vary or []],
                                                  controllers, scheduler, workers),
        )
        if not plan.keys:
            raise MbctlError("nothing to sweep: give --vary section.key=V1,V2 or --samples N --perturb ...")
        for note in plan.notes:
            typer.echo(f"mbctl: note: {note}", err=True)
        configs = case_configs(raw, source, plan)
        from mbctl.build import prepare
        from mbctl.preflight import preflight

        prepared = prepare(config)
        nominal = preflight(config, controllers, prepared)  # of the nominal study
        robot = prepared.plant_robot  # the inputs' unit, for the figure: N m, or N on a prismatic joint
        efforts = {robot.unit(int(i), "effort") for i in robot.actuated}
        effort = efforts.pop() if len(efforts) == 1 else "N m or N"
        for line in nominal.warnings() if nominal is not None else []:
            typer.echo(f"mbctl: warning: pre-flight (nominal study): {line}", err=True)
        typer.echo(f"sweep: {len(plan.cases)} cases x {len(controllers)} controllers "
                   f"({', '.join(controllers)}) on {scheduler or 'a local cluster'}", err=True)
        with rundir:
            writer = SweepWriter(rundir.open(), plan, controllers, source)
            try:
                result = run_sweep(raw, source, plan, controllers, scheduler=scheduler, workers=workers,
                                   progress=_bar("cases"), configs=configs, timeout=timeout, on_rows=writer.add)
            except KeyboardInterrupt:
                done = writer.stop(controllers)
                raise RunInterrupted(keep_message(rundir, f"{done} of {len(plan.cases)} cases done" if done
                                                  else None)) from None
            except SchedulerLost as exc:
                done = writer.stop(controllers)
                where = keep_message(rundir, "cases" if done else None, short=True)
                raise MbctlError(f"{exc}" + (f", {where}" if where else "")) from None
            except BaseException:
                writer.close()
                raise
            csv_name = writer.finish(result).name
            fig = plot_sweep(result, rundir.staging / "sweep.png", effort=effort)
            rundir.commit()
        csv_path = out_dir / csv_name
        fig = out_dir / fig.name if fig is not None else None
    if as_json:
        typer.echo(strict_json(result.rows))
    else:
        typer.echo(format_sweep(result, plan, controllers, samples, csv_path, fig))
    if result.failed:
        bad = result.failed
        typer.echo(f"mbctl: error: {len(bad)} of {len(result.rows)} (case, controller) runs did not end ok "
                   f"({', '.join(sorted({r['status'] for r in bad}))}); every outcome is in {csv_path}", err=True)
        raise typer.Exit(code=1)


def format_sweep(result, plan, controllers, samples, csv_path, fig) -> str:
    from mbctl.sweep import summarize

    lines = [f"{len(plan.cases)} cases, {len(controllers)} controllers, {result.workers} workers, "
             f"wall {result.wall_s:.1f} s"]
    walls, memory = result.case_walls(), result.worker_memory()
    if walls:
        lines[0] += f", a case {sum(walls) / len(walls):.2f} s on its worker (mean; case_wall_s in the CSV)"
    if memory:
        lines.append("peak memory per worker: " + ", ".join(f"{w} {mb:.0f} MB" for w, mb in memory.items()))
    header = (*plan.grid_keys, "controller", "n", "e_max_mm", "e_rms_mm", "tau_rms_nm")
    tables = {m: {(p, c): mean for p, c, _n, mean, *_ in summarize(result, m)}
              for m in ("e_max_mm", "e_rms_mm", "tau_rms_nm")}
    rows = []
    for params, c, n_ok, *_rest in summarize(result, "e_rms_mm"):
        def cell(metric: str, fmt: str) -> str:
            return format(tables[metric][params, c], fmt) if n_ok else "-"

        rows.append((*(_fmt_param(v) for v in params), c, str(n_ok),
                     cell("e_max_mm", ".2f"), cell("e_rms_mm", ".2f"), cell("tau_rms_nm", ".4f")))
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for i, r in enumerate([header, *rows]):
        lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths)))
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    if samples:
        lines.append(f"(means over {samples} Monte Carlo draws of {', '.join(k for k in plan.keys if k not in plan.grid_keys)})")
    for row in result.failed:
        params = ", ".join(f"{k}={_fmt_param(row.get(k))}" for k in plan.keys)
        lines.append(f"{row['status']}: case {row['case']} ({params}) {row['controller']}: {row['error']}")
    lines.append(f"wrote {csv_path}" + (f" and {fig}" if fig else ""))
    return "\n".join(lines)


def _sweep_estimate(config, keys, controllers, scheduler, workers):
    """The estimate of a sweep too large to run unasked, measured on the nominal study
    (mbctl.sweep.estimate_wall), as a function of the case count: called only then."""
    import os

    from mbctl.sweep import changes_controllers, estimate_wall

    n_workers = workers or (None if scheduler else os.cpu_count() or 1)
    side = any(changes_controllers(key) for key in keys)
    return lambda n_cases: estimate_wall(config, controllers, n_cases, side, n_workers)


def _fmt_param(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _raw_study(target: str, sidecar: Path | None = None) -> tuple[dict, str]:
    """The raw TOML of a study file (and its path), or a bare-URDF study; ``sidecar``
    (--sidecar) sets study.sidecar in either."""
    from mbctl.study import read_study_toml

    if is_study_file(target):
        raw = read_study_toml(target)
        if sidecar is not None:
            raw = {**raw, "study": {**raw.get("study", {}), "sidecar": os.path.abspath(sidecar)}}
        return raw, target
    from mbctl.study import study_for_urdf

    # the same study `mbctl study <urdf>` runs: the sidecar's default, or one derived from the arm
    overrides = {} if sidecar is None else {"study.sidecar": os.path.abspath(sidecar)}
    return study_for_urdf(target, overrides).to_dict(), ""


def _with_source(raw: dict, source: str) -> dict:
    """Resolve the study's relative paths against its file, for checks in this process."""
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    base = Path(source).resolve().parent
    study = raw.setdefault("study", {})
    for key in ("robot", "sidecar"):
        value = study.get(key)
        if value and not str(value).startswith("example-robot-data:") and not Path(value).is_absolute():
            study[key] = str(base / value)
    return raw


def _bar(what: str):
    """``update(done, total)``: a progress bar of ``what`` (mbctl._progress)."""
    from mbctl._progress import counter

    return counter(what)


# ------------------------------------------------------------------------------ tune
@app.command()
def tune(
    target: Annotated[str, typer.Argument(help="A study TOML file, or a URDF (the arm's defaults), as for `mbctl study`.")],
    ctrl: Annotated[str, typer.Option("--ctrl", "-c", help="The controller to tune (std, erd or preview).")] = "erd",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output directory [default: runs/<study>-tune].")] = None,
    budget: Annotated[int, typer.Option(help="Candidates run on the nonlinear plant (besides the study's own tuning).")] = 12,
    seeds: Annotated[int, typer.Option(help="Noise seeds per candidate on the plant (seed 0: the study's own sensors).")] = 3,
    swing_bound: Annotated[float, typer.Option(help="Largest passive swing at rest [rad].")] = 0.05,
    std_ratio: Annotated[float, typer.Option(help="Largest RMS error of --ctrl relative to std's on the same "
                                             "tuning (std runs alongside); 0 drops the check.")] = 0.1,
    scheduler: Annotated[
        Optional[str], typer.Option(help="Address of an existing Dask scheduler, e.g. tcp://host:8786.")
    ] = None,
    workers: Annotated[
        Optional[int], typer.Option(help="Workers of the embedded local cluster [default: one per core].")
    ] = None,
    set_: SetOption = None,
    find_equilibrium: FindEquilibriumOption = False,
    sidecar: SidecarOption = None,
):
    """Tune Np, R, Nc, the passive-joint damping weight and the speed estimate.

    First pass on the linear closed-loop analysis (stable with a margin, small quantisation
    torque and angle), ranked by decay rate; second pass of the best --budget candidates on
    the nonlinear plant through the sweep machinery, with --seeds noise seeds. Objective:
    the mean over seeds of RMS + 0.25 max tip error [mm], subject to status ok on every
    seed, the passive swing bound and the torque limit (see mbctl/tune.py). Writes
    tuned.toml (run it with `mbctl study DIR/tuned.toml`), pareto.png and candidates.csv.
    Exit status 1 when no candidate meets every constraint."""
    from mbctl import tune as tn
    from mbctl.rundir import RunDirectory

    out_dir = None
    try:
        if workers is not None and workers < 1:
            raise MbctlError(f"--workers {workers}; expected >= 1 (or leave it out: one per core)")
        if not (math.isfinite(swing_bound) and swing_bound > 0):
            raise MbctlError(f"--swing-bound {swing_bound:g} rad; expected a finite number > 0")
        if not (math.isfinite(std_ratio) and std_ratio >= 0):
            raise MbctlError(f"--std-ratio {std_ratio:g}; expected a finite number >= 0 (0 drops the check)")
        # a derived design's second pass is tune's own grid: the first pass is the start
        config = load_target(target, set_, find_equilibrium, sidecar, second_pass=False)
        fixed = {item.partition("=")[0].strip() for item in set_ or []}
        out_dir = out or Path("runs") / f"{config.name}-tune"
        # one run-directory discipline (mbctl.rundir): a directory that is not a tune's is
        # refused before any work, and the results replace an earlier tune's as a whole
        rundir = RunDirectory(out_dir, "tune")
        rundir.check()
        result = tn.tune(config, ctrl, budget=budget, seeds=seeds, swing_bound=swing_bound, std_ratio=std_ratio,
                         fixed=fixed,
                         scheduler=scheduler, workers=workers, progress_linear=_bar("candidates (linear)"),
                         progress_plant=_bar("runs (plant)"), echo=lambda s: typer.echo(s, err=True))
        with rundir:
            staging = rundir.open()
            names = [tn.write_candidates(result, staging / "candidates.csv").name]
            names.append(tn.plot_pareto(result, staging / "pareto.png").name if result.kept else None)
            # the chosen candidate as tuned.toml; when none met every rule, the nearest as best.toml
            names.append(tn.write_tuned(result, staging / ("tuned.toml" if result.chosen is not None
                                                           else "best.toml")).name
                         if result.tuned is not None else None)
            _write_tune_marker(staging, result)
            rundir.commit()
        csv_path, fig, tuned = (out_dir / n if n else None for n in names)
    except MbctlError as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        _interrupted(f"{out_dir or 'the tune'} is unfinished; nothing in it was changed")
    except OSError as exc:
        _fail(f"{out_dir}: cannot write the tune's results ({exc.strerror or exc}); nothing in it was changed")
    typer.echo(format_tune(result, csv_path, fig, tuned))
    if result.chosen is None:
        typer.echo(tn.format_rule_table(result))
        best = f"; the nearest candidate is in {tuned}" if tuned is not None else ""
        _fail(tn.failure_message(result) + best + f"; every candidate is in {csv_path}")


def _write_tune_marker(directory: Path, result) -> None:
    """tune.json, the marker of a tune's directory (mbctl.rundir)."""
    from mbctl._util import atomic_write

    meta = {"kind": "tune", "complete": True, "study": result.config.name, "controller": result.controller,
            "candidates": len(result.candidates),
            "chosen": result.chosen.id if result.chosen is not None else None}
    text = json.dumps(meta, indent=2)
    atomic_write(directory / "tune.json", lambda p: p.write_text(text))


def format_tune(result, csv_path, fig, tuned) -> str:
    from mbctl.tune import MAX_WEIGHT, candidate_row

    n = len(result.candidates)
    n_pass = sum(1 for c in result.candidates if not c.screen)
    lines = [f"tune {result.config.name}: {result.controller}, {n} candidates, {n_pass} passed the linear pass, "
             f"{len(result.kept)} x {result.seeds} seeds on the plant ({result.workers} workers), "
             f"wall {result.wall_s:.1f} s"]
    header = ("id", "Np", "Nc", "relin", "R", "pw", "speed estimate", "growth /s", "e_rms mm", "e_max mm", "tau_rms Nm",
              "swing rad", "/std", "J", "verdict")
    rows = []
    ranked = sorted(result.kept, key=lambda c: (bool(c.verdict), c.objective if c.objective == c.objective else 1e300))
    for c in ranked:
        r = candidate_row(c, result.config)
        p = c.plant or {}
        est = f"kalman {r['accel_noise']:g}" if r["estimator"] == "kalman" else f"filter {r['speed_filter_hz']:g} Hz"

        def num(v, fmt):
            return "-" if v is None else format(v, fmt)

        rows.append(("*" + str(c.id) if c.chosen else str(c.id), str(r["Np"]), str(r["Nc"]),
                     str(r["relinearize_every"]), _fmt_param(r["R"]),
                     _fmt_param(r["passive_weight"]), est, f"{c.linear['growth_rate_per_s']:+.2f}",
                     num(p.get("e_rms_mm"), ".3f"), num(p.get("e_max_mm"), ".3f"), num(p.get("tau_rms_nm"), ".4f"),
                     num(p.get("passive_swing_rad"), ".3f"), num(p.get("std_ratio"), ".3f"), num(c.objective if p.get("e_rms_mm") is not None else None, ".3f"),
                     c.verdict or "ok"))
    widths = [max(len(x[i]) for x in [header, *rows]) for i in range(len(header))]
    for i, r in enumerate([header, *rows]):
        lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths)))
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append(f"(J = RMS + {MAX_WEIGHT:g} max [mm], means over seeds; swing: the largest over seeds; "
                 f"/std: RMS error over std's on the same tuning; * the chosen candidate)")
    if result.chosen is not None:
        keys = ", ".join(f"{k}={_fmt_param(v)}" for k, v in result.chosen.keys.items()) or "the study's own tuning"
        lines.append(f"chosen: candidate {result.chosen.id}: {keys}")
    lines.append("wrote " + ", ".join(str(p) for p in (tuned, fig, csv_path) if p is not None))
    if tuned is not None and result.chosen is not None:
        lines.append(f"run it: mbctl study {tuned} --ctrl std --ctrl {result.controller}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ info
@app.command()
def info(
    urdf: UrdfArgument,
    sidecar: SidecarOption = None,
    ts: TsOption("for the discrete model") = 0.001,
    as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
    find_equilibrium: FindEquilibriumOption = False,
):
    """Joints, passive springs, modes, zeros, and whether the arm is non-minimum phase."""
    import numpy as np

    from mbctl.linear import linearize
    from mbctl.robot import Robot

    _positive_option(ts, "--ts")
    with reported():
        robot = Robot.load(urdf, sidecar)
        lm = linearize(robot, ts=ts, find_equilibrium=find_equilibrium)
    modes = lm.modes()
    zeros = lm.zeros()
    channels = {
        f"{robot.joint_names[robot.actuated[i]]}->{robot.output_labels[j]}": lm.channel_zeros(i, j)
        for i in range(robot.n_in)
        for j in range(robot.n_out)
    }
    if as_json:
        typer.echo(json.dumps({
            "robot": str(robot.urdf_path),
            "joints": [
                {"name": name, "actuated": bool(robot.P[i].any()), "stiffness": robot.K[i, i],
                 "damping": robot.D[i, i], "armature": float(robot.model.armature[i]),
                 "sources": robot.sources.get(name, {})}
                for i, name in enumerate(robot.joint_names)
            ],
            "outputs": list(robot.output_labels),
            "q0": lm.q0.tolist(),
            "modes_hz": [m.freq_hz for m in modes],
            "damping_ratios": [m.damping_ratio for m in modes],
            "rigid_body_poles": lm.rigid_body_modes(),
            "zeros": [[z.real, z.imag] for z in zeros],
            "right_half_plane_zeros": [[z.real, z.imag] for z in _right_half_plane(zeros)],
            "channel_zeros": {k: [[z.real, z.imag] for z in v] for k, v in channels.items()},
            "non_minimum_phase": lm.non_minimum_phase(),
        }, indent=2))
        return
    lines = [f"{robot.urdf_path}  (sidecar {robot.sidecar.path})",
             f"  {robot.n} DOF, {robot.n_in} actuated, {robot.n - robot.n_in} passive; "
             f"outputs: {', '.join(robot.output_labels)}; q0 = {np.round(lm.q0, 6).tolist()} "
             f"{_coordinate_units(robot)}"]
    lines += [f"  note: {note}" for note in robot.notes] + [""]
    rows = [("joint", "kind", "stiffness", "damping", "armature", "effort limit")]
    for i, name in enumerate(robot.joint_names):
        act = bool(robot.P[i].any())
        src = robot.sources.get(name, {})
        effort = (f"{robot.model.effortLimit[i]:g} {robot.unit(i, 'effort')} ({src.get('effort', 'urdf')})"
                  if act else "-")
        rows.append((name, f"{'actuated' if act else 'passive'} {robot.joint_kinds[i]}",
                     f"{robot.K[i, i]:.4g} {robot.unit(i, 'stiffness')}",
                     f"{robot.D[i, i]:.4g} {robot.unit(i, 'damping')} ({src.get('damping', 'sidecar')})",
                     f"{robot.model.armature[i]:.4g} {robot.unit(i, 'armature')}", effort))
    widths = [max(len(row[c]) for row in rows) for c in range(len(rows[0]))]
    for row in rows:  # every column as wide as its longest entry: any joint name fits
        lines.append("  " + "  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    lines.append("  (stiffness and armature come from the sidecar; damping and effort from the URDF unless "
                 "the sidecar gives them)")
    lines.append("")
    lines.append(f"  rigid-body poles at 0: {lm.rigid_body_modes()}")
    unstable = [p for p in lm.poles() if p.real > 1e-9]
    lines.append(f"  open-loop unstable poles [rad/s]: {_fmt_complex(unstable) if unstable else 'none'}")
    for k, m in enumerate(modes, 1):
        lines.append(f"  mode {k}: {m.freq_hz:.4f} Hz, damping ratio {m.damping_ratio:.4f}")
    nmp = lm.non_minimum_phase()
    rhp = _right_half_plane(zeros)
    if robot.n_in == 1:  # one channel: its zeros are the transmission zeros
        for ch, z in channels.items():
            lines.append(f"  zeros {ch} [rad/s]: {_fmt_complex(z)}")
        lines.append(f"  non-minimum phase: {'yes' if nmp else 'no'}"
                     + (f" (right-half-plane zero {_fmt_complex(rhp)})" if nmp else ""))
    else:  # MIMO: the transmission zeros of u -> y decide the phase, not each channel's
        lines.append(f"  transmission zeros, all inputs -> all outputs [rad/s]: {_fmt_complex(zeros)}")
        lines.append(f"  non-minimum phase: {'yes' if nmp else 'no'} (right-half-plane transmission zeros: "
                     f"{_fmt_complex(rhp)})")
        lines.append("  zeros of each input alone to each output (a channel's own, which do not decide "
                     "the phase of the MIMO arm):")
        for ch, z in channels.items():
            lines.append(f"    {ch} [rad/s]: {_fmt_complex(z)}")
    typer.echo("\n".join(lines))


def _coordinate_units(robot) -> str:
    """"rad" when every coordinate is an angle, else the unit of each, "(m, rad)"."""
    units = [robot.unit(i, "q") for i in range(robot.n)]
    return units[0] if len(set(units)) == 1 else f"({', '.join(units)})"


def _right_half_plane(z) -> list:
    """The zeros in the open right half plane (the tolerance of LinearModel.non_minimum_phase)."""
    import numpy as np

    z = np.asarray(z)
    return [x for x in z if x.real > 1e-9 * max(1.0, np.abs(z).max(initial=1.0))]


def _fmt_complex(values) -> str:
    if len(values) == 0:
        return "none"
    out = []
    for z in values:
        out.append(f"{z.real:.4f}" if abs(z.imag) < 1e-9 else f"{z.real:.4f}{z.imag:+.4f}j")
    return ", ".join(out)


# ------------------------------------------------------------------------------ linearize
@app.command()
def linearize(
    urdf: UrdfArgument,
    ts: TsOption("of the zero-order hold") = 0.001,
    at: Annotated[
        Optional[str], typer.Option(help="Linearisation point q0, comma-separated [rad] [default: sidecar].")
    ] = None,
    find_equilibrium: Annotated[
        bool, typer.Option("--find-equilibrium", help="Solve the passive joints for balance at q0.")
    ] = False,
    sidecar: SidecarOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print every matrix as JSON (SI units).")] = False,
):
    """The linear model about an equilibrium (paper eq. 2-3): Me, De, Ke, Ac..Cd, poles, zeros."""
    import numpy as np

    from mbctl.linear import linearize as _linearize
    from mbctl.robot import Robot

    _positive_option(ts, "--ts")
    with reported():
        robot = Robot.load(urdf, sidecar)
        q0 = None if at is None else np.array(_parse_floats(at, "--at"))
        lm = _linearize(robot, q0, ts, find_equilibrium=find_equilibrium)
    poles = lm.poles()
    zeros = lm.zeros()
    if as_json:
        d = {k: getattr(lm, k).tolist() for k in ("Me", "De", "Ke", "P", "Ac", "Bc", "Cc", "Ad", "Bd", "Cd")}
        d["poles"] = [[p.real, p.imag] for p in poles]
        d["zeros"] = [[z.real, z.imag] for z in zeros]
        d["ts"] = lm.ts
        d["q0"] = lm.q0.tolist()
        d["u0"] = lm.u0.tolist()
        d["y0"] = lm.y0.tolist()
        d["joints"] = list(robot.joint_names)
        d["outputs"] = list(robot.output_labels)
        typer.echo(json.dumps(d, indent=2))
        return
    np.set_printoptions(precision=6, suppress=False, linewidth=110)
    typer.echo(f"{robot.urdf_path}: linearised at q0 = {lm.q0.tolist()} {_coordinate_units(robot)}, "
               f"ZOH at Ts = {lm.ts:g} s")
    typer.echo(f"  n = {lm.n}, n_in = {lm.n_in}, n_out = {lm.n_out}")
    if set(robot.joint_kinds) <= {"revolute"}:
        typer.echo(f"  Me [kg m^2] =\n{lm.Me}\n  De [N m s/rad] =\n{lm.De}\n  Ke [N m/rad] =\n{lm.Ke}")
        typer.echo(f"  Cc [m/rad] = {lm.Cc[:, :lm.n].tolist()}")
    else:  # a prismatic joint's row and column are in m and N: SI units by joint
        kinds = ", ".join(f"{name} {robot.unit(i, 'q')}" for i, name in enumerate(robot.joint_names))
        typer.echo(f"  (coordinates: {kinds}; each matrix entry in the SI units of its row and column)")
        typer.echo(f"  Me =\n{lm.Me}\n  De =\n{lm.De}\n  Ke =\n{lm.Ke}")
        typer.echo(f"  Cc [m per coordinate unit] = {lm.Cc[:, :lm.n].tolist()}")
    typer.echo(f"  poles [rad/s]: {_fmt_complex(poles)}")
    typer.echo(f"  zeros [rad/s]: {_fmt_complex(zeros)}")
    typer.echo("  (use --json for every matrix)")


def _exit_past_plugin_threads(code) -> None:
    """Exit now, with one warning, when threads that a plugin controller started still run:
    Python would wait for them at exit (for ever, for a thread that never ends)."""
    module = sys.modules.get("mbctl.simulate")
    left = module.plugin_threads() if module is not None else []
    if not left:
        return
    names = sorted({t.name for t in left})
    names = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    typer.echo(f"mbctl: warning: {len(left)} thread(s) that plugin controllers started still run ({names}); "
               "mbctl exits without waiting for them", err=True)
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.flush()
    status = code if isinstance(code, int) else (0 if code is None else 1)
    os._exit(status)


def run_app(argv: list[str]) -> None:
    """Run the command line on ``argv`` (without the program name).

    When ``argv`` names one command, only that command is built: typer inspects the
    signature of every command it holds at each start (about 12 ms for all eight, 3 ms
    for one). A typer app of one command is that command, so it runs on the rest of
    ``argv`` under the name ``mbctl <command>``, which is what its usage line and errors
    then say, as from the whole app. ``mbctl``, ``mbctl --help`` and an unknown command
    get the whole app, so that help and errors list every command."""
    chosen = []
    if argv and not argv[0].startswith("-"):
        chosen = [c for c in app.registered_commands if (c.name or c.callback.__name__.replace("_", "-")) == argv[0]]
    if len(chosen) != 1:
        app(args=argv, prog_name="mbctl")
        return
    import copy

    one = copy.copy(app)  # the same settings (a shallow copy: app itself is unchanged)
    one.registered_commands = chosen
    one(args=argv[1:], prog_name=f"mbctl {argv[0]}")


GC_THRESHOLD = 100_000  # net allocations between young-generation collections, in the mbctl process


def main() -> None:
    # A command allocates most of what it keeps at its start (the modules it imports, the
    # models, the buffers). With Python's default threshold (700) the cycle collector
    # walks those young objects about 115 times before they settle, a full collection
    # among them: 25-30 ms of a `mbctl study` process of 0.6 s (measured with
    # gc.callbacks; at 50 000, one collection of 18 ms is left; at 100 000, none).
    # Reference counting frees everything else at once, as before; reference cycles wait
    # for GC_THRESHOLD net allocations (a few tens of MB at most) instead of 700.
    import gc

    gc.set_threshold(GC_THRESHOLD, 20, 10)
    for stream in (sys.stdout, sys.stderr):  # a C/POSIX locale: print what ASCII lacks as \u escapes
        encoding = (getattr(stream, "encoding", "") or "").lower().replace("-", "")
        if encoding and encoding != "utf8":
            with contextlib.suppress(AttributeError, ValueError):
                stream.reconfigure(errors="backslashreplace")
    try:
        try:
            run_app(sys.argv[1:])
        except SystemExit as exc:
            _exit_past_plugin_threads(exc.code)
            raise
        _exit_past_plugin_threads(0)
    except MbctlError as exc:  # pragma: no cover - commands catch their own
        typer.echo(f"mbctl: error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:  # pragma: no cover - an interrupt outside a command's handler
        typer.echo("mbctl: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
