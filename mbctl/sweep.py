"""Parameter sweeps and Monte Carlo over a study, on Dask's distributed scheduler.

A sweep varies study keys ("section.key", as in study files) over a grid, or draws them
at random around their nominal value, and runs every chosen controller for every case.
plant.* keys change only the simulated arm, so the controller keeps the nominal model;
keys of the controller side (mpc, erd, bench2, estimator, reference, study.q0, and
sensors.encoder_ppr through the Kalman filter) change the controllers too. Each case is one Dask task:

- by default an embedded ``LocalCluster`` with one single-threaded worker process per core;
- ``scheduler="tcp://host:port"`` sends the same tasks to an existing cluster.

Each task carries the case's resolved study and the URDF and sidecar text, so workers on
other machines, with no shared file system, run it. Outcomes are per (case, controller):
a diverging loop comes back as ``status = "diverged"``, a controller that cannot be built
or run as ``"failed"`` with the error, and the other controllers of the case and the
other cases complete. Results are a tidy table: one row per case and controller, with the
parameters and every metric (NaN and infinities as empty values).
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl import simulate as closed_loop
from mbctl._localcluster import local_cluster
from mbctl.controllers import CONTROLLERS, plugin_of
from mbctl._util import atomic_write, tomllib
from mbctl.errors import ConfigError, MbctlError
from mbctl.robot import Robot
from mbctl.simulate import METRIC_KEYS, limited, stuck_call
from mbctl.simulate import stdout_to_stderr as _c_stdout_to_stderr
from mbctl.study import simulate
from mbctl.studyconfig import controller_side_key, study_from_dict
from mbctl.trajectories import make_trajectory

METRICS = (*METRIC_KEYS, "wall_s")
BATCH_MAX = 16  # cases per task at most (progress and load balance)


def batch_sizes(n_cases: int, n_workers: int, most: int = BATCH_MAX) -> list[int]:
    """Task sizes for ``n_cases`` cases on ``n_workers`` workers, in submission order:
    guided self-scheduling. Each task takes 1/(2 n_workers) of the cases still unassigned
    (at most ``most``, at least 1), so the first tasks are large (few tasks, and a worker
    reuses what consecutive cases share) and the last ones are single cases, which keeps
    the workers busy to the end: with equal batches, the worker that drew one batch more
    finishes a whole batch after the other."""
    sizes, left, share = [], n_cases, 2 * max(1, n_workers)
    while left > 0:
        size = max(1, min(most, -(-left // share)))
        sizes.append(size)
        left -= size
    return sizes


def parse_value(text: str):
    """A TOML value: '3' -> 3, '0.5' -> 0.5, 'true' -> True, '[0.04, 0.32]' -> [0.04, 0.32],
    '"kalman"' -> 'kalman'; text that is no TOML value stays a string ('kalman')."""
    stripped = text.strip()
    low = stripped.lower()
    if low in ("true", "false"):  # TOML is case-sensitive; accept True/False from shells too
        return low == "true"
    try:
        return tomllib.loads(f"v = {stripped}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    try:
        return float(stripped)  # 1E-3, .5, 5. and other spellings TOML does not take
    except ValueError:
        return stripped


def parse_vary(spec: str) -> tuple[str, list]:
    """'plant.payload_scale=0.8,1,1.2' -> ('plant.payload_scale', [0.8, 1, 1.2])."""
    key, sep, values = spec.partition("=")
    key = key.strip()
    parsed = [parse_value(v) for v in values.split(",") if v.strip()]
    if not sep or "." not in key or not parsed:
        raise ConfigError(f"--vary {spec!r}; expected section.key=V1,V2,... (at least one value), "
                          "e.g. plant.payload_scale=0.8,1,1.2")
    return key, parsed


def parse_perturb(spec: str) -> tuple[str, float]:
    """'plant.payload_scale=±20%' (or '=20%', '=0.2') -> ('plant.payload_scale', 0.2)."""
    key, sep, value = spec.partition("=")
    key = key.strip()
    text = value.strip().lstrip("±+").strip()
    try:
        frac = float(text[:-1]) / 100 if text.endswith("%") else float(text)
    except ValueError:
        frac = -1.0
    if not sep or "." not in key or not (0 <= frac < math.inf):
        raise ConfigError(f"--perturb {spec!r}; expected section.key=±PCT (a finite percentage), "
                          "e.g. plant.payload_scale=±20%")
    return key, frac


MAX_CASES = 2000  # a larger sweep runs only with --yes (confirm=True)
CALIBRATION_STEPS = 100  # control steps of the nominal study timed for a large sweep's estimate


def changes_controllers(key: str) -> bool:
    """Whether a sweep key changes the controllers (each case then builds its own): every
    key but plant.*, record.* and sensors.* other than sensors.encoder_ppr (as
    :func:`mbctl.studyconfig.controller_side_key`)."""
    section = key.partition(".")[0]
    return section not in ("plant", "record", "sensors") or key == "sensors.encoder_ppr"


def estimate_wall(config, controllers: list[str], n_cases: int, controller_side: bool,
                  n_workers: int | None) -> str:
    """The wall time of a sweep of ``n_cases`` cases, measured: the nominal study
    (``config``) is built and run for CALIBRATION_STEPS steps here, twice (the second run
    reuses what the first built, so it times the steps alone), each controller's step cost
    and the build time scaled to the sweep. ``controller_side``: the cases change the
    controllers (each case builds them; else each worker builds them once). Returns the
    estimate with its basis, e.g. "about 2.1 h on 2 workers (measured here: 0.2 ms a step
    of std, 0.9 s to build a case, load 3.1); ", or why there is none."""
    import dataclasses

    try:
        n_steps = max(1, round((config.duration or make_trajectory(config.reference).duration) / config.ts))
        short = dataclasses.replace(config, duration=min(n_steps, CALIBRATION_STEPS) * config.ts)
        steps = max(1, round(short.duration / config.ts))
        reuse: dict = {}
        t0 = time.perf_counter()
        with _c_stdout_to_stderr():
            simulate(short, controllers, reuse=reuse, on_analysis=lambda a: None)  # a case's pre-flight too
            build_s = time.perf_counter() - t0
            timed = simulate(short, controllers, reuse=reuse).results
        per_step = {name: res.metrics["wall_s"] / steps for name, res in timed.items()}
        build_s = max(0.0, build_s - sum(res.metrics["wall_s"] for res in timed.values()))
    except Exception as exc:  # noqa: BLE001 - an estimate only; the sweep's own checks come next
        return f"no time estimate (the nominal study did not run: {_error_text(exc)}); "
    workers = n_workers or 1
    builds = n_cases if controller_side else workers
    seconds = (n_cases * n_steps * sum(per_step.values()) + builds * build_s) / workers
    when = (f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min" if seconds >= 60
            else f"{seconds:.0f} s")
    on = f"{workers} workers" if n_workers else "one worker (more divide it)"
    costs = ", ".join(f"{v * 1e3:.2g} ms a step of {k}" for k, v in per_step.items())
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{n_cases * len(controllers)} runs of {n_steps} steps, about {when} on {on} (measured here on the "
            f"nominal study: {costs}, {build_s:.1f} s to build "
            f"{'a case' if controller_side else 'on each worker'}, at load {load:.1f}); ")


