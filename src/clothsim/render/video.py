"""Videos, GIFs and stills: rendered frames written with imageio (its bundled ffmpeg for MP4,
Pillow for GIF and PNG).

Files are written into a temporary folder and moved into place when finished, so an interrupted
render never leaves a half-written video under the final name (and a video rendered while
simulating does not sit in the result directory before the result's header does).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from clothsim.io.dependencies import require
from clothsim.render.renderer import Renderer, RenderError
from clothsim.results import Result
from clothsim.scene import RenderSettings, Scene

__all__ = [
    "FrameRecorder",
    "default_video_path",
    "parse_frame_selection",
    "render_result",
    "render_stills",
    "write_png",
    "VIDEO_CRF",
]

VIDEO_CRF = 18
"""x264 constant rate factor of MP4s: 18 is visually lossless for this kind of clean rendering."""

VIDEO_PRESET = "fast"
"""x264 preset: encoding runs in ffmpeg's own process alongside the renderer; "fast" keeps it from
becoming the bottleneck on two cores at a few per cent larger files than "medium"."""

IMAGEIO = "imageio[ffmpeg]>=2.34"


def default_video_path(result_dir: str | Path, suffix: str = ".mp4") -> Path:
    """DIR/NAME.mp4 where NAME is the result directory's name (out/sphere -> out/sphere/sphere.mp4)."""
    result_dir = Path(result_dir)
    return result_dir / f"{result_dir.resolve().name}{suffix}"


def parse_frame_selection(text: str | None, frame_count: int) -> list[int]:
    """Frames chosen by "START:STOP[:STEP]" (Python slice, negative counts from the end), "N" or
    "A,B,C"; None or "all" is every frame.

    Raises:
        ValueError: the text is not one of these forms or picks no frame; the message says so.
    """
    every = list(range(frame_count))
    if text is None or text == "all":
        return every
    allowed = f'"START:STOP[:STEP]", "N" or "A,B,C" with frame numbers from 0 to {frame_count - 1}'
    try:
        if ":" in text:
            parts = [int(p) if p.strip() else None for p in text.split(":")]
            if len(parts) > 3 or parts[-1] == 0 and len(parts) == 3:
                raise ValueError
            chosen = every[slice(*parts)]
        else:
            chosen = [_frame_index(int(p), frame_count) for p in text.split(",")]
    except (ValueError, IndexError):
        raise ValueError(f"frames {text!r}: must be {allowed}") from None
    if not chosen:
        raise ValueError(f"frames {text!r} selects no frame; the result has frames 0 to {frame_count - 1}")
    return chosen


