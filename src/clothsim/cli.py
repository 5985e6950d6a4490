"""The `clothsim` command.

    clothsim run SCENE [--out DIR] [--frames N | --duration S] [--resolution N [N]] [--solver NAME]
                       [--substeps N] [--precision float32|float64] [--quiet]
    clothsim demo [--out DIR]          the lecture's scene into ./out/sphere
    clothsim scenes                    list the bundled scenes

SCENE is a path to a TOML file or the name of a bundled scene ("sphere", "hanging", ...).
Bad input exits with status 2 and a one-line message; an unstable simulation with status 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from importlib import resources
from pathlib import Path

from clothsim.results import ResultError
from clothsim.scene import ClothShape, Precision, Scene, SceneError, SolverName, load_scene

__all__ = ["main", "build_parser", "bundled_scene_path", "bundled_scene_names"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class CommandError(Exception):
    """Bad input found by a command; printed as one line, exit status 2."""


def bundled_scene_names() -> list[str]:
    folder = resources.files("clothsim") / "scenes"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def bundled_scene_path(name: str) -> Path:
    """Path of the bundled scene `name` (without .toml)."""
    return Path(str(resources.files("clothsim") / "scenes" / f"{name}.toml"))


def _resolve_scene_argument(arg: str) -> Path:
    path = Path(arg)
    if path.exists() or path.suffix == ".toml" or "/" in arg:
        return path
    if arg in bundled_scene_names():
        return bundled_scene_path(arg)
    return path  # load_scene reports it as not found


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{value} must be a finite number > 0")
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own usage errors: status 2, no traceback
        self.print_usage(sys.stderr)
        print(f"clothsim: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def apply_overrides(scene: Scene, args: argparse.Namespace) -> Scene:
    """Apply the command line's overrides to a scene and validate the result."""
    sim, cloth = scene.simulation, scene.cloth
    if getattr(args, "duration", None) is not None:
        sim = replace(sim, duration=args.duration)
    if getattr(args, "frames", None) is not None:
        sim = replace(sim, duration=args.frames / sim.fps)
    if getattr(args, "solver", None) is not None:
        sim = replace(sim, solver=SolverName(args.solver))
    if getattr(args, "substeps", None) is not None:
        sim = replace(sim, substeps=args.substeps)
    if getattr(args, "precision", None) is not None:
        sim = replace(sim, precision=Precision(args.precision))
    if getattr(args, "resolution", None) is not None:
        if cloth.shape is not ClothShape.GRID:
            raise CommandError("--resolution applies to a grid cloth; this scene's cloth is a mesh")
        res = args.resolution
        cloth = replace(cloth, resolution=(res[0], res[-1]))
    return replace(scene, simulation=sim, cloth=cloth).validated()


def _add_simulation_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", help="result directory (default: the scene's [output] directory)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--frames", type=_positive_int, metavar="N", help="number of frames to simulate")
    length.add_argument("--duration", type=_positive_float, metavar="S", help="simulated time [s]")
    p.add_argument(
        "--resolution", type=_positive_int, nargs="+", metavar="N", help="grid vertices: N (square) or NX NZ"
    )
    p.add_argument("--solver", choices=[s.value for s in SolverName], help="solver")
    p.add_argument("--substeps", type=_positive_int, metavar="N", help="solver steps per frame")
    p.add_argument("--precision", choices=[p.value for p in Precision], help="state precision")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def simulate(scene: Scene, out: str | None, *, quiet: bool) -> int:
    """Run a scene to disk with a progress bar and a one-line summary; return the exit code."""
    from tqdm import tqdm

    from clothsim.simulation import Simulation, SimulationError

    sim = Simulation(scene)
    out_dir = Path(out) if out else Path(scene.output.directory)
    total = sim.frame_count
    bar = tqdm(total=total, unit="frame", disable=quiet or None, file=sys.stderr, dynamic_ncols=True)
    bar.set_description(f"{sim.model.particle_count} particles, {sim.solver.name}, {sim.substeps} substeps")
    started = time.perf_counter()
    try:
        sim.run(out_dir, on_frame=lambda done, _: bar.update(1))
    except SimulationError as exc:
        bar.close()
        print(f"clothsim: {exc} Frames before it are in {out_dir}.", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        bar.close()
        print(
            f"clothsim: interrupted after {sim.frame} frames; the finished frames are readable in {out_dir}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    bar.close()
    wall = time.perf_counter() - started
    print(
        f"clothsim: {total} frames ({sim.time:.2f} s simulated) in {wall:.2f} s, "
        f"{sim.realtime_factor(wall):.1f}x real time -> {out_dir}"
    )
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    scene = apply_overrides(load_scene(_resolve_scene_argument(args.scene)), args)
    return simulate(scene, args.out, quiet=args.quiet)


def _cmd_demo(args: argparse.Namespace) -> int:
    scene = load_scene(bundled_scene_path("sphere"))
    return simulate(scene, args.out or "out/sphere", quiet=args.quiet)


def _cmd_scenes(args: argparse.Namespace) -> int:
    for name in bundled_scene_names():
        first = bundled_scene_path(name).read_text(encoding="utf-8").splitlines()[0].lstrip("# ")
        print(f"{name:16s} {first}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="clothsim", description="A fast, physically based cloth simulator.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="simulate a scene file (or a bundled scene by name)")
    run.add_argument("scene", help="scene file (TOML) or bundled scene name")
    _add_simulation_options(run)
    run.set_defaults(func=_cmd_run)

    demo = sub.add_parser("demo", help="the lecture's scene: a cloth falls onto a sphere, into ./out/sphere")
    demo.add_argument("--out", metavar="DIR", help="result directory (default out/sphere)")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_cmd_demo)

    scenes = sub.add_parser("scenes", help="list the bundled scenes")
    scenes.set_defaults(func=_cmd_scenes)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, ResultError, CommandError) as exc:
        print(f"clothsim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
