"""The perception bound a model directory states: ``model.json``'s calibration, read as an :class:`EpsSpec`.

``percopt train`` writes, in ``model.json``:

* ``eps_hat``: ``{eps_hat_m (or value), delta, n_calibration, ...}``, the split-conformal bound at
  ``train.delta``;
* ``eps_hat_levels`` (issue 13): ``{"0.01": {delta, eps_hat_m, n_calibration, needed}, "0.001": ...}``,
  the same at several levels;
* ``metrics.calibration``: ``{n, max_m, ...}``, the error statistics of the calibration images;
* ``calibration`` (issue 13) or ``split``: the calibration set's size and seed.

Older layouts (a bare number under ``eps_hat`` or ``metrics.eps_hat``) are read as a conformal
bound of unknown level, which ``kind: conformal`` refuses and ``kind: sup`` does not accept
either: give ``bounds.constants.eps`` by hand then.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from percopt_cli.control.bounds.eps import EpsSpec
from percopt_cli.core.errors import ModelError

__all__ = ["read_model_json", "eps_from_model"]


def read_model_json(model_dir: Path) -> dict:
    """``MODEL_DIR/model.json`` as a dict (ModelError: missing, unreadable or not an object)."""
    path = Path(model_dir) / "model.json"
    if not path.is_file():
        raise ModelError(f"{path}: not found; --model must be a model directory written by percopt train")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: cannot read model metadata ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(meta, dict):
        raise ModelError(f"{path}: not a percopt model.json (a JSON object expected)")
    return meta


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        return None
    return float(v)


def _levels(meta: dict) -> dict[float, dict]:
    """Every conformal level the file states: ``{delta: record}``."""
    out: dict[float, dict] = {}
    levels = meta.get("eps_hat_levels")
    if isinstance(levels, dict):
        for rec in levels.values():
            if isinstance(rec, dict) and _number(rec.get("delta")) is not None:
                out[float(rec["delta"])] = rec
    top = meta.get("eps_hat")
    if isinstance(top, dict) and _number(top.get("delta")) is not None:
        out.setdefault(float(top["delta"]), top)
    return out


def _calibration_seed(meta: dict) -> Any:
    cal = meta.get("calibration")
    if isinstance(cal, dict) and "seed" in cal:
        return cal["seed"]
    split = meta.get("split")
    return split.get("seed") if isinstance(split, dict) else None


def eps_from_model(model_dir: Path, kind: str, delta: float | None) -> EpsSpec:
    """The model's perception bound of ``kind`` (``sup`` or ``conformal``) in metres.

    ``sup``: the largest error over the calibration images (``metrics.calibration.max_m``), a
    supremum over that stated finite set. ``conformal``: ``eps_hat`` at ``delta`` (default the
    model's ``train.delta``). Raises ModelError naming what is missing (a level not in the file:
    the levels it has).
    """
    path = Path(model_dir) / "model.json"
    meta = read_model_json(model_dir)
    seed = _calibration_seed(meta)
    if kind == "sup":
        cal = (meta.get("metrics") or {}).get("calibration") if isinstance(meta.get("metrics"), dict) else None
        mx = _number(cal.get("max_m")) if isinstance(cal, dict) else None
        if mx is None:
            raise ModelError(f"{path}: no metrics.calibration.max_m (the largest calibration error) for bounds.eps.kind "
                             "sup; retrain, use bounds.eps.kind conformal, or give bounds.constants.eps")
        n = int(cal.get("n", 0)) or None
        return EpsSpec(value=mx, kind="sup", what="finite set", n_set=n,
                       source=f"model: {path} metrics.calibration.max_m: the largest error over its {n} calibration "
                              f"images (seed {seed})")
    levels = _levels(meta)
    if not levels:
        raise ModelError(f"{path}: no usable eps_hat (got {meta.get('eps_hat', (meta.get('metrics') or {}).get('eps_hat'))!r}"
                         "): no conformal level is stated; retrain, or give bounds.constants.eps")
    if delta is None:
        top = meta.get("eps_hat")
        delta = float(top["delta"]) if isinstance(top, dict) and _number(top.get("delta")) else max(levels)
    rec = next((r for d, r in levels.items() if math.isclose(d, delta, rel_tol=1e-9)), None)
    if rec is None:
        have = ", ".join(f"{d:g}" for d in sorted(levels, reverse=True))
        raise ModelError(f"{path}: no eps_hat at bounds.eps.delta = {delta:g} (levels in the file: {have}); set "
                         "bounds.eps.delta to one of them or retrain with that level")
    val = _number(rec.get("eps_hat_m", rec.get("value")))
    n = rec.get("n_calibration")
    if val is None:
        need = rec.get("needed")
        raise ModelError(f"{path}: eps_hat at delta = {delta:g} is missing: {n} calibration images are too few"
                         + (f" (it needs {need})" if need else "") + "; retrain with a larger calibration set")
    return EpsSpec(value=val, kind="conformal", delta=float(delta), n_set=int(n) if n is not None else None,
                   source=f"model: {path} eps_hat at delta = {delta:g} (split conformal, {n} calibration images, "
                          f"seed {seed})")
