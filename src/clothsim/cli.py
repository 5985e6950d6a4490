"""The `clothsim` command.

    clothsim run SCENE [--out DIR] [--frames N | --duration S] [--resolution N [N]] [--solver NAME]
                       [--substeps N] [--precision float32|float64] [--video] [--gif] [--quiet]
    clothsim demo [--out DIR] [--gif] [--no-video]   the lecture's scene into ./out/sphere, with
                                                     out/sphere/sphere.mp4
    clothsim render DIR [--out FILE|DIR] [--gif] [--frames SEL] [--still FRAME ...] [--png]
                        [--size W H] [--fps F] [--quiet]
    clothsim export DIR --format obj|ply|usd [--out PATH] [--frames SEL] [--quiet]
    clothsim view SCENE|DIR [--port N] [--host ADDR]   live viewer in the browser
    clothsim scenes                    list the bundled scenes

SCENE is a path to a TOML file or the name of a bundled scene ("sphere", "hanging", ...); DIR is
a result directory written by `run`. Bad input and a missing optional dependency exit with status
2 and a one-line message (for the latter, what to install); an unstable simulation with status 1.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace
from importlib import resources
from pathlib import Path

from clothsim.io.dependencies import MissingDependencyError
from clothsim.io.exporters import ExportError
from clothsim.render.renderer import RenderError
from clothsim.results import ResultError, load_result, prepare_output_directory
from clothsim.scene import ClothShape, Precision, Scene, SceneError, SolverName, load_scene
from clothsim.viewer.server import ViewerError

__all__ = ["main", "build_parser", "bundled_scene_path", "bundled_scene_names"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

SLOW_FIRST_FRAME = 5.0
"""A first frame that takes over a second and this many times the mean of the others is taken to
have compiled the kernels (a first run after installing or changing clothsim), and the summary
says so."""


class CommandError(Exception):
    """Bad input found by a command; printed as one line, exit status 2."""


def bundled_scene_names() -> list[str]:
    folder = resources.files("clothsim") / "scenes"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def bundled_scene_path(name: str) -> Path:
    """Path of the bundled scene `name` (without .toml)."""
    return Path(str(resources.files("clothsim") / "scenes" / f"{name}.toml"))


def _resolve_scene_argument(arg: str) -> Path:
    """The scene file that `run`'s argument names: a file of that name, a path (a .toml name, or
    one with a folder in it), else the bundled scene of that name. A folder of the name does not
    hide the bundled scene: `clothsim run sphere --out sphere` makes one, and a later `clothsim
    run sphere` there still runs the bundled scene."""
    path = Path(arg)
    if path.is_file() or path.suffix == ".toml" or "/" in arg:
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
    extra = scene.extra_cloths
    if getattr(args, "no_self_collision", False):
        cloth = replace(cloth, self_collision=False)
        extra = tuple(replace(c, self_collision=False) for c in extra)
    return replace(scene, simulation=sim, cloth=cloth, extra_cloths=extra).validated()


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
    p.add_argument(
        "--no-self-collision",
        action="store_true",
        help="turn self-collision off (faster; the cloth may pass through itself)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _start_video(sim, out_dir: Path, *, mp4: bool, gif: bool):
    """A FrameRecorder for DIR/NAME.mp4 and/or DIR/NAME.gif that has the initial frame already."""
    from clothsim.render import FrameRecorder, default_video_path

    prepare_output_directory(out_dir)  # refuse a bad directory before anything is rendered
    recorder = FrameRecorder(
        sim.scene,
        sim.faces,
        sim.positions,
        mp4=default_video_path(out_dir) if mp4 else None,
        gif=default_video_path(out_dir, ".gif") if gif else None,
        fps=1.0 / sim.frame_dt,
    )
    recorder.add(sim.positions, sim.time)
    return recorder


def simulate(scene: Scene, out: str | None, *, quiet: bool, video: bool = False, gif: bool = False) -> int:
    """Run a scene to disk with a progress bar and a one-line summary; return the exit code.

    With `video` (`gif`), every frame is also rendered as it is simulated into DIR/NAME.mp4
    (DIR/NAME.gif); a failed or interrupted run keeps the video of the frames before it.
    """
    from contextlib import nullcontext

    from tqdm import tqdm

    from clothsim.simulation import Simulation, SimulationError

    sim = Simulation(scene)
    out_dir = Path(out) if out else Path(scene.output.directory)
    recorder = _start_video(sim, out_dir, mp4=video, gif=gif) if video or gif else None
    total = sim.frame_count
    bar = tqdm(total=total, unit="frame", disable=quiet or None, file=sys.stderr, dynamic_ncols=True)
    bar.set_description(
        f"{sim.model.particle_count} particles, {sim.solver.name}, {sim.substeps} substeps"
        + (", rendering" if recorder else "")
    )

    first_frame = [0.0]
    rendering = [0.0]  # seconds spent rendering the frames, which the run's wall time includes
    # The library's notices (a first compile of the kernels) above the bar.
    logger, notices = logging.getLogger("clothsim"), _BarNotices(bar)
    level = logger.level
    if not quiet:
        logger.addHandler(notices)
        logger.setLevel(logging.INFO)

    def on_frame(done: int, _total: int) -> None:
        if recorder is not None:
            rendered = time.perf_counter()
            recorder.add(sim.state.particle_q, sim.time)
            rendering[0] += time.perf_counter() - rendered
        if done == 1:
            first_frame[0] = time.perf_counter() - started - rendering[0]
        bar.update(1)

    started = time.perf_counter()
    try:
        with recorder or nullcontext():
            sim.run(out_dir, on_frame=on_frame)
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
    finally:
        logger.removeHandler(notices)
        logger.setLevel(level)
    bar.close()
    wall = time.perf_counter() - started
    videos = "".join(f", {p}" for p in recorder.targets) if recorder else ""
    print(summary_line(total, sim.time, wall, first_frame[0], f"{out_dir}{videos}", rendering=rendering[0]))
    return EXIT_OK


class _BarNotices(logging.Handler):
    """Prints the library's INFO messages (`clothsim.kernel_cache`: the kernels are being
    compiled) as lines of their own above a tqdm progress bar, which redraws itself below."""

    def __init__(self, bar):
        super().__init__(logging.INFO)
        self.bar = bar

    def emit(self, record: logging.LogRecord) -> None:
        self.bar.write(f"clothsim: {record.getMessage()}", file=sys.stderr)


def summary_line(
    frames: int, simulated: float, wall: float, first_frame: float, where: str, *, rendering: float = 0.0
) -> str:
    """The one-line summary of a run of `frames` frames, `simulated` seconds in `wall` seconds, of
    which the first frame's simulation took `first_frame` and rendering the video (`--video`, the
    demo) took `rendering`. With a video it says how long the rendering took and gives the
    simulation's own real-time factor; when the first frame compiled the kernels (see
    SLOW_FIRST_FRAME), it says so and gives the real-time factor of the frames after it too."""
    rate = f"{simulated / wall:.2g}x real time" if wall > 0 else "real time factor unknown"
    simulating = wall - rendering
    notes = []
    if rendering > 0 and simulating > 0:
        notes.append(
            f"{rendering:.1f} s of it rendering the video,"
            f" the simulation alone {simulated / simulating:.2g}x real time"
        )
    rest = simulating - first_frame
    if frames > 1 and first_frame > 1.0 and rest > 0 and first_frame > SLOW_FIRST_FRAME * rest / (frames - 1):
        after = simulated * (frames - 1) / frames / rest
        notes.append(
            f"{first_frame:.1f} s of it in the first frame, compiling the kernels, which later runs"
            f" load from the cache; {after:.2g}x real time after it"
            + (", not counting the rendering" if rendering > 0 else "")
        )
    if notes:
        rate += " (" + "; ".join(notes) + ")"
    return f"clothsim: {frames} frames ({simulated:.2f} s simulated) in {wall:.2f} s, {rate} -> {where}"


def _cmd_run(args: argparse.Namespace) -> int:
    scene = apply_overrides(load_scene(_resolve_scene_argument(args.scene)), args)
    return simulate(scene, args.out, quiet=args.quiet, video=args.video, gif=args.gif)


def _cmd_demo(args: argparse.Namespace) -> int:
    scene = load_scene(bundled_scene_path("sphere"))
    return simulate(scene, args.out or "out/sphere", quiet=args.quiet, video=not args.no_video, gif=args.gif)


def _frame_selection(text: str | None, result) -> list[int]:
    from clothsim.render import parse_frame_selection

    try:
        return parse_frame_selection(text, result.frame_count)
    except ValueError as exc:
        raise CommandError(f"--{exc}") from None


def _cmd_render(args: argparse.Namespace) -> int:
    from clothsim.render import default_video_path, render_result, render_stills

    result = load_result(args.directory)
    frames = _frame_selection(args.frames, result)
    size = tuple(args.size) if args.size else None
    if size and (size[0] % 2 or size[1] % 2 or min(size) < 16):
        raise CommandError(f"--size {size[0]} {size[1]}: width and height must be even numbers >= 16")
    if args.still or args.png:
        if args.still:
            frames = _frame_selection(",".join(str(f) for f in args.still), result)
        paths = render_stills(result, frames, args.out, size=size, progress=not args.quiet)
    else:
        out = Path(args.out) if args.out else default_video_path(args.directory)
        if out.suffix not in (".mp4", ".gif"):
            raise CommandError(f"--out {out}: a video file name must end in .mp4 or .gif")
        gif = out.with_suffix(".gif") if args.gif or out.suffix == ".gif" else None
        mp4 = out if out.suffix == ".mp4" else None
        paths = render_result(
            result, mp4=mp4, gif=gif, frames=frames, size=size, fps=args.fps, progress=not args.quiet
        )
    shown = ", ".join(str(p) for p in paths[:3]) + (f", ... ({len(paths)} files)" if len(paths) > 3 else "")
    print(f"clothsim: rendered {len(frames)} frames -> {shown}")
    return EXIT_OK


def _cmd_export(args: argparse.Namespace) -> int:
    from clothsim.io import export

    result = load_result(args.directory)
    frames = _frame_selection(args.frames, result)
    paths = export(result, args.format, args.out, frames=frames, progress=not args.quiet)
    where = paths[0].parent if len(paths) > 1 else paths[0]
    files = f"{len(paths)} file" + ("s" if len(paths) != 1 else "")
    print(f"clothsim: exported {len(frames)} frames as {args.format} -> {where} ({files})")
    return EXIT_OK


def _cmd_view(args: argparse.Namespace) -> int:
    from clothsim.viewer import serve

    target = Path(args.target)
    if (target / "result.json").exists():
        if args.resolution or args.solver or args.substeps:
            raise CommandError(f"{target} is a result: --resolution, --solver and --substeps apply to scenes")
        source = load_result(target)
    else:
        source = apply_overrides(load_scene(_resolve_scene_argument(args.target)), args)
    return serve(source, host=args.host, port=args.port)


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
    run.add_argument("--video", action="store_true", help="render DIR/NAME.mp4 while simulating")
    run.add_argument("--gif", action="store_true", help="render DIR/NAME.gif while simulating")
    run.set_defaults(func=_cmd_run)

    demo = sub.add_parser(
        "demo", help="the lecture's scene: a cloth falls onto a sphere, into ./out/sphere with sphere.mp4"
    )
    demo.add_argument("--out", metavar="DIR", help="result directory (default out/sphere)")
    demo.add_argument("--gif", action="store_true", help="also render DIR/NAME.gif")
    demo.add_argument("--no-video", action="store_true", help="simulate only, no video")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_cmd_demo)

    frames_help = 'frames to use: "START:STOP[:STEP]", "N" or "A,B,C" (default all)'
    render = sub.add_parser("render", help="render a result into a video (MP4, GIF) or PNG stills")
    render.add_argument("directory", metavar="DIR", help="result directory")
    render.add_argument(
        "--out", metavar="PATH", help="video file (.mp4 or .gif; default DIR/NAME.mp4), or the PNGs' folder"
    )
    render.add_argument("--gif", action="store_true", help="also write a GIF beside the MP4")
    render.add_argument("--frames", metavar="SEL", help=frames_help)
    render.add_argument(
        "--still", type=int, nargs="+", metavar="FRAME", help="write these frames as PNG stills (no video)"
    )
    render.add_argument("--png", action="store_true", help="write every selected frame as a PNG (no video)")
    render.add_argument("--size", type=_positive_int, nargs=2, metavar=("W", "H"), help="image size [pixels]")
    render.add_argument("--fps", type=_positive_float, help="video frames per second (default the result's)")
    render.add_argument("--quiet", action="store_true", help="no progress bar")
    render.set_defaults(func=_cmd_render)

    from clothsim.io import export_formats

    export = sub.add_parser("export", help="export a result as an OBJ or PLY sequence or a USD stage")
    export.add_argument("directory", metavar="DIR", help="result directory")
    export.add_argument("--format", required=True, choices=export_formats(), help="file format")
    export.add_argument("--out", metavar="PATH", help="folder (obj, ply) or file (usd); default inside DIR")
    export.add_argument("--frames", metavar="SEL", help=frames_help)
    export.add_argument("--quiet", action="store_true", help="no progress bar")
    export.set_defaults(func=_cmd_export)

    view = sub.add_parser("view", help="live viewer in the browser: simulate a scene, or play back a result")
    view.add_argument("target", metavar="SCENE|DIR", help="scene file, bundled scene name, or result folder")
    view.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    view.add_argument("--port", type=_positive_int, default=8080, help="port (default 8080)")
    view.add_argument("--resolution", type=_positive_int, nargs="+", metavar="N", help="grid size (SCENE)")
    view.add_argument("--solver", choices=[s.value for s in SolverName], help="solver (SCENE)")
    view.add_argument("--substeps", type=_positive_int, metavar="N", help="solver steps per frame (SCENE)")
    view.set_defaults(func=_cmd_view)

    scenes = sub.add_parser("scenes", help="list the bundled scenes")
    scenes.set_defaults(func=_cmd_scenes)

    from clothsim.check import add_check_command  # the checker shares no code with the solver

    add_check_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, ResultError, CommandError, RenderError, ExportError, ViewerError) as exc:
        print(f"clothsim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except MissingDependencyError as exc:
        print(f"clothsim: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
