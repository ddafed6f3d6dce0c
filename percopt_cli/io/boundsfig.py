"""``bounds.png``: every episode's ``|z_k|`` under each bound of Theorem 1, and ``|z(t)|`` between
samples; drawn by ``percopt bounds`` and again by ``percopt report`` from bounds.mcap."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from percopt_cli.core.atomic import atomic_file

__all__ = ["COLORS", "plot_bounds"]

COLORS = {"printed": "tab:red", "corrected": "tab:blue", "tight": "tab:green", "scheduled": "tab:olive",
          "run_corrected": "tab:purple", "run_tight": "tab:pink", "a_posteriori": "tab:orange"}


def plot_bounds(target: Path, t: np.ndarray, sequences: dict[str, np.ndarray], z_norm: np.ndarray | None,
                dense: tuple[np.ndarray, np.ndarray, np.ndarray] | None, betas: dict[str, float],
                uncertified: list[str]) -> None:
    """``bounds.png``: every episode's ``|z_k|`` under each bound (log scale); below, ``|z(t)|`` between samples."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = 2 if dense is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(8, 4 * rows), dpi=120, squeeze=False)
    ax = axes[0, 0]
    if z_norm is not None:
        for e in range(min(z_norm.shape[0], 200)):
            ax.plot(t, z_norm[e], color="0.3", lw=0.6, alpha=0.4, label="simulated |z_k|" if e == 0 else None)
    for name, seq in sequences.items():
        ax.plot(t[: seq.size], seq[: t.size], color=COLORS.get(name, "k"), lw=1.5, label=name)
    if uncertified:
        ax.text(0.99, 0.02, "no bound from " + ", ".join(uncertified) + " (certifies nothing: see the table)",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=8, color="tab:red")
    ax.set_title("Theorem 1: simulated tracking error and bounds")
    if dense is not None:
        dt, dz, k = dense
        bx = axes[1, 0]
        bx.plot(dt, dz, color="0.3", lw=0.7, label="|z(t)| (dense path, episode 0)")
        for name, seq in sequences.items():
            if not name.endswith("printed"):  # the printed variant makes no claim between samples
                bx.step(t[: seq.size], seq[: t.size] + betas.get(name, 0.0), where="post", color=COLORS.get(name, "k"),
                        lw=1.2, label=f"{name} between samples")
        bx.set_title("between samples (Theorem 2): |z(t)| <= bound_k + beta on [t_k, t_k+1)")
    for a in axes[:, 0]:
        a.set_yscale("log")
        a.set_xlabel("t [s]")
        a.set_ylabel("|z|")
        a.grid(True, which="both", alpha=0.3)
        a.legend(loc="best", fontsize=7)
    fig.tight_layout()
    with atomic_file(target) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
