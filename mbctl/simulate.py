"""Stage 8-9: the closed loop on the nonlinear plant, and its metrics.

At each control period k (t = k Ts): the encoders sample the plant, the controller
computes u(k) from what the sensors give, and the plant advances one period with u(k)
held (ZOH). The tracking error is e(k) = r(k) - y_true(k), on the true tip.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from mbctl import compiled
from mbctl.controllers import ControllerFailed, _exc_text, make_controller, plugin_of
from mbctl.errors import ConfigError, SimulationError
from mbctl.mpc import FALLBACK, QP_SOLVED, StepLog
from mbctl.plant import Plant, PlantConfig, SensorConfig, Sensors
from mbctl.plant_mujoco import MujocoPlant  # mujoco itself is imported only when used
from mbctl.robot import Robot
from mbctl.studyconfig import KERNELS

METRIC_KEYS = (
    "e_max_mm",
    "e_rms_mm",
    "tau_max_nm",
    "tau_rms_nm",
    "solve_us_median",
    "solve_us_p99",
    "fallbacks",
    "band_violations",
    "passive_swing_rad",
    "tip_vibration_mm",
)
NO_REST_WINDOW = 0.5  # [s]: the window of the rest metrics when the reference never rests
# "auto" compiles a run of at least this many RK4 substeps (20 s at Ts = 1 ms): importing
# numba and loading its cached kernels costs about 0.5 s, which the compiled loop (about
# 20 us a step faster) wins back only on long runs (see docs/performance.md).
AUTO_KERNEL_SUBSTEPS = 20_000


@dataclass
class RunResult:
    """Time series of one closed-loop run; arrays have one row per control step."""

    name: str
    t: np.ndarray  # [s]
    q: np.ndarray  # true joint angles [rad]
    v: np.ndarray  # true joint speeds [rad/s]
    q_meas: np.ndarray  # encoder angles [rad]
    v_est: np.ndarray  # estimated speeds [rad/s]
    r: np.ndarray  # reference [m]
    y: np.ndarray  # true outputs [m]
    y_meas: np.ndarray  # outputs from the encoder angles [m]
    u_cmd: np.ndarray  # commanded torque [N m]
    tau: np.ndarray  # applied torque (after the actuator) [N m]
    log: StepLog
    output_labels: tuple[str, ...]
    joint_names: tuple[str, ...]
    band: float | None = None
    metrics: dict = field(default_factory=dict)
    passive: tuple[int, ...] = ()  # indices of the passive joints in q

    def rest_window(self) -> slice:
        """The final rest: from the last change of the reference to the end, or the last
        NO_REST_WINDOW s when the reference never rests."""
        r = self.r
        moving = np.flatnonzero(np.any(np.abs(r - r[-1]) > 1e-12, axis=1))
        start = int(moving[-1]) + 1 if moving.size else 0
        if start >= r.shape[0] - 1:
            dt = self.t[1] - self.t[0] if self.t.size > 1 else 1.0
            start = max(0, r.shape[0] - int(round(NO_REST_WINDOW / dt)))
        return slice(start, r.shape[0])

    @property
    def e(self) -> np.ndarray:
        """Tracking error r - y [m]."""
        return self.r - self.y


def compute_metrics(res: RunResult) -> dict:
    """The summary numbers of one run (see ``METRIC_KEYS``), in mm, N m and us; None for
    each when the run has no step (a controller that failed before its first)."""
    if res.t.size == 0:
        return {**dict.fromkeys(METRIC_KEYS), "qp_solves": 0, "qp_iterations_mean": None, "rest_s": 0.0}
    e = res.e
    e_norm = np.linalg.norm(e, axis=1)  # Euclidean tip error for several outputs
    tau = res.tau
    log = res.log
    m = {
        "e_max_mm": float(np.max(np.abs(e_norm)) * 1e3),
        "e_rms_mm": float(np.sqrt(np.mean(e_norm**2)) * 1e3),
        "tau_max_nm": float(np.max(np.abs(tau))),
        "tau_rms_nm": float(np.sqrt(np.mean(tau**2))),
        "solve_us_median": float(np.median(log.solve_us)),
        "solve_us_p99": float(np.percentile(log.solve_us, 99)),
        "fallbacks": int(np.sum(log.status == FALLBACK)),
        "band_violations": None,
        "qp_solves": int(np.sum(log.status != 0)),
        "qp_iterations_mean": float(np.mean(log.iterations[log.status == QP_SOLVED]))
        if np.any(log.status == QP_SOLVED)
        else 0.0,
    }
    rest = res.rest_window()
    q_rest = res.q[rest][:, list(res.passive)]
    m["passive_swing_rad"] = float(np.max(np.ptp(q_rest, axis=0))) if q_rest.size else 0.0
    m["tip_vibration_mm"] = float(0.5 * np.max(np.ptp(e[rest], axis=0)) * 1e3) if e[rest].size else 0.0
    m["rest_s"] = float(res.t[-1] - res.t[rest][0]) if e[rest].size else 0.0
    if res.band is not None:
        m["band_violations"] = int(np.sum(np.any(np.abs(e) > res.band, axis=1)))
        m["band_active_steps"] = int(np.sum(log.band_active))
        m["band_slack_steps"] = int(np.sum(log.slack > 1e-9))
    if e.shape[1] > 1:
        for j, label in enumerate(res.output_labels):
            m[f"e_max_mm[{label}]"] = float(np.max(np.abs(e[:, j])) * 1e3)
            m[f"e_rms_mm[{label}]"] = float(np.sqrt(np.mean(e[:, j] ** 2)) * 1e3)
    return m


def run_closed_loop(
    ctrl,
    plant_robot: Robot,
    r: np.ndarray,
    ts: float,
    n_steps: int,
    q_init: np.ndarray,
    plant: PlantConfig = PlantConfig(),
    sensors: SensorConfig = SensorConfig(),
    progress=None,
    horizon_every: int = 0,
    kernels: str = "python",
) -> RunResult:
    """Run ``ctrl`` on the nonlinear plant for ``n_steps`` periods from rest at ``q_init``.

    r: reference samples r(k) [m], at least n_steps rows. progress: optional callable
    (steps_done) called every 100 steps. horizon_every: keep the controller's horizon
    every this many steps (0: none), for the recording. kernels: "python" (numpy),
    "numba" (:mod:`mbctl.kernels`) or "auto" (:func:`resolve_kernels`).
    """
    n, n_in = plant_robot.n, plant_robot.n_in
    sim = make_plant(plant_robot, plant, ts)
    sen = Sensors(sensors, ts, n, sensors.resolutions(plant_robot))
    sim.reset(q_init)
    sen.reset(sim.q)
    u0, _ = plant_robot.static_residual(q_init)
    sim.tau[:] = u0
    plugin = _plugin_of(ctrl)
    step = None
    if plugin is None:
        ctrl.reset(sen.q_meas, sen.v_est, u_prev=u0, n_steps=n_steps, horizon_every=horizon_every)
    else:  # a plugin runs sandboxed: whatever it does is its own outcome
        threads_before = set(threading.enumerate())
        _sandboxed(plugin, "reset", watched(plugin, "reset", ctrl.reset), sen.q_meas, sen.v_est, u_prev=u0,
                   n_steps=n_steps, horizon_every=horizon_every)
        step = guard_step(ctrl.step, n_in, plugin)

    X = np.empty((n_steps, 2 * n))  # true [q; v] per step
    M = np.empty((n_steps, 2 * n))  # measured [q_meas; v_est]
    U = np.empty((n_steps, n_in))
    T = np.empty((n_steps, n_in))
    compiled = resolve_kernels(kernels, n_steps * sim.substeps) == "numba" and plant.engine == "pinocchio"
    loop = run_steps_compiled if compiled else run_steps
    done, exc = loop(ctrl, sim, sen, n_steps, X, M, U, T, progress, step=step)
    if plugin is not None:  # threads it started and left running: mbctl does not wait for them at exit
        _PLUGIN_THREADS.extend(t for t in threading.enumerate()
                               if t not in threads_before and not t.daemon and t.is_alive())
    diverged = None
    if exc is not None:
        # The run ends here: keep what was simulated, and say how it ended.
        if isinstance(exc, ControllerFault):  # step k itself failed: its row was never written
            done -= 1
            diverged = {"status": "failed", "message": f"{exc} (at t = {done * ts:.3f} s)"}
        else:
            diverged = {"status": "diverged", "diverged_at_s": done * ts, "diverged_joint": exc.joint,
                        "message": f"{exc} at t = {done * ts:.3f} s"}
        n_steps = done
        X, M, U, T = (a[:n_steps] for a in (X, M, U, T))
        if plugin is None:
            ctrl.log = ctrl.log.truncated(n_steps)
        else:
            ctrl.log = _sandboxed(plugin, "log.truncated", lambda: ctrl.log.truncated(n_steps))
    Q, V = np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:])
    Qm, Ve = np.ascontiguousarray(M[:, :n]), np.ascontiguousarray(M[:, n:])
    y = plant_robot.outputs_along(Q)
    y_meas = plant_robot.outputs_along(Qm)
    # the output band of the run, if the controller has one (StepLog.band)
    band = ctrl.log.band if plugin is None else _sandboxed(plugin, "log.band", lambda: ctrl.log.band)
    res = RunResult(
        name=ctrl.name,
        t=np.arange(n_steps) * ts,
        q=Q,
        v=V,
        q_meas=Qm,
        v_est=Ve,
        r=np.asarray(r[:n_steps]),
        y=y,
        y_meas=y_meas,
        u_cmd=U,
        tau=T,
        log=ctrl.log,
        output_labels=plant_robot.output_labels,
        joint_names=plant_robot.joint_names,
        band=band,
        passive=tuple(int(i) for i in plant_robot.passive),
    )
    if plugin is None:
        res.metrics = {"status": "ok", "message": "", **compute_metrics(res)}
    else:
        res.metrics = {"status": "ok", "message": "", **_sandboxed(plugin, "log", compute_metrics, res)}
    if diverged is not None:
        res.metrics.update(diverged)
    return res


# ------------------------------------------------------------------------------ plugins, sandboxed
# A plugin's step (or reset) may take this long [s] before its run is failed; slow plugins
# run, with progress at least every PROGRESS_EVERY_S. A sweep sends its own value to the
# workers (step_limit).
PLUGIN_STEP_LIMIT_S = 10.0
PROGRESS_EVERY_S = 2.0
# a step that ignores the stop (blocked outside Python) for this long after its limit is
# abandoned by a sweep's worker (stuck_call) [s]
STUCK_GRACE_S = 2.0

_LIMIT = threading.local()  # this thread's step limit, when a sweep's task sets one


def step_limit() -> float:
    """The time a plugin's step may take in this thread [s]: PLUGIN_STEP_LIMIT_S, or what
    :func:`limited` set (a sweep's task: the value of the process that started the sweep)."""
    return getattr(_LIMIT, "value", None) or PLUGIN_STEP_LIMIT_S


@contextlib.contextmanager
def limited(seconds: float):
    """Plugin steps in this thread may take ``seconds`` while the block runs."""
    previous = getattr(_LIMIT, "value", None)
    _LIMIT.value = seconds
    try:
        yield
    finally:
        _LIMIT.value = previous


def _raise_in(ident: int, exc_type) -> None:
    """Raise ``exc_type`` in thread ``ident`` at its next Python instruction (None: take
    back one that is still pending)."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(ident),
                                               ctypes.py_object(exc_type) if exc_type else None)


class _Slot:
    """One thread's plugin call under watch: ``what`` (a step's index, or "reset") until
    ``deadline``."""

    __slots__ = ("ident", "plugin", "what", "limit", "deadline", "fired", "next_fire")

    def __init__(self, ident: int, plugin: str):
        self.ident, self.plugin, self.what, self.limit = ident, plugin, "", 0.0
        self.deadline, self.fired, self.next_fire = math.inf, 0.0, 0.0

    def arm(self, what, limit: float) -> None:
        self.what, self.limit, self.fired, self.next_fire = what, limit, 0.0, 0.0
        self.deadline = time.monotonic() + limit

    def disarm(self) -> bool:
        """Whether the stop had been raised into the thread (none is pending after this)."""
        with _WATCHDOG.lock:  # the watchdog fires under this lock
            self.deadline = math.inf
            fired = bool(self.fired)
            if fired:
                self.fired = 0.0
                _raise_in(self.ident, None)
        return fired


class _Watchdog:
    """One daemon thread per process, started by the first plugin that runs outside the
    main thread (a Dask worker's thread has no SIGALRM): a plugin call past its deadline
    gets :class:`_StepTimeout` raised into its thread, again every second while it
    catches it."""

    POLL_S = 0.05

    def __init__(self):
        self.lock = threading.Lock()
        self.slots: dict = {}  # thread ident -> _Slot
        self._thread = None

    def slot(self, plugin: str) -> _Slot:
        ident = threading.get_ident()
        with self.lock:
            slot = self.slots[ident] = _Slot(ident, plugin)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="mbctl-plugin-watchdog", daemon=True)
                self._thread.start()
        return slot

    def stuck(self, ident: int):
        """(the plugin, what it is doing, its limit [s], seconds past the deadline) of
        thread ``ident``'s plugin call past its deadline, or None."""
        slot = self.slots.get(ident)
        if slot is None or slot.deadline == math.inf:
            return None
        late = time.monotonic() - slot.deadline
        what = f"step {slot.what}" if isinstance(slot.what, int) else slot.what
        return (slot.plugin, what, slot.limit, late) if late > 0 else None

    def _run(self) -> None:
        while True:
            time.sleep(self.POLL_S)
            now = time.monotonic()
            with self.lock:
                alive = {t.ident for t in threading.enumerate()}
                for ident in [i for i in self.slots if i not in alive]:
                    del self.slots[ident]
                for slot in self.slots.values():
                    if now >= slot.deadline and now >= slot.next_fire:
                        slot.fired = slot.fired or now
                        slot.next_fire = now + 1.0
                        _raise_in(slot.ident, _StepTimeout)


_WATCHDOG = _Watchdog()


def stuck_call(ident: int, grace_s: float | None = None):
    """Why thread ``ident`` is to be given up: a plugin call that has ignored the stop
    for ``grace_s`` (STUCK_GRACE_S) past its limit (blocked outside Python: a sleep, a
    lock, a C library), as one line naming the plugin; else None."""
    state = _WATCHDOG.stuck(ident)
    grace = STUCK_GRACE_S if grace_s is None else grace_s
    if state is None or state[3] < grace:
        return None
    plugin, what, limit, late = state
    return (f"{plugin}: {what} did not return within {limit:g} s, the time a step may take "
            f"(mbctl.simulate.PLUGIN_STEP_LIMIT_S), and ignored the stop for {late:.0f} s more "
            "(blocked outside Python)")


class ControllerFault(SimulationError):
    """A plugin controller's step broke its contract (raised, returned None, the wrong
    shape, NaN or infinity, or took longer than PLUGIN_STEP_LIMIT_S): the run of that
    controller ends as ``status = "failed"``, with the plugin named."""


def _plugin_of(ctrl) -> str | None:
    name = getattr(ctrl, "name", None)
    return plugin_of(name) if isinstance(name, str) else None


def _sandboxed(plugin: str, what: str, call, *args, **kwargs):
    """``call(*args, **kwargs)``; anything it raises but Ctrl-C is that plugin's failure."""
    sigints = _count_sigints()
    seen = sigints[0] if sigints is not None else -1
    try:
        return call(*args, **kwargs)
    except ControllerFailed:
        raise
    except KeyboardInterrupt:
        if sigints is None or sigints[0] != seen:  # the user's Ctrl-C
            raise
        raise ControllerFailed(f"{plugin}: {what} raised KeyboardInterrupt (no Ctrl-C came: the plugin's "
                               "own)") from None
    except BaseException as exc:  # noqa: BLE001 - SystemExit too: a plugin cannot end mbctl
        raise ControllerFailed(f"{plugin}: {what} raised {_exc_text(exc)}") from None


def watched(plugin: str, what: str, call):
    """``call`` (a plugin's reset or factory) under the step limit, stopped as a step is:
    its failure then says ``what`` did not return in time (also when the plugin's caller,
    make_controller, turned the stop into its own failure)."""
    def watched(*args, **kwargs):
        limit = step_limit()
        alarm = _step_alarm(limit)  # the main thread's real-time alarm, else the watchdog
        slot = None if alarm is not None else _WATCHDOG.slot(plugin)
        fired = False
        try:
            if alarm is not None:
                with alarm:
                    return call(*args, **kwargs)
            try:
                slot.arm(what, limit)
                return call(*args, **kwargs)
            finally:
                fired = slot.disarm()
        except (_StepTimeout, ControllerFailed) as exc:
            if slot is not None:
                fired = slot.disarm() or fired
            if isinstance(exc, ControllerFailed) and not (fired or (alarm is not None and alarm.fired)):
                raise
            raise ControllerFailed(f"{plugin}: {what} did not return within {limit:g} s, the time a step "
                                   "may take (mbctl.simulate.PLUGIN_STEP_LIMIT_S)") from None

    return watched


def build_controller(name: str, ctx):
    """:func:`mbctl.controllers.make_controller`, a plugin's factory under the step limit
    (:func:`watched`): one that never returns is that controller's failure."""
    plugin = plugin_of(name)
    return (watched(plugin, "its factory", make_controller) if plugin else make_controller)(name, ctx)


def guard_step(step, n_in: int, plugin: str, limit_s: float | None = None):
    """``step`` (a plugin's) wrapped so that a broken contract is a :class:`ControllerFault`
    naming ``plugin``: an exception, None, a command that is not ``n_in`` finite numbers,
    or a step longer than ``limit_s`` [s] (:func:`step_limit`). Returns a float array of
    shape (n_in,). Built-in controllers are not wrapped (no cost in their loop).

    A step that does not return within the limit is stopped: in the main thread by a
    real-time alarm (SIGALRM), in any other thread (a Dask worker's) by the
    :class:`_Watchdog`, which raises the stop into the step's thread; a step blocked
    outside Python, which neither can stop, is left to :func:`stuck_call` (a sweep's
    worker abandons its thread and is restarted, see :func:`mbctl.sweep.run_cases`)."""
    import time as _time

    limit = step_limit() if limit_s is None else limit_s
    clock = _time.perf_counter
    alarm = _step_alarm(limit)  # in the main thread: a step that never returns is stopped too
    slot = None if alarm is not None else _WATCHDOG.slot(plugin)  # any other thread
    sigints = _count_sigints()  # a Ctrl-C is the user's; a KeyboardInterrupt raised by the step is its own

    views = [None, None, None, None]  # the sensors' buffers and read-only views of them

    def read_only(q_meas, v_est):
        """The step sees the sensors' values, not their buffers (a write is its error)."""
        if views[0] is not q_meas or views[1] is not v_est:
            views[:] = [q_meas, v_est, *(_frozen(a) for a in (q_meas, v_est))]
        return views[2], views[3]

    def guarded(k, q_meas, v_est):
        t0 = clock()
        seen = sigints[0] if sigints is not None else -1
        q_meas, v_est = read_only(q_meas, v_est)
        try:
            if alarm is not None:
                with alarm:
                    u = step(k, q_meas, v_est)
            else:
                try:
                    slot.arm(k, limit)  # the step index: no text made per step
                    u = step(k, q_meas, v_est)
                finally:
                    slot.disarm()
        except KeyboardInterrupt:
            if sigints is None or sigints[0] != seen:  # a real Ctrl-C came during the step
                raise
            raise ControllerFault(f"{plugin}: step {k} raised KeyboardInterrupt (no Ctrl-C came: the plugin's "
                                  "own)") from None
        except _StepTimeout:
            if slot is not None:
                slot.disarm()  # (the stop may have come in the first disarm)
            raise ControllerFault(f"{plugin}: step {k} did not return within {limit:g} s, the time a step may "
                                  "take (mbctl.simulate.PLUGIN_STEP_LIMIT_S)") from None
        except BaseException as exc:  # noqa: BLE001
            raise ControllerFault(f"{plugin}: step {k} raised {_exc_text(exc)}") from None
        took = clock() - t0
        if took > limit:
            raise ControllerFault(f"{plugin}: step {k} took {took:.1f} s, more than the "
                                  f"{limit:g} s a step may take (mbctl.simulate.PLUGIN_STEP_LIMIT_S)")
        if u is None:
            raise ControllerFault(f"{plugin}: step {k} returned None; expected {n_in} torques [N m]")
        try:
            a = np.asarray(u)
        except (TypeError, ValueError):
            a = np.empty(0, object)
        if a.dtype.kind not in "iuf":  # text, complex, booleans, objects: not a torque
            raise ControllerFault(f"{plugin}: step {k} returned a {type(u).__name__}"
                                  + (f" of dtype {a.dtype}" if a.dtype.kind != "O" else "")
                                  + f"; expected {n_in} real torques (N m, or N on a prismatic joint)")
        a = a.astype(float, copy=False)
        if a.shape != (n_in,):
            raise ControllerFault(f"{plugin}: step {k} returned shape {a.shape}; expected ({n_in},), "
                                  f"one torque per input")
        if not np.isfinite(a).all():
            raise ControllerFault(f"{plugin}: step {k} returned {a.tolist()}; expected finite torques")
        return a

    return guarded


def _frozen(a):
    """A read-only view of array ``a`` (anything else as it is)."""
    if not isinstance(a, np.ndarray):
        return a
    view = a.view()
    view.flags.writeable = False
    return view


class _StepTimeout(BaseException):
    """Raised into a plugin's step by SIGALRM (a BaseException: a plugin's ``except
    Exception`` does not swallow it)."""


class _Alarm:
    """``with alarm:`` arms SIGALRM for ``limit`` s (a one-shot real-time timer), and
    disarms it on the way out; the handler raises :class:`_StepTimeout`."""

    def __init__(self, limit: float):
        import signal

        self.limit, self._signal = limit, signal
        self._previous = None
        self.fired = False

    def _fire(self, signum, frame):
        self.fired = True
        raise _StepTimeout

    def __enter__(self):
        s = self._signal
        self._previous = s.signal(s.SIGALRM, self._fire)
        s.setitimer(s.ITIMER_REAL, self.limit)

    def __exit__(self, *exc):
        s = self._signal
        s.setitimer(s.ITIMER_REAL, 0)
        s.signal(s.SIGALRM, self._previous if self._previous is not None else s.SIG_DFL)
        return False


def _step_alarm(limit: float):
    """An :class:`_Alarm` where one can work (the main thread of a POSIX process, no other
    timer armed), else None (the limit is then checked when the step returns)."""
    import signal
    import threading

    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        return None
    if signal.getitimer(signal.ITIMER_REAL)[0] > 0 or signal.getsignal(signal.SIGALRM) not in (
            signal.SIG_DFL, signal.SIG_IGN, None):
        return None  # someone else's timer: left alone
    return _Alarm(limit)


_SIGINTS = [0]  # Ctrl-Cs this process has received (counted once a plugin runs in the main thread)


def _counted_sigint(signum, frame):
    _SIGINTS[0] += 1
    import signal

    signal.default_int_handler(signum, frame)  # raises KeyboardInterrupt, as Python's own does


def _count_sigints() -> list | None:
    """[n]: the SIGINTs received so far, counted by a handler that then does what Python's
    default one does. Installed in the main thread over the default handler only (None
    when another handler is there: every KeyboardInterrupt is then taken as a Ctrl-C).
    Outside the main thread no Ctrl-C reaches the step, so a KeyboardInterrupt there is
    the plugin's own."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        return _SIGINTS
    handler = signal.getsignal(signal.SIGINT)
    if handler is signal.default_int_handler:
        signal.signal(signal.SIGINT, _counted_sigint)
    elif handler is not _counted_sigint:
        return None
    return _SIGINTS


_PLUGIN_THREADS: list = []  # threads that plugin controllers started and left running (non-daemon)


def plugin_threads() -> list:
    """The non-daemon threads that plugin controllers started and that still run: a
    process waits for them at exit (mbctl's command line does not: mbctl.cli.main)."""
    return [t for t in _PLUGIN_THREADS if t.is_alive()]


_redirect_lock = threading.Lock()
_redirect_depth = 0
_redirect_saved: int | None = None


def _flush_c_stdio() -> None:
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def stdout_to_stderr():
    """Point file descriptor 1 (and sys.stdout) at 2 while the block runs (thread-safe,
    nestable): what a plugin or a C library prints never reaches mbctl's stdout (a
    table, --json). A sweep's case runs in it, and a study's plugin controller."""
    global _redirect_depth, _redirect_saved
    with _redirect_lock:
        if _redirect_depth == 0:
            try:
                sys.stdout.flush()
                _redirect_saved = os.dup(1)
                os.dup2(2, 1)
            except (OSError, ValueError, AttributeError):  # no real fds: nothing to guard
                _redirect_saved = None
        _redirect_depth += 1
    try:
        yield
    finally:
        with _redirect_lock:
            _redirect_depth -= 1
            if _redirect_depth == 0 and _redirect_saved is not None:
                with contextlib.suppress(OSError, ValueError, AttributeError):
                    sys.stdout.flush()
                _flush_c_stdio()  # C's buffered printf output leaves while fd 1 is still fd 2
                os.dup2(_redirect_saved, 1)
                os.close(_redirect_saved)
                _redirect_saved = None


def failed_run(name: str, message: str, robot: Robot, r: np.ndarray, ts: float) -> RunResult:
    """The outcome of a controller that failed before its first step: no time series,
    ``status = "failed"`` and why."""
    n, n_in = robot.n, robot.n_in
    empty = np.empty
    res = RunResult(
        name=name, t=empty(0), q=empty((0, n)), v=empty((0, n)), q_meas=empty((0, n)), v_est=empty((0, n)),
        r=np.asarray(r[:0]), y=empty((0, robot.n_out)), y_meas=empty((0, robot.n_out)), u_cmd=empty((0, n_in)),
        tau=empty((0, n_in)), log=StepLog.empty(0), output_labels=robot.output_labels,
        joint_names=robot.joint_names, passive=tuple(int(i) for i in robot.passive),
    )
    res.metrics = {"status": "failed", "message": message, **compute_metrics(res)}
    return res


def run_steps(ctrl, sim: Plant, sen: Sensors, n_steps: int, X, M, U, T, progress=None, every: int = 100,
              step=None):
    """The closed loop itself, steps k = 0 .. n_steps - 1: sample the sensors, step the
    controller, record, advance the plant. Row k of X gets the plant's [q; v] at k, of M
    the sensors' [q_meas; v_est], of U the command and of T the applied torque.

    Returns (steps done, None), or (k + 1, the SimulationError) when the plant diverged in
    step k. ``progress(steps_done)`` is called every ``every`` steps. Nothing is allocated
    per step here (the work is in the three calls, on preallocated buffers). ``step``
    replaces ``ctrl.step`` (a plugin's, guarded: :func:`guard_step`)."""
    measure, step, advance = sen.measure, step or ctrl.step, sim.step
    q, s, tau, q_meas, v_est, meas = sim.q, sim.s, sim.tau, sen.q_meas, sen.v_est, sen.meas

    def run(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            try:
                measure(q)
                u = step(k, q_meas, v_est)
                X[k] = s
                M[k] = meas
                U[k] = u
                T[k] = tau
                advance(u)
            except SimulationError as exc:
                exc.step = k
                raise

    return _in_chunks(run, n_steps, progress, every)


def run_steps_compiled(ctrl, sim: Plant, sen: Sensors, n_steps: int, X, M, U, T, progress=None,
                       every: int = 100, step=None):
    """:func:`run_steps` with the sensors, the plant and (an MPC controller's step) the
    controller in compiled kernels (:mod:`mbctl.compiled`); the same contract. The rows of
    X, M, U and T are written by the kernels. step: the controller's step to run (default
    :func:`mbctl.compiled.controller_step`)."""
    measure, advance = compiled.sensors_measure(sen), compiled.plant_advance(sim)
    if step is None:
        step = compiled.controller_step(ctrl)
    q, s, q_meas, v_est = sim.q, sim.s, sen.q_meas, sen.v_est

    def run(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            try:
                measure(q, s, X, M, k)
                advance(step(k, q_meas, v_est), U, T, k)
            except SimulationError as exc:
                exc.step = k
                raise

    return _in_chunks(run, n_steps, progress, every)


CHUNK_S = 0.25  # a chunk of the loop between progress reports takes about this long at most [s]


def _in_chunks(run, n_steps: int, progress, every: int):
    """``run(k0, k1)`` over chunks of at most ``every`` steps (the progress test stays out
    of the inner loop); (steps done, None), or (k + 1, the SimulationError of step k).

    With ``progress``, chunks start at one step and double up to ``every`` while they take
    less than CHUNK_S, and shrink when they take longer: a controller of 1 s a step
    reports every step, a fast one every ``every`` steps (one clock read per chunk)."""
    import time as _time

    k = 0
    size = 1 if progress is not None else every
    try:
        while k < n_steps:
            stop = min(n_steps, k + size)
            t0 = _time.perf_counter()
            run(k, stop)
            took = _time.perf_counter() - t0
            k = stop
            if progress is not None:
                progress(k)
                if took > CHUNK_S:
                    size = max(1, int(size * CHUNK_S / took))
                elif took < CHUNK_S / 4 and size < every:
                    size = min(every, 2 * size)
    except SimulationError as exc:
        return exc.step + 1, exc
    return n_steps, None


def numba_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def resolve_kernels(kernels: str, substeps: int) -> str:
    """"python" or "numba" for a run of ``substeps`` RK4 substeps: "auto" is numba when it
    is installed and the run has at least AUTO_KERNEL_SUBSTEPS substeps."""
    if kernels not in KERNELS:
        raise ConfigError(f"study.kernels = {kernels!r}; expected one of {', '.join(KERNELS)}")
    if kernels == "numba" and not numba_available():
        raise ConfigError("study.kernels = 'numba', but numba is not installed (pip install numba); "
                          "use 'auto' or 'python'")
    if kernels == "auto":
        return "numba" if substeps >= AUTO_KERNEL_SUBSTEPS and numba_available() else "python"
    return kernels


def any_diverged(results: dict) -> bool:
    """True if any run of ``results`` (name -> RunResult) ended in divergence."""
    return any(res.metrics.get("status") != "ok" for res in results.values())


def make_plant(robot: Robot, config: PlantConfig, ts: float) -> Plant:
    """The simulated arm of ``config.engine``: :class:`Plant` (Pinocchio) or
    :class:`mbctl.plant_mujoco.MujocoPlant` (the same interface)."""
    if config.engine == "mujoco":
        return MujocoPlant(robot, config, ts)
    return Plant(robot, config, ts)