class NeedsConfirmation(ConfigError):
    """A plan larger than MAX_CASES, not confirmed."""


@dataclass
class SweepPlan:
    """The cases of a sweep: a list of {key: value} overrides of the study."""

    keys: list[str]  # every key a case sets (grid axes, then perturbed keys)
    cases: list[dict] = field(default_factory=list)
    grid_keys: list[str] = field(default_factory=list)  # the --vary axes only
    notes: list[str] = field(default_factory=list)  # what the plan changed of what was asked (rounding)


def plan_sweep(raw_study: dict, vary: list[tuple[str, list]], samples: int = 0,
               perturb: list[tuple[str, float]] | None = None, seed: int = 0, *, confirm: bool = False,
               estimate="") -> SweepPlan:
    """The grid of ``vary`` values; with ``samples`` > 0, that many Monte Carlo draws per
    grid point, each ``perturb`` key uniform in nominal * (1 ± fraction) (an integer key
    rounded to the nearest integer, said in ``notes``). A key given twice, ``samples``
    without ``perturb`` (identical cases) and more than MAX_CASES cases without
    ``confirm`` are errors; ``estimate`` (a text, or a function of the case count called
    only then: :func:`estimate_wall`) is added to the last ("about 3 h ...; ")."""
    perturb = perturb or []
    for option, pairs in (("--vary", vary), ("--perturb", perturb)):
        seen: set = set()
        for key, _ in pairs:
            if key in seen:
                raise ConfigError(f"{option} {key} is given twice; give each key once"
                                  + (f", with all its values ({key}=V1,V2,...)" if option == "--vary" else ""))
            seen.add(key)
    for key, values in vary:
        seen_values: list = []
        for v in values:
            if any(v == w and isinstance(v, bool) == isinstance(w, bool) for w in seen_values):  # 1 and 1.0 too
                raise ConfigError(f"--vary {key}: the value {v!r} is given twice (two identical cases); "
                                  "give each value once")
            seen_values.append(v)
    keys = [k for k, _ in vary] + [k for k, _ in perturb if k not in dict(vary)]
    if samples < 0:
        raise ConfigError(f"--samples {samples}; expected >= 0")
    if perturb and samples == 0:
        raise ConfigError("--perturb needs --samples N (the number of Monte Carlo draws)")
    if samples and not perturb:
        raise ConfigError(f"--samples {samples} without --perturb would run {samples} identical cases; "
                          "give --perturb section.key=±PCT")
    n_cases = math.prod(len(vals) for _, vals in vary) * max(1, samples)
    if n_cases > MAX_CASES and not confirm:
        text = estimate(n_cases) if callable(estimate) else estimate
        raise NeedsConfirmation(
            f"the sweep has {n_cases} cases (more than {MAX_CASES}); {text or ''}add --yes to run it")
    grid = list(itertools.product(*[vals for _, vals in vary])) if vary else [()]
    rng = np.random.default_rng(seed)
    integer_keys: set = set()
    cases = []
    for point in grid:
        base = dict(zip([k for k, _ in vary], point))
        if not samples:
            cases.append(base)
            continue
        nominal = study_from_dict(raw_study, None, base).to_dict()  # every key, as study files spell it
        for _ in range(samples):
            case = dict(base)
            for key, frac in perturb:
                section, _, name = key.partition(".")
                table = nominal.get(section)
                if not isinstance(table, dict) or name not in table:
                    known = (f"{section} has {', '.join(table)}" if isinstance(table, dict)
                             else f"the sections are {', '.join(nominal)}")
                    raise ConfigError(f"--perturb {key}: no such study key ({known})")
                value = table[name]
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    raise ConfigError(f"--perturb {key} = {value!r}: not a number; only a numeric key can be "
                                      "perturbed (give its values with --vary)")
                drawn = float(value) * (1.0 + rng.uniform(-frac, frac))
                if isinstance(value, int):  # an integer key (mpc.Np): the nearest integer
                    integer_keys.add(key)
                    drawn = int(round(drawn))
                case[key] = drawn
            cases.append(case)
    notes = [f"--perturb {key}: an integer key, each draw rounded to the nearest integer" for key in
             sorted(integer_keys)]
    # Validate every case now: a bad key fails before any work is sent out.
    for i, case in enumerate(cases):
        try:
            study_from_dict(raw_study, None, case)
        except ConfigError as exc:
            if not perturb:
                raise
            drawn = ", ".join(f"{k}={case[k]:.6g}" for k, _ in perturb)
            raise ConfigError(f"{exc} (case {i}, drawn by --perturb: {drawn}; a smaller percentage keeps the "
                              "draws valid)") from None
    return SweepPlan(keys=keys, cases=cases, grid_keys=[k for k, _ in vary], notes=notes)


