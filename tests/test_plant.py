"""Stage 8 (mbctl.plant): the nonlinear plant, the actuator and the sensors, against
energy balances, exact linear solutions and scipy's own filter analysis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, freqz, lfilter_zi

from mbctl import compiled
from mbctl.errors import ConfigError, SimulationError
from mbctl.linear import linearize
from mbctl.plant import (
    LowPass, Plant, PlantConfig, SensorConfig, Sensors, butter_lowpass, lfilter_steady_state, quantize,
)

Q_START = np.array([0.3, -0.4])
V_START = np.array([2.0, -3.0])


def run_energy(robot, substeps, u=0.0, t_end=1.0, ts=0.001):
    plant = Plant(robot, PlantConfig(substeps=substeps, actuator_tau=0.0), ts)
    plant.reset(Q_START, V_START, tau=np.array([u]))  # the torque is u from t = 0 on
    E, qA, vB = [plant.energy()], [plant.q[0]], [plant.v[1]]
    for _ in range(round(t_end / ts)):
        plant.step(np.array([u]))
        E.append(plant.energy())
        qA.append(plant.q[0])
        vB.append(plant.v[1])
    return np.array(E), np.array(qA), np.array(vB)


# ---------------------------------------------------------------------- energy
def test_energy_conserved_with_default_substeps(twolink):
    twolink.D[:] = 0.0
    # Default (auto) substeps: 1 RK4 step per 1 ms period for this arm, |lambda| h = 0.034.
    # RK4's global error ~ (|lambda| h)^4 / 120 per unit of phase: about 1e-7 over 1 s.
    E, _, _ = run_energy(twolink, PlantConfig().substeps)
    assert np.abs(E - E[0]).max() / E[0] < 1e-6


def test_energy_conserved_without_damping_or_input(twolink):
    twolink.D[:] = 0.0
    assert twolink.model.armature[0] > 0  # the rotor inertia is in the energy too
    E, _, _ = run_energy(twolink, 10)
    assert E[0] > 0
    assert np.abs(E - E[0]).max() / E[0] < 1e-8


def test_auto_substeps_matches_hand_pole_bound(twolink, hand):
    """substeps = 0 (auto) with RK4: ceil(|lambda_max| ts / 0.1) with |lambda_max| = the hand
    model's mode frequency w = sqrt(ks M11 / det M) (the other poles are 0); with Rosenbrock
    ceil(w ts / 2) (w is the only underdamped pole)."""
    M = hand.M(np.zeros(2))
    w = np.sqrt(hand.ks * M[0, 0] / np.linalg.det(M))
    for ts in (0.001, 0.01, 0.1):
        plant = Plant(twolink, PlantConfig(substeps=0, integrator="rk4"), ts)
        assert (plant.integrator, plant.substeps) == ("rk4", max(1, int(np.ceil(w * ts / 0.1))))
        assert plant.h == pytest.approx(ts / plant.substeps)
        ros = Plant(twolink, PlantConfig(integrator="rosenbrock"), ts)
        assert (ros.integrator, ros.substeps) == ("rosenbrock", max(1, int(np.ceil(w * ts / 2.0))))
        # "auto": RK4 while it needs fewer than 4 substeps (the paper's arm at 1 ms: 1), then Rosenbrock
        auto = Plant(twolink, PlantConfig(), ts)
        assert auto.integrator == ("rk4" if plant.substeps < 4 else "rosenbrock")
        assert auto.substeps == (plant.substeps if plant.substeps < 4 else ros.substeps)


def test_energy_drift_shrinks_with_rk4_order(robots_dir):
    from mbctl.robot import Robot

    drift = {}
    for sub in (2, 4, 8):
        robot = Robot.load(robots_dir / "twolink.urdf")
        robot.D[:] = 0.0
        E, _, _ = run_energy(robot, sub, t_end=0.5)
        drift[sub] = np.abs(E - E[0]).max() / E[0]
    # Global error O(h^4): halving h divides the drift by about 2^4 = 16.
    for a, b in ((2, 4), (4, 8)):
        assert 10.0 < drift[a] / drift[b] < 25.0, drift


# ---------------------------------------------------------------------- Rosenbrock
def _chain(tmp_path, n):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from chains import write_chain

    from mbctl.robot import Robot

    return Robot.load(write_chain(tmp_path, n))


def _drive(robot, config, steps=300, ts=0.001):
    """An open-loop run under a sinusoidal torque with a step: q per period."""
    plant = Plant(robot, config, ts)
    plant.reset(np.zeros(robot.n))
    Q, est = [], []
    for k in range(steps):
        plant.step(np.array([0.05 * np.sin(2 * np.pi * 2.0 * k * ts) + 0.02 * (k > 50)]))
        Q.append(plant.q.copy())
        est.append(plant.error_estimate)
    return plant, np.array(Q), np.array(est)


def test_rosenbrock_converges_at_fourth_order_to_rk4(tmp_path):
    """On an 8-link chain (stiff damping: RK4 needs 7 substeps a period) Rosenbrock with 1,
    2 and 4 substeps converges to a converged RK4 (28 substeps) at order 4 (the error
    shrinks about 16x per halving of h; 3rd-order terms of the actuator lag allow a bit
    less), and its embedded error estimate bounds the true error (measured: 7-15x above it)."""
    robot = _chain(tmp_path, 8)
    _, ref, _ = _drive(robot, PlantConfig(integrator="rk4", substeps=28))
    err, est = {}, {}
    for sub in (1, 2, 4):
        plant, Q, e = _drive(robot, PlantConfig(integrator="rosenbrock", substeps=sub))
        assert plant.integrator == "rosenbrock" and plant.substeps == sub
        err[sub] = np.abs(Q - ref).max()
        est[sub] = e.max()
    assert err[1] < 1e-4  # rad, at h = 1 ms on poles up to 1.7e3 rad/s
    assert err[1] / err[2] > 8 and err[2] / err[4] > 8, err
    for sub in (1, 2, 4):  # the embedded (order-3) estimate is conservative: above the true error, not far
        assert err[sub] < est[sub] < 30 * err[sub], (sub, est[sub], err[sub])


def test_auto_integrator_takes_rosenbrock_on_a_stiff_chain(tmp_path):
    """16 links: the reference RK4 needs 39 substeps a period (an overdamped pole at
    -3.9e3 rad/s); "auto" takes Rosenbrock with 1, whose tip agrees with RK4 to 0.01 mm."""
    robot = _chain(tmp_path, 16)
    rk4 = Plant(robot, PlantConfig(integrator="rk4"), 0.001)
    assert rk4.substeps == 39
    plant, Q, _ = _drive(robot, PlantConfig(), steps=200)
    assert (plant.integrator, plant.substeps) == ("rosenbrock", 1)
    _, ref, _ = _drive(robot, PlantConfig(integrator="rk4"), steps=200)
    tip = robot.outputs_along(Q)[:, 0]
    tip_ref = robot.outputs_along(ref)[:, 0]
    assert np.ptp(tip_ref) > 1e-3
    assert np.abs(tip - tip_ref).max() < 1e-5  # m
    # an explicit substep count with "auto" keeps RK4
    assert Plant(robot, PlantConfig(substeps=3), 0.001).integrator == "rk4"


@pytest.mark.parametrize("actuator_tau", [0.0, 0.0005])
def test_rosenbrock_matches_rk4_on_the_paper_arm(twolink, actuator_tau):
    """The paper's arm swinging hard (up to 17 rad/s), with the lag and without: Rosenbrock
    at 1 ms against RK4 at 20 substeps over 0.5 s, within 5e-5 rad and 1e-3 rad/s (measured
    1.3e-5 and 2.6e-5 rad; RK4 at 1 substep 1.3e-6 and 4.6e-5 rad), the torque at the end of
    each period the same."""
    ts = 0.001
    a = Plant(twolink, PlantConfig(integrator="rosenbrock", actuator_tau=actuator_tau), ts)
    b = Plant(twolink, PlantConfig(integrator="rk4", substeps=20, actuator_tau=actuator_tau), ts)
    for p in (a, b):
        p.reset(Q_START, V_START)
    for k in range(500):
        u = np.array([0.3 * np.sin(2 * np.pi * 3.0 * k * ts)])
        a.step(u)
        b.step(u)
        np.testing.assert_allclose(a.tau, b.tau, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.q, b.q, atol=5e-5)
    np.testing.assert_allclose(a.v, b.v, atol=1e-3)
    assert np.abs(a.q - Q_START).max() > 0.1 and np.abs(a.v).max() > 10  # the arm moved


@pytest.mark.parametrize("actuator_tau", [0.0, 0.0005])
def test_rosenbrock_compiled_advance_records_and_steps_the_same(tmp_path, actuator_tau):
    """The compiled Rosenbrock (numba kernels between the Pinocchio calls, LU factors) and
    the numpy one (the inverse) agree to round-off on a 6-link chain, 2 substeps, and the
    kernels record the command and the torque applied at the start of each period."""
    pytest.importorskip("numba")
    robot = _chain(tmp_path, 6)
    cfg = PlantConfig(integrator="rosenbrock", substeps=2, actuator_tau=actuator_tau)
    a, b = Plant(robot, cfg, 0.001), Plant(robot, cfg, 0.001)
    advance = compiled.plant_advance(b)
    K = 200
    U, T = np.zeros((K, 1)), np.zeros((K, 1))
    for p in (a, b):
        p.reset(np.zeros(6))
    for k in range(K):
        u = np.array([0.05 * np.sin(2 * np.pi * 2.0 * k * 0.001) + 0.02 * (k > 50)])
        tau_before = b.tau.copy()
        a.step(u)
        advance(u, U, T, k)
        assert U[k, 0] == u[0] and T[k, 0] == tau_before[0]
        np.testing.assert_allclose(b.s, a.s, rtol=0, atol=1e-11 * (1 + np.abs(a.s).max()))
        np.testing.assert_allclose(b.tau, a.tau, rtol=1e-13, atol=1e-15)
    assert np.abs(a.q).max() > 1e-3
    assert b.error_estimate == pytest.approx(a.error_estimate, rel=1e-6)
    assert 0 < a.error_estimate < 1e-4


def test_rosenbrock_divergence_is_caught_in_both_paths(twolink):
    for in_kernels in (False, True):
        if in_kernels:
            pytest.importorskip("numba")
        plant = Plant(twolink, PlantConfig(integrator="rosenbrock"), 0.001)
        plant.reset(np.zeros(2))
        step = plant.step
        if in_kernels:
            adv = compiled.plant_advance(plant)
            U, T = np.zeros((3000, 1)), np.zeros((3000, 1))
        with pytest.raises(SimulationError, match="simulation diverged"):
            for k in range(3000):  # the effort limit, held: the arm spins out of its limits
                if in_kernels:
                    adv(np.array([3.2]), U, T, k)
                else:
                    step(np.array([3.2]))


def test_energy_decreases_monotonically_with_damping(twolink, hand):
    E, _, vB = run_energy(twolink, 10)
    assert np.all(np.diff(E) < 0.0)
    # Dissipation balance: E0 - E(t) = integral of d_B qB'^2 dt (trapezoidal rule).
    dissipated = hand.d_B * np.sum(0.5 * (vB[1:] ** 2 + vB[:-1] ** 2)) * 0.001
    assert E[0] - E[-1] == pytest.approx(dissipated, rel=1e-3)


def test_constant_torque_work_equals_energy_gain(twolink):
    """No damping, constant torque u on joint A: E(t) - E0 = u (qA(t) - qA(0))."""
    twolink.D[:] = 0.0
    u = 0.002
    E, qA, _ = run_energy(twolink, 10, u=u, t_end=0.5)
    work = u * (qA - qA[0])
    np.testing.assert_allclose(E - E[0], work, atol=1e-8 * E[0])
    assert abs(work[-1]) > 1e-4 * E[0]  # the input really did work


# ---------------------------------------------------------------------- small signals
def linear_vs_plant(robot, commands, ts=0.001, tau0=None):
    """Tip-x deviation of the nonlinear plant (ideal actuator) and of x+ = Ad x + Bd u."""
    lm = linearize(robot, robot.default_q0(), ts=ts)
    plant = Plant(robot, PlantConfig(actuator_tau=0.0), ts)
    plant.reset(lm.q0, tau=tau0)
    x = np.zeros(2 * robot.n)
    y_nl, y_lin = [], []
    for u in commands:
        u = np.atleast_1d(u)
        plant.step(u)
        x = lm.Ad @ x + lm.Bd @ u
        y_nl.append(robot.outputs(plant.q)[0] - lm.y0[0])
        y_lin.append((lm.Cd @ x)[0])
    return np.array(y_nl), np.array(y_lin)


def test_small_torque_response_matches_discrete_linear_model(twolink):
    """A tiny constant torque: the nonlinear plant follows x+ = Ad x + Bd u (ZOH)."""
    u = 1e-3
    y_nl, y_lin = linear_vs_plant(twolink, [u] * 200, tau0=np.array([u]))
    assert np.abs(y_lin).max() > 1e-5
    np.testing.assert_allclose(y_nl, y_lin, atol=1e-3 * np.abs(y_lin).max())


@pytest.mark.parametrize("pattern", ["step_from_rest", "alternating"])
def test_ideal_actuator_is_a_zero_order_hold(twolink, pattern):
    """With actuator_tau = 0 the command is held over the whole period: every RK4 stage
    uses u(k), not the previous period's torque (a bug found by this test, since fixed)."""
    n = 200
    u = 1e-3 * (np.ones(n) if pattern == "step_from_rest" else (-1.0) ** np.arange(n))
    y_nl, y_lin = linear_vs_plant(twolink, u)
    np.testing.assert_allclose(y_nl, y_lin, atol=1e-3 * np.abs(y_lin).max())


