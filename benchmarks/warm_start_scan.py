#!/usr/bin/env python
"""Why ProxSuite's warm start lost on the band QP, and what mbctl does about it (issue 19).

    python benchmarks/warm_start_scan.py

1. bench2's window (Nc = 10, band rows on every horizon step, erd's recorded states, as
   ``benchmarks/run.py --only bench2`` builds it), bare ProxSuite: no initial guess; the
   previous result with ProxSuite's mu carried; the previous result with mu_in set back to
   a value at each update; the previous plan shifted one step (x and multipliers) and the
   unshifted one, passed as WARM_START.
2. Four QPs as their own closed loops build them (recorded cold), solved in order by
   mbctl's ProxSuite solver warm, before (mu carried, no cap) and now
   (``ProxSuiteSolver.BAND_WARM_MU_IN``, ``WARM_CAP``), against the same solver cold.
3. solver = "auto" (DAQP, ProxSuite on the steps it does not solve) warm and cold on
   bench2's window and on paper_fig4's band over erd's states: the steps handed to
   ProxSuite, and the solve time (this part depends on the load).
Mean iterations (and the max) per step; iteration counts do not depend on the load.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Setup, make_ctrl  # noqa: E402


def bench2_window(S) -> None:
    import proxsuite

    from mbctl.mpc import BandConfig, MPCConfig
    from sections.bench2 import _bare_qp

    band = dataclasses.replace(BandConfig(), first_step=1, last_step=0, stride=1, warm_start=False)
    ctrl = make_ctrl("bench2", S.lm, S.traj, S.n_steps, MPCConfig(Nc=10, solver="proxsuite"), bench2=band)
    init = (np.array(ctrl.qp.g), np.array(ctrl.qp.l), np.array(ctrl.qp.u))
    C, H = np.array(ctrl.qp.C), np.array(ctrl.qp.H)
    nU, nz = ctrl.nU, C.shape[1]
    m = (C.shape[0] - nU - (nz - nU)) // 2
    ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=S.n_steps)
    G, L, U = [], [], []
    for k in range(150):
        ctrl.step(k, S.Qm[k], S.Ve[k])
        G.append(np.array(ctrl.qp.g))
        L.append(np.array(ctrl.qp.l))
        U.append(np.array(ctrl.qp.u))
    IG = proxsuite.proxqp.InitialGuess
    n_in, n_out = ctrl.n_in, ctrl.n_out

    def shifted(x, z):
        xs, zs = np.zeros_like(x), np.zeros_like(z)
        xs[: nU - n_in], xs[nU:] = x[n_in:nU], x[nU:]
        zs[: nU - n_in] = z[n_in:nU]
        for off in (nU, nU + m):
            zs[off : off + m - n_out] = z[off + n_out : off + m]
        zs[nU + 2 * m :] = z[nU + 2 * m :]
        return xs, zs

    def run(guess, mu_in=None, user=None):
        qp = _bare_qp(ctrl, H, C, init, guess)
        it, x, z = [], None, None
        for k in range(len(G)):
            kw = {} if mu_in is None else {"mu_in": mu_in}
            qp.update(g=G[k], l=L[k], u=U[k], update_preconditioner=False, **kw)
            if user is None or x is None:
                qp.solve()
            else:
                xs, zs = user(x, z)
                qp.solve(xs, None, zs)
            it.append(qp.results.info.iter)
            x, z = np.array(qp.results.x), np.array(qp.results.z)
        return np.array(it)

    rows = [("no initial guess (cold)", run(IG.NO_INITIAL_GUESS)),
            ("previous result, mu carried", run(IG.WARM_START_WITH_PREVIOUS_RESULT))]
    for mu in (1e-1, 1e-2, 1e-3, 1e-4):
        rows.append((f"previous result, mu_in = {mu:g} at each update", run(IG.WARM_START_WITH_PREVIOUS_RESULT, mu)))
    rows.append(("previous plan shifted one step (WARM_START)", run(IG.NO_INITIAL_GUESS, user=shifted)))
    rows.append(("previous point and multipliers unshifted (WARM_START)", run(IG.NO_INITIAL_GUESS,
                                                                                user=lambda x, z: (x, z))))
    rows.append(("previous point unshifted, no multipliers (WARM_START)", run(IG.NO_INITIAL_GUESS,
                                                                                user=lambda x, z: (x, None))))
    print(f"1. bench2's window: {len(G)} steps, {C.shape[0]} rows ({2 * m} band)")
    for name, it in rows:
        print(f"   {name:58s} mean {it.mean():7.2f}  max {it.max():5d}")


def _problems(S, name, n, mpc, **sections):
    """Every QP of a closed loop (as tests/test_qp.py records them)."""
    from mbctl.controllers import ControllerContext, make_controller
    from mbctl.simulate import run_closed_loop

    ctrl = make_controller(name, ControllerContext(S.lm, S.traj, n, mpc=mpc, **sections))
    r = S.traj.sample(np.arange(n) * 0.001)[0]
    seen, solve = [], ctrl.qp.solve

    def recording():
        ok = solve()
        seen.append(ctrl.qp.problem())
        return ok

    ctrl.qp.solve = recording
    run_closed_loop(ctrl, S.robot, r, 0.001, n, S.robot.pose_for_output(r[0], S.lm.q0))
    return ctrl, seen


def closed_loops(S) -> None:
    from mbctl.mpc import BandConfig, MPCConfig
    from mbctl.qp import SOLVERS, ProxSuiteSolver

    cases = {
        "band, Nc = 10, rows on every step (its own loop, 150 steps)":
            _problems(S, "bench2", 150, MPCConfig(Nc=10, solver="proxsuite"),
                      bench2=BandConfig(first_step=1, warm_start=False)),
        "band, Nc = 1, paper_fig4's rows (1000 steps)":
            _problems(S, "bench2", 1000, MPCConfig(solver="proxsuite"), bench2=BandConfig(warm_start=False)),
        "box, Nc = 3, |u| <= 0.03 N m (1500 steps)":
            _problems(S, "erd", 1500, MPCConfig(Nc=3, u_max=0.03, solver="proxsuite", warm_start=False)),
        "box, Nc = 10, |u| <= 0.03 N m (1500 steps)":
            _problems(S, "erd", 1500, MPCConfig(Nc=10, u_max=0.03, solver="proxsuite", warm_start=False)),
    }

    def replay(ctrl, seen, warm):
        H, C = np.array(ctrl.qp.H), np.array(ctrl.qp.C)
        s = SOLVERS["proxsuite"](ctrl.qp.nz, C.shape[0], dataclasses.replace(ctrl.qp.settings, warm_start=warm))
        s.init(H, seen[0]["g"], C, seen[0]["l"], seen[0]["u"])
        return np.array([(s.solve(p["g"], p["l"], p["u"]), s.iterations)[1] for p in seen])

    now = (ProxSuiteSolver.BAND_WARM_MU_IN, ProxSuiteSolver.WARM_CAP)
    print("2. closed loops' QPs, mbctl's ProxSuite solver: mean iterations warm / cold")
    for name, (ctrl, seen) in cases.items():
        cold = replay(ctrl, seen, False)
        ProxSuiteSolver.BAND_WARM_MU_IN, ProxSuiteSolver.WARM_CAP = None, 0  # before: mu carried, no cap
        before = replay(ctrl, seen, True)
        ProxSuiteSolver.BAND_WARM_MU_IN, ProxSuiteSolver.WARM_CAP = now
        after = replay(ctrl, seen, True)
        print(f"   {name:60s} cold {cold.mean():6.2f}  before {before.mean() / cold.mean():5.2f} "
              f"(max {before.max()})  now {after.mean() / cold.mean():5.2f} (max {after.max()})")


def auto_warm_cold(S) -> None:
    import time

    from mbctl.mpc import BandConfig, MPCConfig
    from mbctl.qp import AutoSolver, SolverSettings

    print("3. solver = auto (DAQP first), warm and cold, the same QPs")
    for first, Nc, W in ((1, 10, 150), (60, 1, 2500)):
        band = dataclasses.replace(BandConfig(), first_step=first, warm_start=False)
        ctrl = make_ctrl("bench2", S.lm, S.traj, S.n_steps, MPCConfig(Nc=Nc, solver="proxsuite"), bench2=band)
        C, H = np.array(ctrl.qp.C), np.array(ctrl.qp.H)
        ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=S.n_steps)
        G, L, U = [], [], []
        for k in range(min(W, S.n_steps)):
            ctrl.step(k, S.Qm[k], S.Ve[k])
            G.append(np.array(ctrl.qp.g))
            L.append(np.array(ctrl.qp.l))
            U.append(np.array(ctrl.qp.u))
        for warm in (True, False):
            s = AutoSolver(H.shape[0], C.shape[0], SolverSettings("auto", warm_start=warm))
            s.init(H, G[0], C, L[0], U[0])
            t, ok = [], 0
            for g, l, u in zip(G, L, U):
                t0 = time.perf_counter_ns()
                ok += s.solve(g, l, u)
                t.append(time.perf_counter_ns() - t0)
            print(f"   band from step {first}, Nc = {Nc}, {len(G)} steps, {'warm' if warm else 'cold'}: "
                  f"{s.backup_steps} steps to ProxSuite, {ok} solved, solve median {np.median(t) / 1e3:.1f} us, "
                  f"mean {np.mean(t) / 1e3:.1f} us")


def main() -> None:
    print(f"load {'/'.join(f'{x:.2f}' for x in os.getloadavg())}")
    S = Setup(False)
    bench2_window(S)
    closed_loops(S)
    auto_warm_cold(S)


if __name__ == "__main__":
    main()
