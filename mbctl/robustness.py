"""The design rules' robustness check: the closed loop with the arm's springs off nominal.

A design whose linear loop is stable only for the nominal spring stiffness does not run on
the nonlinear plant. Measured on the 16-link chain (``robots/chain16.urdf``, its derived
design before this rule: Np 529, Nc 4, R 66490, Kalman 1 rad/s^2): the nominal loop decays at
-0.63 /s and meets every other rule, but with every spring 1 % softer it grows at
+0.25 /s at 13.4 Hz (2 % softer: +2.9 /s), a mode of the light driven rotor against the
first spring. With ideal encoders and that design's Kalman filter, a 0.01 rad swing of that
mode decays on the plant and a 0.1 rad one diverges: the arm's nonlinearity at the
amplitudes the encoder's quantisation drives (0.005-0.03 rad at 13 Hz, 2-5 rad/s on the
rotor) moves the mode by more than the loop's margin; every controller left joint_1's
limits within 1.5-3.8 s (with the reference RK4 plant too).

The rule (``rules.ROBUST_STIFFNESS``): the loop stays stable with every spring's stiffness
scaled by 1 - s and 1 + s. The perturbed arms' linear models depend only on the arm: they
are built once per linear model and kept on it (:func:`perturbed_plants`); a candidate then
costs one closed loop and its eigenvalues per perturbed arm, and only candidates that meet
every other rule are checked.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mbctl import rules
from mbctl.analysis import closed_loop
from mbctl.errors import MbctlError
from mbctl.linear import linearize


def perturbed_plants(lm) -> list:
    """The linear models of the arm of ``lm`` with every spring scaled by 1 -+
    ``rules.ROBUST_STIFFNESS``, each at its own equilibrium near q0 (a spring that holds
    the arm against gravity moves it); empty for an arm without springs. Cached on ``lm``."""
    cache = lm.__dict__.get("_robust_plants")
    if cache is not None:
        return cache
    out = []
    robot = lm.robot
    if np.any(np.diag(robot.K) > 0):
        for f in (1.0 - rules.ROBUST_STIFFNESS, 1.0 + rules.ROBUST_STIFFNESS):
            perturbed = dataclasses.replace(robot, K=robot.K * f)
            try:
                out.append(linearize(perturbed, lm.q0, lm.ts, find_equilibrium=True))
            except MbctlError:  # no equilibrium near q0 with these springs: nothing to check there
                continue
    lm.__dict__["_robust_plants"] = out
    return out


def robust_growth(fb, sensors, actuator_tau: float, plants) -> tuple[float, float] | None:
    """(growth rate [1/s], frequency [Hz]) of the slowest-decaying pole of the closed loop
    of the law ``fb`` over the perturbed arms ``plants`` (:func:`perturbed_plants`); None
    when there is none to check."""
    worst = None
    for plm in plants:
        A = closed_loop(fb, sensors, actuator_tau, plm).A
        lam = np.linalg.eigvals(A)
        i = int(np.argmax(np.abs(lam)))
        g = float(np.log(max(abs(lam[i]), 1e-300)) / plm.ts)
        if worst is None or g > worst[0]:
            worst = (g, float(abs(np.angle(lam[i])) / (2 * np.pi * plm.ts)))
    return worst
