"""The nonlinear MPC (mbctl/nmpc.py): known answers and the SQP's derivatives.

- About an equilibrium, with a small reference offset and no active constraint, the
  real-time iteration's first move equals the linear velocity-form MPC's on the same
  horizon, weights and reference (the nonlinear terms are second order in the offset).
- The Gauss-Newton gradient of the condensed QP equals the gradient of the cost of a
  nonlinear rollout of the same discretisation, by central finite differences, away
  from the equilibrium (a moving arm, a passive-speed and a rest-angle term on).
- The linear law of the pre-flight (``linear_law``) is the iteration's own derivative.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl.errors import ConfigError
from mbctl.estimators import EstimatorConfig
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig, MPCController
from mbctl.nmpc import NMPCConfig, NMPCController
from mbctl.references import make_reference
from mbctl.robot import Robot
from mbctl.trajectories import make_trajectory

ROBOTS = Path(__file__).resolve().parent.parent / "robots"


@pytest.fixture(scope="module")
def twolink():
    robot = Robot.load(ROBOTS / "twolink.urdf")
    return robot, linearize(robot, np.zeros(2), 1e-3)


def _reference(lm, name, Np, n_steps, offset=2e-6, move=0.05):
    y0 = float(lm.y0[0])
    traj = make_trajectory({"kind": "quintic", "start": y0, "stop": y0 + offset, "move_time": move,
                            "rest_time": 0.02})
    return make_reference(name, traj, lm.ts, Np, n_steps)


def _nmpc(lm, ref, cfg, estimator="differentiator"):
    u_max = np.array([3.2])
    return NMPCController(lm, ref, cfg, -u_max, u_max, EstimatorConfig(kind=estimator), 2 * np.pi / 4000)


@pytest.mark.parametrize("reference", ["preview", "std", "erd"])
def test_first_move_matches_linear_mpc_near_equilibrium(twolink, reference):
    """interval_steps = 1, intervals = Np, moves = Nc: the same QP as the linear MPC's to
    first order; the moves agree to 1e-5 relative (2 um reference offset, q at rest)."""
    robot, lm = twolink
    Np, Nc, k = 30, 4, 20
    lin_cfg = MPCConfig(Np=Np, Nc=Nc, Q=1.0, R=1e-3, S=2.0, u_max=3.2)
    lin = MPCController(lm, _reference(lm, reference, Np, 80), lin_cfg)
    nl = _nmpc(lm, _reference(lm, reference, Np, 80),
               NMPCConfig(intervals=Np, interval_steps=1, moves=Nc, Q=1.0, R=1e-3, S=2.0, order=12,
                          passive_weight=0.0, passive_rest_weight=0.0, passive_rest_angle_weight=0.0))
    q0, v0 = lm.q0.copy(), np.zeros(2)
    lin.reset(q0, v0, u_prev=lm.u0, n_steps=1)
    nl.reset(q0, v0, u_prev=lm.u0, n_steps=1)
    u_lin = lin.step(k, q0, v0).copy()
    u_nl = nl.step(k, q0, v0).copy()
    assert abs(u_lin[0] - lm.u0[0]) > 1e-7  # the reference offset asks for a move
    np.testing.assert_allclose(u_nl - lm.u0, u_lin - lm.u0, rtol=1e-5)


def _rollout_cost(c: NMPCController, x0, Um, ref, pin, psis=None):
    """J(U) = 1/2 sum Qw (y - r)^2 + 1/2 sum Wp v_p^2 + 1/2 sum Wq (q_p - q_rest)^2
    + 1/2 sum R (du)^2 of a nonlinear rollout of the controller's own discretisation
    x+ = x + Psi(x, u) f(x, u); with ``psis``, each interval's Psi frozen at those values.
    Returns (J, the Psi of each interval)."""
    from mbctl.kernels_nmpc import discretise

    n, N = c.n, c.N
    model, data = c.model, c.model.createData()
    x = x0.copy()
    work = [np.zeros((2 * n, 2 * n)) for _ in range(4)] + [np.zeros((2 * n, c.n_in)), np.zeros(2 * n)]
    J, used = 0.0, []
    for j in range(N):
        u = Um[c.blk[j]]
        tau = c.c - c.K @ x[:n] - c.D @ x[n:]
        tau[c.act] += u
        if psis is None:
            pin.computeABADerivatives(model, data, x[:n], x[n:], tau)
            discretise(x, data.ddq, data.ddq_dq, data.ddq_dv, data.Minv, c.act, c.K, c.D, c.dt, c.config.order,
                       c.squarings, *work)
            used.append(work[2].copy())
            x = work[5].copy()
        else:
            a = pin.aba(model, data, x[:n], x[n:], tau)
            x = x + psis[j] @ np.concatenate([x[n:], a])
        y = c.robot.outputs(x[:n])
        J += 0.5 * np.sum(c.Qw[j] * (y - ref[j]) ** 2)
        J += 0.5 * np.sum(c.Wp[j] * x[n + c.pas] ** 2)
        J += 0.5 * np.sum(c.Wq[j] * (x[c.pas] - c.q_rest) ** 2)
    prev = c.u_prev
    for b in range(c.nM):
        J += 0.5 * np.sum(c.Rw * (Um[b] - prev) ** 2)
        prev = Um[b]
    return J, used


def test_gauss_newton_gradient_matches_finite_differences(twolink):
    """On a moving arm with every cost term on: the condensed QP's gradient g equals the
    central finite differences of the cost of a nonlinear rollout with each interval's
    Psi held at the plan's (the derivative the RTI uses: Ad = I + Psi A, Bd = Psi B, the
    exponential-Euler step's own dependence of Psi on the state left out), and H is
    symmetric positive definite. Without holding Psi the gradient differs by the left-out
    term, under 1 % here."""
    import pinocchio as pin

    robot, lm = twolink
    cfg = NMPCConfig(intervals=8, interval_steps=5, moves=3, Q=3.0, R=2e-3, S=5.0, passive_weight=1e-4,
                     passive_rest_weight=3e-4, passive_rest_angle_weight=1e-2)
    c = _nmpc(lm, _reference(lm, "preview", 40, 200, offset=0.05, move=0.1), cfg)
    c.reset(np.array([0.2, -0.05]), np.zeros(2), u_prev=np.array([0.01]), n_steps=1)
    c = c.horizon
    c.Wq[4:] = c._wa  # the rest-angle and rest-speed terms on the last nodes
    c.Wp[4:] = c._wp + c._wr
    x0 = np.array([0.2, -0.05, 0.4, -0.7])
    Um = np.array([[0.02], [-0.01], [0.03]])
    ref = np.full((c.N, 1), float(lm.y0[0]) + 0.02)
    # a consistent plan (no gaps): the rollout of Um from x0
    _, psis = _rollout_cost(c, x0, Um, ref, pin)
    c.Um[:] = Um
    x = x0.copy()
    c.X[0] = x
    data = c.model.createData()
    for j in range(c.N):
        tau = c.c - c.K @ x[:2] - c.D @ x[2:]
        tau[c.act] += Um[c.blk[j]]
        x = x + psis[j] @ np.concatenate([x[2:], pin.aba(c.model, data, x[:2], x[2:], tau)])
        c.X[j + 1] = x
    c.evaluate()
    A, T, Psi, Ad, Bd, F = c._work[0], c._work[1], c._work[2], c._work[3], c._work[5], c._work[6]
    from mbctl.kernels_nmpc import nmpc_condense

    nmpc_condense(c.X, c.Um, c.blk, c.ACC, c.DQ, c.DV, c.MI, c.Y, c.CJ, ref, c.Qw, c.pas, c.Wp, c.Wq, c.q_rest,
                  c.Rw, c.u_prev, c.act, c.K, c.D, c.dt, cfg.order, c.squarings, c.Xaff, c.S, c.H, c.g, A, T, Psi, Ad, Bd, F,
                  c._grow)
    assert np.abs(c.Xaff).max() < 1e-12  # the plan is consistent: no gaps
    eps = 1e-6

    def fd(frozen):
        out = np.zeros(c.nU)
        for i in range(c.nU):
            dU = np.zeros(c.nU)
            dU[i] = eps
            jp, _ = _rollout_cost(c, x0, Um + dU.reshape(Um.shape), ref, pin, frozen)
            jm, _ = _rollout_cost(c, x0, Um - dU.reshape(Um.shape), ref, pin, frozen)
            out[i] = (jp - jm) / (2 * eps)
        return out

    held = fd(psis)
    np.testing.assert_allclose(c.g, held, rtol=1e-6, atol=1e-9 * np.abs(held).max())
    full = fd(None)
    assert np.max(np.abs(c.g - full)) < 0.01 * np.max(np.abs(full))
    assert np.max(np.abs(c.g - full)) > 1e-8 * np.max(np.abs(full))  # the left-out term is there
    Hu = c.H[:, : c.nU]
    np.testing.assert_allclose(Hu, Hu.T, atol=1e-12 * np.abs(Hu).max())
    assert np.all(np.linalg.eigvalsh(Hu) > 0)


def test_linear_law_is_the_iterations_derivative(twolink):
    """linear_law's K_x predicts the first move for a small state offset at rest."""
    robot, lm = twolink
    cfg = NMPCConfig(intervals=10, interval_steps=5, moves=4, R=1e-3)
    c = _nmpc(lm, _reference(lm, "std", 50, 100), cfg)
    c.reset(lm.q0, np.zeros(2), u_prev=lm.u0, n_steps=1)
    K_x, K_u, K_d = c.linear_law()
    assert np.all(np.isfinite(K_x)) and abs(K_u[0, 0]) > 0
    dx = np.array([2e-6, -1e-6, 3e-6, 1e-6])
    h = c.horizon
    h.X[:] = np.concatenate([lm.q0, np.zeros(2)])
    h.X[0] += dx
    h.Um[:] = lm.u0
    h.u_prev[:] = lm.u0
    h.dhat[:] = 0.0
    h.iterate(0, np.tile(lm.y0, (c.N, 1)))  # the whole iteration about the offset state
    np.testing.assert_allclose(h.Um[0] - lm.u0, K_x @ dx, rtol=1e-5)


