"""mpc.relinearize_every: segment j's prediction model is the arm linearised at the planned
pose of step j * relinearize_every + Np // 2 (half a horizon ahead; see MPCConfig), checked
against the hand-derived two-link model (tests/conftest.py) at the pose solved by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mbctl.controllers import ControllerContext, make_controller
from mbctl.linear import linearize
from mbctl.mpc import MPCConfig
from mbctl.robot import Robot
from mbctl.trajectories import Quintic

ROOT = Path(__file__).resolve().parents[1]
TS, NP, EVERY, N_STEPS = 0.001, 60, 20, 300
START, STOP, MOVE = 0.0, 0.06, 0.25  # [m], [m], [s]: a move inside the run, then rest


def plan(t):
    """The quintic by hand."""
    s = np.clip(t / MOVE, 0.0, 1.0)
    return START + (STOP - START) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def test_each_segments_model_is_the_arm_linearised_half_a_horizon_ahead():
    from conftest import TwoLinkHand

    hand = TwoLinkHand()
    robot = Robot.load(ROOT / "robots" / "twolink.urdf")
    lm = linearize(robot, ts=TS)
    ctx = ControllerContext(lm, Quintic(start=START, stop=STOP, move_time=MOVE), N_STEPS,
                            mpc=MPCConfig(Np=NP, Nc=3, R=1e-3, relinearize_every=EVERY))
    ctrl = make_controller("std", ctx)
    models = [g.lm for g in ctrl.linear_feedback().frozen]  # every distinct segment's law
    # the documented targets, in the order the segments first use them (equal ones shared)
    targets = []
    for j in range(N_STEPS // EVERY + 1):
        k = min(j * EVERY + NP // 2, N_STEPS + NP)  # the plan is sampled to step N_STEPS + Np
        y = float(plan(k * TS))
        if not any(abs(y - t) < 1e-12 for t in targets):
            targets.append(y)
    assert len(targets) > 5 and np.ptp(targets) > 0.04  # the poses differ along the move
    assert [round(float(m.y0[0]), 9) for m in models] == [round(t, 9) for t in targets]
    for model, y in zip(models, targets):
        # the horizontal arm's static pose for tip x = y: the spring at rest, the arm straight
        q = np.array([-np.arcsin(y / (hand.l1 + hand.l2)), 0.0])
        np.testing.assert_allclose(model.q0, q, atol=1e-9)
        Ac, Bc, Cc = hand.state_space(q)
        np.testing.assert_allclose(model.Ac, Ac, rtol=1e-7, atol=1e-7 * np.abs(Ac).max())
        np.testing.assert_allclose(model.Bc, Bc, rtol=1e-7, atol=1e-7 * np.abs(Bc).max())
        np.testing.assert_allclose(model.Cc, Cc, rtol=1e-9, atol=1e-12)
