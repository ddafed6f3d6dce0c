"""The config fuzzer's parts: mutations of a config tree and running percopt on a mutant in-process.

Used by tests/test_fuzz_config.py (300 mutants in ``make test``, more with
``PERCOPT_FUZZ_EXAMPLES``) and by scripts/fuzz_report.py (the counts in docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from percopt_cli.core.config import config_to_dict, load_config

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [ROOT / "configs" / "roundabout.yaml", ROOT / "configs" / "paper.yaml"]

# Tiny sizes, written into the base before it is mutated (so a mutation can still change them).
TINY = {"simulation": {"horizon": 2, "episodes": 1, "log_episodes": 1, "substeps": 1},
        "camera": {"size": 16}, "dataset": {"workers": 1}}

LONG = "x" * 100_000
VALUES: list[Any] = [
    None, True, False, "text", "", [], {}, [1, 2, 3], {"k": 1}, -1, 0, 1, 2**31, 2**63, 10**30, -(10**30),
    1e308, -1e308, 1e-320, math.nan, math.inf, -math.inf, "\x00\x1b[31mred\n\r\t", LONG, "0.1", [math.nan],
]
UNKNOWN_KEYS = ["zoom", "Tau", "\x07bell", "k" * 5000, "simulation", "kind"]


def base_config(path: Path) -> dict[str, Any]:
    """A shipped config, resolved (every key spelt out) and made tiny."""
    data = config_to_dict(load_config(path))
    for section, values in TINY.items():
        data[section].update(values)
    return data


def nodes(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path in ``tree`` (dict keys and list indices), the root first."""
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += nodes(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += nodes(v, prefix + (i,))
    return out


def _get(tree: Any, path: tuple) -> Any:
    for p in path:
        tree = tree[p]
    return tree


def mutate(tree: dict[str, Any], path: tuple, op: str, arg: Any) -> dict[str, Any]:
    """A copy of ``tree`` with one mutation at ``path``.

    ``op``: ``replace`` (with ``arg``), ``negate`` (a number's sign), ``delete`` (the key or
    item), ``unknown`` (add key ``arg`` to the mapping at or above ``path``), ``empty``
    (a list or mapping emptied) or ``huge`` (a list repeated to ``arg`` items).
    """
    out = copy.deepcopy(tree)
    if not path:  # the whole document
        if op == "unknown":
            out[arg] = 1
            return out
        if op == "huge":
            return {"__root__": [0] * int(arg)}
        return {} if op in ("delete", "empty") else {"__root__": arg}
    parent = _get(out, path[:-1]) if path else None
    key = path[-1] if path else None
    value = _get(out, path)
    if op == "replace":
        parent[key] = arg
    elif op == "negate":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            parent[key] = arg
        else:
            parent[key] = -value if value != 0 else -1
    elif op == "delete":
        del parent[key]
    elif op == "unknown":
        target = value if isinstance(value, dict) else (parent if isinstance(parent, dict) else out)
        target[arg] = 1
    elif op == "empty":
        if isinstance(value, (list, dict)):
            value.clear()
        else:
            parent[key] = []
    elif op == "huge":
        item = value[0] if isinstance(value, list) and value else 0
        parent[key] = [copy.deepcopy(item) for _ in range(int(arg))]
    else:  # pragma: no cover
        raise ValueError(op)
    return out


def to_yaml(tree: Any) -> str:
    """YAML text of a mutant (``__root__`` stands for a document that is not a mapping)."""
    if isinstance(tree, dict) and set(tree) == {"__root__"}:
        tree = tree["__root__"]
    return yaml.safe_dump(tree, sort_keys=False, allow_unicode=False, width=120)


@dataclass
class Outcome:
    """What one in-process ``percopt`` call did."""

    args: list[str]
    code: int | None
    stdout: str
    stderr: str
    exception: BaseException | None = None
    notes: list[str] = field(default_factory=list)


def run_cli(*args: Any) -> Outcome:
    """``percopt ARGS`` through :func:`percopt_cli.cli.main.main` in this process (stdout and
    stderr captured; an exception escaping main() is kept, as a traceback would be)."""
    from percopt_cli.cli.main import main

    argv = ["percopt", *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    code, exc = None, None
    old = sys.argv
    sys.argv = argv
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException as e:  # noqa: BLE001 - what the user would see as a traceback
        exc = e
    finally:
        sys.argv = old
    return Outcome(argv[1:], code, out.getvalue(), err.getvalue(), exc)


def clean_failure(o: Outcome) -> list[str]:
    """Why ``o`` is not a clean exit 2 (empty: it is one): every stderr line ``error: ...``,
    at least one, nothing on stdout, no exception."""
    bad = []
    if o.exception is not None:
        bad.append(f"exception {type(o.exception).__name__}: {o.exception}")
    if o.code != 2:
        bad.append(f"exit code {o.code}")
    lines = [ln for ln in o.stderr.splitlines() if ln.strip()]
    if not lines:
        bad.append("no error line")
    bad += [f"not an error line: {ln[:120]!r}" for ln in lines if not ln.startswith("error: ")]
    if o.stdout.strip():
        bad.append(f"stdout: {o.stdout[:120]!r}")
    return bad


def leftovers(d: Path, keep: set[str]) -> list[str]:
    """Names in ``d`` other than ``keep``: what a refused or finished command left behind."""
    return sorted(p.name for p in d.iterdir() if p.name not in keep)
