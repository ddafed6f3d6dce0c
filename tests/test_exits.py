"""Exit codes that tell the truth: OS errors as one line, capped error lists, signals after
the output is complete (issue 33, items 3 and 5)."""

from __future__ import annotations

import errno
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from percopt_cli.cli.common import MAX_PROBLEMS, fail
from percopt_cli.cli.exits import OS_ERRORS, os_error_line
from percopt_cli.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"
TINY = ["--set", "simulation.horizon=3", "--set", "perception.kind=exact", "--episodes", "1"]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EMFILE, errno.ENAMETOOLONG])
def test_each_os_error_of_the_machine_is_one_line(code):
    line = os_error_line(OSError(code, os.strerror(code), "/v/out/x.npy"))
    assert line == (f"/v/out/x.npy: {OS_ERRORS[code]} ({errno.errorcode[code]}); nothing was written "
                    "(the partial output was removed)")
    assert os_error_line(OSError(errno.ENOENT, "gone")) is None  # not the machine's: a bug surfaces
    assert os_error_line(ValueError("x")) is None


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EMFILE, errno.ENAMETOOLONG])
def test_a_failed_write_mid_run_is_one_line_exit_2_and_leaves_nothing(code, tmp_path, monkeypatch):
    import percopt_cli.io.runlog as runlog

    def full(path, *a, **k):
        Path(path).write_bytes(b"half a log")  # a partial file, then the device refuses
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(runlog, "write_run", full)
    res = CliRunner().invoke(app, ["simulate", str(PAPER), "--out", str(tmp_path / "run"), *TINY],
                             catch_exceptions=False)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith(("error", "Traceback"))]
    assert lines == [f"error: {tmp_path}/run/run.mcap: {OS_ERRORS[code]} ({errno.errorcode[code]}); nothing was "
                     "written (the partial output was removed)"], res.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_torch_write_failure_is_one_line():
    assert os_error_line(RuntimeError("[enforce fail at inline_container.cc:664] . PytorchStreamWriter "
                                      "failed writing file data/0: file write failed")).startswith("writing the model")


@pytest.mark.slow
def test_a_real_write_past_the_file_size_limit_is_one_line(tmp_path):
    """A real refusal of the kernel (EFBIG under ``ulimit -f``, as ENOSPC on a full disk): gen-data ends
    with one line, exit 2, nothing left."""

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    res = subprocess.run([sys.executable, "-m", "percopt_cli", "gen-data", str(PAPER), "--out", str(tmp_path / "d"),
                          "--n", "40", "--workers", "1", "--threads", "1"], capture_output=True, text=True,
                         preexec_fn=limit, timeout=120)
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith(("error", "Traceback"))]
    assert res.returncode == 2 and len(lines) == 1 and "(EFBIG)" in lines[0], res.stderr
    assert list(tmp_path.iterdir()) == []


def test_error_lists_are_capped_with_a_count(capsys):
    with pytest.raises(typer.Exit):
        fail(*(f"column {i}: unknown" for i in range(1_000_000)))
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == MAX_PROBLEMS + 1
    assert lines[-1] == f"error: and {1_000_000 - MAX_PROBLEMS:,} more"
    with pytest.raises(typer.Exit):
        fail(*(f"p{i}" for i in range(MAX_PROBLEMS + 1)))  # one more than the cap: shown, not counted
    assert len(capsys.readouterr().err.strip().splitlines()) == MAX_PROBLEMS + 1


# A simulate whose own process is signalled at a chosen moment of its final rename.
SIGNALLED = textwrap.dedent("""
    import os, signal, sys
    import percopt_cli.core.atomic as atomic
    when, sigs = sys.argv[1], [getattr(signal, s) for s in sys.argv[2].split(",")]
    orig = atomic.replace_onto
    def replace(tmp, target):
        if when == "before":
            for s in sigs: os.kill(os.getpid(), s)
        orig(tmp, target)
        if when == "after":
            for s in sigs: os.kill(os.getpid(), s)
    atomic.replace_onto = replace
    sys.argv = ["percopt", *sys.argv[3:]]
    from percopt_cli.cli.main import main
    main()
""")


@pytest.mark.slow
@pytest.mark.parametrize("sigs", ["SIGINT", "SIGTERM", "SIGINT,SIGTERM"])
def test_a_signal_after_the_rename_is_success_and_before_it_no_output(sigs, tmp_path):
    for when in ("after", "before"):
        out = tmp_path / when
        res = subprocess.run([sys.executable, "-c", SIGNALLED, when, sigs, "simulate", str(PAPER), "--out", str(out),
                              *TINY], capture_output=True, text=True, timeout=120)
        if when == "after":  # complete: exit 0, its last line printed, no "interrupted", no traceback
            assert res.returncode == 0, res.stderr
            assert "interrupted" not in res.stderr and "Traceback" not in res.stderr
            assert f"wrote {out}/run.mcap" in res.stdout + res.stderr
            assert sorted(p.name for p in out.iterdir()) == ["error.png", "run.mcap", "summary.json",
                                                             "trajectory.png"]
        else:
            assert res.returncode == 130, res.stderr
            assert res.stderr.strip().splitlines()[-1] == "interrupted: no complete output was written"
            assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["after"]


@pytest.mark.parametrize("workers", ["1", "2"])
def test_gen_data_on_a_full_disk_is_one_line_from_a_worker_too(workers, tmp_path, monkeypatch):
    """ENOSPC raised where a shard is written: in the command's process, and in a forked worker
    (whose error reaches the parent pickled, errno and all)."""
    import percopt_cli.io.dataset as dataset

    def full(arr):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / ".d.partial-1-abcdef01" / "x.npy"))

    monkeypatch.setattr(dataset, "_npy_bytes", full)
    res = CliRunner().invoke(app, ["gen-data", str(PAPER), "--out", str(tmp_path / "d"), "--n", "20", "--workers",
                                   workers, "--set", "dataset.shard_size=8", "--set", "camera.size=16"],
                             catch_exceptions=False)
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith(("error", "Traceback"))]
    assert res.exit_code == 2 and lines == [f"error: {tmp_path}/d/x.npy: no space left on the device (ENOSPC); nothing "
                                            "was written (the partial output was removed)"], res.stderr
    assert list(tmp_path.iterdir()) == []