def test_threelink_simulates_half_a_second(threelink):
    ts = 0.001
    plant = Plant(threelink, PlantConfig(), ts)
    q0 = threelink.default_q0()
    plant.reset(q0)
    y0 = threelink.outputs(q0)[0]
    for _ in range(500):
        plant.step(np.array([0.005]))
    assert np.all(np.isfinite(plant.q)) and np.all(np.isfinite(plant.v))
    assert np.all(np.isfinite(plant.tau))
    assert plant.tau[0] == pytest.approx(0.005, rel=1e-9)
    assert np.isfinite(plant.energy()) and plant.energy() > 0
    assert abs(threelink.outputs(plant.q)[0] - y0) > 1e-3  # the tip moved
    assert np.abs(plant.q[1:]).max() > 0  # the passive joints were excited


# ---------------------------------------------------------------------- actuator
@pytest.mark.parametrize("T", [0.002, 0.0005])
def test_actuator_lag_reaches_63_percent_after_one_time_constant(twolink, T):
    ts = T / 4
    plant = Plant(twolink, PlantConfig(actuator_tau=T), ts)
    plant.reset(np.zeros(2))
    u = np.array([1.5])
    taus = []
    for _ in range(12):
        plant.step(u)
        taus.append(plant.tau[0])
    t = ts * np.arange(1, 13)
    np.testing.assert_allclose(taus, 1.5 * (1 - np.exp(-t / T)), rtol=1e-4)
    assert taus[3] == pytest.approx(1.5 * (1 - np.exp(-1.0)), rel=0.02)


