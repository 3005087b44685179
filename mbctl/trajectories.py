"""Planned reference trajectories r(t) for the outputs, with their exact derivatives.

Each kind is registered by name and built from a TOML table (``[reference]`` of a study).
``sample(t)`` returns position, speed and acceleration, each of shape (len(t), n_out),
in metres and seconds.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, fields

import numpy as np

from mbctl import schema
from mbctl._util import Registry
from mbctl.errors import ConfigError

# Built in below; plugins through the entry-point group "mbctl.trajectories" (a
# Trajectory subclass, a frozen dataclass, or a module that registers one on import).
TRAJECTORIES = Registry("trajectory kind", "mbctl.trajectories", attribute="kind")
register_trajectory = TRAJECTORIES.register


def _vec(name: str, value) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise ConfigError(f"reference.{name} = {value!r}; expected a number or a list of numbers [m]")
    return arr


def quintic_blend(tau: np.ndarray):
    """s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1], with s' and s'' (rest to rest)."""
    t = np.clip(tau, 0.0, 1.0)
    s = t**3 * (10 - 15 * t + 6 * t**2)
    ds = 30 * t**2 * (1 - t) ** 2
    dds = 60 * t * (1 - t) * (1 - 2 * t)
    inside = (tau >= 0) & (tau <= 1)
    return s, ds * inside, dds * inside


