"""``perception.backend: auto`` decided once per machine: the same config and seed give the same bytes.

:func:`~percopt_cli.perception.backends.choose` times the candidates, and two runs on one
machine could otherwise choose differently when two backends are close (their outputs
agree to 1e-3 px, not bit for bit). :func:`remembered_choice` keeps the first decision in a
small JSON file, keyed by what the speed depends on: the CPU (model name and flags), the
torch and ONNX Runtime versions, the network's architecture, the batch, the threads, the
device and the list of lossless backends (a release that adds one measures again). Later
runs with the same key build that backend without timing (its agreement with eager is
still checked). Delete the file to measure again.

The file is ``$PERCOPT_CACHE_DIR/backends.json``, else ``$XDG_CACHE_HOME/percopt/`` or
``~/.cache/percopt/``; where none is writable, auto measures every time (and says so).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.machine import cpu_flags, cpu_model
from percopt_cli.perception import backends

__all__ = ["memory_file", "choice_key", "remembered_choice"]

FILE = "backends.json"


def memory_file() -> Path:
    """Where auto's decisions are kept (the folder need not exist yet)."""
    root = os.environ.get("PERCOPT_CACHE_DIR")
    if root:
        return Path(root) / FILE
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "percopt" / FILE



def choice_key(model, batch: int, device: str) -> str:
    """SHA-256 of what auto's timing depends on (not the weights: they do not change the speed)."""
    try:
        import onnxruntime

        ort = onnxruntime.__version__
    except ImportError:
        ort = None
    arch = model.arch.to_dict() if hasattr(model.arch, "to_dict") else repr(model.arch)
    what = {"cpu": cpu_model(), "flags": sorted(cpu_flags()), "torch": torch.__version__, "onnxruntime": ort,
            "arch": arch, "batch": int(batch), "threads": torch.get_num_threads(), "device": device,
            "candidates": list(backends.LOSSLESS)}
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _remember(path: Path, key: str, choice: backends.Choice) -> bool:
    data = _read(path)
    data[key] = {"backend": choice.name, "median_ms": {k: round(v * 1e3, 4) for k, v in choice.median_s.items()}}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp:
            tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    except OSError:
        return False
    return True


def remembered_choice(model, batch: int, device: str = "cpu", path: Path | None = None) -> backends.Choice:
    """auto's backend for this machine: the remembered one when it still builds and agrees, else measured now."""
    path = path or memory_file()
    key = choice_key(model, batch, device)
    known = _read(path).get(key, {}).get("backend")
    if known in backends.candidates(device, arch=model.arch)[0]:
        try:
            backend = backends.build(known, model, device)
            with torch.inference_mode():
                ref = backends.build("eager", model, device)(backends.check_images(model))
                diff = 0.0 if known == "eager" else backends.max_diff(backend(backends.check_images(model)), ref)
        except Exception:  # noqa: BLE001 - a backend that stopped building is measured again
            diff = float("inf")
        if diff <= backends.AGREE_PX:
            return backends.Choice(known, backend, int(batch), {}, {known: diff}, {}, 0.0, remembered=str(path))
    choice = backends.choose(model, batch, device)
    if _remember(path, key, choice):
        choice.remembered = str(path)
    return choice
