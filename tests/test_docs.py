"""docs/study-reference.md is generated from the schema and the config dataclasses
(mbctl.docs): it must be the generator's output, and every key must be described."""

from __future__ import annotations

from pathlib import Path

import pytest

from mbctl import docs, schema
from mbctl.study import CORE_SECTIONS, STUDY_SCHEMA

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs" / "study-reference.md"


def test_committed_study_reference_is_not_stale():
    assert REFERENCE.read_text() == docs.study_reference(), (
        "docs/study-reference.md is stale: regenerate it with "
        "`python -m mbctl.docs > docs/study-reference.md`")


@pytest.mark.parametrize("title,cls,kinds,defaults", docs.sections(), ids=lambda v: v if isinstance(v, str) else "")
def test_every_key_has_a_type_a_default_and_a_description(title, cls, kinds, defaults):
    rows = docs.section_rows(cls, kinds, defaults)
    assert [r[0] for r in rows] == list(kinds)
    missing = [key for key, _kind, _range, _default, text in rows if not text]
    assert not missing, f"{title}: no `key: description` entry in {cls.__name__}'s docstring for {missing}"
    for key, kind, limit, default, _text in rows:
        assert kind and default, (title, key)
        assert limit == schema.limit_text(kinds[key]), (title, key)  # the schema's range, printed


def test_every_section_a_study_file_accepts_is_documented():
    from mbctl.controllers import entries

    text = REFERENCE.read_text()
    titles = [t for t, *_ in docs.sections()]
    builtin = {e.section for e in entries().values() if e.section and e.config.__module__.startswith("mbctl.")}
    for name in ["study", *CORE_SECTIONS, *builtin]:
        assert any(t.startswith(f"[{name}]") for t in titles), name
    for key in STUDY_SCHEMA:
        assert f"| `{key}` |" in text


def test_doc_entries_parser_splits_sentences_and_shared_keys():
    class Example:
        """Summary line.

        a: first [m]. b: second
            continued [s].
        c, d: shared [-].

        A note that names a: but is no entry.
        """

    summary, entries, notes = docs.doc_entries(Example, ["a", "b", "c", "d"])
    assert summary == "Summary line."
    assert entries == {"a": "First [m].", "b": "Second continued [s].", "c": "Shared [-].", "d": "Shared [-]."}
    assert notes == ["A note that names a: but is no entry."]


# ------------------------------------------------------------------------------ README
README = ROOT / "README.md"


def _code_blocks(text: str) -> list[str]:
    import re

    return [b.strip() for b in re.findall(r"^```[a-z]*\n(.*?)^```$", text, flags=re.S | re.M)]


def test_readme_opens_with_what_mbctl_is_and_its_two_commands():
    text = README.read_text()
    assert len(text.encode()) <= 8192, f"README.md is {len(text.encode())} bytes; keep it under 8 kB"
    blocks = _code_blocks(text)
    assert blocks[:2] == ["pip install -e . && mbctl study robots/twolink.urdf --ctrl erd",
                          'pip install -e ".[test]" && python -m pytest --all']
    before = text[: text.index("```")]
    assert "research framework" in before and "underactuated" in before  # says what it is first
    # CI runs exactly the README's test command
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith(("#", "set ", "cd "))]
    assert ci == [blocks[1]]


def test_readme_links_and_tour_commands_name_what_exists():
    import re

    text = README.read_text()
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target
    from mbctl.cli import app

    import typer.main

    commands = set(typer.main.get_command(app).commands)
    for line in _code_blocks(text)[2].splitlines():  # the tour
        words = line.split("#")[0].split()
        assert words[0] == "mbctl" and words[1] in commands, line
        assert all((ROOT / w).exists() for w in words[2:] if w.endswith((".toml", ".urdf"))), line
