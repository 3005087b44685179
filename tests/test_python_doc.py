"""docs/python.md runs: its ```python blocks, in order, in one namespace, from a directory
that has the repository's robots/ and studies/ (as a notebook in a clone has), so the
page's worked example cannot go stale. Its asserts are part of the page."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "python.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


def test_the_page_has_the_worked_example():
    blocks = python_blocks(PAGE.read_text())
    assert len(blocks) >= 5
    code = "\n".join(blocks)
    # only names that mbctl exports: no private module or name in the example
    used = set(re.findall(r"\bmbctl\.(\w+)", code))
    import mbctl

    assert used and used <= set(mbctl.__all__), used - set(mbctl.__all__)
    assert not re.search(r"from mbctl\.|import mbctl\.|\._\w", code)


def test_the_pages_python_blocks_run(tmp_path, monkeypatch):
    for name in ("robots", "studies"):
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__docs__"}
    for i, block in enumerate(python_blocks(PAGE.read_text())):
        exec(compile(block, f"{PAGE.name}, python block {i + 1}", "exec"), namespace)
    assert (tmp_path / "runs" / "notebook" / "summary.json").is_file()
    assert (tmp_path / "runs" / "notebook" / "erd_vs_std.png").stat().st_size > 10_000
