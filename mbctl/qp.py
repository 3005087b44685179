"""Stage 7: the velocity-form MPC's QP as public data, and the solvers behind it.

    min_z  1/2 z' H z + g' z   s.t.   l <= C z <= u,      z = [dU; s]                 (eq. 7-8)

- dU: the Nc input moves [N m]; s: the slack(s) of the soft output band (Benchmark 2),
  absent without a band.
- H = diag(H_dU / scale, slack_weight I), with H_dU = Phi' W_y Phi + W_du (+ the passive
  terms of :class:`mbctl.mpc.Prediction`) and ``scale`` = max diag(H_dU): the cost is
  normalised so that solver tolerances mean the same on every arm.
- g = [(G_x x(k) - G_z z(k)) / scale; penalty]: only x(k) and the tabulated z(k) change.
- Rows of C, in this order:
    box (eq. 8)   u_min - u(k-1) <= L dU <= u_max - u(k-1),  L the cumulative sums;
    band, lower   sigma (Phi_b dU + slack_map s) >= sigma (e_free - band);
    band, upper   sigma (Phi_b dU - slack_map s) <= sigma (e_free + band);
    slack         s >= 0.
  e_free = (N z(k) - F x(k)) on the band rows; sigma = 1 / band puts the band rows in
  units of the band (in metres, ProxSuite misjudges the soft problem as infeasible).
  ``slack_map`` maps the slack(s) to the band rows: one column of ones ("single") or I
  ("per_row").

H and C are built once; :meth:`MPCQP.update` writes g, l and u in place (no allocation)
and :meth:`MPCQP.solve` hands them to the solver. The views ``H, g, C, l, u`` are
read-only: benchmarks and tests read the problem from there.

Solvers (``[mpc] solver``): "proxsuite" (``proxqp.dense``), and, with the optional extra
``pip install mbctl[solvers]``, "piqp" (PIQP's dense interior-point solver) and "daqp"
(DAQP's dual active-set solver); "auto" (the default) is DAQP when it is installed, with
ProxSuite solving any step DAQP does not (on a band QP also any step whose DAQP point
leaves a row by more than 1e-9), and ProxSuite alone without DAQP (:func:`resolve_solver`,
:class:`AutoSolver`). A solve that does not report success (or returns a non-finite point)
is a failure: the controller falls back to the clipped unconstrained optimum and counts
the step (status FALLBACK).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl._util import Registry
from mbctl.errors import ConfigError

SOLVERS = Registry("QP solver", "mbctl.solvers", attribute="name")
register_solver = SOLVERS.register
EXTRA_HINT = "pip install 'mbctl[solvers]' (or pip install piqp daqp)"


@dataclass(frozen=True)
class SolverSettings:
    """What the controller asks of its QP solver.

    name: one of :data:`SOLVERS`. eps_abs: absolute tolerance on the scaled problem
    (ProxSuite, PIQP; DAQP works to its own primal tolerance, 1e-6 in the box's N m and the
    band's units). max_iter: iteration limit per solve. warm_start: start from the previous
    solution (ProxSuite: WARM_START_WITH_PREVIOUS_RESULT; DAQP: the previous active set;
    PIQP, an interior-point method, always starts afresh).
    """

    name: str = "auto"
    eps_abs: float = 1e-10
    max_iter: int = 1000
    warm_start: bool = True


def _read_only(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


@dataclass(frozen=True)
class BandRows:
    """The soft output band |e_free_i - Phi_i dU| <= band + s on some horizon rows.

    rows: indices into the stacked horizon Y (n_out Np). Phi, F: those rows of Phi and F.
    NZ: (N z(k))[rows] of the band's reference model for every step k [m].
    band [m], slack ("single" | "per_row"), penalty, slack_weight: see BandConfig.
    """

    rows: np.ndarray
    Phi: np.ndarray
    F: np.ndarray
    NZ: np.ndarray
    band: float
    slack: str = "single"
    penalty: float = 100.0
    slack_weight: float = 1e-6


class MPCQP:
    """The QP of one velocity-form MPC controller: matrices once, vectors per step."""

    def __init__(
        self,
        H_dU: np.ndarray,
        G_x: np.ndarray,
        GzZ: np.ndarray,
        u_min: np.ndarray,
        u_max: np.ndarray,
        Nc: int,
        band: BandRows | None = None,
        solver: SolverSettings = SolverSettings(),
    ):
        """H_dU: the unscaled Hessian in dU; G_x: the state's gradient gain; GzZ: the
        reference's part of the gradient, -G_z z(k), one row per step (unscaled)."""
        n_in = u_min.size
        nU = n_in * Nc
        self.nU, self.n_in, self.Nc = nU, n_in, Nc
        self.scale = float(np.max(np.diag(H_dU)))
        self._G_x_s = np.ascontiguousarray(G_x / self.scale)
        self._GzZ_s = np.ascontiguousarray(GzZ * (1.0 / self.scale))
        L = np.kron(np.tril(np.ones((Nc, Nc))), np.eye(n_in))  # cumulative sums of du
        self._u_min_rep = np.tile(u_min, Nc).reshape(Nc, n_in)
        self._u_max_rep = np.tile(u_max, Nc).reshape(Nc, n_in)
        self.band = band
        n_slack, rows = 0, [L]
        if band is not None:
            m = band.rows.size
            n_slack = 1 if band.slack == "single" else m
            sigma = 1.0 / band.band
            self._NZ_s = np.ascontiguousarray(sigma * band.NZ)
            self._F_s = np.ascontiguousarray(sigma * band.F)
            self._band_s = sigma * band.band  # the band in its own units (= 1)
            self._eb = np.zeros(m)
            slack_map = np.ones((m, 1)) if n_slack == 1 else np.eye(m)
            Phi_s = sigma * band.Phi
            rows = [
                np.hstack([L, np.zeros((nU, n_slack))]),
                np.hstack([Phi_s, sigma * slack_map]),  # >= sigma (e_free - band)
                np.hstack([Phi_s, -sigma * slack_map]),  # <= sigma (e_free + band)
                np.hstack([np.zeros((n_slack, nU)), np.eye(n_slack)]),  # s >= 0
            ]
        self.n_slack = n_slack
        nz = nU + n_slack
        self.nz = nz
        C = np.vstack(rows)
        H = np.zeros((nz, nz))
        H[:nU, :nU] = H_dU / self.scale
        if band is not None:
            H[nU:, nU:] = np.eye(n_slack) * band.slack_weight
        self._H, self._C = H, C
        # g, l, u and the box's bounds are views of one buffer, which the compiled update
        # takes as one argument (mbctl.kernels.qp_update; see QP_HEAD there):
        #   [nU, nz, rows, band rows, band | g (nz) | l (rows) | u (rows) | u_min, u_max (nU)]
        n_rows, m_band = C.shape[0], (band.rows.size if band is not None else 0)
        P = self._P = np.zeros(5 + nz + 2 * n_rows + 2 * nU)
        P[:5] = (nU, nz, n_rows, m_band, self._band_s if band is not None else 0.0)
        self._g = P[5 : 5 + nz]
        self._l = P[5 + nz : 5 + nz + n_rows]
        self._u = P[5 + nz + n_rows : 5 + nz + 2 * n_rows]
        self._l[:] = -np.inf
        self._u[:] = np.inf
        P[5 + nz + 2 * n_rows :] = np.concatenate([self._u_min_rep.ravel(), self._u_max_rep.ravel()])
        if band is not None:
            self._g[nU:] = band.penalty
            self._l[C.shape[0] - n_slack :] = 0.0
        self.H, self.C, self.g, self.l, self.u = (_read_only(a) for a in (H, C, self._g, self._l, self._u))
        self.A = self.C  # the name qpsolvers and OSQP give the constraint matrix
        if solver.name not in SOLVERS:
            raise ConfigError(f"mpc.solver = {solver.name!r}; expected one of {', '.join(SOLVERS.names())}")
        self.settings = solver
        self.solver = SOLVERS[solver.name](nz, C.shape[0], solver)
        self.solver.init(H, self._g, C, self._l, self._u)
        # views of the box rows, shaped (Nc, n_in): the bounds are written in place
        self._l_box = self._l[:nU].reshape(Nc, n_in)
        self._u_box = self._u[:nU].reshape(Nc, n_in)
        self._gU = self._g[:nU]
        self._extra_g_s = np.zeros(nU)  # extra_g / scale
        self._l_box_flat, self._u_box_flat = self._l[:nU], self._u[:nU]
        self._u_min_flat, self._u_max_flat = self._u_min_rep.ravel(), self._u_max_rep.ravel()
        if band is not None:  # views of the band rows and a buffer for their values at z
            m = self._eb.size
            self._l_band, self._u_band = self._l[nU : nU + m], self._u[nU + m : nU + 2 * m]
            self._C_band = self._C[nU : nU + 2 * m]
            self._Cz = np.zeros(2 * m)
            self._Cz_low, self._Cz_up = self._Cz[:m], self._Cz[m:]
        self.iterations = 0
        self.solved = False
        self.failures = 0  # solves that did not succeed since reset()

        self._every = 0  # no schedule: one model for the whole run
        self.extra_g = None  # a further unscaled gradient term a controller sets per step

    def schedule(self, seg_of: np.ndarray, every: int, H_dU: list, G_x: list) -> None:
        """A relinearised controller's models: step k uses segment seg_of[k // every], with
        its unscaled Hessian H_dU[j] and state gain G_x[j] (no band). The solver is set up
        with a segment's H when the first QP step of that segment comes."""
        if self.band is not None:
            raise ConfigError("a QP with an output band takes no model schedule")
        self._seg_of, self._every = np.asarray(seg_of), int(every)
        self._H_seg = [np.asarray(H, float) / self.scale for H in H_dU]
        self._G_x_seg = [np.ascontiguousarray(np.asarray(G, float) / self.scale) for G in G_x]
        self._seg = -1

    # -------------------------------------------------------------------------- per run
    def reset(self) -> None:
        """Forget the previous run's problem and warm start."""
        self.solver.reset()
        self.failures = 0
        if self._every:
            self._seg = -1  # the solver holds its first H again: reload the segment's

    # ------------------------------------------------------------------------- per step
    def update(self, k: int, x: np.ndarray, u_prev: np.ndarray) -> None:
        """Write g, l and u for step k, state x(k) and the previous input u(k-1)."""
        gU = self._gU
        G_x_s = self._G_x_s
        if self._every:  # a relinearised controller: the segment's model
            seg = int(self._seg_of[k // self._every])
            G_x_s = self._G_x_seg[seg]
            if seg != self._seg:
                nU = self.nU
                self._H[:nU, :nU] = self._H_seg[seg]
                self.solver.init(self._H, self._g, self._C, self._l, self._u)
                self._seg = seg
        np.dot(G_x_s, x, out=gU)  # g = (G_x x - G_z z) / scale
        gU += self._GzZ_s[k]
        if self.extra_g is not None:  # a controller's further gradient term (unscaled)
            np.divide(self.extra_g, self.scale, out=self._extra_g_s)
            gU += self._extra_g_s
        if self.n_in == 1:  # eq. 8 with a scalar u(k-1): the same differences, no broadcast
            up = u_prev[0]
            np.subtract(self._u_min_flat, up, out=self._l_box_flat)
            np.subtract(self._u_max_flat, up, out=self._u_box_flat)
        else:
            np.subtract(self._u_min_rep, u_prev, out=self._l_box)  # eq. 8
            np.subtract(self._u_max_rep, u_prev, out=self._u_box)
        if self.band is not None:
            eb = self._eb
            np.dot(self._F_s, x, out=eb)
            np.subtract(self._NZ_s[k], eb, out=eb)  # sigma e_free on the band rows
            np.subtract(eb, self._band_s, out=self._l_band)
            np.add(eb, self._band_s, out=self._u_band)

    def solve(self) -> bool:
        """Solve the problem as last updated; True when the solver reports success."""
        ok = self.solver.solve(self._g, self._l, self._u)
        self.iterations = self.solver.iterations
        self.solved = ok
        if not ok:
            self.failures += 1
        return ok

    @property
    def z(self) -> np.ndarray:
        """The last solution [dU; s]."""
        return self.solver.x

    @property
    def dU(self) -> np.ndarray:
        return self.solver.x[: self.nU]

    def slack(self) -> float:
        """The largest slack of the last solution (0 without a band)."""
        if self.n_slack == 1:  # one slack: its value
            return float(self.solver.x[self.nU])
        return float(np.max(self.solver.x[self.nU :])) if self.n_slack else 0.0

    def band_active(self, tol: float = 1e-9 + 1e-6) -> bool:
        """Whether a band row binds at the last solution (within ``tol`` band units)."""
        if self.band is None:
            return False
        np.dot(self._C_band, self.solver.x, out=self._Cz)
        return bool(np.any(self._Cz_low <= self._l_band + tol) or np.any(self._Cz_up >= self._u_band - tol))

    def problem(self) -> dict:
        """A copy of the problem as last updated: H, g, C, l, u (for replays and tests)."""
        return {"H": self._H.copy(), "g": self._g.copy(), "C": self._C.copy(), "l": self._l.copy(),
                "u": self._u.copy()}


# ---------------------------------------------------------------------------- solvers
@register_solver("proxsuite")
class ProxSuiteSolver:
    """ProxSuite's ``proxqp.dense``, created once, warm-started from the previous result.

    Workarounds (ProxSuite 0.8): reset() re-initialises the problem (an update back to the
    initial, unbounded vectors hangs the next warm-started solve), then solves once from
    zero (ProxSuite must solve before an update), which switches initial_guess to
    WARM_START, so it is set back. The infeasibility tests are off: the problem is
    feasible by construction (dU = 0 meets the box, the band is soft), and they misfire on
    the band rows.
    """

    # A warm start (WARM_START_WITH_PREVIOUS_RESULT) keeps ProxSuite's proximal parameter
    # mu_in from the previous solve, which ends at its floor (mu_min_in = 1e-8): the next
    # step starts from the old active set under a near-exact penalty. On the box QP that
    # is what makes the warm start fast; on bench2's band QP, whose rows' bounds move with
    # the reference every step, it took 71 iterations a step (one step 3423) against 17.9
    # from no initial guess. So a band QP's warm-started update sets mu_in to
    # BAND_WARM_MU_IN, and every warm-started solve stops after WARM_CAP iterations and is
    # solved again from no initial guess (at most WARM_CAP iterations lost on a step where
    # the previous result is a poor start). Measured on four QPs of their closed loops
    # (docs/performance.md: mean iterations, warm / no initial guess): band Nc = 10 on
    # every step 10.6 -> 0.68, paper_fig4's band (Nc = 1) 2.90 -> 0.86, box Nc = 3 0.44,
    # box Nc = 10 0.52 (the box's mu carried, as before).
    BAND_WARM_MU_IN = 1e-2
    WARM_CAP = 20

    def __init__(self, nz: int, n_rows: int, settings: SolverSettings):
        import proxsuite

        qp = proxsuite.proxqp.dense.QP(nz, 0, n_rows)
        qp.settings.eps_abs = settings.eps_abs
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = self._max_iter = settings.max_iter
        qp.settings.eps_primal_inf = 1e-14
        qp.settings.eps_dual_inf = 1e-14
        # ProxSuite stops on its primal and dual residuals; after an update it can stop
        # there with a wrong active set (measured: box-binding steps of erd at Nc = 1,
        # |u| <= 0.03 N m, up to 5e-3 N m off the exact clip after 2-3 iterations, reported
        # solved). The duality gap catches those: it is checked to the same tolerance.
        qp.settings.check_duality_gap = True
        qp.settings.eps_duality_gap_abs = settings.eps_abs
        qp.settings.eps_duality_gap_rel = 0.0
        guess = proxsuite.proxqp.InitialGuess
        self._initial_guess = guess.WARM_START_WITH_PREVIOUS_RESULT if settings.warm_start else guess.NO_INITIAL_GUESS
        self._no_guess, self._warm = guess.NO_INITIAL_GUESS, settings.warm_start
        # the proximal parameter a warm-started update sets (None: ProxSuite's, carried)
        self._mu_in = self.BAND_WARM_MU_IN if settings.warm_start and n_rows > nz else None
        qp.settings.initial_guess = self._initial_guess
        self._Cx, self._d = np.zeros(n_rows), np.zeros(n_rows)
        self.resolved = 0  # warm-started steps solved again from no initial guess (_signs_ok)
        self.qp = qp
        self.settings = qp.settings
        self._solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        self._zero = np.zeros(nz)
        self.x = np.zeros(nz)
        self.iterations = 0

    def init(self, H, g, C, l, u) -> None:
        self._init = (H, g.copy(), C, l.copy(), u.copy())
        # as reset() does: ProxSuite crashes (a segmentation fault) in a solve after an
        # update of a problem it has never solved
        self.reset()

    def reset(self) -> None:
        H, g, C, l, u = self._init
        self.resolved = 0
        self.qp.init(H, g, None, None, C, l, u)
        self.qp.solve(self._zero, None, None)
        self.qp.settings.initial_guess = self._initial_guess

    def solve(self, g, l, u) -> bool:
        qp = self.qp
        warm = self._warm
        if self._mu_in is not None:
            qp.update(g=g, l=l, u=u, update_preconditioner=False, mu_in=self._mu_in)
        else:
            qp.update(g=g, l=l, u=u, update_preconditioner=False)
        cap = self.WARM_CAP if warm and self.WARM_CAP < self._max_iter else 0
        if cap:
            qp.settings.max_iter = cap
            qp.solve()
            qp.settings.max_iter = self._max_iter
        else:
            qp.solve()
        res = qp.results
        ok = res.info.status == self._solved
        iters = int(res.info.iter)
        # Solved again from no initial guess: a poor start (see WARM_CAP), or a warm start
        # that stopped at a wrong active set meeting every residual and the duality gap
        # (measured: box QP of erd, Nc = 10, |u| <= 0.03 N m, 1 step in 1442 at 3.2e-4 N m
        # off the exact optimum, a row held at its upper bound by a negative multiplier).
        if (cap and not ok) or (ok and warm and not self._signs_ok(res.x, res.z, l, u)):
            guess = qp.settings.initial_guess
            qp.settings.initial_guess = self._no_guess
            qp.solve()
            qp.settings.initial_guess = guess
            res = qp.results
            ok = res.info.status == self._solved
            iters += int(res.info.iter)
            self.resolved += 1
        self.x = res.x
        self.iterations = iters
        return ok and bool(np.all(np.isfinite(self.x)))

    def _signs_ok(self, x, z, l, u, tol: float = 1e-8) -> bool:
        """The KKT sign condition: a row's multiplier pushes from the side where it binds
        (z > 0 at u, z < 0 at l, within ``tol`` of the scaled problem)."""
        c, d = self._Cx, self._d
        np.dot(self._init[2], x, out=c)
        np.subtract(u, c, out=d)  # slack to the upper bound
        if np.any((z > tol) & (d > tol)):
            return False
        np.subtract(c, l, out=d)  # slack to the lower bound
        return not np.any((z < -tol) & (d > tol))


def resolve_solver(name: str, band: bool = False) -> str:
    """The solver a setting names: "auto" is "daqp" when DAQP (the ``[solvers]`` extra) is
    installed, else "proxsuite"; any other name is itself.

    ``band``: the QP has rows beyond the input box (bench2's soft output band). DAQP is the
    fastest solver there too (benchmarks/run.py, bench2.*), but it does not solve every
    step of every band QP: on studies/paper_fig4.toml's closed loop (Nc = 1, 102 nearly
    parallel band rows) it cycles on 827 of 2500 steps and returns points up to 1.2e-5 band
    units outside a row on 4 more; :class:`AutoSolver` hands those steps to ProxSuite. That
    loop saturates and swings its passive joint by 2 rad, so the round-off difference
    between the two solvers moves its figures by millimetres: the shipped studies with a
    band name ``solver = "proxsuite"`` (docs/performance.md)."""
    if name != "auto":
        return name
    import importlib.util  # lazy: only "auto" asks whether the extra is installed

    return "daqp" if importlib.util.find_spec("daqp") is not None else "proxsuite"


def solver_label(name: str) -> str:
    """What a run's header says about its QP solver."""
    if name != "auto":
        return f"QP solver {name}"
    if resolve_solver(name) == "proxsuite":
        return "QP solver auto: proxsuite (pip install 'mbctl[solvers]' for DAQP)"
    return "QP solver auto: daqp (proxsuite on any step it does not solve)"


@register_solver("auto")
class AutoSolver:
    """``solver = "auto"``: DAQP when it is installed (measured the fastest on the box and
    on the band QP: ``benchmarks/run.py``, box.* and bench2.*), with a ProxSuite of the same
    problem solving every step DAQP reports unsolved, so every step is solved when either
    solver can; on a QP with band rows (more rows than variables) also every step whose DAQP
    point leaves a row by more than ``BAND_FEASIBILITY`` (DAQP reports success at 1e-6 of its
    own primal tolerance, and beyond it on degenerate band QPs: :func:`resolve_solver`).
    ProxSuite alone without DAQP. ``name`` says which. The solvers are built, set up and
    reset at the first solve after ``init`` or ``reset`` (the same state, so the same
    numbers as doing it at once): a run that never solves a QP (the fast path on every step)
    does not pay for them."""

    BAND_FEASIBILITY = 1e-9  # [band units]: ProxSuite's residual is within 1e-10

    def __init__(self, nz: int, n_rows: int, settings: SolverSettings):
        self._args = (nz, n_rows, settings)
        self.band = n_rows > nz  # the box alone has one row per variable
        self.chosen = resolve_solver("auto", band=self.band)
        self._Cx, self._Cd = np.zeros(n_rows), np.zeros(n_rows)
        self.name = self.chosen if self.chosen == "proxsuite" else f"{self.chosen}+proxsuite"
        self.primary = self.backup = None
        self.settings = settings
        self.x = np.zeros(nz)
        self.iterations = 0
        self.backup_steps = 0  # steps the backup solved since the last reset
        self._problem = None
        self._state = "init"  # "init": set the problem up; "reset": reset it; "": ready

    def init(self, H, g, C, l, u) -> None:
        self._problem = (H, g.copy(), C, l.copy(), u.copy())
        self._state = "init"

    def reset(self) -> None:
        if self._state != "init":
            self._state = "reset"
        self.backup_steps = 0

    def _feasible(self, x, l, u) -> bool:
        """Whether C x is within [l, u] to BAND_FEASIBILITY (a reused buffer, no allocation)."""
        c, d, tol = self._Cx, self._Cd, self.BAND_FEASIBILITY
        np.dot(self._problem[2], x, out=c)
        np.subtract(c, l, out=d)  # (the infinite bounds give infinities, never NaN)
        if not d.min() >= -tol:
            return False
        np.subtract(c, u, out=d)
        return bool(d.max() <= tol)

    def _ready(self) -> None:
        if self.primary is None:
            self.primary = SOLVERS[self.chosen](*self._args)
            self.backup = ProxSuiteSolver(*self._args) if self.chosen != "proxsuite" else None
        solvers = [s for s in (self.primary, self.backup) if s is not None]
        for s in solvers:
            if self._state == "init":
                s.init(*self._problem)
            else:
                s.reset()
        self._state = ""

    def solve(self, g, l, u) -> bool:
        if self._state:
            self._ready()
        primary = self.primary
        ok = primary.solve(g, l, u)
        if ok and self.band:
            ok = self._feasible(primary.x, l, u)
        if ok or self.backup is None:
            self.x, self.iterations = primary.x, primary.iterations
            return ok
        backup = self.backup
        ok = backup.solve(g, l, u)
        self.x, self.iterations = backup.x, primary.iterations + backup.iterations
        self.backup_steps += 1
        return ok


def _import(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConfigError(f"mpc.solver = {module!r} needs the package {module}: {EXTRA_HINT}") from None


@register_solver("piqp")
class PiqpSolver:
    """PIQP's dense proximal interior-point solver (``piqp.DenseSolver``), set up on the
    first solve of a run; each later step updates c, h_l and h_u. No warm start (an
    interior-point method)."""

    def __init__(self, nz: int, n_rows: int, settings: SolverSettings):
        piqp = _import("piqp")
        s = piqp.DenseSolver()
        s.settings.verbose = False
        s.settings.eps_abs = settings.eps_abs
        s.settings.eps_rel = 0.0
        s.settings.max_iter = settings.max_iter
        self._piqp, self.s, self.settings = piqp, s, s.settings
        self._solved = piqp.PIQP_SOLVED
        self.x = np.zeros(nz)
        self.iterations = 0

    def init(self, H, g, C, l, u) -> None:
        self._H, self._C = np.array(H, order="F"), np.array(C, order="F")
        self.reset()

    def reset(self) -> None:
        self._set_up = False  # set up on the first solve, with that step's vectors

    def solve(self, g, l, u) -> bool:
        if self._set_up:
            self.s.update(c=g, h_l=l, h_u=u)
        else:
            # Not at init: PIQP zeroes (for good) the rows whose two bounds are infinite,
            # which the box rows are before the first update.
            self.s.setup(self._H, g, None, None, self._C, l, u)
            self._set_up = True
        status = self.s.solve()
        res = self.s.result
        self.x = res.x
        self.iterations = int(res.info.iter)
        return status == self._solved and bool(np.all(np.isfinite(self.x)))


@register_solver("daqp")
class DaqpSolver:
    """DAQP's dual active-set solver (``daqp.Model``), set up once; each step updates f and
    the bounds. Warm start keeps the previous active set. DAQP can cycle on the soft-band
    QP (a few % of its steps, measured): such a step fails and falls back."""

    def __init__(self, nz: int, n_rows: int, settings: SolverSettings):
        daqp = _import("daqp")
        self._daqp = daqp
        self._max_iter = settings.max_iter
        self._warm = settings.warm_start
        self._sense = np.zeros(n_rows, dtype=np.int32)
        self.m = None
        self.settings = None
        self.x = np.zeros(nz)
        self.iterations = 0

    def init(self, H, g, C, l, u) -> None:
        self._init = (np.array(H, order="C"), g.copy(), np.array(C, order="C"), u.copy(), l.copy())
        self.reset()

    def reset(self) -> None:
        H, g, C, u, l = self._init
        self.m = self._daqp.Model()
        flag, _ = self.m.setup(H, g.copy(), C, u.copy(), l.copy(), self._sense.copy())
        if flag < 0:
            raise ConfigError(f"mpc.solver = 'daqp': the QP cannot be set up (DAQP exit flag {flag})")
        self.m.settings = {"iter_limit": self._max_iter}
        self.settings = self.m.settings

    def solve(self, g, l, u) -> bool:
        if self._warm:
            self.m.update(f=g, bupper=u, blower=l)
        else:
            self.m.update(f=g, bupper=u, blower=l, sense=self._sense)
        x, _fval, flag, info = self.m.solve()
        self.x = x
        self.iterations = int(info["iterations"])
        return flag > 0 and bool(np.all(np.isfinite(x)))
