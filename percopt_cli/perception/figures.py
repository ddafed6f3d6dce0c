"""The figures of ``percopt evaluate``: error histogram, worst images, confidence trade-off (matplotlib PNG).

No torch here. Every function takes evaluated sets (:class:`~percopt_cli.perception.evaluate.SetResult`)
and writes one PNG without a timestamp in its metadata, so the same inputs give the same bytes.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["errors_histogram", "worst_montage", "tradeoff_figure"]

_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def errors_histogram(path, sets: list) -> None:
    """``errors.png``: the error distribution of each set, px, with a log count axis and 1 / 2 px marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    top = max([float(s.errors_px.max()) for s in sets if s.errors_px.size] + [2.5])
    bins = np.linspace(0.0, math.ceil(top * 10) / 10 + 0.1, 120)
    for s, col in zip(sets, _COLOURS, strict=False):
        if not s.errors_px.size:
            continue
        t = s.summary.get("tail", {})
        label = (f"{s.name}: n {t.get('n', 0):,}, mean {t.get('mean_px', 0):.3f}, p99 {t.get('p99_px', 0):.2f}, "
                 f"p99.9 {t.get('p99.9_px', 0):.2f}, max {t.get('max_px', 0):.2f} px")
        ax.hist(s.errors_px, bins=bins, histtype="step", color=col, label=label, linewidth=1.2)
    for x in (1.0, 2.0):
        ax.axvline(x, color="0.5", linestyle=":", linewidth=1)
    ax.set_yscale("log")
    ax.set_xlabel("position error |p_hat - x| (px)")
    ax.set_ylabel("images (log scale)")
    ax.set_title("error distribution")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)


def worst_montage(path, sets: list, k: int = 25, zoom: int = 4) -> None:
    """``worst.png``: the ``k`` worst images of all sets (largest error first), true and estimated position marked.

    Green circle: the true position; magenta cross: the estimate; the caption gives the
    error (px), the confidence and the set.
    """
    plt = _plt()
    items = []
    for s in sets:
        px = s.errors_px
        for j, i in enumerate(s.worst_index):
            items.append((float(px[i]), s, j, int(i)))
    items.sort(key=lambda t: -t[0])
    items = items[:k]
    cols = 5
    rows = max(1, math.ceil(len(items) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 2.3, rows * 2.55), dpi=100, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (err, s, j, i) in zip(axes.ravel(), items, strict=False):
        img = s.worst_images[j]
        ax.imshow(np.repeat(np.repeat(img, zoom, axis=0), zoom, axis=1), interpolation="nearest")
        tu, tv = (s.true_px[i] + 0.5) * zoom - 0.5
        eu, ev = (s.est_px[i] + 0.5) * zoom - 0.5
        ax.plot([tu], [tv], "o", markerfacecolor="none", markeredgecolor="#00ff00", markersize=9, markeredgewidth=1.2)
        ax.plot([eu], [ev], "x", color="#ff00ff", markersize=8, markeredgewidth=1.5)
        ax.set_title(f"{err:.1f} px, conf {s.confidence[i]:.2f}\n{s.name[:28]}", fontsize=7)
    fig.suptitle("worst images: o true position, x estimate", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)


def tradeoff_figure(path, sets: list, reject_below: float) -> None:
    """``confidence.png``: worst and p99.9 accepted error against the rejected share, per set."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for s, col in zip(sets, _COLOURS, strict=False):
        rows = s.summary.get("confidence", {}).get("tradeoff", [])
        if not rows:
            continue
        x = [max(r["rejected_share"], 1e-5) * 100 for r in rows]
        ax.plot(x, [r["max_px"] for r in rows], "-o", color=col, markersize=3, label=f"{s.name}: max accepted")
        ax.plot(x, [r["p99.9_px"] for r in rows], "--", color=col, label=f"{s.name}: p99.9 accepted")
        at = s.summary["confidence"]["at_reject_below"]
        if not at["accepted"]:  # every image held: no accepted error to mark
            continue
        ax.plot([max(at["rejected_share"], 1e-5) * 100], [at["max_px"]], "*", color=col, markersize=12,
                label=f"reject_below {reject_below:g}: {at['rejected_share']:.2%} held, max {at['max_px']:.2f} px")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axhline(2.0, color="0.5", linestyle=":", linewidth=1)
    ax.set_xlabel("rejected share of images (%, least confident first)")
    ax.set_ylabel("accepted error (px)")
    ax.set_title("confidence: rejected share vs worst accepted error")
    ax.legend(fontsize=6.5)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
