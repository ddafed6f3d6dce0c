"""``percopt evaluate MODEL_DIR [--data DATA_DIR] [--fresh N] [--out DIR]``: a model's error tail, calibration
and confidence on held-out and on fresh images."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import (
    ForceOpt,
    NoSpaceCheckOpt,
    ThreadsOpt,
    check_resources,
    claim,
    console,
    handle_errors,
    progress_bar,
)
from percopt_cli.cli.train import _print_metrics, print_eps

FRESH_DEFAULT = 20_000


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
    import numpy as np

    from percopt_cli.perception.sources import (
        HELD_CHUNK,
        KEY_EVAL,
        Batch,
        FreshSource,
        Sampler,
        config_from_meta,
        stream,
    )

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


@handle_errors
def main(
    model_dir: Annotated[Path, typer.Argument(help="Model directory (from `percopt train`).", show_default=False,
                                              metavar="MODEL_DIR")],
    data: Annotated[
        Optional[Path], typer.Option("--data", metavar="DIR", help="Dataset directory to evaluate on (the held-out "
                                     "split of the model's own dataset, else every image).", show_default=False)
    ] = None,
    fresh: Annotated[int, typer.Option("--fresh", metavar="N", min=0, help="Also evaluate on this many fresh images "
                                       "rendered from the model's scene (0: none).")] = FRESH_DEFAULT,
    seed: Annotated[int, typer.Option("--seed", metavar="SEED", help="Seed of the fresh images (a stream no training "
                                      "uses).")] = 0,
    out: Annotated[
        Optional[Path], typer.Option("--out", metavar="DIR", help="Write evaluation.json and the figures into this "
                                     "directory.")
    ] = None,
    delta: Annotated[
        Optional[float], typer.Option("--delta", metavar="DELTA", min=1e-9, max=0.999999, help="Miscoverage of eps_hat (default: the model's).")
    ] = None,
    reject_below: Annotated[
        Optional[str], typer.Option("--reject-below", metavar="C", help="Confidence threshold to report, a number "
                                    "in [0, 1] or auto (the model's own, from its calibration images; default: "
                                    "perception.reject_below's default).")
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", metavar="N", min=1, help="Inference batch size.")] = 1024,
    device: Annotated[Optional[str], typer.Option("--device", metavar="DEVICE", help="auto, cpu or cuda (default cpu).")] = None,
    backend: Annotated[str, typer.Option("--backend", metavar="NAME", help="Inference backend to evaluate (eager: the "
                                         "fp32 reference; int8 shows quantization's cost on the tail; "
                                         "docs/perception.md).")] = "eager",
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    force: ForceOpt = False,
    threads: ThreadsOpt = None,
    no_space_check: NoSpaceCheckOpt = False,
) -> None:
    """Error tail (mean, p50, p99, p99.9, max, share > 1 and > 2 px), eps_hat per level and the confidence."""
    from percopt_cli.perception.modelfile import precheck

    if out is not None:
        claim(out, force)  # one writer of --out, before it is checked
    precheck(model_dir)  # model.json, the architecture's memory, model.pt's sizes: before torch is imported

    from percopt_cli.cli.common import set_threads
    from percopt_cli.core.errors import ArgumentError
    from percopt_cli.perception.estimators import NetworkEstimator, resolve_reject_below
    from percopt_cli.perception.model import META_FILE
    from percopt_cli.perception.train import resolve_device, set_torch_threads

    if data is None and fresh == 0:
        raise ArgumentError("--fresh 0 without --data: nothing to evaluate; give --data DIR or --fresh N")
    thr_given = _reject_below_option(reject_below)
    set_torch_threads(set_threads(threads))
    from percopt_cli.perception.backends import CHOICES

    if backend not in CHOICES:
        raise ArgumentError(f"--backend {backend!r}: expected one of {', '.join(CHOICES)}")
    est = NetworkEstimator.load(model_dir, device=resolve_device(device or "cpu", "--device"), batch_size=batch_size,
                                backend=backend)
    meta = est.meta
    thr = resolve_reject_below(thr_given, est)
    ds, dl, plan = _checked_plan(meta, model_dir, data, fresh, seed, delta)
    _check_fits(est, meta, plan, batch_size, out, no_space_check)
    if fresh > 0 or ds is None:  # images rendered here: compiling the kernels is a step of its own
        from percopt_cli.cli.common import prepare_kernels
        from percopt_cli.imaging.render import Renderer
        from percopt_cli.perception.sources import config_from_meta

        prepare_kernels(Renderer.from_config(config_from_meta(meta, str(Path(model_dir) / META_FILE))))
    results = _run(est, plan, dl, thr, quiet=as_json)
    record = _record(model_dir, data, ds, results, meta)
    base = _baseline(record, ds, meta, results[0][0], dl, quiet=as_json) if ds is not None else None
    written = _write(out, force, record, [r for r, _ in results], thr, model_dir, data, ds, base) if out else []
    if as_json:
        typer.echo(json.dumps(record, indent=1))
        return
    _print(record, [r for r, _ in results], model_dir, out, written)


def _check_fits(est, meta: dict, plan, batch_size: int, out: Path | None, no_space_check: bool) -> None:
    """Refuse an evaluation whose memory (or, with --out, disk) does not fit, before any progress bar."""
    from percopt_cli.core import resources
    from percopt_cli.perception.footprint import model_footprint

    size = int(meta["camera"]["size"])
    n_images = sum(n + (n_cal if cal is not None else 0) for _, _, n, cal, n_cal in plan)
    check_resources(resources.evaluate_footprint(
        n_images=n_images, image_shape=(size, size, 3), batch=batch_size,
        infer_per_image=model_footprint(est.model).infer_per_image, out=out), no_space_check)


def _reject_below_option(text: str | None):
    """``--reject-below``: ``perception.reject_below``'s default, a number in [0, 1] or ``auto`` (ArgumentError else)."""
    import contextlib

    from pydantic import ValidationError

    from percopt_cli.core.config import PerceptionConfig
    from percopt_cli.core.errors import ArgumentError

    if text is None:
        return PerceptionConfig().reject_below
    value: str | float = text
    with contextlib.suppress(ValueError):
        value = float(text)
    try:
        return PerceptionConfig(reject_below=value).reject_below
    except ValidationError:
        raise ArgumentError(f"--reject-below {text}: must be a number in [0, 1] or auto") from None


