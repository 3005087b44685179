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
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl.errors import ConfigError, MbctlError

from mbctl.simulate import METRIC_KEYS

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
    from mbctl._util import tomllib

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
    if not sep or "." not in key or not values.strip():
        raise ConfigError(f"--vary {spec!r}; expected section.key=V1,V2,... e.g. plant.payload_scale=0.8,1,1.2")
    return key, [parse_value(v) for v in values.split(",") if v.strip()]


def parse_perturb(spec: str) -> tuple[str, float]:
    """'plant.payload_scale=±20%' (or '=20%', '=0.2') -> ('plant.payload_scale', 0.2)."""
    key, sep, value = spec.partition("=")
    key = key.strip()
    text = value.strip().lstrip("±+").strip()
    try:
        frac = float(text[:-1]) / 100 if text.endswith("%") else float(text)
    except ValueError:
        frac = -1.0
    if not sep or "." not in key or not frac >= 0:
        raise ConfigError(f"--perturb {spec!r}; expected section.key=±PCT, e.g. plant.payload_scale=±20%")
    return key, frac


@dataclass
class SweepPlan:
    """The cases of a sweep: a list of {key: value} overrides of the study."""

    keys: list[str]  # every key a case sets (grid axes, then perturbed keys)
    cases: list[dict] = field(default_factory=list)
    grid_keys: list[str] = field(default_factory=list)  # the --vary axes only


def plan_sweep(raw_study: dict, vary: list[tuple[str, list]], samples: int = 0,
               perturb: list[tuple[str, float]] | None = None, seed: int = 0) -> SweepPlan:
    """The grid of ``vary`` values; with ``samples`` > 0, that many Monte Carlo draws per
    grid point, each ``perturb`` key uniform in nominal * (1 ± fraction)."""
    from mbctl.study import study_from_dict

    perturb = perturb or []
    keys = [k for k, _ in vary] + [k for k, _ in perturb if k not in dict(vary)]
    grid = list(itertools.product(*[vals for _, vals in vary])) if vary else [()]
    if samples < 0:
        raise ConfigError(f"--samples {samples}; expected >= 0")
    if perturb and samples == 0:
        raise ConfigError("--perturb needs --samples N (the number of Monte Carlo draws)")
    rng = np.random.default_rng(seed)
    cases = []
    for point in grid:
        base = dict(zip([k for k, _ in vary], point))
        if not samples:
            cases.append(base)
            continue
        nominal = study_from_dict(raw_study, None, base)
        for _ in range(samples):
            case = dict(base)
            for key, frac in perturb:
                section, _, name = key.partition(".")
                value = getattr(getattr(nominal, section, None), name, None)
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    raise ConfigError(f"--perturb {key}: not a numeric study key")
                case[key] = float(value) * (1.0 + rng.uniform(-frac, frac))
            cases.append(case)
    # Validate every case now: a bad key fails before any work is sent out.
    for case in cases:
        study_from_dict(raw_study, None, case)
    return SweepPlan(keys=keys, cases=cases, grid_keys=[k for k, _ in vary])


def case_configs(raw_study: dict, source: str, plan: SweepPlan):
    """The resolved study of every case, each carrying its URDF and sidecar text, so a
    worker needs no file of this machine. Robots are checked (and read) once each."""
    import dataclasses

    from mbctl.robot import Robot
    from mbctl.study import study_from_dict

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
    text = _error_text(exc)
    if "deserializ" in text.lower():
        return ("a worker could not load the task: the workers need the same mbctl and the same "
                "controller plugins as this process (installed before the workers started)")
    return " ".join(text.split())


def run_case(config, case_id: int, overrides: dict, controllers: list[str]) -> list[dict]:
    """One case on a worker: a row per controller, each with its own outcome. Never raises.

    ``config`` is the case's resolved :class:`~mbctl.study.StudyConfig` with its robot text.
    A controller that cannot be built or run fails alone: the others keep their metrics.
    Output that C libraries print on the process's stdout (LAPACK's "On entry to ...")
    goes to stderr, so the client's stdout stays clean when workers share it."""
    with _c_stdout_to_stderr():
        return _run_case(config, case_id, overrides, controllers)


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


