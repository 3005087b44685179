"""Section 6, peers (issue 12, item 4): the paper's control step (twolink, erd, Np = 110,
Nc = 1, Q = R = S = 1, |u| <= u_max) posed to qpmpc (its QP built once, solved with DAQP
through qpsolvers) and to do-mpc (casadi + IPOPT), on the x(k), r_J(k) = N z(k) and
u(k-1) of mbctl's own replayed steps. Their first input u(k) is checked against mbctl's,
and their time a step is measured alternated with mbctl's ``ctrl.step``.

The peers need the optional extra ``pip install 'mbctl[peers]'`` (qpmpc, qpsolvers, daqp,
do-mpc, casadi); without it, and in ``--quick``, the section is skipped with a note.

How each peer gets the same problem (mbctl: min (r_J - Y)' W_y (r_J - Y) + R du(k)^2 over
the velocity form x(k+1) = A x(k) + B du(k), y = C x, Y = F x + Phi du(k), the move held
(du = 0) after Nc = 1 step, u_min <= u(k-1) + du(k) <= u_max):

- qpmpc (``MPCProblem`` -> ``MPCQP``, built once): the same A and B, one input variable
  per horizon step; Nc = 1 as a time-varying input matrix, B on the first stage and 0
  after (the later inputs then cost R u^2 and nothing else, so they are 0); the box as
  two input rows on the first stage. Per step: the state, the targets and the goal are
  set, ``update_cost_vector`` recomputes q, and the box rows of h are written (with no
  state rows, qpmpc's h is its ineq_vector). qpmpc weighs the whole state with one
  scalar, so its state is the velocity form in coordinates x' = T x, T = diag(eps I, I):
  the joint-increment states get weight eps^2 Q (eps = ``QPMPC_EPS``), the outputs Q, as
  in mbctl. That is the one difference from mbctl's problem; the first-input check bounds
  its effect. The QP is solved by DAQP through its own API (set up once, q and h updated,
  warm active set), and, for comparison, through ``qpsolvers.solve_qp`` as
  ``qpmpc.solve_mpc`` does (DAQP set up at every solve).
- do-mpc (a discrete model, IPOPT): exactly mbctl's cost and model, with time-varying
  parameters: the reference r_J over the horizon, u(k-1), and a flag that is 1 on the
  first stage and 0 after, multiplying B du (Nc = 1; the later moves then cost R du^2 and
  nothing else, so they are 0); the box as two nonlinear constraints on
  u(k-1) + flag du. IPOPT's tolerance is ``DOMPC_TOL``.
"""

from __future__ import annotations

import importlib
import io
import contextlib
import warnings

import numpy as np

from harness import Setup, dist, figure, log, make_ctrl, med, no_gc, p99, pn, replay_step

PEER_MODULES = ("qpmpc", "qpsolvers", "daqp", "do_mpc", "casadi")
EXTRA_NOTE = "pip install 'mbctl[peers]' (qpmpc, qpsolvers, daqp, do-mpc, casadi)"
QPMPC_EPS = 1e-8  # weight scale of qpmpc's joint-increment states (see the module doc)
DOMPC_TOL = 1e-10  # IPOPT's tol for do-mpc
TOL_NM = 1e-9  # first-input agreement of a peer with mbctl [N m] (|u| reaches 0.54 N m)
U_MAX_SAT = 0.03  # the saturating box of the agreement check [N m] (as box.* in solvers.py)


def missing_peers() -> list[str]:
    """The peer packages that cannot be imported."""
    out = []
    for name in PEER_MODULES:
        try:
            with warnings.catch_warnings():  # do-mpc warns about its optional features
                warnings.simplefilter("ignore")
                importlib.import_module(name)
        except ImportError:
            out.append(name)
    return out


