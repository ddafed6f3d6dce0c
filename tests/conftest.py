"""Shared fixtures: the default experiment file and small configs built from it."""

from __future__ import annotations

from pathlib import Path

import pytest

from percopt_cli.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"


@pytest.fixture
def config_path() -> Path:
    """The paper's experiment file, configs/roundabout.yaml."""
    return CONFIG


@pytest.fixture
def small_cfg():
    """The default experiment with small dataset shards and chunks (several of each for a few hundred images)."""
    return load_config(CONFIG, ["dataset.shard_size=150", "dataset.chunk_size=64", "dataset.workers=1"])


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 300-image dataset of the default experiment (written once per session); returns its directory."""
    from percopt_cli.dataset import write_dataset

    cfg = load_config(CONFIG, ["dataset.shard_size=128", "dataset.chunk_size=64"])
    out = tmp_path_factory.mktemp("data") / "tiny"
    write_dataset(cfg, out, n=300, workers=1)
    return out