def case_configs(raw_study: dict, source: str, plan: SweepPlan):
    """The resolved study of every case, each carrying its URDF and sidecar text, so a
    worker needs no file of this machine. Robots are checked (and read) once each."""
    import dataclasses

    path = Path(source) if source else None
    texts: dict = {}
    configs = []
    for case in plan.cases:
        config = study_from_dict(raw_study, path, case)
        key = (config.robot, config.sidecar)
        if key not in texts:
            robot = Robot.load(config.robot, config.sidecar)  # one-line errors, before any work
            texts[key] = (robot.urdf_path.read_text(), robot.sidecar.path.read_text())
        urdf_text, sidecar_text = texts[key]
        configs.append(dataclasses.replace(config, robot_text=urdf_text, sidecar_text=sidecar_text))
    return configs


def _error_text(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, MbctlError) else f"{type(exc).__name__}: {exc}"


def _task_error_text(exc: BaseException) -> str:
    """One line for a task that died before or outside :func:`run_case`."""
    last = getattr(exc, "last_worker", None)  # distributed's KilledWorker
    if last is not None:
        where = getattr(last, "address", None) or str(last)
        tries = getattr(exc, "allowed_failures", None)
        return (f"the Dask worker {where} died running this case"
                + (f" (tried on {tries + 1} workers, each died)" if isinstance(tries, int) else ""))
    text = _error_text(exc)
    if "deserializ" in text.lower():
        return ("a worker could not load the task: the workers need the same mbctl and the same "
                "controller plugins as this process (installed before the workers started)")
    return " ".join(text.split())


def run_case(config, case_id: int, overrides: dict, controllers: list[str], *, state: dict | None = None,
             reuse: dict | None = None) -> list[dict]:
    """One case on a worker: a row per controller, each with its own outcome. Never raises.

    ``config`` is the case's resolved :class:`~mbctl.study.StudyConfig` with its robot text.
    A controller that cannot be built or run fails alone: the others keep their metrics.
    Output that C libraries print on the process's stdout (LAPACK's "On entry to ...")
    goes to stderr, so the client's stdout stays clean when workers share it.
    ``state`` (optional) is filled as the case runs (see :func:`_case_rows`); ``reuse``
    is what consecutive cases share (default: this thread's)."""
    state = _new_state() if state is None else state
    with _c_stdout_to_stderr():
        _run_case(config, controllers, state, _reuse_cache() if reuse is None else reuse)
    return _case_rows(state, case_id, overrides, controllers)


def _new_state() -> dict:
    """What a case has so far: results (name -> RunResult), errors (name -> text), the
    pre-flight analysis, and when it started."""
    return {"results": {}, "errors": {}, "analysis": [], "t0": time.perf_counter()}


def run_case_watched(config, case_id: int, overrides: dict, controllers: list[str],
                     limit_s: float | None = None) -> tuple[list[dict], bool]:
    """:func:`run_case` in a helper thread that this one watches (a Dask worker's task
    with plugin controllers): a plugin call blocked outside Python past its limit, which
    the watchdog cannot stop (:func:`mbctl.simulate.stuck_call`), is that controller's
    failed outcome; its thread is abandoned, the controllers after it run in a new one.
    Returns (rows, whether a thread was abandoned: the worker is to be restarted)."""
    state, names, abandoned = _new_state(), list(controllers), False
    reuse = _reuse_cache()
    limit = limit_s or None
    while names:
        done = threading.Event()

        def target(names=names, reuse=reuse):
            try:
                with limited(limit) if limit else contextlib.nullcontext():
                    run_case(config, case_id, overrides, names, state=state, reuse=reuse)
            finally:
                done.set()

        thread = threading.Thread(target=target, name=f"mbctl-case-{case_id}", daemon=True)
        thread.start()
        why = None
        while not done.wait(0.1):
            why = stuck_call(thread.ident)
            if why:
                break
        if why is None:
            break
        # the thread is stuck in a plugin: given up (it dies with the worker's restart)
        abandoned = True
        current = next((n for n in names if plugin_of(n) and why.startswith(f"{plugin_of(n)}:")), None) or \
            next((n for n in names if n not in state["results"]), None)  # the plugin the stuck call is of
        if current is None:
            break
        state["errors"][current] = (f"{why}; its thread was abandoned and the Dask worker {_worker_address()} "
                                    "is restarted")
        names = [n for n in names if n not in state["results"] and n != current]
        state = {**state, "results": dict(state["results"]), "errors": dict(state["errors"])}
        reuse = _REUSE.cache = {}  # the stuck controller may be in it
    return _case_rows(state, case_id, overrides, controllers), abandoned