def record(ctrl, S: Setup, n: int) -> dict:
    """One untimed replay of n steps: x(k), r_J(k), u(k-1) and mbctl's u(k)."""
    ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    X, R, UP, U = [], [], [], []
    for k in range(n):
        UP.append(np.array(ctrl.u_prev))
        U.append(np.array(ctrl.step(k, S.Qm[k], S.Ve[k])))
        X.append(np.array(ctrl.x))
        R.append(ctrl.reference.horizon(k))
    return {"x": X, "rJ": R, "u_prev": UP, "u": U, "status": np.array(ctrl.log.status[:n])}


def _weight(value, size, name):
    w = np.atleast_1d(np.asarray(value, float))
    if w.size != 1 and not np.all(w == w[0]):
        raise ValueError(f"{name} = {value}: qpmpc and this peer set-up take one scalar weight")
    return float(w[0])


class QpmpcDaqp:
    """mbctl's step as a qpmpc problem, its QP built once, solved with DAQP (qpsolvers)."""

    def __init__(self, ctrl, via: str = "daqp", eps: float = QPMPC_EPS):
        from qpmpc import MPCProblem
        from qpmpc.mpc_qp import MPCQP
        import qpsolvers

        cfg, vf = ctrl.config, ctrl.vf
        if cfg.Nc != 1:
            raise ValueError("the qpmpc peer poses Nc = 1 (the paper's step) only")
        self.n_aug, self.n_in, self.n_out, self.Np = vf.n_aug, ctrl.n_in, ctrl.n_out, cfg.Np
        nd = self.n_aug - self.n_out  # the joint-increment states
        self.T = np.concatenate([np.full(nd, eps), np.ones(self.n_out)])
        A = (self.T[:, None] * vf.A) / self.T[None, :]  # T A T^-1
        B = self.T[:, None] * vf.B
        n_in, Np = self.n_in, self.Np
        # Nc = 1: only the first stage's input moves the state; the later ones cost R u^2
        # and nothing else, so they are 0. The box is on the first stage only.
        B_k = [B] + [np.zeros_like(B)] * (Np - 1)
        D_k = [np.vstack([np.eye(n_in), -np.eye(n_in)])] + [np.zeros((0, n_in))] * (Np - 1)
        e_k = [np.zeros(2 * n_in)] + [np.zeros(0)] * (Np - 1)
        self.u_max, self.u_min = np.array(ctrl.u_max), np.array(ctrl.u_min)
        self.problem = MPCProblem(
            transition_state_matrix=A, transition_input_matrix=B_k, ineq_state_matrix=None,
            ineq_input_matrix=D_k, ineq_vector=e_k, nb_timesteps=Np,
            terminal_cost_weight=_weight(cfg.S, self.n_out, "S"),
            stage_state_cost_weight=_weight(cfg.Q, self.n_out, "Q"),
            stage_input_cost_weight=_weight(cfg.R, n_in, "R"),
            initial_state=np.zeros(self.n_aug), goal_state=np.zeros(self.n_aug),
            target_states=np.zeros(self.Np * self.n_aug))
        self.qp = MPCQP(self.problem)
        self._targets = np.zeros((self.Np, self.n_aug))  # increments' targets stay 0
        self._goal = np.zeros(self.n_aug)
        self.n_vars, self.n_rows = self.qp.P.shape[0], self.qp.G.shape[0]
        self.via = via
        if via == "qpsolvers":  # what qpmpc.solve_mpc calls: DAQP set up at every solve
            self._solve_qp = qpsolvers.solve_qp
        elif via == "daqp":  # DAQP's own API: set up once, then update q and h (warm active set)
            import daqp

            self._blower = np.full(self.n_rows, -1e30)  # G U <= h only
            self._m = daqp.Model()
            flag, _ = self._m.setup(np.array(self.qp.P), self.qp.q.copy(), np.array(self.qp.G),
                                    self.qp.h.copy(), self._blower.copy(), np.zeros(self.n_rows, np.int32))
            if flag < 0:
                raise RuntimeError(f"DAQP cannot set up qpmpc's QP (exit flag {flag})")
        else:
            raise ValueError(f"via = {via!r}; expected 'daqp' or 'qpsolvers'")

    def step(self, x, rJ, u_prev):
        """u(k) for the velocity-form state x(k), r_J(k) and u(k-1)."""
        self.update(x, rJ, u_prev)
        return self.solve(u_prev)

    def update(self, x, rJ, u_prev):
        """qpmpc's part: the problem's state, targets and goal, q, and the box rows of h."""
        p, n_in, Np = self.problem, self.n_in, self.Np
        r = rJ.reshape(Np, self.n_out)
        t = self._targets
        t[1:, -self.n_out:] = r[:-1]  # stage i = 1 .. Np-1: y(k+i) against r_J row i-1
        self._goal[-self.n_out:] = r[-1]  # the terminal stage Np
        p.update_initial_state(self.T * x)
        p.update_target_states(t)
        p.update_goal_state(self._goal)
        qp = self.qp
        qp.update_cost_vector(p)
        qp.h[:n_in] = self.u_max - u_prev  # the box rows of the first stage (C = None: h = e)
        qp.h[n_in:2 * n_in] = u_prev - self.u_min

    def solve(self, u_prev):
        """The solver's part: DAQP on the QP as last updated; u(k)."""
        qp = self.qp
        if self.via == "daqp":
            self._m.update(f=qp.q, bupper=qp.h, blower=self._blower)
            sol, _fval, flag, _info = self._m.solve()
            if flag <= 0:
                raise RuntimeError(f"DAQP failed on qpmpc's QP (exit flag {flag})")
        else:
            sol = self._solve_qp(qp.P, qp.q, qp.G, qp.h, solver="daqp")
        return u_prev + sol[:self.n_in]


