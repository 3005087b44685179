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
encoder; the torque it causes follows from the discrete Lyapunov equation of the loop.

Outside this analysis: an active input box (saturation), bench2's output band, and the
nonlinearity of the arm away from q0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mbctl.feedback import Gains, LinearFeedback
from mbctl.linear import zoh
from mbctl.velocity import VelocityForm, final_sign_step, horizon_sum  # noqa: F401 - re-exported

MARGINAL = 1e-4  # |z| >= 1 - MARGINAL counts as marginal (a warning)
MAX_FROZEN = 8  # frozen-time loops analysed for a relinearised controller
QUANT_WARN_PCT = 10.0  # quantisation torque above this % of the effort limit: a warning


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
    if lag:  # plant state [x_d; tau - u0], input u - u0
        Ap = np.block([[plm.Ac, plm.Bc], [np.zeros((m, 2 * n)), -np.eye(m) / actuator_tau]])
        Bp = np.vstack([np.zeros((2 * n, m)), np.eye(m) / actuator_tau])
        Phi, Gam = zoh(Ap, Bp, ts)
    else:
        Phi, Gam = plm.Ad, plm.Bd
    nf = 0 if (kalman is not None or filt.passthrough) else filt.z.shape[0]
    sizes = [("x_d", 2 * n), ("tau", m if lag else 0),
             ("q_prev", n if kalman is None else 0), ("filter", nf * n),
             ("x_hat", 2 * n if kalman is not None else 0), ("xd_prev", 2 * n), ("u_prev", m)]
    idx, start = {}, 0
    for name, size in sizes:
        idx[name] = slice(start, start + size)
        start += size
    ns = start
    b, a = filt.b, filt.a
    inv_ts = 1.0 / ts

    def step(s: np.ndarray, w: np.ndarray):
        """One control period of the loop (deviations from q0, u0, y0)."""
        xd_plant = s[idx["x_d"]]
        qm = xd_plant[:n] + w
        nxt = np.zeros(ns)
        if kalman is None:
            diff = (qm - s[idx["q_prev"]]) * inv_ts
            if nf:
                z = s[idx["filter"]].reshape(nf, n)
                v = b[0] * diff + z[0]
                zn = np.zeros_like(z)
                for i in range(nf - 1):
                    zn[i] = b[i + 1] * diff - a[i + 1] * v + z[i + 1]
                zn[nf - 1] = b[nf] * diff - a[nf] * v
                nxt[idx["filter"]] = zn.ravel()
            else:
                v = diff
            xd = np.concatenate([qm, v])
            nxt[idx["q_prev"]] = qm
        else:  # x(k|k) = pred + L (q_m - Cq pred), pred = Ad x(k-1) + Bd (u(k-1) - u0)
            pred = kalman.Ad @ s[idx["x_hat"]] + kalman.Bd @ s[idx["u_prev"]]
            xd = pred + kalman.L @ (qm - kalman.Cq @ pred)
            nxt[idx["x_hat"]] = xd
        x = np.concatenate([xd - s[idx["xd_prev"]], Cy @ xd[:n]])
        u = s[idx["u_prev"]] - K @ x
        if joints:
            u = u - K_o @ xd[joints]
        plant = np.concatenate([xd_plant, s[idx["tau"]]]) if lag else xd_plant
        plant_next = Phi @ plant + Gam @ u
        nxt[idx["x_d"]] = plant_next[: 2 * n]
        if lag:
            nxt[idx["tau"]] = plant_next[2 * n :]
        nxt[idx["xd_prev"]] = xd
        nxt[idx["u_prev"]] = u
        return nxt, u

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
    # The applied torque is the lagged state (sampled at k), or the command itself.
    Ct, Dt = (np.eye(ns)[idx["tau"]], np.zeros((m, n))) if lag else (Cu, Du)
    return ClosedLoop(A=A, Bw=Bw, Cu=Cu, Du=Du, Ct=Ct, Dt=Dt, q_rows=slice(0, n), ts=ts)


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
    quantization_angle_rms_rad: dict  # joint -> RMS angle that quantisation alone causes [rad]
    final_sign_s: float  # when the horizon sum takes its final sign [s]
    horizon_s: float  # Np Ts [s]
    hints: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    # the unit of each input's effort: "N m" for a revolute joint's motor, "N" for a
    # prismatic one's (the *_nm figures are in it)
    effort_units: tuple = ()

    def effort_unit(self, i: int) -> str:
        return self.effort_units[i] if i < len(self.effort_units) else "N m"

    @property
    def marginal(self) -> bool:
        return self.spectral_radius >= 1.0 - MARGINAL

    def to_dict(self) -> dict:
        def num(x):
            return float(x) if np.isfinite(x) else None

        return {
            "controller": self.controller,
            "stable": bool(self.stable),
            "marginal": bool(self.marginal),
            "spectral_radius": num(self.spectral_radius),
            "growth_rate_per_s": num(self.growth_rate_per_s),
            "dominant_hz": num(self.dominant_hz),
            "dominant_mode": {k: float(v) for k, v in self.mode_shape.items()},
            "passive_share": float(self.passive_share),
            "poles": [[float(p.real), float(p.imag)] for p in self.poles],
            "quantization_torque_rms_nm": [num(v) for v in self.quantization_torque_rms_nm],
            "quantization_torque_pct_effort": [num(v) for v in self.quantization_torque_pct],
            "quantization_torque_applied_rms_nm": [num(v) for v in self.quantization_torque_applied_rms_nm],
            "quantization_angle_rms_rad": {k: num(v) for k, v in self.quantization_angle_rms_rad.items()},
            "horizon_final_sign_s": float(self.final_sign_s),
            "horizon_s": num(self.horizon_s),
            "hints": list(self.hints),
            "notes": list(self.notes),
        }

    def warnings(self) -> list[str]:
        """One line per reason to worry: unstable or marginal loop, quantisation torque."""
        out = []
        if not self.stable or self.marginal:
            what = "unstable" if not self.stable else "marginal"
            out.append(
                f"the linear closed loop is {what}: dominant pole |z| = {self.spectral_radius:.5f}, "
                f"{self.growth_rate_per_s:+.2f} /s at {self.dominant_hz:.2f} Hz"
                + (f" ({100 * self.passive_share:.0f} % passive-joint motion)" if self.passive_share > 0.5 else "")
            )
        for i, pct in enumerate(self.quantization_torque_pct):
            if np.isfinite(pct) and pct > QUANT_WARN_PCT:
                out.append(
                    f"encoder quantisation alone causes {self.quantization_torque_rms_nm[i]:.3g} "
                    f"{self.effort_unit(i)} RMS "
                    f"on input {i} ({pct:.0f} % of its effort limit)"
                )
        return out


