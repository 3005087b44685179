"""One input schema for every table a user writes: the study sections, ``[study]``,
``[reference]`` and the robot sidecar.

A schema maps each allowed key to a :class:`Kind`, which checks the value's type and that
every number is finite (TOML accepts ``nan`` and ``inf``; no mbctl value means either).
:func:`check_table` rejects unknown keys and missing required keys, and converts the values
(an integer is accepted where a float is expected). :func:`schema_of` derives the schema
of a frozen config dataclass from its field annotations, so the dataclass stays the one
place that declares its keys.

Ranges are declared once per key, beside the dataclass: ``@bounded("mpc", Np=at_least(1),
output=("kinematic", "linear"), ...)`` under ``@dataclass`` gives each key a
:class:`Range` (or a tuple of admissible values), which the schema checks, from a TOML
table and from Python alike (the decorator's ``__post_init__`` checks every field's type
and range, then runs the class's own ``__post_init__``, which keeps only the checks that
tie several keys together). ``docs/study-reference.md`` prints each key's range.

Every failure is one error of the caller's class (:class:`ConfigError` by default) whose
message names the key and says what is expected.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from mbctl.errors import ConfigError


@dataclass(frozen=True)
class Range:
    """The admissible numbers of a key (every number of a list): ``lo`` and ``hi`` (None: no
    bound), each inclusive unless ``lo_open``/``hi_open``; ``also``: values admitted
    outside them (erd.ns = 0); ``unit``: shown after the value in a message."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    also: tuple = ()
    unit: str = ""
    noun: str = ""  # how a message names the value ("weights"); default the kind's

    def admits(self, v) -> bool:
        if v in self.also:
            return True
        if self.lo is not None and not (v > self.lo if self.lo_open else v >= self.lo):
            return False
        if self.hi is not None and not (v < self.hi if self.hi_open else v <= self.hi):
            return False
        return True

    def text(self) -> str:
        """">= 0", "> 0", "between 1 and 4", ">= 2, or 0"."""
        if self.lo is not None and self.hi is not None and not (self.lo_open or self.hi_open):
            out = f"between {self.lo:g} and {self.hi:g}"
        else:
            parts = []
            if self.lo is not None:
                parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
            if self.hi is not None:
                parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
            out = " and ".join(parts)
        if self.also:
            out += ", or " + " or ".join(f"{v:g}" for v in self.also)
        return out


def at_least(lo: float, **kw) -> Range:
    """lo <= value."""
    return Range(lo=lo, **kw)


def above(lo: float, **kw) -> Range:
    """lo < value."""
    return Range(lo=lo, lo_open=True, **kw)


def between(lo: float, hi: float, **kw) -> Range:
    """lo <= value <= hi."""
    return Range(lo=lo, hi=hi, **kw)


def choices_text(choices: tuple) -> str:
    """"'a' or 'b'", "one of a, b, c"."""
    if len(choices) <= 2:
        return " or ".join(repr(c) for c in choices)
    return "one of " + ", ".join(str(c) for c in choices)


class Kind:
    """The type of one value. ``convert`` returns the converted value or raises ValueError.
    ``numbers(value)``: the numbers a range applies to (one, or each of a list);
    ``noun``: how a message names a value of this kind with a range ("an integer")."""

    expected = "a value"
    noun = "a value"
    limit: "Range | tuple | None" = None  # the key's range, or its admissible values

    def numbers(self, value) -> list:
        return [value]

    def convert(self, value):  # pragma: no cover - abstract
        raise NotImplementedError


