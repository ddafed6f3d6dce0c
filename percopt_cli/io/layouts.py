"""Foxglove layouts: one for a run.mcap that adapts to its episodes, one for train.mcap.

``percopt foxglove-layout [RUN.mcap | --episodes N] [--train] > layout.json`` prints them;
Foxglove imports the file (*Layout* -> *Import from file*). The run layout is the template
``foxglove_layout.json`` beside this module (the 3D scene, the camera, ``|z_k|``, the
tracking error, the bounds) with the all-episodes plot drawn for the episodes the run has
(at most :data:`MAX_PLOTTED`); ``docs/foxglove-layout.json`` is the layout of a 4-episode run.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

__all__ = ["run_layout", "train_layout", "layout_json", "episodes_of", "MAX_PLOTTED"]

MAX_PLOTTED = 8
"""The all-episodes plot draws at most this many episodes (``/episodes.z_norm[e]``)."""

TEMPLATE = Path(__file__).with_name("foxglove_layout.json")
COLORS = ("#1f5fd6", "#6aa0ff", "#a05fd6", "#40c0c0", "#d65f1f", "#5fd61f", "#d61f8c", "#8c8c8c")


def _plot(title: str, paths: list[tuple[str, str, str]]) -> dict[str, Any]:
    return {"title": title, "paths": [{"value": v, "enabled": True, "timestampMethod": "receiveTime", "label": label,
                                       "color": color} for v, label, color in paths],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240}


def run_layout(episodes: int = 4) -> dict[str, Any]:
    """The layout of a run with ``episodes`` episodes (the all-episodes plot draws ``min(episodes, 8)``)."""
    layout = json.loads(TEMPLATE.read_text())
    shown = max(1, min(int(episodes), MAX_PLOTTED))
    paths = [(f"/episodes.z_norm[{e}]", f"|z_k| episode {e}", COLORS[e]) for e in range(shown)]
    paths.append(("/oracle/episodes.z_norm[0]", "|z_k| episode 0, perfect state", "#f2c200"))
    last = "episode 0" if shown == 1 else f"episodes 0-{shown - 1}"
    layout["configById"]["Plot!percopt-all"] = _plot(f"|z_k| of {last} (/episodes.z_norm[e])", paths)
    return layout


def train_layout() -> dict[str, Any]:
    """The layout of a train.mcap: the loss, the learning rate and the validation error (mean, p99, max)."""
    loss = _plot("training loss (/train/loss.loss)", [("/train/loss.loss", "loss", "#1f5fd6")])
    lr = _plot("learning rate (/train/loss.lr)", [("/train/loss.lr", "lr", "#a05fd6")])
    val = _plot("validation error, metres (/val/error)", [
        ("/val/error.mean_m", "mean", "#1f5fd6"), ("/val/error.p99_m", "p99", "#d65f1f"),
        ("/val/error.max_m", "max", "#8c8c8c")])
    base = json.loads(TEMPLATE.read_text())
    return {"configById": {"Plot!percopt-loss": loss, "Plot!percopt-lr": lr, "Plot!percopt-val": val},
            "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": copy.deepcopy(base["playbackConfig"]),
            "layout": {"direction": "column", "first": "Plot!percopt-loss",
                       "second": {"direction": "column", "first": "Plot!percopt-val", "second": "Plot!percopt-lr",
                                  "splitPercentage": 70}, "splitPercentage": 40}}


def episodes_of(run_mcap: Path) -> int:
    """How many episodes a run.mcap logged in full (its ``/episode_N`` topics)."""
    from mcap.reader import make_reader

    with open(run_mcap, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None:
        from percopt_cli.core.errors import DataError

        raise DataError(f"{run_mcap}: no summary (an incomplete run.mcap); give --episodes N instead")
    topics = {c.topic.split("/")[1] for c in summary.channels.values() if c.topic.startswith("/episode_")}
    return len(topics)


def layout_json(layout: dict[str, Any]) -> str:
    """The layout as the text Foxglove imports (two-space indent, a final newline)."""
    return json.dumps(layout, indent=2) + "\n"
