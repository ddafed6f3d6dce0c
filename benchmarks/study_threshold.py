"""Study: what ``perception.reject_below`` holds back, for several models on two sets of fresh images.

Usage: python benchmarks/study_threshold.py MODEL_DIR [MODEL_DIR ...] [--n 20000] [--seeds 0,1]
           [--thresholds 0.6,0.65,0.7] [--rule-share 0.0075] [--threads 2] [--config configs/roundabout.yaml]

For each model and each stream seed (seed 0: the images of ``benchmarks/bench_perception_tail.py``;
seed 1: ``percopt evaluate --fresh N --seed 1``'s), it renders ``--n`` fresh images of the
config's scene, runs the model's confidence (``NetworkEstimator.estimate_with_confidence``,
eager fp32) and prints, at every threshold, the rejected share, the accepted p99.9 and max
and how many accepted images are over 2 px. It also prints the confidence at
``--rule-share`` rejected on each set (``percopt evaluate``'s trade-off threshold): the rule that chooses the shipped default
(docs/perception.md, "Confidence"). The numbers do not depend
on the load; the time does. Not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _cells(errors: np.ndarray, conf: np.ndarray, thresholds: list[float]) -> list[str]:
    """One table cell per threshold, from ``percopt evaluate``'s own :func:`reject_summary`."""
    from percopt_cli.perception.evaluate import reject_summary

    out = []
    for t in thresholds:
        r = reject_summary(errors, conf, t)
        out.append(f"{r['rejected_share']:.2%}, all rejected" if not r["accepted"] else
                   f"{r['rejected_share']:.2%}, {r['p99.9_px']:.2f}, {r['max_px']:.2f} px, {r['accepted_over_2px']}")
    return out


def common_args(ap: argparse.ArgumentParser) -> None:
    """The arguments both studies take (this one and ``study_confident.py``)."""
    ap.add_argument("--n", type=int, default=20_000, help="fresh images per set")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", type=Path, default=ROOT / "configs/roundabout.yaml")


def fresh_results(model: Path, cfg, n: int, seed: int):
    """``EvalResult`` of ``model`` (eager fp32, its confidence) on ``n`` fresh images of stream seed ``seed``."""
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    est = NetworkEstimator.load(model, cfg, backend="eager")
    return evaluate_set(est, stream(Sampler(cfg), n, seed, KEY_EVAL), f"seed {seed}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--thresholds", default="0.6,0.65,0.7")
    ap.add_argument("--rule-share", type=float, default=0.0075)
    common_args(ap)
    args = ap.parse_args(argv)

    import torch

    from percopt_cli.core.config import load_config
    from percopt_cli.core.machine import cpu_model
    from percopt_cli.perception.evaluate import tradeoff

    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, [])
    thresholds = [float(t) for t in args.thresholds.split(",")]
    print(f"CPU: {cpu_model()}; {args.n:,} fresh images per set; cells: rejected, accepted p99.9, "
          f"accepted max, accepted images over 2 px")
    print("| model | images | " + " | ".join(f"at {t:g}" for t in thresholds) + f" | confidence at {args.rule_share:.2%} |")
    print("|---" * (len(thresholds) + 3) + "|")
    for model in args.models:
        for seed in (int(s) for s in args.seeds.split(",")):
            res = fresh_results(model, cfg, args.n, seed)
            rule = tradeoff(res.errors_px, res.confidence, (args.rule_share,))[0]["threshold"]
            print(f"| {model.name} | seed {seed} | " + " | ".join(_cells(res.errors_px, res.confidence, thresholds))
                  + f" | {rule:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