def _finite_number(value) -> bool:
    """An int or a finite float, not a bool (TOML gives all three)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return isinstance(value, int) or math.isfinite(value)


class Bool(Kind):
    expected = "true or false"

    def convert(self, value):
        if not isinstance(value, bool):
            raise ValueError
        return value


class Int(Kind):
    expected = "an integer"
    noun = "an integer"

    def convert(self, value):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError
        return value


class Float(Kind):
    expected = "a finite number"
    noun = "a number"

    def convert(self, value):
        if not _finite_number(value):
            raise ValueError
        return float(value)


class Str(Kind):
    expected = "a string"

    def convert(self, value):
        if not isinstance(value, str):
            raise ValueError
        return value


class Optional(Kind):
    """``inner``, or None (only from Python: TOML has no null)."""

    def __init__(self, inner: Kind):
        self.inner = inner
        self.expected = inner.expected
        self.noun = inner.noun

    def convert(self, value):
        return None if value is None else self.inner.convert(value)

    def numbers(self, value) -> list:
        return [] if value is None else self.inner.numbers(value)


class NumberList(Kind):
    """A non-empty list of finite numbers (floats); ``length`` fixes its size."""

    def __init__(self, length: int | None = None):
        self.length = length
        self.expected = (f"a list of {length} finite numbers" if length
                         else "a non-empty list of finite numbers")
        self.noun = f"a list of {length} numbers" if length else "a list of numbers"

    def numbers(self, value) -> list:
        return list(value)

    def convert(self, value):
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list) or not value or not all(_finite_number(v) for v in value):
            raise ValueError
        if self.length is not None and len(value) != self.length:
            raise ValueError
        return [float(v) for v in value]


class NumberOrList(Kind):
    """One finite number, or a non-empty list of them (one per channel)."""

    expected = "a finite number or a non-empty list of finite numbers"
    noun = "numbers"  # one, or one per channel

    def numbers(self, value) -> list:
        return list(value) if isinstance(value, (list, tuple)) else [value]

    def convert(self, value):
        if _finite_number(value):
            return float(value) if isinstance(value, float) else value
        return NumberList().convert(value)


class StrList(Kind):
    expected = "a non-empty list of strings"

    def convert(self, value):
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            raise ValueError
        return value


class Points(Kind):
    """A list of at least one point: finite numbers, or equal-length lists of them."""

    expected = "a non-empty list of finite numbers, or of equal-length lists of them"

    def convert(self, value):
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list) or not value:
            raise ValueError
        if all(isinstance(v, (list, tuple)) for v in value):
            rows = [NumberList().convert(v) for v in value]
            if len({len(r) for r in rows}) != 1:
                raise ValueError
            return rows
        return NumberList().convert(value)


class Table(Kind):
    expected = "a table"

    def convert(self, value):
        if not isinstance(value, dict):
            raise ValueError
        return value


# Field annotations (strings under ``from __future__ import annotations``) -> kinds
_ANNOTATIONS = {
    "bool": Bool,
    "int": Int,
    "float": Float,
    "str": Str,
    "float | list": NumberOrList,
    "float | list | None": lambda: Optional(NumberOrList()),
    "float | None": lambda: Optional(Float()),
    "list": Points,
}


def schema_of(cls, *, exclude=(), **overrides: Kind) -> dict[str, Kind]:
    """The schema of a config dataclass: one kind per field, from its annotation."""
    schema = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        if f.name in overrides:
            schema[f.name] = overrides[f.name]
            continue
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        make = _ANNOTATIONS.get(annotation.replace("Optional[float]", "float | None"))
        if make is None:
            raise TypeError(f"{cls.__name__}.{f.name}: no schema kind for annotation {annotation!r}")
        schema[f.name] = make()
    for key, limit in getattr(cls, "__bounds__", {}).items():
        if key in schema:
            schema[key] = limited(schema[key], limit)
    return schema


def limited(kind: Kind, limit) -> Kind:
    """``kind`` with the range (or admissible values) ``limit``."""
    kind.limit = tuple(limit) if isinstance(limit, (list, tuple)) else limit
    return kind


def limit_text(kind: Kind) -> str:
    """A key's range as the docs print it ("> 0", "'held' or 'plan'"), "" without one."""
    limit = kind.limit
    if limit is None:
        return ""
    if isinstance(limit, tuple):
        return choices_text(limit)
    return limit.text() + (f" [{limit.unit}]" if limit.unit else "")


def check_value(kind: Kind, value, where: str, key: str, error: type[Exception] = ConfigError):
    """The converted value; its type and then its range (``kind.limit``) checked."""
    try:
        converted = kind.convert(value)
    except (ValueError, TypeError):
        raise error(f"{where}{key} = {_show(value)}; expected {kind.expected}") from None
    limit = kind.limit
    if limit is None or converted is None:
        return converted
    if isinstance(limit, tuple):
        if converted not in limit:
            raise error(f"{where}{key} = {_show(value)}; expected {choices_text(limit)}")
    elif not all(limit.admits(v) for v in kind.numbers(converted)):
        unit = f" {limit.unit}" if limit.unit else ""
        raise error(f"{where}{key} = {_show(value)}{unit}; expected {limit.noun or kind.noun} {limit.text()}")
    return converted


_FIELD_SCHEMAS: dict = {}


def bounded(section: str, **limits):
    """Class decorator, under ``@dataclass``: declares the range of each key of the config
    dataclass of the study section ``section`` (a :class:`Range`, or a tuple of the
    admissible values). The dataclass's ``__post_init__`` then checks every field's type and
    range through the schema (``section.key = value; expected ...``, one line) and runs the
    class's own ``__post_init__`` after, for the checks that tie keys together."""

    def deco(cls):
        cls.__bounds__ = dict(limits)
        cls.__section__ = section
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self):
            check_fields(self)
            if own is not None:
                own(self)

        cls.__post_init__ = __post_init__
        return cls

    return deco


def check_fields(obj, error: type[Exception] = ConfigError) -> None:
    """Every field of a :func:`bounded` config dataclass instance against its schema."""
    cls = type(obj)
    kinds = _FIELD_SCHEMAS.get(cls)
    if kinds is None:
        kinds = _FIELD_SCHEMAS[cls] = schema_of(cls)
    where = f"{cls.__section__}."
    for key, kind in kinds.items():
        check_value(kind, getattr(obj, key), where, key, error)


def check_table(
    table,
    schema: dict[str, Kind],
    where: str,
    *,
    error: type[Exception] = ConfigError,
    required=(),
    hints: dict[str, str] | None = None,
) -> dict:
    """Check ``table`` against ``schema``; return the converted values of the keys given.

    where: the dotted prefix of the keys in messages ("mpc.", "joints.joint_A."); callers
    put the file name in front of the message.
    """
    if not isinstance(table, dict):
        name = where.rstrip(".")
        raise error(f"{name} = {_show(table)}; expected a table ([{name}])")
    out = {}
    for key, value in table.items():
        if key not in schema:
            raise error(f"unknown key {where}{key}; expected one of {', '.join(sorted(schema))}")
        out[key] = check_value(schema[key], value, where, key, error)
    for key in required:
        if key not in table:
            hint = (hints or {}).get(key, "")
            raise error(f"missing key {where}{key}" + (f" ({hint})" if hint else ""))
    return out


def build(cls, table, where: str, *, error: type[Exception] = ConfigError, exclude=(), **extra):
    """A config dataclass from a TOML table: unknown keys, types, finiteness and the ranges
    of :func:`bounded` checked here (the dataclass's ``__post_init__`` checks the keys that
    depend on each other)."""
    values = check_table(table, schema_of(cls, exclude=exclude), where, error=error)
    return cls(**values, **extra)


def _show(value) -> str:
    """repr, shortened: a huge list must not make a huge message."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