def test_split_feedback_is_the_iteration_linearised_in_the_correction(twolink):
    """The split RTI: preparing about a predicted first node and disturbance, then feeding
    back the corrections dx0 and dd linearly (through S's columns of each), gives the move
    of the whole iteration prepared at the corrected values, up to the Gauss-Newton
    model's own approximation (Ad = I + Psi A leaves out Psi's dependence on the state:
    a few 1e-5 of the correction's effect here)."""
    robot, lm = twolink
    cfg = NMPCConfig(intervals=10, interval_steps=5, moves=4, R=1e-3, passive_weight=1e-4)
    c = _nmpc(lm, _reference(lm, "std", 50, 100), cfg)
    c.reset(lm.q0, np.zeros(2), u_prev=lm.u0, n_steps=1)
    h = c.horizon
    rng = np.random.default_rng(3)
    X = np.concatenate([lm.q0, np.zeros(2)]) + 1e-3 * rng.standard_normal((h.N + 1, 4))
    Um = lm.u0 + 1e-3 * rng.standard_normal(h.Um.shape)
    ref = np.tile(lm.y0 + 1e-3, (h.N, 1))
    for dx, dd in ((1e-4 * rng.standard_normal(4), np.zeros(1)), (np.zeros(4), np.array([1e-4]))):
        h.X[:], h.Um[:], h.dhat[:] = X, Um, 1e-3
        h.X[0] += dx
        h.dhat += dd
        h.prepare(0, ref)
        h.feedback(np.zeros(4), np.zeros(1))
        whole = h.Um[0] + h.dU[:1]
        h.X[:], h.Um[:], h.dhat[:] = X, Um, 1e-3
        h.prepare(0, ref)
        h.feedback(np.zeros(4), np.zeros(1))
        uncorrected = h.Um[0] + h.dU[:1]
        h.feedback(dx, dd)
        split = h.Um[0] + h.dU[:1]
        moved = abs(whole - uncorrected)[0]
        assert moved > 1e-6  # the correction moves u
        assert abs(split - whole)[0] < 1e-3 * moved


