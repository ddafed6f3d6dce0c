"""A sweep's figures (matplotlib PNG): ``stability_map.png`` over a 2-axis grid, ``sweep.png`` over one axis.

A ``seed`` axis is averaged over (Monte Carlo); the figure is drawn over the other axes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from percopt_cli.core.atomic import atomic_file

from .spec import Axis, SweepPlan, is_number


def draw_figures(plan: SweepPlan, rows: list[dict[str, Any]], out: Path) -> tuple[list[str], list[str]]:
    """stability_map.png for a 2-axis grid, sweep.png for 1 axis (a seed axis is averaged over).

    Returns the names of the files drawn and notes on what was not drawn.
    """
    axes = study_axes(plan)
    if not axes:
        return [], ["no figure: the sweep has only a seed axis"]
    if len(axes) > 2:
        return [], [f"no figure: {len(axes)} axes (figures are drawn for 1 or 2 axes)"]
    import matplotlib

    matplotlib.use("Agg")
    if len(axes) == 2 and plan.spec.mode == "grid":
        path = out / "stability_map.png"
        _stability_map(plan, rows, axes, path)
        return [path.name], []
    if len(axes) == 1:
        path = out / "sweep.png"
        _line_figure(plan, rows, axes[0], path)
        return [path.name], []
    return [], ["no figure: a 2-axis random sweep (figures need a grid)"]


def study_axes(plan: SweepPlan) -> list[Axis]:
    """The axes a figure is drawn over: all but a ``seed`` axis (averaged over as Monte Carlo)."""
    return [a for a in plan.axes if a.path != "seed"]


def _numeric(values: Iterable[Any]) -> bool:
    return all(is_number(v) for v in values)


def _tick(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def grid_stats(plan: SweepPlan, rows: list[dict[str, Any]], axes: list[Axis]):
    """Mean over the seed axis of z_tail and rho per (axis0, axis1) cell; NaN where none ok."""
    shape = tuple(len(a.values) for a in axes)
    lookup = [{v: i for i, v in enumerate(a.values)} for a in axes]
    sums = {k: np.zeros(shape) for k in ("z", "rho_printed", "rho_corrected", "certified")}
    counts = {k: np.zeros(shape) for k in sums}
    diverged = np.zeros(shape, dtype=bool)
    failed = np.zeros(shape, dtype=bool)
    for row in rows:
        idx = tuple(lookup[i][row["values"][a.path]] for i, a in enumerate(axes))
        if row["status"] != "ok":
            failed[idx] = True
            continue
        m, b = row.get("metrics", {}), row.get("bounds", {})
        if m.get("diverged"):
            diverged[idx] = True
        for key, val in (("z", m.get("z_tail")), ("rho_printed", b.get("rho_M1_printed")),
                         ("rho_corrected", b.get("rho_M1_corrected")),
                         ("certified", b.get("certified_corrected"))):
            if val is not None:
                sums[key][idx] += val
                counts[key][idx] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        means = {k: np.where(counts[k] > 0, sums[k] / np.maximum(counts[k], 1), np.nan) for k in sums}
    return means, diverged, failed


def _stability_map(plan: SweepPlan, rows: list[dict[str, Any]], axes: list[Axis], path: Path) -> None:
    import matplotlib.pyplot as plt

    means, diverged, failed = grid_stats(plan, rows, axes)
    z = means["z"]
    ay, ax = axes  # the first axis runs down the rows, the second across the columns
    fig, axp = plt.subplots(figsize=(7.2, 6.2), dpi=110)
    have_z = np.isfinite(z).any()
    if have_z:
        pos = z[np.isfinite(z) & (z > 0)]
        lo = float(pos.min()) if pos.size else 1e-6
        hi = float(np.nanmax(z)) if np.nanmax(z) > lo else lo * 10
        from matplotlib.colors import LogNorm

        im = axp.imshow(np.where(z > 0, z, lo), origin="lower", aspect="auto", cmap="viridis",
                        norm=LogNorm(vmin=lo, vmax=hi), interpolation="nearest")
        fig.colorbar(im, ax=axp, label="tracking error: mean |z_k| over the last half (m)")
    else:
        axp.imshow(np.zeros(z.shape), origin="lower", aspect="auto", cmap="Greys", vmin=0, vmax=1)
    rr, cc = np.nonzero(diverged)
    if rr.size:
        axp.scatter(cc, rr, marker="x", color="red", s=40, label="an episode diverged")
    rr, cc = np.nonzero(failed)
    if rr.size:
        axp.scatter(cc, rr, marker="s", facecolor="none", edgecolor="white", s=60, label="point failed")
    rr, cc = np.nonzero(np.nan_to_num(means["certified"]) >= 0.5)
    if rr.size:
        axp.scatter(cc, rr, marker="o", color="white", edgecolor="black", s=14, label="certified (corrected)")
    handles = _schur_boundaries(axp, means)
    axp.set_xticks(range(len(ax.values)), [_tick(v) for v in ax.values], rotation=45, ha="right", fontsize=8)
    axp.set_yticks(range(len(ay.values)), [_tick(v) for v in ay.values], fontsize=8)
    axp.set_xlabel(ax.path)
    axp.set_ylabel(ay.path)
    n_seed = next((len(a.values) for a in plan.axes if a.path == "seed"), 1)
    extra = f", mean of {n_seed} seeds" if n_seed > 1 else ""
    axp.set_title(f"{plan.spec.name}: empirical tracking error and Theorem 1's Schur boundary{extra}", fontsize=9)
    sc_handles, _ = axp.get_legend_handles_labels()
    if handles or sc_handles:
        axp.legend(handles=sc_handles + handles, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2,
                   fontsize=7, frameon=False)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _schur_boundaries(axp: Any, means: dict[str, np.ndarray]) -> list[Any]:
    """The contour rho(M1) = 1 of each variant (or a legend line saying it is not on the grid)."""
    from matplotlib.lines import Line2D

    handles = []
    for key, color, style in (("rho_printed", "orange", "--"), ("rho_corrected", "deeppink", "-")):
        rho = means[key]
        variant = key.split("_", 1)[1]
        if np.isfinite(rho).sum() >= 4 and min(rho.shape) >= 2 and np.nanmin(rho) < 1 < np.nanmax(rho):
            axp.contour(np.arange(rho.shape[1]), np.arange(rho.shape[0]), np.nan_to_num(rho, nan=np.inf),
                        levels=[1.0], colors=[color], linestyles=[style], linewidths=2)
            handles.append(Line2D([], [], color=color, linestyle=style, label=f"rho(M1) = 1, {variant}"))
        elif np.isfinite(rho).any():
            state = "Schur everywhere" if np.nanmax(rho) < 1 else "Schur nowhere"
            handles.append(Line2D([], [], color=color, linestyle=style, label=f"{variant}: {state} on this grid"))
    return handles


def _line_figure(plan: SweepPlan, rows: list[dict[str, Any]], axis: Axis, path: Path) -> None:
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["status"] == "ok"]
    groups: dict[Any, list[dict[str, Any]]] = {}
    for r in ok:
        groups.setdefault(r["values"][axis.path], []).append(r)
    xs = sorted(groups, key=lambda v: (not is_number(v), v if is_number(v) else str(v)))
    numeric = _numeric(xs)
    pos = xs if numeric else list(range(len(xs)))

    def series(fn: Callable[[dict[str, Any]], Any]) -> np.ndarray:
        out = []
        for x in xs:
            vals = [fn(r) for r in groups[x]]
            vals = [v for v in vals if v is not None]
            out.append(float(np.mean(vals)) if vals else np.nan)
        return np.array(out)

    fig, axp = plt.subplots(figsize=(7.0, 4.4), dpi=110)
    z_tail = series(lambda r: r.get("metrics", {}).get("z_tail"))
    z_max = series(lambda r: r.get("metrics", {}).get("z_max"))
    if np.isfinite(z_tail).any():
        axp.plot(pos, z_tail, "o-", color="C0", label="simulated: mean |z_k|, last half")
        axp.plot(pos, z_max, "s:", color="C0", alpha=0.6, label="simulated: max |z_k|")
    for variant, color, style in (("printed", "C1", "--"), ("corrected", "C3", "-")):
        rad = series(lambda r, v=variant: r.get("bounds", {}).get(f"radius_{v}"))
        if np.isfinite(rad).any():
            axp.plot(pos, rad, style, color=color, marker=".", label=f"bound ({variant}): asymptotic radius")
    yvals = np.concatenate([z_tail, z_max])
    if np.isfinite(yvals).any() and np.nanmin(np.where(yvals > 0, yvals, np.nan)) > 0:
        axp.set_yscale("log")
    cert = series(lambda r: r.get("bounds", {}).get("certified_corrected"))
    if np.isfinite(cert).any() and numeric and len(pos) > 1:
        for x, c in zip(pos, cert):
            if c == 1.0:
                axp.axvline(x, color="C3", alpha=0.08, linewidth=8)
    if axis.kind in ("logspace", "loguniform") and numeric:
        axp.set_xscale("log")
    if not numeric:
        axp.set_xticks(pos, [str(x) for x in xs])
    axp.set_xlabel(axis.path)
    axp.set_ylabel("|z_k| (m)")
    axp.set_title(f"{plan.spec.name}: tracking error and Theorem 1's bound (shaded: certified, corrected)",
                  fontsize=9)
    axp.grid(True, alpha=0.3)
    axp.legend(fontsize=7)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
