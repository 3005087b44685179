"""The plant's integrators, apart from the plant (:class:`mbctl.plant.Plant`): each advances
the plant's state s = [q; q'] and applied torque over one control period, under a zero-order-
hold torque command and the exact actuator lag, with Pinocchio's dynamics.

- :class:`RK4`: the reference, fixed-step RK4, every stage one matrix product on the plant's
  buffer and one ``pin.aba`` (:meth:`RK4.stage_maps`).
- :class:`Rosenbrock`: Shampine's four-stage Rosenbrock method on ``pin.computeABADerivatives``
  (A-stable: for arms whose fastest poles are far above the control bandwidth), with an
  embedded error estimate.

Their compiled twins are :func:`mbctl.compiled.plant_advance` (kernels in
:mod:`mbctl.kernels`). The plant picks one (:func:`mbctl.plant.plant_scheme`) and calls its
``step``; the divergence test stays the plant's (``plant._check``).
"""

from __future__ import annotations

import numpy as np

from mbctl.errors import ConfigError
from mbctl.kernels_layout import ONE


class RK4:
    """The reference RK4 on the plant's own buffer (:class:`mbctl.plant.Plant`: its state,
    stage rows W and the command are views of one buffer, which the compiled kernels share).
    The stage maps are built on the first step (the compiled loop does not use them; a
    many-substep map is large)."""

    name = "rk4"
    error_estimate = 0.0  # RK4 keeps no error estimate

    def __init__(self, plant):
        self.plant = plant
        self._substeps = None

    def stage_maps(self) -> tuple:
        """The RK4 of :meth:`step` as linear maps on Z = B[ONE : u + n_in], the slice of the
        plant buffer from its constant 1 to the command u: it holds the state s = [q; v], the
        stage accelerations a_0 .. a_3 (row i of W), the torque tau at the start of the
        period and the clipped command u. Everything RK4 needs but the ABA is linear in Z:

            q_i, v_i    = x + c_i k_{i-1}            (k_j = [v_j; a_j], x_j = [q_j; v_j])
            f_i         = c + P tau(t_i) - [K D] x_i  (tau(t) = u + (tau0 - u) e^{-t/T})
            s+ - s      = (h/6) (k_0 + 2 k_1 + 2 k_2 + k_3)
            tau(Ts)     = u + (tau0 - u) e^{-Ts/T}

        so one matrix product gives a stage's [q_i; v_i; f_i], and one the substep's state
        increment. Returns, per substep, ((G_i, Y_i, q_i, v_i, f_i, a_i) for the four
        stages, G_s, out): G_i maps Z to Y_i = [q_i; v_i; f_i], a work row of its own (not in
        Z), and G_s to out, the increment of s; the last substep's G_s also gives tau(Ts)
        below it."""
        p = self.plant
        n, n_in, L = p.n, p.robot.n_in, p._layout
        z0 = ONE
        nz = L.u + n_in - z0
        eye = np.eye(n)

        def cols(at: int, width: int) -> np.ndarray:  # rows picking B[at : at + width] from Z
            M = np.zeros((width, nz))
            M[:, at - z0 : at - z0 + width] = np.eye(width)
            return M

        one = np.zeros((1, nz))
        one[0, 0] = 1.0
        q, v = cols(L.W, n), cols(L.W + n, n)
        a = [cols(L.W + 3 * n * i + 2 * n, n) for i in range(4)]
        tau0, u = cols(L.tau, n_in), cols(L.u, n_in)
        P = eye[:, p._act_list]  # joint torque of the inputs
        T, h = p.config.actuator_tau, p.h

        def decay(t: float) -> float:  # e^{-t/T}; an ideal actuator applies u at once
            return float(np.exp(-t / T)) if T > 0 else 0.0

        def force(t: float, qi: np.ndarray, vi: np.ndarray) -> np.ndarray:
            e = decay(t)
            return p._c[:, None] * one + P @ ((1.0 - e) * u + e * tau0) - p.robot.K @ qi - p.robot.D @ vi

        Y = np.zeros((4, 3 * n))  # the stages' [q_i; v_i; f_i], read by pin.aba
        views = [(Y[i], Y[i, :n], Y[i, n : 2 * n], Y[i, 2 * n :], p._W[i, 2 * n :]) for i in range(4)]
        substeps = []
        for j in range(p.substeps):
            t = j * h
            qi, vi = q, v
            stages, k = [], []
            for i, (ci, ti) in enumerate(((0.0, t), (0.5 * h, t + 0.5 * h), (0.5 * h, t + 0.5 * h), (h, t + h))):
                if i:
                    qi, vi = q + ci * k[-1][0], v + ci * k[-1][1]
                G = np.vstack([qi, vi, force(ti, qi, vi)])
                stages.append((np.ascontiguousarray(G), *views[i]))
                k.append((vi, a[i]))
            w = (1.0, 2.0, 2.0, 1.0)
            Gs = (h / 6.0) * np.vstack([sum(wi * kv for wi, (kv, _) in zip(w, k)),
                                        sum(wi * ka for wi, (_, ka) in zip(w, k))])
            substeps.append((tuple(stages), Gs))
        # the last substep's map also gives the torque at the end of the period
        e = decay(p.substeps * h)
        substeps[-1] = (substeps[-1][0], np.vstack([substeps[-1][1], (1.0 - e) * u + e * tau0]))
        self._inc = np.zeros(2 * n + n_in)  # [s+ - s; tau(Ts)] of a substep
        self._ds, self._tau_next = self._inc[: 2 * n], self._inc[2 * n :]
        return tuple((stages, np.ascontiguousarray(Gs), self._inc[: len(Gs)]) for stages, Gs in substeps)

    def step(self, u_cmd: np.ndarray) -> None:
        """Advance one control period with the torque command ``u_cmd`` [N m] (ZOH): per RK4
        stage one matrix product and one ``pin.aba`` call (:meth:`stage_maps`)."""
        p = self.plant
        if self._substeps is None:
            self._substeps = self.stage_maps()
        Z, dot, aba, model, data = p._Z, np.dot, p._aba, p.model, p.data
        # a handful of scalars: plain floats are cheaper than numpy's ufuncs
        p._u[:] = [min(max(x, -lim), lim) for x, lim in zip(u_cmd.tolist(), p._limit_list)]
        s, ds = p.s, self._ds
        for stages, Gs, out in self._substeps:
            for G, y, q, v, f, a in stages:
                dot(G, Z, out=y)
                a[:] = aba(model, data, q, v, f)
            dot(Gs, Z, out=out)
            s += ds
        p.tau[:] = self._tau_next
        p._check()