def test_ideal_actuator_applies_command_at_once(twolink):
    plant = Plant(twolink, PlantConfig(actuator_tau=0.0), 0.001)
    plant.reset(np.zeros(2))
    plant.step(np.array([0.7]))
    assert plant.tau[0] == 0.7


@pytest.mark.parametrize("actuator_tau", [0.0, 0.0005])
def test_effort_limit_clips_commands(twolink, actuator_tau):
    limit = twolink.effort_limit[0]
    assert limit == 3.2
    plant = Plant(twolink, PlantConfig(actuator_tau=actuator_tau), 0.001)
    plant.reset(np.zeros(2))
    for sign in (1.0, -1.0):
        u = np.array([10.0 * sign])
        peak = 0.0
        for _ in range(20):
            plant.step(u)
            peak = max(peak, abs(plant.tau[0]))
        assert u[0] == 10.0 * sign  # the caller's array is not clipped in place
        assert plant.tau[0] == pytest.approx(sign * limit, rel=1e-9)
        assert peak <= limit * (1 + 1e-12)


def test_plant_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="substeps"):
        PlantConfig(substeps=-1)
    with pytest.raises(ConfigError, match="substeps"):
        PlantConfig(substeps=2.5)
    with pytest.raises(ConfigError, match="actuator_tau"):
        PlantConfig(actuator_tau=-1.0)
    with pytest.raises(ConfigError, match=r"plant.integrator = 'euler'; expected one of auto, rk4, rosenbrock"):
        PlantConfig(integrator="euler")


