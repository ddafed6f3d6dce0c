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
from pathlib import Path

from percopt_cli.control.bounds.eps import EpsSpec, eps_from_meta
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


def eps_from_model(model_dir: Path, kind: str, delta: float | None) -> EpsSpec:
    """The perception bound of ``kind`` a model directory states (:func:`~percopt_cli.control.bounds.eps.eps_from_meta`)."""
    return eps_from_meta(read_model_json(model_dir), str(Path(model_dir) / "model.json"), kind, delta)
