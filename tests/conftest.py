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


# --------------------------------------------------------------------------- the slow lane

#: Tests of other helpers' files that ``make test-fast`` (``-m "not slow"``) skips: each took
#: more than ~3 s on 2 cores (a full ``--durations`` run, 2026-12-25), or kills subprocesses,
#: compiles cold or builds a package. ``file::test`` marks every parameter of the test,
#: ``file::test[id]`` one; ``file`` alone the whole file. Listed here rather than as
#: decorators so the files' owners merge nothing; ``tests/test_layers.py`` checks that
#: every entry still names a test. New slow tests take ``@pytest.mark.slow`` in their file.
SLOW_TESTS = (
    "test_packaging.py",
    "test_fuzz_config.py::test_every_mutant_of_the_shipped_configs_answers_cleanly",
    "test_cli_train.py::test_ctrl_c_saves_a_checkpoint_exits_130_and_resume_matches_an_uninterrupted_run",
    "test_cli_train.py::test_train_without_data_renders_fresh_images_and_evaluate_reads_them_back",
    "test_cli_train.py::test_evaluate_on_a_fresh_dataset_writes_the_error_map",
    "test_resources.py::test_a_runs_peak_memory_is_under_its_estimate",
    "test_resources.py::test_the_networks_working_memory_is_under_its_estimate",
    "test_backends.py::test_simulate_threads_reach_torch_loaded_after_the_option",
    "test_backends.py::test_int8_is_quantized_and_close_to_eager_on_images_like_its_calibration",
    "test_backends.py::test_lossless_backends_agree_with_eager_on_every_output_and_batch_size[winograd-heatmap-0]",
    "test_gate.py::test_the_unicycle_never_moves_farther_than_its_displacement_bound",
    "test_bounds.py::test_unicycle_J_matches_brute_force_over_headings",
    "test_cli_sweep.py::test_local_pool_and_dask_localcluster_give_exactly_the_sequential_rows",
    "test_cli_sweep.py::test_resume_after_a_killed_run_completes_the_missing_points_only",
    "test_dataset.py::test_an_interrupted_write_leaves_nothing_that_looks_complete",
    "test_train.py::test_fresh_training_is_deterministic_and_a_resumed_run_reaches_the_same_bytes",
    "test_train.py::test_tiny_model_learns_positions_below_one_pixel",
    "test_train.py::test_fresh_training_learns_the_paper_images",
    "test_train.py::test_resume_after_an_interruption_reaches_the_uninterrupted_weights",
    "test_locks.py::test_two_gen_data_into_one_out_exactly_one_wins",
    "test_simulate.py::test_rk4_and_scipy_agree_on_the_default_scene",
    "test_sweep.py::test_sequential_local_pool_and_dask_give_the_same_rows",
    "test_photometric.py::test_each_stage_is_its_formula_and_the_pass_is_the_stages_in_turn",
    "test_photometric.py::test_the_fused_run_draws_the_bytes_of_the_effects_one_by_one",
    "test_certificate.py::test_bounds_mcap_carries_every_bound_on_the_run_time_axis",
    "test_sweep_executors.py::test_the_real_point_function_gives_the_same_rows_on_every_executor",
    "test_cli_gen_data.py::test_python_dash_m_names_the_program_percopt",
    "test_examples.py::test_example_runs",
    "test_cli_bounds.py::test_end_to_end_with_a_simulated_lti_run",
)


def _slow(nodeid: str) -> bool:
    path, _, name = nodeid.partition("::")
    file = path.rsplit("/", 1)[-1]
    for entry in SLOW_TESTS:
        f, _, test = entry.partition("::")
        if f == file and (not test or name == test or ("[" not in test and name.split("[")[0] == test)):
            return True
    return False


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _slow(item.nodeid):
            item.add_marker(pytest.mark.slow)