@pytest.mark.parametrize("estimator", ["kalman", "differentiator"])
def test_split_and_unsplit_steps_agree_closely_at_rest(twolink, estimator):
    """nmpc.split = true and false, stepping the same measurements near rest with a small
    reference move: the same moves to within a small fraction (they differ at second
    order in the estimate's correction), and more than one iteration runs."""
    robot, lm = twolink
    out = {}
    for split in (False, True):
        cfg = NMPCConfig(intervals=10, interval_steps=5, moves=4, R=1e-3, split=split, iterations=2)
        c = _nmpc(lm, _reference(lm, "erd", 50, 100, offset=1e-4, move=0.05), cfg, estimator)
        c.reset(lm.q0, np.zeros(2), u_prev=lm.u0, n_steps=60)
        us = []
        for k in range(60):
            q = lm.q0 + np.array([1e-5 * np.sin(0.3 * k), 0.0])
            us.append(c.step(k, q, np.zeros(2)).copy())
        out[split] = np.array(us)
        assert np.all(c.log.status == 0)
    scale = np.abs(out[False] - lm.u0).max()
    assert scale > 1e-6
    assert np.abs(out[True] - out[False]).max() < 0.05 * scale


def test_box_is_met_and_solved_by_proxsuite(twolink):
    """A reference far away: the first moves saturate; the QP (ProxSuite) keeps the box."""
    robot, lm = twolink
    cfg = NMPCConfig(intervals=10, interval_steps=5, moves=4, R=1e-9, Q=1e3, passive_rest_weight=0.0,
                     passive_rest_angle_weight=0.0)  # the derived ones scale with Q and slow the move
    c = NMPCController(lm, _reference(lm, "std", 50, 100, offset=0.1), cfg, np.array([-0.005]),
                       np.array([0.005]), EstimatorConfig(), 0.0)
    c.reset(lm.q0, np.zeros(2), u_prev=lm.u0, n_steps=40)
    for k in range(30, 35):
        u = c.step(k, lm.q0, np.zeros(2))
        assert -0.005 - 1e-9 <= u[0] <= 0.005 + 1e-9
    assert np.any(c.log.status > 0)  # the QP ran
    assert abs(u[0]) > 0.0049


