"""Stage 8: the nonlinear plant and its sensors (paper section 5, last paragraph).

Plant: Pinocchio forward dynamics (ABA) with springs, viscous damping and rotor inertia,
integrated over each control period under a zero-order-hold torque command, by fixed-step
RK4 (the reference) or, for arms whose fastest poles are far above the control bandwidth,
by a four-stage Rosenbrock method on Pinocchio's ABA derivatives (``plant.integrator``).
A first-order actuator lag and the effort limit sit between command and joint.

Sensors: incremental encoders, one per joint, quantised at ``encoder_ppr`` pulses per
revolution on a revolute joint and at ``linear_resolution`` [m] on a prismatic one (or at
the sidecar's ``joints.<name>.resolution``), with optional white noise, and a speed
estimate that is the backward difference of the quantised coordinates through a
Butterworth low-pass filter (closed-form design, as ``scipy.signal.butter``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbctl import schema
from mbctl.errors import ConfigError, SimulationError
from mbctl.kernels_layout import ONE, plant_layout
from mbctl.linear import linearize
from mbctl.robot import UNLIMITED_SPEED, UNLIMITED_TRAVEL, Robot  # noqa: F401 - re-exported

DIVERGENCE_SPEED_FACTOR = 10.0  # a joint this many times over its URDF velocity limit: diverged
INTEGRATORS = ("auto", "rk4", "rosenbrock")
RK4_TARGET = 0.1  # the reference RK4: |lambda_max| h <= this per substep
# "auto" integrates with Rosenbrock once the reference RK4 would need this many substeps a
# period: a Rosenbrock step costs about what two RK4 substeps cost (one pin.computeABADerivatives,
# two pin.aba, one n x n inverse), and arms needing fewer substeps keep RK4, bit for bit
ROSENBROCK_FROM_SUBSTEPS = 4
# the Rosenbrock method is A-stable: its substeps only resolve the underdamped modes,
# |lambda| h <= this for every pole with an imaginary part; the overdamped ones need nothing
ROSENBROCK_TARGET = 2.0
ENGINES = ("pinocchio", "mujoco")  # plant.engine: see mbctl.simulate.make_plant


@dataclass(frozen=True)
@schema.bounded("plant", substeps=schema.at_least(0), actuator_tau=schema.at_least(0.0, unit="s"),
                payload_scale=schema.at_least(0.0), stiffness_scale=schema.above(0.0), integrator=INTEGRATORS,
                engine=ENGINES)
class PlantConfig:
    """The nonlinear plant.

    integrator: "rk4" (the reference: fixed-step classical Runge-Kutta), "rosenbrock"
        (Shampine's four-stage, fourth-order, A-stable Rosenbrock method on Pinocchio's ABA
        derivatives, with an embedded third-order error estimate) or "auto" (default): RK4
        when it needs fewer than 4 substeps a period (every shipped study: unchanged), else
        Rosenbrock. An explicit substeps count with "auto" means RK4.
    substeps: integrator steps per control period [-]; 0 (default) picks the fewest that
        keep |lambda_max| h <= 0.1 for the fastest pole of the linearised arm with RK4 (RK4
        is then accurate to ~1e-7 per step; for the paper's arm at Ts = 1 ms that is 1),
        and |lambda| h <= 2 for its fastest underdamped pole with Rosenbrock.
    actuator_tau: time constant of the first-order actuator lag [s]; 0 means ideal.
    payload_delta: extra tip mass of the plant over the controller's model [kg].
    payload_scale: factor on the mass of the output link (the payload) of the plant [-].
    stiffness_scale: factor on the plant's spring stiffness over the model's [-].
    engine: the simulator of the arm: "pinocchio" (ABA, RK4, the exact actuator lag) or
        "mujoco" (the same URDF and sidecar compiled into MuJoCo, :mod:`mbctl.plant_mujoco`;
        needs the optional extra mbctl[mujoco]). The controllers use Pinocchio's model.
    """

    substeps: int = 0
    actuator_tau: float = 0.0005
    payload_delta: float = 0.0
    payload_scale: float = 1.0
    stiffness_scale: float = 1.0
    integrator: str = "auto"
    engine: str = "pinocchio"


@dataclass(frozen=True)
@schema.bounded("sensors", encoder_ppr=schema.at_least(0), linear_resolution=schema.at_least(0.0, unit="m"),
                angle_noise=schema.at_least(0.0), speed_filter_hz=schema.at_least(0.0, unit="Hz"),
                speed_filter_order=schema.between(1, 4), seed=schema.at_least(0))
class SensorConfig:
    """Encoders and the speed estimate.

    encoder_ppr: encoder pulses per revolution [1/rev] of every revolute joint; 0 disables
        their quantisation.
    linear_resolution: one count of the linear encoder of every prismatic joint [m]; 0
        disables their quantisation. A sidecar's joints.<name>.resolution [rad or m]
        overrides either for its joint.
    angle_noise: standard deviation of white noise on the joint coordinates [rad, or m
        on a prismatic joint].
    speed_filter_hz: cut-off of the low-pass filter on the numerical derivative [Hz];
        0 disables the filter (raw backward difference).
    speed_filter_order: order of the Butterworth low-pass filter [-].
    seed: seed of the noise generator (reproducible runs).
    """

    encoder_ppr: int = 4000
    linear_resolution: float = 1.0e-5
    angle_noise: float = 0.0
    speed_filter_hz: float = 50.0
    speed_filter_order: int = 1
    seed: int = 0

    @property
    def resolution(self) -> float:
        """One encoder count of a revolute joint [rad] (0 when quantisation is off)."""
        return 2 * np.pi / self.encoder_ppr if self.encoder_ppr else 0.0

    def resolutions(self, robot: Robot) -> np.ndarray:
        """One encoder count per joint of ``robot`` [rad or m]: the sidecar's
        ``joints.<name>.resolution`` where it gives one, else :attr:`resolution` for a
        revolute joint and ``linear_resolution`` for a prismatic one (0: not quantised)."""
        out = np.empty(robot.n)
        for i, name in enumerate(robot.joint_names):
            spec = robot.sidecar.joints.get(name)
            if spec is not None and spec.resolution is not None:
                out[i] = spec.resolution
            elif robot.joint_kinds and robot.joint_kinds[i] == "prismatic":
                out[i] = self.linear_resolution
            else:
                out[i] = self.resolution
        return out


def quantize(q: np.ndarray, resolution, out: np.ndarray | None = None) -> np.ndarray:
    """Round each coordinate to the nearest encoder count: ``resolution`` [rad or m] is
    one count for every coordinate, or one per coordinate; 0 leaves a coordinate as it is."""
    if out is None:
        out = np.empty_like(q, dtype=float)
    res = np.asarray(resolution, float)
    if res.ndim == 0:
        if res <= 0:
            out[...] = q
            return out
        np.divide(q, res, out=out)
        np.rint(out, out=out)
        out *= res
        return out
    off = ~(res > 0)
    safe = np.where(off, 1.0, res)
    np.divide(q, safe, out=out)
    np.rint(out, out=out)
    out *= safe
    np.copyto(out, q, where=off)
    return out


def butter_lowpass(order: int, cutoff_hz: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of the digital Butterworth low-pass of ``order`` with its -3 dB point at
    ``cutoff_hz`` for the sample time ``ts``, a[0] = 1: the analog prototype's poles,
    prewarped and mapped by the bilinear transform, as ``scipy.signal.butter(order,
    cutoff_hz, fs=1/ts)`` designs it (importing scipy.signal costs about a second)."""
    fs2 = 4.0  # bilinear transform at the normalised sample rate 2 (Nyquist = 1)
    warped = fs2 * np.tan(np.pi * cutoff_hz * ts)
    m = np.arange(-order + 1, order, 2)
    p_analog = -warped * np.exp(1j * np.pi * m / (2 * order))
    p_digital = (fs2 + p_analog) / (fs2 - p_analog)
    gain = warped**order * np.real(1.0 / np.prod(fs2 - p_analog))
    b = gain * np.poly(-np.ones(order))  # every zero at z = -1
    a = np.real(np.poly(p_digital))
    return b / a[0], a / a[0]


def lfilter_steady_state(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The transposed direct-form II state of a filter at rest on a unit input (what
    ``scipy.signal.lfilter_zi`` gives); a[0] = 1 and len(a) == len(b)."""
    n = len(a)
    if n < 2:
        return np.zeros(0)
    companion = np.zeros((n - 1, n - 1))
    companion[0] = -a[1:]
    companion[np.arange(1, n - 1), np.arange(n - 2)] = 1.0
    return np.linalg.solve(np.eye(n - 1) - companion.T, b[1:] - a[1:] * b[0])


class LowPass:
    """A Butterworth low-pass filter on a vector signal, run one sample at a time.

    The coefficients are those of ``scipy.signal.butter`` (:func:`butter_lowpass`); the
    state is a transposed direct-form II, updated in place (no allocation per sample).
    """

    def __init__(self, cutoff_hz: float, ts: float, order: int, width: int):
        self.passthrough = cutoff_hz <= 0
        nyquist = 0.5 / ts
        if not self.passthrough and cutoff_hz >= nyquist:
            raise ConfigError(
                f"sensors.speed_filter_hz = {cutoff_hz} Hz is at or above the Nyquist "
                f"frequency {nyquist:g} Hz of ts = {ts} s"
            )
        if self.passthrough:
            self.b, self.a = np.array([1.0]), np.array([1.0])
        else:
            self.b, self.a = butter_lowpass(order, cutoff_hz, ts)
        self.z = np.zeros((max(len(self.a), len(self.b)) - 1, width))
        self._tmp = np.zeros(width)
        self._tmp2 = np.zeros(width)

    def reset(self, value: np.ndarray) -> None:
        """Start at steady state on ``value``."""
        if self.passthrough:
            return
        zi = lfilter_steady_state(self.b, self.a)
        self.z[:] = zi[:, None] * value[None, :]

    def step(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        if self.passthrough:
            out[...] = x
            return out
        b, a, z = self.b, self.a, self.z
        np.multiply(b[0], x, out=out)
        out += z[0]
        m = z.shape[0]
        tmp, tmp2 = self._tmp, self._tmp2
        for i in range(m - 1):
            np.multiply(b[i + 1], x, out=tmp)
            np.multiply(out, a[i + 1], out=tmp2)
            tmp -= tmp2
            np.add(z[i + 1], tmp, out=z[i])
        np.multiply(out, a[m], out=tmp2)
        np.multiply(b[m], x, out=z[m - 1])
        z[m - 1] -= tmp2
        return out


class Sensors:
    """Encoders plus the filtered numerical derivative; what the controller can see."""

    def __init__(self, config: SensorConfig, ts: float, n: int, resolution=None):
        """resolution: one encoder count per joint [rad or m] (``config.resolutions(robot)``);
        None: ``config.resolution`` for every joint."""
        self.config = config
        self.ts = ts
        self._inv_ts = 1.0 / ts
        res = np.full(n, config.resolution) if resolution is None else np.array(resolution, float).reshape(-1)
        if res.shape != (n,) or not np.all(np.isfinite(res) & (res >= 0)):
            raise ConfigError(f"encoder resolutions {res.tolist()}; expected {n} finite numbers >= 0")
        self.resolution = res  # [rad or m] per joint
        # quantize() on the vector path without allocation: the counts (1 where a joint is
        # not quantised) and the joints that are not
        self._res_off = ~(res > 0)
        self._res_safe = np.where(self._res_off, 1.0, res)
        self._res_list = res.tolist()
        self.rng = np.random.default_rng(config.seed)
        self.filter = filt = LowPass(config.speed_filter_hz, ts, config.speed_filter_order, n)
        # One buffer for the compiled kernel (mbctl.kernels.sensors_measure), the numpy
        # path works on views of it: [n, m, 0, 1/Ts | b (m+1) | a (m+1) | resolution (n) |
        # q_prev (n) | meas (2n) | z (m x n)], m the filter's order (0: no filter).
        m = 0 if filt.passthrough else filt.z.shape[0]
        fb, fa = (np.ones(1), np.ones(1)) if filt.passthrough else (filt.b, filt.a)
        o = 4 + 2 * (m + 1) + n
        B = self._B = np.zeros(o + 3 * n + m * n)
        B[:o] = np.concatenate([[n, m, 0.0, self._inv_ts], fb, fa, res])
        self._q_prev = B[o : o + n]
        self.meas = B[o + n : o + 3 * n]  # [q_meas; v_est]: one buffer, one write per sample
        self.q_meas = self.meas[:n]
        self.v_est = self.meas[n:]
        if not filt.passthrough:
            filt.z = B[o + 3 * n :].reshape(m, n)
        self._diff = np.zeros(n)
        self._noisy = np.zeros(n)
        self._draw = np.zeros(n)

        # First-order (or no) filter: the per-joint arithmetic runs on Python floats,
        # several times cheaper than numpy calls on vectors of a few elements. Higher
        # orders use the vector filter. Both give the same numbers.
        filt = self.filter
        self._scalar = filt.passthrough or filt.z.shape[0] == 1
        if self._scalar and not filt.passthrough:
            self._b0, self._b1, self._a1 = float(filt.b[0]), float(filt.b[1]), float(filt.a[1])
        self._qp_list = [0.0] * n
        self._z_list = [0.0] * n

    def reset(self, q: np.ndarray) -> None:
        """Start at rest at ``q``."""
        self._quantize(q, self._q_prev)
        self.q_meas[:] = self._q_prev
        self.v_est[:] = 0.0
        self.filter.reset(self.v_est)
        self._qp_list = self._q_prev.tolist()
        if not self.filter.passthrough:
            self._z_list = self.filter.z[0].tolist()

    def measure(self, q: np.ndarray) -> None:
        """Sample the encoders at ``q`` and update ``q_meas`` and ``v_est`` in place."""
        if self.config.angle_noise > 0:
            # sigma * N(0, 1) into a reused buffer: the numbers of rng.normal(0, sigma), no
            # array allocated per sample
            self.rng.standard_normal(out=self._draw)
            self._draw *= self.config.angle_noise
            np.add(q, self._draw, out=self._noisy)
            q = self._noisy
        if self._scalar:
            self._measure_scalar(q)
            return
        self._quantize(q, self.q_meas)
        np.subtract(self.q_meas, self._q_prev, out=self._diff)
        self._diff *= self._inv_ts
        self.filter.step(self._diff, self.v_est)
        self._q_prev[:] = self.q_meas

    def _quantize(self, q: np.ndarray, out: np.ndarray) -> None:
        """quantize(q, self.resolution, out) without allocating."""
        np.divide(q, self._res_safe, out=out)
        np.rint(out, out=out)
        out *= self._res_safe
        np.copyto(out, q, where=self._res_off)

    def _measure_scalar(self, q: np.ndarray) -> None:
        # one pass over the joints on Python floats (a comprehension per quantity costs
        # twice as much): quantise, difference, filter
        inv_ts = self._inv_ts
        qm, v = [], []
        if self.filter.passthrough:
            for x, p, res in zip(q.tolist(), self._qp_list, self._res_list):
                m = round(x / res) * res if res > 0 else x  # round half to even, as np.rint
                qm.append(m)
                v.append((m - p) * inv_ts)
        else:
            b0, b1, a1 = self._b0, self._b1, self._a1
            z = []
            for x, p, zi, res in zip(q.tolist(), self._qp_list, self._z_list, self._res_list):
                m = round(x / res) * res if res > 0 else x
                d = (m - p) * inv_ts
                y = b0 * d + zi
                qm.append(m)
                v.append(y)
                z.append(b1 * d - a1 * y)
            self._z_list = z
        self.meas[:] = qm + v
        self._qp_list = qm


def _poles(robot: Robot, ts: float) -> np.ndarray:
    return linearize(robot, robot.default_q0(), ts, find_equilibrium=True).poles()


def _substeps_for(robot: Robot, lam: float, ts: float, target: float) -> int:
    if not np.isfinite(lam) or lam * ts / target > 1e300:
        raise ConfigError(
            f"{robot.urdf_path.name}: the fastest pole of the linearised arm is {lam:g} rad/s, so no "
            "RK4 substep is small enough; check the stiffness, damping, armature and masses"
        )
    return max(1, int(np.ceil(lam * ts / target)))


def auto_substeps(robot: Robot, ts: float, target: float = RK4_TARGET, poles=None) -> int:
    """Fewest RK4 substeps with |lambda_max| * ts / substeps <= target (linearised at q0)."""
    lam = np.abs(_poles(robot, ts) if poles is None else poles).max()
    return _substeps_for(robot, lam, ts, target)


def rosenbrock_substeps(robot: Robot, ts: float, poles=None) -> int:
    """Fewest Rosenbrock substeps with |lambda| * ts / substeps <= ROSENBROCK_TARGET for every
    underdamped pole of the linearised arm (the method is A-stable: the overdamped poles,
    however fast, need no substep)."""
    p = _poles(robot, ts) if poles is None else np.asarray(poles)
    osc = np.abs(p[np.abs(p.imag) > 1e-9 * np.maximum(1.0, np.abs(p))])
    return _substeps_for(robot, float(osc.max()) if osc.size else 0.0, ts, ROSENBROCK_TARGET)


def plant_scheme(robot: Robot, ts: float, config: PlantConfig) -> tuple[str, int]:
    """(integrator, substeps) of ``config`` for ``robot``: "auto" and substeps = 0 resolved
    (see :class:`PlantConfig`)."""
    if config.integrator == "rk4" or (config.integrator == "auto" and config.substeps):
        return "rk4", config.substeps or auto_substeps(robot, ts)
    poles = _poles(robot, ts)
    if config.integrator == "auto":
        n_rk4 = auto_substeps(robot, ts, poles=poles)
        if n_rk4 < ROSENBROCK_FROM_SUBSTEPS:
            return "rk4", n_rk4
    return "rosenbrock", config.substeps or rosenbrock_substeps(robot, ts, poles)


class Plant:
    """The nonlinear arm, advanced one control period at a time.

    State: s = [q; q'] and the applied torque tau. Over a period the command u is held
    (ZOH); the first-order actuator lag tau' = (u - tau) / T is linear and independent of
    the arm, so it is solved exactly, tau(t) = u + (tau0 - u) exp(-t / T), and the
    integrator (``integrator``: "rk4" or "rosenbrock", see :class:`PlantConfig`) only
    integrates the mechanics, q'' = ABA(q, q', P tau - K (q - q_rest) - D q').
    """

    has_kernels = True  # its period runs in compiled kernels too (mbctl.compiled.plant_advance)

    def __init__(self, robot: Robot, config: PlantConfig, ts: float):
        import pinocchio as pin

        self._aba = pin.aba
        self.robot = robot
        self.model = robot.model
        self.data = robot.new_data()
        self.config = config
        self.ts = ts
        n = robot.n
        self.n = n
        self.integrator, self.substeps = plant_scheme(robot, ts, config)
        self.h = ts / self.substeps
        # RK4 work array: row i = [q_i | v_i | a_i] of stage i, so the stage derivative
        # k_i = [v_i; a_i] is one contiguous view and no stage copies its velocity. The
        # state s = [q; q'] is row 0's [q_0 | v_0] (stage 0 is the state itself).
        # Everything lives in one buffer, which the compiled kernels take as one argument
        # (mbctl.kernels: a kernel call costs about 0.1 us per argument):
        #   [header | W (4 x 3n) | f (n) | b (3 x n) | st (2n) | tau | u | constants].

        n_in = robot.n_in
        L = self._layout = plant_layout(n, n_in)
        self._B = np.zeros(L.size)
        self._W = self._B[L.W : L.W + 12 * n].reshape(4, 3 * n)
        self.s = self._W[0, : 2 * n]
        self.q = self.s[:n]  # views into the state
        self.v = self.s[n:]
        self.tau = self._B[L.tau : L.tau + n_in]  # torque the actuator applies [N m]
        self._limit = robot.effort_limit
        self._act = robot.actuated
        # generalised force f = c + P tau - [K D] s
        self._KD = np.hstack([robot.K, robot.D])
        self._c = robot.K @ robot.q_rest
        T = config.actuator_tau
        h = self.h
        self._decay = (np.exp(-0.5 * h / T), np.exp(-h / T)) if T > 0 else (0.0, 0.0)
        # RK4 work arrays (no allocation in step)
        self._f = self._B[L.f : L.f + n]
        self._b = self._B[L.b : L.b + 3 * n].reshape(3, n)  # c + P tau at t, t + h/2, t + h
        model = robot.model
        self._q_lo = np.array(model.lowerPositionLimit, float)
        self._q_hi = np.array(model.upperPositionLimit, float)
        # URDFs write lower = upper = 0 (or nothing) for "no limit": bound those joints'
        # travel about the spring rest instead, so a diverging loop is still caught.
        unset = ~(self._q_lo < self._q_hi) | ~np.isfinite(self._q_lo) | ~np.isfinite(self._q_hi)
        self._q_unset = unset
        self._q_lo[unset] = robot.q_rest[unset] - UNLIMITED_TRAVEL
        self._q_hi[unset] = robot.q_rest[unset] + UNLIMITED_TRAVEL
        self._v_max = DIVERGENCE_SPEED_FACTOR * np.array(model.velocityLimit, float)
        self._v_max[~((self._v_max > 0) & np.isfinite(self._v_max))] = UNLIMITED_SPEED
        self._q_lo_list, self._q_hi_list = self._q_lo.tolist(), self._q_hi.tolist()
        self._v_max_list = self._v_max.tolist()
        # bounds on the state s = [q; v], for the per-step test in one pass
        self._s_lo_list = self._q_lo_list + [-x for x in self._v_max_list]
        self._s_hi_list = self._q_hi_list + self._v_max_list
        self._limit_list = [float(x) for x in self._limit]
        self._act_list = [int(i) for i in robot.actuated]
        # the unactuated columns of b are c for good; the compiled kernels write the actuated ones
        self._b[...] = self._c
        self._c_act = [float(self._c[i]) for i in self._act_list]
        self._rk4_weights = np.array([1.0, 2.0, 2.0, 1.0]) * (self.h / 6.0)
        W = self._W
        # per stage: (state x_i, q_i, v_i, a_i, k_i = [v_i; a_i]); all views of W
        self._stages = tuple((W[i, : 2 * n], W[i, :n], W[i, n : 2 * n], W[i, 2 * n :], W[i, n:]) for i in range(4))
        # the numpy path: every stage one matrix product on Z (see _stage_maps)
        self._B[ONE] = 1.0
        self._Z = self._B[ONE : L.u + n_in]
        self._u = self._B[L.u : L.u + n_in]  # the clipped command [N m]
        # the RK4 stage maps are built on the first numpy step (the compiled loop and the
        # Rosenbrock method do not use them; a many-substep RK4 map is large)
        self._substeps = None
        self._RW = None
        if self.integrator == "rosenbrock":
            self._rosenbrock_init()
            self.step = self._rosenbrock_step  # the loops bind sim.step once

    def reset(self, q: np.ndarray, v: np.ndarray | None = None, tau: np.ndarray | None = None):
        self.q[:] = q
        self.v[:] = 0.0 if v is None else v
        self.tau[:] = 0.0 if tau is None else tau

    def _stage_maps(self) -> tuple:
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
        n, n_in, L = self.n, self.robot.n_in, self._layout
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
        P = eye[:, self._act_list]  # joint torque of the inputs
        T, h = self.config.actuator_tau, self.h

        def decay(t: float) -> float:  # e^{-t/T}; an ideal actuator applies u at once
            return float(np.exp(-t / T)) if T > 0 else 0.0

        def force(t: float, qi: np.ndarray, vi: np.ndarray) -> np.ndarray:
            e = decay(t)
            return self._c[:, None] * one + P @ ((1.0 - e) * u + e * tau0) - self.robot.K @ qi - self.robot.D @ vi

        Y = np.zeros((4, 3 * n))  # the stages' [q_i; v_i; f_i], read by pin.aba
        views = [(Y[i], Y[i, :n], Y[i, n : 2 * n], Y[i, 2 * n :], self._W[i, 2 * n :]) for i in range(4)]
        substeps = []
        for j in range(self.substeps):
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
        e = decay(self.substeps * h)
        substeps[-1] = (substeps[-1][0], np.vstack([substeps[-1][1], (1.0 - e) * u + e * tau0]))
        self._inc = np.zeros(2 * n + n_in)  # [s+ - s; tau(Ts)] of a substep
        self._ds, self._tau_next = self._inc[: 2 * n], self._inc[2 * n :]
        return tuple((stages, np.ascontiguousarray(Gs), self._inc[: len(Gs)]) for stages, Gs in substeps)

    def step(self, u_cmd: np.ndarray) -> None:
        """Advance one control period with the torque command ``u_cmd`` [N m] (ZOH): per RK4
        stage one matrix product and one ``pin.aba`` call (:meth:`_stage_maps`)."""
        if self._substeps is None:
            self._substeps = self._stage_maps()
        Z, dot, aba, model, data = self._Z, np.dot, self._aba, self.model, self.data
        # a handful of scalars: plain floats are cheaper than numpy's ufuncs
        self._u[:] = [min(max(x, -lim), lim) for x, lim in zip(u_cmd.tolist(), self._limit_list)]
        s, ds = self.s, self._ds
        for stages, Gs, out in self._substeps:
            for G, y, q, v, f, a in stages:
                dot(G, Z, out=y)
                a[:] = aba(model, data, q, v, f)
            dot(Gs, Z, out=out)
            s += ds
        self.tau[:] = self._tau_next
        self._check()

    # ------------------------------------------------------------------ Rosenbrock
    # Shampine's four-stage Rosenbrock method (L. F. Shampine, "Implementation of Rosenbrock
    # methods", ACM TOMS 8 (1982); the coefficients as in Numerical Recipes' ``stiff``):
    # order 4, A-stable, an embedded order-3 solution for the error estimate, three
    # evaluations of the dynamics and one Jacobian per step.
    _ROS = {"gam": 0.5, "a21": 2.0, "a31": 48 / 25, "a32": 6 / 25, "c21": -8.0, "c31": 372 / 25,
            "c32": 12 / 5, "c41": -112 / 125, "c42": -54 / 125, "c43": -2 / 5, "b1": 19 / 9,
            "b2": 0.5, "b3": 25 / 108, "b4": 125 / 108, "e1": 17 / 54, "e2": 7 / 36, "e4": 125 / 108,
            "c1x": 0.5, "c2x": -1.5, "c3x": 121 / 50, "c4x": 29 / 250, "a2x": 1.0, "a3x": 0.6}

    def _rosenbrock_init(self) -> None:
        """Work arrays of :meth:`_rosenbrock_step` (nothing is allocated per step)."""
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

    @property
    def error_estimate(self) -> float:
        """Rosenbrock: the largest embedded (order-3) error estimate of q over the last
        period [rad], an upper bound of the step's own error; 0 with RK4."""
        return float(self._RW[7]) if self._RW is not None else 0.0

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

    def _rosenbrock_step(self, u_cmd: np.ndarray) -> None:
        """Advance one control period with the torque command ``u_cmd`` [N m] (ZOH) by
        Shampine's Rosenbrock method (see :class:`PlantConfig`); keeps the largest embedded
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
            np.multiply(G[0], c["a21"], out=y)
            y += s
            a2 = aba(model, data, yq, yv, self._ros_force(yq, yv, e2, tau0, u))
            np.multiply(G[0], c["c21"] / h, out=r)
            rq += yv
            rv += a2
            np.multiply(dadt, h * c["c2x"], out=wq)
            rv += wq
            self._ros_solve(r, G[1])
            # stage 3
            np.multiply(G[0], c["a31"], out=y)
            np.multiply(G[1], c["a32"], out=w)
            y += w
            y += s
            a3 = aba(model, data, yq, yv, self._ros_force(yq, yv, e3, tau0, u))
            np.multiply(G[0], c["c31"] / h, out=r)
            np.multiply(G[1], (c["c32"] / h), out=w)
            r += w
            rq += yv
            rv += a3
            np.multiply(dadt, h * c["c3x"], out=wq)
            rv += wq
            self._ros_solve(r, G[2])
            # stage 4: the dynamics of stage 3 again
            np.multiply(G[0], c["c41"] / h, out=r)
            np.multiply(G[1], (c["c42"] / h), out=w)
            r += w
            np.multiply(G[2], (c["c43"] / h), out=w)
            r += w
            rq += yv
            rv += a3
            np.multiply(dadt, h * c["c4x"], out=wq)
            rv += wq
            self._ros_solve(r, G[3])
            # the step and its error estimate (order 4 against the embedded order 3)
            np.multiply(G[0], c["b1"], out=w)
            s += w
            np.multiply(G[1], c["b2"], out=w)
            s += w
            np.multiply(G[2], c["b3"], out=w)
            s += w
            np.multiply(G[3], c["b4"], out=w)
            s += w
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

    def _check(self) -> None:
        """The loop has diverged when the state is not finite, a joint leaves its URDF
        position limits, or it runs at more than 10x its URDF velocity limit. Where the URDF
        leaves a limit at zero, the bounds are UNLIMITED_TRAVEL about the spring rest and
        UNLIMITED_SPEED."""
        for si, lo, hi in zip(self.s.tolist(), self._s_lo_list, self._s_hi_list):
            if not lo <= si <= hi:  # NaN fails this test too
                break
        else:
            return
        q, v = self.q, self.v
        names = self.robot.joint_names
        bad = ~(np.isfinite(q) & (q >= self._q_lo) & (q <= self._q_hi))
        if bad.any():
            i = int(np.argmax(bad))
            unit = self.robot.unit(i, "q")  # rad, or m on a prismatic joint
            raise SimulationError(
                f"simulation diverged: joint {names[i]!r} at {q[i]:.4g} {unit} left "
                + ("mbctl's travel bound (the URDF gives no limits) " if self._q_unset[i] else "its limits ")
                + f"[{self._q_lo[i]:.4g}, {self._q_hi[i]:.4g}] {unit}", joint=names[i]
            )
        i = int(np.argmax(~(np.abs(v) <= self._v_max)))
        unit = self.robot.unit(i, "v")
        raise SimulationError(
            f"simulation diverged: joint {names[i]!r} at {v[i]:.4g} {unit}, over its "
            f"speed bound ({self._v_max[i]:g} {unit})", joint=names[i]
        )

    def energy(self) -> float:
        """Kinetic + spring + gravity potential energy [J]."""
        import pinocchio as pin

        T = pin.computeKineticEnergy(self.model, self.data, self.q, self.v)
        Vg = pin.computePotentialEnergy(self.model, self.data, self.q)
        dq = self.q - self.robot.q_rest
        return float(T + Vg + 0.5 * dq @ self.robot.K @ dq)

