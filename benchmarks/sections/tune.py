"""Section 7, tune (issue 19 item 2): the linear pre-screen on forked processes
(:mod:`mbctl.prescreen`) against the serial pass, and the wall time of a default-budget
``mbctl tune`` on the two-link arm and on the 16-link chain (a whole process each, stopped
at a cap; the search itself is :mod:`mbctl.tune`'s)."""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from harness import ROOT, TWOLINK, figure, log, med

WALL_CAPS = {"twolink": 240.0, "n16": 480.0}  # [s] a tune process is stopped here (4x its target)


def _prescreen(quick: bool) -> dict:
    from mbctl import prescreen, tune
    from mbctl.study import prepare, study_for_urdf

    cfg = study_for_urdf(str(TWOLINK))
    raw = tune.study_table(cfg)
    base = tune._config_of(raw)
    prepared = prepare(base)
    grid = tune.candidate_grid(base, prepared, set())
    n = 32 if quick else 240
    cands = grid[:: max(1, len(grid) // n)][:n]
    walls = {"serial": [], "parallel": []}
    workers = prescreen.default_workers()
    for _ in range(1 if quick else 2):
        for mode in walls:
            c = copy.deepcopy(cands)
            t0 = time.perf_counter()
            if mode == "serial":
                tune.linear_pass(raw, base, c, prepared, tune.SWING_BOUND)
            else:
                prescreen.linear_pass_parallel(raw, base, c, prepared, tune.SWING_BOUND, workers=workers,
                                               serial=tune.linear_pass)
            walls[mode].append(time.perf_counter() - t0)
    return {"candidates": len(cands), "grid": len(grid), "workers": workers,
            "wall_s": walls, "per_candidate_ms": 1e3 * med(walls["serial"]) / len(cands),
            "ratio": med(walls["parallel"]) / med(walls["serial"])}


def _tune_wall(target: str, cap: float, tmp: Path, quick: bool) -> dict:
    cmd = [sys.executable, "-c", "from mbctl.cli import main; main()", "tune", target, "-o", str(tmp / "tune")]
    if quick:
        cmd += ["--budget", "1", "--seeds", "1"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=cap)
        code, tail = proc.returncode, proc.stderr[-400:]
    except subprocess.TimeoutExpired:
        code, tail = None, f"stopped at the cap of {cap:g} s"
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "exit_code": code, "stopped_at_cap": code is None, "tail": tail,
            "loadavg": [load0, os.getloadavg()[0]]}


def bench_tune(quick: bool, tmp: Path) -> dict:
    from chains import write_chain

    log("  tune: the linear pre-screen, serial and on forked processes")
    pre = _prescreen(quick)
    log(f"  tune: pre-screen {pre['candidates']} candidates: {pre['ratio']:.2f}x ({pre['workers']} workers)")
    walls = {}
    if quick:  # a tune takes minutes: --quick measures the pre-screen only
        figs = {"tune.prescreen_parallel_vs_serial": figure(
            pre["ratio"], "x", f"tune's linear pre-screen of {pre['candidates']} two-link candidates on "
            f"{pre['workers']} forked processes / serial")}
        return {"figures": figs, "details": {"prescreen": pre, "walls": "not run in --quick"}}
    chain16 = write_chain(tmp / "chains", 16)
    for key, target in (("twolink", str(TWOLINK)), ("n16", str(chain16))):
        cap = WALL_CAPS[key]
        log(f"  tune: mbctl tune {Path(target).name} (default budget, cap {cap:g} s) ...")
        walls[key] = _tune_wall(target, cap, tmp / key, quick)
        log(f"  tune: {key} {walls[key]['wall_s']:.1f} s (exit {walls[key]['exit_code']})")

    def wall_fig(key, bound, what):
        w = walls[key]
        value = w["wall_s"] if not w["stopped_at_cap"] else math.inf
        f = figure(w["wall_s"], "s", what + (" (STOPPED at the cap: the wall is longer)" if w["stopped_at_cap"]
                                              else ""), op="<=", bound=bound)
        if value == math.inf:
            f["met"] = False
        return f

    figs = {
        "tune.prescreen_parallel_vs_serial": figure(
            pre["ratio"], "x", f"tune's linear pre-screen of {pre['candidates']} two-link candidates on "
            f"{pre['workers']} forked processes (mbctl.prescreen) / serial (mbctl.tune.linear_pass)"),
        "tune.wall_s_twolink": wall_fig("twolink", 60.0, "mbctl tune robots/twolink.urdf, default budget, whole "
                                        "process"),
        "tune.wall_s_n16": wall_fig("n16", 120.0, "mbctl tune on the 16-link chain, default budget, whole process"),
    }
    return {"figures": figs, "details": {"prescreen": pre, "walls": walls}}
