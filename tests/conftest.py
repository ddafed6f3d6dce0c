"""Shared fixtures: the paper's experiment file (configs/paper.yaml) and small configs built from it.

configs/roundabout.yaml (the default experiment) renders at ``realistic``; the renderer,
dataset and estimator tests run on the paper's easy images, configs/paper.yaml (the same
experiment at ``render.difficulty: paper``), which ``CONFIG`` names."""

from __future__ import annotations

from pathlib import Path

import pytest

from percopt_cli.core.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "paper.yaml"
DEFAULT_CONFIG = ROOT / "configs" / "roundabout.yaml"


@pytest.fixture
def config_path() -> Path:
    """The paper's experiment file, configs/paper.yaml (the paper's easy images)."""
    return CONFIG


@pytest.fixture
def small_cfg():
    """The default experiment with small dataset shards and chunks (several of each for a few hundred images)."""
    return load_config(CONFIG, ["dataset.shard_size=150", "dataset.chunk_size=64", "dataset.workers=1"])


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 300-image dataset of the default experiment (written once per session); returns its directory."""
    from percopt_cli.io.dataset import write_dataset

    cfg = load_config(CONFIG, ["dataset.shard_size=128", "dataset.chunk_size=64"])
    out = tmp_path_factory.mktemp("data") / "tiny"
    write_dataset(cfg, out, n=300, workers=1)
    return out


@pytest.fixture
def one_torch_thread():
    """One torch thread per test process: the suite runs under xdist on a shared 2-core machine."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
