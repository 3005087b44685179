"""One input schema for every table a user writes: the study sections, ``[study]``,
``[reference]`` and the robot sidecar.

A schema maps each allowed key to a :class:`Kind`, which checks the value's type and that
every number is finite (TOML accepts ``nan`` and ``inf``; no mbctl value means either).
:func:`check_table` rejects unknown keys and missing required keys, and converts the values
(an integer is accepted where a float is expected). :func:`schema_of` derives the schema
of a frozen config dataclass from its field annotations, so the dataclass stays the one
place that declares its keys; range checks stay in its ``__post_init__``.

Every failure is one error of the caller's class (:class:`ConfigError` by default) whose
message names the key and says what is expected.
"""

from __future__ import annotations

import dataclasses
import math

from mbctl.errors import ConfigError


class Kind:
    """The type of one value. ``convert`` returns the converted value or raises ValueError."""

    expected = "a value"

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

    def convert(self, value):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError
        return value


class Float(Kind):
    expected = "a finite number"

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

    def convert(self, value):
        return None if value is None else self.inner.convert(value)


class NumberList(Kind):
    """A non-empty list of finite numbers (floats); ``length`` fixes its size."""

    def __init__(self, length: int | None = None):
        self.length = length
        self.expected = (f"a list of {length} finite numbers" if length
                         else "a non-empty list of finite numbers")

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
    return schema


def check_value(kind: Kind, value, where: str, key: str, error: type[Exception] = ConfigError):
    try:
        return kind.convert(value)
    except (ValueError, TypeError):
        raise error(f"{where}{key} = {_show(value)}; expected {kind.expected}") from None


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
    """A config dataclass from a TOML table: unknown keys, types and finiteness checked
    here, ranges in the dataclass's ``__post_init__``."""
    values = check_table(table, schema_of(cls, exclude=exclude), where, error=error)
    return cls(**values, **extra)


def _show(value) -> str:
    """repr, shortened: a huge list must not make a huge message."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