_REUSE = threading.local()  # per worker thread: what cases of the same controller side share
REUSE_KEYS = 4  # controller sides kept per thread (least recently used dropped)


def _reuse_cache() -> dict:
    """This thread's ``simulate(reuse=)`` dict, trimmed to the REUSE_KEYS last used keys."""
    cache = getattr(_REUSE, "cache", None)
    if cache is None:
        cache = _REUSE.cache = {}
    while len(cache) > REUSE_KEYS:
        cache.pop(next(iter(cache)))
    return cache


RESTART = "_restart_worker"  # a row key: the worker that ran it is to be restarted


def run_cases(batch: list, controllers: list[str], limit_s: float | None = None) -> list[dict]:
    """Several cases in one task: ``batch`` is [(config, case_id, overrides), ...]; the
    rows of every case, each case with its own outcomes (see :func:`run_case`).

    With plugin controllers, off the main thread (a Dask worker), each case runs watched
    (:func:`run_case_watched`; ``limit_s``: the time a plugin step may take, the sweeping
    process's PLUGIN_STEP_LIMIT_S); a case whose plugin had to be abandoned marks its rows
    with RESTART (the worker's address) for the client to restart that worker."""
    missing = [c for c in controllers if c not in CONTROLLERS]
    present = [c for c in controllers if c not in missing]
    watch = any(plugin_of(c) for c in present) and threading.current_thread() is not threading.main_thread()
    why = {}
    if missing:  # a plugin installed where the sweep started, not on this worker: its rows fail
        where = _worker_address()
        for name in missing:
            broken = CONTROLLERS.broken.get(name)
            why[name] = (f"controller {name!r} is not installed on the Dask worker {where}: install its plugin "
                         "there (as where the sweep started) and restart the worker"
                         + (f" (there, {broken})" if broken else ""))
    rows, restart = [], False
    for config, case_id, overrides in batch:
        if not present:
            case_rows = []
        elif watch:
            case_rows, abandoned = run_case_watched(config, case_id, overrides, present, limit_s)
            restart = restart or abandoned
        else:
            case_rows = run_case(config, case_id, overrides, present)
        done = {r["controller"]: r for r in case_rows}
        for name in controllers:
            rows.append(done.get(name) or {"case": case_id, **overrides, "controller": name, "status": "failed",
                                           "error": why.get(name, "no result"), **dict.fromkeys(METRICS)})
    if restart:
        for row in rows:
            row[RESTART] = _worker_address()
    return rows


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # noqa: BLE001 - not on a Dask worker
        return "(this process)"


def _run_case(config, controllers, state: dict, reuse: dict) -> None:
    results, errors, analysis = state["results"], state["errors"], state["analysis"]

    def keep(name, res, _plant):
        results[name] = res

    with contextlib.suppress(Exception):  # most recently used last (a bad config fails below)
        key = controller_side_key(config)
        if key in reuse:
            reuse[key] = reuse.pop(key)
    try:
        simulate(config, controllers, on_result=keep, on_analysis=None if analysis else analysis.append,
                 reuse=reuse)
    except BaseException as exc:  # noqa: BLE001 - a failing case must not take the sweep down
        if isinstance(exc, KeyboardInterrupt):
            raise
        rest = [c for c in controllers if c not in results]
        if len(rest) == 1:
            errors[rest[0]] = _error_text(exc)
        else:  # which controller failed? run the rest one by one, each with its own outcome
            for name in rest:
                try:
                    simulate(config, [name], on_result=keep)
                except Exception as exc_one:  # noqa: BLE001
                    errors[name] = _error_text(exc_one)


def _case_rows(state: dict, case_id: int, overrides: dict, controllers: list[str]) -> list[dict]:
    """A row per controller from what the case has (:func:`_new_state`)."""
    results, errors, analysis = state["results"], state["errors"], state["analysis"]
    base = {"case": case_id, **overrides}
    base["case_wall_s"] = time.perf_counter() - state["t0"]  # the whole case on its worker: set-up and every run
    base["worker"] = _worker_address()
    base["worker_peak_rss_mb"] = peak_rss_mb()  # the worker process's peak memory so far
    a = analysis[0] if analysis else None  # the case's pre-flight closed-loop analysis
    base["stable"] = None if a is None else a.status == "stable"  # marginal is not stable
    base["growth_rate_per_s"] = None if a is None else _finite_or_none(a.growth_rate_per_s)
    rows = []
    for name in controllers:
        if name in results:
            m = results[name].metrics
            row = {**base, "controller": name, "status": m.get("status", "ok"), "error": m.get("message", "")}
            row.update({k: _finite_or_none(m.get(k)) for k in METRICS})
        else:
            row = {**base, "controller": name, "status": "failed", "error": errors.get(name, "no result"),
                   **dict.fromkeys(METRICS)}
        rows.append(row)
    return rows


