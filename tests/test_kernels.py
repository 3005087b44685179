"""The compiled loop kernels (mbctl.kernels, numba) against the numpy loop they replace:
the same sensors, plant and controller numbers, to round-off, on arms nobody tuned
for (gravity, three joints, two inputs), with the actuator lag, several substeps, the
speed filter of every order, angle noise, the QP fallback and a relinearised schedule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl import compiled
from mbctl.errors import ConfigError, SimulationError
from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors
from mbctl.robot import Robot
from mbctl.simulate import AUTO_KERNEL_SUBSTEPS, resolve_kernels
from mbctl.study import load_study, simulate, study_for_urdf

ROOT = Path(__file__).resolve().parents[1]
pytest.importorskip("numba")  # a core dependency; the skip only guards a broken install


@pytest.mark.parametrize("order,hz,noise", [(1, 50.0, 0.0), (2, 30.0, 1e-5), (3, 80.0, 0.0), (1, 0.0, 1e-4)])
def test_compiled_sensors_give_the_numpy_numbers(order, hz, noise):
    cfg = SensorConfig(speed_filter_order=order, speed_filter_hz=hz, angle_noise=noise, seed=3)
    a, b = Sensors(cfg, 1e-3, 3), Sensors(cfg, 1e-3, 3)
    q0 = np.array([0.1, -0.2, 0.3])
    a.reset(q0)
    b.reset(q0)
    measure = compiled.sensors_measure(b)
    X, M = np.zeros((400, 6)), np.zeros((400, 6))
    s = np.arange(6.0)
    for k in range(400):
        q = q0 + 0.3 * np.sin(0.01 * k * np.array([1.0, 2.0, 3.0]))
        a.measure(q)
        measure(q, s, X, M, k)
        # the same operations in the same order: bit for bit
        assert np.array_equal(a.meas, b.meas) and np.array_equal(M[k], a.meas) and np.array_equal(X[k], s)
    assert np.ptp(M[:, 3:]) > 1.0  # the speeds did move


@pytest.mark.parametrize("urdf,substeps,lag", [("twolink.urdf", 1, 5e-4), ("threelink_2in.urdf", 3, 0.0),
                                                ("hanging3.urdf", 2, 1e-3)])
def test_compiled_plant_gives_the_numpy_trajectory(urdf, substeps, lag):
    robot = Robot.load(ROOT / "robots" / urdf)
    cfg = PlantConfig(substeps=substeps, actuator_tau=lag)
    a, b = Plant(robot, cfg, 1e-3), Plant(robot, cfg, 1e-3)
    q0 = robot.default_q0() + 0.05
    a.reset(q0)
    b.reset(q0)
    advance = compiled.plant_advance(b)
    n = 600
    U, T = np.zeros((n, robot.n_in)), np.zeros((n, robot.n_in))
    rng = np.random.default_rng(0)
    limit = np.asarray(robot.effort_limit, float)
    u_seq = rng.uniform(-0.2, 0.2, (n, robot.n_in)) * limit
    u_seq[::50] = 1.5 * limit  # beyond the limit: the clip
    for k in range(n):
        T_ref = a.tau.copy()
        a.step(u_seq[k])
        advance(u_seq[k], U, T, k)
        # the kernels step the lag substep by substep, numpy in one matrix product: round-off
        assert np.array_equal(U[k], u_seq[k]) and np.max(np.abs(T[k] - T_ref)) < 1e-13 * (1.0 + np.max(limit))
    scale = 1.0 + np.max(np.abs(a.s))
    assert np.max(np.abs(a.s - b.s)) < 1e-11 * scale
    assert np.max(np.abs(a.tau - b.tau)) < 1e-12 * (1.0 + np.max(limit))
    assert np.max(np.abs(a.q - q0)) > 1e-3  # the arm did move


def test_compiled_plant_names_the_diverging_joint():
    robot = Robot.load(ROOT / "robots" / "twolink.urdf")
    a = Plant(robot, PlantConfig(substeps=1), 1e-3)
    a.reset(robot.default_q0())
    a.v[0] = np.nan
    advance = compiled.plant_advance(a)
    with pytest.raises(SimulationError, match="simulation diverged: joint 'joint_A'"):
        advance(np.zeros(robot.n_in), np.zeros((1, robot.n_in)), np.zeros((1, robot.n_in)), 0)


def _both(config):
    py, _ = simulate(config.__class__(**{**config.__dict__, "kernels": "python"}), list(config.controllers))
    nb, _ = simulate(config.__class__(**{**config.__dict__, "kernels": "numba"}), list(config.controllers))
    return py, nb


@pytest.mark.parametrize("target,over", [
    ("studies/paper_fig2.toml", {"study.duration": 0.8, "study.controllers": ["std", "erd"]}),
    # the box binds: QP steps (and their fallback) inside the compiled loop
    ("studies/paper_fig2.toml", {"study.duration": 0.5, "mpc.Nc": 5, "mpc.u_max": 0.05,
                                 "study.controllers": ["erd"]}),
    # a relinearised gain schedule, the Kalman estimator (the controller's own step)
    ("studies/paper_best.toml", {"study.duration": 0.3, "mpc.Np": 120, "study.controllers": ["erd"]}),
    ("studies/kalman.toml", {"study.duration": 0.5, "study.controllers": ["erd"]}),
    # bench2: the QP (band rows, slack) on every step, its vectors from the kernels
    ("studies/paper_fig4.toml", {"study.duration": 0.2, "study.controllers": ["bench2"]}),
])
def test_compiled_loop_gives_the_numpy_study(target, over):
    config = load_study(ROOT / target, over)
    py, nb = _both(config)
    for name in py:
        a, b = py[name], nb[name]
        assert a.metrics["status"] == b.metrics["status"] == "ok"
        assert np.max(np.abs(a.q - b.q)) < 1e-9 and np.max(np.abs(a.u_cmd - b.u_cmd)) < 1e-9
        assert np.array_equal(a.log.status, b.log.status)  # the same fast-path / QP steps
        # what a solved QP step logs: its slack and whether a band row binds
        assert np.array_equal(a.log.band_active, b.log.band_active)
        assert np.max(np.abs(a.log.slack - b.log.slack), initial=0.0) < 1e-9
        for key in ("e_max_mm", "e_rms_mm", "tau_rms_nm", "passive_swing_rad"):
            assert b.metrics[key] == pytest.approx(a.metrics[key], rel=1e-7, abs=1e-9)
    if "mpc.u_max" in over:
        assert np.any(py["erd"].log.status != 0)  # the case did exercise the QP
    if "bench2" in py:
        assert np.any(py["bench2"].log.band_active)  # and the band rows did bind


@pytest.mark.slow  # the arm-derived defaults of two arms: about 6 s
def test_compiled_loop_on_a_two_input_arm_under_gravity():
    config = study_for_urdf(str(ROOT / "robots" / "hanging3.urdf"), {"study.duration": 0.3, "mpc.Np": 80,
                                                                     "study.controllers": ["erd"]})
    py, nb = _both(config)
    assert np.max(np.abs(py["erd"].q - nb["erd"].q)) < 1e-9
    config = study_for_urdf(str(ROOT / "robots" / "threelink_2in.urdf"), {"study.duration": 0.3, "mpc.Np": 80,
                                                                          "study.controllers": ["erd"]})
    py, nb = _both(config)
    assert py["erd"].u_cmd.shape[1] == 2
    assert np.max(np.abs(py["erd"].u_cmd - nb["erd"].u_cmd)) < 1e-9


def test_auto_compiles_only_long_runs():
    assert resolve_kernels("auto", AUTO_KERNEL_SUBSTEPS - 1) == "python"
    assert resolve_kernels("auto", AUTO_KERNEL_SUBSTEPS) == "numba"
    assert resolve_kernels("python", 10**9) == "python"
    assert resolve_kernels("numba", 1) == "numba"
    # the paper's study as the README runs it stays on the numpy loop (start-up)
    config = study_for_urdf(str(ROOT / "robots" / "twolink.urdf"))
    steps = round(config.duration / config.ts) if config.duration else 2500
    assert resolve_kernels(config.kernels, steps) == "python"


def test_kernels_key_is_checked():
    with pytest.raises(ConfigError, match=r"study.kernels = 'fast'; expected one of auto, python, numba"):
        load_study(ROOT / "studies" / "paper_fig2.toml", {"study.kernels": "fast"})


@pytest.mark.parametrize("ctrl_name,over", [("bench2", {}), ("erd", {"mpc.Nc": 4}),
                                            ("erd", {"mpc.Nc": 3, "study.robot": "../robots/threelink_2in.urdf"})])
def test_compiled_qp_update_writes_the_numpy_vectors(ctrl_name, over):
    """g, l, u of MPCQP.update against the compiled update, at random states (band rows,
    one and two inputs), and the band test at the solution."""
    from mbctl.controllers import make_controller
    from mbctl.study import controller_context, prepare

    if "study.robot" in over:
        config = study_for_urdf(str(ROOT / "robots" / "threelink_2in.urdf"),
                                {"mpc.Nc": 3, "mpc.Np": 40, "study.duration": 0.1})
    else:
        config = load_study(ROOT / "studies" / "paper_fig4.toml", {**over, "study.duration": 0.1})
    prepared = prepare(config, None)
    ctrl = make_controller(ctrl_name, controller_context(config, prepared))
    qp = ctrl.qp
    update = compiled.qp_update(qp)
    rng = np.random.default_rng(1)
    for k in (0, 7, 50):
        x = rng.normal(0.0, 0.01, ctrl.x.size)
        u_prev = rng.normal(0.0, 0.5, ctrl.n_in)
        qp.update(k, x, u_prev)
        ref = qp.problem()
        # the kernel must write every entry that update() writes: poison them first
        nU, m = qp.nU, (qp.band.rows.size if qp.band is not None else 0)
        qp._g[:nU] = qp._l[:nU] = qp._u[:nU] = 7.0
        qp._l[nU : nU + m] = qp._u[nU + m : nU + 2 * m] = 7.0
        update(k, x, u_prev)
        for key in ("g", "l", "u"):
            got = getattr(qp, key)
            finite = np.isfinite(ref[key])
            assert np.array_equal(np.isfinite(got), finite), key
            assert np.allclose(got[finite], ref[key][finite], rtol=1e-12, atol=1e-14), key
        # a solved step's end, in one kernel: dU, u(k) = u(k-1) + dU_0, slack, band test
        assert qp.solve()
        ctrl.u_prev[:] = u_prev
        ctrl.dU[:] = ctrl.u[:] = 7.0
        slack, active = compiled.qp_accept(qp, ctrl._B)(qp.solver.x)
        z = np.array(qp.solver.x)
        assert np.array_equal(ctrl.dU, z[: qp.nU])
        assert np.array_equal(ctrl.u, u_prev + z[: ctrl.n_in]) and np.array_equal(ctrl.u_prev, ctrl.u)
        assert slack == qp.slack() and active == qp.band_active()
