"""Section 4, scaling: step cost against Np, and against the chain length (generated planar
chains of n = 2, 4, 8, 16, 32 links: sensors, controller and plant of the closed-loop step,
fitted as n^a); the 32-link chain's study speed, peak memory, linearisation and derived
defaults; then the sweep figures.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from harness import (ROOT, Setup, TS, dist, figure, fit_exponent, log, make_ctrl, med, no_gc, plant_times, pn, replay_step,
                     time_loop, us)
from sections.sweep import bench_sweep

CHAIN_NS = (2, 4, 8, 16, 32)
N_BIG = 32


def _numba() -> bool:
    try:
        from mbctl.simulate import numba_available
    except ImportError:  # pragma: no cover
        return False
    return numba_available()


def chain_study(tmp: Path, n: int, design: dict | None = None, quick: bool = False) -> Path:
    """A study TOML for the generated n-link chain: the derived defaults' reference and
    tuning (``design``: the table :func:`mbctl.defaults.derive_study` gives), std and erd,
    the compiled loop, and ideal encoders (with the default 4000 ppr the derived tuning's
    quantisation torque is 10 % of the effort limit on 16 links and more on 32, and the
    loop diverges: issue 19)."""
    from chains import write_chain

    urdf = write_chain(tmp / "chains", n)
    t = dict(design or {})
    study = {"robot": str(urdf), "controllers": ["std", "erd"], "name": f"chain{n}", "kernels": "numba"}
    if quick:
        study["duration"] = 0.2
    lines = ["[study]"] + [f"{k} = {_toml(v)}" for k, v in study.items()]
    for section, table in t.items():
        if section == "study":
            continue
        table = dict(table)
        if section == "sensors":
            table["encoder_ppr"] = 0
        lines += ["", f"[{section}]"] + [f"{k} = {_toml(v)}" for k, v in table.items()]
    if "sensors" not in t:
        lines += ["", "[sensors]", "encoder_ppr = 0"]
    path = tmp / f"chain{n}_study.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "/") + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


# A small launcher between the benchmark and a measured process: a child forked straight from
# the benchmark (hundreds of MB) reports the benchmark's resident size as its own peak, since
# Linux keeps the high-water mark of the memory it replaces at exec. The launcher is small
# when it forks, and prints its child's own peak RSS (os.wait4) as the last line of stderr.
_LAUNCHER = """import os, sys
pid = os.fork()
if pid == 0:
    os.execv(sys.argv[1], sys.argv[1:])
_, status, ru = os.wait4(pid, 0)
sys.stderr.write("\\nMAXRSS_KB=%d\\n" % ru.ru_maxrss)
sys.exit(os.waitstatus_to_exitcode(status))
"""


def _timed_process(cmd, cwd: Path) -> dict:
    """Run ``cmd`` to its end (through _LAUNCHER): wall [s], its own peak RSS [MB], exit
    code, stdout and stderr (through files: nothing blocks on a pipe)."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        code = subprocess.call([sys.executable, "-c", _LAUNCHER, *cmd], stdout=out, stderr=err, cwd=str(cwd))
        wall = time.perf_counter() - t0
        out.seek(0), err.seek(0)
        stderr = err.read().decode()
        head, _, rss = stderr.rpartition("\nMAXRSS_KB=")
        return {"wall_s": wall, "rss_mb": float(rss.strip() or "nan") / 1024.0, "returncode": code,
                "stdout": out.read().decode(), "stderr": head}


