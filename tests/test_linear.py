"""Stage 2 (mbctl.linear): the linear model about an equilibrium, against the hand model,
finite differences of the nonlinear forward dynamics and an independent ZOH."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.linalg import eigh, expm
from scipy.signal import cont2discrete, ss2tf

from conftest import G, planar_chain_mass_matrix
from mbctl.errors import RobotError
from mbctl.linear import invariant_zeros, linearize


def rel_close(actual, expected, rtol):
    """Elementwise closeness relative to the largest entry of ``expected``."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape
    scale = max(np.abs(expected).max(), 1e-300)
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=rtol * scale)


# ---------------------------------------------------------------------- hand model, q0 = 0
def test_twolink_linearisation_at_rest_matches_hand(twolink, hand):
    lm = linearize(twolink, [0.0, 0.0])
    q0 = np.zeros(2)
    rel_close(lm.Me, hand.M(q0), 1e-12)
    rel_close(lm.Ke, np.diag([0.0, hand.ks]), 1e-12)
    rel_close(lm.De, np.diag([0.0, hand.d_B]), 1e-12)
    np.testing.assert_array_equal(lm.P, [[1.0], [0.0]])
    # Cc row: d(tip x)/dq = -(l1 + l2, l2) at q = 0; no velocity part.
    rel_close(lm.Cc, [[-(hand.l1 + hand.l2), -hand.l2, 0.0, 0.0]], 1e-12)
    Ac, Bc, Cc = hand.state_space(q0)
    rel_close(lm.Ac, Ac, 1e-9)
    rel_close(lm.Bc, Bc, 1e-9)
    rel_close(lm.Cc, Cc, 1e-12)
    np.testing.assert_allclose(lm.q0, q0)
    np.testing.assert_allclose(lm.u0, [0.0], atol=1e-15)
    np.testing.assert_allclose(lm.y0, [0.0], atol=1e-15)
    assert (lm.n, lm.n_in, lm.n_out) == (2, 1, 1)


def test_default_q0_is_sidecar_q0(twolink):
    lm = linearize(twolink)
    np.testing.assert_array_equal(lm.q0, [0.0, 0.0])
    assert lm.ts == 0.001


@pytest.mark.parametrize("ts", [0.001, 0.004])
def test_zoh_matches_augmented_matrix_exponential(twolink, ts):
    lm = linearize(twolink, [0.0, 0.0], ts=ts)
    n2, m = lm.Bc.shape
    aug = np.zeros((n2 + m, n2 + m))
    aug[:n2, :n2] = lm.Ac
    aug[:n2, n2:] = lm.Bc
    E = expm(aug * ts)
    rel_close(lm.Ad, E[:n2, :n2], 1e-9)
    rel_close(lm.Bd, E[:n2, n2:], 1e-9)
    np.testing.assert_array_equal(lm.Cd, lm.Cc)


@pytest.mark.parametrize("ts", [0.001, 0.004, 0.05])
def test_zoh_matches_scipy_cont2discrete(request, ts):
    for which in ("twolink", "threelink"):
        lm = linearize(request.getfixturevalue(which), ts=ts)
        D = np.zeros((lm.Cc.shape[0], lm.Bc.shape[1]))
        Ad, Bd, Cd, _, _ = cont2discrete((lm.Ac, lm.Bc, lm.Cc, D), ts, method="zoh")
        np.testing.assert_allclose(lm.Ad, Ad, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lm.Bd, Bd, rtol=1e-12, atol=1e-16)
        np.testing.assert_array_equal(lm.Cd, Cd)


def test_zoh_of_hand_model(twolink, hand):
    """Ad, Bd against the ZOH of the *hand* (Ac, Bc): the whole chain in one check."""
    ts = 0.001
    lm = linearize(twolink, [0.0, 0.0], ts=ts)
    Ac, Bc, _ = hand.state_space(np.zeros(2))
    aug = np.zeros((5, 5))
    aug[:4, :4], aug[:4, 4:] = Ac, Bc
    E = expm(aug * ts)
    rel_close(lm.Ad, E[:4, :4], 1e-9)
    rel_close(lm.Bd, E[:4, 4:], 1e-9)


