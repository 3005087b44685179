"""The closed loop on the linear model: poles, the dominant mode, and quantisation torque.

With the input box inactive (and no output band), every MPC controller of mbctl is linear:
dU*(k) = K_z z(k) - K_x x(k), and only its first move is applied, u(k) = u(k-1) + dU*_0.
K_x does not depend on the reference model, so std, erd and preview share their
closed-loop poles; only the feedforward K_z z differs. The loop is

    plant       x_d(k+1) = Ad x_d(k) + Bd (tau - u0), with the first-order actuator lag
                tau' = (u - tau) / T solved exactly over the period (ZOH on u)
    encoders    q_m(k) = q(k) + w(k)                       (w: angle noise, see below)
    speeds      the sensors' backward difference through their Butterworth filter, or the
                controller's steady-state Kalman filter
    controller  x(k) = [x_d(k) - x_d(k-1); y(k)],  u(k) = u(k-1) - K_x[0] x(k)

and is built from the very objects a study runs: the controller's linear law (its
:class:`mbctl.feedback.LinearFeedback`: K_x, the angle terms' K_o, the Kalman gain and the
model), the sensors' filter coefficients, and the plant's actuator time constant. Its one-step
map is linear, so its matrix is read off column by column from one step function.

Encoder quantisation is modelled as white angle noise of variance res^2 / 12 on every
encoder; the torque it causes follows from the loop's stationary covariance
P = sum_k A^k Bw W Bw' A'^k (:func:`noise_covariance_factor`, square-root doubling in a
balanced basis, so P = L L' is positive semi-definite by construction and no variance can
come out negative; a loop whose covariance does not converge is reported as marginal).

Outside this analysis: an active input box (saturation), bench2's output band, and the
nonlinearity of the arm away from q0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mbctl import rules
from mbctl.feedback import Gains, LinearFeedback
from mbctl.linear import zoh
from mbctl.rules import QUANT_WARN_PCT
from mbctl.velocity import VelocityForm, final_sign_step, horizon_sum  # noqa: F401 - re-exported

MARGINAL = 1e-4  # 1 - MARGINAL <= |z| < 1 counts as marginal; |z| >= 1 as unstable
MAX_FROZEN = 8  # frozen-time loops analysed for a relinearised controller
DOUBLINGS = 64  # square-root doublings of the noise covariance: sums of up to 2^64 steps
STOPPED = "stopped"  # noise_covariance_factor's answer when its ``enough`` test stopped it


@dataclass
class ClosedLoop:
    """s(k+1) = A s(k) + Bw w(k);  u(k) - u0 = Cu s(k) + Du w(k) (the command);
    tau(k) - u0 = Ct s(k) + Dt w(k) (the applied torque, after the actuator lag)."""

    A: np.ndarray
    Bw: np.ndarray
    Cu: np.ndarray
    Du: np.ndarray
    Ct: np.ndarray
    Dt: np.ndarray
    q_rows: slice  # the plant's joint angles in s
    ts: float
    idx: dict | None = None  # the named parts of s (:func:`state_layout`), when the loop's map names them


def closed_loop(fb: LinearFeedback, sensors, actuator_tau: float, plant_lm=None,
                gains: Gains | None = None) -> ClosedLoop:
    """The linear closed loop of a controller's law ``fb`` (its ``linear_feedback()``) with
    the speed estimate of ``sensors`` (a :class:`mbctl.plant.Sensors`) and the actuator lag.

    plant_lm: the linear model of the simulated arm when it differs from the controller's
    (plant.payload_scale, payload_delta, stiffness_scale); default the controller's own.
    gains: one law of ``fb.frozen`` (a scheduled controller): the loop frozen at that
    segment's operating point; default ``fb.gains``."""
    if fb.loop is not None and gains is None:  # a law that builds its own loop (see LinearFeedback)
        return fb.loop(sensors, actuator_tau, plant_lm)
    gains = fb.gains if gains is None else gains
    lm = gains.lm
    plm = lm if plant_lm is None else plant_lm
    n, m, ts = lm.n, lm.n_in, lm.ts
    K = gains.K_x  # the first move's gains on x(k)
    # an angle term's gain on q[joints] (their offset from the reference pose is a constant
    # input, outside the loop's dynamics)
    K_o = gains.K_o
    joints = list(gains.joints) if K_o.size and np.any(K_o) else []
    Cy = lm.Cd[:, :n]  # y - y0 = Cy (q - q0): the controller's output, linearised
    kalman = fb.estimator
    filt = sensors.filter
    lag = actuator_tau > 0
    Phi, Gam = plant_with_lag(plm, actuator_tau, ts)  # plant state [x_d; tau - u0], input u - u0
    nf = 0 if (kalman is not None or filt.passthrough) else filt.z.shape[0]
    idx, ns = state_layout([("x_d", 2 * n), ("tau", m if lag else 0),
                            ("q_prev", n if kalman is None else 0), ("filter", nf * n),
                            ("x_hat", 2 * n if kalman is not None else 0), ("xd_prev", 2 * n), ("u_prev", m)])
    b, a = filt.b, filt.a
    inv_ts = 1.0 / ts

    def step(s: np.ndarray, w: np.ndarray):
        """One control period of the loop (deviations from q0, u0, y0)."""
        xd_plant = s[idx["x_d"]]
        qm = xd_plant[:n] + w
        nxt = np.zeros(s.shape)  # (ns,), or (ns, k): k states at once (tabulate_loop's batched)
        if kalman is None:
            xd = np.concatenate([qm, filtered_difference(qm, s, nxt, idx, b, a, nf, inv_ts)])
        else:  # x(k|k) = pred + L (q_m - Cq pred), pred = Ad x(k-1) + Bd (u(k-1) - u0)
            pred = kalman.Ad @ s[idx["x_hat"]] + kalman.Bd @ s[idx["u_prev"]]
            xd = pred + kalman.L @ (qm - kalman.Cq @ pred)
            nxt[idx["x_hat"]] = xd
        x = np.concatenate([xd - s[idx["xd_prev"]], Cy @ xd[:n]])
        u = s[idx["u_prev"]] - K @ x
        if joints:
            u = u - K_o @ xd[joints]
        advance_plant(s, nxt, idx, Phi, Gam, u)
        nxt[idx["xd_prev"]] = xd
        nxt[idx["u_prev"]] = u
        return nxt, u

    loop = tabulate_loop(step, ns, n, m, idx["tau"] if lag else None, ts, batched=True)
    loop.idx = idx
    return loop