# ---------------------------------------------------------------------- quantiser
RES = 2 * np.pi / 4000


def test_quantize_gives_integer_counts_within_half_a_count():
    rng = np.random.default_rng(1)
    q = rng.uniform(-10.0, 10.0, 10000)
    out = quantize(q, RES)
    counts = out / RES
    np.testing.assert_allclose(counts, np.rint(counts), rtol=0, atol=1e-9)
    assert np.abs(out - q).max() <= RES / 2 * (1 + 1e-12)
    assert SensorConfig(encoder_ppr=4000).resolution == pytest.approx(RES, rel=1e-15)


def test_quantize_known_values_and_in_place():
    q = np.array([0.0, 0.4 * RES, 0.6 * RES, -2.4 * RES, 1000.49 * RES])
    out = np.empty_like(q)
    r = quantize(q, RES, out=out)
    assert r is out
    np.testing.assert_allclose(out / RES, [0, 0, 1, -2, 1000], atol=1e-9)


def test_quantize_zero_resolution_is_identity():
    q = np.array([0.1234567, -3.0, 1e-9])
    out = quantize(q, 0.0)
    np.testing.assert_array_equal(out, q)
    assert out is not q
    assert SensorConfig(encoder_ppr=0).resolution == 0.0


# ---------------------------------------------------------------------- sensors
def ramp_speed(config, w=2.0, ts=0.001, n_steps=600):
    sensors = Sensors(config, ts, 2)
    sensors.reset(np.zeros(2))
    assert np.all(sensors.v_est == 0.0)
    v = []
    for k in range(1, n_steps + 1):
        sensors.measure(np.array([w, -0.5 * w]) * k * ts)
        v.append(sensors.v_est.copy())
    return np.array(v)


