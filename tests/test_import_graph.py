"""The layers point one way (CONVENTIONS.md): no module of the library imports `stages` (only the
CLI, at the top, does), and no two modules import each other, directly or round a longer loop.
Imports inside functions count; those under `if TYPE_CHECKING:` do not (never run)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CLI = {"dishctl.cli", "dishctl.cli_maps", "dishctl.cli_common"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in [*(REPO / "dishctl").rglob("*.py"), *(REPO / "stages").rglob("*.py")]:
        parts = list(p.relative_to(REPO).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The project modules `name` imports (`from pkg import submodule`: the submodule)."""
    tree = ast.parse(path.read_text())
    typing_only = {id(n) for t in ast.walk(tree) if isinstance(t, ast.If) and "TYPE_CHECKING" in ast.unparse(t.test)
                   for b in t.body for n in ast.walk(b)}
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for n in ast.walk(tree):
        if id(n) in typing_only:
            continue
        if isinstance(n, ast.Import):
            found |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom):
            base = n.module or ""
            if n.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - n.level + 1] + ([base] if base else []))
            subs = {f"{base}.{a.name}" for a in n.names}
            found |= (subs & set(mods)) or {base}
    targets = set()
    for t in found:
        while t and t not in mods:
            t = t.rpartition(".")[0]
        if t and t != name:
            targets.add(t)
    return targets


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(m, p, mods) for m, p in mods.items()}


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while (w := stack.pop()) != v:
                comp.append(w)
            if comp:
                out.append(sorted([v, *comp]))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_the_library_never_imports_the_stages():
    g = _graph()
    assert "dishctl.store" in g and "stages._common" in g  # the walk found the tree
    up = {m: sorted(t for t in ts if t.split(".")[0] == "stages") for m, ts in g.items()
          if m.startswith("dishctl") and m not in CLI}
    assert {m: ts for m, ts in up.items() if ts} == {}


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_imports_inside_functions_count_and_typing_only_ones_do_not(tmp_path):
    f = tmp_path / "a.py"
    f.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from d import X\n"
                 "def g():\n    from b import y\n    import c.sub\n")
    mods = {"a": f, "b": f, "c": f, "d": f}
    assert _imports("a", f, mods) == {"b", "c"}
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
