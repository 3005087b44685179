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
from mbctl.integrators import RK4, Rosenbrock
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
        # the numpy path: every stage one matrix product on Z (see mbctl.integrators.RK4.stage_maps)
        self._B[ONE] = 1.0
        self._Z = self._B[ONE : L.u + n_in]
        self._u = self._B[L.u : L.u + n_in]  # the clipped command [N m]
        if self.integrator == "rosenbrock":
            self.scheme = Rosenbrock(self)  # the state moves into its buffer
            if type(self).step is Plant.step:  # (a subclass's own step stays: MujocoPlant)
                self.step = self.scheme.step  # the loops bind sim.step once
        else:
            self.scheme = RK4(self)

    def reset(self, q: np.ndarray, v: np.ndarray | None = None, tau: np.ndarray | None = None):
        self.q[:] = q
        self.v[:] = 0.0 if v is None else v
        self.tau[:] = 0.0 if tau is None else tau

    def step(self, u_cmd: np.ndarray) -> None:
        """Advance one control period with the torque command ``u_cmd`` [N m] (ZOH), by the
        plant's integrator (:mod:`mbctl.integrators`)."""
        self.scheme.step(u_cmd)

    @property
    def error_estimate(self) -> float:
        """Rosenbrock: the largest embedded (order-3) error estimate of q over the last
        period [rad], an upper bound of the step's own error; 0 with RK4."""
        return self.scheme.error_estimate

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

