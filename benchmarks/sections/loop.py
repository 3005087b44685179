"""Section 3b, the closed-loop step against its Pinocchio floor (issue 12, item 2): the
loop of ``run_closed_loop`` (sensors, ``ctrl.step``, recording rows, the plant's RK4),
recording off, against the ``pin.aba`` calls it cannot avoid (4 per RK4 substep), timed
in alternation in the same run on the states of the recorded closed loop.
"""

from __future__ import annotations

import time

import numpy as np

from harness import TS, Setup, figure, log, make_ctrl, med, no_gc


def _loop_pass(S: Setup, ctrl, plant_cfg, sensor_cfg, compiled: bool = False) -> float:
    """Wall time [s] of the loop over S.n_steps steps (objects built and reset untimed);
    ``compiled``: mbctl.simulate.run_steps_compiled (numba kernels), else run_steps."""
    from mbctl.plant import Plant, Sensors

    n = S.n_steps
    robot = S.robot
    sim = Plant(robot, plant_cfg, TS)
    sen = Sensors(sensor_cfg, TS, robot.n)
    sim.reset(S.q_init)
    sen.reset(sim.q)
    sim.tau[:] = S.u0
    ctrl.reset(sen.q_meas, sen.v_est, u_prev=S.u0, n_steps=n)
    try:
        from mbctl.simulate import run_steps
        if compiled:
            from mbctl.simulate import run_steps_compiled as run_steps
    except ImportError:  # before run_steps existed: the loop as run_closed_loop had it
        run_steps = None
    if run_steps is not None:
        X, M = np.empty((n, 2 * robot.n)), np.empty((n, 2 * robot.n))
        U, T = np.empty((n, robot.n_in)), np.empty((n, robot.n_in))
        t0 = time.perf_counter()
        done, exc = run_steps(ctrl, sim, sen, n, X, M, U, T)
        wall = time.perf_counter() - t0
        assert exc is None and done == n
        return wall
    Q, V, Qm, Ve = (np.empty((n, robot.n)) for _ in range(4))
    U, T = np.empty((n, robot.n_in)), np.empty((n, robot.n_in))
    t0 = time.perf_counter()
    for k in range(n):
        sen.measure(sim.q)
        u = ctrl.step(k, sen.q_meas, sen.v_est)
        Q[k] = sim.q
        V[k] = sim.v
        Qm[k] = sen.q_meas
        Ve[k] = sen.v_est
        U[k] = u
        T[k] = sim.tau
        sim.step(u)
    return time.perf_counter() - t0


def _aba_pass(model, data, Q, V, F, calls: int) -> float:
    """Wall time [s] of ``calls`` pin.aba calls, cycling over recorded states."""
    import pinocchio as pin

    aba = pin.aba
    m = len(Q)
    t0 = time.perf_counter()
    for i in range(calls):
        j = i % m
        aba(model, data, Q[j], V[j], F[j])
    return time.perf_counter() - t0


def bench_loop(S: Setup, quick: bool) -> dict:
    from mbctl.mpc import FAST_PATH, MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig

    reps = 2 if quick else 9
    n = S.n_steps
    plant_cfg = PlantConfig(substeps=Plant(S.robot, PlantConfig(), TS).substeps)
    sensor_cfg = SensorConfig()
    ctrl = make_ctrl("erd", S.lm, S.traj, n, MPCConfig())
    calls = 4 * plant_cfg.substeps * n
    probe = Plant(S.robot, plant_cfg, TS)
    Q = [np.array(r) for r in S.res.q]
    V = [np.array(r) for r in S.res.v]
    # generalised forces of the run's order: the applied torque on the actuated joints
    F = []
    for i in range(len(Q)):
        f = np.zeros(S.robot.n)
        f[np.asarray(S.robot.actuated)] = S.res.tau[i]
        F.append(f)
    try:
        from mbctl.simulate import numba_available
        compiled = numba_available()
    except ImportError:  # before the compiled kernels
        compiled = False
    loop_s, comp_s, aba_s = [], [], []
    _loop_pass(S, ctrl, plant_cfg, sensor_cfg)  # warm-up (and the kernels' compilation or cache load)
    if compiled:
        _loop_pass(S, ctrl, plant_cfg, sensor_cfg, compiled=True)
    with no_gc():
        for rep in range(reps):
            loop_s.append(_loop_pass(S, ctrl, plant_cfg, sensor_cfg))
            if compiled:
                comp_s.append(_loop_pass(S, ctrl, plant_cfg, sensor_cfg, compiled=True))
            aba_s.append(_aba_pass(probe.model, probe.data, Q, V, F, calls))
    fast = float(np.mean(ctrl.log.status == FAST_PATH))
    step_us = [1e6 * w / n for w in loop_s]
    comp_us = [1e6 * w / n for w in comp_s]
    floor_us = [1e6 * w / n for w in aba_s]
    ratios = [a / b for a, b in zip(step_us, floor_us)]
    comp_ratios = [a / b for a, b in zip(comp_us, floor_us)]
    log(f"  loop: step {med(step_us):.1f} us (numpy)"
        + (f", {med(comp_us):.1f} us (compiled)" if compiled else ", compiled kernels: numba not installed")
        + f", aba floor {med(floor_us):.1f} us ({calls // n} calls/step)")
    what = (f"closed-loop step (sensors + erd ctrl.step + recording rows + plant RK4, recording off) / its "
            f"{calls // n} pin.aba calls, timed alternately")
    figs = {
        "loop.python_step_vs_aba_floor": figure(
            med(ratios), "x", what + "; the numpy loop (run_steps, study.kernels = 'python')",
            p99=float(np.max(ratios))),
    }
    if compiled:
        figs["loop.step_vs_aba_floor"] = figure(
            med(comp_ratios), "x", what + "; the compiled loop (run_steps_compiled, study.kernels = 'numba')",
            p99=float(np.max(comp_ratios)), op="<=", bound=3.0)
        figs["loop.python_vs_compiled"] = figure(
            med([a / b for a, b in zip(step_us, comp_us)]), "x", "numpy loop step / compiled loop step")
    else:
        figs["loop.step_vs_aba_floor"] = figure(
            med(ratios), "x", what + "; numba is not installed, so the numpy loop",
            p99=float(np.max(ratios)), op="<=", bound=3.0)
    details = {"steps": n, "reps": reps, "substeps": plant_cfg.substeps, "aba_calls_per_step": calls // n,
               "step_us": step_us, "compiled_step_us": comp_us, "aba_floor_us": floor_us,
               "aba_us_per_call": med(floor_us) / (calls // n),
               "fast_path_fraction": fast, "ratios": ratios, "compiled_ratios": comp_ratios,
               "note": "p99 of a ratio is its largest rep"}
    return {"figures": figs, "details": details}
