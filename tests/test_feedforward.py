"""mpc.feedforward = "regulator": the law measured from the reference's own motion, from the
regulator (Francis) equations of the velocity-form model and erd's reference model
(mbctl.law.regulator_plan). H and K_x (the poles) are the paper's; only the gain on z
changes; the default and std are today's matrices bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mbctl.build import controller_context, prepare
from mbctl.controllers import make_controller
from mbctl.errors import ConfigError
from mbctl.law import regulator_plan
from mbctl.plant import Sensors
from mbctl.study import load_study
from mbctl.studyconfig import study_from_dict
from mbctl.tracking import tracking_rms
from mbctl.velocity import VelocityForm

from oracles import rolled_reference_motion

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper_fig2.toml"
SHORT = {"mpc.Np": 60, "mpc.Nc": 3, "mpc.move_steps": 4, "study.controllers": ["std", "erd"]}


def _ctrls(overrides):
    config = load_study(PAPER, overrides)
    prepared = prepare(config)
    ctx = controller_context(config, prepared)
    return config, prepared, {n: make_controller(n, ctx) for n in ("std", "erd", "preview")}


def test_the_regulator_equations_against_a_rolled_reference_motion():
    """Along x = Pi z, du = Gamma z the rolled model's output is erd's reference model's, over
    a whole horizon, and the moves' plan P sums Gamma A_z^i z over the samples each move holds."""
    config, prepared, ctrls = _ctrls(SHORT)
    vf, ref = VelocityForm(prepared.lm), ctrls["erd"].reference
    A_z, C_z = ref.dynamics()
    Pi, Gamma, P = regulator_plan(vf, A_z, C_z, Nc=3, move_steps=4)
    z0 = ref.Z[ref.Z.shape[0] // 3]
    scale = float(np.max(np.abs(C_z @ z0)))
    assert rolled_reference_motion(vf.A, vf.B, vf.C, A_z, C_z, Pi, Gamma, z0, 200) < 1e-9 * scale
    # a wrong Gamma is seen by the same roll
    assert rolled_reference_motion(vf.A, vf.B, vf.C, A_z, C_z, Pi, 1.01 * Gamma, z0, 200) > 1e-6 * scale
    Ai = [np.linalg.matrix_power(A_z, i) for i in range(9)]
    np.testing.assert_allclose(P[0], Gamma[0] @ np.eye(3 * ref.n_out))
    np.testing.assert_allclose(P[1], Gamma[0] @ sum(Ai[1:5]), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(P[2], Gamma[0] @ sum(Ai[5:9]), rtol=1e-10, atol=1e-14)


def test_on_the_reference_the_optimum_is_the_plan():
    """At x = Pi z the unconstrained optimum is dU* = P z (the reference is an equilibrium of
    the law), and H, K_x are the default's bit for bit."""
    _, prepared, base = _ctrls(SHORT)
    _, _, reg = _ctrls({**SHORT, "mpc.feedforward": "regulator"})
    erd = reg["erd"]
    A_z, C_z = erd.reference.dynamics()
    Pi, _, P = regulator_plan(erd.vf, A_z, C_z, 3, 4)
    z = erd.reference.Z[100]
    np.testing.assert_allclose(erd.K_z @ z - erd.K_x @ (Pi @ z), P @ z, rtol=1e-8, atol=1e-12 * np.abs(P @ z).max())
    for name in ("std", "erd", "preview"):
        assert np.array_equal(reg[name].K_x, base[name].K_x)
        assert np.array_equal(reg[name].pred.H, base[name].pred.H)
    # std (Gamma = 0) and the preview (no autonomous model) keep the paper's gains exactly
    for name in ("std", "preview"):
        assert np.array_equal(reg[name].K_z, base[name].K_z)
    assert not np.allclose(reg["erd"].K_z, base["erd"].K_z)


def test_the_default_is_the_papers_law():
    """feedforward = "none" (the default): K_z = H^-1 Phi' W_y N, as before the option."""
    config, _, ctrls = _ctrls(SHORT)
    assert config.mpc.feedforward == "none"
    for c in ctrls.values():
        K_z = np.linalg.inv(c.pred.H) @ (c.pred.G_r @ c.reference.N)
        assert np.array_equal(c.K_z, K_z)


def test_a_bad_value_is_one_line():
    with pytest.raises(ConfigError) as err:
        load_study(PAPER, {"mpc.feedforward": "exact"})
    text = str(err.value)
    assert "mpc.feedforward" in text and "regulator" in text and "\n" not in text


def test_the_hanging_acrobot_tracks_with_it():
    """The acrobot's tip has lightly damped zeros (-0.043 +- 2.898j rad/s): its derived
    design (Np 702, Nc 20, R 331.6, Kalman 1 rad/s^2) tracks at erd/std 0.77 on the linear
    model with the paper's feedforward, at most 0.2 with the regulator's, the same loop."""
    ratios = {}
    for mode in ("none", "regulator"):
        config = study_from_dict({
            "study": {"robot": str(ROOT / "robots" / "acrobot.urdf"), "controllers": ["std", "erd"]},
            "reference": {"kind": "quintic", "start": -0.266395, "stop": 0.266395, "move_time": 5.0,
                          "rest_time": 5.0},
            "mpc": {"Np": 702, "Nc": 20, "R": 331.6, "feedforward": mode},
            "estimator": {"kind": "kalman", "accel_noise": 1.0}}, None)
        prepared = prepare(config)
        ctx = controller_context(config, prepared)
        lm = prepared.lm
        sensors = Sensors(config.sensors, config.ts, lm.n, config.sensors.resolutions(lm.robot))
        e = [tracking_rms(make_controller(n, ctx), sensors, config.plant.actuator_tau, prepared.r) for n in ("std", "erd")]
        ratios[mode] = e[1] / e[0]
    assert ratios["none"] > 0.5
    assert ratios["regulator"] < 0.2


def test_a_relinearised_law_takes_each_segments_regulator_plan():
    """relinearize_every > 0: every segment's gains are its own model's regulator law, so at
    x = Pi_j z each segment's optimum is its plan P_j z, with its K_x the default's."""
    keys = {**SHORT, "mpc.relinearize_every": 200}
    _, _, base = _ctrls(keys)
    _, _, reg = _ctrls({**keys, "mpc.feedforward": "regulator"})
    erd = reg["erd"]
    A_z, C_z = erd.reference.dynamics()
    z = erd.reference.Z[150]
    assert len(erd.schedule) > 1
    for seg, seg0 in zip(erd.schedule, base["erd"].schedule):
        Pi, _, P = regulator_plan(VelocityForm(seg.lm), A_z, C_z, 3, 4)
        np.testing.assert_allclose(seg.K_z @ z - seg.K_x @ (Pi @ z), P @ z, rtol=1e-8,
                                   atol=1e-12 * np.abs(P @ z).max())
        assert np.array_equal(seg.K_x, seg0.K_x)


def test_a_direction_the_reference_never_visits_is_planned_nothing():
    """A DMD model maps a direction its data never visits to 0 (a channel that does not
    move), an eigenvalue at the velocity form's zero at z = 0: the equations have no solution
    on the whole space (a clear error), and on the subspace the reference states span they
    give the same Pi, Gamma as the model without that direction, zero along it."""
    _, prepared, ctrls = _ctrls(SHORT)
    vf, ref = VelocityForm(prepared.lm), ctrls["erd"].reference
    A_z, C_z = ref.dynamics()
    nz = A_z.shape[0]
    A_big = np.zeros((nz + 1, nz + 1))
    A_big[:nz, :nz] = A_z
    C_big = np.hstack([C_z, np.ones((C_z.shape[0], 1))])  # seen by the output, mapped to 0
    Z_big = np.hstack([ref.Z, np.zeros((ref.Z.shape[0], 1))])
    with pytest.raises(ConfigError, match="no solution"):
        regulator_plan(vf, A_big, C_big, 3, 4)
    Pi, Gamma, _ = regulator_plan(vf, A_z, C_z, 3, 4)
    Pi_b, Gamma_b, _ = regulator_plan(vf, A_big, C_big, 3, 4, Z=Z_big)
    np.testing.assert_allclose(Pi_b[:, :nz] @ ref.Z[100], Pi @ ref.Z[100], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(Gamma_b[:, :nz] @ ref.Z[100], Gamma @ ref.Z[100], rtol=1e-7, atol=1e-15)
    assert np.all(Pi_b[:, nz] == 0.0) or np.allclose(Pi_b[:, nz], 0.0, atol=1e-14)
