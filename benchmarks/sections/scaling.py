"""Section 4, scaling: step cost against Np, and against the chain length (generated planar
chains of 2..7 links) for the controller and the plant step; then the sweep figures.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from harness import Setup, TS, dist, figure, fit_exponent, make_ctrl, med, no_gc, pn, replay_step, us
from sections.sweep import bench_sweep


def bench_scaling(S: Setup, quick: bool, tmp: Path) -> dict:
    from chains import write_chain

    from mbctl.linear import linearize
    from mbctl.mpc import FAST_PATH, MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors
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

    # -- chain length ----------------------------------------------------------------
    links = (2, 3) if quick else (2, 3, 4, 5, 6, 7)
    K = 200 if quick else 1000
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
        prepared[nl] = (robot, lm, ctrl, plant, q0, u_seq, Qm, Ve)
    tc = {nl: [] for nl in links}
    tp = {nl: [] for nl in links}

    def plant_pass(plant, q0, u_seq):
        plant.reset(q0)
        t = np.empty(len(u_seq), np.int64)
        step = plant.step
        for k in range(len(u_seq)):
            u = u_seq[k]
            t0 = pn()
            step(u)
            t[k] = pn() - t0
        return t

    with no_gc():
        for rep in range(reps):
            for nl in links:
                robot, lm, ctrl, plant, q0, u_seq, Qm, Ve = prepared[nl]
                tc[nl].append(replay_step(ctrl, Qm, Ve, lm.u0, K))
                tp[nl].append(plant_pass(plant, q0, u_seq))
    for nl in links:
        robot, lm, ctrl, plant, *_ = prepared[nl]
        c, p = np.concatenate(tc[nl]), np.concatenate(tp[nl])
        fp = np.tile(ctrl.log.status[:K] == FAST_PATH, reps)
        chain_rows.append({
            "links": nl, "ctrl": dist(c), "plant": dist(p), "substeps": plant.substeps,
            "plant_per_substep_us": med(us(p)) / plant.substeps,
            "fast_path_fraction": float(np.mean(fp)),
            "ctrl_fast_path_median_us": med(us(c[fp])) if fp.any() else math.nan,
        })
    c0 = chain_rows[0]["ctrl"]["median_us"]
    p0 = chain_rows[0]["plant"]["median_us"]
    s0 = chain_rows[0]["plant_per_substep_us"]
    for row in chain_rows:
        row["ctrl_vs_first"] = row["ctrl"]["median_us"] / c0
        row["plant_vs_first"] = row["plant"]["median_us"] / p0
        row["plant_substep_vs_first"] = row["plant_per_substep_us"] / s0
    a_ctrl = fit_exponent(links, [r["ctrl"]["median_us"] for r in chain_rows])
    a_ctrl_fast = fit_exponent(links, [r["ctrl_fast_path_median_us"] for r in chain_rows])
    a_plant = fit_exponent(links, [r["plant"]["median_us"] for r in chain_rows])
    a_sub = fit_exponent(links, [r["plant_per_substep_us"] for r in chain_rows])

    figs = {
        "scaling.step_vs_Np_exponent": figure(a_np, "a", f"erd step cost ~ Np^a, Np in {list(nps)}"),
        "scaling.step_fast_path_vs_Np_exponent": figure(a_np_fast, "a", "erd step cost on fast-path steps ~ Np^a"),
        "scaling.build_vs_Np_exponent": figure(a_np_build, "a", "erd controller build time ~ Np^a"),
        "scaling.ctrl_vs_links_exponent": figure(a_ctrl, "a", f"erd step cost ~ links^a, links in {list(links)}"),
        "scaling.ctrl_fast_path_vs_links_exponent": figure(a_ctrl_fast, "a", "erd step cost on fast-path steps ~ links^a"),
        "scaling.plant_vs_links_exponent": figure(a_plant, "a", "plant step (one control period) ~ links^a"),
        "scaling.plant_substep_vs_links_exponent": figure(a_sub, "a", "plant cost per RK4 substep ~ links^a"),
        f"scaling.step_Np{nps[-1]}_vs_Np{nps[0]}": figure(np_rows[-1]["vs_first"], "x",
                                                          "erd step cost, largest / smallest Np"),
    }
    figs.update(bench_sweep(quick))
    details = {"Np": np_rows, "links": chain_rows, "reps": reps, "chain_steps": K,
               "sweep": figs.pop("_sweep_details", None)}
    return {"figures": figs, "details": details}
