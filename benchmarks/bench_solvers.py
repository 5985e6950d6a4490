"""Speed of the solvers on the lecture's scene at several resolutions.

For each solver ("xpbd", "mass-spring") and each n in 32, 64, 128, 256, the lecture's scene
(`scenes/sphere.toml`: a 1 m cloth falls onto a sphere and slides onto the ground, 2 s at 30 fps)
is rebuilt at n x n vertices and run with the solver's default substeps through the public API
(`clothsim.load_scene`, `clothsim.Simulation`, `sim.step_frame`). Numba compiles, and the cache
is loaded, in a warm-up run of a small copy of the scene before anything is timed.

Each frame is timed; the table gives the median over the frames of the milliseconds per substep,
the particle-substeps per second and the real-time factor (simulated time over wall time, from the
median frame). The whole scene is timed unless a run would exceed the time budget: then it stops
after the frame that exceeds it (the slow explicit solver at the large sizes), and the table says
how many frames were timed. The first frames are free fall, the later ones contact, so a run
stopped early is not representative of the whole scene; the median of a full run is.

    python benchmarks/bench_solvers.py                     # full run
    python benchmarks/bench_solvers.py --quick             # 32..128, the first half second
    python benchmarks/bench_solvers.py --json results.json --threads 2 --no-self-collision

Threads: Numba's default (all cores) unless --threads is given. On a shared machine take the
median of repeated runs, and compare solvers only within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numba

import clothsim

SOLVERS = ("xpbd", "mass-spring")
SIZES = (32, 64, 128, 256)
QUICK_SIZES = (32, 64, 128)
QUICK_FRAMES = 15
"""Frames timed per run with --quick: the first 0.5 s, free fall and the impact on the sphere."""
BUDGET_S = 120.0
"""Wall-clock budget of one timed run [s] (full run); --quick uses QUICK_BUDGET_S."""
QUICK_BUDGET_S = 15.0
WARMUP_SIZE = 8
"""Resolution of the warm-up run that compiles (or loads) every kernel before timing."""
SCENE = Path(__file__).resolve().parent.parent / "scenes" / "sphere.toml"


def scene_at(base, solver: str, n: int, *, self_collision: bool | None):
    """The lecture's scene with an n x n cloth and the given solver (default substeps)."""
    cloth = replace(base.cloth, resolution=(n, n))
    if self_collision is not None:
        cloth = replace(cloth, self_collision=self_collision)
    return replace(base, simulation=replace(base.simulation, solver=solver, substeps=None), cloth=cloth)


def time_run(scene, frames: int, budget: float) -> dict:
    """Simulate up to `frames` frames, timing each; stop early once `budget` seconds are spent."""
    sim = clothsim.Simulation(scene)
    frame_times = []
    started = time.perf_counter()
    for _ in range(frames):
        t0 = time.perf_counter()
        sim.step_frame()
        frame_times.append(time.perf_counter() - t0)
        if time.perf_counter() - started > budget:
            break
    median = statistics.median(frame_times)
    particles = sim.model.particle_count
    return {
        "particles": particles,
        "substeps_per_frame": sim.substeps,
        "frames_timed": len(frame_times),
        "simulated_s": sim.time,
        "ms_per_substep": 1e3 * median / sim.substeps,
        "ms_per_substep_min": 1e3 * min(frame_times) / sim.substeps,
        "particle_substeps_per_s": particles * sim.substeps / median,
        "realtime_factor": sim.frame_dt / median,
        "realtime_factor_mean": sim.time / sum(frame_times),
    }


def format_row(r: dict) -> str:
    """One line of the table."""
    return (
        f"{r['solver']:12s} {r['n']:4d} {r['particles']:9d} {r['substeps_per_frame']:8d} "
        f"{r['frames_timed']:6d} {r['ms_per_substep']:10.3f} {r['particle_substeps_per_s'] / 1e6:16.2f} "
        f"{r['realtime_factor']:11.2f}"
    )


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="32..128 only, the first 0.5 s of the scene")
    parser.add_argument("--sizes", type=int, nargs="+", help="cloth resolutions n (n x n vertices)")
    parser.add_argument("--solvers", nargs="+", choices=SOLVERS, default=list(SOLVERS))
    parser.add_argument("--threads", type=int, help="Numba threads (default: all cores)")
    parser.add_argument("--budget", type=float, help="wall-clock budget of one run [s]")
    parser.add_argument(
        "--no-self-collision", action="store_true", help="turn self-collision off (the scene has it on)"
    )
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    if args.threads:
        numba.set_num_threads(args.threads)
    sizes = args.sizes or (QUICK_SIZES if args.quick else SIZES)
    budget = args.budget or (QUICK_BUDGET_S if args.quick else BUDGET_S)
    self_collision = False if args.no_self_collision else None
    base = clothsim.load_scene(SCENE)
    frames = QUICK_FRAMES if args.quick else base.simulation.frame_count

    results = []
    print(f"{numba.get_num_threads()} threads; {frames} frames per run at most, {budget:.0f} s budget")
    header = (
        f"{'solver':12s} {'n':>4s} {'particles':>9s} {'substeps':>8s} {'frames':>6s} "
        f"{'ms/substep':>10s} {'Mpart-substeps/s':>16s} {'x real time':>11s}"
    )
    print(header)
    print("-" * len(header))
    for solver in args.solvers:
        warmup = scene_at(base, solver, WARMUP_SIZE, self_collision=self_collision)
        clothsim.Simulation(warmup).step_frame()
        for n in sizes:
            r = time_run(scene_at(base, solver, n, self_collision=self_collision), frames, budget)
            r.update(solver=solver, n=n)
            results.append(r)
            print(format_row(r), flush=True)
    report = {
        "scene": str(SCENE),
        "quick": args.quick,
        "self_collision": "off" if args.no_self_collision else "scene",
        "threads": numba.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "numba": numba.__version__,
        "results": results,
    }
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


if __name__ == "__main__":
    main()
