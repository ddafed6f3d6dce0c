"""A worker that returns garbage for a point: the point is an error row, the sweep goes on."""

from __future__ import annotations

import math

import pytest

from percopt_cli.runs.sweep.executors import SchedulerSpec, open_executor, stream_rows
from percopt_cli.runs.sweep.points import checked_row
from percopt_cli.runs.sweep.results import json_line

TASK = {"index": 3, "hash": "abc", "values": {"x": 1}, "config": {}, "compute": {}}
GOOD = {"index": 3, "hash": "abc", "values": {"x": 1}, "status": "ok", "error": None, "metrics": {}, "bounds": {},
        "seconds": 0.0}


@pytest.mark.parametrize("row", [None, 42, "text", [GOOD], {**GOOD, "hash": "other"}, {**GOOD, "index": 4},
                                 {**GOOD, "status": "fine"}, {**GOOD, "metrics": [1]}, {"index": 3},
                                 {**GOOD, "metrics": {"z": math.nan}}, {**GOOD, "metrics": {"z": object()}}])
def test_garbage_from_a_worker_is_an_error_row(row):
    got = checked_row(row, TASK)
    assert got["status"] == "error" and got["index"] == 3 and got["hash"] == "abc"
    assert "not this point's row" in got["error"] and "\n" not in got["error"]
    json_line(got)  # it can be written


def test_a_real_row_passes_unchanged():
    assert checked_row(dict(GOOD), TASK) == GOOD


def test_the_sequential_executor_checks_what_the_point_function_returns():
    with open_executor(SchedulerSpec("sequential")) as ex:
        (row,) = list(stream_rows(ex, lambda task: "garbage", [TASK]))
    assert row["status"] == "error" and "the worker returned str 'garbage'" in row["error"]
