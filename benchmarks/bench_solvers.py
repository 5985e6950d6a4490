"""Solver speed on the lecture's scene: ms per substep, particle-substeps per second, real-time factor.

    python benchmarks/bench_solvers.py [--quick] [--json out.json] [--sizes 32 64 128 256]

For each solver and cloth size it runs the lecture's scene (scenes/sphere.toml, default substeps),
discards a warm-up (compilation, the first frames), then times frames and reports the median.
Self-collision is timed as the scene has it (on by default) and, with --no-self-collision, off.
The machine is shared: compare ratios from one run, not figures from different runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import clothsim
from clothsim.cli import bundled_scene_path
from clothsim.scene import SolverName


def measure(solver: str, size: int, frames: int, self_collision: bool) -> dict:
    scene = clothsim.load_scene(bundled_scene_path("sphere"))
    cloth = replace(scene.cloth, resolution=(size, size))
    if hasattr(cloth, "self_collision"):
        cloth = replace(cloth, self_collision=self_collision)
    scene = replace(scene, cloth=cloth, simulation=replace(scene.simulation, solver=SolverName(solver)))
    sim = clothsim.Simulation(scene)
    for _ in range(3):  # warm-up: compilation and the start of the fall
        sim.step_frame()
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        sim.step_frame()
        times.append(time.perf_counter() - t0)
    frame = statistics.median(times)
    substep = frame / sim.substeps
    return {
        "solver": solver,
        "size": size,
        "particles": sim.model.particle_count,
        "substeps_per_frame": sim.substeps,
        "self_collision": self_collision,
        "ms_per_substep": 1e3 * substep,
        "ms_per_frame": 1e3 * frame,
        "particle_substeps_per_s": sim.model.particle_count / substep,
        "realtime_factor": sim.frame_dt / frame,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames, sizes up to 128")
    parser.add_argument("--sizes", type=int, nargs="+", default=None)
    parser.add_argument("--solvers", nargs="+", default=["xpbd", "mass-spring"])
    parser.add_argument("--no-self-collision", action="store_true")
    parser.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    args = parser.parse_args()
    sizes = args.sizes or ([32, 64, 128] if args.quick else [32, 64, 128, 256])
    rows = []
    header = ("solver", "size", "substeps", "ms/substep", "Mparticle-substeps/s", "x real time")
    widths = (-12, 5, 8, 11, 21, 12)
    print(" ".join(f"{h:<{-w}s}" if w < 0 else f"{h:>{w}s}" for h, w in zip(header, widths, strict=True)))
    for solver in args.solvers:
        for size in sizes:
            frames = 3 if args.quick else 10
            if solver == "mass-spring" and size >= 256:
                frames = 2  # thousands of explicit substeps per frame
            row = measure(solver, size, frames, not args.no_self_collision)
            rows.append(row)
            print(
                f"{solver:12s} {size:5d} {row['substeps_per_frame']:8d} {row['ms_per_substep']:11.3f} "
                f"{row['particle_substeps_per_s'] / 1e6:21.2f} {row['realtime_factor']:12.2f}",
                flush=True,
            )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