def _split(peer, rec, idx) -> dict:
    """Where a qpmpc step goes: its update and the solve, each timed alone [ns]."""
    t_up, t_so = np.empty(len(idx), np.int64), np.empty(len(idx), np.int64)
    with no_gc():
        for j, k in enumerate(idx):
            x, rj, up = rec["x"][k], rec["rJ"][k], rec["u_prev"][k]
            t0 = pn()
            peer.update(x, rj, up)
            t1 = pn()
            peer.solve(up)
            t_so[j], t_up[j] = pn() - t1, t1 - t0
    return {"qpmpc_update": dist(t_up), "solve": dist(t_so)}


class DoMpcPeer:
    """mbctl's step as a do-mpc MPC (discrete model, IPOPT), warm-started by do-mpc."""

    def __init__(self, ctrl, tol: float = DOMPC_TOL):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import casadi
            import do_mpc

        with contextlib.suppress(AttributeError):  # casadi >= 3.8: keep its legacy numpy
            casadi.GlobalOptions.setNumpyMode(-1)  # behaviour, without the notice on stderr
        cfg, vf = ctrl.config, ctrl.vf
        if cfg.Nc != 1:
            raise ValueError("the do-mpc peer poses Nc = 1 (the paper's step) only")
        n_aug, n_in, n_out, Np = vf.n_aug, ctrl.n_in, ctrl.n_out, cfg.Np
        self.n_in, self.n_out, self.Np = n_in, n_out, Np
        Q = np.broadcast_to(np.asarray(cfg.Q, float), (n_out,))
        S = np.broadcast_to(np.asarray(cfg.S, float), (n_out,))
        R = np.broadcast_to(np.asarray(cfg.R, float), (n_in,))
        model = do_mpc.model.Model("discrete")
        x = model.set_variable("_x", "x", shape=(n_aug, 1))
        du = model.set_variable("_u", "du", shape=(n_in, 1))
        r = model.set_variable("_tvp", "r", shape=(n_out, 1))
        up = model.set_variable("_tvp", "u_prev", shape=(n_in, 1))
        move = model.set_variable("_tvp", "move", shape=(1, 1))
        model.set_rhs("x", casadi.DM(vf.A) @ x + casadi.DM(vf.B) @ (move * du))
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = Np
        mpc.settings.t_step = vf.ts
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        mpc.settings.nlpsol_opts["ipopt.tol"] = tol
        e = casadi.DM(vf.C) @ x - r
        lterm = casadi.sum1(casadi.DM(Q) * e**2) + casadi.sum1(casadi.DM(R) * du**2)
        mterm = casadi.sum1(casadi.DM(S) * e**2)
        mpc.set_objective(mterm=mterm, lterm=lterm)
        mpc.set_rterm(du=0.0)  # the move's weight is in lterm (R du^2)
        u_max, u_min = np.asarray(ctrl.u_max, float), np.asarray(ctrl.u_min, float)
        mpc.set_nl_cons("u_max", up + move * du, ub=u_max)
        mpc.set_nl_cons("u_min", -(up + move * du), ub=-u_min)
        tvp = mpc.get_tvp_template()
        self._tvp = tvp
        self._r_all = np.zeros((Np + 1, n_out))
        self._up = np.zeros(n_in)

        def tvp_fun(t_now):
            for i in range(Np + 1):
                tvp["_tvp", i, "r"] = self._r_all[i]
                tvp["_tvp", i, "u_prev"] = self._up
                tvp["_tvp", i, "move"] = 1.0 if i == 0 else 0.0
            return tvp

        mpc.set_tvp_fun(tvp_fun)
        with contextlib.redirect_stdout(io.StringIO()):
            mpc.setup()
        self.mpc = mpc
        self.n_vars = int(mpc.opt_x.size)
        self._started = False

    def start(self, x, u_prev):
        """do-mpc's initial guess: the first state, u(k-1), zeros."""
        self.mpc.x0 = np.asarray(x, float).reshape(-1, 1)
        self.mpc.u0 = np.zeros((self.n_in, 1))
        self.mpc.set_initial_guess()

    def step(self, x, rJ, u_prev):
        r = rJ.reshape(self.Np, self.n_out)
        self._r_all[1:] = r  # stage i = 1 .. Np (the terminal one included)
        self._r_all[0] = r[0]  # stage 0: y(k) is given; its term is a constant
        self._up[:] = u_prev
        du = self.mpc.make_step(np.asarray(x, float).reshape(-1, 1))
        return u_prev + du.ravel()