def peak_rss_mb() -> float | None:
    """This process's peak resident memory [MB]: VmHWM of /proc/self/status on Linux (the
    process's own; ``ru_maxrss`` keeps the high-water mark of the process a worker was
    exec'd from), else ``resource.getrusage``; None where neither exists."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0
    except (ImportError, OSError):
        return None


def strict_json(rows) -> str:
    """JSON that any parser reads: NaN and infinities (anywhere) become null."""
    import json

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return _finite_or_none(v)

    return json.dumps(clean(rows), indent=2, allow_nan=False)


def _finite_or_none(value):
    """Metrics as plain numbers; NaN and infinities become None (null in JSON, empty in CSV)."""
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


@dataclass
class SweepResult:
    rows: list[dict]
    keys: list[str]
    controllers: list[str]
    wall_s: float
    workers: int
    grid_keys: list[str] = field(default_factory=list)
    csv_path: Path | None = None
    figure_path: Path | None = None

    @property
    def failed(self) -> list[dict]:
        """The (case, controller) rows that did not end "ok" (failed or diverged)."""
        return [row for row in self.rows if row["status"] != "ok"]

    def worker_memory(self) -> dict[str, float]:
        """Worker -> its process's peak resident memory [MB] over the cases it ran."""
        return worker_memory(self.rows)

    def case_walls(self) -> list[float]:
        """The wall time of each case on its worker [s] (set-up and every controller)."""
        return case_walls(self.rows)


def worker_memory(rows) -> dict[str, float]:
    peaks: dict[str, float] = {}
    for row in rows:
        mb, who = row.get("worker_peak_rss_mb"), row.get("worker")
        if who and isinstance(mb, (int, float)):
            peaks[who] = max(peaks.get(who, 0.0), float(mb))
    return dict(sorted(peaks.items()))


def case_walls(rows) -> list[float]:
    walls = {}
    for row in rows:
        w = row.get("case_wall_s")
        if isinstance(w, (int, float)):
            walls[row["case"]] = float(w)
    return [walls[c] for c in sorted(walls)]


SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx", "inproc")


def check_scheduler(address: str, timeout: float = 5.0) -> str:
    """A one-line error, within about ``timeout`` seconds, for an address that is no Dask
    scheduler: an unknown scheme, nothing listening, or a server that does not speak
    Dask's protocol (an HTTP port, a proxy). Returns the address with its scheme."""
    import socket
    import struct

    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in SCHEDULER_SCHEMES:
        raise ConfigError(f"--scheduler {address}: unknown scheme {scheme!r}; expected "
                          f"tcp://HOST:PORT (or {', '.join(s + '://' for s in SCHEDULER_SCHEMES[1:])})")
    if scheme != "tcp":
        return f"{scheme}://{rest}"
    host, colon, port = rest.rpartition(":")
    host = host.strip("[]")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--scheduler {address}: expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    deadline = time.monotonic() + timeout

    def read(sock, n: int) -> bytes:
        data = b""
        while len(data) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise socket.timeout
            sock.settimeout(left)
            chunk = sock.recv(min(n - len(data), 65536))
            if not chunk:
                break
            data += chunk
        return data

    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as sock:
            # A Dask scheduler speaks first: its handshake is the 8-byte length of a small
            # message, then the message. An HTTP server waits for a request; a proxy sends
            # text; a stalled server sends part of it: all within the one deadline.
            head = read(sock, 8)
            size = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
            if 0 < size < 1 << 24 and len(read(sock, size)) < size:
                size = 0
    except socket.timeout:
        raise ConfigError(f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s "
                          "(nothing there, or not a Dask scheduler)") from None
    except OSError as exc:
        raise ConfigError(f"--scheduler {address}: cannot reach a Dask scheduler "
                          f"({exc.strerror or exc})") from None
    if not 0 < size < 1 << 24:
        raise ConfigError(f"--scheduler {address}: the server there is not a Dask scheduler "
                          "(start one with `dask scheduler`)")
    return f"tcp://{rest}"


FROZEN_MIN_S = 30.0  # a worker silent this long (or 3 --timeout, if longer) is removed [s]


class _FrozenWorkers:
    """Workers that stopped answering the scheduler (no heartbeat: a process stopped with
    SIGSTOP, or a plugin's step holding the interpreter in C code).
    Dask itself would wait its worker-ttl (5 min) for each; a worker whose ``last_seen``
    has not moved for FROZEN_MIN_S (or 3 ``timeout``) of this process's clock is removed
    from the scheduler, and Dask runs its cases on the other workers (a case that freezes
    every worker it runs on fails, naming the last one)."""

    def __init__(self, client, timeout: float):
        self.client, self.timeout = client, timeout
        self.after = max(FROZEN_MIN_S, 3 * timeout)
        self.last: dict = {}  # address -> (last_seen as the scheduler says, when it last moved here)
        self.removed: set = set()
        self.next = 0.0

    def check(self, now: float) -> None:
        if now < self.next:
            return
        self.next = now + max(POLL_S, self.after / 10)
        try:  # a bounded question (the scheduler answered the one before it)
            info = self.client.sync(self.client._update_scheduler_info, n_workers=-1, callback_timeout=self.timeout)
        except Exception:  # noqa: BLE001 - the next poll's own question names a lost scheduler
            return
        try:
            workers = dict(info["workers"])  # a SchedulerInfo (a mapping)
        except (KeyError, TypeError):
            return
        for address, w in workers.items():
            seen = w.get("last_seen")
            old = self.last.get(address)
            if old is None or old[0] != seen:
                self.last[address] = (seen, now)
            elif now - old[1] > self.after and address not in self.removed:
                self.removed.add(address)
                self._remove(address)
        for address in [a for a in self.last if a not in workers]:
            del self.last[address]

    def _remove(self, address: str) -> None:
        async def remove(address, dask_scheduler=None):  # runs on the scheduler (pickled by value)
            import inspect

            out = dask_scheduler.remove_worker(address, stimulus_id="mbctl-frozen-worker", close=True)
            return await out if inspect.isawaitable(out) else out

        threading.Thread(target=lambda: self._quietly(remove, address), daemon=True,
                         name="mbctl-dask-remove").start()

    def _quietly(self, fn, address) -> None:
        with contextlib.suppress(Exception):
            self.client.run_on_scheduler(fn, address)


