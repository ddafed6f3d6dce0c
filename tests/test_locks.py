"""One writer per output: the lock beside the target, taken before the target is checked."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.atomic import PARTIAL_TAG, lock_path, output_lock, partial_name, remove_stale_partials
from percopt_cli.core.errors import ArgumentError, BusyError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"
PAPER = ROOT / "configs" / "paper.yaml"

HOLD = """
import os, sys, time
from percopt_cli.core.atomic import output_lock
with output_lock(sys.argv[1]):
    if len(sys.argv) > 2:
        r, w = os.pipe()
        if os.fork() == 0:  # a forked child (a gen-data worker) outlives its parent
            os.write(w, b"1")  # past fork(): its at-fork hooks have run
            time.sleep(60)
            os._exit(0)
        os.read(r, 1)  # the child runs (on a loaded machine it may start late)
    print("held", flush=True)
    time.sleep(60)
"""


@contextlib.contextmanager
def holder(target: Path, fork: bool = False):
    """Another process holding the lock of ``target``; yields it (killed -9 at the end)."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(target), *(["fork"] if fork else [])],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        yield p
    finally:
        with contextlib.suppress(ProcessLookupError):
            p.kill()
        p.wait()


def busy_line(target: Path, pid: int) -> str:
    return f"{target} is being written by another percopt process (pid {pid}); wait for it or choose another --out"


def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path):
    target = tmp_path / "out"
    with holder(target) as p:
        assert lock_path(target).read_text().strip() == str(p.pid)
        with pytest.raises(BusyError) as exc:
            with output_lock(target):
                pass
        assert exc.value.problems == (busy_line(target, p.pid),)


def test_a_killed_writers_lock_is_taken_over(tmp_path):
    target = tmp_path / "out"
    with holder(target) as p:
        p.send_signal(signal.SIGKILL)
        p.wait()
        assert lock_path(target).exists()  # the file stays; the flock died with the process
        with output_lock(target):
            assert lock_path(target).read_text().strip() == str(os.getpid())
    assert list(tmp_path.iterdir()) == []  # released: the lock file is gone


def test_a_forked_child_does_not_keep_its_parents_lock(tmp_path):
    """gen-data forks its renderers: if the parent is killed, its lock must go with it."""
    target = tmp_path / "out"
    with holder(target, fork=True) as p:
        p.send_signal(signal.SIGKILL)
        p.wait()
        with output_lock(target):  # the child still sleeps, and holds nothing
            pass


def test_the_lock_is_reentrant_in_one_process_and_leaves_nothing(tmp_path):
    target = tmp_path / "out"
    with output_lock(target):
        with output_lock(target):
            assert lock_path(target).exists()
        assert lock_path(target).exists()
    assert list(tmp_path.iterdir()) == []


def test_a_missing_parent_is_one_line(tmp_path):
    with pytest.raises(ArgumentError, match="parent directory .* does not exist"):
        with output_lock(tmp_path / "no" / "out"):
            pass


COUNT = """
import sys, time
from pathlib import Path
from percopt_cli.core.atomic import output_lock
from percopt_cli.core.errors import BusyError
target, counter = Path(sys.argv[1]), Path(sys.argv[2])
done = 0
while done < 40:
    try:
        with output_lock(target):
            n = int(counter.read_text())  # read-modify-write: wrong unless exclusive
            time.sleep(0.0005)
            counter.write_text(str(n + 1))
        done += 1
    except BusyError:
        time.sleep(0.0002)
"""


def test_many_writers_take_turns_exactly(tmp_path):
    """Four processes lock, read-modify-write and release 40 times each: the count is exact,
    through the lock file's unlink and re-creation between holders."""
    counter = tmp_path / "count"
    counter.write_text("0")
    procs = [subprocess.Popen([sys.executable, "-c", COUNT, str(tmp_path / "out"), str(counter)]) for _ in range(4)]
    assert [p.wait(timeout=300) for p in procs] == [0, 0, 0, 0]
    assert counter.read_text() == "160"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["count"]


def test_stale_partials_of_dead_writers_are_removed_and_live_or_resumable_ones_kept(tmp_path):
    target = tmp_path / "out"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = target.with_name(f".out{PARTIAL_TAG}{dead.pid}-0123abcd")
    stale.mkdir()
    (stale / "half").write_text("x")
    resumable = target.with_name(f".out{PARTIAL_TAG}{dead.pid}-89abcdef")
    resumable.mkdir()
    (resumable / "checkpoint.pt").write_text("x")
    mine = partial_name(target)
    mine.mkdir()
    sweep_dir = target.with_name(".out.partial-sweep")
    sweep_dir.mkdir()
    other = tmp_path / f".other{PARTIAL_TAG}{dead.pid}-00000000"
    other.mkdir()
    removed = remove_stale_partials(target, keep=lambda p: (p / "checkpoint.pt").exists())
    assert removed == [stale]
    assert {p.name for p in tmp_path.iterdir()} == {resumable.name, mine.name, sweep_dir.name, other.name}


