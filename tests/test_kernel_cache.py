"""Numba's cache directory (clothsim.kernel_cache): one per version of the package's sources, so a
kernel never runs with stale machine code of a function it calls from another, edited module."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numba

import clothsim
from clothsim import kernel_cache

PACKAGE = Path(clothsim.__file__).resolve().parent


def _copy(tmp_path: Path, name: str) -> Path:
    target = tmp_path / name
    shutil.copytree(PACKAGE, target, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    return target


def test_digest_follows_every_source_file(tmp_path):
    """Identical copies of the package give the same digest; editing one module (here a comment
    in the self-collision kernels, which the solvers' kernels call), adding or renaming a file
    gives another."""
    a, b = _copy(tmp_path, "a"), _copy(tmp_path, "b")
    digest = kernel_cache.source_digest(a)
    assert digest == kernel_cache.source_digest(b) and len(digest) == 16
    edited = b / "self_collision.py"
    edited.write_text(edited.read_text() + "\n# edited\n")
    assert kernel_cache.source_digest(b) != digest
    (a / "extra.py").write_text("")
    with_extra = kernel_cache.source_digest(a)
    assert with_extra != digest
    (a / "extra.py").rename(a / "other.py")
    assert kernel_cache.source_digest(a) not in (digest, with_extra)


def test_import_points_numba_at_the_directory_of_these_sources():
    """After `import clothsim`, Numba caches under kernels-<digest of the installed sources>
    (unless NUMBA_CACHE_DIR was given, which is left alone)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        assert numba.config.CACHE_DIR == os.environ["NUMBA_CACHE_DIR"]
    else:
        directory = Path(numba.config.CACHE_DIR)
        assert directory.name == "kernels-" + kernel_cache.source_digest(PACKAGE)
        assert directory.parent == kernel_cache.cache_root() and directory.is_dir()


def test_configure_keeps_the_most_recently_used_directories(tmp_path, monkeypatch):
    """Under XDG_CACHE_HOME: the current directory is made and marked most recently used; of the
    others, the oldest beyond CACHE_KEEP are removed, and other folders are not touched."""
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)
    root = tmp_path / "clothsim"
    now = time.time()
    old = []
    for k in range(kernel_cache.CACHE_KEEP + 2):
        d = root / f"kernels-{k:016x}"
        d.mkdir(parents=True)
        os.utime(d, (now - 1000 * (k + 1), now - 1000 * (k + 1)))  # k = 0 is the newest
        old.append(d)
    (root / "unrelated").mkdir()
    directory = kernel_cache.configure()
    assert directory == root / ("kernels-" + kernel_cache.source_digest(PACKAGE))
    assert numba.config.CACHE_DIR == str(directory) and directory.is_dir()
    kept = [d for d in old if d.exists()]
    assert kept == old[: kernel_cache.CACHE_KEEP - 1]  # with the current one, CACHE_KEEP in all
    assert (root / "unrelated").is_dir()


def test_configure_leaves_numba_cache_dir_alone(tmp_path, monkeypatch):
    """A NUMBA_CACHE_DIR of the user's (as the start-up benchmark sets) wins: nothing is made."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(numba.config, "CACHE_DIR", "unchanged")
    assert kernel_cache.configure() is None
    assert numba.config.CACHE_DIR == "unchanged"
    assert not (tmp_path / "clothsim").exists()


def test_configure_falls_back_where_no_directory_can_be_made(tmp_path, monkeypatch):
    """XDG_CACHE_HOME names a file: no directory, and Numba keeps its own locations."""
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocked))
    monkeypatch.setattr(numba.config, "CACHE_DIR", "unchanged")
    assert kernel_cache.configure() is None
    assert numba.config.CACHE_DIR == "unchanged"