def bench_n32(tmp: Path, quick: bool) -> dict:
    """The 32-link chain: linearisation [ms] (median of several), the derived defaults'
    design search [s] (once, in process), and a whole ``mbctl study`` process on it (std
    and erd, recording off, the compiled loop): simulated seconds per wall second and the
    process's peak memory."""
    import sys

    from chains import write_chain

    from mbctl.defaults import derive_study
    from mbctl.linear import linearize
    from mbctl.robot import Robot

    n = 8 if quick else N_BIG
    urdf = write_chain(tmp / "chains", n)
    robot = Robot.load(urdf)
    lin = []
    for _ in range(3 if quick else 7):
        t0 = time.perf_counter()
        linearize(robot, None, TS)
        lin.append(time.perf_counter() - t0)
    log(f"  chain{n}: linearise {1e3 * med(lin):.1f} ms; deriving the defaults (the design search) ...")
    t0 = time.perf_counter()
    design = derive_study(str(urdf), None)
    derive_s = time.perf_counter() - t0
    log(f"  chain{n}: derived in {derive_s:.1f} s; mbctl study (std, erd, --no-record) ...")
    study = chain_study(tmp, n, design, quick)
    out = tmp / f"run_chain{n}"
    cmd = [sys.executable, "-c", "from mbctl.cli import main; main()", "study", str(study), "--no-record",
           "-q", "--json", "-o", str(out)]

    # The first process may compile numba's kernels (a fresh install, or kernels.py edited):
    # its wall and memory are kept apart; the figures are the second's, as every later run's.
    first = _timed_process(cmd, tmp)
    log(f"  chain{n} study, first process: {first['wall_s']:.1f} s wall, peak RSS {first['rss_mb']:.0f} MB")
    load0 = _loadavg()
    run = _timed_process(cmd, tmp)
    wall, stdout, stderr, rss_mb = run["wall_s"], run["stdout"], run["stderr"], run["rss_mb"]
    statuses, e_max = {}, {}
    import json

    try:
        summary = json.loads(stdout)
        for name, m in summary.items():
            statuses[name] = m.get("status")
            e_max[name] = m.get("e_max_mm")
    except (ValueError, AttributeError):
        summary = None
    sim_s = _simulated_seconds(out)
    log(f"  chain{n} study: {wall:.1f} s wall for {sim_s:.2f} simulated s, peak RSS {rss_mb:.0f} MB, "
        f"exit {run['returncode']}")
    figs = {
        f"scaling.study_realtime_n{N_BIG}": figure(
            sim_s / wall if wall > 0 else math.nan, "x",
            f"mbctl study of a {n}-link chain (std + erd, derived defaults, ideal encoders, --no-record, compiled "
            "loop): simulated seconds (summed over controllers) / the process's wall seconds", op=">=", bound=1.0),
        f"scaling.peak_rss_mb_n{N_BIG}": figure(rss_mb, "MB", "peak RSS of that study process", op="<=",
                                                bound=500.0),
        f"scaling.linearize_ms_n{N_BIG}": figure(1e3 * med(lin), "ms", f"linearize() of the {n}-link chain, median",
                                                 op="<=", bound=50.0),
        f"scaling.derive_s_n{N_BIG}": figure(derive_s, "s", f"the derived defaults' design search on the {n}-link "
                                             "chain (mbctl.defaults.derive_study), in process", op="<=", bound=10.0),
    }
    return {"figures": figs, "links": n, "wall_s": wall, "simulated_s": sim_s, "exit_code": run["returncode"],
            "first_process": {k: first[k] for k in ("wall_s", "rss_mb", "returncode")},
            "statuses": statuses, "e_max_mm": e_max, "derived": design, "loadavg_start": load0,
            "loadavg_end": _loadavg(), "stderr_tail": stderr[-600:]}


def _loadavg() -> str:
    import os

    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _simulated_seconds(out: Path) -> float:
    """Simulated seconds summed over the controllers, from the run directory's time series."""
    total = 0.0
    for npz in sorted(out.glob("*.npz")):
        with np.load(npz) as d:
            if "t" in d:
                t = d["t"]
                total += float(t[-1] + (t[1] - t[0])) if t.size > 1 else 0.0
    return total


