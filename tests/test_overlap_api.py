"""The Python API keeps the CLI's rule: an output never equals, contains or lies inside an input
(issue 33). Each call is refused before anything is read or removed; the input survives."""

from pathlib import Path

import pytest

import percopt_cli as pc
from percopt_cli.core.errors import ArgumentError


def _precious(d: Path) -> Path:
    d.mkdir(parents=True)
    f = d / "keep.txt"
    f.write_text("the user's file")
    return f


@pytest.mark.parametrize("out", ["same", "inside"])
def test_pc_train_refuses_an_out_over_its_dataset(tmp_path, out):
    data = tmp_path / "data"
    keep = _precious(data)
    target = data if out == "same" else data / "model"
    with pytest.raises(ArgumentError, match="dataset"):
        pc.train(pc.load_config(None), out=target, data=data, steps=1, force=True)
    assert keep.read_text() == "the user's file" and not (data / "model").exists()


def test_evaluate_refuses_an_out_that_is_the_model_directory(tmp_path):
    from percopt_cli.perception.evaluate import evaluate

    model = tmp_path / "model"
    keep = _precious(model)
    with pytest.raises(ArgumentError, match="model directory"):
        evaluate(None, model, fresh=10, out=model, force=True)
    assert keep.read_text() == "the user's file"


def test_a_run_directory_is_never_written_over_the_model(tmp_path):
    from percopt_cli.io.rundir import write_run_dir

    model = tmp_path / "model"
    keep = _precious(model)
    with pytest.raises(ArgumentError, match="contains the model directory"):
        write_run_dir(tmp_path, None, None, force=True, model_dir=model)
    assert keep.read_text() == "the user's file"
