"""Benchmark: confidences built from several views, chosen on a calibration set and reported on a test set.

Usage: python benchmarks/bench_confidence.py CALIBRATION.npz TEST.npz [--reject-share 0.0075]

The two files come from ``benchmarks/study_views.py`` (one seed each; the same model). For
every candidate confidence ``mass * mean_v exp(-d_v / r)`` over a set of views ``v`` (``d_v``
the view's disagreement with the image's own estimate, px) it prints, on each set: the
share that must be rejected for the accepted maximum error to reach 2 px, and the accepted
p99.9 and max at 0.5, 1 and 2 % rejected. The threshold is the calibration set's confidence
at ``--reject-share`` (the shipped ``perception.reject_below`` came from this), applied to
the test set unchanged. It also prints the error over all images when the estimate is the
mean or the median of the views (is averaging them worth it?). Pure numpy on the stored
features: no network runs here, so the load does not matter. Not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.perception.confidence import view_cut  # noqa: E402

CANDIDATES = {
    "s22, r 1 (the previous confidence)": (["s22"], 1.0),
    "s22 + mirror, r 2": (["s22", "hflip"], 2.0),
    "s20, s02, s22, r 1": (["s20", "s02", "s22"], 1.0),
    "s20, s02, s22, r 2": (["s20", "s02", "s22"], 2.0),
    "s20, s02, s22 + mirror, r 1": (["s20", "s02", "s22", "hflip"], 1.0),
    "s20, s02, s22 + mirror, r 2 (shipped)": (["s20", "s02", "s22", "hflip"], 2.0),
    "15 shifts + 3 flips, r 2": (None, 2.0),
}
CASCADE = (0.03, 0.1, 0.2, 0.3, 0.5, 1.0)
"""Shares of the calibration set whose mass is below the cut under which the views run (the
shipped ``view_below`` is the 0.5 share, perception/confidence.py VIEW_SHARE; 1: every image)."""
AVERAGES = {"image only": ["s00"], "mean of s00, s22": ["s00", "s22"], "mean of s00 + mirror": ["s00", "hflip"],
            "mean of the shipped 5": ["s00", "s20", "s02", "s22", "hflip"],
            "median of the shipped 5": ["s00", "s20", "s02", "s22", "hflip"]}


def load(path):
    f = np.load(path)
    idx = {str(v): i for i, v in enumerate(f["views"])}
    pix, tp = f["pixel"], f["true_px"]
    return {"idx": idx, "pix": pix, "tp": tp, "err": np.linalg.norm(pix[:, 0] - tp, axis=1),
            "d": np.linalg.norm(pix - pix[:, :1], axis=-1), "mass": f["wmass"][:, 0]}


def confidence(s, names, r):
    cols = [i for v, i in s["idx"].items() if v != "s00"] if names is None else [s["idx"][n] for n in names]
    return s["mass"] * np.mean(np.exp(-s["d"][:, cols] / r), axis=1)


def accepted(err, conf, thr):
    acc = conf >= thr
    a = err[acc]
    return 1 - acc.mean(), np.quantile(a, 0.999), a.max(), int((a > 2).sum())


def need(err, conf):
    bad = err > 2.0
    return float(np.mean(conf <= conf[bad].max())) if bad.any() else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("calibration")
    ap.add_argument("test")
    ap.add_argument("--reject-share", type=float, default=0.0075)
    args = ap.parse_args(argv)
    sets = {"cal": load(args.calibration), "test": load(args.test)}
    for name, s in sets.items():
        e = s["err"]
        print(f"{name}: {e.size} images, {int((e > 2).sum())} off by more than 2 px")
    print(f"\n{'confidence':<40} set  need<=2px | rej  p99.9   max at 0.5 % / 1 % / 2 % | threshold at "
          f"{args.reject_share:.2%} of cal: thr, rejected, p99.9, max, n>2px")
    for label, (names, r) in CANDIDATES.items():
        thr = None
        for name, s in sets.items():
            c, e = confidence(s, names, r), s["err"]
            if thr is None:
                thr = float(np.sort(c)[int(args.reject_share * c.size)])
            rows = [accepted(e, c, float(np.sort(c)[int(q * c.size)]))[1:3] for q in (0.005, 0.01, 0.02)]
            q, p999, mx, nb = accepted(e, c, thr)
            print(f"{label:<40} {name:<4} {need(e, c):8.2%} | " + " / ".join(f"{a:.3f} {b:5.2f}" for a, b in rows)
                  + f" | {thr:.4f} {q:.2%} {p999:.3f} {mx:.2f} {nb}")
    shipped = CANDIDATES["s20, s02, s22 + mirror, r 2 (shipped)"]
    print("\nthe shipped views only where the mass is below the cut m, the calibration set's mass at share q "
          "(perception/confidence.py view_cut, VIEW_SHARE), else the mass; threshold at the cal share as above; "
          "cost = images through the network per image")
    for share in CASCADE:
        m = view_cut(sets["cal"]["mass"], share)
        thr = None
        for name, s in sets.items():
            doubt = s["mass"] < m
            c, e = np.where(doubt, confidence(s, *shipped), s["mass"]), s["err"]
            if thr is None:
                thr = float(np.sort(c)[int(args.reject_share * c.size)])
            q, p999, mx, nb = accepted(e, c, thr)
            print(f"  q {share:<4} m {m:.6f} {name:<4} views on {doubt.mean():6.2%}, cost {1 + 4 * doubt.mean():.2f} | "
                  f"need<=2px {need(e, c):6.2%} | {thr:.4f} {q:.2%} {p999:.3f} {mx:.2f} {nb}")
    print("\nthe estimate itself, all images (px):")
    for label, names in AVERAGES.items():
        for name, s in sets.items():
            p = s["pix"][:, [s["idx"][n] for n in names]]
            est = np.median(p, axis=1) if label.startswith("median") else p.mean(axis=1)
            e = np.linalg.norm(est - s["tp"], axis=1)
            print(f"  {label:<26} {name:<4} mean {e.mean():.4f} p99 {np.quantile(e, 0.99):.3f} "
                  f"p99.9 {np.quantile(e, 0.999):.3f} max {e.max():.2f} >2px {(e > 2).mean():.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