def _checked_plan(meta: dict, model_dir, data: Path | None, fresh: int, seed: int, delta: float | None):
    """``(dataset or None, delta, the sets to evaluate)``: the dataset checked against the model, each
    set's calibration images enough for ``delta`` (default: the model's)."""
    from percopt_cli.io.dataset import open_dataset
    from percopt_cli.perception.model import META_FILE
    from percopt_cli.perception.train import check_calibration_size

    ds = None
    if data is not None:
        ds = open_dataset(data, verify=True)
        _check_dataset(meta, ds, Path(model_dir) / META_FILE, data)
    dl = float(delta if delta is not None else meta.get("eps_hat", {}).get("delta", 0.01))
    plan = _sets(meta, ds, model_dir, fresh, seed)
    for name, _b, _n, cal, n_cal in plan:
        check_calibration_size(n_cal, dl, "--delta", "the calibration split" if cal is not None
                               else f"the evaluated set ({name})")
    return ds, dl, plan


def _run(est, plan, delta: float, thr: float, quiet: bool):
    """Evaluate each set; the own dataset's eps_hat comes from its calibration split."""
    import numpy as np

    from percopt_cli.perception.evaluate import evaluate_set, summarize

    mpp = est._camera.metres_per_pixel
    stored = est.meta.get("eps_hat_levels") or {}
    if not stored and est.meta.get("eps_hat", {}).get("eps_hat_m") is not None:
        e = est.meta["eps_hat"]
        stored = {f"{float(e['delta']):g}": e}
    results = []
    for name, batches, n, cal, _ in plan:
        with progress_bar(f"evaluate: {name}", n, unit="img", enabled=not quiet) as advance:
            res = evaluate_set(est, batches, name, progress=advance)
        summarize(res, mpp, delta, stored, thr)
        if cal is not None:  # reproduce model.json: eps_hat on the calibration split
            from percopt_cli.perception.metrics import EPS_LEVELS, conformal_levels

            cres = evaluate_set(est, cal, "calibration split")
            levels = conformal_levels(cres.errors_m, sorted({*EPS_LEVELS, delta}, reverse=True), mpp)
            res.summary["eps_hat_levels"] = levels
            res.summary["eps_hat"] = levels[f"{delta:g}"]
            res.summary["eps_hat_source"] = f"calibration split ({cres.errors_m.size} images)"
        results.append((res, np.asarray(res.errors_m)))
    return results


