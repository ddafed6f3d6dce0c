"""atomic.py: outputs appear complete or not at all."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest

from percopt_cli.core.atomic import PARTIAL_TAG, atomic_dir, atomic_file, check_output_path
from percopt_cli.core.errors import ArgumentError


def test_atomic_dir_appears_only_when_the_block_succeeds(tmp_path):
    target = tmp_path / "out"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("x")
        assert not target.exists()
        assert PARTIAL_TAG in tmp.name
    assert (target / "a.txt").read_text() == "x"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_atomic_dir_removes_partial_output_on_error(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_dir(target) as tmp:
            (tmp / "a.txt").write_text("x")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_existing_output_is_refused_without_force_and_replaced_with_it(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old").write_text("old")
    with pytest.raises(ArgumentError, match="already exists; pass --force"):
        with atomic_dir(target):
            pass
    with atomic_dir(target, force=True) as tmp:
        (tmp / "new").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == ["new"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_bad_parents_are_reported(tmp_path):
    with pytest.raises(ArgumentError, match="parent directory .* does not exist"):
        check_output_path(tmp_path / "missing" / "out", force=False)
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(ArgumentError, match="is not a directory"):
        check_output_path(f / "out", force=False)


def test_atomic_file_leaves_no_partial_file(tmp_path):
    target = tmp_path / "f.json"
    with pytest.raises(KeyError):
        with atomic_file(target) as tmp:
            tmp.write_text("{")
            raise KeyError
    assert list(tmp_path.iterdir()) == []
    with atomic_file(target) as tmp:
        tmp.write_text("{}")
    assert target.read_text() == "{}"


def test_sigterm_removes_the_partial_directory(tmp_path):
    script = textwrap.dedent(
        f"""
        import time
        from pathlib import Path
        from percopt_cli.core.atomic import atomic_dir
        with atomic_dir(Path({str(tmp_path / 'out')!r})) as tmp:
            (tmp / "started").write_text("1")
            time.sleep(30)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 20
    while time.time() < deadline and not any(tmp_path.glob(".out*/started")):
        time.sleep(0.05)
    assert any(tmp_path.glob(".out*/started"))
    os.kill(proc.pid, 15)
    proc.wait(timeout=20)
    assert not (tmp_path / "out").exists()
    assert list(tmp_path.iterdir()) == []