def _restart_quietly(client, address: str, timeout: float) -> None:
    with contextlib.suppress(Exception):
        client.restart_workers([address], timeout=max(timeout, 30.0), raise_for_error=False)


def _close_quietly(client) -> None:
    with contextlib.suppress(Exception):
        client.close(timeout=5)


def _quiet_dask_logs() -> None:
    """Dask logs connection trouble and shutdown races with tracebacks; mbctl reports the
    errors itself, in one line."""
    import logging

    roots = ("distributed", "tornado", "asyncio", "dask")
    names = [n for n in list(logging.root.manager.loggerDict) if n.split(".")[0] in roots]
    for name in (*roots, *names):
        logging.getLogger(name).setLevel(logging.CRITICAL + 10)  # above CRITICAL: nothing


class SchedulerLost(MbctlError):
    """The Dask scheduler went away in the middle of a sweep; ``rows`` are the outcomes of
    the ``done`` cases (of ``total``) that had finished."""

    def __init__(self, address: str, rows: list, done: int, total: int):
        super().__init__(f"the scheduler at {address} went away; {done} of {total} cases done")
        self.address, self.rows, self.done, self.total = address, rows, done, total


POLL_S = 1.0  # how often the wait asks the scheduler for its workers [s]


def _connect(Client, address: str, timeout: float, where: str):
    """``Client(address)`` within ``timeout`` s (plus a grace of 5 s), whatever the server
    does: the connection runs in a daemon thread, and a handshake that never completes
    (a server that answers the first message and stalls) is one line, not a hang."""
    out: dict = {}

    def connect():
        try:
            out["client"] = Client(address, timeout=f"{timeout:g}s")
        except BaseException as exc:  # noqa: BLE001 - OSError, TimeoutError, a bad handshake, ...
            out["error"] = exc

    thread = threading.Thread(target=connect, name="mbctl-dask-connect", daemon=True)
    thread.start()
    thread.join(timeout + 5.0)
    if thread.is_alive():
        raise ConfigError(f"{where}: the Dask handshake did not complete within {timeout:g} s "
                          "(not a Dask scheduler, or a stalled one)")
    if "error" in out:
        raise ConfigError(f"{where}: cannot reach a Dask scheduler ({_error_text(out['error'])})")
    return out["client"]


def _workers_of(client, timeout: float) -> dict:
    """The scheduler's workers (address -> threads), within ``timeout`` s; raises when the
    scheduler does not answer."""
    return client.nthreads(callback_timeout=timeout)