def run_cases(batch: list, controllers: list[str]) -> list[dict]:
    """Several cases in one task: ``batch`` is [(config, case_id, overrides), ...]; the
    rows of every case, each case with its own outcomes (see :func:`run_case`)."""
    rows = []
    for config, case_id, overrides in batch:
        rows.extend(run_case(config, case_id, overrides, controllers))
    return rows


def _run_case(config, case_id, overrides, controllers):
    from mbctl.study import controller_side_key, simulate

    t_case = time.perf_counter()
    results: dict = {}
    errors: dict = {}
    analysis: list = []

    def keep(name, res, _plant):
        results[name] = res

    reuse = _reuse_cache()
    with contextlib.suppress(Exception):  # most recently used last (a bad config fails below)
        key = controller_side_key(config)
        if key in reuse:
            reuse[key] = reuse.pop(key)
    try:
        simulate(config, controllers, on_result=keep, on_analysis=analysis.append, reuse=reuse)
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
    base = {"case": case_id, **overrides}
    base["case_wall_s"] = time.perf_counter() - t_case  # the whole case on its worker: set-up and every run
    a = analysis[0] if analysis else None  # the case's pre-flight closed-loop analysis
    base["stable"] = None if a is None else bool(a.stable)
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


_redirect_lock = threading.Lock()
_redirect_depth = 0
_redirect_saved: int | None = None


def _flush_c_stdio() -> None:
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def _c_stdout_to_stderr():
    """Point file descriptor 1 at 2 while a case runs (thread-safe, nestable)."""
    global _redirect_depth, _redirect_saved
    with _redirect_lock:
        if _redirect_depth == 0:
            try:
                sys.stdout.flush()
                _redirect_saved = os.dup(1)
                os.dup2(2, 1)
            except (OSError, ValueError, AttributeError):  # no real fds: nothing to guard
                _redirect_saved = None
        _redirect_depth += 1
    try:
        yield
    finally:
        with _redirect_lock:
            _redirect_depth -= 1
            if _redirect_depth == 0 and _redirect_saved is not None:
                with contextlib.suppress(OSError, ValueError, AttributeError):
                    sys.stdout.flush()
                _flush_c_stdio()  # C's buffered printf output leaves while fd 1 is still fd 2
                os.dup2(_redirect_saved, 1)
                os.close(_redirect_saved)
                _redirect_saved = None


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
    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as sock:
            # A Dask scheduler speaks first: its handshake starts with the 8-byte length
            # of a small message. An HTTP server waits for a request; a proxy sends text.
            sock.settimeout(timeout)
            head = b""
            while len(head) < 8:
                chunk = sock.recv(8 - len(head))
                if not chunk:
                    break
                head += chunk
    except socket.timeout:
        raise ConfigError(f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s "
                          "(nothing there, or not a Dask scheduler)") from None
    except OSError as exc:
        raise ConfigError(f"--scheduler {address}: cannot reach a Dask scheduler "
                          f"({exc.strerror or exc})") from None
    if len(head) < 8 or not 0 < struct.unpack("<Q", head)[0] < 1 << 24:
        raise ConfigError(f"--scheduler {address}: the server there is not a Dask scheduler "
                          "(start one with `dask scheduler`)")
    return f"tcp://{rest}"


def _close_quietly(client) -> None:
    with contextlib.suppress(Exception):
        client.close(timeout=5)


