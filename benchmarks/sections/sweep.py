"""Section 4 (sweep part): sweep wall time against Dask workers, and the 200-case Monte
Carlo of issue 12 (sweep.2w_vs_1w).
"""

from __future__ import annotations

import math
import os
import time

from harness import TWOLINK, figure, log, med


def bench_sweep(quick: bool) -> dict:
    """Sweep wall time against the number of Dask workers (1, 2), and in-process serial."""
    import importlib.util

    if importlib.util.find_spec("mbctl.sweep") is None:
        return {"_sweep_details": {"available": False, "note": "not available (no mbctl.sweep)"}}
    try:
        from mbctl.sweep import case_configs, plan_sweep, run_case, run_sweep
    except ImportError as exc:  # pragma: no cover
        return {"_sweep_details": {"available": False, "note": f"not available ({exc})"}}
    raw = {
        "study": {"robot": str(TWOLINK), "controllers": ["erd"], "name": "bench_sweep"},
        "reference": {"kind": "quintic", "move_time": 2.0, "rest_time": 0.5},
    }
    if quick:
        raw["study"]["duration"] = 0.1
    values = [0.95, 1.05] if quick else [0.9, 0.95, 1.0, 1.05, 1.1, 1.15]
    plan = plan_sweep(raw, [("plant.payload_scale", values)])
    log(f"  sweep: {len(plan.cases)} cases in process, then Dask with 1 and 2 workers")
    t0 = time.perf_counter()
    rows = []
    for i, (cfg, case) in enumerate(zip(case_configs(raw, "", plan), plan.cases)):
        rows.extend(run_case(cfg, i, case, ["erd"]))
    serial = time.perf_counter() - t0
    walls, oks = {}, {}
    for w in (1, 2):
        t0 = time.perf_counter()
        res = run_sweep(raw, "", plan, ["erd"], workers=w)
        walls[w] = time.perf_counter() - t0
        oks[w] = sum(1 for r in res.rows if r["status"] == "ok")
        log(f"  sweep: {w} worker(s) {walls[w]:.2f} s")
    mc = bench_monte_carlo(quick, raw)
    return {
        **mc.pop("figures"),
        "sweep.wall_2_vs_1_workers": figure(walls[2] / walls[1], "x",
                                            "run_sweep wall time, 2 workers / 1 worker (incl. cluster start)"),
        "sweep.wall_1_worker_vs_in_process": figure(walls[1] / serial, "x",
                                                    "run_sweep with 1 worker / the same cases run_case in process"),
        "_sweep_details": {"available": True, "cases": len(plan.cases), "in_process_s": serial,
                           "monte_carlo": mc,
                           "wall_s": {str(k): v for k, v in walls.items()},
                           "ok_rows": {str(k): v for k, v in oks.items()},
                           "in_process_ok_rows": sum(1 for r in rows if r["status"] == "ok")},
    }


def bench_monte_carlo(quick: bool, raw: dict) -> dict:
    """sweep.2w_vs_1w: a Monte Carlo of seeds x payload (20 sensor seeds, 10 payload draws
    within +-20 % each: 200 cases of the 2.5 s study, erd) on the embedded cluster with 2
    workers against 1, cluster start included, alternated (1, 2, 1, 2), medians."""
    from mbctl.sweep import plan_sweep, run_sweep

    seeds, draws, reps = (2, 2, 1) if quick else (20, 10, 2)
    plan = plan_sweep(raw, [("sensors.seed", list(range(seeds)))], samples=draws,
                      perturb=[("plant.payload_scale", 0.2)], seed=1)
    what = (f"Monte Carlo of {len(plan.cases)} cases (seeds x payload), run_sweep wall time with 2 local workers / "
            "1 worker (cluster start included)")
    # Two workers can only beat one when two cores are free: measure that first (issue 19)
    probe = parallel_probe()
    free = free_cores(probe)
    log(f"  parallel probe: two CPU-bound processes at once take {probe:.2f}x one alone: about {free:.1f} free "
        f"cores, load {os.getloadavg()[0]:.2f}")
    note = {"parallel_probe": probe, "free_cores": free, "parallel_probe_note": PROBE_NOTE,
            "cases": len(plan.cases), "loadavg": os.getloadavg()[0]}
    if free < MIN_FREE_CORES and not quick:
        log(f"  Monte Carlo: not measurable ({free:.1f} free cores, fewer than 2); skipped")
        fig = not_measurable(figure(math.nan, "x", what, op="<=", bound=0.6),
                             f"{free:.1f} free cores when it was to run (two workers need 2)")
        return {"figures": {"sweep.2w_vs_1w": fig}, **note, "measured": False}
    walls, oks = {1: [], 2: []}, {1: [], 2: []}
    for rep in range(reps):
        for w in (1, 2):
            t0 = time.perf_counter()
            res = run_sweep(raw, "", plan, ["erd"], workers=w)
            walls[w].append(time.perf_counter() - t0)
            oks[w].append(sum(1 for r in res.rows if r["status"] == "ok"))
            log(f"  Monte Carlo: {len(plan.cases)} cases, {w} worker(s): {walls[w][-1]:.2f} s")
    ratio = med(walls[2]) / med(walls[1])
    probe_after = parallel_probe()
    return {
        "figures": {"sweep.2w_vs_1w": figure(ratio, "x", what, op="<=", bound=0.6)},
        **note, "parallel_probe_after": probe_after, "free_cores_after": free_cores(probe_after), "reps": reps,
        "measured": True, "wall_s": {str(k): v for k, v in walls.items()},
        "ok_rows": {str(k): v for k, v in oks.items()},
    }


def not_measurable(fig: dict, reason: str) -> dict:
    """A figure that could not be measured: no value, neither met nor failed, and why
    (the JSON says "not measurable", not a bare NaN)."""
    return {**fig, "value": None, "p99": None, "met": None, "status": "not measurable", "reason": reason}


MIN_FREE_CORES = 1.8  # about two free cores (the probe's noise is about 0.1)
PROBE_NOTE = ("wall of two CPU-bound processes run at once / one alone: 1.0 when two cores are free, 2.0 when the "
              "machine has one core's worth left; free cores = 2 / probe; 2w/1w cannot beat probe / 2")


def free_cores(probe: float) -> float:
    return 2.0 / max(probe, 1.0)


def parallel_probe(seconds: float = 1.0) -> float:
    """Wall time of two identical CPU-bound processes started together, over one alone:
    how much of a second core the machine has free right now (other users' load)."""
    import subprocess
    import sys

    code = f"import time\nt = time.process_time()\nwhile time.process_time() - t < {seconds}: pass"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
    for p in procs:
        p.wait()
    two = time.perf_counter() - t0
    return two / one
