"""Numba's cache directory (clothsim.kernel_cache): one per version of the package's sources, so a
kernel never runs with stale machine code of a function it calls from another, edited module."""

from __future__ import annotations

import inspect
import json
import os
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import numba
import numpy as np

import clothsim
from clothsim import kernel_cache
from clothsim.solvers.common import HELPER_STAGES, LIST_REFRESH_STAGE
from clothsim.solvers.mass_spring import MassSpringSolver, mass_spring_substep
from clothsim.solvers.xpbd import XPBDSolver, xpbd_substep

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


# A first compile in two processes (`kernel_cache.compile_kernel`), on a small kernel that calls
# one stage: vertex_normals calls scatter_vertex_normals. Run in a new Python process whose
# NUMBA_CACHE_DIR is empty, the only way to have a cold cache (Numba fixes a kernel's cache
# directory when the kernel is defined, at import).
_FIRST_COMPILE = """
import json, logging, sys
import numpy as np
from clothsim import kernel_cache
notices = []
handler = logging.Handler()
handler.emit = lambda record: notices.append(record.getMessage())
logging.getLogger("clothsim").addHandler(handler)
logging.getLogger("clothsim").setLevel(logging.INFO)
from clothsim.solvers import common
start_helper = kernel_cache._start_helper
def refuse(jobs):  # a warm start, and a stage compiled before, need no helper
    if jobs:
        raise AssertionError("helper started")
    return start_helper(jobs)
if sys.argv[1] != "cold":
    kernel_cache._start_helper = refuse
q = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], np.float32)
tris = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
normals = np.zeros_like(q)
args = (q, tris, normals)
kernel = common.vertex_normals
types = tuple(kernel.typeof_pyval(a) for a in args)
if sys.argv[1] == "new kernel":  # another version of the kernel, whose stage was compiled before
    kernel_cache.compiled_marker(kernel, types).unlink()
stage = (common.scatter_vertex_normals, "q tri_indices normals")
kernel_cache.compile_kernel(kernel, types, args, (stage,), ())
kernel.overloads[types].entry_point(*args)
stats = common.scatter_vertex_normals.stats
print(json.dumps({
    "normals": normals.tolist(),
    "stage_hits": sum(stats.cache_hits.values()),
    "stage_misses": sum(stats.cache_misses.values()),
    "kernel_hits": sum(kernel.stats.cache_hits.values()),
    "marked": kernel_cache.compiled_marker(kernel, types).exists(),
    "notices": notices,
}))
"""


def _first_compile(cache: Path, mode: str) -> dict:
    # This clothsim, whichever is installed (the helper process imports the one its parent did).
    path = os.pathsep.join([str(PACKAGE.parent)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=path)
    done = subprocess.run(
        [sys.executable, "-c", _FIRST_COMPILE, mode], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_first_compile_leaves_a_stage_to_a_helper_process(tmp_path):
    """On an empty cache the helper process compiles the stage into the cache, so this process's
    compile of the kernel loads it (a cache hit, no miss) and marks the kernel compiled; the
    kernel computes what it should (unit normals of a flat square, +y). A second start finds the
    marker, starts no helper and loads the kernel itself from the cache. Only the first compile
    logs its notice (which the command line prints). A version of the kernel without a marker
    whose stage has one (compiled before for the same types) starts no helper either."""
    cold = _first_compile(tmp_path / "cache", "cold")
    assert cold["stage_hits"] == 1 and cold["stage_misses"] == 0 and cold["marked"]
    assert len(cold["notices"]) == 1 and "compiling the kernels" in cold["notices"][0]
    assert np.allclose(cold["normals"], [[0.0, 1.0, 0.0]] * 4)
    warm = _first_compile(tmp_path / "cache", "warm")
    assert warm["kernel_hits"] == 1 and warm["stage_misses"] == 0 and warm["marked"]
    assert warm["notices"] == []
    assert warm["normals"] == cold["normals"]
    # A kernel not marked, whose stage is: no helper; a notice without "two processes".
    new = _first_compile(tmp_path / "cache", "new kernel")
    assert new["stage_misses"] == 0 and new["marked"] and new["normals"] == cold["normals"]
    assert len(new["notices"]) == 1 and "two processes" not in new["notices"][0]
    assert "two processes" in cold["notices"][0]


def test_the_compiled_marker_belongs_to_one_install_of_the_sources(tmp_path, monkeypatch):
    """Numba caches a kernel per folder of its source file, so the same kernel of another install
    (a wheel in site-packages beside an editable checkout, with one cache directory) must not
    find this one's marker: it would skip the helper and compile everything in one process."""
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))

    def kernel_in(folder):
        code = compile("def stage(x):\n    return x\n", str(tmp_path / folder / "common.py"), "exec")
        namespace = {"__name__": "clothsim.solvers.common"}
        exec(code, namespace)
        return types.SimpleNamespace(py_func=namespace["stage"])

    signature = ("array(float32, 2d, C)",)
    marker = kernel_cache.compiled_marker(kernel_in("checkout"), signature)
    assert marker == kernel_cache.compiled_marker(kernel_in("checkout"), signature)
    assert marker != kernel_cache.compiled_marker(kernel_in("site-packages"), signature)
    assert marker.parent == tmp_path / "cache" / "compiled"


