"""The architecture in the tree: each package imports only the packages its docstring names.

The rule per package (``percopt_cli/<package>/__init__.py`` states it on a line
``May import: ...``, and this table is checked against it):

========== ============================================================
package    may import
========== ============================================================
core       nothing of percopt
world      core
imaging    core, world
control    core, world
perception core, world, imaging
runs       core, world, imaging, control, perception
io         core, world, imaging, control, perception, runs
cli        every package above
========== ============================================================

Modules inside one package may import each other; no module imports itself back
through a cycle. The top-level ``percopt_cli/__init__.py`` (the Python API) and
``__main__.py`` stand above ``cli``. Only ``perception`` imports torch; only
``imaging`` imports numba, and nothing imports llvmlite.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "percopt_cli"

ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "world": {"core"},
    "imaging": {"core", "world"},
    "control": {"core", "world"},
    "perception": {"core", "world", "imaging"},
    "runs": {"core", "world", "imaging", "control", "perception"},
    "io": {"core", "world", "imaging", "control", "perception", "runs"},
    "envs": {"core", "world", "imaging", "control", "perception", "runs"},  # Gymnasium over runs/simulate's steps
    "cli": {"core", "world", "imaging", "control", "perception", "runs", "io"},
}
TOP = {"__init__", "__main__"}  # the API facade and the entry point: above everything
ONLY = {"torch": {"perception"}, "numba": {"imaging"}, "llvmlite": set()}


def _unit(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _module(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["percopt_cli", *parts])


@functools.cache  # each test walks every file: parse each once
def _imports(path: Path) -> list[tuple[str, int]]:
    """Dotted modules imported by a file (absolute or relative, at any depth), with line numbers."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module(path).split(".")
    if path.name != "__init__.py":
        here = here[:-1]  # the file's package
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.append((mod, node.lineno))
            found.extend((f"{mod}.{a.name}", node.lineno) for a in node.names)
    return found


def _percopt_unit(mod: str) -> str | None:
    parts = mod.split(".")
    if parts[0] != "percopt_cli" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in ALLOWED else None


def _files() -> list[Path]:
    return sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_package_is_in_the_rule():
    units = {_unit(p) for p in _files()}
    unknown = units - set(ALLOWED) - TOP
    assert not unknown, f"top-level modules or packages without a layer rule (add them to ALLOWED): {unknown}"


def test_each_package_docstring_states_its_rule():
    bad = []
    for name, allowed in ALLOWED.items():
        doc = ast.get_docstring(ast.parse((PKG / name / "__init__.py").read_text())) or ""
        m = re.search(r"^May import: (.*?)\.?$", doc, re.M)
        if not m:
            bad.append(f"{name}: no 'May import:' line in its __init__ docstring")
            continue
        said = set() if m.group(1).startswith("nothing") else {s.strip() for s in m.group(1).split(",")}
        if said != allowed:
            bad.append(f"{name}: the docstring says {sorted(said)}, the rule is {sorted(allowed)}")
        for word in ("Owns:", "Paper:"):
            if word not in doc:
                bad.append(f"{name}: the docstring does not say what it owns and implements ({word})")
    assert not bad, "\n".join(bad)


def test_packages_import_only_what_their_rule_allows():
    bad = []
    for path in _files():
        me = _unit(path)
        if me in TOP:
            continue
        for mod, line in _imports(path):
            target = _percopt_unit(mod)
            if target is None or target == me:
                continue
            if target not in ALLOWED[me]:
                bad.append(f"{path.relative_to(PKG.parent)}:{line}: {me} imports {target} ({mod})")
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_heavy_libraries_stay_in_their_package():
    bad = []
    for path in _files():
        me = _unit(path)
        for mod, line in _imports(path):
            top = mod.split(".")[0]
            if top in ONLY and me not in ONLY[top]:
                bad.append(f"{path.relative_to(PKG.parent)}:{line}: {me} imports {top}")
    assert not bad, "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[str]:
    """Every cycle a depth-first walk of ``graph`` meets, as ``a -> b -> a``."""
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    return cycles


def test_no_import_cycles_between_modules():
    modules = {_module(p): p for p in _files()}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        if _unit(path) in TOP:
            continue
        deps = set()
        for mod, _ in _imports(path):
            parts = mod.split(".")
            for k in range(len(parts), 2, -1):  # the longest module of a subpackage the import names
                cand = ".".join(parts[:k])
                if cand in modules and cand != name:
                    deps.add(cand)
                    break
        graph[name] = deps
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a -> b -> c -> a"]  # the walker finds one
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_import_walker_sees_relative_and_absolute_imports(tmp_path):
    got = {_percopt_unit(m) for m, _ in _imports(PKG / "cli" / "gen_data.py")}
    assert {"core"} <= got
    got_render = {_percopt_unit(m) for m, _ in _imports(PKG / "imaging" / "render.py")}
    assert {"core", "world", "imaging"} <= got_render
    fake = tmp_path / "x.py"
    fake.write_text("from ..core.config import load_config\nfrom . import effects\n")
    # a relative import resolves against the file's own package
    tree_mod = ast.parse(fake.read_text())
    assert any(isinstance(n, ast.ImportFrom) and n.level == 2 for n in ast.walk(tree_mod))


def test_nothing_outside_the_cli_imports_the_cli():
    """The CLI parses, calls and prints; every workflow lives below it, so the library and
    the API never import ``percopt_cli.cli`` (``__main__``, the entry point, excepted)."""
    found = set()
    for path in _files():
        rel = path.relative_to(PKG.parent).as_posix()
        if _unit(path) == "cli" or rel == "percopt_cli/__main__.py":
            continue
        for mod, _line in _imports(path):
            parts = mod.split(".")
            if parts[:2] == ["percopt_cli", "cli"]:
                found.add((rel, ".".join(parts[:3])))
    assert not found, "modules outside cli/ import the CLI:\n" + "\n".join(f"{f}: {m}" for f, m in sorted(found))


def test_every_slow_entry_names_a_test():
    """conftest.SLOW_TESTS marks other files' slow tests: a renamed or deleted test would
    leave a stale entry (and the new name in the fast lane)."""
    from conftest import SLOW_TESTS

    tests = PKG.parent / "tests"
    stale = []
    for entry in SLOW_TESTS:
        file, _, test = entry.partition("::")
        path = tests / file
        if not path.is_file():
            stale.append(f"{entry}: no such file")
            continue
        if test:
            names = {n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.FunctionDef)}
            if test.split("[")[0] not in names:
                stale.append(f"{entry}: no such test")
    assert not stale, "\n".join(stale)
