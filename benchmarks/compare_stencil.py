"""Time the working tree's XPBD grid-stencil sweeps against another revision's, on the same arrays.

`compare_builds.py` times whole substeps, and each build allocates its own arrays there: where the
allocator happens to put them moves a kernel's time by up to 1.5x from one process to the next,
so a change to the sweeps alone drowns in that. Here both builds' `solve_distance_stencil` run on
one set of arrays (the working tree's solver's), turn by turn, parallel and on the calling thread,
on the lecture's scene (`scenes/sphere.toml`, no self-collision) stepped to frame 20 at each size:
the median microseconds of two sweeps per build and mode, their ratio, and whether the two
builds' positions after two sweeps are bitwise equal.

    python benchmarks/compare_stencil.py HEAD~1                 # 64 x 64 and 128 x 128
    python benchmarks/compare_stencil.py aba8afa --sizes 48 64 256

The revision is unpacked and its kernels cached as in `compare_builds.py`. Its
`solve_distance_stencil` must take the arguments the working tree's does. Run it against HEAD
first (A/A) for the noise floor: seen here 0.99-1.03, and once 0.87-0.94 on both lines, in the
run that compiled the revision's kernels. Where a change leaves the calling thread's path alone,
that line is the control of the run: trust the parallel line only when the control is near 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
from compare_builds import REF_NAME, unpack_revision

ROOT = Path(__file__).resolve().parent.parent
LECTURE = ROOT / "scenes" / "sphere.toml"
REPS = 100
"""Calls of two sweeps per timing."""
ROUNDS = 9
"""Timings per build and mode, in turns (the order alternates from round to round)."""


def compare_size(clothsim, n: int, builds: dict) -> None:
    """Time each build's sweeps at n x n and print the medians and ratios."""
    scene = clothsim.load_scene(LECTURE)
    cloth = replace(scene.cloth, resolution=(n, n), self_collision=False)
    sim = clothsim.Simulation(replace(scene, cloth=cloth))
    for _ in range(20):
        sim.step_frame()
    model = sim.model
    q_prev = sim.state.particle_q.copy()
    jitter = np.random.default_rng(0).normal(scale=1e-4, size=q_prev.shape)
    q_start = (q_prev + jitter).astype(q_prev.dtype)
    nx, rows, rest, stiffness, lambdas, work = sim.solver._stencil
    dt = sim.frame_dt / sim.substeps
    tail = (
        q_prev,
        model.particle_inv_mass,
        rows,
        rest,
        stiffness,
        lambdas,
        work,
        nx,
        2,
        model.damping_time,
        dt,
    )
    results = []
    for kernel in builds.values():
        q = q_start.copy()
        kernel(q, *tail, True)
        results.append(q)
    times = {(name, parallel): [] for parallel in (True, False) for name in builds}
    for r in range(ROUNDS):
        for name, parallel in list(times) if r % 2 == 0 else list(times)[::-1]:
            kernel = builds[name]
            q = q_start.copy()
            kernel(q, *tail, parallel)  # warm
            start = time.perf_counter()
            for _ in range(REPS):
                kernel(q, *tail, parallel)
            times[name, parallel].append((time.perf_counter() - start) / REPS * 1e6)
    median = {key: float(np.median(value)) for key, value in times.items()}
    print(f"  {n} x {n}: bitwise equal {np.array_equal(*results)}")
    for parallel in (True, False):
        mode = "parallel" if parallel else "calling thread"
        new, ref = (median[name, parallel] for name in builds)
        print(f"    {mode:>14}: {new:8.1f} us against {ref:8.1f} us = {new / ref:.3f} of the time")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("revision", help="git revision to compare the working tree with (HEAD: A/A)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128], help="grid sizes n (n x n)")
    args = parser.parse_args(argv)
    if min(args.sizes) < 2:
        print(f"compare_stencil: --sizes must be 2 or more, not {min(args.sizes)}", file=sys.stderr)
        raise SystemExit(2)
    import clothsim
    from clothsim.solvers import xpbd

    sys.path.insert(0, str(unpack_revision(args.revision)))
    old = __import__(REF_NAME + ".solvers.xpbd", fromlist=["solve_distance_stencil"])
    builds = {"working tree": xpbd.solve_distance_stencil, args.revision: old.solve_distance_stencil}
    print(f"two XPBD stencil sweeps, {numba.get_num_threads()} threads, median of {ROUNDS} x {REPS} calls:")
    for n in args.sizes:
        compare_size(clothsim, n, builds)


if __name__ == "__main__":
    main()
