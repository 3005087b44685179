"""--profile: a statement-by-statement cost breakdown of the controller step, the plant
step and the sensors.
"""

from __future__ import annotations

import time

import numpy as np

from harness import Setup, TS, make_ctrl, med, no_gc, pn, replay_step, us


def micro_breakdown(S: Setup) -> dict:
    """Each statement of MPCController.step, Plant.step and Sensors.measure timed alone
    (the same numpy calls on same-sized buffers), against the whole call."""
    import pinocchio as pin

    from mbctl.mpc import MPCConfig
    from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors

    N = 4000

    def tm(fn):
        for _ in range(200):
            fn()
        t = np.empty(N, np.int64)
        for i in range(N):
            t0 = pn()
            fn()
            t[i] = pn() - t0
        return med(us(t))

    out = {}
    with no_gc():
        base = tm(lambda: None)
        out["(empty lambda: subtract from each line)"] = base
        # -- controller
        ctrl = make_ctrl("erd", S.lm, S.traj, S.n_steps, MPCConfig())
        k = S.n_steps // 2
        q, v = S.Qm[k], S.Ve[k]
        out["ctrl.step (whole; median of a replayed run)"] = med(us(replay_step(ctrl, S.Qm, S.Ve, S.u0, S.n_steps)))
        ctrl.reset(S.Qm[k - 1], S.Ve[k - 1], u_prev=S.u0, n_steps=S.n_steps)
        n = S.robot.n
        xd, xdp, x = np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n + 1)
        q0 = np.array(S.lm.q0)
        out["  np.subtract(q, q0, out=xd[:n])"] = tm(lambda: np.subtract(q, q0, out=xd[:n]))
        out["  xd[n:] = v_est"] = tm(lambda: xd.__setitem__(slice(n, None), v))
        out["  np.subtract(xd, xd_prev, out=x[:2n])"] = tm(lambda: np.subtract(xd, xdp, out=x[: 2 * n]))
        out["  xd_prev[:] = xd"] = tm(lambda: xdp.__setitem__(slice(None), xd))
        out["  measure_output(q) (FK of the output frame)"] = tm(lambda: ctrl.measure_output(q))
        data = S.robot.new_data()
        out["    pin.forwardKinematics alone"] = tm(lambda: pin.forwardKinematics(S.robot.model, data, q))
        out["  reference.state(k)"] = tm(lambda: ctrl.reference.state(k))
        zbuf = np.zeros(ctrl.K_z.shape[1])
        out["  z_buffer[:] = reference.state(k)"] = tm(lambda: zbuf.__setitem__(slice(None), ctrl.reference.state(k)))
        w = np.zeros(ctrl.K_x.shape[1] + ctrl.K_z.shape[1])
        Kw = np.hstack([-ctrl.K_x, ctrl.K_z])
        dU = np.zeros(ctrl.nU)
        out["  np.dot(K_w, w, out=dU) (fast-path core)"] = tm(lambda: np.dot(Kw, w, out=dU))
        out["  _box_ok(dU)"] = tm(lambda: ctrl._box_ok(ctrl.dU))
        out["  perf_counter_ns() x2"] = tm(lambda: (time.perf_counter_ns(), time.perf_counter_ns()))
        u, up = np.zeros(1), np.zeros(1)
        out["  np.add(u_prev, dU[:n_in], out=u)"] = tm(lambda: np.add(up, dU[:1], out=u))
        logs = ctrl.log

        def log5():
            logs.solve_us[k] = 1.0
            logs.iterations[k] = 0
            logs.status[k] = 0
            logs.slack[k] = 0.0
            logs.band_active[k] = False

        out["  5 log stores (StepLog)"] = tm(log5)
        # -- plant
        plant = Plant(S.robot, PlantConfig(), TS)
        plant.reset(S.res.q[k])  # at rest, a deflected spring, no torque: stays bounded
        uc = np.zeros(S.robot.n_in)
        out["plant.step (whole, substeps=%d)" % plant.substeps] = tm(lambda: plant.step(uc))
        lim = plant.robot.effort_limit
        ut = np.zeros_like(uc)
        out["  np.clip(u, -lim, lim, out=)"] = tm(lambda: np.clip(uc, -lim, lim, out=ut))
        b = np.zeros((3, n))
        c = np.zeros(n)
        act = S.robot.actuated
        tau = np.zeros(S.robot.n_in)

        def fancy():
            b[0, act] += tau

        out["  b[:] = c"] = tm(lambda: b.__setitem__(slice(None), c))
        out["  b[0, act] += tau (fancy index; x3 per substep)"] = tm(fancy)
        tmid = np.zeros_like(tau)

        def fancy_expr():
            b[1, act] += uc + 0.5 * tmid

        out["  b[1, act] += u + e_half * tau_mid (2 temporaries)"] = tm(fancy_expr)
        a0 = int(act[0])

        def sliced():
            b[0, a0 : a0 + 1] += tau

        out["    the same with a basic slice b[0, a:a+1] += tau"] = tm(sliced)
        s = np.array(plant.s)
        kk = np.zeros((4, 2 * n))
        f = np.zeros(n)
        out["    pin.aba alone"] = tm(lambda: pin.aba(plant.model, plant.data, s[:n], s[n:], f))
        out["    np.dot(KD, s, out=f)"] = tm(lambda: np.dot(plant._KD, s, out=f))
        st = np.zeros(2 * n)

        def stage():
            np.multiply(kk[0], 0.5e-3, out=st)
            st.__iadd__(s)

        out["  RK4 stage: multiply(out) + iadd (x3 per substep)"] = tm(stage)
        sc = s.copy()  # scratch state: the combination is applied to it, not to s

        def combine():
            kk[1] += kk[2]
            kk[1] *= 2.0
            kk[1] += kk[0]
            kk[1] += kk[3]
            kk[1] *= 1e-3 / 6.0
            sc.__iadd__(kk[1])

        out["  RK4 combination (6 in-place ops)"] = tm(combine)
        wts = np.array([1.0, 2.0, 2.0, 1.0]) * (1e-3 / 6.0)
        inc = np.zeros(2 * n)
        out["    the same as one np.dot(weights, k, out=) + iadd"] = tm(
            lambda: (np.dot(wts, kk, out=inc), sc.__iadd__(inc)))
        out["  _check() (finite, limits, speed)"] = tm(plant._check)
        qlo, qhi = plant._q_lo.tolist(), plant._q_hi.tolist()

        def py_check():
            for qi, lo, hi in zip(plant.q.tolist(), qlo, qhi):
                if not lo <= qi <= hi:
                    return False
            return True

        out["    pure-Python bounds test on q.tolist() (NaN fails too)"] = tm(py_check)
        qv = plant.q
        out["    np.all(np.isfinite(q))"] = tm(lambda: np.all(np.isfinite(qv)))
        out["    bool(np.isfinite(q).all())"] = tm(lambda: bool(np.isfinite(qv).all()))
        # -- sensors
        sens = Sensors(SensorConfig(), TS, n)
        sens.reset(S.res.q[k])
        qk = S.res.q[k]
        out["sensors.measure (whole)"] = tm(lambda: sens.measure(qk))
        out["  filter.step (Butterworth, order 1)"] = tm(lambda: sens.filter.step(sens._diff, sens.v_est))
        from mbctl.plant import quantize

        qout = np.zeros(n)
        out["  quantize(q, resolution, out=)"] = tm(lambda: quantize(qk, sens.resolution, out=qout))
    return out
