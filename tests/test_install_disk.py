"""`make install` refuses to start on a disk that cannot hold .venv (scripts/check_disk.sh)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "check_disk.sh"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def test_the_disk_check_compares_free_space_with_the_need(tmp_path):
    free_mib = shutil.disk_usage(tmp_path).free // 2**20  # the reference: Python's own statvfs
    ok = _run("1", str(tmp_path))
    assert ok.returncode == 0 and ok.stdout == ok.stderr == ""
    bad = _run(str(free_mib * 4 + 10), str(tmp_path))
    assert bad.returncode == 2 and bad.stdout == ""
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: make install needs about {free_mib * 4 + 10} MiB free in ")
    shown = int(re.search(r"; (\d+) MiB are free$", lines[0]).group(1))
    assert abs(shown - free_mib) <= max(64, free_mib // 100)  # df and statvfs, a moment apart


def test_make_install_runs_the_check_before_it_makes_the_venv():
    recipe = (ROOT / "Makefile").read_text().split("$(STAMP): pyproject.toml $(LOCKS)\n", 1)[1]
    steps = [line.strip() for line in recipe.splitlines()[:2]]
    assert steps == ["bash scripts/check_disk.sh $(INSTALL_NEEDS_MIB)", "$(PY) -m venv $(VENV)"]
    assert os.access(SCRIPT, os.R_OK)
