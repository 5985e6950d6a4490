"""Time the working tree's clothsim against another revision of it, in one process.

On a shared machine two runs minutes apart can differ by more than the change being measured
(seen on the two-core benchmark machine: the same XPBD substep at 1.2 and 1.9 ms). Here the
revision's package is unpacked from git under another name (`clothsim_ref`), and a Simulation of
each build steps the same scene one substep at a time in turn (which one goes first alternates),
so both see the same load. Reported: each build's mean ms per frame and self-collision rebuilds,
the ratio, and whether the two builds' positions are bitwise equal after every frame. Run the
revision against itself first (A/A) to see the noise floor of the scene on the machine.

    python benchmarks/compare_builds.py HEAD~1                     # the lecture's scene, 60 frames
    python benchmarks/compare_builds.py e049009 --scene pile --frames 30 --threads 1
    python benchmarks/compare_builds.py HEAD --resolution 128      # A/A: the noise floor
    python benchmarks/compare_builds.py HEAD~1 --start 40 --frames 20   # only the lecture's rest

The revision's sources are unpacked once per commit into `~/.cache/clothsim_ref/sources`, and
their kernels compiled on the first run (about two minutes) into a kernel cache of their own
(`~/.cache/clothsim_ref`), from which later runs load them. Frame 0 of each build (and with --start S,
frames 1 to S) is stepped before the timing starts, so a run can time one phase of a scene.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))  # the working tree, whatever is installed

REF_NAME = "clothsim_ref"
_WORD = re.compile(r"\bclothsim\b")


def unpack_revision(revision: str) -> Path:
    """The folder that holds src/clothsim of `revision` as package clothsim_ref, every
    `clothsim` in its sources renamed (imports, resource lookups, the cache directory) so that
    both packages can be imported side by side. Unpacked once per commit: the files keep their
    times, so Numba's cache of their kernels stays valid."""
    found = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", revision + "^{commit}"],
        capture_output=True,
        text=True,
    )
    if found.returncode != 0:
        print(f"compare_builds: revision {revision!r} is not a commit of {ROOT}", file=sys.stderr)
        raise SystemExit(2)
    commit = found.stdout.strip()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = base / REF_NAME / "sources" / commit
    if (folder / REF_NAME / "__init__.py").exists():
        return folder
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", commit, "src/clothsim"],
        check=True,
        capture_output=True,
    ).stdout
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=folder.parent))
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        for member in tar.getmembers():
            if not member.isfile():
                continue
            target = staging / REF_NAME / Path(member.name).relative_to("src/clothsim")
            target.parent.mkdir(parents=True, exist_ok=True)
            data = tar.extractfile(member).read()
            if target.suffix == ".py":
                data = _WORD.sub(REF_NAME, data.decode("utf-8")).encode("utf-8")
            target.write_bytes(data)
    try:
        staging.rename(folder)  # whole or not at all
    except OSError:  # unpacked meanwhile by another run
        shutil.rmtree(staging, ignore_errors=True)
    return folder


def scene_for(package, name: str, resolution: int | None):
    """The bundled scene `name` (or a scene file) as `package` reads it, at the given grid
    resolution."""
    path = Path(name) if Path(name).suffix == ".toml" else package.cli.bundled_scene_path(name)
    scene = package.load_scene(path)
    if resolution is not None:
        if scene.cloth.shape != "grid":
            print(
                f"compare_builds: --resolution {resolution}: the cloth of {path} is a "
                f"{scene.cloth.shape} cloth; --resolution applies to a grid cloth only",
                file=sys.stderr,
            )
            raise SystemExit(2)
        scene = replace(scene, cloth=replace(scene.cloth, resolution=(resolution, resolution)))
    return scene


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("revision", help="git revision to compare the working tree with (HEAD: A/A)")
    parser.add_argument("--scene", default="sphere", help="bundled scene name or .toml file (default sphere)")
    parser.add_argument("--frames", type=int, default=60, help="frames per build (default 60)")
    parser.add_argument("--resolution", type=int, help="grid resolution N (N x N) for a grid cloth")
    parser.add_argument("--threads", type=int, help="Numba threads (default: all)")
    parser.add_argument("--start", type=int, default=0, help="frames stepped before the timing (default 0)")
    args = parser.parse_args(argv)
    if args.start < 0:
        print(f"compare_builds: --start must be 0 or more, not {args.start}", file=sys.stderr)
        raise SystemExit(2)
    if args.threads:
        numba.set_num_threads(args.threads)

    # The working tree first: each package points Numba's cache at its own directory when it is
    # imported, and its kernels take the directory in force when they are defined.
    import clothsim
    import clothsim.cli

    sys.path.insert(0, str(unpack_revision(args.revision)))
    ref = __import__(REF_NAME)
    __import__(REF_NAME + ".cli")
    try:
        builds = {
            "working tree": clothsim.Simulation(scene_for(clothsim, args.scene, args.resolution)),
            args.revision: ref.Simulation(scene_for(ref, args.scene, args.resolution)),
        }
    except (clothsim.SceneError, ref.SceneError) as exc:  # each build reads the scene itself
        print(f"compare_builds: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    sims = list(builds.values())
    for sim in sims:  # compiles, or loads the kernel caches
        for _ in range(1 + args.start):
            sim.step_frame()
    if sims[0].substeps != sims[1].substeps:
        raise SystemExit(f"the builds take {sims[0].substeps} and {sims[1].substeps} substeps per frame")
    wall = [0.0, 0.0]
    equal_frames = 0
    turn = 0
    for _ in range(1, args.frames):
        # Substep by substep in turn (as Simulation.step_frame steps a frame): a frame's cost can
        # vary tenfold within a run, and finer turns share the load between the builds better.
        for _ in range(sims[0].substeps):
            turn += 1
            for k in (0, 1) if turn % 2 else (1, 0):
                start = time.perf_counter()
                sims[k].substep()
                wall[k] += time.perf_counter() - start
        for sim in sims:
            sim.frame += 1
            sim.time = sim.frame * sim.frame_dt
        equal_frames += bool(np.array_equal(sims[0].positions, sims[1].positions))

    timed = args.frames - 1
    done = 1 + args.start  # frames stepped before the timing
    threads = numba.get_num_threads()
    print(f"{args.scene}, frames {done + 1}-{done + timed} timed per build, {threads} threads:")
    for (name, sim), seconds in zip(builds.items(), wall, strict=True):
        rebuilds = sim.solver.self_collision.stats["rebuilds"]
        print(f"  {name:>14}: {1e3 * seconds / timed:9.2f} ms/frame, {rebuilds} list rebuilds")
    print(f"  working tree / {args.revision}: {wall[0] / wall[1]:.3f} of the time")
    print(f"  positions bitwise equal after {equal_frames} of {timed} frames")


if __name__ == "__main__":
    main()