def _frame_index(index: int, frame_count: int) -> int:
    if not -frame_count <= index < frame_count:
        raise IndexError(index)
    return index % frame_count


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as PNG."""
    iio = require("imageio.v3", pip=IMAGEIO, purpose="writing PNG images")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, image, extension=".png")
    return path


class _Mp4Writer:
    def __init__(self, path: Path, fps: float):
        imageio = require("imageio", pip=IMAGEIO, purpose="MP4 video")
        require("imageio_ffmpeg", pip=IMAGEIO, purpose="MP4 video")
        self._writer = imageio.v2.get_writer(
            path,
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=2,  # sizes are even (checked in [render]); never rescale
            quality=None,
            output_params=["-crf", str(VIDEO_CRF), "-preset", VIDEO_PRESET, "-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )

    def add(self, image: np.ndarray) -> None:
        self._writer.append_data(image)

    def close(self) -> None:
        self._writer.close()


class _GifWriter:
    """Collects frames scaled to `width` and writes one looping GIF at close (GIF needs them all)."""

    def __init__(self, path: Path, fps: float, width: int):
        self._iio = require("imageio.v3", pip=IMAGEIO, purpose="GIF images")
        from PIL import Image

        self._image = Image
        self.path, self.fps, self.width = path, fps, width
        self.frames: list[np.ndarray] = []

    def add(self, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        size = (self.width, max(2, round(h * self.width / w)))
        small = self._image.fromarray(image).resize(size, self._image.Resampling.LANCZOS)
        self.frames.append(np.asarray(small))

    def close(self) -> None:
        if self.frames:
            # GIF delays are whole hundredths of a second.
            delay = max(2, round(100 / self.fps)) * 10
            self._iio.imwrite(self.path, np.stack(self.frames), extension=".gif", duration=delay, loop=0)


class FrameRecorder:
    """Renders frames as they arrive and writes them to an MP4 and/or a GIF.

    `clothsim run --video` feeds it each frame as it is simulated; `render_result` feeds it the
    frames of a stored result. The files appear under their names at `close`.

    Args:
        scene: the scene (colliders and `[render]` settings).
        faces: cloth triangles, (T, 3).
        first_positions: the first frame's vertices [m], (V, 3): the default camera frames it.
        mp4: path of the MP4 to write, or None.
        gif: path of the GIF to write, or None.
        fps: frames per second of the video.
        settings: `[render]` settings instead of the scene's.
    """

    def __init__(
        self,
        scene: Scene,
        faces: np.ndarray,
        first_positions: np.ndarray,
        *,
        mp4: str | Path | None,
        gif: str | Path | None = None,
        fps: float,
        settings: RenderSettings | None = None,
    ):
        if mp4 is None and gif is None:
            raise ValueError("FrameRecorder needs an mp4 or a gif path")
        self.targets = [Path(p) for p in (mp4, gif) if p is not None]
        self.renderer = Renderer(scene, faces, first_positions, settings=settings)
        self._tmp = Path(tempfile.mkdtemp(prefix="clothsim-video-"))
        self._writers = []
        self._temp_paths = []
        try:
            if mp4 is not None:
                self._temp_paths.append(self._tmp / "video.mp4")
                self._writers.append(_Mp4Writer(self._temp_paths[-1], fps))
            if gif is not None:
                self._temp_paths.append(self._tmp / "video.gif")
                self._writers.append(_GifWriter(self._temp_paths[-1], fps, self.renderer.settings.gif_width))
        except BaseException:
            self._cleanup()
            raise
        self.frame_count = 0

    def add(self, positions: np.ndarray, time: float = 0.0) -> np.ndarray:
        """Render one frame, cloth vertices [m] (V, 3) at `time` [s], append it; return the image."""
        image = self.renderer.render(positions, time)
        for writer in self._writers:
            writer.add(image)
        self.frame_count += 1
        return image

    def close(self) -> list[Path]:
        """Finish the files and move them into place; return their paths."""
        try:
            for writer in self._writers:
                writer.close()
            self._writers = []
            for temp, target in zip(self._temp_paths, self.targets, strict=True):
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(temp, target)
        finally:
            self._cleanup()
        return self.targets

    def _cleanup(self) -> None:
        for writer in self._writers:
            try:
                writer.close()
            except Exception:  # already failing: the first error is the one to report
                pass
        self._writers = []
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> FrameRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        from clothsim.simulation import SimulationError

        # A run that blew up or was interrupted keeps the video of the frames before it.
        if exc_type is None or issubclass(exc_type, (SimulationError, KeyboardInterrupt)):
            self.close()
        else:
            self._cleanup()


def _progress(total: int, enabled: bool, what: str):
    """A progress bar on stderr when enabled and stderr is a terminal."""
    from tqdm import tqdm

    disable = None if enabled else True  # None: tqdm shows it only on a terminal
    return tqdm(total=total, unit="frame", desc=what, disable=disable, file=sys.stderr, dynamic_ncols=True)


def _settings(result: Result, size: tuple[int, int] | None) -> tuple[Scene, RenderSettings]:
    scene = result.scene
    settings = scene.render if size is None else replace(scene.render, resolution=tuple(size))
    if settings.resolution[0] % 2 or settings.resolution[1] % 2:
        raise RenderError(f"image size {settings.resolution}: width and height must be even (for H.264)")
    return scene, settings


def render_result(
    result: Result,
    *,
    mp4: str | Path | None = None,
    gif: str | Path | None = None,
    frames: Sequence[int] | None = None,
    size: tuple[int, int] | None = None,
    fps: float | None = None,
    progress: bool = False,
) -> list[Path]:
    """Render a stored result into an MP4 and/or a GIF without simulating again.

    Args:
        result: from `clothsim.load_result`.
        mp4: MP4 path; default DIR/NAME.mp4 when gif is None too.
        gif: GIF path, or None for none.
        frames: frame indices to render; default all.
        size: (width, height) in pixels instead of `[render] resolution`.
        fps: frames per second; default the result's.
        progress: show a progress bar on stderr.

    Returns:
        the paths written.
    """
    if result.frame_count == 0:
        raise RenderError(f"{result.directory}: the result has no frames to render")
    if mp4 is None and gif is None:
        mp4 = default_video_path(result.directory)
    frames = list(range(result.frame_count)) if frames is None else list(frames)
    scene, settings = _settings(result, size)
    recorder = FrameRecorder(
        scene, result.faces, result.positions[0], mp4=mp4, gif=gif, fps=fps or result.fps, settings=settings
    )
    with recorder, _progress(len(frames), progress, "rendering") as bar:
        for index in frames:
            recorder.add(result.positions[index], float(result.times[index]))
            bar.update(1)
    return recorder.targets


def render_stills(
    result: Result,
    frames: Sequence[int],
    directory: str | Path | None = None,
    *,
    size: tuple[int, int] | None = None,
    progress: bool = False,
) -> list[Path]:
    """Render chosen frames to PNG files DIRECTORY/NAME.FRAME.png (frame numbers zero-padded).

    Args:
        result: from `clothsim.load_result`.
        frames: frame indices.
        directory: where the PNGs go; default the result directory.
        size: (width, height) in pixels instead of `[render] resolution`.
        progress: show a progress bar on stderr.
    """
    if result.frame_count == 0:
        raise RenderError(f"{result.directory}: the result has no frames to render")
    directory = Path(directory) if directory is not None else Path(result.directory)
    name = Path(result.directory).resolve().name
    digits = max(4, len(str(result.frame_count - 1)))
    scene, settings = _settings(result, size)
    paths = []
    with Renderer(scene, result.faces, result.positions[0], settings=settings) as renderer:
        with _progress(len(frames), progress, "rendering stills") as bar:
            for index in frames:
                image = renderer.render(result.positions[index], float(result.times[index]))
                paths.append(write_png(directory / f"{name}.{index:0{digits}d}.png", image))
                bar.update(1)
    return paths