def _peer_pass(peer, rec, idx):
    """Time each peer step on the recorded steps idx [ns]; its u(k)."""
    t = np.empty(len(idx), np.int64)
    U = np.empty((len(idx), rec["u"][0].size))
    X, RJ, UP = rec["x"], rec["rJ"], rec["u_prev"]
    step = peer.step
    for j, k in enumerate(idx):
        x, rj, up = X[k], RJ[k], UP[k]
        t0 = pn()
        u = step(x, rj, up)
        t[j] = pn() - t0
        U[j] = u
    return t, U


def _compiled(ctrl):
    """Whether mbctl's compiled step (``mbctl.compiled.controller_step``, numba kernels) can be timed."""
    try:
        from mbctl.simulate import numba_available
    except ImportError:  # before the compiled kernels
        return False
    from mbctl.mpc import MPCController

    return isinstance(ctrl, MPCController) and numba_available()


def replay_compiled(ctrl, S: Setup, n: int):
    """``replay_step`` with mbctl's compiled step: times [ns] and u(k) of steps 0 .. n-1."""
    ctrl.reset(S.Qm[0], S.Ve[0], u_prev=S.u0, n_steps=n)
    from mbctl.compiled import controller_step

    step = controller_step(ctrl)  # after reset: it binds the run's log
    t = np.empty(n, np.int64)
    U = np.empty((n, ctrl.n_in))
    Qm, Ve = S.Qm, S.Ve
    for k in range(n):
        q = Qm[k]
        v = Ve[k]
        t0 = pn()
        u = step(k, q, v)
        t[k] = pn() - t0
        U[k] = u
    return t, U