def run_sweep(raw_study: dict, source: str, plan: SweepPlan, controllers: list[str], *,
              scheduler: str | None = None, workers: int | None = None, progress=None,
              configs: list | None = None, timeout: float = 10.0, on_rows=None) -> SweepResult:
    """Run every case of ``plan`` for every controller on Dask; see the module docstring.

    timeout: how long to wait for the scheduler [s]: the Dask client's connection
        timeout; the handshake probe of an external ``scheduler`` (:func:`check_scheduler`)
        must complete within it, and so must every later question to the scheduler.

    ``configs`` are the cases' resolved studies (:func:`case_configs`), built here if not
    given; each task carries its study and robot text, nothing is read on the workers.

    on_rows(rows, cases_done, cases_total): called as each task finishes, with its rows
    (:class:`SweepWriter` keeps them on disk). A scheduler that goes away, or stops
    answering for ``timeout`` s, raises :class:`SchedulerLost` with the rows so far; a
    cluster left without workers for ``timeout`` s fails the cases left, naming the
    workers that went away (Dask itself retries a lost worker's cases on the others)."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}; expected >= 1")
    if not (math.isfinite(timeout) and timeout > 0):
        raise ConfigError(f"--timeout {timeout:g} s; expected a finite number > 0")
    if configs is None:
        configs = case_configs(raw_study, source, plan)
    t0 = time.perf_counter()
    if scheduler:
        scheduler = check_scheduler(scheduler, timeout)
    from dask.distributed import Client, as_completed

    _quiet_dask_logs()  # after the import: distributed sets its loggers' levels when imported

    with contextlib.ExitStack() as stack:
        if scheduler:
            address = scheduler
        else:
            address = stack.enter_context(local_cluster(workers or os.cpu_count() or 1))
        where = f"--scheduler {address}" if scheduler else f"the local Dask cluster at {address}"
        client = _connect(Client, address, timeout, where)
        stack.callback(_close_quietly, client)
        if not scheduler:
            client.wait_for_workers(workers or os.cpu_count() or 1, timeout=60)
        n_workers, until = 0, time.monotonic() + timeout
        while not n_workers:  # an external cluster's workers may still be starting
            try:
                n_workers = len(_workers_of(client, timeout))
            except Exception as exc:  # noqa: BLE001 - it answered the handshake, then nothing
                raise ConfigError(f"{address}: the Dask scheduler did not answer within {timeout:g} s "
                                  f"({_error_text(exc)})") from None
            if not n_workers:
                if time.monotonic() > until:
                    raise ConfigError(f"--scheduler {address}: no Dask worker joined within {timeout:g} s; "
                                      f"start one (`dask worker {address}`) or raise --timeout")
                time.sleep(0.2)
        # Cases go out in batches (fewer tasks for the scheduler, and a worker reuses what
        # consecutive cases of the same controller side share) that shrink towards the
        # end, so that the workers finish together (batch_sizes).
        items = [(cfg, i, case) for i, (cfg, case) in enumerate(zip(configs, plan.cases))]
        limit = closed_loop.PLUGIN_STEP_LIMIT_S  # this process's, sent with every task
        futures, j = {}, 0
        for size in batch_sizes(len(items), n_workers):
            batch = items[j : j + size]
            futures[client.submit(run_cases, batch, controllers, limit, pure=False)] = [it[1] for it in batch]
            j += size
        rows = []
        done = 0
        pending = as_completed(futures)
        where = address if scheduler else f"the local Dask cluster ({address})"
        seen = set(_workers_of(client, timeout))
        next_poll = time.monotonic() + POLL_S
        alone_since = None  # since when no worker is left

        finished: set = set()

        restarted: set = set()

        def restart(address) -> None:
            """A worker whose task had to abandon a thread stuck in a plugin: restarted
            (by its nanny; one without a nanny is shut down), in the background."""
            if address in restarted:
                return
            restarted.add(address)
            threading.Thread(target=lambda: _restart_quietly(client, address, timeout), daemon=True,
                             name="mbctl-dask-restart").start()

        def finish(fut, fut_rows) -> None:
            nonlocal done
            for row in fut_rows:
                address = row.pop(RESTART, None)
                if address:
                    restart(address)
            finished.add(fut)
            rows.extend(fut_rows)
            done += len(futures[fut])
            if on_rows is not None:
                on_rows(fut_rows, done, len(items))
            if progress is not None:
                progress(done, len(items))

        def failed_rows(fut, text):
            return [{"case": i, **plan.cases[i], "controller": c, "status": "failed", "error": text}
                    for i in futures[fut] for c in controllers]

        frozen = _FrozenWorkers(client, timeout)
        lost: dict = {}  # future -> why its result could not be fetched

        def no_worker_text(alone_s) -> str:
            gone = ", ".join(sorted(seen)) or "none had joined"
            since = "" if alone_s is None else f" for {alone_s:.0f} s"
            return (f"no Dask worker left at {where}{since} (the workers that went away: {gone}); "
                    "start workers, or rerun the cases that failed")

        while not pending.is_empty():
            # polled, so that a Ctrl-C stops the wait at once (a blocking wait defers it),
            # and so that every wait has a deadline: a scheduler that stops answering, or a
            # cluster left without workers, ends the wait (the cases finished are kept)
            batch = pending.next_batch(block=False)
            if batch:
                for fut in batch:
                    try:
                        fut_rows = fut.result(timeout=timeout)
                    except KeyboardInterrupt:
                        raise
                    except BaseException as exc:  # noqa: BLE001 - the task died (a worker lost, cancelled, ...)
                        if fut.status == "cancelled" or client.status not in ("running", "newly-created"):
                            raise SchedulerLost(where, rows, done, len(items)) from None
                        if isinstance(exc, TimeoutError):
                            # the case finished, but its result sat on a worker that went away
                            # (fetching it timed out): named below, with the workers left or not
                            lost[fut] = " ".join(_error_text(exc).split())
                            continue
                        fut_rows = failed_rows(fut, _task_error_text(exc))
                    finish(fut, fut_rows)
                continue
            time.sleep(0.05)
            now = time.monotonic()
            if now < next_poll:
                continue
            next_poll = now + POLL_S
            try:
                workers = _workers_of(client, timeout)
            except KeyboardInterrupt:
                raise
            except BaseException:  # noqa: BLE001 - no answer within the timeout, a closed comm, ...
                raise SchedulerLost(where, rows, done, len(items)) from None
            if workers:
                seen |= set(workers)
                alone_since = None
                frozen.check(now)
                continue
            alone_since = alone_since or now
            if now - alone_since < max(timeout, 2 * POLL_S):
                continue
            # no worker for the timeout: the cases left fail, naming the workers that went away
            left = [f for f in futures if f not in finished]
            with contextlib.suppress(Exception):
                client.cancel(left)
            for fut in left:
                finish(fut, failed_rows(fut, no_worker_text(now - alone_since)))
            break
        if any(f not in finished for f in lost):
            # results lost with their workers, after the last case had ended
            try:
                alive = bool(_workers_of(client, timeout))
            except BaseException:  # noqa: BLE001 - the scheduler gone too
                alive = False
            for fut, why in lost.items():
                if fut not in finished:
                    finish(fut, failed_rows(fut, f"its result was lost with its Dask worker ({why}); rerun the case"
                                            if alive else no_worker_text(None)))
    rows.sort(key=lambda r: (r["case"], controllers.index(r["controller"])))
    return SweepResult(rows, plan.keys, controllers, time.perf_counter() - t0, n_workers, plan.grid_keys)


def csv_columns(keys) -> list[str]:
    return ["case", *keys, "controller", "status", "stable", "growth_rate_per_s", *METRICS, "case_wall_s", "worker",
            "worker_peak_rss_mb", "error"]


def _csv_cell(value):
    return "" if value is None else value


def write_csv(result: SweepResult, path: Path) -> Path:
    columns = csv_columns(result.keys)
    tmp = path.with_name(f".{path.name}.part")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in result.rows:
            writer.writerow({c: _csv_cell(row.get(c)) for c in columns})
    os.replace(tmp, path)
    result.csv_path = path
    return path


class SweepWriter:
    """A sweep's run directory while it runs (a :class:`mbctl.rundir.RunDirectory` staging
    directory): sweep.csv gets the rows of each case as it finishes (flushed, so a sweep
    killed after 8 of 16 cases leaves 8 cases' rows), and sweep.json, the marker of a sweep
    run, says how many cases are done and whether the sweep is complete."""

    def __init__(self, directory: Path, plan: SweepPlan, controllers: list[str], source: str = ""):
        self.directory = Path(directory)
        self.columns = csv_columns(plan.keys)
        self.rows: list[dict] = []
        self.meta = {"kind": "sweep", "complete": False, "cases": len(plan.cases), "cases_done": 0,
                     "controllers": list(controllers), "keys": list(plan.keys), "grid_keys": list(plan.grid_keys),
                     "source": source}
        self._fh = open(self.directory / "sweep.csv", "w", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=self.columns, extrasaction="ignore")
        self._csv.writeheader()
        self._fh.flush()
        self._marker()

    def _marker(self) -> None:
        text = strict_json(self.meta)
        atomic_write(self.directory / "sweep.json", lambda p: p.write_text(text))

    def add(self, rows: list[dict], done: int, total: int) -> None:
        """The rows of finished cases (``done`` of ``total`` cases now)."""
        for row in rows:
            self._csv.writerow({c: _csv_cell(_finite_or_none(row.get(c))) for c in self.columns})
        self._fh.flush()
        self.rows.extend(rows)
        self.meta["cases_done"] = done
        self._marker()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def stop(self, controllers: list[str]) -> int:
        """An unfinished sweep: sweep.csv rewritten in case order; the number of cases done."""
        self.close()
        order = {c: i for i, c in enumerate(controllers)}
        self.rows.sort(key=lambda r: (r["case"], order.get(r["controller"], 0)))
        result = SweepResult(self.rows, self.meta["keys"], controllers, 0.0, 0, self.meta["grid_keys"])
        write_csv(result, self.directory / "sweep.csv")
        self._marker()
        return self.meta["cases_done"]

    def finish(self, result: SweepResult) -> Path:
        """The complete sweep: sweep.csv in case order, and the marker says complete."""
        self.close()
        path = write_csv(result, self.directory / "sweep.csv")
        walls = result.case_walls()
        self.meta.update(complete=True, cases_done=self.meta["cases"], workers=result.workers,
                         wall_s=result.wall_s, case_wall_s_mean=float(np.mean(walls)) if walls else None,
                         worker_peak_rss_mb=result.worker_memory())
        self._marker()
        return path


def summarize(result: SweepResult, metric: str = "e_rms_mm") -> list[tuple]:
    """(grid values, controller, n ok, mean, min, max) of ``metric`` per grid point (the
    Monte Carlo draws of a grid point are pooled)."""
    groups: dict = {}
    vary_keys = list(result.grid_keys)
    for row in result.rows:
        key = (tuple(row.get(k) for k in vary_keys), row["controller"])
        groups.setdefault(key, []).append(row)
    out = []
    for (params, ctrl), rows in groups.items():
        vals = [r[metric] for r in rows if r["status"] == "ok" and r.get(metric) is not None]
        if vals:
            out.append((params, ctrl, len(vals), float(np.mean(vals)), float(np.min(vals)), float(np.max(vals))))
        else:
            out.append((params, ctrl, 0, math.nan, math.nan, math.nan))
    return out


def plot_sweep(result: SweepResult, path: Path, metrics=("e_max_mm", "e_rms_mm", "tau_rms_nm"),
               effort: str = "N m") -> Path | None:
    """Each metric against the first varied key, one line per controller (Monte Carlo
    draws are shown as points). ``effort``: the inputs' unit (N m, or N for a prismatic
    joint's force) that the torque metrics are in."""
    if not result.keys:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    key = result.keys[0]
    values = [r.get(key) for r in result.rows]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    categories = list(dict.fromkeys(str(v) for v in values))  # first-seen order

    def xpos(v) -> float:
        return float(v) if numeric else float(categories.index(str(v)))

    fig = Figure(figsize=(10, 3.2 * len(metrics)), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(metrics), 1, sharex=True, squeeze=False)[:, 0]
    for ax, metric in zip(axes, metrics):
        for ctrl in result.controllers:
            rows = [r for r in result.rows if r["controller"] == ctrl and r["status"] == "ok"]
            xs = np.array([xpos(r[key]) for r in rows])
            ys = np.array([float(r[metric]) for r in rows])
            if xs.size == 0:
                continue
            order = np.argsort(xs, kind="stable")
            ux = np.unique(xs)
            means = [ys[xs == u].mean() for u in ux]
            (line,) = ax.plot(ux, means, marker="o", label=ctrl)
            if ux.size < xs.size:
                ax.plot(xs[order], ys[order], ".", alpha=0.35, color=line.get_color())
        ax.set_ylabel(metric.replace("_mm", " [mm]").replace("_nm", f" [{effort}]"))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # no line when every case failed
            ax.legend()
    axes[-1].set_xlabel(key)
    if not numeric:
        axes[-1].set_xticks(range(len(categories)), categories)
    axes[0].set_title(f"sweep over {key} ({len(result.rows)} rows, {result.workers} workers)")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.part.png")
    fig.savefig(tmp)
    os.replace(tmp, path)
    result.figure_path = path
    return path