class Trajectory(ABC):
    """A planned trajectory of the n_out outputs."""

    kind: str = ""

    @property
    @abstractmethod
    def n_out(self) -> int: ...

    @property
    @abstractmethod
    def duration(self) -> float:
        """Length of the plan [s]; after it the reference rests at its last value."""

    @abstractmethod
    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p [m], s [m/s], a [m/s^2]) at times ``t`` [s], each (len(t), n_out)."""

    @classmethod
    def from_table(cls, table: dict) -> "Trajectory":
        spec = schema.schema_of(cls)
        unknown = [key for key in table if key not in spec]
        if unknown:
            raise ConfigError(
                f"unknown key reference.{unknown[0]} for kind {cls.kind!r}; expected one of "
                f"{', '.join(sorted(spec))}"
            )
        values = schema.check_table(table, spec, "reference.")
        try:
            traj = cls(**values)
            traj.sample(np.zeros(1))  # shapes and types are checked by one evaluation
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:
            values = ", ".join(f"{k} = {v!r}" for k, v in table.items())
            raise ConfigError(
                f"[reference] kind {cls.kind!r} with {values or 'its defaults'}: {exc}; "
                "expected numbers [m, s] or lists of them, one per output"
            ) from None
        return traj


@register_trajectory("quintic")
@dataclass(frozen=True)
@schema.bounded("reference", move_time=schema.above(0.0, unit="s"), rest_time=schema.at_least(0.0, unit="s"),
                delay=schema.at_least(0.0, unit="s"))
class Quintic(Trajectory):
    """The paper's pick-and-place: a 5th-degree polynomial from ``start`` to ``stop`` [m]
    in ``move_time`` [s], after ``delay`` [s] at rest, then ``rest_time`` [s] at rest.

    start, stop: the outputs at the start and the end of the move [m]; a number, or a
        list with one value per output.
    move_time: duration of the move [s], > 0.
    rest_time: rest at ``stop`` after the move [s], >= 0.
    delay: rest at ``start`` before the move [s], >= 0.
    """

    start: float | list = -0.137
    stop: float | list = 0.137
    move_time: float = 2.0
    rest_time: float = 0.5
    delay: float = 0.0

    def __post_init__(self):
        a, b = _vec("start", self.start), _vec("stop", self.stop)
        if a.shape != b.shape:
            raise ConfigError("reference.start and reference.stop must have the same length")

    @property
    def n_out(self) -> int:
        return _vec("start", self.start).size

    @property
    def duration(self) -> float:
        return self.delay + self.move_time + self.rest_time

    def sample(self, t):
        t = np.asarray(t, float)
        a, b = _vec("start", self.start), _vec("stop", self.stop)
        s, ds, dds = quintic_blend((t - self.delay) / self.move_time)
        d = b - a
        T = self.move_time
        return a + s[:, None] * d, (ds / T)[:, None] * d, (dds / T**2)[:, None] * d


@register_trajectory("pick_place")
@dataclass(frozen=True)
@schema.bounded("reference", move_time=schema.above(0.0, unit="s"), rest_time=schema.at_least(0.0, unit="s"))
class PickPlace(Trajectory):
    """Several pick-and-place moves through ``waypoints`` (a list of positions [m], or of
    lists for several outputs), each a quintic of ``move_time`` [s] followed by
    ``rest_time`` [s] at rest. The default goes there and back.

    waypoints: the positions visited in turn [m], at least two; numbers for one output,
        or lists of equal length (one value per output).
    move_time: duration of each move [s], > 0.
    rest_time: rest after each move [s], >= 0.
    """

    waypoints: list = (-0.137, 0.137, -0.137)
    move_time: float = 1.5
    rest_time: float = 0.5

    def __post_init__(self):
        w = self._points()
        if w.shape[0] < 2:
            raise ConfigError("reference.waypoints needs at least two points")

    def _points(self) -> np.ndarray:
        w = np.asarray(self.waypoints, float)
        if w.ndim == 1:
            w = w[:, None]
        if w.ndim != 2 or not np.all(np.isfinite(w)):
            raise ConfigError(f"reference.waypoints = {self.waypoints!r}; expected a list of positions [m]")
        return w

    @property
    def n_out(self) -> int:
        return self._points().shape[1]

    @property
    def duration(self) -> float:
        return (self._points().shape[0] - 1) * (self.move_time + self.rest_time)

    def sample(self, t):
        t = np.asarray(t, float)
        w = self._points()
        seg = self.move_time + self.rest_time
        p = np.repeat(w[:1], t.size, axis=0)
        v = np.zeros_like(p)
        acc = np.zeros_like(p)
        T = self.move_time
        for i in range(w.shape[0] - 1):
            s, ds, dds = quintic_blend((t - i * seg) / T)
            d = w[i + 1] - w[i]
            p += s[:, None] * d
            v += (ds / T)[:, None] * d
            acc += (dds / T**2)[:, None] * d
        return p, v, acc


@register_trajectory("sine")
@dataclass(frozen=True)
@schema.bounded("reference", period=schema.above(0.0, unit="s"), cycles=schema.above(0.0),
                rest_time=schema.at_least(0.0, unit="s"))
class Sine(Trajectory):
    """A smooth periodic motion: p = center - amplitude cos(2 pi t / period + phase) [m]
    for ``cycles`` periods, then ``rest_time`` [s] holding the last value. With several
    outputs, ``phase`` [rad] may differ per output (a circle: phases 0 and pi/2).

    center: mid-point of the motion [m]; a number or one per output.
    amplitude: half the peak-to-peak motion [m]; a number or one per output.
    period: duration of one cycle [s], > 0.
    cycles: number of cycles [-], > 0 (need not be whole).
    phase: phase offset [rad]; a number or one per output.
    rest_time: rest after the last cycle, holding the last value [s], >= 0.
    """

    center: float | list = 0.0
    amplitude: float | list = 0.1
    period: float = 1.0
    cycles: float = 2.0
    phase: float | list = 0.0
    rest_time: float = 0.0

    def __post_init__(self):
        sizes = {_vec(k, getattr(self, k)).size for k in ("center", "amplitude", "phase")}
        if len(sizes - {1}) > 1:
            raise ConfigError("reference.center, amplitude and phase must have matching lengths")

    @property
    def n_out(self) -> int:
        return max(_vec(k, getattr(self, k)).size for k in ("center", "amplitude", "phase"))

    @property
    def duration(self) -> float:
        return self.cycles * self.period + self.rest_time

    def sample(self, t):
        t = np.asarray(t, float)
        c, A, ph = (_vec(k, getattr(self, k)) for k in ("center", "amplitude", "phase"))
        w = 2 * np.pi / self.period
        tt = np.minimum(t, self.cycles * self.period)[:, None]
        moving = (t <= self.cycles * self.period)[:, None]
        arg = w * tt + ph
        p = c - A * np.cos(arg)
        return p, moving * (A * w * np.sin(arg)), moving * (A * w**2 * np.cos(arg))


def make_trajectory(table: dict | None) -> Trajectory:
    """Build a trajectory from a ``[reference]`` table; ``kind`` defaults to "quintic"."""
    table = dict(table or {})
    kind = table.pop("kind", "quintic")
    if not isinstance(kind, str) or kind not in TRAJECTORIES:
        raise ConfigError(TRAJECTORIES.unknown(
            kind, f"reference.kind = {kind!r} is unknown; expected one of {', '.join(TRAJECTORIES.names())}"))
    return TRAJECTORIES[kind].from_table(table)
