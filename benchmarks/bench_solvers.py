"""clothsim's benchmark suite: solver cost per substep, the reference problem, the lecture's scene
end to end, start-up, and the machine's memory bandwidth to put them against.

Sections (all in one run; the table is printed and, with --json, written as JSON):

1. bandwidth: a large array copy (2 x COPY_BYTES), numpy on one core and a Numba prange copy on
   all threads; GB/s counts bytes read plus bytes written. The larger of the two is the bound.
2. substep: median milliseconds per substep and particle-substeps per second of each solver on
   the lecture's scene (`scenes/sphere.toml`, default substeps, self-collision off: the solver's
   own cost; section 5 has it on) rebuilt at n x n, n = 32 ... 512, and of the mass-spring solver
   on the reference problem (below) at the same sizes. Substeps
   are timed one by one from the start of the scene (free fall, then the first contacts at
   n >= 128 where each substep is slow); a size stops at SUBSTEPS substeps or after BUDGET_S.
   The log-log slope of ms/substep against particle count from the smallest to the largest size
   (1 = linear) is printed, and the curves are drawn to scaling.png (needs matplotlib).
3. bound: for the mass-spring substep of the reference problem at the largest size, the bytes
   the substep must touch once,
       B = V (4 * 3 s  [q, qd read; q_out, qd_out written] + s [inverse masses])
           + the spring arrays of the layout in use
             (grid stencil: 6 directions x (rest, stiffness, damping) x V x s;
              adjacency lists: (V + 1) x 8 + K x (4 + 3 s), K = 2 x springs, plus 2 x 3 V s for
              the acceleration scratch written and read back),
   s = 4 bytes for float32, and the ratio of the measured time to B / bandwidth.
3b. layout: each solver's grid stencil against its general layout (the XPBD block layout, the
   mass-spring adjacency lists) on the lecture's scene without self-collision, the two
   simulations alternated substep by substep in one process, from the start of the scene: median
   ms per substep of each and their ratio, at the sizes of section 2.
4. reference: the classic reference problem (`benchmarks/scenes/reference.toml`: N x N grid,
   0.1 m spacing, 0.1 kg particles, the two corners of the first row pinned, stretch, shear and
   bending springs of 1000 N/m and 10 N s/m, gravity, 16 semi-implicit Euler substeps per 1/60 s
   frame, 60 frames) at N = 32, 64, 128: median and mean ms per frame over the 60 frames.
5. lecture: the lecture's scene at LECTURE_SIZE x LECTURE_SIZE with the default solver, the whole
   scene (2 s), with `[cloth] self_collision` off and on: real-time factor (simulated time over
   wall time), stopped early on the budget (the table says how many frames).
6. startup: `clothsim run sphere --frames 1` as a new process, with an empty Numba cache (a fresh
   NUMBA_CACHE_DIR: cold) and again with the cache it left (warm): wall time of the whole
   process, which bounds the time to the first simulated frame from above (it also writes the
   result and its OBJ, which imports trimesh). Then, warm, the time from launching a process
   to the end of the first substep of the lecture's scene (`STARTUP_PROBE`), the start-up that
   a user waits for before the simulation runs, and the import's share of it.

    python benchmarks/bench_solvers.py --quick             # ~2 minutes: 32..128, short runs
    python benchmarks/bench_solvers.py --json bench.json   # everything, 32..512 (~15 minutes)
    python benchmarks/bench_solvers.py --only reference bound --threads 2

Numba compiles (or loads its cache) in a warm-up on a small copy of each scene before anything is
timed. Threads: Numba's default (all cores) unless --threads is given. On a shared machine the
numbers are noisy: quote medians, compare only within one run, and note the load average (the
report records it before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

import clothsim
from clothsim.solvers.mass_spring import MassSpringSolver
from clothsim.solvers.xpbd import XPBDSolver

ROOT = Path(__file__).resolve().parent.parent
LECTURE = ROOT / "scenes" / "sphere.toml"
REFERENCE = ROOT / "benchmarks" / "scenes" / "reference.toml"
SECTIONS = ("bandwidth", "substep", "bound", "layout", "reference", "lecture", "startup")
SOLVERS = ("xpbd", "mass-spring")
SIZES = (32, 64, 128, 256, 512)
QUICK_SIZES = (32, 64, 128)
REFERENCE_SIZES = (32, 64, 128)
REFERENCE_SPACING = 0.1
"""Particle spacing of the reference problem [m]."""
SUBSTEPS = 200
"""Substeps timed per size at most (--quick: QUICK_SUBSTEPS)."""
QUICK_SUBSTEPS = 50
BUDGET_S = 20.0
"""Wall-clock budget of one timed series [s] (--quick: QUICK_BUDGET_S)."""
QUICK_BUDGET_S = 4.0
LECTURE_SIZE = 128
QUICK_LECTURE_FRAMES = 15
"""Frames of the lecture's scene with --quick: the first 0.5 s, free fall and the impact."""
COPY_BYTES = 1 << 30
"""Size of each array of the bandwidth copy [bytes]: larger than any cache here (the L3 cache of
the benchmark machine is 480 MiB)."""
WARMUP_SIZE = 8
"""Resolution of the warm-up runs that compile (or load) every kernel before timing."""


