"""Independent oracles shared by the tests (hand-derived; never used by the product)."""

from __future__ import annotations

import numpy as np


def fd_optimum(cost, nz, h=1e-3):
    """argmin of a quadratic from central differences of it (exact up to rounding)."""
    g = np.array([(cost(h * e) - cost(-h * e)) / (2 * h) for e in np.eye(nz)])
    H = np.empty((nz, nz))
    for i, ei in enumerate(np.eye(nz)):
        for j, ej in enumerate(np.eye(nz)):
            H[i, j] = (cost(h * (ei + ej)) - cost(h * (ei - ej)) - cost(h * (ej - ei)) + cost(-h * (ei + ej))) / (4 * h * h)
    return -np.linalg.solve(H, g)