def _timed(ctrl, S, peer, rec, idx, reps, compiled=False):
    """Alternated, reps times: mbctl's replay of steps 0 .. max(idx) (and, if ``compiled``,
    the same with mbctl's compiled step), then the peer on idx."""
    n = max(idx) + 1
    t_mb, t_cp, t_pe, diffs = [], [], [], []
    U_mb = np.array(rec["u"])[idx]
    cp_diff = 0.0
    if compiled:
        replay_compiled(ctrl, S, n)  # numba compiles (or loads its cache) on the first call
    with no_gc():
        for _ in range(reps):
            t_mb.append(replay_step(ctrl, S.Qm, S.Ve, S.u0, n))
            if compiled:
                t, U = replay_compiled(ctrl, S, n)
                t_cp.append(t)
                cp_diff = max(cp_diff, float(np.max(np.abs(U - np.array(rec["u"])[:n]))))
            t, U = _peer_pass(peer, rec, idx)
            t_pe.append(t)
            diffs.append(float(np.max(np.abs(U - U_mb))))
    out = (np.concatenate(t_mb), np.concatenate(t_pe), max(diffs))
    if compiled:
        return out + (np.concatenate(t_cp), cp_diff)
    return out + (None, None)


def _agree(peer, rec, idx, exact):
    """Max |u_peer - u_mbctl| and max |u_peer - u_exact| over the steps idx [N m]."""
    _, U = _peer_pass(peer, rec, idx)
    return (float(np.max(np.abs(U - np.array(rec["u"])[idx]))),
            float(np.max(np.abs(U - exact[idx]))))


def exact_first_input(rec, ctrl) -> np.ndarray:
    """u(k) of the scalar QP (one input, Nc = 1) in closed form: the clipped minimiser."""
    H = float(ctrl.pred.H[0, 0])
    G_x, G_z = ctrl.G_x[0], ctrl.G_z[0]
    out = []
    for k, (x, up) in enumerate(zip(rec["x"], rec["u_prev"])):
        du = (G_z @ ctrl.reference.state(k) - G_x @ x) / H
        out.append(np.clip(up + du, ctrl.u_min, ctrl.u_max))
    return np.array(out)


