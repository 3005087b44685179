"""Known answers for the closed-loop analysis (mbctl.analysis) away from the symmetric
point: q0 != 0 under gravity (hanging3 swung sideways), two inputs and two outputs
(threelink_2in), Q != S, per-input effort limits. The oracles share no code with the
analysis: the loop run step by step with the controller's own ``step`` and the sensors'
own ``measure`` on a plant discretised here with scipy's ``expm``; the poles from
``np.linalg.eigvals``; the noise covariance from the Kronecker form of the discrete
Lyapunov equation; the horizon sums summed term by term.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from mbctl.analysis import (
    MARGINAL,
    Analysis,
    _diagnosis,
    analyze_loop,
    closed_loop,
    controllability_shares,
    final_sign_step,
    horizon_sum,
    noise_covariance_factor,
    suggest,
)
from mbctl.feedback import Gains
from mbctl.preflight import _trial, analyze_study
from mbctl.controllers import ControllerContext, make_controller
from mbctl.estimators import EstimatorConfig
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig
from mbctl.plant import SensorConfig, Sensors
from mbctl.robot import Robot
from mbctl.study import controller_context, load_study, prepare, study_for_urdf
from mbctl.trajectories import Quintic

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002
RES = 2 * np.pi / 4000  # one count of a 4000-pulse encoder [rad]

# (robot, pose near which q0 is taken (passive joints then balanced), Q, S, R, Np, u_max)
ARMS = {
    "hanging3": ("hanging3.urdf", [0.4, 0.0, 0.0], 3.0, 11.0, 20.0, 120, 2.0),
    "threelink_2in": ("threelink_2in.urdf", [0.3, -0.5, 0.2], [1.0, 4.0], [10.0, 2.0], [0.5, 2.0], 60, [3.0, 0.5]),
}
# (arm, estimator, speed filter [Hz], filter order, actuator lag [s])
LOOPS = {
    "hanging3-filter3-lag": ("hanging3", "differentiator", 40.0, 3, 0.004),
    "hanging3-filter1-nolag": ("hanging3", "differentiator", 60.0, 1, 0.0),
    "threelink_2in-kalman-lag": ("threelink_2in", "kalman", 50.0, 1, 0.003),
    "threelink_2in-raw-nolag": ("threelink_2in", "differentiator", 0.0, 1, 0.0),
}


def _model(arm, pose=None, **robot):
    urdf, pose0, *_ = ARMS[arm]
    robot = Robot.load(ROOT / "robots" / urdf, **robot)
    return linearize(robot, np.array(pose0 if pose is None else pose), TS, find_equilibrium=True)


def _controller(arm, estimator="differentiator", lm=None, **mpc):
    _, _, Q, S, R, Np, u_max = ARMS[arm]
    lm = _model(arm) if lm is None else lm
    y0 = lm.y0.tolist() if lm.n_out > 1 else float(lm.y0[0])
    cfg = MPCConfig(**{"Np": Np, "Nc": 3, "Q": Q, "S": S, "R": R, "u_max": u_max, "output": "linear", **mpc})
    ctx = ControllerContext(lm, Quintic(start=y0, stop=y0, move_time=1.0), 400, mpc=cfg,
                            estimator=EstimatorConfig(kind=estimator), encoder_resolution=RES)
    return make_controller("std", ctx)


def _loop(name):
    arm, est, hz, order, lag = LOOPS[name]
    ctrl = _controller(arm, est)
    sens = SensorConfig(encoder_ppr=0, speed_filter_hz=hz, speed_filter_order=order)
    return ctrl, sens, lag


def _plant(plm, lag):
    """(Phi, Gam) of [x_d; tau - u0] with the first-order lag, ZOH on u (scipy's expm)."""
    n, m = plm.n, plm.n_in
    if lag:
        Ac = np.block([[plm.Ac, plm.Bc], [np.zeros((m, 2 * n)), -np.eye(m) / lag]])
        Bc = np.vstack([np.zeros((2 * n, m)), np.eye(m) / lag])
    else:
        Ac, Bc = plm.Ac, plm.Bc
    k = Ac.shape[0]
    E = expm(np.block([[Ac, Bc], [np.zeros((m, k + m))]]) * TS)
    return E[:k, :k], E[:k, k:]


def _run(ctrl, sens, lag, W, plm=None):
    """The loop run with the controller's and the sensors' own code, from rest at q0,
    angle noise W[k] added to the measured angles: (u - u0, tau - u0, q - q0) per step."""
    lm = ctrl.lm
    plm = lm if plm is None else plm
    n, m = lm.n, lm.n_in
    Phi, Gam = _plant(plm, lag)
    sen = Sensors(sens, TS, n)
    sen.reset(lm.q0)
    ctrl.reset(sen.q_meas, sen.v_est, u_prev=lm.u0, n_steps=len(W))
    p = np.zeros(Phi.shape[0])
    U, T, Q = np.zeros((len(W), m)), np.zeros((len(W), m)), np.zeros((len(W), n))
    for k, w in enumerate(W):
        sen.measure(lm.q0 + p[:n] + w)
        u = ctrl.step(k, sen.q_meas, sen.v_est) - lm.u0
        U[k], Q[k] = u, p[:n]
        T[k] = p[2 * n:] if lag else u
        p = Phi @ p + Gam @ u
    return U, T, Q


def _predict(loop, W):
    s = np.zeros(loop.A.shape[0])
    U, T, Q = [], [], []
    for w in W:
        U.append(loop.Cu @ s + loop.Du @ w)
        T.append(loop.Ct @ s + loop.Dt @ w)
        Q.append(s[loop.q_rows])
        s = loop.A @ s + loop.Bw @ w
    return np.array(U), np.array(T), np.array(Q)


def _noise(n, steps=40, seed=0):
    return 1e-6 * np.random.default_rng(seed).standard_normal((steps, n))


# ------------------------------------------------------------ the loop, step by step
@pytest.mark.parametrize("name", LOOPS)
def test_closed_loop_is_the_controller_and_sensors_run_step_by_step(name):
    """u, the applied torque and q of the loop's matrices driven by angle noise equal the
    controller's own steps on the plant discretised here (ZOH on u through the lag)."""
    ctrl, sens, lag = _loop(name)
    W = _noise(ctrl.lm.n)
    U, T, Q = _run(ctrl, sens, lag, W)
    loop = closed_loop(ctrl.linear_feedback(), Sensors(sens, TS, ctrl.lm.n), lag)
    Up, Tp, Qp = _predict(loop, W)
    assert np.max(np.abs(U)) > 1e-7 and np.max(np.abs(Q)) > 1e-9  # the noise moves the arm
    np.testing.assert_allclose(Up, U, rtol=1e-7, atol=1e-9 * np.max(np.abs(U)))
    np.testing.assert_allclose(Tp, T, rtol=1e-7, atol=1e-9 * np.max(np.abs(T)))
    np.testing.assert_allclose(Qp, Q, rtol=1e-7, atol=1e-9 * np.max(np.abs(Q)))
    assert loop.ts == TS
    # its states (the module's docstring): plant [x_d; tau], the sensors' last angle and
    # filter states or the Kalman estimate, x_d(k-1), u(k-1); no unused state
    arm, est, hz, order, _ = LOOPS[name]
    n, m = ctrl.lm.n, ctrl.lm.n_in
    own = (n + (order * n if hz > 0 else 0)) if est == "differentiator" else 2 * n
    assert loop.A.shape == (2 * n + (m if lag else 0) + own + 2 * n + m,) * 2


def test_closed_loop_with_a_different_plant_model_runs_that_plant():
    """plant_lm: the plant part of the loop is the other model, the controller's is not."""
    ctrl, sens, lag = _loop("hanging3-filter3-lag")
    plm = _model("hanging3", [0.7, 0.0, 0.0])  # the same arm, linearised elsewhere
    W = _noise(ctrl.lm.n, seed=1)
    U, T, Q = _run(ctrl, sens, lag, W, plm=plm)
    loop = closed_loop(ctrl.linear_feedback(), Sensors(sens, TS, ctrl.lm.n), lag, plant_lm=plm)
    Up, _, Qp = _predict(loop, W)
    np.testing.assert_allclose(Up, U, rtol=1e-7, atol=1e-9 * np.max(np.abs(U)))
    np.testing.assert_allclose(Qp, Q, rtol=1e-7, atol=1e-9 * np.max(np.abs(Q)))
    own = closed_loop(ctrl.linear_feedback(), Sensors(sens, TS, ctrl.lm.n), lag)
    assert not np.allclose(own.A, loop.A)


def test_a_frozen_loop_is_the_loop_of_the_controller_built_on_that_model():
    """gains = Gains(model, K_x) of another pose gives the loop of a controller built there."""
    lm2 = _model("threelink_2in", [0.5, -0.9, 0.1])
    here, there = _controller("threelink_2in"), _controller("threelink_2in", lm=lm2)
    sensors = Sensors(SensorConfig(encoder_ppr=0, speed_filter_hz=50.0), TS, lm2.n)
    frozen = closed_loop(here.linear_feedback(), sensors, 0.003, gains=Gains(lm2, there.K_x))
    direct = closed_loop(there.linear_feedback(), sensors, 0.003)
    np.testing.assert_allclose(frozen.A, direct.A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(frozen.Cu, direct.Cu, rtol=1e-12, atol=1e-12)
    assert not np.allclose(closed_loop(here.linear_feedback(), sensors, 0.003).A, direct.A)


# ---------------------------------------------------------- poles, growth, mode, noise
def _kron_lyapunov(A, Qn):
    """P = A P A' + Qn from vec(P) = (I - A (x) A)^-1 vec(Qn) (the oracle)."""
    k = A.shape[0]
    return np.linalg.solve(np.eye(k * k) - np.kron(A, A), Qn.reshape(-1)).reshape(k, k)


@pytest.mark.parametrize("name", ["hanging3-filter3-lag", "threelink_2in-kalman-lag", "threelink_2in-raw-nolag"])
def test_analyze_loop_poles_mode_and_quantisation_against_independent_oracles(name):
    ctrl, sens, lag = _loop(name)
    lm = ctrl.lm
    sensors = Sensors(sens, TS, lm.n)
    loop = closed_loop(ctrl.linear_feedback(), sensors, lag)
    a = analyze_loop("std", ctrl.linear_feedback(), sensors, lag, RES)
    lam = np.linalg.eigvals(loop.A)
    dom = lam[np.argmax(np.abs(lam))]
    rho = np.abs(dom)
    assert a.stable and rho < 1.0  # these loops are stable: the noise budget is finite
    assert a.spectral_radius == pytest.approx(rho, rel=1e-12)
    assert a.growth_rate_per_s == pytest.approx(np.log(rho) / TS, rel=1e-9)
    assert a.dominant_hz == pytest.approx(abs(np.angle(dom)) / (2 * np.pi * TS), rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(np.sort_complex(a.poles), np.sort_complex(lam), rtol=1e-9, atol=1e-12)
    assert np.all(np.diff(np.abs(a.poles)) <= 1e-12)  # largest first
    # the dominant mode: the eigenvector's joint rows, largest 1; passive share of its energy
    w, V = np.linalg.eig(loop.A)
    v = np.abs(V[: lm.n, np.argmax(np.abs(w))])
    shape = v / v.max()
    assert list(a.mode_shape) == list(lm.robot.joint_names)
    np.testing.assert_allclose(list(a.mode_shape.values()), shape, rtol=1e-6, atol=1e-9)
    share = np.sum(shape[lm.robot.passive] ** 2) / np.sum(shape**2)
    assert a.passive_share == pytest.approx(share, rel=1e-6, abs=1e-12)
    # quantisation: white angle noise res^2/12 on each encoder through the loop
    W = RES**2 / 12 * np.eye(lm.n)
    P = _kron_lyapunov(loop.A, loop.Bw @ W @ loop.Bw.T)
    var_u = np.diag(loop.Cu @ P @ loop.Cu.T + loop.Du @ W @ loop.Du.T)
    var_t = np.diag(loop.Ct @ P @ loop.Ct.T + loop.Dt @ W @ loop.Dt.T)
    np.testing.assert_allclose(a.quantization_torque_rms_nm, np.sqrt(var_u), rtol=1e-6)
    np.testing.assert_allclose(a.quantization_torque_applied_rms_nm, np.sqrt(var_t), rtol=1e-6)
    if lag:  # the lag filters the command: less torque reaches the arm
        assert np.all(np.sqrt(var_t) < np.sqrt(var_u))
    u_max = np.atleast_1d(ARMS[LOOPS[name][0]][6])
    np.testing.assert_allclose(a.quantization_torque_pct, 100 * np.sqrt(var_u) / u_max, rtol=1e-6)
    assert list(a.quantization_angle_rms_rad) == list(lm.robot.joint_names)
    np.testing.assert_allclose(list(a.quantization_angle_rms_rad.values()), np.sqrt(np.diag(P)[: lm.n]), rtol=1e-6)
    assert a.horizon_s == pytest.approx(ctrl.config.Np * TS)
    assert a.controller == "std" and not a.marginal


def test_the_quantisation_torque_is_the_rms_of_the_noise_driven_loop():
    """Monte-Carlo check of the variance: the loop's own matrices driven by white noise
    of variance res^2/12 over many runs in parallel (a second, statistical oracle)."""
    ctrl, sens, lag = _loop("threelink_2in-kalman-lag")
    sensors = Sensors(sens, TS, ctrl.lm.n)
    loop = closed_loop(ctrl.linear_feedback(), sensors, lag)
    a = analyze_loop("std", ctrl.linear_feedback(), sensors, lag, RES)
    rng = np.random.default_rng(5)
    runs, steps = 400, 1500
    S = np.zeros((loop.A.shape[0], runs))
    sig = RES / np.sqrt(12)
    for _ in range(steps):
        w = sig * rng.standard_normal((ctrl.lm.n, runs))
        u, t = loop.Cu @ S + loop.Du @ w, loop.Ct @ S + loop.Dt @ w
        S = loop.A @ S + loop.Bw @ w
    # the last step's samples, one per run (independent runs, the loop at steady state)
    np.testing.assert_allclose(np.sqrt(np.mean(u**2, axis=1)), a.quantization_torque_rms_nm, rtol=0.15)
    np.testing.assert_allclose(np.sqrt(np.mean(t**2, axis=1)), a.quantization_torque_applied_rms_nm, rtol=0.15)


def test_an_unstable_loop_has_infinite_noise_and_no_noise_without_quantisation():
    ctrl = _controller("hanging3", Np=60)  # a real unstable pole (0 Hz)
    sensors = Sensors(SensorConfig(encoder_ppr=0, speed_filter_hz=40.0, speed_filter_order=2), TS, ctrl.lm.n)
    loop = closed_loop(ctrl.linear_feedback(), sensors, 0.004)
    w, V = np.linalg.eig(loop.A)
    i = np.argmax(np.abs(w))
    rho = np.abs(w[i])
    assert rho > 1.0 and w[i].imag == 0.0
    a = analyze_loop("std", ctrl.linear_feedback(), sensors, 0.004, RES)
    assert not a.stable and a.spectral_radius == pytest.approx(rho, rel=1e-12)
    assert a.growth_rate_per_s == pytest.approx(np.log(rho) / TS, rel=1e-9) and a.growth_rate_per_s > 0
    assert a.dominant_hz == 0.0
    # a real mode: its eigenvector alone (the next one is another mode)
    v = np.abs(V[: ctrl.lm.n, i])
    np.testing.assert_allclose(list(a.mode_shape.values()), v / v.max(), rtol=1e-6, atol=1e-9)
    assert a.quantization_torque_rms_nm == [np.inf] and a.quantization_torque_applied_rms_nm == [np.inf]
    assert a.quantization_torque_pct == [np.inf]
    assert all(v == np.inf for v in a.quantization_angle_rms_rad.values())
    assert a.warnings()[0].startswith("the linear closed loop is unstable")
    none = analyze_loop("std", ctrl.linear_feedback(), sensors, 0.004, 0.0)
    assert none.quantization_torque_rms_nm == [0.0] and none.quantization_torque_pct == [0.0]
    assert none.quantization_torque_applied_rms_nm == [0.0]
    assert list(none.quantization_angle_rms_rad.values()) == [0.0] * ctrl.lm.n
    stable = _controller("hanging3")
    z = analyze_loop("std", stable.linear_feedback(), sensors, 0.004, 0.0)
    assert z.stable and z.quantization_torque_rms_nm == [0.0]
    assert list(z.quantization_angle_rms_rad.values()) == [0.0] * ctrl.lm.n


def test_analyze_loop_of_a_frozen_segment_is_the_analysis_of_that_segment():
    lm2 = _model("threelink_2in", [0.5, -0.9, 0.1])
    here, there = _controller("threelink_2in"), _controller("threelink_2in", lm=lm2)
    sensors = Sensors(SensorConfig(encoder_ppr=0, speed_filter_hz=50.0), TS, lm2.n)
    frozen = analyze_loop("std", here.linear_feedback(), sensors, 0.003, RES, gains=Gains(lm2, there.K_x))
    direct = analyze_loop("std", there.linear_feedback(), sensors, 0.003, RES)
    own = analyze_loop("std", here.linear_feedback(), sensors, 0.003, RES)
    assert frozen.spectral_radius == pytest.approx(direct.spectral_radius, rel=1e-12)
    assert frozen.spectral_radius != pytest.approx(own.spectral_radius, rel=1e-6)
    np.testing.assert_allclose(frozen.quantization_torque_rms_nm, direct.quantization_torque_rms_nm, rtol=1e-9)


# ----------------------------------------------------------------- the horizon sums
class _VF:
    def __init__(self, A, B, C):
        self.A, self.B, self.C = A, B, C


def _direct_sums(vf, n_max):
    out, x, s = [], vf.B.copy(), np.zeros((vf.C.shape[0], vf.B.shape[1]))
    for _ in range(n_max):
        s = s + vf.C @ x
        out.append(s)
        x = vf.A @ x
    return np.array(out)


@pytest.mark.parametrize("arm", ARMS)
def test_horizon_sum_is_the_sum_of_the_step_response_and_the_sign_step_is_found(arm):
    ctrl = _controller(arm)
    vf = ctrl.vf
    n_max = 300
    H = horizon_sum(vf, n_max)
    ref = _direct_sums(vf, n_max)
    assert H.shape == (n_max, vf.C.shape[0], vf.B.shape[1])
    np.testing.assert_allclose(H, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))
    # the step from which the sign of det H stays final, found by walking back
    d = np.sign(np.linalg.det(ref))
    N = n_max
    while N > 1 and d[N - 2] == d[-1]:
        N -= 1
    assert final_sign_step(H) == N


@pytest.mark.parametrize("n_max", [1, 31, 32, 33, 64, 101])
@pytest.mark.parametrize("block", [1, 7, 32, 500])
def test_horizon_sum_in_blocks_is_the_step_by_step_sum(n_max, block):
    """The responses are computed ``block`` steps at a time (A^block applied to a block):
    every block size, with n_max below, at and past a block boundary, gives the sums
    (two inputs and two outputs)."""
    vf = _controller("threelink_2in").vf
    ref = _direct_sums(vf, n_max)
    H = horizon_sum(vf, n_max, block=block)
    assert H.shape == ref.shape
    np.testing.assert_allclose(H, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


def test_final_sign_step_of_a_non_minimum_phase_system():
    """s(i) = C A^(i-1) B of a stable system with one positive and one negative mode: the
    horizon sum starts negative and turns positive at a step computed here by hand."""
    A = np.diag([0.5, 0.9])
    B = np.array([[1.0], [1.0]])
    C = np.array([[-2.0, 1.0]])  # sum: -2 (1 - 0.5^N)/0.5 + (1 - 0.9^N)/0.1
    vf = _VF(A, B, C)
    H = horizon_sum(vf, 40)
    N = np.arange(1, 41)
    np.testing.assert_allclose(H[:, 0, 0], -4 * (1 - 0.5**N) + 10 * (1 - 0.9**N), rtol=1e-12)
    first = int(N[np.flatnonzero(-4 * (1 - 0.5**N) + 10 * (1 - 0.9**N) > 0)[0]])
    assert first > 1 and final_sign_step(H) == first
    # two inputs and outputs, a sign flip of det H at step 3 then back at 6
    d = np.array([1.0, 1.0, -1.0, -2.0, -1.0, 3.0, 2.0, 1.0])
    H2 = np.array([np.diag([x, 1.0]) for x in d])
    assert final_sign_step(H2) == 6
    assert final_sign_step(H2[:2]) == 1  # the sign never changes
    assert final_sign_step(np.array([np.diag([-1.0, 1.0]), np.diag([1.0, 1.0])])) == 2


@pytest.mark.parametrize("Np, n_max", [(60, 1000), (300, 1200)])
def test_the_analysis_reports_the_final_sign_step_of_its_model(Np, n_max):
    """final_sign_s = (first step of the final sign) Ts, over max(4 Np, 2 s / Ts) steps:
    2 s / Ts = 1000 steps, or 4 Np when longer; kept on the model under that length."""
    ctrl = _controller("threelink_2in", Np=Np)
    sensors = Sensors(SensorConfig(encoder_ppr=0), TS, ctrl.lm.n)
    a = analyze_loop("std", ctrl.linear_feedback(), sensors, 0.003, RES)
    ref = _direct_sums(ctrl.vf, n_max)
    d = np.sign(np.linalg.det(ref))
    N = n_max
    while N > 1 and d[N - 2] == d[-1]:
        N -= 1
    assert a.final_sign_s == pytest.approx(N * TS)
    assert ctrl.lm._final_sign_steps == {n_max: N}


# ------------------------------------------------------------- verdict, hints, JSON
def _analysis(**kw):
    base = dict(controller="std", stable=True, spectral_radius=0.99, growth_rate_per_s=-5.0, dominant_hz=3.0,
                poles=np.array([0.99 + 0.01j, 0.5]), mode_shape={"a": 1.0, "b": 0.25}, passive_share=0.2,
                quantization_torque_rms_nm=[0.01, 0.02], quantization_torque_pct=[1.0, 2.0],
                quantization_torque_applied_rms_nm=[0.009, 0.019], quantization_torque_applied_pct=[0.9, 1.9],
                quantization_angle_rms_rad={"a": 1e-4, "b": 2e-4}, final_sign_s=0.05, horizon_s=0.1)
    base.update(kw)
    return Analysis(**base)


def test_status_is_exactly_one_of_stable_marginal_unstable():
    assert _analysis().status == "stable"
    assert _analysis(spectral_radius=1.0 - 2 * MARGINAL).status == "stable"
    assert _analysis(spectral_radius=1.0 - MARGINAL).status == "marginal"
    assert _analysis(quantization_torque_applied_rms_nm=[np.inf, 0.1]).status == "marginal"  # no covariance
    assert _analysis(stable=False, spectral_radius=1.01).status == "unstable"
    for a in (_analysis(), _analysis(spectral_radius=1.0 - MARGINAL), _analysis(stable=False, spectral_radius=1.01)):
        d = a.to_dict()
        flags = [d["stable"], d["marginal"], d["unstable"]]
        assert flags.count(True) == 1 and d[d["status"]] is True


def test_marginal_and_warnings_at_their_thresholds():
    assert not _analysis(spectral_radius=1.0 - 2 * MARGINAL).marginal
    assert _analysis(spectral_radius=1.0 - MARGINAL).marginal
    assert _analysis().warnings() == []
    w = _analysis(spectral_radius=1.0 - MARGINAL / 2, growth_rate_per_s=-0.1, dominant_hz=6.25,
                  passive_share=0.8).warnings()
    assert w == ["the linear closed loop is marginal: dominant pole |z| = 0.99995, -0.10 /s at 6.25 Hz "
                 "(80 % passive-joint motion)"]
    w = _analysis(stable=False, spectral_radius=1.01, growth_rate_per_s=2.5, passive_share=0.5).warnings()
    assert w == ["the linear closed loop is unstable: dominant pole |z| = 1.01000, +2.50 /s at 3.00 Hz"]
    # the applied torque (after the actuator lag) is what the warning and the rules use
    w = _analysis(quantization_torque_applied_rms_nm=[0.01, 0.3], quantization_torque_applied_pct=[10.0, 10.5],
                  quantization_torque_pct=[50.0, 50.0]).warnings()
    assert w == ["encoder quantisation alone causes 0.3 N m RMS of applied torque on input 1 (10 % of its effort limit)"]
    assert _analysis(quantization_torque_applied_pct=[np.inf, 1.0]).warnings() == []


def test_to_dict_is_strict_json_of_every_field():
    d = _analysis(stable=False, spectral_radius=1.01, quantization_torque_rms_nm=[np.inf, 0.5],
                  quantization_torque_pct=[np.inf, 5.0], quantization_torque_applied_rms_nm=[np.nan, 0.4],
                  quantization_torque_applied_pct=[np.nan, 4.0],
                  quantization_angle_rms_rad={"a": np.inf, "b": 1e-3}, hints=["h"], notes=["n"],
                  diagnosis=["d"], effort_units=("N m", "N"), robust_growth_per_s=np.inf, robust_hz=13.5,
                  passive_joints=("b",)).to_dict()
    assert d == {
        "controller": "std", "status": "unstable", "stable": False, "marginal": False, "unstable": True,
        "spectral_radius": 1.01,
        "growth_rate_per_s": -5.0, "dominant_hz": 3.0, "dominant_mode": {"a": 1.0, "b": 0.25},
        "passive_share": 0.2, "poles": [[0.99, 0.01], [0.5, 0.0]],
        "quantization_torque_rms_nm": [None, 0.5], "quantization_torque_pct_effort": [None, 5.0],
        "quantization_torque_applied_rms_nm": [None, 0.4], "quantization_torque_applied_pct_effort": [None, 4.0],
        "quantization_angle_rms_rad": {"a": None, "b": 1e-3},
        "horizon_final_sign_s": 0.05, "horizon_s": 0.1, "hints": ["h"], "diagnosis": ["d"], "notes": ["n"],
        "effort_units": ["N m", "N"], "robust_growth_per_s": None, "robust_hz": 13.5, "passive_joints": ["b"],
    }
    assert _analysis(growth_rate_per_s=np.inf).to_dict()["growth_rate_per_s"] is None
    d = _analysis().to_dict()
    assert d["stable"] is True and d["marginal"] is False and d["unstable"] is False


def test_diagnosis_names_the_horizon_the_fast_oscillation_and_the_passive_mode():
    # threelink_2in with its spring 36 times stiffer: one mode near 60 Hz, so that a
    # dominant pole above 30 Hz can be next to a mode or not
    ctrl = _controller("threelink_2in", lm=_model("threelink_2in", stiffness_scale=36.0), Np=25)  # Ts = 2 ms
    (f,) = [mm.freq_hz for mm in ctrl.lm.modes()]
    assert 45.0 < f < 80.0
    assert _diagnosis(_analysis(), ctrl.linear_feedback(), 25) == []
    assert _diagnosis(_analysis(), ctrl.linear_feedback(), 27) == [
        "Np·Ts = 50 ms ends before the tip step response's horizon sum takes its final sign (54 ms): "
        "the gain has the wrong sign"]
    fast = ("the loop oscillates at {:.0f} Hz, faster than the arm's modes: the gains are too stiff for the speed "
            "estimate (the filtered difference) and the actuator lag")

    def loop_diag(n_sign=1, **kw):
        return _diagnosis(_analysis(**{"stable": False, "spectral_radius": 1.01, "passive_share": 0.2, **kw}),
                          ctrl.linear_feedback(), n_sign)

    assert loop_diag(dominant_hz=1.5 * f) == [fast.format(1.5 * f)]
    assert loop_diag(dominant_hz=1.2 * f) == []  # next to the mode (within 35 %)
    assert loop_diag(dominant_hz=0.5 * f) == []  # below 30 Hz
    assert loop_diag(dominant_hz=30.0) == [] and loop_diag(dominant_hz=30.5) == [fast.format(30.5)]
    # marginal counts, a decaying loop does not
    assert _diagnosis(_analysis(spectral_radius=1 - MARGINAL, dominant_hz=1.5 * f), ctrl.linear_feedback(), 1) == [fast.format(1.5 * f)]
    assert _diagnosis(_analysis(dominant_hz=1.5 * f), ctrl.linear_feedback(), 1) == []
    # a Kalman filter is named as such: nothing says "use kalman" when it is in effect
    kal = _controller("threelink_2in", lm=ctrl.lm, Np=25, estimator="kalman")
    (d,) = _diagnosis(_analysis(stable=False, spectral_radius=1.01, dominant_hz=1.5 * f), kal.linear_feedback(), 1)
    assert "(the Kalman filter)" in d and "kalman\"" not in d
    passive = ("the dominant mode (1.00 Hz) is mostly passive-joint motion, which a tip-only cost barely sees")
    assert loop_diag(dominant_hz=1.0, passive_share=0.6) == [passive]
    assert loop_diag(dominant_hz=1.0, passive_share=0.5) == []
    assert loop_diag(dominant_hz=0.5, passive_share=0.9) == []
    assert _diagnosis(_analysis(quantization_torque_applied_pct=[10.0, 12.4]), ctrl.linear_feedback(), 1) == []  # a warning


def test_a_mode_the_inputs_cannot_drive_gets_no_weight_to_damp_it():
    """hanging3 with its input matrix projected off the slowest mode's left eigenvector: that
    mode's controllability share is ~0, and a dominant mode there gets no advice to weight it."""
    lm = _model("hanging3")
    shares = controllability_shares(lm)
    assert max(c for _f, c in shares) == pytest.approx(1.0)
    assert all(0.0 <= c <= 1.0 for _f, c in shares)
    # make the input matrix miss the slowest mode: project B off its left eigenvector
    lam, V = np.linalg.eig(lm.Ac)
    W = np.linalg.inv(V)
    k = int(np.argmin([abs(x) if x.imag > 1e-9 else np.inf for x in lam]))
    w = W[k].conj()
    B = lm.Bc - np.outer(V[:, k], W[k] @ lm.Bc) - np.outer(V[:, k].conj(), W[k].conj() @ lm.Bc)
    lm2 = dataclasses.replace(lm, Bc=B.real)
    f_slow = abs(lam[k]) / (2 * np.pi)
    share = dict(controllability_shares(lm2))
    near = [c for f, c in share.items() if abs(f - f_slow) < 1e-6 * f_slow]
    assert near and near[0] < 1e-9
    assert abs(w @ lm2.Bc).max() < 1e-9 * abs(w @ lm.Bc).max()
    fb = _controller("hanging3").linear_feedback()
    fb = dataclasses.replace(fb, gains=dataclasses.replace(fb.gains, lm=lm2))  # the diagnosis reads the law's model
    (d,) = _diagnosis(_analysis(stable=False, spectral_radius=1.01, dominant_hz=f_slow, passive_share=0.9), fb, 1)
    assert "barely drive" in d and "no weight can damp it" in d


def test_noise_covariance_factor_is_the_lyapunov_solution_and_never_negative():
    rng = np.random.default_rng(3)
    n = 6
    T = rng.normal(size=(n, n))
    A = T @ np.diag(rng.uniform(-0.9, 0.9, n)) @ np.linalg.inv(T)
    G = rng.normal(size=(n, 2))
    L = noise_covariance_factor(A, G)
    P = L @ L.T
    # the Kronecker form of P = A P A' + G G' (an independent solve)
    vecP = np.linalg.solve(np.eye(n * n) - np.kron(A, A), (G @ G.T).reshape(-1))
    np.testing.assert_allclose(P, vecP.reshape(n, n), rtol=1e-7)
    # a loop of badly mixed scales with a pole near -1 (what a stiff gain on a torque
    # state gives): every variance of the factor is a sum of squares
    D = np.diag(10.0 ** np.arange(-6, 6, 2))
    A2 = D @ T @ np.diag([-0.999999, 0.5, 0.3, -0.2, 0.1, 0.0]) @ np.linalg.inv(T) @ np.linalg.inv(D)
    L2 = noise_covariance_factor(A2, D @ G)
    assert L2 is not None and np.all(np.sum(L2**2, axis=1) >= 0)
    P2 = L2 @ L2.T
    res = np.linalg.norm(P2 - A2 @ P2 @ A2.T - D @ G @ G.T @ D) / np.linalg.norm(P2)
    assert res < 1e-6
    assert noise_covariance_factor(np.diag([1.0001, 0.5]), np.ones((2, 1))) is None  # unstable: no covariance


# ------------------------------------------------------------------ the suggestion
def test_every_hint_is_a_set_that_the_analysis_checked():
    """The paper's Table 1 (unstable): the suggestion's --set, applied, meets every rule."""
    from mbctl import rules
    from mbctl.sweep import parse_value

    paper = ROOT / "studies" / "paper_fig2.toml"
    config = load_study(paper)
    a = analyze_study(config, hint=True)
    assert a.status == "unstable"
    (h,) = a.hints
    assert h.startswith("try --set ")
    sets = h[len("try "):h.index(":")].split("--set ")[1:]
    overrides = {}
    for item in sets:
        k, _, v = item.strip().partition("=")
        overrides[k] = parse_value(v)
    checked = analyze_study(load_study(paper, overrides))
    assert rules.meets(checked)
    assert f"{checked.growth_rate_per_s:.2f} /s" in h
    assert analyze_study(load_study(ROOT / "studies" / "paper_best.toml"), hint=True).hints == []  # meets: none


def test_no_hint_is_a_change_already_in_effect():
    from mbctl.analysis import suggestion_candidates

    arm = str(ROOT / "robots" / "threelink_2in.urdf")
    sets = {"mpc.Np": 90, "mpc.R": [0.04503, 0.09726], "estimator.kind": "kalman", "estimator.accel_noise": 5.0}
    config = study_for_urdf(arm, sets)
    for keys in suggestion_candidates(config, prepare(config).lm):
        current = {"mpc.Np": config.mpc.Np, "mpc.R": config.mpc.R, "estimator.kind": config.estimator.kind,
                   "estimator.accel_noise": config.estimator.accel_noise}
        assert any(current.get(k, object()) != v for k, v in keys.items())  # each changes something
        if keys.get("estimator.kind") == "kalman":
            assert keys["estimator.accel_noise"] != 5.0


def test_a_suggestion_that_finds_nothing_says_so():
    config = load_study(ROOT / "studies" / "paper_fig2.toml")
    text = suggest(config, prepare(config), "std", _trial, budget_s=0.0)
    assert text.startswith("no --set found: none of 0 changes tried")


# ------------------------------------------------------------- the study's analysis
PAPER = ROOT / "studies" / "paper_fig2.toml"
LINEAR_NOTE = ("linear analysis about q0 with the input box inactive; saturation, bench2's output "
               "band and the arm's nonlinearity are outside it")


def test_analyze_study_picks_the_controller_and_notes_bench2_and_the_plant_mismatch():
    nominal = analyze_study(load_study(PAPER))
    assert nominal.controller == "std" and nominal.notes == [LINEAR_NOTE]
    assert not any(h.startswith("try --set") for h in nominal.hints)  # no search unless asked
    config = load_study(PAPER, {"study.controllers": ["bench2", "erd"]})
    first = analyze_study(config)  # the first that is not bench2
    assert first.controller == "erd" and first.notes == [LINEAR_NOTE]
    bench2 = analyze_study(config, "bench2")
    assert bench2.controller == "bench2"
    assert bench2.notes == [LINEAR_NOTE, "bench2: the poles are those of std; its output band, when active, is "
                                         "outside this analysis"]
    assert bench2.spectral_radius == pytest.approx(nominal.spectral_radius, rel=1e-9)
    mismatch = "the plant part is the simulated arm (plant.* mismatch), the controller the nominal model"
    for key, value in (("plant.payload_scale", 1.2), ("plant.payload_delta", 0.02), ("plant.stiffness_scale", 1.3)):
        a = analyze_study(load_study(PAPER, {key: value}))
        assert a.notes == [LINEAR_NOTE, mismatch], key
        assert abs(a.spectral_radius - nominal.spectral_radius) > 1e-6, key
    # the stiffer plant's loop: the controller's model, the plant linearised from its own arm
    config = load_study(PAPER, {"plant.stiffness_scale": 1.3})
    prepared = prepare(config)
    ctrl = make_controller("std", controller_context(config, prepared))
    stiff = linearize(Robot.load(ROOT / "robots" / "twolink.urdf", stiffness_scale=1.3), ctrl.lm.q0, config.ts,
                      find_equilibrium=True)
    loop = closed_loop(ctrl.linear_feedback(), Sensors(config.sensors, config.ts, ctrl.lm.n), config.plant.actuator_tau, stiff)
    rho = np.max(np.abs(np.linalg.eigvals(loop.A)))
    assert analyze_study(config, "std", prepared, ctrl=ctrl).spectral_radius == pytest.approx(rho, rel=1e-12)


def test_a_relinearised_controller_is_analysed_at_its_worst_frozen_loop():
    config = load_study(PAPER, {"mpc.relinearize_every": 200})  # 13 segments along the move
    prepared = prepare(config)
    ctrl = make_controller("std", controller_context(config, prepared))
    frozen = ctrl.linear_feedback().frozen
    sensors = Sensors(config.sensors, config.ts, ctrl.lm.n)
    tau = config.plant.actuator_tau
    radii = [np.max(np.abs(np.linalg.eigvals(closed_loop(ctrl.linear_feedback(), sensors, tau, gains=f).A))) for f in frozen]
    at_q0 = np.max(np.abs(np.linalg.eigvals(closed_loop(ctrl.linear_feedback(), sensors, tau).A)))
    picks = set(np.linspace(0, len(frozen) - 1, 8).round().astype(int).tolist()) | {int(np.argmax(radii))}
    assert len(frozen) > 8 and np.ptp(radii) > 1e-4
    a = analyze_study(config, "std", prepared, ctrl=ctrl)
    assert a.spectral_radius == pytest.approx(max(radii), rel=1e-12) and a.controller == "std"
    assert a.notes == [LINEAR_NOTE,
                       f"scheduled controller: the worst of {len(frozen)} frozen-time loops along the plan (spectral "
                       f"radius of each; the full analysis of {len(picks)} of them); at q0 the spectral radius is "
                       f"{at_q0:.6f}"]


def test_a_relinearised_controller_on_a_mismatched_plant_runs_that_plant_at_every_segment():
    """plant.* mismatch and a schedule: each frozen loop's plant is the simulated arm
    linearised at that segment's pose (here from its own Robot.load)."""
    config = load_study(PAPER, {"mpc.relinearize_every": 600, "plant.stiffness_scale": 1.3})
    prepared = prepare(config)
    ctrl = make_controller("std", controller_context(config, prepared))
    sensors = Sensors(config.sensors, config.ts, ctrl.lm.n)
    stiff = Robot.load(ROOT / "robots" / "twolink.urdf", stiffness_scale=1.3)
    radii = [np.max(np.abs(np.linalg.eigvals(closed_loop(
        ctrl.linear_feedback(), sensors, config.plant.actuator_tau, linearize(stiff, f.lm.q0, config.ts, find_equilibrium=True), f).A)))
        for f in ctrl.linear_feedback().frozen]
    a = analyze_study(config, "std", prepared, ctrl=ctrl)
    assert a.spectral_radius == pytest.approx(max(radii), rel=1e-12)
    assert a.notes[-1] == "the plant part is the simulated arm (plant.* mismatch), the controller the nominal model"