def analyze_loop(name: str, fb: LinearFeedback, sensors, actuator_tau: float, resolution: float, plant_lm=None,
                 gains: Gains | None = None) -> Analysis:
    """Poles, dominant mode, quantisation torque and hints of one controller's loop: its
    law ``fb`` (a :class:`mbctl.feedback.LinearFeedback`), frozen at ``gains`` if given."""
    from scipy.linalg import solve_discrete_lyapunov

    lm = fb.lm if gains is None else gains.lm
    robot = lm.robot
    loop = closed_loop(fb, sensors, actuator_tau, plant_lm, gains)
    lam, vec = np.linalg.eig(loop.A)
    order = np.argsort(-np.abs(lam))
    lam, vec = lam[order], vec[:, order]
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
    sigma2 = np.broadcast_to(np.asarray(resolution, float) ** 2 / 12.0, (lm.n,))
    if stable and sigma2.any():
        W = np.diag(sigma2)
        P = solve_discrete_lyapunov(loop.A, loop.Bw @ W @ loop.Bw.T)
        tq = np.sqrt(np.maximum(np.diag(loop.Cu @ P @ loop.Cu.T + loop.Du @ W @ loop.Du.T), 0.0))
        tq_applied = np.sqrt(np.maximum(np.diag(loop.Ct @ P @ loop.Ct.T + loop.Dt @ W @ loop.Dt.T), 0.0))
        q_noise = np.sqrt(np.maximum(np.diag(P)[loop.q_rows], 0.0))
    else:
        tq = np.full(lm.n_in, np.inf if sigma2.any() else 0.0)
        tq_applied = tq
        q_noise = np.full(lm.n, np.inf if sigma2.any() else 0.0)
    effort = np.asarray(fb.u_max, float)
    pct = 100.0 * tq / effort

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
        quantization_angle_rms_rad=dict(zip(robot.joint_names, q_noise.tolist())),
        final_sign_s=n_sign * ts, horizon_s=Np * ts if Np else np.inf,
        effort_units=tuple(robot.unit(int(i), "effort") for i in robot.actuated),
    )
    result.hints = _hints(result, fb, n_sign)
    result.notes = [
        "linear analysis about q0 with the input box inactive; saturation, bench2's output "
        "band and the arm's nonlinearity are outside it"
    ]
    result.notes.extend(fb.notes)
    return result


