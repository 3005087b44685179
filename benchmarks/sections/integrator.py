"""Section 3b, the plant integrator (issue 19 item 1): the accuracy and cost of each
``[plant] integrator`` against a converged reference.

- The paper's study (``studies/paper_fig2.toml``: std and erd on the two-link arm, the
  quantised encoders): the printed figures and the true tip with RK4 (what ``auto`` takes
  there: 1 substep), with Rosenbrock, and with a converged RK4 (32 substeps).
- A 32-link chain, open loop (a small sinusoidal torque and a step; the closed loop needs
  the derived tuning, see the scaling section): the tip with RK4 at the reference rule
  (|lambda_max| h <= 0.1: 407 substeps a period), RK4 at its stability limit
  (|lambda_max| h <= 2.5), and Rosenbrock with 1 (what ``auto`` takes) and 2 substeps;
  time per period of each, alternated pass by pass.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from harness import ROOT, TS, figure, log, med, no_gc, plant_times, pn, us

RK4_LIMIT = 2.5  # |lambda_max| h of "RK4 at the stability limit" (the real-axis limit is 2.785)


def _paper(quick: bool) -> dict:
    """paper_fig2 with each integrator: max |tip - tip of the converged RK4| [mm] and the
    largest change of a printed figure (e_max, e_rms) [mm], over its controllers."""
    from mbctl.study import load_study, simulate

    study = ROOT / "studies" / "paper_fig2.toml"
    over = {"study.duration": 0.3} if quick else {}
    runs = {}
    for label, keys in (("reference", {"plant.integrator": "rk4", "plant.substeps": 32}),
                        ("rk4", {"plant.integrator": "rk4"}),
                        ("rosenbrock", {"plant.integrator": "rosenbrock"}),
                        ("auto", {})):
        cfg = load_study(study, {**over, **keys})
        results, _ = simulate(cfg)
        runs[label] = results
    ref = runs["reference"]
    out = {}
    for label in ("rk4", "rosenbrock", "auto"):
        tip = max(float(np.max(np.abs(runs[label][c].y - ref[c].y))) for c in ref) * 1e3
        printed = max(abs(runs[label][c].metrics[k] - ref[c].metrics[k]) for c in ref for k in ("e_max_mm", "e_rms_mm"))
        vs_rk4 = max(abs(runs[label][c].metrics[k] - runs["rk4"][c].metrics[k]) for c in ref
                     for k in ("e_max_mm", "e_rms_mm"))
        out[label] = {"tip_err_mm": tip, "printed_vs_reference_mm": printed, "printed_vs_rk4_mm": vs_rk4}
    out["printed"] = {label: {c: [round(r[c].metrics["e_max_mm"], 4), round(r[c].metrics["e_rms_mm"], 4)]
                              for c in r} for label, r in runs.items()}
    return out


def _chain(tmp: Path, n: int, steps: int, reps: int) -> dict:
    from chains import write_chain

    from mbctl.plant import Plant, PlantConfig, auto_substeps
    from mbctl.robot import Robot

    robot = Robot.load(write_chain(tmp / "chains", n))
    n_ref = auto_substeps(robot, TS)
    lam = n_ref * 0.1 / TS  # about |lambda_max| (the rule rounds up)
    n_lim = max(1, math.ceil(lam * TS / RK4_LIMIT))
    schemes = {
        "rk4_reference": PlantConfig(integrator="rk4"),
        "rk4_limit": PlantConfig(integrator="rk4", substeps=n_lim),
        "rosenbrock_1": PlantConfig(integrator="rosenbrock", substeps=1),
        "rosenbrock_2": PlantConfig(integrator="rosenbrock", substeps=2),
        "auto": PlantConfig(),
    }
    plants = {k: Plant(robot, c, TS) for k, c in schemes.items()}
    u_seq = [np.array([0.05 * math.sin(2 * math.pi * 2.0 * k * TS) + 0.02 * (k > 50)]) for k in range(steps)]
    times = {k: [] for k in plants}
    tips = {}
    est = {}
    # the compiled loop's plant advance when numba is there (the numpy RK4's stage maps of
    # 407 substeps would take half a gigabyte); the numpy step otherwise
    try:
        from mbctl.simulate import numba_available

        compiled = numba_available()
    except ImportError:  # pragma: no cover
        compiled = False
    with no_gc():
        for rep in range(reps):
            for k, plant in plants.items():
                if rep and k == "rk4_reference":
                    continue  # one pass: it is the slow one by far
                plant.reset(np.zeros(n))
                Q = np.empty((steps, n))
                e = [0.0]

                def record(i, plant=plant, Q=Q, e=e):
                    Q[i] = plant.q
                    e[0] = max(e[0], plant.error_estimate)

                t = plant_times(plant, u_seq, compiled, record)
                times[k].append(t)
                tips[k] = robot.outputs_along(Q)
                est[k] = e[0]
    ref = tips["rk4_reference"]
    rows = {}
    for k, plant in plants.items():
        t = np.concatenate(times[k])
        rows[k] = {"integrator": plant.integrator, "substeps": plant.substeps, "period_us": med(us(t)),
                   "tip_err_mm": float(np.max(np.abs(tips[k] - ref))) * 1e3,
                   "error_estimate_rad": est[k] if plant.integrator == "rosenbrock" else None}
    rows["_tip_travel_mm"] = float(np.ptp(ref)) * 1e3
    rows["_compiled"] = compiled
    return rows


def bench_integrator(quick: bool, tmp: Path) -> dict:
    log("  integrator: paper_fig2 with rk4, rosenbrock and a converged rk4 (32 substeps)")
    paper = _paper(quick)
    n = 8 if quick else 32
    steps = 40 if quick else 300
    log(f"  integrator: {n}-link chain, open loop, {steps} periods (the reference RK4 first) ...")
    t0 = time.perf_counter()
    chain = _chain(tmp, n, steps, 1 if quick else 3)
    log(f"  integrator: chain done in {time.perf_counter() - t0:.1f} s")
    ref_us = chain["rk4_reference"]["period_us"]
    figs = {
        "integrator.paper_tip_err_mm_rk4": figure(
            paper["rk4"]["tip_err_mm"], "mm", "paper_fig2, RK4 (1 substep, today's and auto's choice): max |tip - "
            "tip of RK4 at 32 substeps| over std and erd"),
        "integrator.paper_tip_err_mm_rosenbrock": figure(
            paper["rosenbrock"]["tip_err_mm"], "mm", "paper_fig2, Rosenbrock (1 step a period): the same"),
        "integrator.paper_printed_change_mm_auto": figure(
            paper["auto"]["printed_vs_rk4_mm"], "mm", "paper_fig2: largest change of a printed figure (e_max, e_rms) "
            "of integrator = auto against rk4 (today's)", op="<=", bound=0.01),
        f"integrator.chain{n}_tip_err_mm_auto": figure(
            chain["auto"]["tip_err_mm"], "mm", f"{n}-link chain, open loop: max |tip - tip of the reference RK4 "
            f"({chain['rk4_reference']['substeps']} substeps)| with auto ({chain['auto']['integrator']}, "
            f"{chain['auto']['substeps']} substep(s))", op="<=", bound=0.01),
        f"integrator.chain{n}_tip_err_mm_rk4_limit": figure(
            chain["rk4_limit"]["tip_err_mm"], "mm",
            f"the same with RK4 at |lambda_max| h <= {RK4_LIMIT} ({chain['rk4_limit']['substeps']} substeps)"),
        f"integrator.chain{n}_auto_vs_reference_speed": figure(
            ref_us / chain["auto"]["period_us"], "x", f"{n}-link chain: a plant period with the reference RK4 / "
            "with auto (alternated passes, medians)", op=">=", bound=10.0),
        f"integrator.chain{n}_auto_vs_rk4_limit_speed": figure(
            chain["rk4_limit"]["period_us"] / chain["auto"]["period_us"], "x",
            f"{n}-link chain: a plant period with RK4 at its stability limit / with auto"),
    }
    return {"figures": figs, "details": {"paper_fig2": paper, f"chain{n}": chain}}