def test_config_errors():
    with pytest.raises(ConfigError, match="nmpc.moves"):
        NMPCConfig(intervals=5, moves=6)
    with pytest.raises(ConfigError, match="nmpc.R"):
        NMPCConfig(R=0.0)
    with pytest.raises(ConfigError, match="nmpc.split"):
        NMPCConfig(split="yes")


def test_tip_only_cost_that_swings_the_passive_joint_is_refused(twolink):
    """R = 1e-5 with no passive-joint term on the paper's arm: its first plan asks ~10 rad/s
    of joint_B per mm (measured to swing 0.09 rad at rest); refused in one line naming the
    keys. The same R with the rest-angle term, or with the derived passive weights (the
    defaults), is built."""
    robot, lm = twolink
    ref = _reference(lm, "std", 200, 10)
    args = (-np.array([3.2]), np.array([3.2]), EstimatorConfig(kind="kalman"), 2 * np.pi / 4000)
    cfg = NMPCConfig(interval_steps=10, moves=8, R=1e-5, passive_weight=0.0, passive_rest_weight=0.0,
                     passive_rest_angle_weight=0.0)
    with pytest.raises(ConfigError, match=r"nmpc.R = 1e-05 with nmpc.passive_weight = 0, .* joint_B at .* rad/s per mm"):
        NMPCController(lm, ref, cfg, *args)
    NMPCController(lm, ref, NMPCConfig(interval_steps=10, moves=8, R=1e-5, passive_weight=0.0, passive_rest_weight=0.0,
                                       passive_rest_angle_weight=1e-2), *args)
    c = NMPCController(lm, ref, NMPCConfig(interval_steps=10, moves=8, R=1e-3, passive_weight=0.0, passive_rest_weight=0.0,
                                           passive_rest_angle_weight=0.0), *args)  # probed, passes
    assert np.all(c.horizon.X == np.concatenate([lm.q0, np.zeros(2)])) and np.all(c.horizon.z == 0.0)
    NMPCController(lm, ref, NMPCConfig(interval_steps=10, moves=8, R=1e-5), *args)  # the derived passive weights
    with pytest.raises(ConfigError, match="nmpc.intervals"):
        NMPCConfig(intervals=0)


