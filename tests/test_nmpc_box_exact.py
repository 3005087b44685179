"""nmpc's box QP: ProxSuite's answer made exact on its active set (mbctl.nmpc_horizon),
against an oracle that enumerates every active set of a small box QP."""

from __future__ import annotations

import itertools

import numpy as np
import proxsuite
import pytest

from mbctl.nmpc_horizon import exact_on_active_set


def _box_qp_by_enumeration(H, g, lo, hi):
    """The minimiser of 1/2 x'Hx + g'x on lo <= x <= hi: the lowest feasible stationary
    point over all 3^n choices of (free, at lo, at hi) (H positive definite)."""
    n, best, best_f = len(g), None, np.inf
    for choice in itertools.product((0, 1, 2), repeat=n):
        c = np.array(choice)
        x = np.where(c == 1, lo, np.where(c == 2, hi, 0.0))
        F = c == 0
        if F.any():
            x[F] = np.linalg.solve(H[np.ix_(F, F)], -(g[F] + H[np.ix_(F, ~F)] @ x[~F]))
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            f = 0.5 * x @ H @ x + g @ x
            if f < best_f - 1e-15:
                best, best_f = x, f
    return best


@pytest.mark.parametrize("seed", range(6))
def test_proxsuites_box_answer_made_exact_is_the_enumerated_optimum(seed):
    rng = np.random.default_rng(seed)
    n = 4
    M = rng.standard_normal((n, n))
    H = M @ M.T + 0.1 * np.eye(n)
    H /= np.max(np.diag(H))
    g = 3.0 * rng.standard_normal(n)
    lo, hi = -0.3 * np.ones(n), 0.2 * np.ones(n)
    exact = _box_qp_by_enumeration(H, g, lo, hi)
    qp = proxsuite.proxqp.dense.QP(n, 0, 0, True)
    qp.settings.eps_abs, qp.settings.eps_rel, qp.settings.verbose = 1e-8, 0.0, False  # looser than nmpc's 1e-9
    qp.init(H, g, None, None, None, None, None, lo, hi)
    qp.solve()
    x = qp.results.x.copy()
    assert np.any(exact == lo) or np.any(exact == hi)  # the box is active at the optimum
    assert np.max(np.abs(x - exact)) > 1e-12  # and ProxSuite's answer is not exact
    assert exact_on_active_set(H, g, lo, hi, x, qp.results.z)
    np.testing.assert_allclose(x, exact, rtol=0, atol=1e-12)
    # without the multipliers, from x alone, where ProxSuite stopped near enough
    x_alone = qp.results.x.copy()
    if np.all((np.abs(x_alone - lo) < 5e-5) | (np.abs(x_alone - hi) < 5e-5) | ((exact > lo) & (exact < hi))):
        assert exact_on_active_set(H, g, lo, hi, x_alone)
        np.testing.assert_allclose(x_alone, exact, rtol=0, atol=1e-12)


def test_a_point_whose_active_set_is_wrong_is_left_as_it_is():
    """x at the lower bound where the gradient pushes it inside: the exact point of that
    active set is not a minimiser, and x is not changed."""
    H, g = np.eye(2), np.array([-1.0, 0.05])
    lo, hi = -np.ones(2), np.ones(2)
    x = np.array([-1.0, -0.05])
    assert not exact_on_active_set(H, g, lo, hi, x)
    np.testing.assert_array_equal(x, [-1.0, -0.05])