def bench_scaling(S: Setup, quick: bool, tmp: Path) -> dict:
    from chains import write_chain

    from mbctl.compiled import sensors_measure
    from mbctl.linear import linearize
    from mbctl.mpc import FAST_PATH, MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors, auto_substeps
    from mbctl.robot import Robot

    reps = 1 if quick else 4
    n = S.n_steps
    # -- Np ------------------------------------------------------------------------
    nps = (50, 100) if quick else (50, 100, 200, 400)
    ctrls, build = {}, {}
    for Np in nps:
        t0 = time.perf_counter()
        ctrls[Np] = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(Np=Np))
        build[Np] = time.perf_counter() - t0
    times = {Np: [] for Np in nps}
    with no_gc():
        for rep in range(reps):
            for Np in nps:
                times[Np].append(replay_step(ctrls[Np], S.Qm, S.Ve, S.u0, n))
    np_rows = []
    for Np in nps:
        t = np.concatenate(times[Np])
        fp = np.tile(ctrls[Np].log.status[:n] == FAST_PATH, reps)
        np_rows.append({"Np": Np, **dist(t), "build_s": build[Np],
                        "fast_path_fraction": float(np.mean(fp)),
                        "fast_path_median_us": med(us(t[fp])) if fp.any() else math.nan})
    base = np_rows[0]["median_us"]
    for row in np_rows:
        row["vs_first"] = row["median_us"] / base
    a_np = fit_exponent(nps, [r["median_us"] for r in np_rows])
    a_np_fast = fit_exponent(nps, [r["fast_path_median_us"] for r in np_rows])
    a_np_build = fit_exponent(nps, [r["build_s"] for r in np_rows])

    # -- chain length: the closed-loop step of generated chains, n = 2 .. 32 ----------
    links = (2, 4) if quick else CHAIN_NS
    K = 100 if quick else 400
    chain_rows = []
    prepared = {}
    for nl in links:
        urdf = write_chain(tmp / "chains", nl)
        robot = Robot.load(urdf)
        lm = linearize(robot, None, TS)
        ctrl = make_ctrl("erd", lm, S.traj, K, MPCConfig())
        plant = Plant(robot, PlantConfig(), TS)
        sens = Sensors(SensorConfig(), TS, robot.n)
        q0 = np.array(lm.q0)
        u_seq = [np.array([0.05 * math.sin(2 * math.pi * 2.0 * k * TS)]) + lm.u0 for k in range(K)]
        # an open-loop run (small sinusoidal torque) gives the measurements to replay; the
        # paper's tuning does not stabilise every generated chain, and the cost of a step
        # does not depend on it
        plant.reset(q0)
        sens.reset(plant.q)
        Qm, Ve = [], []
        for k in range(K):
            sens.measure(plant.q)
            Qm.append(sens.q_meas.copy())
            Ve.append(sens.v_est.copy())
            plant.step(u_seq[k])
        prepared[nl] = (robot, lm, ctrl, plant, sens, q0, u_seq, Qm, Ve)
    tc = {nl: [] for nl in links}
    tp = {nl: [] for nl in links}
    ts_ = {nl: [] for nl in links}
    compiled = _numba()

    def plant_pass(plant, q0, u_seq):
        """Per period [ns]: the compiled loop's plant advance (numpy for Rosenbrock)."""
        plant.reset(q0)
        return plant_times(plant, u_seq, compiled)

    def sensor_pass(sens, plant, Qtrue):
        sens.reset(Qtrue[0])
        n_k = len(Qtrue)
        if not compiled:
            return time_loop(n_k, lambda k: sens.measure(Qtrue[k]))
        X, M = np.empty((n_k, 2 * plant.n)), np.empty((n_k, 2 * plant.n))
        measure, s = sensors_measure(sens), np.zeros(2 * plant.n)
        return time_loop(n_k, lambda k: measure(Qtrue[k], s, X, M, k))

    for nl in links:  # warm-up: compile or load the kernels, first calls
        robot, lm, ctrl, plant, sens, q0, u_seq, Qm, Ve = prepared[nl]
        replay_step(ctrl, Qm, Ve, lm.u0, 3, compiled=compiled)
        plant_pass(plant, q0, u_seq[:3])
    with no_gc():
        for rep in range(reps):
            for nl in links:
                robot, lm, ctrl, plant, sens, q0, u_seq, Qm, Ve = prepared[nl]
                tc[nl].append(replay_step(ctrl, Qm, Ve, lm.u0, K, compiled=compiled))
                tp[nl].append(plant_pass(plant, q0, u_seq))
                ts_[nl].append(sensor_pass(sens, plant, Qm))
    for nl in links:
        robot, lm, ctrl, plant, *_ = prepared[nl]
        c, p, se = np.concatenate(tc[nl]), np.concatenate(tp[nl]), np.concatenate(ts_[nl])
        fp = np.tile(ctrl.log.status[:K] == FAST_PATH, reps)
        chain_rows.append({
            "links": nl, "ctrl": dist(c), "plant": dist(p), "sensors": dist(se),
            "step_us": med(us(c)) + med(us(p)) + med(us(se)),
            "integrator": plant.integrator, "substeps": plant.substeps,
            "rk4_reference_substeps": auto_substeps(robot, TS),
            "plant_per_substep_us": med(us(p)) / plant.substeps,
            "fast_path_fraction": float(np.mean(fp)),
            "ctrl_fast_path_median_us": med(us(c[fp])) if fp.any() else math.nan,
        })
    c0 = chain_rows[0]["ctrl"]["median_us"]
    p0 = chain_rows[0]["plant"]["median_us"]
    for row in chain_rows:
        row["ctrl_vs_first"] = row["ctrl"]["median_us"] / c0
        row["plant_vs_first"] = row["plant"]["median_us"] / p0
    a_ctrl = fit_exponent(links, [r["ctrl"]["median_us"] for r in chain_rows])
    a_plant = fit_exponent(links, [r["plant"]["median_us"] for r in chain_rows])
    a_step = fit_exponent(links, [r["step_us"] for r in chain_rows])
    big = bench_n32(tmp, quick)

    figs = {
        "scaling.step_vs_Np_exponent": figure(a_np, "a", f"erd step cost ~ Np^a, Np in {list(nps)}"),
        "scaling.step_fast_path_vs_Np_exponent": figure(a_np_fast, "a", "erd step cost on fast-path steps ~ Np^a"),
        "scaling.build_vs_Np_exponent": figure(a_np_build, "a", "erd controller build time ~ Np^a"),
        f"scaling.step_Np{nps[-1]}_vs_Np{nps[0]}": figure(np_rows[-1]["vs_first"], "x",
                                                          "erd step cost, largest / smallest Np"),
        "scaling.step_exponent": figure(
            a_step, "a", f"closed-loop step (sensors + erd step + plant period, {'compiled' if compiled else 'numpy'}"
            f" loop, default integrator) ~ n^a, n in {list(links)} generated chains", op="<=", bound=1.5),
        "scaling.ctrl_vs_links_exponent": figure(a_ctrl, "a", "erd step cost ~ n^a"),
        "scaling.plant_vs_links_exponent": figure(a_plant, "a", "plant period (default integrator) ~ n^a"),
        **big.pop("figures"),
    }
    figs.update(bench_sweep(quick))
    details = {"Np": np_rows, "links": chain_rows, "reps": reps, "chain_steps": K, "n32": big,
               "sweep": figs.pop("_sweep_details", None)}
    return {"figures": figs, "details": details}