class Rosenbrock:
    """Shampine's four-stage Rosenbrock method (L. F. Shampine, "Implementation of Rosenbrock
    methods", ACM TOMS 8 (1982); the coefficients as in Numerical Recipes' ``stiff``):
    order 4, A-stable, an embedded order-3 solution for the error estimate, three
    evaluations of the dynamics and one Jacobian per step. Its buffer holds the plant's
    state from its construction on (:mod:`mbctl.kernels`' ``_ros_offsets`` reads it)."""

    name = "rosenbrock"
    _ROS = {"gam": 0.5, "a21": 2.0, "a31": 48 / 25, "a32": 6 / 25, "c21": -8.0, "c31": 372 / 25,
            "c32": 12 / 5, "c41": -112 / 125, "c42": -54 / 125, "c43": -2 / 5, "b1": 19 / 9,
            "b2": 0.5, "b3": 25 / 108, "b4": 125 / 108, "e1": 17 / 54, "e2": 7 / 36, "e4": 125 / 108,
            "c1x": 0.5, "c2x": -1.5, "c3x": 121 / 50, "c4x": 29 / 250, "a2x": 1.0, "a3x": 0.6}

    def __init__(self, plant):
        """Work arrays of :meth:`step` (nothing is allocated per step); from now on the
        plant's state s = [q; v], its torque and its command are views of this buffer."""
        for name in ("n", "robot", "model", "data", "q", "v", "s", "tau", "substeps", "config", "h", "ts", "_c",
                     "_s_lo_list", "_s_hi_list", "_limit_list", "_act_list", "_act", "_aba", "_check"):
            setattr(self, name, getattr(plant, name))
        import pinocchio as pin

        n, robot = self.n, self.robot
        K, D = robot.K, robot.D
        if np.count_nonzero(K - np.diag(np.diag(K))) or np.count_nonzero(D - np.diag(np.diag(D))):
            raise ConfigError(f"{robot.urdf_path.name}: plant.integrator = 'rosenbrock' needs diagonal "
                              "joint stiffness and damping (one spring and damper per joint)")
        self._abad = pin.computeABADerivatives
        d = self.data
        pin.computeABADerivatives(self.model, d, self.q, self.v, np.zeros(n))
        # Pinocchio's own arrays, read after each call (views: no copy)
        self._ddq, self._dq, self._dv, self._Minv = d.ddq, d.ddq_dq, d.ddq_dv, d.Minv
        self._kd, self._dd = np.diag(K).copy(), np.diag(D).copy()
        n_in, sub = len(self._act_list), self.substeps
        T, h, c = self.config.actuator_tau, self.h, self._ROS
        # One buffer for the numpy path and the compiled kernels (mbctl.kernels._ros_offsets):
        # [n, n_in, h, al, 1/T, substeps, e^{-Ts/T}, err | decay (3 per substep) | s | y | r |
        #  G (4 x 2n) | f | t | dadt | c | kd | dd | lo | hi | tau0 | u | tau | limit | act]
        self._al = 1.0 / (c["gam"] * h)
        decay = [float(np.exp(-t / T)) if T > 0 else 0.0
                 for j in range(sub) for t in (j * h, j * h + c["a2x"] * h, j * h + c["a3x"] * h)]
        head = [n, n_in, h, self._al, 1.0 / T if T > 0 else 0.0, sub,
                float(np.exp(-self.ts / T)) if T > 0 else 0.0, 0.0]
        o = 8 + 3 * sub
        W = self._RW = np.zeros(o + 24 * n + 5 * n_in)
        W[:o] = head + decay
        views = {}
        for name, width in (("s", 2 * n), ("y", 2 * n), ("r", 2 * n), ("G", 8 * n), ("f", n), ("t", n),
                            ("dadt", n), ("c", n), ("kd", n), ("dd", n), ("lo", 2 * n), ("hi", 2 * n),
                            ("tau0", n_in), ("u", n_in), ("tau", n_in), ("lim", n_in), ("act", n_in)):
            views[name] = W[o : o + width]
            o += width
        assert o == W.size
        views["s"][:] = self.s
        views["tau"][:] = self.tau
        views["c"][:] = self._c
        views["kd"][:], views["dd"][:] = self._kd, self._dd
        views["lo"][:], views["hi"][:] = self._s_lo_list, self._s_hi_list
        views["lim"][:], views["act"][:] = self._limit_list, self._act_list
        # the state, the torque and the command are these views from now on
        self.s = views["s"]
        self.q, self.v = self.s[:n], self.s[n:]
        self.tau, self._u, self._tau0 = views["tau"], views["u"], views["tau0"]
        self._y, self._r, self._fr, self._tmp, self._dadt = views["y"], views["r"], views["f"], views["t"], views["dadt"]
        self._G = views["G"].reshape(4, 2 * n)
        self._Mx = np.zeros((3, n, n))  # J_q, J_v and the compiled path's LU factors of S
        self._piv = np.zeros(n, np.int64)
        self._Jq, self._Jv = self._Mx[0], self._Mx[1]
        self._S, self._Si = np.zeros((n, n)), np.zeros((n, n))
        self._tmp2 = np.zeros(n)
        self._err = np.zeros(n)
        self._eye_al2 = np.eye(n) * self._al**2
        self._Minv_act = np.zeros((n, n_in))
        self._tq = np.zeros(n_in)
        self._w = np.zeros(2 * n)
        self._ros_decay = [tuple(decay[3 * j : 3 * j + 3]) for j in range(sub)]
        self._ros_end = head[6]
        plant.s, plant.q, plant.v, plant.tau, plant._u = self.s, self.q, self.v, self.tau, self._u

    @property
    def error_estimate(self) -> float:
        """Rosenbrock: the largest embedded (order-3) error estimate of q over the last
        period [rad], an upper bound of the step's own error."""
        return float(self._RW[7])

    def _ros_force(self, q, v, e: float, tau0, u) -> np.ndarray:
        """f = c + P tau(t) - K q - D v, with tau(t) = u + (tau0 - u) e, e = e^{-t/T}."""
        fr, tq = self._fr, self._tq
        np.multiply(self._kd, q, out=fr)
        np.subtract(self._c, fr, out=fr)
        np.multiply(self._dd, v, out=self._tmp)
        fr -= self._tmp
        np.subtract(tau0, u, out=tq)
        tq *= e
        tq += u
        fr[self._act] += tq
        return fr

    def _ros_solve(self, r, g) -> None:
        """g = (I / (gam h) - J)^{-1} r for J = [[0, I], [J_q, J_v]], by its n x n Schur
        complement S = al^2 I - al J_v - J_q (al = 1 / (gam h)): g_q = S^{-1} (r_v + al r_q -
        J_v r_q), g_v = al g_q - r_q."""
        n, al = self.n, self._al
        rq, rv = r[:n], r[n:]
        t = self._tmp
        np.dot(self._Jv, rq, out=t)
        np.subtract(rv, t, out=t)
        np.multiply(rq, al, out=self._tmp2)
        t += self._tmp2
        gq, gv = g[:n], g[n:]
        np.dot(self._Si, t, out=gq)
        np.multiply(gq, al, out=gv)
        gv -= rq

    def _combine(self, out, G, coeffs, into: bool = False) -> None:
        """out = sum_i coeffs[i] G[i] (``into``: out += that), term by term in order,
        through the scratch row (no allocation)."""
        w = self._w
        for i, ci in enumerate(coeffs):
            if i == 0 and not into:
                np.multiply(G[0], ci, out=out)
            else:
                np.multiply(G[i], ci, out=w)
                out += w

    def _stage_solve(self, r, a, dadt, cx: float, g) -> None:
        """A stage's right-hand side r += [y_v; a + cx dadt] and its solve into g."""
        n = self.n
        wq = self._w[:n]
        r[:n] += self._y[n:]
        r[n:] += a
        np.multiply(dadt, cx, out=wq)
        r[n:] += wq
        self._ros_solve(r, g)

    def step(self, u_cmd: np.ndarray) -> None:
        """Advance one control period with the torque command ``u_cmd`` [N m] (ZOH) by
        Shampine's Rosenbrock method (see :class:`mbctl.plant.PlantConfig`); keeps the largest embedded
        error estimate of the period's q in ``error_estimate`` [rad]."""
        n, h, c = self.n, self.h, self._ROS
        model, data, aba = self.model, self.data, self._aba
        self._u[:] = [min(max(x, -lim), lim) for x, lim in zip(u_cmd.tolist(), self._limit_list)]
        u = self._u
        tau0 = self._tau0
        tau0[:] = self.tau
        w, wq = self._w, self._w[:n]  # scratch for the scaled sums (no allocation)
        T = self.config.actuator_tau
        s, q, v = self.s, self.q, self.v
        G, y, r = self._G, self._y, self._r
        yq, yv, rq, rv = y[:n], y[n:], r[:n], r[n:]
        Jq, Jv, S, Minv = self._Jq, self._Jv, self._S, self._Minv
        err = 0.0
        for e0, e2, e3 in self._ros_decay:
            f = self._ros_force(q, v, e0, tau0, u)
            self._abad(model, data, q, v, f)
            # the Jacobian of [v; a(q, v)]: a's own derivatives and the springs' and dampers'
            np.multiply(Minv, self._kd, out=Jq)
            np.subtract(self._dq, Jq, out=Jq)
            np.multiply(Minv, self._dd, out=Jv)
            np.subtract(self._dv, Jv, out=Jv)
            np.multiply(Jv, self._al, out=S)
            np.subtract(self._eye_al2, S, out=S)
            S -= Jq
            self._Si[...] = np.linalg.inv(S)
            # d a / d t through the actuator lag: M^{-1} P tau'(t), tau' = -(tau0 - u) e / T
            if T > 0:
                self._Minv_act[...] = Minv[:, self._act]
                np.subtract(tau0, u, out=self._tq)
                self._tq *= -e0 / T
                np.dot(self._Minv_act, self._tq, out=self._dadt)
            dadt = self._dadt
            # stage 1
            rq[:] = v
            np.multiply(dadt, h * c["c1x"], out=rv)
            rv += self._ddq
            self._ros_solve(r, G[0])
            # stage 2
            self._combine(y, G, (c["a21"],))
            y += s
            a2 = aba(model, data, yq, yv, self._ros_force(yq, yv, e2, tau0, u))
            self._combine(r, G, (c["c21"] / h,))
            self._stage_solve(r, a2, dadt, h * c["c2x"], G[1])
            # stage 3
            self._combine(y, G, (c["a31"], c["a32"]))
            y += s
            a3 = aba(model, data, yq, yv, self._ros_force(yq, yv, e3, tau0, u))
            self._combine(r, G, (c["c31"] / h, c["c32"] / h))
            self._stage_solve(r, a3, dadt, h * c["c3x"], G[2])
            # stage 4: the dynamics of stage 3 again
            self._combine(r, G, (c["c41"] / h, c["c42"] / h, c["c43"] / h))
            self._stage_solve(r, a3, dadt, h * c["c4x"], G[3])
            # the step and its error estimate (order 4 against the embedded order 3)
            self._combine(s, G, (c["b1"], c["b2"], c["b3"], c["b4"]), into=True)
            e = self._err
            np.multiply(G[0, :n], c["e1"], out=e)
            np.multiply(G[1, :n], c["e2"], out=wq)
            e += wq
            np.multiply(G[3, :n], c["e4"], out=wq)
            e += wq
            err = max(err, float(np.abs(e).max()))
        self._RW[7] = err
        np.subtract(tau0, u, out=self._tq)
        self._tq *= self._ros_end
        np.add(u, self._tq, out=self.tau)
        self._check()