# ---------------------------------------------------------------------- hand model, q0 != 0
def test_twolink_linearisation_at_rotated_equilibrium(twolink, hand):
    """q0 = (0.3, 0): no gravity, spring at rest -> still an equilibrium, u0 = 0."""
    q0 = np.array([0.3, 0.0])
    lm = linearize(twolink, q0)
    rel_close(lm.Me, hand.M(q0), 1e-12)
    rel_close(lm.Ke, np.diag([0.0, hand.ks]), 1e-12)
    c1 = np.cos(0.3)
    rel_close(lm.Cc, [[-(hand.l1 + hand.l2) * c1, -hand.l2 * c1, 0.0, 0.0]], 1e-12)
    Ac, Bc, Cc = hand.state_space(q0)
    rel_close(lm.Ac, Ac, 1e-9)
    rel_close(lm.Bc, Bc, 1e-9)
    np.testing.assert_allclose(lm.u0, [0.0], atol=1e-15)
    assert lm.y0[0] == pytest.approx(hand.tip_x(q0), rel=1e-12)


@pytest.mark.parametrize("q0", [(-0.8, 0.0), (1.2, 0.0)])
def test_twolink_cc_against_hand_derivative(twolink, hand, q0):
    lm = linearize(twolink, q0)
    rel_close(lm.Cc[0, :2], hand.dtip_x(q0), 1e-12)


# ---------------------------------------------------------------------- finite differences
def fd_jacobians(robot, q0, u0, h=1e-6):
    """Central differences of q'' = forward_dynamics(q, v, u) (ABA) at (q0, 0, u0)."""
    n, m = robot.n, robot.n_in
    q0, v0, u0 = np.asarray(q0, float), np.zeros(n), np.asarray(u0, float)
    f = robot.forward_dynamics
    dq = np.column_stack([(f(q0 + h * e, v0, u0) - f(q0 - h * e, v0, u0)) / (2 * h) for e in np.eye(n)])
    dv = np.column_stack([(f(q0, v0 + h * e, u0) - f(q0, v0 - h * e, u0)) / (2 * h) for e in np.eye(n)])
    du = np.column_stack([(f(q0, v0, u0 + h * e) - f(q0, v0, u0 - h * e)) / (2 * h) for e in np.eye(m)])
    return dq, dv, du


@pytest.mark.parametrize(
    "which, q0",
    [
        ("twolink", (0.0, 0.0)),
        ("twolink", (0.3, 0.0)),
        ("threelink", (0.0, 0.0, 0.0)),
        ("threelink", (0.5, 0.0, 0.0)),
    ],
)
def test_ac_bc_match_finite_differences_of_aba(request, which, q0):
    robot = request.getfixturevalue(which)
    lm = linearize(robot, q0)
    n = robot.n
    dq, dv, du = fd_jacobians(robot, lm.q0, lm.u0)
    np.testing.assert_array_equal(lm.Ac[:n], np.hstack([np.zeros((n, n)), np.eye(n)]))
    np.testing.assert_array_equal(lm.Bc[:n], 0.0)
    rel_close(lm.Ac[n:, :n], dq, 1e-6)
    rel_close(lm.Ac[n:, n:], dv, 1e-6)
    rel_close(lm.Bc[n:], du, 1e-6)


def test_ac_bc_match_finite_differences_with_gravity(gravity_twolink):
    """Vertical arm at its balanced pose: Ke carries dg/dq and u0 != 0."""
    lm = linearize(gravity_twolink, [0.0, 0.0], find_equilibrium=True)
    assert abs(lm.u0[0]) > 0.1
    dq, dv, du = fd_jacobians(gravity_twolink, lm.q0, lm.u0)
    rel_close(lm.Ac[2:, :2], dq, 1e-6)
    rel_close(lm.Ac[2:, 2:], dv, 1e-6)
    rel_close(lm.Bc[2:], du, 1e-6)


# ---------------------------------------------------------------------- modes and zeros
def hand_mode(hand):
    """Generalised eigenproblem Ke phi = w^2 Me phi of the hand model at q0 = 0.
    De = (d_B / ks) Ke is stiffness-proportional, so the damped pair is
    s^2 + 2 zeta w s + w^2 with |lambda| = w and zeta = (d_B / ks) w / 2 exactly."""
    w2 = eigh(hand.K, hand.M(np.zeros(2)), eigvals_only=True)
    assert abs(w2[0]) < 1e-9 * w2[1]  # joint A is free: one rigid-body mode
    w = np.sqrt(w2[1])
    return w / (2 * np.pi), hand.d_B / hand.ks * w / 2


def hand_zeros(hand, q0=(0.0, 0.0)):
    """tau_A -> tip x: with Z(s) = Me s^2 + De s + Ke and c = d(tip x)/dq,
    y/u = c adj(Z) e1 / det Z, numerator = c1 (M22 s^2 + d s + ks) - c2 M12 s^2."""
    M = hand.M(q0)
    c1, c2 = hand.dtip_x(q0)
    num = [c1 * M[1, 1] - c2 * M[0, 1], c1 * hand.d_B, c1 * hand.ks]
    return np.sort(np.roots(num).real), num