def plant_with_lag(plm, actuator_tau: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The plant's one-period map (Phi, Gam): the model's Ad, Bd, or, with a first-order
    actuator lag tau > 0, the zero-order hold of [x_d; tau - u0] driven by u - u0."""
    if actuator_tau <= 0:
        return plm.Ad, plm.Bd
    n, m = plm.n, plm.n_in
    Ap = np.block([[plm.Ac, plm.Bc], [np.zeros((m, 2 * n)), -np.eye(m) / actuator_tau]])
    Bp = np.vstack([np.zeros((2 * n, m)), np.eye(m) / actuator_tau])
    return zoh(Ap, Bp, ts)


def advance_plant(s: np.ndarray, nxt: np.ndarray, idx: dict, Phi: np.ndarray, Gam: np.ndarray, u) -> None:
    """The plant's part of a loop map's next state: [x_d; tau] (tau only with a lag) by
    Phi, Gam of :func:`plant_with_lag`, from the state s and the command u."""
    lag = idx["tau"].stop > idx["tau"].start
    plant = s[idx["x_d"].start : idx["tau"].stop] if lag else s[idx["x_d"]]
    plant_next = Phi @ plant + Gam @ u
    nxt[idx["x_d"].start : idx["x_d"].start + plant_next.shape[0]] = plant_next


def state_layout(sizes: list[tuple[str, int]]) -> tuple[dict[str, slice], int]:
    """Consecutive slices of a loop's state vector, one per named part, and its length."""
    idx, start = {}, 0
    for name, size in sizes:
        idx[name] = slice(start, start + size)
        start += size
    return idx, start


def filtered_difference(qm, s, nxt, idx, b, a, nf: int, inv_ts: float) -> np.ndarray:
    """The sensors' speed estimate in a loop map: the backward difference of the measured
    angles ``qm`` through the order-``nf`` filter (b, a) in transposed direct form, on the
    loop state ``s``; the next filter state and q_prev go into ``nxt`` (rows ``idx``)."""
    diff = (qm - s[idx["q_prev"]]) * inv_ts
    nxt[idx["q_prev"]] = qm
    if not nf:
        return diff
    z = s[idx["filter"]].reshape((nf, *diff.shape))  # (nf, n), or (nf, n, k) for k states at once
    v = b[0] * diff + z[0]
    zn = np.zeros_like(z)
    for i in range(nf - 1):
        zn[i] = b[i + 1] * diff - a[i + 1] * v + z[i + 1]
    zn[nf - 1] = b[nf] * diff - a[nf] * v
    nxt[idx["filter"]] = zn.reshape((-1, *diff.shape[1:]))
    return v

def tabulate_loop(step, ns: int, n: int, m: int, tau_rows, ts: float, batched: bool = False) -> ClosedLoop:
    """The :class:`ClosedLoop` of a linear one-period map ``step(s, w) -> (s_next, u)`` on
    ``ns`` loop states, ``n`` angle-noise inputs and ``m`` commands, read off column by
    column. ``tau_rows``: the lagged torque's rows of s (the applied torque, sampled at k),
    or None when the command itself is applied. The angles are the first n rows.
    ``batched``: ``step`` takes k states and noises at once as columns, (ns, k) and (n, k),
    and returns (ns, k) and (m, k): the matrices come from two calls instead of ns + n."""
    if batched:
        A, Cu = step(np.eye(ns), np.zeros((n, ns)))
        Bw, Du = step(np.zeros((ns, n)), np.eye(n))
        A, Cu, Bw, Du = (np.ascontiguousarray(x, dtype=float) for x in (A, Cu, Bw, Du))
        Ct, Dt = (np.eye(ns)[tau_rows], np.zeros((m, n))) if tau_rows is not None else (Cu, Du)
        return ClosedLoop(A=A, Bw=Bw, Cu=Cu, Du=Du, Ct=Ct, Dt=Dt, q_rows=slice(0, n), ts=ts)
    A = np.zeros((ns, ns))
    Cu = np.zeros((m, ns))
    zero_w, zero_s = np.zeros(n), np.zeros(ns)
    for j in range(ns):
        e = np.zeros(ns)
        e[j] = 1.0
        A[:, j], Cu[:, j] = step(e, zero_w)
    Bw = np.zeros((ns, n))
    Du = np.zeros((m, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        Bw[:, j], Du[:, j] = step(zero_s, e)
    Ct, Dt = (np.eye(ns)[tau_rows], np.zeros((m, n))) if tau_rows is not None else (Cu, Du)
    return ClosedLoop(A=A, Bw=Bw, Cu=Cu, Du=Du, Ct=Ct, Dt=Dt, q_rows=slice(0, n), ts=ts)


def noise_covariance_factor(A: np.ndarray, G: np.ndarray, enough=None) -> np.ndarray | None:
    """L with L L' = P = sum_{k>=0} A^k G G' A'^k, the stationary covariance of
    s(k+1) = A s(k) + G w(k) for unit white w; None when the sum does not converge.

    Square-root doubling: L_(j+1) L_(j+1)' = L_j L_j' + A^(2^j) L_j L_j' A'^(2^j), each
    step one QR of [L_j, A^(2^j) L_j], so P stays positive semi-definite in floating point
    and every variance c P c' = |c L|^2 is >= 0. It runs in the basis that balances A
    (scipy's matrix_balance): the loop mixes states of very different scales (angles in
    rad, torques in N m, filter states), on which the bilinear Lyapunov solver that scipy
    uses from n = 10 on lost the accuracy of the small entries, and gave negative
    variances.

    enough(L) -> bool (a design search's test): called with each partial factor (its
    L L' a partial sum of P, so every variance from it is a lower bound that only grows);
    True stops the doubling and returns ``STOPPED``."""
    from scipy.linalg import matrix_balance, qr

    n = A.shape[0]
    if n == 0 or G.size == 0:
        return np.zeros((n, 0))
    _, (scale, _perm) = matrix_balance(A, permute=False, separate=True)
    Ab = A * scale[None, :] / scale[:, None]  # D^-1 A D
    L = G / scale[:, None]
    Ak = Ab
    for _ in range(DOUBLINGS):
        with np.errstate(over="ignore", invalid="ignore"):
            AL = Ak @ L
            if not np.all(np.isfinite(AL)):
                return None
            done = np.linalg.norm(AL) <= 1e-9 * np.linalg.norm(L)  # the rest adds < 1e-18 of P
        if done:
            return L * scale[:, None]
        if enough is not None and enough(L * scale[:, None]):
            return STOPPED
        L = qr(np.hstack([L, AL]).T, mode="r", check_finite=False)[0][: min(n, 2 * L.shape[1])].T
        with np.errstate(over="ignore", invalid="ignore"):
            Ak = Ak @ Ak
    return None


@dataclass
class Analysis:
    """What ``analyze`` finds; ``to_dict`` gives the JSON of ``mbctl analyze --json``."""

    controller: str
    stable: bool
    spectral_radius: float
    growth_rate_per_s: float
    dominant_hz: float
    poles: np.ndarray
    mode_shape: dict  # joint -> relative amplitude of the dominant mode (max 1)
    passive_share: float  # share of the dominant mode's joint motion in passive joints
    quantization_torque_rms_nm: list  # of the command u [N m]
    quantization_torque_pct: list  # % of each input's effort limit
    quantization_torque_applied_rms_nm: list  # of the torque after the actuator lag [N m]
    quantization_torque_applied_pct: list  # % of each input's effort limit (what the rules use)
    quantization_angle_rms_rad: dict  # joint -> RMS angle that quantisation alone causes [rad]
    final_sign_s: float  # when the horizon sum takes its final sign [s]
    horizon_s: float  # Np Ts [s]
    hints: list = field(default_factory=list)  # concrete --set changes the analysis checked (see suggest)
    notes: list = field(default_factory=list)
    diagnosis: list = field(default_factory=list)  # why the loop fails, as facts (no change proposed)
    # the unit of each input's effort: "N m" for a revolute joint's motor, "N" for a
    # prismatic one's (the *_nm figures are in it)
    effort_units: tuple = ()
    # the slowest-decaying pole's growth rate [1/s] and frequency [Hz] with every spring
    # off nominal (rules.ROBUST_STIFFNESS, :mod:`mbctl.robustness`); None: not checked
    robust_growth_per_s: float | None = None
    robust_hz: float | None = None
    # the passive joints' names (None: not known, every joint counts as one)
    passive_joints: tuple | None = None
    noise_skipped: bool = False  # the quantisation figures were left out (see analyze_loop's skip_noise)

    @property
    def passive_quantization_angle_rms_rad(self) -> float:
        """The largest RMS angle that quantisation alone causes on a passive joint [rad]
        (what the ``quant_angle`` rule bounds; every joint when ``passive_joints`` is None)."""
        names = self.quantization_angle_rms_rad if self.passive_joints is None else self.passive_joints
        return max((self.quantization_angle_rms_rad[j] for j in names), default=0.0)

    def effort_unit(self, i: int) -> str:
        return self.effort_units[i] if i < len(self.effort_units) else "N m"

    @property
    def marginal(self) -> bool:
        """Near the unit circle (1 - MARGINAL <= |z|) or unstable: a reason to warn."""
        return self.spectral_radius >= 1.0 - MARGINAL

    @property
    def status(self) -> str:
        """Exactly one of "stable", "marginal" (stable, but within MARGINAL of the unit
        circle, or with a noise covariance that does not converge) and "unstable"."""
        if not self.stable:
            return "unstable"
        if self.marginal or not all(np.isfinite(self.quantization_torque_applied_rms_nm)):
            return "marginal"
        return "stable"

    def to_dict(self) -> dict:
        def num(x):
            return float(x) if np.isfinite(x) else None

        status = self.status
        return {
            "controller": self.controller,
            "status": status,  # exactly one of the three flags below is true
            "stable": status == "stable",
            "marginal": status == "marginal",
            "unstable": status == "unstable",
            "spectral_radius": num(self.spectral_radius),
            "growth_rate_per_s": num(self.growth_rate_per_s),
            "dominant_hz": num(self.dominant_hz),
            "dominant_mode": {k: float(v) for k, v in self.mode_shape.items()},
            "passive_share": float(self.passive_share),
            "poles": [[float(p.real), float(p.imag)] for p in self.poles],
            "quantization_torque_rms_nm": [num(v) for v in self.quantization_torque_rms_nm],
            "quantization_torque_pct_effort": [num(v) for v in self.quantization_torque_pct],
            "quantization_torque_applied_rms_nm": [num(v) for v in self.quantization_torque_applied_rms_nm],
            "quantization_torque_applied_pct_effort": [num(v) for v in self.quantization_torque_applied_pct],
            "quantization_angle_rms_rad": {k: num(v) for k, v in self.quantization_angle_rms_rad.items()},
            "horizon_final_sign_s": float(self.final_sign_s),
            "horizon_s": num(self.horizon_s),
            "hints": list(self.hints),
            "diagnosis": list(self.diagnosis),
            "notes": list(self.notes),
            "effort_units": list(self.effort_units),
            "robust_growth_per_s": num(self.robust_growth_per_s) if self.robust_growth_per_s is not None else None,
            "robust_hz": self.robust_hz,
            "passive_joints": None if self.passive_joints is None else list(self.passive_joints),
        }

    def warnings(self) -> list[str]:
        """One line per reason to worry: unstable or marginal loop, quantisation torque."""
        out = []
        if self.status != "stable":
            what = self.status
            out.append(
                f"the linear closed loop is {what}: dominant pole |z| = {self.spectral_radius:.5f}, "
                f"{self.growth_rate_per_s:+.2f} /s at {self.dominant_hz:.2f} Hz"
                + (f" ({100 * self.passive_share:.0f} % passive-joint motion)" if self.passive_share > 0.5 else "")
            )
        for i, pct in enumerate(self.quantization_torque_applied_pct):
            if np.isfinite(pct) and pct > QUANT_WARN_PCT:
                out.append(
                    f"encoder quantisation alone causes {self.quantization_torque_applied_rms_nm[i]:.3g} "
                    f"{self.effort_unit(i)} RMS of applied torque "
                    f"on input {i} ({pct:.0f} % of its effort limit)"
                )
        return out


def analyze_loop(name: str, fb: LinearFeedback, sensors, actuator_tau: float, resolution: float, plant_lm=None,
                 gains: Gains | None = None, skip_noise=None) -> Analysis:
    """Poles, dominant mode, quantisation torque and hints of one controller's loop: its
    law ``fb`` (a :class:`mbctl.feedback.LinearFeedback`), frozen at ``gains`` if given.

    skip_noise(growth_rate_per_s) -> bool (a design search's cheap necessary test): called
    for a loop that is stable and not marginal; True leaves the quantisation figures out
    (NaN, ``noise_skipped`` set), the noise covariance being most of the analysis' cost.
    With it the dominant mode's shape comes from the eigenvalues and inverse iteration
    instead of the full eigendecomposition, and only for a loop that is not stable (zeros
    otherwise)."""
    lm = fb.lm if gains is None else gains.lm
    robot = lm.robot
    loop = closed_loop(fb, sensors, actuator_tau, plant_lm, gains)
    if skip_noise is None:
        lam, vec = np.linalg.eig(loop.A)
        order = np.argsort(-np.abs(lam))
        lam, vec = lam[order], vec[:, order]
    else:  # the shape only matters to the diagnosis of a loop that is not stable
        lam = np.linalg.eigvals(loop.A)
        lam = lam[np.argsort(-np.abs(lam))]
        vec = (_dominant_vector(loop.A, lam[0]) if abs(lam[0]) >= 1.0 - MARGINAL else np.zeros(loop.A.shape[0]))[:, None]
    rho = float(np.abs(lam[0]))
    ts = lm.ts
    growth = float(np.log(max(rho, 1e-300)) / ts)
    dom_hz = float(abs(np.angle(lam[0])) / (2 * np.pi * ts))
    shape = np.abs(vec[loop.q_rows, 0])
    shape = shape / shape.max() if shape.max() > 0 else shape
    energy = shape**2
    passive_share = float(energy[robot.passive].sum() / energy.sum()) if energy.sum() > 0 else 0.0
    stable = rho < 1.0

    # white quantisation noise of variance res^2 / 12 on each joint (res per joint [rad or m])
    sigma = np.broadcast_to(np.asarray(resolution, float) / np.sqrt(12.0), (lm.n,))
    skipped = (skip_noise is not None and stable and rho < 1.0 - MARGINAL and sigma.any()
               and bool(skip_noise(growth)))
    enough = None
    if skip_noise is not None and not skipped:
        effort = np.asarray(fb.u_max, float)
        Dt2 = np.sum((loop.Dt * sigma[None, :]) ** 2, axis=1)
        passive = list(robot.passive) if len(robot.passive) else list(range(lm.n))

        def enough(Lp):  # the partial sums' figures are lower bounds of the final ones
            pct = 100.0 * np.sqrt(np.sum((loop.Ct @ Lp) ** 2, axis=1) + Dt2) / effort
            angle = float(np.sqrt(np.max(np.sum(Lp[loop.q_rows][passive] ** 2, axis=1))))
            return bool(skip_noise(growth, pct, angle))
    L = (noise_covariance_factor(loop.A, loop.Bw * sigma[None, :], enough)
         if stable and sigma.any() and not skipped else None)
    if isinstance(L, str):  # the search's test stopped it: this candidate cannot be the one
        skipped, L = True, None
    if skipped:
        tq = tq_applied = np.full(lm.n_in, np.nan)
        q_noise = np.full(lm.n, np.nan)
    elif L is not None:  # every variance a sum of squares: >= 0 by construction, never clipped
        def rms(C, D):
            return np.sqrt(np.sum((C @ L) ** 2, axis=1) + np.sum((D * sigma[None, :]) ** 2, axis=1))

        tq = rms(loop.Cu, loop.Du)
        tq_applied = rms(loop.Ct, loop.Dt)
        q_noise = np.sqrt(np.sum(L[loop.q_rows] ** 2, axis=1))
    else:  # unstable, or a covariance that does not converge: unbounded; no encoder: none
        tq = np.full(lm.n_in, np.inf if sigma.any() else 0.0)
        tq_applied = tq
        q_noise = np.full(lm.n, np.inf if sigma.any() else 0.0)
    effort = np.asarray(fb.u_max, float)
    pct = 100.0 * tq / effort
    pct_applied = 100.0 * tq_applied / effort

    Np = fb.Np
    n_max = max(4 * (Np or 0), int(round(2.0 / ts)))
    # a property of the linear model alone (not of the weights): kept on it for the next
    # analysis of a controller on the same model (the defaults' and tune's candidates, a
    # sweep's cases that change only the plant or the sensors)
    signs = fb.lm.__dict__.setdefault("_final_sign_steps", {})
    if n_max not in signs:
        signs[n_max] = final_sign_step(horizon_sum(VelocityForm(fb.lm), n_max))
    n_sign = signs[n_max]
    result = Analysis(
        controller=name, stable=stable, spectral_radius=rho, growth_rate_per_s=growth,
        dominant_hz=dom_hz, poles=lam,
        mode_shape=dict(zip(robot.joint_names, shape.tolist())), passive_share=passive_share,
        quantization_torque_rms_nm=tq.tolist(), quantization_torque_pct=pct.tolist(),
        quantization_torque_applied_rms_nm=tq_applied.tolist(),
        quantization_torque_applied_pct=pct_applied.tolist(),
        quantization_angle_rms_rad=dict(zip(robot.joint_names, q_noise.tolist())),
        final_sign_s=n_sign * ts, horizon_s=Np * ts if Np else np.inf,
        effort_units=tuple(robot.unit(int(i), "effort") for i in robot.actuated),
        passive_joints=tuple(robot.joint_names[int(i)] for i in robot.passive),
    )
    result.noise_skipped = skipped
    result.diagnosis = _diagnosis(result, fb, n_sign)
    result.notes = [
        "linear analysis about q0 with the input box inactive; saturation, bench2's output "
        "band and the arm's nonlinearity are outside it"
    ]
    result.notes.extend(fb.notes)
    return result


def _dominant_vector(A: np.ndarray, lam0: complex) -> np.ndarray:
    """An eigenvector of A for its eigenvalue ``lam0``: two steps of inverse iteration
    from a shift just off it (the shape of the dominant mode, to a relative 1e-8 or so)."""
    n = A.shape[0]
    shift = lam0 + 1e-10 * max(1.0, abs(lam0))
    M = A.astype(complex) - shift * np.eye(n)
    x = np.ones(n, complex)
    for _ in range(2):
        try:
            x = np.linalg.solve(M, x)
        except np.linalg.LinAlgError:
            break
        norm = np.linalg.norm(x)
        if not np.isfinite(norm) or norm == 0:
            return np.ones(n, complex)
        x = x / norm
    return x


DRIVABLE_SHARE = 1e-3  # a mode driven less than this share of the best-driven mode: not drivable
FAST_HZ = 30.0  # a dominant pole faster than this, and away from the arm's modes: too stiff


def controllability_shares(lm) -> list[tuple[float, float]]:
    """(frequency [Hz], share) of each vibration mode of the arm's linear model: the modal
    input gain |w' B| |v_q| / |w' v| (w, v the left and right eigenvectors of Ac, v_q its
    joint part), relative to the best-driven mode's (1 for that mode, 0 for one no input
    reaches)."""
    kept = lm.__dict__.get("_controllability_shares")  # a property of the arm alone
    if kept is not None:
        return list(kept)
    from scipy.linalg import eig

    lam, WL, V = eig(lm.Ac, left=True, right=True)  # unit-norm left (WL) and right (V) eigenvectors
    n = lm.n
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        gain = (np.linalg.norm(WL.conj().T @ lm.Bc, axis=1) * np.linalg.norm(V[:n], axis=0)
                / np.abs(np.sum(WL.conj() * V, axis=0)))
    modes = [i for i in range(lam.size) if lam[i].imag > 1e-9]  # one per oscillatory pair
    gain = gain[modes]  # (a rigid-body pair at 0 is defective: its gain is not a mode's)
    finite = np.isfinite(gain)
    gain = np.where(finite, gain, gain[finite].max(initial=0.0))  # a defective pair: as the best-driven
    top = float(gain.max(initial=0.0))
    out = [(float(abs(lam[i]) / (2 * np.pi)), float(g / top) if top > 0 else 0.0) for i, g in zip(modes, gain)]
    lm.__dict__["_controllability_shares"] = tuple(out)
    return out


def _diagnosis(res: Analysis, fb: LinearFeedback, n_sign: int) -> list[str]:
    """Why the loop fails, as facts about it (a change to try is ``suggest``'s, checked)."""
    Np = fb.Np if fb.Np is not None else np.inf  # None: an infinite-horizon law
    out = []
    ts = fb.lm.ts
    if Np < n_sign:
        out.append(
            f"Np·Ts = {1e3 * Np * ts:.0f} ms ends before the tip step response's horizon sum "
            f"takes its final sign ({1e3 * n_sign * ts:.0f} ms): the gain has the wrong sign"
        )
    if res.status != "stable":
        shares = controllability_shares(fb.lm)
        near = [(f, c) for f, c in shares if abs(res.dominant_hz - f) < 0.35 * f]
        if res.dominant_hz > FAST_HZ and not near:
            estimate = "the Kalman filter" if fb.estimator is not None else "the filtered difference"
            out.append(
                f"the loop oscillates at {res.dominant_hz:.0f} Hz, faster than the arm's modes: the gains are "
                f"too stiff for the speed estimate ({estimate}) and the actuator lag"
            )
        elif res.passive_share > 0.5 and res.dominant_hz > 0.5 and Np >= n_sign:
            share = max((c for _f, c in near), default=1.0)
            if share >= DRIVABLE_SHARE:
                out.append(
                    f"the dominant mode ({res.dominant_hz:.2f} Hz) is mostly passive-joint motion, which a "
                    "tip-only cost barely sees"
                )
            else:
                out.append(
                    f"the dominant mode ({res.dominant_hz:.2f} Hz) is mostly passive-joint motion that the "
                    f"inputs barely drive (controllability share {share:.1e}): no weight can damp it"
                )
    return out  # (a large quantisation torque is one of the warnings, with its figure)


SUGGEST_NP = (1.0, 1.5, 2.0)  # factors on Np tried for a concrete hint
SUGGEST_R = (1.0, 10.0, 100.0)  # factors on R
SUGGEST_PW = (0.1, 0.3)  # passive weights tried, in units of rules.passive_weight_scale
SUGGEST_BUDGET_S = 30.0  # wall-time budget of the search [s]


def _fmt_value(v) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def with_keys(config, keys: dict):
    """``config`` (a StudyConfig) with ``keys`` (section.key -> value) of its mpc,
    estimator and sensors sections replaced."""
    import dataclasses

    sections: dict = {}
    for dotted, value in keys.items():
        section, _, key = dotted.partition(".")
        sections.setdefault(section, {})[key] = value
    return dataclasses.replace(config, **{sec: dataclasses.replace(getattr(config, sec), **kv)
                                          for sec, kv in sections.items()})


def suggestion_candidates(config, lm) -> list[dict]:
    """The changes ``suggest`` tries, smallest first, as --set keys; none of them already in
    effect: (Np, R) by the factors above; the horizons of the rules
    (:func:`mbctl.rules.horizons`) at the same dimensionless rho; each speed estimate of the
    rules that is not the study's; a passive-speed weight when there is none and a passive
    joint, alone, then with each (Np, R) change, then with a low-noise Kalman filter too."""
    mpc = config.mpc
    out, seen = [], set()

    def add(keys):
        sig = tuple(sorted((k, str(v)) for k, v in keys.items()))
        if keys and sig not in seen:
            seen.add(sig)
            out.append(keys)

    def scaled(f):
        return [f * v for v in mpc.R] if isinstance(mpc.R, list) else f * mpc.R

    for f_np in SUGGEST_NP:
        for f_r in SUGGEST_R:
            if f_np == 1.0 and f_r == 1.0:
                continue
            Np = int(round(f_np * mpc.Np))
            add({"mpc.Np": Np, "mpc.R": scaled(f_r), **fitted_moves(mpc, Np)})
    vf = VelocityForm(lm)
    signs = lm.__dict__.get("_final_sign_steps", {})
    n_sign = signs[max(signs)] if signs else final_sign_step(horizon_sum(vf, int(round(2.0 / lm.ts))))
    R0 = np.atleast_1d(np.asarray(mpc.R, float))
    rho = float(np.mean(R0 / np.maximum(rules.r_scale(vf, mpc.Np), 1e-300)))
    for Np in rules.horizons(lm, n_sign):
        if Np != mpc.Np:
            add({"mpc.Np": Np, "mpc.R": rules.r_value(vf, Np, rho), **fitted_moves(mpc, Np)})
    kind = config.estimator.kind
    current = (kind, float(config.estimator.accel_noise if kind == "kalman" else config.sensors.speed_filter_hz))
    for est in (*rules.SPEED_ESTIMATES, ("kalman", 1.0)):
        if (est[0], float(est[1])) != current:
            add(rules.estimate_keys(est))
    pw = np.atleast_1d(np.asarray(mpc.passive_weight, float))
    if len(lm.robot.passive) and not np.any(pw):
        w0 = rules.passive_weight_scale(mpc.Q, lm)
        moves = [k for k in out if set(k) <= {"mpc.Np", "mpc.R", "mpc.Nc", "mpc.move_steps"}]
        moves = moves[: len(SUGGEST_NP) * len(SUGGEST_R) - 1]
        for f in SUGGEST_PW:
            add({"mpc.passive_weight": rules.scalar_or_list(f * w0)})
        # a damping weight with a longer horizon or a larger R, then with a low-noise Kalman filter
        for est in ([None] if current == ("kalman", 1.0) else [None, ("kalman", 1.0)]):
            for f in SUGGEST_PW:
                for keys in moves:
                    add({**keys, "mpc.passive_weight": rules.scalar_or_list(f * w0),
                         **(rules.estimate_keys(est) if est else {})})
    return out


def fitted_moves(mpc, Np: int) -> dict:
    """The --set keys that keep the moves inside a horizon of Np samples: Nc at most Np, and
    blocked moves (mpc.move_steps > 1) held Np // Nc samples when Nc * move_steps > Np."""
    keys, Nc = {}, mpc.Nc
    if Nc > Np:
        keys["mpc.Nc"] = Nc = Np
    steps = getattr(mpc, "move_steps", 1)
    if Nc * steps > Np:
        keys["mpc.move_steps"] = max(1, Np // Nc)
    return keys


def suggest(config, prepared, name: str, analyze, budget_s: float = SUGGEST_BUDGET_S) -> str:
    """A concrete change (as --set options) whose loop the analysis checked: it meets every
    acceptance rule of :mod:`mbctl.rules` (stable, decay, quantisation torque and angle).
    The first of :func:`suggestion_candidates` that does, or a line saying that none of
    those tried did. analyze(trial_config, name, prepared) -> Analysis: the analysis of a
    trial study (:func:`mbctl.preflight.analyze_study`)."""
    import time

    t0 = time.perf_counter()
    tried = 0
    for keys in suggestion_candidates(config, prepared.lm):
        if time.perf_counter() - t0 > budget_s:
            break
        tried += 1
        try:
            a = analyze(with_keys(config, keys), name, prepared)
        except Exception:  # noqa: BLE001 - a candidate that cannot be built is no hint
            continue
        if rules.meets(a):
            sets = " ".join(f"--set {k}={_fmt_value(v)}" for k, v in keys.items())
            return (f"try {sets}: the analysis then finds it stable, decaying at {a.growth_rate_per_s:.2f} /s, "
                    f"quantisation torque {max(a.quantization_torque_applied_pct):.1f} % of the effort limit")
    return (f"no --set found: none of {tried} changes tried (Np, R, the speed estimate, the passive weight) "
            "meets every rule on the analysis; `mbctl tune` searches further, on the plant")


def analyze_feedback(name: str, fb: LinearFeedback, sensors, actuator_tau: float, resolution: float,
                     plant_lm=None, plant_at=None, skip_noise=None) -> Analysis:
    """:func:`analyze_loop` of a controller's law; for a scheduled law (``fb.frozen``), the
    worst of its frozen-time loops along the plan. plant_at(lm_j): the simulated arm's
    linear model at segment j's pose when it differs from the controller's (None: the
    controller's own)."""
    res = analyze_loop(name, fb, sensors, actuator_tau, resolution, plant_lm,
                       skip_noise=skip_noise if len(fb.frozen) <= 1 else None)
    frozen = fb.frozen
    if len(frozen) > 1:  # a scheduled controller: the worst of its frozen-time loops
        chosen = set(np.linspace(0, len(frozen) - 1, MAX_FROZEN).round().astype(int).tolist())
        plant_of = plant_at or (lambda lm_j: None)
        # Every frozen loop's spectral radius is cheap (no quantisation budget): screen them
        # all and add the worst to the evenly spaced picks, so that a gain change between two
        # picks (e.g. mpc.passive_rest_angle_weight's, as the rest comes into the horizon)
        # is not missed.
        radii = [float(np.max(np.abs(np.linalg.eigvals(
            closed_loop(fb, sensors, actuator_tau, plant_of(g.lm), g).A)))) for g in frozen]
        chosen.add(int(np.argmax(radii)))
        picks = [frozen[i] for i in sorted(chosen)]
        worst = max((analyze_loop(name, fb, sensors, actuator_tau, resolution, plant_of(g.lm), g) for g in picks),
                    key=lambda a: a.spectral_radius)
        worst.notes.append(
            f"scheduled controller: the worst of {len(frozen)} frozen-time loops along the plan "
            f"(spectral radius of each; the full analysis of {len(picks)} of them); at q0 the spectral "
            f"radius is {res.spectral_radius:.6f}")
        res = worst
    return res