def _quiet_dask_logs() -> None:
    """Dask logs connection trouble and shutdown races with tracebacks; mbctl reports the
    errors itself, in one line."""
    import logging

    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def run_sweep(raw_study: dict, source: str, plan: SweepPlan, controllers: list[str], *,
              scheduler: str | None = None, workers: int | None = None, progress=None,
              configs: list | None = None, timeout: float = 10.0) -> SweepResult:
    """Run every case of ``plan`` for every controller on Dask; see the module docstring.

    timeout: how long to wait for the scheduler [s]: the Dask client's connection
        timeout; the handshake probe of an external ``scheduler`` (:func:`check_scheduler`)
        gets half of it.

    ``configs`` are the cases' resolved studies (:func:`case_configs`), built here if not
    given; each task carries its study and robot text, nothing is read on the workers."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}; expected >= 1")
    if not (math.isfinite(timeout) and timeout > 0):
        raise ConfigError(f"--timeout {timeout:g} s; expected a finite number > 0")
    if configs is None:
        configs = case_configs(raw_study, source, plan)
    t0 = time.perf_counter()
    if scheduler:
        scheduler = check_scheduler(scheduler, timeout / 2)
    _quiet_dask_logs()
    from dask.distributed import Client, as_completed

    with contextlib.ExitStack() as stack:
        if scheduler:
            address = scheduler
        else:
            from mbctl._localcluster import local_cluster

            address = stack.enter_context(local_cluster(workers or os.cpu_count() or 1))
        try:
            client = Client(address, timeout=f"{timeout:g}s")
        except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, a bad handshake, ...
            where = f"--scheduler {address}" if scheduler else f"the local Dask cluster at {address}"
            raise ConfigError(f"{where}: cannot reach a Dask scheduler ({_error_text(exc)})") from None
        stack.callback(_close_quietly, client)
        if not scheduler:
            client.wait_for_workers(workers or os.cpu_count() or 1, timeout=60)
        n_workers = len(client.scheduler_info()["workers"])
        # Cases go out in batches (fewer tasks for the scheduler, and a worker reuses what
        # consecutive cases of the same controller side share) that shrink towards the
        # end, so that the workers finish together (batch_sizes).
        items = [(cfg, i, case) for i, (cfg, case) in enumerate(zip(configs, plan.cases))]
        futures, j = {}, 0
        for size in batch_sizes(len(items), n_workers):
            batch = items[j : j + size]
            futures[client.submit(run_cases, batch, controllers, pure=False)] = [it[1] for it in batch]
            j += size
        rows = []
        done = 0
        pending = as_completed(futures)
        while not pending.is_empty():
            # polled, so that a Ctrl-C stops the wait at once (a blocking wait defers it)
            batch = pending.next_batch(block=False)
            if not batch:
                time.sleep(0.05)
                continue
            for fut in batch:
                try:
                    rows.extend(fut.result())
                except Exception as exc:  # noqa: BLE001 - the task itself died (a worker lost, ...)
                    rows.extend({"case": i, **plan.cases[i], "controller": c, "status": "failed",
                                 "error": _task_error_text(exc)} for i in futures[fut] for c in controllers)
                done += len(futures[fut])
                if progress is not None:
                    progress(done, len(items))
    rows.sort(key=lambda r: (r["case"], controllers.index(r["controller"])))
    return SweepResult(rows, plan.keys, controllers, time.perf_counter() - t0, n_workers, plan.grid_keys)


def write_csv(result: SweepResult, path: Path) -> Path:
    columns = ["case", *result.keys, "controller", "status", "stable", "growth_rate_per_s", *METRICS, "case_wall_s",
               "error"]
    tmp = path.with_name(f".{path.name}.part")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in result.rows:
            writer.writerow({c: ("" if row.get(c) is None else row.get(c)) for c in columns})
    os.replace(tmp, path)
    result.csv_path = path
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


def plot_sweep(result: SweepResult, path: Path, metrics=("e_max_mm", "e_rms_mm", "tau_rms_nm")) -> Path | None:
    """Each metric against the first varied key, one line per controller (Monte Carlo
    draws are shown as points)."""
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
        ax.set_ylabel(metric.replace("_mm", " [mm]").replace("_nm", " [N m]"))
        ax.grid(alpha=0.3)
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