def test_hand_numerator_agrees_with_ss2tf_of_hand_state_space(hand):
    """Two derivations of the hand zeros agree (polynomial algebra vs scipy.ss2tf)."""
    Ac, Bc, Cc = hand.state_space(np.zeros(2))
    num, _ = ss2tf(Ac, Bc, Cc, np.zeros((1, 1)))
    num = num[0]
    num = num[np.argmax(np.abs(num) > 1e-9 * np.abs(num).max()):]  # drop round-off leads
    z_ss = np.sort(np.roots(num).real)
    z, _ = hand_zeros(hand)
    np.testing.assert_allclose(z_ss, z, rtol=1e-6)


def test_twolink_mode_matches_hand_generalised_eigenproblem(twolink, hand):
    lm = linearize(twolink, [0.0, 0.0])
    f_hz, zeta = hand_mode(hand)
    modes = lm.modes()
    assert len(modes) == 1
    assert modes[0].freq_hz == pytest.approx(f_hz, rel=1e-6)
    assert modes[0].damping_ratio == pytest.approx(zeta, rel=1e-6)
    assert 1.0 < f_hz < 10.0  # "a few hertz"
    assert lm.rigid_body_modes() == 2  # double zero eigenvalue of the free joint A
    # Documented regression values (the expected ones above are derived independently).
    assert round(f_hz, 4) == 5.3791
    assert round(zeta, 4) == 0.0191


def test_twolink_zeros_match_hand_numerator(twolink, hand):
    lm = linearize(twolink, [0.0, 0.0])
    z_hand, num = hand_zeros(hand)
    # Real, distinct roots of opposite sign: the numerator's leading and constant
    # coefficients have opposite signs (c1 M22 - c2 M12 > 0 > c1 ks).
    assert num[0] * num[2] < 0
    z = lm.zeros()
    assert z.shape == (2,)
    np.testing.assert_allclose(np.abs(z.imag), 0.0, atol=1e-9 * np.abs(z).max())
    np.testing.assert_allclose(np.sort(z.real), z_hand, rtol=1e-6)
    np.testing.assert_allclose(np.sort(lm.channel_zeros(0, 0).real), z_hand, rtol=1e-6)
    assert np.sum(z.real > 0) == 1  # exactly one right-half-plane zero
    assert lm.non_minimum_phase() is True
    # Documented regression values [rad/s].
    np.testing.assert_array_equal(np.round(z_hand, 4), [-61.2393, 65.7864])


def test_zeros_do_not_depend_on_base_rotation(twolink, hand):
    """At q2 = 0 a rotation of the whole arm only scales c: same zeros at q1 = 0.3."""
    z0, _ = hand_zeros(hand, (0.0, 0.0))
    z1, _ = hand_zeros(hand, (0.3, 0.0))
    np.testing.assert_allclose(z1, z0, rtol=1e-12)
    lm = linearize(twolink, [0.3, 0.0])
    np.testing.assert_allclose(np.sort(lm.zeros().real), z0, rtol=1e-6)


def test_invariant_zeros_of_a_known_siso_system():
    """(s - 2)(s + 3) / ((s + 1)(s + 4)(s + 5)) in controllable canonical form."""
    den = np.poly([-1.0, -4.0, -5.0])
    num = np.poly([2.0, -3.0])
    A = np.zeros((3, 3))
    A[0] = -den[1:]
    A[1, 0] = A[2, 1] = 1.0
    B = np.array([[1.0], [0.0], [0.0]])
    C = np.array([num])
    np.testing.assert_allclose(np.sort(invariant_zeros(A, B, C).real), [-3.0, 2.0], rtol=1e-10)


def test_invariant_zeros_with_a_feedthrough_and_a_fast_zero():
    """(s + 5000)(s + 3) / ((s + 100)(s + 200)): D = 1 (a biproper system) and a zero 25
    times faster than the fastest pole, which must not be dropped as an infinite one."""
    den = np.poly([-100.0, -200.0])
    num = np.poly([-5000.0, -3.0])
    A = np.array([[-den[1], -den[2]], [1.0, 0.0]])
    B = np.array([[1.0], [0.0]])
    C = np.array([num[1:] - den[1:]])  # the strictly proper part: num - D den
    D = np.array([[1.0]])
    np.testing.assert_allclose(np.sort(invariant_zeros(A, B, C, D).real), [-5000.0, -3.0], rtol=1e-9)
    np.testing.assert_allclose(invariant_zeros(A, B, C).real, [5000.0 / 4703.0], rtol=1e-9)  # D = 0: one zero
    with pytest.raises(ValueError, match="square system"):
        invariant_zeros(A, np.hstack([B, B]), C)