def _hints(res: Analysis, fb: LinearFeedback, n_sign: int) -> list[str]:
    Np = fb.Np if fb.Np is not None else np.inf  # None: an infinite-horizon law
    hints = []
    ts = fb.lm.ts
    if Np < n_sign:
        hints.append(
            f"Np·Ts = {1e3 * Np * ts:.0f} ms ends before the tip step response's horizon sum "
            f"takes its final sign ({1e3 * n_sign * ts:.0f} ms); try Np >= {int(np.ceil(1.5 * n_sign))}"
        )
    if not res.stable or res.marginal:
        modes = fb.lm.modes()
        near_mode = any(abs(res.dominant_hz - mm.freq_hz) < 0.35 * mm.freq_hz for mm in modes)
        if res.dominant_hz > 30.0 and not near_mode:
            hints.append(
                f"the loop oscillates at {res.dominant_hz:.0f} Hz, faster than the arm's modes: it is "
                "too stiff for the speed estimate and the actuator lag; raise mpc.R (x10) or use "
                'estimator.kind = "kalman"'
            )
        elif res.passive_share > 0.5 and res.dominant_hz > 0.5 and Np >= n_sign:
            hints.append(
                f"the dominant mode ({res.dominant_hz:.2f} Hz) is mostly passive-joint motion, which a "
                "tip-only cost barely sees: set mpc.passive_weight > 0 to damp it, or lengthen Np with a "
                "larger R"
            )
    for i, pct in enumerate(res.quantization_torque_pct):
        if np.isfinite(pct) and pct > QUANT_WARN_PCT:
            hints.append(
                f"input {i}: quantisation torque is {pct:.0f} % of the effort limit; lower "
                'sensors.speed_filter_hz, raise mpc.R, or use estimator.kind = "kalman"'
            )
    return hints


SUGGEST_NP = (1.0, 1.5, 2.0)  # factors on Np tried for a concrete hint
SUGGEST_R = (1.0, 10.0, 100.0)  # factors on R
SUGGEST_DECAY = 0.5  # a suggested loop decays at least this fast [1/s]


def suggest(config, prepared, name: str, analyze) -> str | None:
    """A concrete change of (Np, R) that makes an unstable or marginal loop decay at
    SUGGEST_DECAY /s or faster with a quantisation torque under QUANT_WARN_PCT % (the
    smallest change first), as --set options; None when none of the few tried does.
    analyze(trial_config, name, prepared) -> Analysis: the analysis of a trial study
    (:func:`mbctl.preflight.analyze_study`)."""
    import dataclasses

    mpc = config.mpc
    for f_np in SUGGEST_NP:
        for f_r in SUGGEST_R:
            if f_np == 1.0 and f_r == 1.0:
                continue
            R = [f_r * v for v in mpc.R] if isinstance(mpc.R, list) else f_r * mpc.R
            Np = int(round(f_np * mpc.Np))
            trial = dataclasses.replace(config, mpc=dataclasses.replace(mpc, Np=Np, R=R, Nc=min(mpc.Nc, Np)))
            try:
                a = analyze(trial, name, prepared)
            except Exception:  # noqa: BLE001 - a candidate that cannot be built is no hint
                continue
            if a.stable and a.growth_rate_per_s <= -SUGGEST_DECAY and max(a.quantization_torque_pct) <= QUANT_WARN_PCT:
                r_text = f"[{', '.join(f'{v:g}' for v in R)}]" if isinstance(R, list) else f"{R:g}"
                return (f"try --set mpc.Np={Np} --set mpc.R={r_text}: the analysis then decays at "
                        f"{a.growth_rate_per_s:.2f} /s")
    return None


def analyze_feedback(name: str, fb: LinearFeedback, sensors, actuator_tau: float, resolution: float,
                     plant_lm=None, plant_at=None) -> Analysis:
    """:func:`analyze_loop` of a controller's law; for a scheduled law (``fb.frozen``), the
    worst of its frozen-time loops along the plan. plant_at(lm_j): the simulated arm's
    linear model at segment j's pose when it differs from the controller's (None: the
    controller's own)."""
    res = analyze_loop(name, fb, sensors, actuator_tau, resolution, plant_lm)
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
