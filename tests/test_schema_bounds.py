"""Each key's range, declared once (mbctl.schema.bounded) and checked by the schema: from a
study file and from Python alike, one line naming the key and the range, and printed in
docs/study-reference.md. Generated from the sections, so a new bounded key is covered."""

from __future__ import annotations

from pathlib import Path

import pytest

from mbctl import schema
from mbctl.errors import ConfigError
from mbctl.studyconfig import STUDY_SCHEMA, all_sections, study_from_dict
from mbctl.trajectories import TRAJECTORIES

ROOT = Path(__file__).resolve().parents[1]
BASE = {"study": {"robot": str(ROOT / "robots" / "twolink.urdf")}}


def _bounded_keys():
    """(section, key, kind, table prefix) of every key with a declared range."""
    out = []
    for section, cls in all_sections().items():
        for key, kind in schema.schema_of(cls).items():
            if kind.limit is not None:
                out.append((section, key, kind, None))
    for key, kind in STUDY_SCHEMA.items():
        if kind.limit is not None:
            out.append(("study", key, kind, None))
    for name in ("quintic", "pick_place", "sine"):
        for key, kind in schema.schema_of(TRAJECTORIES[name]).items():
            if kind.limit is not None:
                out.append(("reference", key, kind, name))
    return out


KEYS = _bounded_keys()


def _outside(kind):
    """A value of the key's type just outside its range (or not among its values)."""
    limit = kind.limit
    if isinstance(limit, tuple):
        return "not-a-choice" if isinstance(limit[0], str) else max(limit) + 1
    integer = isinstance(kind.inner if isinstance(kind, schema.Optional) else kind, schema.Int)
    if limit.lo is not None:
        v = limit.lo if limit.lo_open else limit.lo - (1 if integer else 1e-3)
        if v in limit.also:
            v = limit.lo - 0.5 if not integer else [x for x in range(int(limit.lo) - 1, -10, -1) if x not in limit.also][0]
    else:
        v = limit.hi if limit.hi_open else limit.hi + (1 if integer else 1e-3)
    return int(v) if integer else float(v)


def _inside(kind):
    limit = kind.limit
    if isinstance(limit, tuple):
        return limit[-1]
    integer = isinstance(kind.inner if isinstance(kind, schema.Optional) else kind, schema.Int)
    v = limit.lo if limit.lo is not None and not limit.lo_open else (limit.lo or 0) + 1
    return int(v) if integer else float(v)


def test_the_sections_declare_ranges():
    sections = {s for s, *_ in KEYS}
    assert {"mpc", "bench2", "plant", "sensors", "record", "estimator", "erd", "study", "reference"} <= sections
    assert len(KEYS) >= 40


@pytest.mark.parametrize("section,key,kind,ref_kind", KEYS, ids=[f"{s}.{k}" + (f"[{r}]" if r else "")
                                                                  for s, k, _, r in KEYS])
def test_a_value_outside_the_range_is_one_line_naming_the_key_and_the_range(section, key, kind, ref_kind):
    raw = {"study": dict(BASE["study"])}
    if ref_kind:
        raw["reference"] = {"kind": ref_kind}
    bad = _outside(kind)
    with pytest.raises(ConfigError) as err:
        study_from_dict(raw, None, {f"{section}.{key}": bad})
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{section}.{key} = ")
    limit = kind.limit
    expected = schema.choices_text(limit) if isinstance(limit, tuple) else limit.text()
    assert text.endswith(expected), text
    # the boundary (or an admissible value) passes the same check
    assert schema.check_value(kind, _inside(kind), f"{section}.", key) == _inside(kind)


def test_python_construction_is_checked_by_the_same_schema():
    from mbctl.mpc import MPCConfig
    from mbctl.plant import SensorConfig
    from mbctl.references import ErdConfig

    with pytest.raises(ConfigError, match=r"^sensors\.speed_filter_order = 5; expected an integer between 1 and 4$"):
        SensorConfig(speed_filter_order=5)
    with pytest.raises(ConfigError, match=r"^erd\.ns = 1; expected an integer >= 2, or 0$"):
        ErdConfig(ns=1)
    assert ErdConfig(ns=0).ns == 0 and ErdConfig(ns=2).ns == 2
    with pytest.raises(ConfigError, match=r"^mpc\.R = \[1\.0, 0\.0\]; expected weights > 0$"):
        MPCConfig(R=[1.0, 0.0])


def test_the_reference_prints_every_range():
    lines = (ROOT / "docs" / "study-reference.md").read_text().splitlines()
    for section, key, kind, _ in KEYS:
        assert any(line.startswith(f"| `{key}` |") and f"| {schema.limit_text(kind)} |" in line for line in lines), \
            f"{section}.{key}: its range {schema.limit_text(kind)!r} is not in docs/study-reference.md"