def _record(model_dir, data, ds, results, meta) -> dict:
    first = results[0][0]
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
        "sets": [r.to_dict() for r, _ in results],
    }


def _baseline(record: dict, ds, meta: dict, first, delta: float, quiet: bool):
    """The centroid baseline on the dataset set's images (docs/perception-difficulty.md)."""
    from percopt_cli.perception.compare import comparison_rows, evaluate_centroid, evaluation_indices

    test_idx, cal_idx = evaluation_indices(meta, ds)
    with progress_bar("centroid baseline", test_idx.size, unit="img", enabled=not quiet) as advance:
        base = evaluate_centroid(ds, test_idx, cal_idx, delta, progress=advance)
    ips = first.summary.get("images_per_second")
    record["baseline"] = base.to_dict()
    record["comparison"] = comparison_rows(first.summary["metrics"], first.summary["eps_hat"], ips, base)
    return base


def _write(out: Path, force: bool, record: dict, sets, thr: float, model_dir, data, ds, base) -> list[str]:
    from percopt_cli.core.atomic import atomic_dir
    from percopt_cli.perception.figures import errors_histogram, tradeoff_figure, worst_montage
    from percopt_cli.perception.metrics import error_map_figure

    with atomic_dir(out, force=force) as tmp:
        (tmp / "evaluation.json").write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
        errors_histogram(tmp / "errors.png", sets)
        worst_montage(tmp / "worst.png", sets)
        tradeoff_figure(tmp / "confidence.png", sets, thr)
        first = sets[0]
        cam = _camera(record, ds, sets)
        error_map_figure(tmp / "error_map.png", first.positions, first.errors_m, cam,
                         title=f"{Path(model_dir).name} on {first.name}: error over the road")
        if base is not None:
            error_map_figure(tmp / "error_map_centroid.png", base.positions, base.errors_m, cam,
                             title=f"centroid baseline on {Path(data).name}: error over the road")
    return sorted(p.name for p in out.iterdir())


def _camera(record, ds, sets):
    if ds is not None:
        return ds.camera
    from percopt_cli.world.camera import Camera

    cam = json.loads(Path(record["model"], "model.json").read_text())["camera"]
    return Camera(size=int(cam["size"]), center=tuple(cam["center"]), extent=float(cam["extent"]))


def _print(record: dict, sets, model_dir, out, written: list[str]) -> None:
    from percopt_cli.perception.compare import format_table

    for s in sets:
        t = s.summary["tail"]
        console.print(f"[bold]{model_dir}: {s.name}[/bold]")
        console.print(f"  mean {t['mean_px']:.4f} px, p50 {t['p50_px']:.4f}, p99 {t['p99_px']:.4f}, "
                      f"p99.9 {t['p99.9_px']:.4f}, max {t['max_px']:.4f} px; > 1 px {t['share_over_1px']:.2%}, "
                      f"> 2 px {t['share_over_2px']:.2%} ({t['n']:,} images)", highlight=False)
        print_eps(s.summary["eps_hat"])
        lv = s.summary["eps_hat_levels"]
        console.print("  eps_hat per level: " + "; ".join(
            f"delta {k}: " + (f"{v['eps_hat_px']:.3f} px" if v["eps_hat_m"] is not None else f"needs {v['needed']:,} images")
            for k, v in lv.items()), highlight=False)
        cov = s.summary["model_eps_hat_coverage"]
        if cov:
            console.print("  the model's eps_hat covers: " + "; ".join(
                f"delta {k}: {v:.4%}" for k, v in cov.items() if v is not None), highlight=False)
        at = s.summary["confidence"]["at_reject_below"]
        kept = (f"accepted max {at['max_px']:.3f} px, p99.9 {at['p99.9_px']:.3f} px, "
                f"{at['accepted_over_2px']} accepted > 2 px" if at["accepted"] else "none accepted")
        console.print(f"  confidence >= {s.summary['confidence']['reject_below']:g}: {at['rejected_share']:.2%} held; "
                      + kept, highlight=False)
    if "comparison" in record:
        _print_metrics("errors", record["metrics"])
        for line in format_table(record["comparison"]):
            console.print(line, highlight=False)
    if out is not None:
        console.print(f"wrote {', '.join(f'{out}/{n}' for n in written)}")
