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

Keep the call chains short. A compiled function that calls another links the callee's code into its
own and optimises the whole again (Numba's `CodeLibrary.finalize`), so each level of a call chain
compiles everything below it once more: a wrapper of a few lines above the self-collision pair
lists' upkeep took 4-7 s of a first compile, most of it in LLVM. So the thin levels between the
substep kernel and the large kernels are inlined into their callers (`inline="always"`:
`clothsim.solvers.common.resolve_all_contacts`, and in `clothsim.self_collision` the upkeep's
`_ensure_lists` and `_update_lists`, the refresh's search and the failsafe's passes), while the
large ones stay functions of their own, compiled and cached once. Measured on an empty cache (each
pair of compiles at the same time, or one after the other): self-contact's stage 103.9 -> 94.0 s to
compile in one process, the failsafe's 109.8 -> 90.9 s, the substep kernel itself 20.0 -> 11.7 s
once its stages were compiled, and the lecture's first frame 126.6 -> 107.4 s (two processes, one
after the other; 104.2 s in a second run); the simulation is bitwise the same.

A first compile on an empty cache takes minutes, each kernel on one core, and half of it goes to
one stage of the substep, self-contact (`compile_kernel`). So a solver's substep kernel is
compiled in two processes there: a helper process compiles self-contact and a few other stages
into the cache while this one compiles the rest (`clothsim.solvers.common.HELPER_STAGES`), and
the substep kernel, compiled last, then loads them all from the cache. A marker file beside the
cached kernels says that a substep kernel was compiled for these argument types before, so a
warm start compiles nothing and starts no process.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import logging
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import numba

__all__ = ["CACHE_KEEP", "source_digest", "cache_root", "configure", "compile_kernel", "compiled_marker"]

CACHE_KEEP = 8
"""How many of the most recently used cache directories (one per version of the sources) stay."""

_PREFIX = "kernels-"

_log = logging.getLogger(__name__)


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


def compiled_marker(kernel, types) -> Path | None:
    """The marker file that says `kernel` was compiled for the argument types `types` into the
    current cache directory (None where Numba has no cache directory set: then nothing is
    marked and every compile is the plain one).

    The marker is keyed by the folder of the kernel's source file too, as Numba's cache is (a
    subfolder per source folder): two installs of the same sources, an editable checkout and a
    wheel in site-packages, share a cache directory but not each other's kernels. Keyed by the
    types alone, the wheel's first run found the checkout's marker and compiled everything in
    one process (README command 1 after the tests had run in a clone: 204 s instead of 92)."""
    if not numba.config.CACHE_DIR:
        return None
    name = f"{kernel.py_func.__module__}.{kernel.py_func.__qualname__}"
    folder = os.path.dirname(os.path.abspath(inspect.getfile(kernel.py_func)))
    key = hashlib.sha256(f"{folder}\0{types}".encode()).hexdigest()[:16]
    return Path(numba.config.CACHE_DIR) / "compiled" / f"{name}-{key}"


def compile_kernel(kernel, types, args, helper=(), own=()) -> None:
    """Compile the Numba dispatcher `kernel` for the argument types `types` (those of args).

    helper and own: stages that kernel calls, as (dispatcher, the names of the parameters of
    kernel that it passes them, separated by spaces), for a first compile (no marker,
    `compiled_marker`): the helper stages are compiled into the cache by another Python process
    (`_compile_jobs`), the own ones here, at the same time; then kernel, whose compile finds
    every stage compiled. The helper stages are marked too: one compiled before for the same
    types (for another solver's kernel, or another version of this one) needs no helper. A stage
    whose types differ from those of kernel's call is compiled again there, so the split can
    make a first compile slower than one in one process, never wrong. Without a marker path, or
    once marked, kernel.compile(types) alone, which loads the cache. A first compile logs a
    notice at INFO level (logger `clothsim.kernel_cache`), which the command line prints. Ctrl-C
    during a compile raises KeyboardInterrupt (`_interrupts_noticed`).
    """
    with _interrupts_noticed() as interrupted:
        try:
            _compile(kernel, types, args, helper, own)
        except Exception:
            if interrupted:  # Ctrl-C: Numba's compile turns it into another error
                raise KeyboardInterrupt from None
            raise


