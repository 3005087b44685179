#!/usr/bin/env python
"""What a QP step of mbctl spends around its solver, part by part (each call timed alone,
medians): the input-box QP (erd, Nc = 10, |u| <= 0.03 N m) and bench2's band QP (Nc = 10,
band rows on every horizon step), both with [mpc] solver = daqp (mbctl[solvers]).

    python benchmarks/qp_parts.py
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Setup, make_ctrl, no_gc, replay_step  # noqa: E402

pn = time.perf_counter_ns


def tm(fn, n=3000) -> float:
    t = np.empty(n)
    for i in range(n):
        a = pn()
        fn()
        t[i] = pn() - a
    return float(np.median(t)) / 1e3


def parts(ctrl, k: int) -> dict:
    qp, x, dU, up = ctrl.qp, ctrl.x, ctrl.dU, ctrl.u_prev
    out = {
        "timer alone": tm(lambda: None),
        "fast-path product (dot, add)": tm(lambda: (np.dot(ctrl._neg_K_x, x, out=dU), dU.__iadd__(ctrl._KzZ[k]))),
        "box test (_box_ok)": tm(lambda: ctrl._box_ok(dU)),
        "qp.update": tm(lambda: qp.update(k, x, up)),
        "the solver's own solve (as the bare figure)": tm(lambda: qp.solver.solve(qp._g, qp._l, qp._u), 500),
        "output kinematics (measure_output)": tm(lambda: ctrl.measure_output(ctrl._xd_q + ctrl._q0)),
    }
    if qp.band is not None:
        out["band_active"] = tm(lambda: qp.band_active())
        out["slack"] = tm(lambda: qp.slack())
    return out


def main() -> int:
    from mbctl.mpc import BandConfig, MPCConfig

    S = Setup(False)
    with no_gc():
        box = make_ctrl("erd", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, u_max=0.03, solver="daqp"))
        replay_step(box, S.Qm, S.Ve, S.u0, 700)
        print("input-box QP (erd, Nc = 10, |u| <= 0.03 N m, daqp), state of step 699:")
        for key, v in parts(box, 699).items():
            print(f"  {key:45s} {v:7.2f} us")
        band = dataclasses.replace(BandConfig(), first_step=1, last_step=0, stride=1)
        b2 = make_ctrl("bench2", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, solver="daqp"), bench2=band)
        t = replay_step(b2, S.Qm, S.Ve, S.u0, 120)
        print(f"bench2 (Nc = 10, {b2.qp.C.shape[0]} rows, daqp): whole ctrl.step {np.median(t) / 1e3:.2f} us; "
              "state of step 119:")
        for key, v in parts(b2, 119).items():
            print(f"  {key:45s} {v:7.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
