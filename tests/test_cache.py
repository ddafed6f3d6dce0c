"""Where numba keeps the kernels (percopt_cli.imaging.cache): numba's own folder, or ours when it has none."""

from __future__ import annotations

import sys

from percopt_cli.imaging import cache


def _no_numba(monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.delitem(sys.modules, "numba", raising=False)  # (ensure only acts before numba reads its config)


def test_nothing_changes_when_the_package_folder_is_writable(tmp_path, monkeypatch):
    _no_numba(monkeypatch)
    assert cache.ensure(tmp_path) is None
    assert (tmp_path / "__pycache__").is_dir()
    assert "NUMBA_CACHE_DIR" not in __import__("os").environ


def test_a_given_numba_cache_dir_is_kept(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert cache.ensure(tmp_path) is None
    assert __import__("os").environ["NUMBA_CACHE_DIR"] == str(tmp_path / "mine")


def test_a_temporary_folder_when_neither_numba_folder_is_writable(tmp_path, monkeypatch):
    import os

    _no_numba(monkeypatch)
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")  # mkdir under a regular file fails, as on a read-only file system
    monkeypatch.setattr(cache, "user_cache_dir", lambda: blocked / "numba")
    got = cache.ensure(blocked)
    assert got is not None and os.environ["NUMBA_CACHE_DIR"] == got
    assert "percopt-numba-cache" in got
    monkeypatch.delenv("NUMBA_CACHE_DIR")


def test_the_user_folder_is_numbas(monkeypatch, tmp_path):
    if sys.platform.startswith("linux"):
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        assert cache.user_cache_dir() == tmp_path / "numba"
    from numba.misc.appdirs import AppDirs  # what numba's UserWideCacheLocator uses

    assert str(cache.user_cache_dir()) == AppDirs(appname="numba", appauthor=False).user_cache_dir