@contextmanager
def _interrupts_noticed():
    """A list that gets an entry when SIGINT (Ctrl-C) arrives within the block, which the
    signal's handler of before then handles as usual (the default raises KeyboardInterrupt).
    Numba compiles partly in callbacks from LLVM, which swallow the KeyboardInterrupt, and then
    fails with an error of its own ("no compiled object yet"); `compile_kernel` raises the
    KeyboardInterrupt again in its place, so that an interrupted first compile stops like any
    interrupted run, and the callbacks' reports of it (`sys.unraisablehook`) are not printed.
    Signal handlers can only be set in the main thread: elsewhere nothing is noticed."""
    noticed = []
    if threading.current_thread() is not threading.main_thread():
        yield noticed
        return
    before = signal.getsignal(signal.SIGINT)
    if before == signal.SIG_IGN or before is None:
        yield noticed
        return

    def handler(signum, frame):
        noticed.append(signum)
        if callable(before):
            before(signum, frame)
        else:
            raise KeyboardInterrupt

    unraisable = sys.unraisablehook

    def quiet_interrupt(info):  # the callbacks' report of the KeyboardInterrupt they swallowed
        if not (noticed and issubclass(info.exc_type, KeyboardInterrupt)):
            unraisable(info)

    signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = quiet_interrupt
    try:
        yield noticed
    finally:
        signal.signal(signal.SIGINT, before)
        sys.unraisablehook = unraisable


def _compile(kernel, types, args, helper, own) -> None:
    """The work of `compile_kernel`."""
    marker = compiled_marker(kernel, types)
    if marker is None or marker.exists() or not helper:
        kernel.compile(types)
    else:
        names = list(inspect.signature(kernel.py_func).parameters)

        def stage_types(fn, params):
            return tuple(fn.typeof_pyval(args[names.index(p)]) for p in params.split())

        jobs = [(fn, stage_types(fn, params)) for fn, params in helper]
        stage_markers = [compiled_marker(fn, t) for fn, t in jobs]
        # Stages compiled before for these types (for another kernel, or another version of this
        # one) are loaded, not compiled, by kernel's compile: no helper for them.
        pending = [(fn, t) for (fn, t), m in zip(jobs, stage_markers, strict=True) if not m.exists()]
        child = _start_helper([(fn.py_func.__module__, fn.py_func.__qualname__, t) for fn, t in pending])
        _log.info(
            "compiling the kernels into the cache%s: the first run after installing or changing "
            "clothsim takes a few minutes, later runs load them",
            "" if child is None else ", in two processes",
        )
        try:
            for fn, params in own:
                fn.compile(stage_types(fn, params))
            if child is not None:
                child.wait()
        finally:
            if child is not None and child.poll() is None:
                child.kill()
                child.wait()
        kernel.compile(types)
        for m in stage_markers:
            _mark(m)
    if marker is not None:
        _mark(marker)


def _mark(marker: Path) -> None:
    """Write a marker file (`compiled_marker`)."""
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.touch()
    except OSError:  # a read-only cache: the next start compiles in one process again
        pass


def _start_helper(jobs) -> subprocess.Popen | None:
    """A Python process that imports this clothsim, from where it was imported here, with the same
    cache directory and compiles the jobs ((module, name, argument types) each) into the cache
    (`_compile_jobs`); None when there are none or it cannot be started (then kernel's compile
    does it all), and where it would not pay or sys.executable may not be a Python interpreter:
    with one core, in a frozen application, or in a program that embeds Python (a 3D
    application, whose executable would start another instance of itself)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    python = Path(sys.executable).name.lower().startswith("python")
    if not jobs or cores < 2 or getattr(sys, "frozen", False) or not python:
        return None
    root = str(Path(__file__).resolve().parent.parent)
    code = f"import sys; sys.path.insert(0, {root!r}); import clothsim.kernel_cache as k; k._compile_jobs()"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(numba.config.CACHE_DIR))
    try:
        payload = pickle.dumps(jobs)
        child = subprocess.Popen(
            [sys.executable, "-c", code],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
    except (OSError, pickle.PicklingError):
        return None
    try:
        child.stdin.write(payload)
        child.stdin.close()
    except OSError:  # it has already exited
        child.kill()
        child.wait()
        return None
    return child


def _compile_jobs() -> None:
    """The helper process of `compile_kernel`: compile each (module, name, argument types) read
    from stdin (a pickled list) into the cache."""
    for module, name, types in pickle.load(sys.stdin.buffer):
        getattr(importlib.import_module(module), name).compile(types)


configure()