def bench_peers(S: Setup, quick: bool, n_qpmpc: int | None = None, n_dompc: int | None = None,
                reps: int | None = None) -> dict:
    """qpmpc + DAQP and do-mpc on the paper's step against mbctl's ctrl.step, and their
    first input against mbctl's (see the module doc). n_qpmpc, n_dompc: steps of the
    replayed run each peer solves; reps: alternations."""
    from mbctl.mpc import FAST_PATH, QP_SOLVED, MPCConfig

    if quick:
        log("  peers: skipped in --quick (qpmpc and do-mpc take seconds to set up)")
        return {"figures": {}, "details": {"available": False,
                                           "note": "skipped in --quick (qpmpc and do-mpc take seconds to set up)"}}
    missing = missing_peers()
    if missing:
        log(f"  peers: {', '.join(missing)} missing ({EXTRA_NOTE}): section skipped")
        return {"figures": {}, "details": {"available": False, "missing": missing,
                                           "note": f"skipped: {', '.join(missing)} missing; {EXTRA_NOTE}"}}
    n = S.n_steps
    # short passes, many alternations: the load of a shared machine drifts less within one
    n_qpmpc = min(n, 500 if n_qpmpc is None else n_qpmpc)
    n_dompc = min(n, 20 if n_dompc is None else n_dompc)
    reps = 10 if reps is None else reps
    reps_dompc = min(reps, 3)  # do-mpc: about 0.05 s a step
    ctrl = make_ctrl("erd", S.lm, S.traj, n, MPCConfig())
    rec = record(ctrl, S, n)
    exact = exact_first_input(rec, ctrl)
    figs = {}
    details = {"available": True, "steps": n, "reps": reps, "tol_Nm": TOL_NM,
               "fast_path_fraction": float(np.mean(rec["status"] == FAST_PATH)),
               "u_max_abs_Nm": float(np.max(np.abs(np.array(rec["u"])))),
               "mbctl_vs_exact_max_abs_diff_Nm": float(np.max(np.abs(np.array(rec["u"]) - exact)))}

    def agreement(key, name, diff):
        figs[key] = figure(diff, "N m", f"max |u(k) of {name} - u(k) of mbctl| on the timed steps of the "
                           "paper's step", op="<=", bound=TOL_NM)

    # qpmpc + DAQP (its own API, set up once): the first n_qpmpc steps, alternated with mbctl
    compiled = _compiled(ctrl)
    details["mbctl_compiled_step_timed"] = compiled
    peer = QpmpcDaqp(ctrl, "daqp")
    t_mb, t_pe, diff, t_cp, cp_diff = _timed(ctrl, S, peer, rec, list(range(n_qpmpc)), reps, compiled)
    figs["peers.qpmpc_daqp_vs_mbctl"] = figure(
        med(t_pe) / med(t_mb), "x",
        "qpmpc's QP (built once; update_cost_vector + box rows of h) solved by DAQP (set up once, warm "
        "active set) a step / mbctl ctrl.step; paper's step, same x(k), r_J(k), u(k-1)",
        p99=p99(t_pe) / p99(t_mb))
    agreement("peers.qpmpc_daqp_first_input_diff", "qpmpc + DAQP", diff)
    if compiled:
        figs["peers.qpmpc_daqp_vs_mbctl_compiled"] = figure(
            med(t_pe) / med(t_cp), "x", "the same qpmpc + DAQP step / mbctl's compiled step "
            "(mbctl.compiled.controller_step, numba kernels, as long runs use)", p99=p99(t_pe) / p99(t_cp))
        details["mbctl_compiled_step"] = dist(t_cp)
        details["mbctl_compiled_vs_step_max_abs_diff_Nm"] = cp_diff
    details["qpmpc_daqp"] = {"steps": n_qpmpc, "mbctl_step": dist(t_mb), "peer_step": dist(t_pe),
                             "split": _split(peer, rec, list(range(n_qpmpc))),
                             "qp_variables": peer.n_vars, "qp_rows": peer.n_rows, "eps": QPMPC_EPS,
                             "u_max_abs_diff_Nm": diff}
    log(f"  qpmpc + DAQP: {dist(t_pe)['median_us']:.1f} us a step, mbctl {dist(t_mb)['median_us']:.2f} us; "
        f"max |u - u_mbctl| = {diff:.1e} N m")

    # the same QP through qpsolvers.solve_qp (what qpmpc.solve_mpc calls): DAQP set up per solve
    n_qs = min(n_qpmpc, 300)
    qs = QpmpcDaqp(ctrl, "qpsolvers")
    t_mb, t_pe, diff, _, _ = _timed(ctrl, S, qs, rec, list(range(n_qs)), reps)
    figs["peers.qpmpc_qpsolvers_daqp_vs_mbctl"] = figure(
        med(t_pe) / med(t_mb), "x",
        "the same qpmpc QP solved by qpsolvers.solve_qp(solver='daqp') (DAQP set up at every solve, as "
        "in qpmpc.solve_mpc) a step / mbctl ctrl.step", p99=p99(t_pe) / p99(t_mb))
    agreement("peers.qpmpc_qpsolvers_first_input_diff", "qpmpc + qpsolvers/DAQP", diff)
    details["qpmpc_qpsolvers_daqp"] = {"steps": n_qs, "mbctl_step": dist(t_mb), "peer_step": dist(t_pe),
                                       "split": _split(qs, rec, list(range(n_qs))),
                                       "u_max_abs_diff_Nm": diff}
    log(f"  qpmpc + qpsolvers/DAQP: {dist(t_pe)['median_us']:.0f} us a step; max |u - u_mbctl| = {diff:.1e} N m")

    # do-mpc: n_dompc consecutive steps a third into the run (mid-move), as in a loop
    dpeer = DoMpcPeer(ctrl)
    first = (n - n_dompc) // 3
    idx = list(range(first, first + n_dompc))
    dpeer.start(rec["x"][idx[0]], rec["u_prev"][idx[0]])
    dpeer.step(rec["x"][idx[0]], rec["rJ"][idx[0]], rec["u_prev"][idx[0]])  # first solve, untimed
    t_mb, t_pe, diff, t_cp, _ = _timed(ctrl, S, dpeer, rec, idx, reps_dompc, compiled)
    figs["peers.dompc_vs_mbctl"] = figure(
        med(t_pe) / med(t_mb), "x",
        "do-mpc (casadi + IPOPT, make_step, warm-started by do-mpc) a step / mbctl ctrl.step; paper's "
        "step, same x(k), r_J(k), u(k-1)", p99=p99(t_pe) / p99(t_mb))
    agreement("peers.dompc_first_input_diff", "do-mpc", diff)
    if compiled:
        figs["peers.dompc_vs_mbctl_compiled"] = figure(
            med(t_pe) / med(t_cp), "x", "the same do-mpc step / mbctl's compiled step (mbctl.compiled.controller_step)",
            p99=p99(t_pe) / p99(t_cp))
    details["dompc"] = {"steps": len(idx), "reps": reps_dompc, "first_step": first, "mbctl_step": dist(t_mb),
                        "peer_step": dist(t_pe), "nlp_variables": dpeer.n_vars, "ipopt_tol": DOMPC_TOL,
                        "u_max_abs_diff_Nm": diff}
    log(f"  do-mpc: {dist(t_pe)['median_us'] * 1e-3:.1f} ms a step, mbctl {dist(t_mb)['median_us']:.2f} us; "
        f"max |u - u_mbctl| = {diff:.1e} N m")

    # Agreement only (untimed), with a box that binds (|u| <= U_MAX_SAT): mbctl's default
    # solver (ProxSuite) and [mpc] solver = "daqp", against the closed-form clip.
    sat = {}
    for solver in ("proxsuite", "daqp"):
        c = make_ctrl("erd", S.lm, S.traj, n, MPCConfig(u_max=U_MAX_SAT, solver=solver))
        r = record(c, S, n)
        ex = exact_first_input(r, c)
        qp_steps = [k for k in range(n) if r["status"][k] == QP_SOLVED]
        off = np.abs(np.array(r["u"]) - ex).max(axis=1)
        w = int(np.argmax(off))  # the step where mbctl is furthest from the clip
        d = {"qp_steps": len(qp_steps), "mbctl_vs_exact_Nm": float(off[w]),
             "mbctl_steps_off_exact_by_more_than_tol": int(np.sum(off > TOL_NM)),
             "worst_step": {"k": w, "u_prev": r["u_prev"][w].tolist(), "u_mbctl": r["u"][w].tolist(),
                            "u_exact": ex[w].tolist(), "status": int(r["status"][w])}}
        d["qpmpc_daqp_vs_mbctl_Nm"], d["qpmpc_daqp_vs_exact_Nm"] = _agree(QpmpcDaqp(c, "daqp"), r, list(range(n)), ex)
        if solver == "daqp":  # do-mpc once (its set-up takes seconds): 8 QP steps a third in
            dp = DoMpcPeer(c)
            ks = qp_steps[len(qp_steps) // 3: len(qp_steps) // 3 + 8]
            dp.start(r["x"][ks[0]], r["u_prev"][ks[0]])
            d["dompc_steps"] = len(ks)
            d["dompc_vs_mbctl_Nm"], d["dompc_vs_exact_Nm"] = _agree(dp, r, ks, ex)
        sat[solver] = d
    details["saturating_check"] = {"u_max_Nm": U_MAX_SAT, **sat}
    log(f"  box |u| <= {U_MAX_SAT} N m: qpmpc + DAQP vs exact {sat['daqp']['qpmpc_daqp_vs_exact_Nm']:.1e} N m, "
        f"do-mpc vs exact {sat['daqp']['dompc_vs_exact_Nm']:.1e} N m; mbctl (proxsuite) vs exact "
        f"{sat['proxsuite']['mbctl_vs_exact_Nm']:.1e} N m, mbctl (daqp) vs exact {sat['daqp']['mbctl_vs_exact_Nm']:.1e} N m")
    return {"figures": figs, "details": details}