# ------------------------------------------------------------------ every writer takes it


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    res = invoke("simulate", CONFIG, "--out", out, "--set", "simulation.horizon=6", "--episodes", "1")
    assert res.exit_code == 0, res.stderr
    return out


@pytest.mark.parametrize("command", ["gen-data", "simulate", "train", "evaluate", "report", "sweep"])
def test_every_writer_of_an_output_is_refused_while_another_writes_it(command, tmp_path, small_run, tiny_dataset):
    target = tmp_path / "out"
    sweep_file = tmp_path / "s.yaml"
    sweep_file.write_text(f"base: {CONFIG}\naxes:\n  controller.eta: [0.1, 0.2]\n")
    args = {
        "gen-data": ["gen-data", CONFIG, "--out", target, "--n", "10"],
        "simulate": ["simulate", CONFIG, "--out", target, "--set", "simulation.horizon=3"],
        "train": ["train", PAPER, "--data", tiny_dataset, "--out", target, "--epochs", "1", "--quiet"],
        "evaluate": ["evaluate", tmp_path / "model", "--data", tiny_dataset, "--out", target],  # the lock comes first
        "report": ["report", small_run, "--out", target],
        "sweep": ["sweep", sweep_file, "--out", target, "--scheduler", "sequential"],
    }[command]
    with holder(target) as p:
        res = invoke(*args)
        left = sorted(q.name for q in tmp_path.iterdir())
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [f"error: {busy_line(target, p.pid)}"], res.stderr
    assert left == [".out.lock", "s.yaml"]  # the holder's lock file, and nothing of the refused writer


GEN = [sys.executable, "-m", "percopt_cli", "gen-data", str(PAPER), "--workers", "1", "--threads", "1"]


def test_two_gen_data_into_one_out_exactly_one_wins(tmp_path):
    """The issue's case: both used to exit 0 and report success, with one output left."""
    out = tmp_path / "D"
    first = subprocess.Popen([*GEN, "--n", "4000", "--out", str(out)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not lock_path(out).exists():  # the first holds the lock (it renders for seconds)
            assert first.poll() is None and time.monotonic() < deadline, first.communicate()
            time.sleep(0.05)
        second = subprocess.run([*GEN, "--n", "10", "--out", str(out)], capture_output=True, text=True)
        f_out, f_err = first.communicate(timeout=300)
    finally:
        with contextlib.suppress(ProcessLookupError):
            first.kill()
    assert first.returncode == 0, f_err
    assert second.returncode == 2
    assert second.stderr.strip().splitlines() == [f"error: {busy_line(out, first.pid)}"]
    check = subprocess.run([sys.executable, "-m", "percopt_cli", "gen-data", "--verify", str(out)],
                           capture_output=True, text=True)
    assert check.returncode == 0 and "4000 images" in check.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D"]


def test_outputs_do_not_race_between_check_and_rename_in_one_script(tmp_path):
    """The API: write_dataset holds the lock from its check to its rename."""
    script = textwrap.dedent(f"""
        from percopt_cli.core.config import load_config
        from percopt_cli.io.dataset import write_dataset
        write_dataset(load_config({str(PAPER)!r}), {str(tmp_path / 'D')!r}, n=3000, workers=1)
    """)
    first = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    try:
        while not lock_path(tmp_path / "D").exists():
            assert first.poll() is None, first.communicate()
            time.sleep(0.05)
        from percopt_cli.core.config import load_config
        from percopt_cli.io.dataset import write_dataset

        with pytest.raises(BusyError):
            write_dataset(load_config(PAPER), tmp_path / "D", n=10, workers=1)
        assert first.wait(timeout=300) == 0
    finally:
        with contextlib.suppress(ProcessLookupError):
            first.kill()


# ------------------------------------------------------------------ never through a link (issue 33)


def test_a_symlinked_lock_file_is_refused_and_its_target_untouched(tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("the user's words\n")
    target = tmp_path / "out"
    os.symlink(precious, lock_path(target))
    with pytest.raises(ArgumentError, match=r"the lock file .*\.out\.lock is a symbolic link; percopt never writes"):
        with output_lock(target):
            pass
    assert precious.read_text() == "the user's words\n"
    assert lock_path(target).is_symlink()  # left as it was: not ours to remove


def test_a_dangling_symlink_lock_is_not_followed_to_create_a_file(tmp_path):
    target = tmp_path / "out"
    os.symlink(tmp_path / "elsewhere", lock_path(target))
    res = invoke("simulate", CONFIG, "--out", target, "--set", "simulation.horizon=3")
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines()[0].endswith("is a symbolic link; percopt never writes through one "
                                                       "(remove it if it is not yours)"), res.stderr
    assert not (tmp_path / "elsewhere").exists() and not target.exists()


def test_a_hard_linked_lock_file_is_refused_and_its_target_untouched(tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("the user's words\n")
    target = tmp_path / "out"
    os.link(precious, lock_path(target))
    with pytest.raises(ArgumentError, match="is a hard link to another file"):
        with output_lock(target):
            pass
    assert precious.read_text() == "the user's words\n"
