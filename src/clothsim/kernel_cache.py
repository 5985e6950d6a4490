"""Where Numba caches clothsim's compiled kernels: a directory named after the package's sources.

Numba (0.68) invalidates a cached kernel only when the file that defines it changes. A kernel that
calls compiled functions or reads constants from another module keeps their old machine code
after that module alone is edited (numba/numba#1833; Numba's documentation, "Cache Sharing" and
the notes on cache invalidation under `cache=True`). An install updated file by file, as an
editable install is by `git pull`, would then run stale kernels without any error. So the
kernels are cached under a directory named after a digest of every source file of the package:
any change compiles everything afresh, once, and an unchanged package loads its cache. The
`CACHE_KEEP` most recently used directories are kept (several checkouts on one machine each keep
theirs), older ones are removed. `NUMBA_CACHE_DIR`, when set, is left alone, and where no
directory can be made (no writable home), Numba's own locations are used.

Importing this module calls `configure()`; `clothsim/__init__.py` imports it before any module
that defines kernels, since Numba picks a kernel's cache directory when the kernel is defined.

Compile each kernel once. A kernel that calls another compiled function with a constant
(`f(x, 0)`, `f(x, False)`), or with a counter that starts from one (`n = 0`, then `n += 1`),
passes it as a literal type (`Literal[int](0)`), and Numba compiles the callee for that literal
as well as for int64; inside a parallel loop the loop index can arrive as uint64, a third
version. So such calls pass `np.int64(...)` or `np.bool_(...)`, which are plain int64 and bool.
On the lecture's scene 10 of the 58 versions compiled were such duplicates, among them one of
self-collision's largest kernels (`_search_refreshed`, 14-20 s to compile); see the README
(Performance) for the cold start.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numba

__all__ = ["CACHE_KEEP", "source_digest", "cache_root", "configure"]

CACHE_KEEP = 8
"""How many of the most recently used cache directories (one per version of the sources) stay."""

_PREFIX = "kernels-"


def source_digest(package: Path) -> str:
    """A digest (16 hex digits) of the names and contents of every .py file under package."""
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def cache_root() -> Path:
    """The folder that holds the cache directories: $XDG_CACHE_HOME/clothsim (~/.cache/clothsim)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "clothsim"


def configure() -> Path | None:
    """Point Numba's cache at the directory of this version of the sources and prune old ones.
    Returns the directory, or None where NUMBA_CACHE_DIR is set or no directory could be made."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    try:
        root = cache_root()
        directory = root / (_PREFIX + source_digest(Path(__file__).resolve().parent))
        directory.mkdir(parents=True, exist_ok=True)
        os.utime(directory)  # most recently used
        used = sorted(root.glob(_PREFIX + "*"), key=lambda p: p.stat().st_mtime, reverse=True)
    except (OSError, RuntimeError):  # RuntimeError: no home directory
        return None
    for old in used[CACHE_KEEP:]:
        if old != directory:
            shutil.rmtree(old, ignore_errors=True)
    numba.config.CACHE_DIR = str(directory)
    return directory


configure()
