"""mbctl's import graph (issue 18): no circle among its modules, and its imports at the top
of each file.

The graph is read from the source with ast, every ``import`` counted, the ones inside
functions too: a circle that works only because an import waits inside a function is a
circle still. An mbctl import inside a function is allowed where a comment says why it
must wait (``lazy:`` on its line or the comment lines right above it, or a module-level
``# Lazy imports:`` comment that states the measured start-up cost)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "mbctl"


def _modules() -> dict[str, Path]:
    mods = {}
    for path in PKG.rglob("*.py"):
        parts = path.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = path
    return mods


def _targets(node, module: str, is_pkg: bool, mods) -> list[str]:
    """The mbctl modules an import statement names (the package itself excluded when only
    a submodule is meant: ``from mbctl import schema`` imports mbctl.schema)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = module if is_pkg else module.rsplit(".", 1)[0]
            parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
            base = ".".join(parts + ([base] if base else []))
        subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
        names = subs if subs and len(subs) == len(node.names) else [base, *subs]
    out = []
    for name in names:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        if name and name != module and name != "mbctl":
            out.append(name)
    return out


def import_graph():
    """module -> {imported module: [(line, at top level?)]}, over every import statement."""
    mods = _modules()
    graph = {}
    for module, path in mods.items():
        tree = ast.parse(path.read_text())
        top = {id(n) for n in tree.body}
        edges: dict = {}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _targets(node, module, path.name == "__init__.py", mods):
                    edges.setdefault(target, []).append((node.lineno, id(node) in top))
        graph[module] = edges
    return graph


def cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_two_mbctl_modules_import_each_other_directly_or_through_others():
    graph = import_graph()
    assert "mbctl.study" in graph and "mbctl.analysis" in graph["mbctl.preflight"]
    found = cycles(graph)
    detail = [{m: sorted(t for t in graph[m] if t in c) for m in c} for c in found]
    assert not found, f"import circles among mbctl modules: {detail}"


def test_the_cycle_check_finds_a_circle_through_a_third_module_and_inside_a_function():
    """The check itself, on a made-up graph: a -> b at the top, b -> c in a function, c -> a."""
    graph = {"a": {"b": [(1, True)]}, "b": {"c": [(9, False)]}, "c": {"a": [(3, False)]}, "d": {"a": [(1, True)]}}
    assert cycles(graph) == [["a", "b", "c"]]
    graph["c"] = {}
    assert cycles(graph) == []


def _justified(lines: list[str], lineno: int) -> bool:
    """``lazy:`` on the import's line (or its continuation) or in the comment lines right above."""
    if "lazy:" in lines[lineno - 1] or (lineno < len(lines) and "lazy:" in lines[lineno]):
        return True
    i = lineno - 2
    while i >= 0 and lines[i].strip().startswith("#"):
        if "lazy:" in lines[i]:
            return True
        i -= 1
    return False


def test_mbctl_imports_sit_at_the_top_unless_a_comment_says_why_they_wait():
    late = []
    graph = import_graph()
    for module, path in sorted(_modules().items()):
        text = path.read_text()
        lines = text.splitlines()
        head = "\n".join(lines[:60])
        if "# Lazy imports:" in head:  # a module-level reason, with the measured cost
            assert any(ch.isdigit() for ch in head.split("# Lazy imports:")[1].splitlines()[0] + " ".join(
                head.split("# Lazy imports:")[1].splitlines()[1:4])), f"{path.name}: the reason states no measured cost"
            continue
        for target, uses in graph[module].items():
            for lineno, at_top in uses:
                if not at_top and not _justified(lines, lineno):
                    late.append(f"{path.relative_to(PKG.parent)}:{lineno} imports {target} inside a function")
    assert not late, "\n".join(late)


@pytest.mark.parametrize("module", ["mbctl.analysis", "mbctl.feedback", "mbctl.costs", "mbctl.velocity"])
def test_the_math_modules_build_no_study(module):
    """The analysis works on built objects: neither it nor what it rests on imports the
    study's config, build or run stages."""
    graph = import_graph()
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        for t in graph[m]:
            if t not in seen:
                seen.add(t)
                todo.append(t)
    assert not seen & {"mbctl.study", "mbctl.studyconfig", "mbctl.build", "mbctl.preflight", "mbctl.defaults"}
