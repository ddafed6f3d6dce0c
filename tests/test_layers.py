"""DESIGN.md section 3: each module imports only from the layers above it; only perception/ imports torch."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "percopt_cli"

# Layer of each top-level module (lower number = higher layer); cli/ is last.
LAYERS = [
    {"errors", "__init__", "kernels", "fx_kernels", "codec"},  # errors is imported by config and atomic, the rest of the top layer; kernels, fx_kernels, codec import nothing
    {"config", "atomic"},
    {"scene", "plant", "costs", "effects"},
    {"render", "controller", "optimum", "bounds"},
    {"dataset", "perception"},
    {"simulate"},
    {"logging_mcap", "report", "sweep"},
    {"cli"},
    {"__main__"},
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _unit(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path) -> list[tuple[str, int]]:
    """Top-level percopt_cli units imported by a file (absolute or relative), with line numbers."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(PKG)
    depth = len(rel.parts) - 1  # 0 for percopt_cli/x.py, 1 for percopt_cli/cli/x.py
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "percopt_cli" and len(parts) > 1:
                    found.append((parts[1], node.lineno))
                elif parts[0] == "torch":
                    found.append(("torch", node.lineno))
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level == 0:
                parts = mod.split(".")
                if parts[0] == "percopt_cli":
                    if len(parts) > 1:
                        found.append((parts[1], node.lineno))
                    else:
                        found.extend((a.name, node.lineno) for a in node.names)
                elif parts[0] == "torch":
                    found.append(("torch", node.lineno))
            else:
                up = node.level - 1  # levels above the file's own package
                if up > depth:
                    continue
                base = list(rel.parts[:-1])[: depth - up]
                target = base + (mod.split(".") if mod else [])
                if target:
                    found.append((target[0], node.lineno))
                else:
                    found.extend((a.name, node.lineno) for a in node.names)
    return found


def _files() -> list[Path]:
    return sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts)


def test_the_layer_table_knows_every_module():
    units = {_unit(p) for p in _files()}
    unknown = units - set(RANK)
    assert not unknown, f"modules missing from DESIGN.md's layers (add them to LAYERS and the design): {unknown}"


def test_modules_import_only_from_layers_above():
    bad = []
    for path in _files():
        me = _unit(path)
        for target, line in _imports(path):
            if target == "torch" or target not in RANK or target == me:
                continue
            if RANK[target] > RANK[me] or (RANK[target] == RANK[me] and me != "cli"):
                bad.append(f"{path.relative_to(PKG.parent)}:{line}: {me} imports {target}")
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_only_perception_imports_torch():
    bad = [
        f"{p.relative_to(PKG.parent)}:{line}"
        for p in _files()
        for target, line in _imports(p)
        if target == "torch" and _unit(p) != "perception"
    ]
    assert not bad, "torch imported outside percopt_cli/perception/: " + ", ".join(bad)


def test_the_import_walker_sees_relative_and_absolute_imports(tmp_path):
    # The walker itself: a file in a fake cli/ package importing both ways.
    fake = PKG / "cli" / "gen_data.py"
    got = {t for t, _ in _imports(fake)}
    assert {"config", "errors"} <= got
    got_render = {t for t, _ in _imports(PKG / "render.py")}
    assert {"config", "errors", "scene"} <= got_render
