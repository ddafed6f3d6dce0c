"""``percopt evaluate`` and ``pc.evaluate``: a trained model's error tail, calibration and confidence.

:func:`evaluate` is the whole pipeline: the sets to evaluate (the model's held-out split of
its dataset, every image of another dataset, fresh images rendered from its scene), each
checked against the model, the footprint checked, each set run through
:mod:`percopt_cli.perception.evalset`, the centroid baseline beside a dataset, and
``evaluation.json`` with the figures written atomically. The CLI parses, calls it and prints.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from percopt_cli.core.resources import Footprint, Part
from percopt_cli.perception.evalset import (  # noqa: F401 - the set-level names, importable from here as before
    REJECT_SHARES,
    WORST,
    SetResult,
    _keep_worst,
    evaluate_set,
    reject_summary,
    summarize,
    tradeoff,
)
from percopt_cli.perception.metrics import EPS_LEVELS, conformal_levels
from percopt_cli.perception.sources import Batch

__all__ = ["Evaluation", "evaluate", "evaluate_footprint", "parse_reject_below", "FRESH_DEFAULT",
           "SetResult", "evaluate_set", "tradeoff", "reject_summary", "summarize", "REJECT_SHARES", "WORST"]


FRESH_DEFAULT = 20_000


@dataclass
class Evaluation:
    """What :func:`evaluate` returns: ``record`` (evaluation.json), the evaluated ``sets``,
    the centroid ``baseline`` (with a dataset) and the files ``written`` into ``out``."""

    record: dict
    sets: list[SetResult]
    baseline: Any = None
    written: list[str] = field(default_factory=list)


def parse_reject_below(value: Any, name: str = "reject_below") -> float | str:
    """``reject_below``: None (``perception.reject_below``'s default), a number in [0, 1] or ``auto``."""
    import contextlib

    from pydantic import ValidationError

    from percopt_cli.core.config import PerceptionConfig
    from percopt_cli.core.errors import ArgumentError

    if value is None:
        return PerceptionConfig().reject_below
    v: Any = value
    if isinstance(v, str):
        with contextlib.suppress(ValueError):
            v = float(v)
    try:
        return PerceptionConfig(reject_below=v).reject_below
    except ValidationError:
        raise ArgumentError(f"{name} {value}: must be a number in [0, 1] or auto") from None


def evaluate(est, model_dir: str | Path, *, dataset: Any = None, data: str | Path | None = None,
             fresh: int = FRESH_DEFAULT, seed: int = 0, delta: float | None = None, reject_below: Any = None,
             out: str | Path | None = None, force: bool = False, space_check: bool = True,
             progress: ProgressFactory | None = None, prepare: Callable[[Any], None] | None = None) -> Evaluation:
    """Evaluate a loaded network (``est``, from ``model_dir``) on a dataset and/or fresh images.

    ``dataset``: an opened dataset (``data`` its path, for the record; default
    ``dataset.path``): its held-out split if it is the model's own, else every image.
    ``fresh``: that many images rendered from the model's scene with ``seed``. ``delta``:
    eps_hat's miscoverage (default: the model's). ``out``: write evaluation.json and the
    figures there (atomically; ``force`` replaces it). ``progress(description, total)``: a
    context manager yielding ``advance(n)``; ``prepare(renderer)`` runs before rendering
    (the CLI compiles the kernels there). Refuses, before any work, a job that does not fit.
    """
    from percopt_cli.core.errors import ArgumentError
    from percopt_cli.perception.estimators import resolve_reject_below

    model_dir = Path(model_dir)
    if dataset is None and fresh == 0:
        raise ArgumentError("--fresh 0 without --data: nothing to evaluate; give --data DIR or --fresh N")
    data = Path(data) if data is not None else (Path(dataset.path) if dataset is not None else None)
    if out is not None:  # pc.evaluate too: --out never replaces or lies inside the model or the dataset
        from percopt_cli.core.safepaths import check_overlap

        check_overlap(Path(out), [("model directory", model_dir), ("dataset", data)])
    thr = resolve_reject_below(parse_reject_below(reject_below), est)
    meta = est.meta
    dl, plan = _checked_plan(meta, model_dir, dataset, data, fresh, seed, delta)
    _check_fits(est, meta, plan, out, space_check)
    if prepare is not None and (fresh > 0 or dataset is None):  # images are rendered here
        from percopt_cli.imaging.render import Renderer
        from percopt_cli.perception.model import META_FILE
        from percopt_cli.perception.sources import config_from_meta

        prepare(Renderer.from_config(config_from_meta(meta, str(model_dir / META_FILE))))
    progress = progress or _no_progress
    results = _run(est, plan, dl, thr, progress)
    record = _record(model_dir, data, dataset, results, meta)
    base = _baseline(record, dataset, meta, results[0], dl, progress) if dataset is not None else None
    ev = Evaluation(record, results, base)
    if out is not None:
        ev.written = _write(Path(out), force, ev, thr, model_dir, data, dataset)
    return ev


ProgressFactory = Callable[[str, int], Any]


@contextlib.contextmanager
def _no_progress(description: str, total: int) -> Iterator[Callable]:
    yield lambda n=1, **info: None


def _check_dataset(meta: dict, ds, where: Path, data: Path) -> None:
    """ModelError naming every camera or scene field where the dataset differs from the model's."""
    from percopt_cli.core.errors import ModelError
    from percopt_cli.perception.estimators import _first_difference, _lookup, json_short

    problems = []
    cam = ds.camera.to_dict()
    for key in ("size", "center", "extent"):
        if _first_difference(meta["camera"].get(key), cam[key]) is not None:
            problems.append(f"{where}: camera.{key} is {json_short(meta['camera'].get(key))} but the dataset {data} "
                            f"has {json_short(cam[key])}; evaluate on data rendered with the model's camera")
    scene, theirs = meta.get("scene"), (ds.manifest.config or {}).get("scene")
    if scene is not None and theirs is not None:
        d = _first_difference(scene, theirs)
        if d is not None:
            problems.append(f"{where}: scene.{d} is {json_short(_lookup(scene, d))} in the model's training data but "
                            f"{json_short(_lookup(theirs, d))} in the dataset {data}; evaluate on data of the model's scene")
    if problems:
        raise ModelError(*problems)


def _sets(meta: dict, ds, model_dir: Path, fresh: int, seed: int):
    """``[(name, batches, n, calibration batches or None, n_cal)]``: what to evaluate, in order."""
    from percopt_cli.perception.sources import HELD_CHUNK, KEY_EVAL, FreshSource, Sampler, config_from_meta, stream

    out = []
    if ds is not None:
        same = meta.get("dataset", {}).get("manifest_hash") == ds.manifest_hash and "split" in meta
        test = np.asarray(meta["split"]["test"], dtype=np.int64) if same else np.arange(ds.n, dtype=np.int64)

        def read(idx):
            for i in range(0, idx.size, HELD_CHUNK):
                images, states, labels = ds.read(idx[i:i + HELD_CHUNK])
                yield Batch(images, np.asarray(states, dtype=np.float64), np.asarray(labels))

        cal = np.asarray(meta["split"]["calibration"], dtype=np.int64) if same else None
        name = "test split (the model's training dataset)" if same else "all images"
        out.append((name, read(test), test.size, read(cal) if cal is not None else None,
                    cal.size if cal is not None else test.size))
    where = str(Path(model_dir) / "model.json")
    if ds is None and (meta.get("dataset") or {}).get("fresh"):
        src = FreshSource(config_from_meta(meta, where))
        n = src.sizes()["test"]
        out.append(("held-out test set (re-rendered)", src.held_out("test"), n, None, n))
    if fresh > 0:
        sampler = Sampler(config_from_meta(meta, where))
        out.append((f"{fresh:,} fresh images", stream(sampler, fresh, seed, KEY_EVAL), fresh, None, fresh))
    return out


def _checked_plan(meta: dict, model_dir: Path, ds, data: Path | None, fresh: int, seed: int, delta: float | None):
    """``(delta, the sets to evaluate)``: the dataset checked against the model, each set's
    calibration images enough for ``delta`` (default: the model's)."""
    from percopt_cli.perception.model import META_FILE
    from percopt_cli.perception.train import check_calibration_size

    if ds is not None:
        _check_dataset(meta, ds, model_dir / META_FILE, data)
    dl = float(delta if delta is not None else meta.get("eps_hat", {}).get("delta", 0.01))
    plan = _sets(meta, ds, model_dir, fresh, seed)
    for name, _b, _n, cal, n_cal in plan:
        check_calibration_size(n_cal, dl, "--delta", "the calibration split" if cal is not None
                               else f"the evaluated set ({name})")
    return dl, plan


def evaluate_footprint(*, n_images: int, image_shape: tuple[int, int, int], batch: int, infer_per_image: int,
                       out: Path | None = None) -> Footprint:
    """Memory and disk of an evaluation: one inference batch (images, their float copy,
    the network's working memory), per-image errors, evaluation.json and the figures."""
    img = int(math.prod(image_shape))
    batch = max(1, min(batch, n_images))
    job = f"{n_images:,} images, batches of {batch:,}"
    mem = (
        Part("inference batch", batch * (img * 5 + infer_per_image), "lower --batch-size"),
        Part("errors per image", n_images * 256, ""),
        Part("fixed", 256 << 20, ""),
    )
    disk = (Part("evaluation.json and figures", (2 << 20) + n_images * 8, ""),) if out is not None else ()
    return Footprint("evaluate", job, mem, disk, out)


def _check_fits(est, meta: dict, plan, out: str | Path | None, space_check: bool) -> None:
    """Refuse an evaluation whose memory (or, with ``out``, disk) does not fit, before any work."""
    from percopt_cli.core.resources import check
    from percopt_cli.perception.footprint import model_footprint

    size = int(meta["camera"]["size"])
    n_images = sum(n + (n_cal if cal is not None else 0) for _, _, n, cal, n_cal in plan)
    check(evaluate_footprint(n_images=n_images, image_shape=(size, size, 3), batch=est.batch_size,
                             infer_per_image=model_footprint(est.model).infer_per_image,
                             out=Path(out) if out is not None else None), space_check=space_check)


def _run(est, plan, delta: float, thr: float, progress: ProgressFactory) -> list[SetResult]:
    """Evaluate each set; the own dataset's eps_hat comes from its calibration split."""
    mpp = est._camera.metres_per_pixel
    stored = est.meta.get("eps_hat_levels") or {}
    if not stored and est.meta.get("eps_hat", {}).get("eps_hat_m") is not None:
        e = est.meta["eps_hat"]
        stored = {f"{float(e['delta']):g}": e}
    results = []
    for name, batches, n, cal, _ in plan:
        with progress(f"evaluate: {name}", n) as advance:
            res = evaluate_set(est, batches, name, progress=advance)
        summarize(res, mpp, delta, stored, thr)
        if cal is not None:  # reproduce model.json: eps_hat on the calibration split
            cres = evaluate_set(est, cal, "calibration split")
            levels = conformal_levels(cres.errors_m, sorted({*EPS_LEVELS, delta}, reverse=True), mpp)
            res.summary["eps_hat_levels"] = levels
            res.summary["eps_hat"] = levels[f"{delta:g}"]
            res.summary["eps_hat_source"] = f"calibration split ({cres.errors_m.size} images)"
        results.append(res)
    return results


def _record(model_dir, data, ds, results: list[SetResult], meta) -> dict:
    first = results[0]
    s = first.summary
    stored = meta.get("eps_hat", {}).get("eps_hat_m")
    e = first.errors_m
    return {
        "model": str(model_dir), "data": str(data) if data is not None else None,
        "dataset_manifest_hash": ds.manifest_hash if ds is not None else None,
        # the first set, as before (the keys percopt evaluate always wrote)
        "subset": first.name, "metrics": s["metrics"], "eps_hat": s["eps_hat"],
        "model_eps_hat_m": stored,
        "model_eps_hat_coverage": float((e <= stored).mean()) if stored is not None and e.size else None,
        "sets": [r.to_dict() for r in results],
    }


def _baseline(record: dict, ds, meta: dict, first: SetResult, delta: float, progress: ProgressFactory):
    """The centroid baseline on the dataset set's images (docs/perception-difficulty.md)."""
    from percopt_cli.perception.compare import comparison_rows, evaluate_centroid, evaluation_indices

    test_idx, cal_idx = evaluation_indices(meta, ds)
    with progress("centroid baseline", test_idx.size) as advance:
        base = evaluate_centroid(ds, test_idx, cal_idx, delta, progress=advance)
    ips = first.summary.get("images_per_second")
    record["baseline"] = base.to_dict()
    record["comparison"] = comparison_rows(first.summary["metrics"], first.summary["eps_hat"], ips, base)
    return base


def _write(out: Path, force: bool, ev: Evaluation, thr: float, model_dir: Path, data, ds) -> list[str]:
    from percopt_cli.core.atomic import atomic_dir
    from percopt_cli.perception.figures import errors_histogram, tradeoff_figure, worst_montage
    from percopt_cli.perception.metrics import error_map_figure

    sets, base = ev.sets, ev.baseline
    with atomic_dir(out, force=force) as tmp:
        (tmp / "evaluation.json").write_text(json.dumps(ev.record, indent=1) + "\n", encoding="utf-8")
        errors_histogram(tmp / "errors.png", sets)
        worst_montage(tmp / "worst.png", sets)
        tradeoff_figure(tmp / "confidence.png", sets, thr)
        first = sets[0]
        cam = ds.camera if ds is not None else _camera(model_dir)
        error_map_figure(tmp / "error_map.png", first.positions, first.errors_m, cam,
                         title=f"{Path(model_dir).name} on {first.name}: error over the road")
        if base is not None:
            error_map_figure(tmp / "error_map_centroid.png", base.positions, base.errors_m, cam,
                             title=f"centroid baseline on {Path(data).name}: error over the road")
    return sorted(p.name for p in out.iterdir())


def _camera(model_dir: Path):
    from percopt_cli.world.camera import Camera

    cam = json.loads(Path(model_dir, "model.json").read_text())["camera"]
    return Camera(size=int(cam["size"]), center=tuple(cam["center"]), extent=float(cam["extent"]))