def test_nmpc_runs_in_a_study(tmp_path):
    """A short study with nmpc and nmpc_preview: ok, finite, the [nmpc] section read, the
    horizon recorded."""
    from mbctl.study import load_study, simulate

    study = tmp_path / "s.toml"
    study.write_text(f"""
[study]
robot = "{ROBOTS / 'twolink.urdf'}"
controllers = ["nmpc", "nmpc_preview"]
duration = 0.4
[reference]
kind = "quintic"
start = -0.137
stop = 0.137
move_time = 2.0
rest_time = 0.5
[estimator]
kind = "kalman"
accel_noise = 10.0
[nmpc]
intervals = 10
interval_steps = 20
moves = 8
R = 1e-4
""")
    cfg = load_study(study)
    assert cfg.section("nmpc").intervals == 10
    results, _ = simulate(cfg, horizon_every=50)
    for name, res in results.items():
        m = res.metrics
        assert m["status"] == "ok", (name, m)
        assert m["e_max_mm"] < 1.0
        assert np.all(np.isfinite(res.log.horizon_pred))
        assert res.log.horizon_pred.shape[1] == 200

    # the study's header names [nmpc]'s design for the nmpc rows, and [mpc]'s for the others only
    from typer.testing import CliRunner

    from mbctl.cli import app

    text = study.read_text().replace("duration = 0.4", "duration = 0.05").replace(
        'controllers = ["nmpc", "nmpc_preview"]', 'controllers = ["nmpc", "std"]')
    study.write_text(text)
    res = CliRunner().invoke(app, ["study", str(study), "--no-record", "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("study "))
    assert "std: Np = " in lines[head] and "nmpc" not in lines[head].split(":")[1]
    assert lines[head + 1].startswith("nmpc: [nmpc] 10 intervals x 20 ms (horizon 200 ms), 8 moves")
    assert "R = 0.0001" in lines[head + 1]
    res = CliRunner().invoke(app, ["analyze", str(study), "--ctrl", "nmpc"])
    assert res.exit_code == 0, res.output
    first = res.output.splitlines()[0]
    assert "[nmpc] 10 intervals x 20 ms" in first and "Nc = " not in first, first


def test_tune_grid_and_linear_pass_of_nmpc():
    """mbctl tune --ctrl nmpc searches the [nmpc] keys and screens each candidate on the
    nonlinear MPC's own linearised loop (not std's)."""
    from mbctl.build import prepare
    from mbctl.study import load_study
    from mbctl.tune import NMPC_MOVES_GRID, NMPC_R_GRID, NMPC_REST_GRID, linear_pass, nmpc_candidate_grid, study_table

    config = load_study(Path(__file__).resolve().parent.parent / "studies" / "paper_nmpc.toml")
    grid = nmpc_candidate_grid(config, {"nmpc.moves"})
    assert len(grid) == 1 + len(NMPC_R_GRID) * len(NMPC_REST_GRID)
    assert all("nmpc.moves" not in c.keys for c in grid)
    assert {c.keys.get("nmpc.R") for c in grid[1:]} == set(NMPC_R_GRID)
    assert len(NMPC_MOVES_GRID) >= 2
    tip_only = next(c for c in grid[1:] if c.keys.get("nmpc.passive_rest_angle_weight") == 0.0
                    and c.keys.get("nmpc.R") == min(NMPC_R_GRID))
    picks = [grid[0], next(c for c in grid[1:] if c.keys.get("nmpc.passive_rest_angle_weight", 0) > 0)]
    linear_pass(study_table(config), config, [tip_only], prepare(config), 0.05, analysed="nmpc")
    assert "rad/s per mm of tip error" in tip_only.linear.get("error", ""), tip_only.linear  # refused
    linear_pass(study_table(config), config, picks, prepare(config), 0.05, analysed="nmpc")
    for c in picks:
        assert c.linear.get("stable") is not None, c.linear
    assert picks[0].linear["growth_rate_per_s"] != picks[1].linear["growth_rate_per_s"]


def test_mujoco_engine_without_mujoco_is_one_clear_error(monkeypatch):
    """plant.engine = "mujoco" where MuJoCo is not installed: one line naming the extra."""
    import sys

    from mbctl.plant import PlantConfig
    from mbctl.simulate import make_plant

    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco now raises ImportError
    robot = Robot.load(ROBOTS / "twolink.urdf")
    with pytest.raises(ConfigError, match=r'plant.engine = "mujoco" needs MuJoCo: pip install "mbctl\[mujoco\]"'):
        make_plant(robot, PlantConfig(engine="mujoco"), 1e-3)


def _chain8():
    robot = Robot.load(ROBOTS / "chain8.urdf")
    return robot, linearize(robot, np.zeros(robot.n), 1e-3)


@pytest.mark.parametrize("dt, squarings, tol", [(0.001, 0, 1e-3), (0.026, 6, 3e-6), (0.084, 7, 1e-6)])
def test_scaled_and_squared_step_is_the_exact_exponential(dt, squarings, tol):
    """chain8 at q0 (a 695 rad/s pole): Psi = int_0^dt e^{A t} dt and Ad = e^{A dt} of the
    exponential-Euler step equal scipy's expm of the augmented matrix [[A, I], [0, 0]] dt
    (the oracle), with the squarings nmpc derives for the interval: the series alone at
    1 ms (|lambda| dt = 0.69) to 3e-4 of the largest entry, scaled and squared at 26 and
    84 ms to 1e-6 and 3e-7; the series alone on the long intervals is wrong by orders of
    magnitude (it diverged)."""
    import pinocchio as pin
    from scipy.linalg import expm

    from mbctl.kernels_nmpc import discretise
    from mbctl.nmpc_config import model_terms, squarings as derive

    robot, lm = _chain8()
    n = robot.n
    fastest = float(np.abs(np.linalg.eigvals(lm.Ac)).max())
    assert derive(fastest, dt) == squarings
    act, K, D, c = model_terms(robot)
    data = robot.model.createData()
    x = np.zeros(2 * n)
    tau = c - K @ x[:n]
    pin.computeABADerivatives(robot.model, data, x[:n], x[n:], tau)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = data.ddq_dq - data.Minv @ K
    A[n:, n:] = data.ddq_dv - data.Minv @ D
    aug = np.zeros((4 * n, 4 * n))
    aug[: 2 * n, : 2 * n] = A
    aug[: 2 * n, 2 * n :] = np.eye(2 * n)
    E = expm(aug * dt)
    psi_exact, ad_exact = E[: 2 * n, 2 * n :], E[: 2 * n, : 2 * n]

    def run(s):
        work = [np.zeros((2 * n, 2 * n)) for _ in range(4)] + [np.zeros((2 * n, 1)), np.zeros(2 * n)]
        discretise(x, data.ddq, data.ddq_dq, data.ddq_dv, data.Minv, act, K, D, dt, 4, s, *work)
        return work[2], work[3]

    psi, ad = run(squarings)
    np.testing.assert_allclose(psi, psi_exact, rtol=0, atol=tol * np.abs(psi_exact).max())
    np.testing.assert_allclose(ad, ad_exact, rtol=0, atol=tol * np.abs(ad_exact).max())
    if squarings:
        psi0, _ = run(0)
        assert np.abs(psi0 - psi_exact).max() > 1e3 * np.abs(psi_exact).max()


def test_derived_interval_resolves_the_tips_modes():
    """chain8: 2 Np over 20 intervals asks for 84 ms, but its second mode (9.6 Hz, 6.6 %
    of the tip's static response) gets a quarter period, 26 ms; an arm whose modes are all
    slow keeps 2 Np / N (the hanging pendubot: 0.36 and 0.97 Hz); the floor of 10 periods
    holds without such a mode. nmpc builds on chain8's 26 ms intervals (6 squarings)."""
    from mbctl.nmpc_config import derived_interval_steps, resolved_interval

    robot, lm = _chain8()
    interval, hz = resolved_interval(lm)
    assert hz == pytest.approx(9.61, abs=0.02) and interval == pytest.approx(0.026, abs=5e-4)
    assert derived_interval_steps(20, 836, lm) == 26
    assert derived_interval_steps(20, 836) == 84
    pend = Robot.load(ROBOTS / "pendubot.urdf")
    plm = linearize(pend, np.zeros(pend.n), 1e-3)
    assert derived_interval_steps(20, 1116, plm) == 112
    assert derived_interval_steps(20, 50, plm) == 10
    args = (-np.array([3.2]), np.array([3.2]), EstimatorConfig(kind="differentiator"), 2 * np.pi / 4000)
    c = NMPCController(lm, _reference(lm, "std", 520, 10), NMPCConfig(interval_steps=26), *args)
    assert c.horizon.squarings == 6


@pytest.mark.parametrize("steps, stable", [(2, False), (84, False), (26, True)])
def test_chain8_loop_at_q0_needs_the_tips_modes_resolved(steps, stable):
    """chain8's nmpc (the defaults, 20 intervals) linearised at q0 with its study's sensors
    (4000 ppr, a 20 Hz speed filter, 0.5 ms lag): 2 ms intervals (the former cap from its
    695 rad/s pole; a 40 ms horizon, shorter than the 209 ms its tip's step response takes
    to its final sign) and 84 ms (2 Np; its 9.6 Hz mode unresolved) are unstable; 26 ms
    (the derived quarter period of that mode) is stable."""
    from mbctl.plant import SensorConfig, Sensors

    robot, lm = _chain8()
    args = (-np.array([3.2]), np.array([3.2]), EstimatorConfig(kind="differentiator"), 2 * np.pi / 4000)
    c = NMPCController(lm, _reference(lm, "std", 20 * steps, 10), NMPCConfig(interval_steps=steps), *args)
    loop = c.closed_loop(Sensors(SensorConfig(encoder_ppr=4000, speed_filter_hz=20.0), lm.ts, lm.n), 5e-4)
    radius = float(np.abs(np.linalg.eigvals(loop.A)).max())
    assert (radius < 0.999) if stable else (radius > 1.0002), radius


def test_rest_weights_are_derived_from_the_arm_and_only_on_the_rest_nodes(twolink):
    """The defaults: nmpc.passive_rest_weight = 0.03 x rules.passive_weight_scale and
    nmpc.passive_rest_angle_weight = 0.01 x rules.passive_angle_weight_scale (with nmpc.Q),
    per control period (x interval_steps a node); on the nodes in the plan's final rest
    only, the speed weight of every node (passive_weight) kept before them. Given keys win,
    and 0 turns a term off."""
    from mbctl import rules
    from mbctl.nmpc_config import PASSIVE_SPEED_FACTOR, REST_ANGLE_FACTOR

    robot, lm = twolink
    m, Q = 5, 2.0
    ref = _reference(lm, "std", 10 * m, 200, offset=1e-3, move=0.05)  # the rest from step 50
    c = _nmpc(lm, ref, NMPCConfig(intervals=10, interval_steps=m, Q=Q)).horizon
    assert PASSIVE_SPEED_FACTOR == 0.03 and REST_ANGLE_FACTOR == 0.01
    np.testing.assert_allclose(c._wr, 0.03 * rules.passive_weight_scale(Q, lm) * m, rtol=1e-12)
    np.testing.assert_allclose(c._wa, 0.01 * rules.passive_angle_weight_scale(Q, lm) * m, rtol=1e-12)
    np.testing.assert_allclose(c._wp, 1e-6 * m)
    assert np.all(c._wr > 0) and np.all(c._wa > 0)
    c.rest_weights(30)  # node i at step 30 + 5 i: nodes 4.. (steps >= 50) are in the rest
    np.testing.assert_allclose(c.Wp[:3], np.tile(c._wp, (3, 1)))
    np.testing.assert_allclose(c.Wq[:3], 0.0)
    np.testing.assert_allclose(c.Wp[3:], np.tile(c._wp + c._wr, (7, 1)))
    np.testing.assert_allclose(c.Wq[3:], np.tile(c._wa, (7, 1)))
    given = _nmpc(lm, ref, NMPCConfig(intervals=10, interval_steps=m, passive_rest_weight=0.0,
                                      passive_rest_angle_weight=2e-3)).horizon
    assert np.all(given._wr == 0.0) and np.allclose(given._wa, 2e-3 * m)