# ---------------------------------------------------------------------- three-link
def test_threelink_linearises_with_two_modes(threelink):
    lm = linearize(threelink)
    assert lm.Ac.shape == lm.Ad.shape == (6, 6)
    assert lm.Bc.shape == lm.Bd.shape == (6, 1)
    assert lm.Cc.shape == lm.Cd.shape == (1, 6)
    assert len(lm.modes()) == 2
    assert lm.rigid_body_modes() == 2
    assert all(0 < m.damping_ratio < 0.1 for m in lm.modes())
    assert np.all(np.isfinite(lm.Ad)) and np.all(np.isfinite(lm.Bd))


def test_threelink_undamped_modes_match_generalised_eigenproblem(threelink):
    """With D = 0 the eigenvalues of Ac are +-j sqrt(eig(Ke, Me)) exactly."""
    threelink.D[:] = 0.0
    lm = linearize(threelink)
    M = planar_chain_mass_matrix(
        (0.0, 0.0, 0.0), (0.050, 0.030, 0.020), (0.150, 0.130, 0.120), 0.100, (2.7e-5, 0, 0)
    )
    w2 = eigh(np.diag([0.0, 0.30, 0.20]), M, eigvals_only=True)
    f = np.sqrt(w2[1:]) / (2 * np.pi)
    np.testing.assert_allclose([m.freq_hz for m in lm.modes()], f, rtol=1e-8)
    assert all(abs(m.damping_ratio) < 1e-8 for m in lm.modes())


# ---------------------------------------------------------------------- equilibria
def test_non_equilibrium_spring_residual_is_reported(twolink, hand):
    """Horizontal arm with joint B deflected by 0.2 rad: residual ks * 0.2 on joint_B."""
    with pytest.raises(RobotError) as exc:
        linearize(twolink, [0.0, 0.2])
    msg = str(exc.value)
    assert "q0 = [0.0, 0.2] is not an equilibrium" in msg
    assert "'joint_B'" in msg
    value = float(re.search(r"residual torque of (\S+) N m", msg).group(1))
    assert value == pytest.approx(hand.ks * 0.2, rel=5e-4)


def test_gravity_arm_not_an_equilibrium_then_find_equilibrium(gravity_twolink, hand):
    r = gravity_twolink
    with pytest.raises(RobotError) as exc:
        linearize(r, [0.0, 0.0])
    msg = str(exc.value)
    value = float(re.search(r"residual torque of (\S+) N m", msg).group(1))
    gB = G * (hand.m2 * hand.l2 / 2 + hand.m_tip * hand.l2)
    assert value == pytest.approx(gB, rel=5e-4)
    assert "find-equilibrium" in msg

    lm = linearize(r, [0.0, 0.0], find_equilibrium=True)
    q1, q2 = lm.q0
    assert q1 == 0.0  # actuated joint held
    _, res = r.static_residual(lm.q0)
    assert np.abs(res).max() < 1e-9
    # Hand statics: spring balances gravity on B; the motor holds the whole arm on A.
    assert abs(hand.ks * q2 + gB * np.cos(q1 + q2)) < 1e-12
    gA = G * (hand.m1 * hand.l1 / 2 + (hand.m2 + hand.m_tip) * hand.l1)
    assert lm.u0[0] == pytest.approx(gA * np.cos(q1) + gB * np.cos(q1 + q2), rel=1e-12)
    # Ke = dg/dq + K by hand: g = [gA cos q1 + gB cos q12, gB cos q12].
    s1, s12 = np.sin(q1), np.sin(q1 + q2)
    dg = -np.array([[gA * s1 + gB * s12, gB * s12], [gB * s12, gB * s12]])
    rel_close(lm.Ke, dg + np.diag([0.0, hand.ks]), 1e-10)
    rel_close(lm.Me, hand.M(lm.q0), 1e-12)


def test_bad_sample_time_and_q0_size(twolink):
    with pytest.raises(RobotError, match="positive sample time"):
        linearize(twolink, ts=0.0)
    with pytest.raises(RobotError, match="q0 has 3 values; expected 2"):
        linearize(twolink, [0.0, 0.0, 0.0])
