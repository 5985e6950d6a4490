"""Cost per substep with and without self-collision, for the pile scene at several resolutions.

The pile scene (`clothsim/scenes/pile.toml`): a 1 m square cloth held edge-down, tilted 15 degrees
from the vertical, is dropped from 0.3 m onto the ground and folds onto itself into a pile. Here
the cloth is rebuilt at n x n vertices for each n, and the same simulated interval is timed with
`[cloth] self_collision` on and off; the substep count is the scene's (60 per frame) for XPBD and
the solver's default for mass-spring. Numba compiles before timing starts.

    python benchmarks/bench_self_collision.py                  # n = 32, 64, 128, 256
    python benchmarks/bench_self_collision.py --sizes 32 64 --duration 1.0 --solver mass-spring

Prints, per n, milliseconds per substep with and without self-collision, their difference (the
cost of self-collision) and its ratio to the rest of the step, and the median time of one pair
search (the broad phase of a list rebuild) on the state the run with self-collision left, then
the log-log slope of cost against vertex count (1 = linear). The pair search is the same work
every time it is repeated, so it compares two versions of the broad phase more steadily than the
whole runs do, whose rebuilds come at times that any change of rounding moves. Threads: set
NUMBA_NUM_THREADS (1 gives the steadiest numbers on a shared machine).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import clothsim
from clothsim.cli import bundled_scene_path
from clothsim.cloth import grid_cloth

PILE_SCENE = bundled_scene_path("pile")

SEARCH_REPEATS = 15
"""Pair searches timed per size, on the state at the end of the timed run."""


def write_pile_cloth(path: Path, n: int, *, size: float = 1.0, bottom: float = 0.3, tilt_deg: float = 15.0):
    """The pile scene's cloth as an OBJ: an n x n grid of side `size` [m], standing on its lower
    edge `bottom` [m] above the ground and leaning `tilt_deg` from the vertical towards +z."""
    grid = grid_cloth((size, size), (n, n), (0.0, 0.0, 0.0))
    q = grid.rest_q
    up = q[:, 2] + 0.5 * size
    tilt = math.radians(tilt_deg)
    v = np.stack([q[:, 0], bottom + up * math.cos(tilt), up * math.sin(tilt)], axis=1)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"f {a} {b} {c}" for a, b, c in grid.tri_indices + 1]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def time_run(scene, duration: float) -> tuple[float, int, dict, clothsim.Simulation]:
    """Wall time [s] of `duration` simulated seconds, the substeps taken, self-collision stats and
    the simulation."""
    sim = clothsim.Simulation(scene)
    steps = max(1, round(duration * sim.substeps / sim.frame_dt))
    start = time.perf_counter()
    for _ in range(steps):
        sim.substep()
    return time.perf_counter() - start, steps, sim.solver.self_collision.stats, sim


def time_search(sim, repeats: int = SEARCH_REPEATS) -> tuple[float, int, int]:
    """Median wall time [ms] of the broad phase's pair search on the lists the run left (the same
    positions and skins every time, `SelfCollision.search`) and the pairs it lists."""
    sc = sim.solver.self_collision
    sc.search()  # warm-up (and buffers grown)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        counts = sc.search()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), *counts


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64, 128, 256])
    parser.add_argument("--duration", type=float, default=1.5, help="simulated seconds timed (default 1.5)")
    parser.add_argument("--solver", default="xpbd", choices=["xpbd", "mass-spring"])
    args = parser.parse_args(argv)

    base = clothsim.load_scene(PILE_SCENE)
    # The scene's substeps are chosen for XPBD; mass-spring takes its own stable default.
    substeps = base.simulation.substeps if args.solver == "xpbd" else None
    base = replace(base, simulation=replace(base.simulation, solver=args.solver, substeps=substeps))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            obj = Path(tmp) / f"pile_{n}.obj"
            write_pile_cloth(obj, n)
            scene = replace(base, cloth=replace(base.cloth, mesh=str(obj)))
            warm = replace(scene, simulation=replace(scene.simulation, duration=1.0 / scene.simulation.fps))
            for on in (True, False):  # compile (cached after the first size)
                time_run(replace(warm, cloth=replace(warm.cloth, self_collision=on)), 0.01)
            t_on, steps, stats, sim = time_run(
                replace(scene, cloth=replace(scene.cloth, self_collision=True)), args.duration
            )
            search_ms, n_vt, n_ee = time_search(sim)
            t_off, _, _, _ = time_run(
                replace(scene, cloth=replace(scene.cloth, self_collision=False)), args.duration
            )
            on_ms, off_ms = 1e3 * t_on / steps, 1e3 * t_off / steps
            rows.append((n, n * n, on_ms, off_ms))
            print(
                f"n = {n:4d} ({n * n:6d} vertices, {steps} substeps): {on_ms:8.3f} ms/substep with "
                f"self-collision, {off_ms:8.3f} without; self-collision {on_ms - off_ms:8.3f} ms = "
                f"{(on_ms - off_ms) / off_ms:5.2f} x the rest of the step; "
                f"rebuilds {stats['rebuilds']}, failsafe events {stats['failsafe_events']}; "
                f"a pair search at the end {search_ms:.3f} ms "
                f"({n_vt} vertex-triangle, {n_ee} edge-edge pairs)",
                flush=True,
            )
    if len(rows) >= 2:
        v = np.log([r[1] for r in rows])
        cost = np.log([max(r[2] - r[3], 1e-9) for r in rows])
        total = np.log([r[2] for r in rows])
        print(f"log-log slope of self-collision cost vs vertices: {np.polyfit(v, cost, 1)[0]:.2f}")
        print(f"log-log slope of the whole step (with self-collision): {np.polyfit(v, total, 1)[0]:.2f}")


if __name__ == "__main__":
    main()