def test_speed_estimate_of_ramp_settles_to_slope_without_quantisation():
    v = ramp_speed(SensorConfig(encoder_ppr=0, speed_filter_hz=50.0))
    # 50 Hz first order: time constant ~3 ms, so after 0.2 s the transient is gone.
    np.testing.assert_allclose(v[200:], np.tile([2.0, -1.0], (400, 1)), rtol=1e-9)
    assert abs(v[0, 0] - 2.0) > 0.5  # there was a filter transient


@pytest.mark.parametrize("order", [1, 2, 4])
def test_speed_estimate_of_ramp_settles_to_slope_with_encoder(order):
    ts, window = 0.001, 400
    v = ramp_speed(SensorConfig(encoder_ppr=4000, speed_filter_hz=50.0, speed_filter_order=order))
    mean = v[-window:].mean(axis=0)
    # Mean of quantised backward differences: error <= 2 counts / window duration.
    bound = 2 * RES / (window * ts)
    np.testing.assert_allclose(mean, [2.0, -1.0], atol=bound)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("cutoff_hz, ts", [(20.0, 0.001), (30.0, 0.001), (5.0, 0.004), (240.0, 0.001)])
def test_closed_form_butterworth_equals_scipy_butter(order, cutoff_hz, ts):
    b, a = butter_lowpass(order, cutoff_hz, ts)
    b_ref, a_ref = butter(order, cutoff_hz, fs=1.0 / ts)
    np.testing.assert_allclose(b, b_ref / a_ref[0], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(a, a_ref / a_ref[0], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(lfilter_steady_state(b, a), lfilter_zi(b_ref, a_ref), rtol=1e-9, atol=1e-14)
    f = LowPass(cutoff_hz, ts, order, width=1)
    np.testing.assert_allclose(f.b, b_ref / a_ref[0], rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_lowpass_unit_dc_gain(order):
    f = LowPass(20.0, 0.001, order, width=2)
    assert np.sum(f.b) / np.sum(f.a) == pytest.approx(1.0, rel=1e-10)
    out = np.zeros(2)
    for _ in range(2000):
        f.step(np.array([1.0, -3.0]), out)
    np.testing.assert_allclose(out, [1.0, -3.0], rtol=1e-9)
    # reset() starts at steady state on the value.
    g = LowPass(20.0, 0.001, order, width=2)
    g.reset(np.array([0.5, 2.0]))
    np.testing.assert_allclose(g.step(np.array([0.5, 2.0]), out), [0.5, 2.0], rtol=1e-10)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_lowpass_attenuation_at_ten_times_cutoff(order):
    ts, fc = 0.001, 20.0
    f_sig = 10 * fc
    filt = LowPass(fc, ts, order, width=1)
    k = np.arange(3000)
    x = np.sin(2 * np.pi * f_sig * k * ts)
    out, y = np.zeros(1), np.zeros(k.size)
    for i, xi in enumerate(x):
        y[i] = filt.step(np.array([xi]), out)[0]
    # Steady-state amplitude from a least-squares sine/cosine fit of the last second.
    tail = slice(2000, None)
    basis = np.column_stack([np.sin(2 * np.pi * f_sig * k[tail] * ts), np.cos(2 * np.pi * f_sig * k[tail] * ts)])
    coef, *_ = np.linalg.lstsq(basis, y[tail], rcond=None)
    gain = np.hypot(*coef)
    # (a) scipy's own analysis of the same coefficients.
    _, H = freqz(filt.b, filt.a, worN=[f_sig], fs=1 / ts)
    assert gain == pytest.approx(abs(H[0]), rel=1e-6)
    # (b) the analog Butterworth matched by the prewarped bilinear transform:
    #     |H| = 1 / sqrt(1 + (tan(pi f ts) / tan(pi fc ts))^(2N)).
    ratio = np.tan(np.pi * f_sig * ts) / np.tan(np.pi * fc * ts)
    assert gain == pytest.approx(1 / np.sqrt(1 + ratio ** (2 * order)), rel=1e-3)
    assert gain < 0.1 ** order  # at least N x 20 dB per decade


def test_lowpass_passthrough_and_nyquist_check():
    f = LowPass(0.0, 0.001, 1, width=1)
    out = np.zeros(1)
    assert f.step(np.array([3.0]), out)[0] == 3.0
    with pytest.raises(ConfigError, match="Nyquist"):
        LowPass(500.0, 0.001, 1, width=1)


def noisy_measurements(seed, ppr=4000, n=50):
    sensors = Sensors(SensorConfig(encoder_ppr=ppr, angle_noise=1e-3, seed=seed), 0.001, 2)
    q = np.array([0.1, -0.2])
    sensors.reset(q)
    out = []
    for _ in range(n):
        sensors.measure(q)
        out.append(np.concatenate([sensors.q_meas, sensors.v_est]))
    return np.array(out)


def test_noise_is_reproducible_by_seed():
    a, b, c = noisy_measurements(7), noisy_measurements(7), noisy_measurements(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # Noise is added before the encoder, so the angles are still whole counts.
    np.testing.assert_allclose(a[:, :2] / RES, np.rint(a[:, :2] / RES), atol=1e-9)


def test_noise_has_the_configured_standard_deviation():
    m = noisy_measurements(3, ppr=0, n=4000)
    err = m[:, :2] - np.array([0.1, -0.2])
    assert np.std(err) == pytest.approx(1e-3, rel=0.05)
    assert abs(np.mean(err)) < 1e-4


@pytest.mark.parametrize("ppr,hz", [(4000, 40.0), (0, 40.0), (4000, 0.0), (0, 0.0)])
def test_scalar_sensor_path_equals_the_vector_filter(ppr, hz):
    """The float fast path of Sensors (first-order or no filter, one pass over the joints)
    gives what quantize + backward difference + the vector LowPass give, and bit for bit
    what Sensors' own vector path gives."""
    from mbctl.plant import LowPass, SensorConfig, Sensors, quantize

    ts, n = 1e-3, 3
    cfg = SensorConfig(encoder_ppr=ppr, speed_filter_hz=hz, speed_filter_order=1)
    sen, vec = Sensors(cfg, ts, n), Sensors(cfg, ts, n)
    vec._scalar = False  # the vector path, as for higher filter orders
    assert sen._scalar
    res = sen.resolution
    lp = LowPass(hz, ts, 1, n)
    rng = np.random.default_rng(7)
    q = rng.normal(0, 0.3, n)
    sen.reset(q)
    vec.reset(q)
    prev = quantize(q, res)
    lp.reset(np.zeros(n))
    v = np.zeros(n)
    v_peak = 0.0
    for _ in range(500):
        q = q + rng.normal(0, 2e-3, n)
        sen.measure(q)
        vec.measure(q)
        qm = quantize(q, res)
        lp.step((qm - prev) / ts, v)
        prev = qm
        np.testing.assert_array_equal(sen.q_meas, qm)
        np.testing.assert_allclose(sen.v_est, v, rtol=1e-13, atol=1e-12)
        assert np.array_equal(sen.meas, vec.meas)
        v_peak = max(v_peak, float(np.max(np.abs(sen.v_est))))
    assert v_peak > 0.5  # the speeds did move (steps of 2 mrad in 1 ms)