# --------------------------------------------------------------------------------------------
# 1. bandwidth


@njit(parallel=True, cache=True)
def _parallel_copy(src, dst):
    for i in prange(src.shape[0]):
        dst[i] = src[i]


def measure_bandwidth(nbytes: int, repeats: int = 5) -> dict:
    """GB/s of a copy of nbytes (read + write), numpy (one core) and Numba prange (all threads)."""
    src = np.ones(nbytes // 8)
    dst = np.empty_like(src)
    out = {"copy_bytes": nbytes}
    for name, copy in (("numpy_copy", lambda: np.copyto(dst, src)), ("parallel_copy", None)):
        if copy is None:

            def copy():
                _parallel_copy(src, dst)

        copy()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            copy()
            times.append(time.perf_counter() - t0)
        out[f"{name}_GBps"] = 2 * nbytes / statistics.median(times) / 1e9
    out["bound_GBps"] = max(out["numpy_copy_GBps"], out["parallel_copy_GBps"])
    return out


# --------------------------------------------------------------------------------------------
# Scenes


def lecture_at(base, solver: str, n: int, *, self_collision: bool | None = None):
    """The lecture's scene with an n x n cloth and the given solver (default substeps)."""
    cloth = replace(base.cloth, resolution=(n, n))
    if self_collision is not None:
        cloth = replace(cloth, self_collision=self_collision)
    return replace(base, simulation=replace(base.simulation, solver=solver, substeps=None), cloth=cloth)


def reference_at(base, n: int):
    """The reference problem with an n x n grid, 0.1 m apart."""
    size = (n - 1) * REFERENCE_SPACING
    return replace(base, cloth=replace(base.cloth, resolution=(n, n), size=(size, size)))


# --------------------------------------------------------------------------------------------
# 2./3. substeps and the bandwidth bound


def time_substeps(scene, substeps: int, budget: float) -> tuple[dict, clothsim.Simulation]:
    """Median cost of single substeps from the start of the scene (after one untimed substep)."""
    sim = clothsim.Simulation(scene)
    sim.substep()
    times = []
    started = time.perf_counter()
    while len(times) < substeps and (time.perf_counter() - started < budget or len(times) < 3):
        t0 = time.perf_counter()
        sim.substep()
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    particles = sim.model.particle_count
    return {
        "particles": particles,
        "substeps_timed": len(times),
        "ms_per_substep": 1e3 * median,
        "ms_per_substep_min": 1e3 * min(times),
        "particle_substeps_per_s": particles / median,
    }, sim


GENERAL_LAYOUT = {"xpbd": (XPBDSolver, "blocks"), "mass-spring": (MassSpringSolver, "adjacency")}
"""Each solver's layout for any cloth, which the grid stencil replaces on a grid."""


def time_layouts(scene, substeps: int, budget: float) -> dict:
    """Median cost of single substeps of the scene with the solver's grid stencil and with its
    general layout, the two simulations alternated substep by substep (after one untimed substep
    each), so that both see the same load."""
    sims = {"stencil": clothsim.Simulation(scene), "general": clothsim.Simulation(scene)}
    kind, layout = GENERAL_LAYOUT[scene.simulation.solver]
    general = sims["general"]
    general.solver = kind(general.model, layout=layout)
    general.solver.use_self_collision(general.self_collision)
    times: dict[str, list[float]] = {name: [] for name in sims}
    timed = times["general"]
    for sim in sims.values():
        sim.substep()
    started = time.perf_counter()
    while len(timed) < substeps and (time.perf_counter() - started < budget or len(timed) < 3):
        for name, sim in sims.items():
            t0 = time.perf_counter()
            sim.substep()
            times[name].append(time.perf_counter() - t0)
    out = {"particles": sims["stencil"].model.particle_count, "substeps_timed": len(timed)}
    for name, ts in times.items():
        out[f"{name}_ms_per_substep"] = 1e3 * statistics.median(ts)
    out["speedup"] = out["general_ms_per_substep"] / out["stencil_ms_per_substep"]
    return out


def log_log_slope(particles, ms) -> float:
    """Least-squares slope of log(ms) against log(particles)."""
    return float(np.polyfit(np.log(particles), np.log(ms), 1)[0])


def mass_spring_bytes(solver: MassSpringSolver, model) -> dict:
    """Bytes a mass-spring substep must read or write once (see the module docstring, section 3)."""
    v, s = model.particle_count, model.dtype.itemsize
    state = v * (4 * 3 * s + s)
    if solver.layout == "stencil":
        springs = sum(a.nbytes for a in solver._stencil[1:])
    else:
        springs = sum(a.nbytes for a in solver._adjacency) + 2 * 3 * v * s
    return {"layout": solver.layout, "state_bytes": state, "spring_bytes": springs, "bytes": state + springs}


def plot_scaling(series: dict[str, list[dict]], path: Path) -> str:
    """ms/substep against particles on log-log axes, with a line of slope 1; returns a message."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return f"no plot: matplotlib is not installed (pip install matplotlib), {path} not written"
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, rows in series.items():
        x = [r["particles"] for r in rows]
        y = [r["ms_per_substep"] for r in rows]
        ax.loglog(x, y, "o-", label=f"{name} (slope {log_log_slope(x, y):.2f})")
    rows = next(iter(series.values()))
    x0, y0 = rows[0]["particles"], rows[0]["ms_per_substep"]
    xs = np.array([x0, rows[-1]["particles"]])
    ax.loglog(xs, y0 * xs / x0, "k:", label="linear (slope 1)")
    ax.set_xlabel("particles")
    ax.set_ylabel("ms per substep (median)")
    ax.set_title(f"clothsim cost per substep, {numba.get_num_threads()} threads")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return f"wrote {path}"


# --------------------------------------------------------------------------------------------
# 4./5. whole runs


def time_frames(scene, frames: int, budget: float) -> dict:
    """Simulate up to `frames` frames, timing each; stop early once `budget` seconds are spent."""
    sim = clothsim.Simulation(scene)
    times = []
    started = time.perf_counter()
    for _ in range(frames):
        t0 = time.perf_counter()
        sim.step_frame()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - started > budget:
            break
    return {
        "particles": sim.model.particle_count,
        "substeps_per_frame": sim.substeps,
        "frames_timed": len(times),
        "ms_per_frame": 1e3 * statistics.median(times),
        "ms_per_frame_mean": 1e3 * sum(times) / len(times),
        "realtime_factor": sim.time / sum(times),
    }


# --------------------------------------------------------------------------------------------
# 6. start-up


STARTUP_PROBE = """
import sys, time
import clothsim
from clothsim.cli import bundled_scene_path
imported = time.time()
sim = clothsim.Simulation(clothsim.load_scene(bundled_scene_path("sphere")))
sim.substep()
print(imported, time.time())
"""
"""A new process that builds the lecture's simulation and runs its first substep; it prints the
wall-clock times (time.time(), the same clock as the parent's) when clothsim was imported and
when that substep had finished."""

STARTUP_PROBES = 3
"""Warm probes of the time to the first substep; the median is reported."""


def time_startup() -> dict:
    """Wall time of `clothsim run sphere --frames 1`, cold (empty Numba cache) and warm, and, warm,
    the time from launching a new process to the end of its first substep of the lecture's scene
    (`STARTUP_PROBE`: import, scene, Simulation with its kernels loaded from the cache, one
    substep), with the import's share."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba-cache"))
        command = [sys.executable, "-m", "clothsim.cli", "run", "sphere", "--frames", "1", "--quiet"]
        command += ["--out", str(Path(tmp) / "result")]
        for name in ("cold", "warm", "warm_again"):
            t0 = time.perf_counter()
            subprocess.run(command, env=env, check=True, capture_output=True)
            out[f"{name}_s"] = time.perf_counter() - t0
        probes = []
        for _ in range(STARTUP_PROBES):
            launched = time.time()
            done = subprocess.run(
                [sys.executable, "-c", STARTUP_PROBE], env=env, check=True, capture_output=True, text=True
            )
            imported, simulated = (float(x) for x in done.stdout.split())
            probes.append((simulated - launched, imported - launched))
        out["first_substep_s"], out["import_s"] = statistics.median(probes)
    return out


# --------------------------------------------------------------------------------------------


def _print_table(title: str, header: list[str], rows: list[list], widths: list[int]) -> None:
    print(f"\n{title}")
    line = " ".join(f"{h:>{w}s}" for h, w in zip(header, widths, strict=True))
    print(line)
    print("-" * len(line))
    for row in rows:
        print(" ".join(f"{v:>{w}}" for v, w in zip(row, widths, strict=True)), flush=True)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="32..128, short runs (about 2 minutes)")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    parser.add_argument("--sizes", type=int, nargs="+", help="cloth resolutions n of the substep section")
    parser.add_argument("--solvers", nargs="+", choices=SOLVERS, default=list(SOLVERS))
    parser.add_argument("--threads", type=int, help="Numba threads (default: all cores)")
    parser.add_argument("--budget", type=float, help="wall-clock budget of one timed series [s]")
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    parser.add_argument("--plot", type=Path, default=Path("scaling.png"), help="scaling plot (PNG)")
    args = parser.parse_args(argv)
    if args.threads:
        numba.set_num_threads(args.threads)
    sections = args.only or SECTIONS
    sizes = args.sizes or (QUICK_SIZES if args.quick else SIZES)
    budget = args.budget or (QUICK_BUDGET_S if args.quick else BUDGET_S)
    substeps = QUICK_SUBSTEPS if args.quick else SUBSTEPS
    lecture = clothsim.load_scene(LECTURE)
    reference = clothsim.load_scene(REFERENCE)
    report: dict = {
        "quick": args.quick,
        "threads": numba.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "numba": numba.__version__,
        "load_average_start": _load(),
    }
    print(f"{numba.get_num_threads()} threads, load average {report['load_average_start']}")
    for solver in args.solvers:  # compile or load every kernel before timing
        clothsim.Simulation(lecture_at(lecture, solver, WARMUP_SIZE)).step_frame()
        clothsim.Simulation(lecture_at(lecture, solver, WARMUP_SIZE, self_collision=True)).step_frame()
    clothsim.Simulation(reference_at(reference, WARMUP_SIZE)).step_frame()

    if "bandwidth" in sections or "bound" in sections:
        bw = measure_bandwidth(COPY_BYTES)
        report["bandwidth"] = bw
        print(
            f"\nmemory bandwidth (copy of 2 x {COPY_BYTES >> 20} MiB, read + write): "
            f"numpy {bw['numpy_copy_GBps']:.1f} GB/s, Numba {numba.get_num_threads()} threads "
            f"{bw['parallel_copy_GBps']:.1f} GB/s"
        )

    if "substep" in sections or "bound" in sections:
        series: dict[str, list[dict]] = {}
        plan = [
            (f"{s} (lecture)", lambda n, s=s: lecture_at(lecture, s, n, self_collision=False))
            for s in args.solvers
        ]
        if "mass-spring" in args.solvers or "bound" in sections:
            plan.append(("mass-spring (reference)", lambda n: reference_at(reference, n)))
        if "substep" not in sections:
            plan = plan[-1:]
        rows = []
        for name, make in plan:
            series[name] = []
            for n in sizes:
                r, sim = time_substeps(make(n), substeps, budget)
                r.update(series=name, n=n)
                if name.startswith("mass-spring (reference)"):
                    r.update(mass_spring_bytes(sim.solver, sim.model))
                series[name].append(r)
                rows.append(
                    [
                        name,
                        n,
                        r["particles"],
                        r["substeps_timed"],
                        f"{r['ms_per_substep']:.4f}",
                        f"{r['particle_substeps_per_s'] / 1e6:.1f}",
                    ]
                )
        _print_table(
            "cost per substep (median)",
            ["series", "n", "particles", "timed", "ms/substep", "Mpart-substeps/s"],
            rows,
            [24, 4, 9, 6, 11, 16],
        )
        report["substep"] = [r for rows_ in series.values() for r in rows_]
        if len(sizes) > 1:
            slopes = {
                name: log_log_slope([r["particles"] for r in rs], [r["ms_per_substep"] for r in rs])
                for name, rs in series.items()
            }
            report["scaling_slope"] = slopes
            print(f"\nlog-log slope of ms/substep vs particles, n = {sizes[0]}..{sizes[-1]} (1 = linear):")
            for name, slope in slopes.items():
                print(f"  {name:24s} {slope:.2f}")
            print(plot_scaling(series, args.plot))
        if "bound" in sections:
            r = series["mass-spring (reference)"][-1]
            bound_ms = 1e3 * r["bytes"] / (report["bandwidth"]["bound_GBps"] * 1e9)
            report["bound"] = {
                **{k: r[k] for k in ("n", "particles", "layout", "bytes", "state_bytes", "spring_bytes")},
                "ms_per_substep": r["ms_per_substep"],
                "bound_ms": bound_ms,
                "ratio": r["ms_per_substep"] / bound_ms,
            }
            print(
                f"\nmass-spring substep, reference problem {r['n']} x {r['n']} ({r['layout']}): "
                f"{r['bytes'] / 1e6:.1f} MB touched (state {r['state_bytes'] / 1e6:.1f}, springs "
                f"{r['spring_bytes'] / 1e6:.1f}) -> bound {bound_ms:.3f} ms at "
                f"{report['bandwidth']['bound_GBps']:.1f} GB/s; measured {r['ms_per_substep']:.3f} ms = "
                f"{r['ms_per_substep'] / bound_ms:.2f} x the bound"
            )

    if "layout" in sections:
        rows = []
        report["layout"] = []
        for solver in args.solvers:
            for n in sizes:
                r = time_layouts(lecture_at(lecture, solver, n, self_collision=False), substeps, budget)
                r.update(solver=solver, n=n)
                report["layout"].append(r)
                rows.append(
                    [
                        solver,
                        n,
                        r["substeps_timed"],
                        f"{r['general_ms_per_substep']:.4f}",
                        f"{r['stencil_ms_per_substep']:.4f}",
                        f"{r['speedup']:.2f}",
                    ]
                )
        _print_table(
            "grid stencil against the general layout, lecture without self-collision (median ms/substep)",
            ["solver", "n", "timed", "general", "stencil", "speed-up"],
            rows,
            [12, 4, 6, 10, 10, 9],
        )

    if "reference" in sections:
        rows = []
        report["reference"] = []
        frames = reference.simulation.frame_count
        for n in REFERENCE_SIZES:
            r = time_frames(reference_at(reference, n), frames, budget * 3)
            r["n"] = n
            report["reference"].append(r)
            rows.append(
                [
                    n,
                    r["particles"],
                    r["frames_timed"],
                    f"{r['ms_per_frame']:.3f}",
                    f"{r['ms_per_frame_mean']:.3f}",
                    f"{r['realtime_factor']:.2f}",
                ]
            )
        _print_table(
            "reference problem (16 substeps per 1/60 s frame, 60 frames)",
            ["N", "particles", "frames", "ms/frame", "mean ms/frame", "x real time"],
            rows,
            [4, 9, 6, 9, 13, 11],
        )

    if "lecture" in sections:
        rows = []
        report["lecture"] = []
        size = 64 if args.quick else LECTURE_SIZE
        frames = QUICK_LECTURE_FRAMES if args.quick else lecture.simulation.frame_count
        solver = lecture.simulation.solver.value
        for self_collision in (False, True):
            r = time_frames(
                lecture_at(lecture, solver, size, self_collision=self_collision), frames, budget * 3
            )
            r.update(n=size, solver=solver, self_collision=self_collision)
            report["lecture"].append(r)
            rows.append(
                [
                    solver,
                    size,
                    "on" if self_collision else "off",
                    r["substeps_per_frame"],
                    r["frames_timed"],
                    f"{r['ms_per_frame_mean']:.1f}",
                    f"{r['realtime_factor']:.2f}",
                ]
            )
        _print_table(
            "lecture's scene end to end",
            ["solver", "n", "self-collision", "substeps", "frames", "mean ms/frame", "x real time"],
            rows,
            [6, 4, 14, 8, 6, 13, 11],
        )

    if "startup" in sections:
        s = time_startup()
        report["startup"] = s
        print(
            f"\nstart-up, `clothsim run sphere --frames 1` (whole process): cold {s['cold_s']:.2f} s, "
            f"warm {s['warm_s']:.2f} s, warm again {s['warm_again_s']:.2f} s; warm, from launching a "
            f"process to the end of its first substep {s['first_substep_s']:.2f} s "
            f"(of which importing clothsim {s['import_s']:.2f} s; median of {STARTUP_PROBES})"
        )

    report["load_average_end"] = _load()
    print(f"\nload average at the end {report['load_average_end']}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


if __name__ == "__main__":
    main()
