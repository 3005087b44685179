"""Section 1, control step: the paper's tuning (twolink, erd, Np = 110, Nc = 1, input box
only), the whole ``ctrl.step`` against the closed-form clip of the scalar QP, and
fast_path=False; measurements recorded from one closed-loop run are replayed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness import Setup, dist, figure, make_ctrl, med, no_gc, p99, pn, replay_step, us


def bench_step(S: Setup, quick: bool) -> dict:
    from mbctl.mpc import FAST_PATH, MPCConfig

    reps = 2 if quick else 12
    n = S.n_steps
    fast = make_ctrl("erd", S.lm, S.traj, n, MPCConfig())
    slow = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(fast_path=False, solver="proxsuite"))

    # One untimed pass records what the limit needs: x(k), z(k) and the box of du(k).
    fast.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    X, Z, LO, HI, DU = [], [], [], [], []
    for k in range(n):
        LO.append(fast.u_min - fast.u_prev)
        HI.append(fast.u_max - fast.u_prev)
        fast.step(k, S.Qm[k], S.Ve[k])
        X.append(np.array(fast.x))
        Z.append(np.array(fast.reference.state(k)))
        DU.append(np.array(fast.dU[: fast.n_in]))
    fast_frac = float(np.mean(fast.log.status == FAST_PATH))
    K_z, K_x = fast.K_z, fast.K_x
    du_lim = np.array([np.clip(K_z @ Z[k] - K_x @ X[k], LO[k], HI[k]) for k in range(n)])
    agree = float(np.max(np.abs(du_lim - np.array(DU))))
    slow.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    du_slow = []
    for k in range(n):
        slow.step(k, S.Qm[k], S.Ve[k])
        du_slow.append(np.array(slow.dU[: slow.n_in]))
    agree_slow = float(np.max(np.abs(np.array(du_slow) - np.array(DU))))

    def limit_pass():
        t = np.empty(n, np.int64)
        for k in range(n):
            x = X[k]
            z = Z[k]
            lo = LO[k]
            hi = HI[k]
            t0 = pn()
            du = np.clip(K_z @ z - K_x @ x, lo, hi)  # the minimal numpy: 2 matvecs, -, clip
            t[k] = pn() - t0
        return t

    def empty_pass():
        t = np.empty(n, np.int64)
        for k in range(n):
            t0 = pn()
            t[k] = pn() - t0
        return t

    tf, tl, ts_, te = [], [], [], []
    with no_gc():
        for rep in range(reps):
            tf.append(replay_step(fast, S.Qm, S.Ve, S.u0, n))
            tl.append(limit_pass())
            ts_.append(replay_step(slow, S.Qm, S.Ve, S.u0, n))
            te.append(empty_pass())
    tf, tl, ts_, te = (np.concatenate(a) for a in (tf, tl, ts_, te))
    f, l, s = us(tf), us(tl), us(ts_)
    figs = {
        "step.erd_vs_limit": figure(
            med(f) / med(l), "x", "ctrl.step (measurement in, torque out) / numpy clip of the scalar QP",
            p99=p99(f) / p99(l), op="<=", bound=2.0),
        "step.erd_noFastPath_vs_fastPath": figure(
            med(s) / med(f), "x", "ctrl.step with fast_path=False (ProxSuite every step) / with the fast path",
            p99=p99(s) / p99(f)),
        "step.erd_noFastPath_vs_limit": figure(
            med(s) / med(l), "x", "ctrl.step with fast_path=False / numpy limit", p99=p99(s) / p99(l)),
    }
    details = {
        "steps": n, "reps": reps, "fast_path_fraction": fast_frac,
        "ctrl_step": dist(tf), "limit": dist(tl), "ctrl_step_no_fast_path": dist(ts_),
        "timer_overhead": dist(te),
        "proxsuite_fixed_overhead_us": med(s) - med(f),
        "du_limit_vs_ctrl_max_abs_Nm": agree, "du_no_fast_path_vs_fast_max_abs_Nm": agree_slow,
    }
    return {"figures": figs, "details": details}
