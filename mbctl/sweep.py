"""Parameter sweeps and Monte Carlo over a study, on Dask's distributed scheduler.

A sweep varies study keys ("section.key", as in study files) over a grid, or draws them
at random around their nominal value, and runs every chosen controller for every case.
plant.* keys change only the simulated arm, so the controller keeps the nominal model;
keys of the controller side (mpc, erd, bench2, estimator, reference, study.q0, and
sensors.encoder_ppr through the Kalman filter) change the controllers too. Each case is one Dask task:

- by default an embedded ``LocalCluster`` with one single-threaded worker process per core;
- ``scheduler="tcp://host:port"`` sends the same tasks to an existing cluster.

A failing case (a diverging loop, a bad value) is caught inside its task and comes back
as rows with ``status = "failed"`` and the error, so the other cases complete. Results are
a tidy table: one row per case and controller, with the parameters and every metric.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbctl.errors import ConfigError, MbctlError

from mbctl.simulate import METRIC_KEYS

METRICS = (*METRIC_KEYS, "wall_s")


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


def run_case(raw_study: dict, source: str, case_id: int, overrides: dict, controllers: list[str]) -> list[dict]:
    """One case on a worker: a row per controller. Never raises for a failing case."""
    from mbctl.study import simulate, study_from_dict

    base = {"case": case_id, **overrides}
    try:
        config = study_from_dict(raw_study, Path(source) if source else None, overrides)
        results, _ = simulate(config, controllers)
    except MbctlError as exc:
        return [{**base, "controller": c, "status": "failed", "error": str(exc)} for c in controllers]
    except Exception as exc:  # a bug must not take the sweep down either; report it
        return [{**base, "controller": c, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                for c in controllers]
    rows = []
    for name, res in results.items():
        row = {**base, "controller": name, "status": res.metrics.get("status", "ok"),
               "error": res.metrics.get("message", "")}
        row.update({m: res.metrics.get(m) for m in METRICS})
        rows.append(row)
    return rows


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
        seen, out = set(), []
        for row in self.rows:
            if row["status"] != "ok" and row["case"] not in seen:
                seen.add(row["case"])
                out.append(row)
        return out


def run_sweep(raw_study: dict, source: str, plan: SweepPlan, controllers: list[str], *,
              scheduler: str | None = None, workers: int | None = None, progress=None) -> SweepResult:
    """Run every case of ``plan`` for every controller on Dask; see the module docstring."""
    from dask.distributed import Client, LocalCluster, as_completed

    t0 = time.perf_counter()
    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: cannot reach a Dask scheduler ({exc})") from None
    else:
        workers = workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    try:
        n_workers = len(client.scheduler_info()["workers"])
        futures = [
            client.submit(run_case, raw_study, source, i, case, controllers, pure=False)
            for i, case in enumerate(plan.cases)
        ]
        rows = []
        for done, fut in enumerate(as_completed(futures), 1):
            try:
                rows.extend(fut.result())
            except Exception as exc:  # the task itself died (a worker lost, ...)
                i = futures.index(fut)
                rows.extend({"case": i, **plan.cases[i], "controller": c, "status": "failed",
                             "error": f"{type(exc).__name__}: {exc}"} for c in controllers)
            if progress is not None:
                progress(done, len(futures))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    rows.sort(key=lambda r: (r["case"], controllers.index(r["controller"])))
    return SweepResult(rows, plan.keys, controllers, time.perf_counter() - t0, n_workers, plan.grid_keys)


def write_csv(result: SweepResult, path: Path) -> Path:
    columns = ["case", *result.keys, "controller", "status", *METRICS, "error"]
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