def test_compile_stages_name_the_substep_kernels_parameters():
    """Each stage that a solver's first compile splits off (`compile_kernel`) is given by the names
    of its substep kernel's parameters, one for each parameter of the stage."""
    for solver, kernel in ((XPBDSolver, xpbd_substep), (MassSpringSolver, mass_spring_substep)):
        names = set(inspect.signature(kernel.py_func).parameters)
        for stage, params in (*HELPER_STAGES, LIST_REFRESH_STAGE, *solver.compile_stages):
            given = params.split()
            assert set(given) <= names, (solver.name, stage.py_func.__name__)
            assert len(given) == len(inspect.signature(stage.py_func).parameters), stage.py_func.__name__


def test_no_helper_process_where_it_would_not_pay_or_could_not_run(monkeypatch):
    """One core, or an executable that is not a Python interpreter (Python embedded in another
    program), or no job: no process is started, and the kernel's own compile does all the work."""
    started = []
    monkeypatch.setattr(subprocess, "Popen", lambda *args, **kwargs: started.append(args))
    job = [("clothsim.solvers.common", "scatter_vertex_normals", ())]
    real = sys.executable
    monkeypatch.setattr(sys, "executable", "/opt/blender/blender")
    assert kernel_cache._start_helper(job) is None
    monkeypatch.setattr(sys, "executable", real)
    assert kernel_cache._start_helper([]) is None
    if hasattr(os, "sched_getaffinity"):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    else:
        monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert kernel_cache._start_helper(job) is None
    assert started == []


def test_ctrl_c_during_a_compile_raises_keyboard_interrupt(monkeypatch):
    """Numba compiles partly in callbacks from LLVM, which swallow a KeyboardInterrupt (reporting
    it to sys.unraisablehook) and then fail with an error of their own: a stand-in kernel does
    the same. compile_kernel raises KeyboardInterrupt in its place, so the command line stops as
    for any interrupted run (exit status 130), and prints no report; the SIGINT handler and the
    hook are restored afterwards."""
    import signal
    import types as pytypes

    reports = []
    monkeypatch.setattr(sys, "unraisablehook", reports.append)

    class Interrupted:
        py_func = test_ctrl_c_during_a_compile_raises_keyboard_interrupt

        def compile(self, types):
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)  # the handler runs here
            except KeyboardInterrupt:
                sys.unraisablehook(pytypes.SimpleNamespace(exc_type=KeyboardInterrupt))
            raise RuntimeError("no compiled object yet")

    handler = signal.getsignal(signal.SIGINT)
    try:
        kernel_cache.compile_kernel(Interrupted(), ("stand-in",), ())
    except KeyboardInterrupt:
        pass
    else:
        raise AssertionError("no KeyboardInterrupt")
    assert reports == []
    assert signal.getsignal(signal.SIGINT) is handler and sys.unraisablehook == reports.append
