"""The live viewer: a scene simulated, or a result played back, streamed to a browser with viser.

`serve(scene)` simulates frame by frame while playing and keeps every frame, so the slider can
go back to any frame simulated so far; `serve(result)` plays a stored result in a loop. Both show
the cloth (front and back in the scene's `[render]` colours), every collider at its pose, and
controls: play/pause, reset (back to frame 0; a simulation starts again), a frame slider.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from clothsim.io.dependencies import require
from clothsim.results import Result
from clothsim.scene import Scene

__all__ = ["ViewerError", "serve", "Viewer", "DEFAULT_HOST", "DEFAULT_PORT"]

DEFAULT_HOST = "127.0.0.1"
"""Only this machine can connect unless the caller asks for another address."""

DEFAULT_PORT = 8080

IDLE_POLL = 0.05
"""Seconds between checks of the controls while paused."""


class ViewerError(RuntimeError):
    """The viewer cannot start (e.g. the port is taken); the message says why."""


def _rgb255(color) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in color)


# ---- where frames come from -----------------------------------------------------------------


class _ResultFrames:
    """A stored result's frames."""

    def __init__(self, result: Result):
        if result.frame_count == 0:
            raise ViewerError(f"{result.directory}: the result has no frames to show")
        self.result = result
        self.scene = result.scene
        self.faces = np.asarray(result.faces, np.int32)
        self.fps = result.fps
        self.total = result.frame_count
        self.error: str | None = None

    @property
    def available(self) -> int:
        return self.total

    def get(self, index: int) -> tuple[np.ndarray, float]:
        return np.asarray(self.result.positions[index], np.float32), float(self.result.times[index])

    def advance(self) -> bool:
        return False

    def reset(self) -> None:
        pass


class _LiveFrames:
    """Frames of a simulation, computed on demand and kept."""

    def __init__(self, scene: Scene):
        from clothsim.simulation import Simulation

        self._make = lambda: Simulation(scene)
        self.sim = self._make()
        self.scene = self.sim.scene
        self.faces = np.asarray(self.sim.faces, np.int32)
        self.fps = 1.0 / self.sim.frame_dt
        self.total = self.sim.frame_count + 1
        self.error: str | None = None
        self._frames = [(self.sim.positions.astype(np.float32), self.sim.time)]

    @property
    def available(self) -> int:
        return len(self._frames)

    def get(self, index: int) -> tuple[np.ndarray, float]:
        return self._frames[index]

    def advance(self) -> bool:
        """Simulate one more frame; False when the scene is done or the simulation failed."""
        from clothsim.simulation import SimulationError

        if self.available >= self.total or self.error:
            return False
        try:
            self.sim.step_frame()
        except SimulationError as exc:
            self.error = str(exc)
            return False
        self._frames.append((self.sim.positions.astype(np.float32), self.sim.time))
        return True

    def reset(self) -> None:
        self.sim = self._make()
        self.error = None
        self._frames = self._frames[:1]


# ---- the viewer -----------------------------------------------------------------------------


@dataclass
class _Controls:
    playing: bool = True
    frame: int = 0
    requested: int | None = None
    reset: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class Viewer:
    """A viser server showing one scene or result. `run()` plays until interrupted.

    Args:
        source: a Scene (simulated live) or a Result (played back).
        host: address to listen on.
        port: port to listen on.
    """

    def __init__(self, source: Scene | Result, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        viser = require("viser", pip="viser>=1.0", purpose="the live viewer", extra="all")
        from clothsim.render.camera import frame_camera, up_direction
        from clothsim.render.geometry import scene_geometry

        self.frames = _ResultFrames(source) if isinstance(source, Result) else _LiveFrames(source)
        scene = self.frames.scene
        first, _ = self.frames.get(0)
        self.geometry = scene_geometry(scene, first)
        up = up_direction(scene)
        camera = frame_camera(scene.render, up, self.geometry.points)
        try:
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        except OSError as exc:
            raise ViewerError(f"cannot listen on {host}:{port} ({exc}); choose another --port") from None
        self.host, self.port = host, self.server.get_port()
        self.controls = _Controls()

        s = self.server.scene
        s.set_up_direction(tuple(float(c) for c in up))
        self.server.initial_camera.position = tuple(float(c) for c in camera.position)
        self.server.initial_camera.look_at = tuple(float(c) for c in camera.target)
        self.server.initial_camera.up = tuple(float(c) for c in up)
        self.server.initial_camera.fov = np.radians(scene.render.fov)
        colors = scene.render
        # Two one-sided meshes give the cloth's two colours (three.js draws one colour per mesh).
        self._cloth = [
            s.add_mesh_simple(
                f"/cloth/{side}",
                first,
                self.frames.faces,
                color=_rgb255(color),
                side=side,
                flat_shading=False,
            )
            for side, color in (("front", colors.cloth_front), ("back", colors.cloth_back))
        ]
        self._colliders = []
        for c in self.geometry.colliders:
            color = colors.ground_color if c.is_plane else colors.collider_color
            handle = s.add_mesh_simple(
                f"/colliders/{c.name}", c.mesh.vertices, c.mesh.faces, color=_rgb255(color), side="double"
            )
            self._colliders.append((handle, c))
        self._place_colliders(0.0, force=True)
        self._build_gui()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def _build_gui(self) -> None:
        gui = self.server.gui
        self._play = gui.add_button("Pause", icon=None)
        self._reset = gui.add_button("Reset")
        self._slider = gui.add_slider(
            "Frame", min=0, max=max(self.frames.total - 1, 1), step=1, initial_value=0
        )
        self._status = gui.add_markdown(self._status_text(0, 0.0))
        c = self.controls

        @self._play.on_click
        def _(_event) -> None:
            with c.lock:
                c.playing = not c.playing
            self._play.label = "Pause" if c.playing else "Play"

        @self._reset.on_click
        def _(_event) -> None:
            with c.lock:
                c.reset = True

        @self._slider.on_update
        def _(_event) -> None:
            with c.lock:
                if self._slider.value != c.frame:
                    c.requested = int(self._slider.value)

    def _status_text(self, index: int, t: float) -> str:
        text = f"t = {t:.3f} s, frame {index} of {self.frames.total - 1}"
        if self.frames.available < self.frames.total:
            text += f" ({self.frames.available} simulated)"
        if self.frames.error:
            text += f"\n\n**Stopped:** {self.frames.error}"
        return text

    def _place_colliders(self, t: float, *, force: bool = False) -> None:
        from clothsim.keyframes import quat_from_matrix

        for handle, c in self._colliders:
            if c.is_static and not force:
                continue
            m = c.matrix(t)
            handle.position = tuple(float(v) for v in m[:3, 3])
            handle.wxyz = tuple(float(v) for v in quat_from_matrix(m[:3, :3]))

    def show(self, index: int) -> None:
        """Send frame `index` to every browser."""
        q, t = self.frames.get(index)
        with self.server.atomic():
            for handle in self._cloth:
                handle.vertices = q
            self._place_colliders(t)
            with self.controls.lock:
                self.controls.frame = index
            self._slider.value = index
            self._status.content = self._status_text(index, t)

    def step(self) -> None:
        """One tick of the player: apply the controls, advance one frame if playing."""
        c = self.controls
        with c.lock:
            reset, requested, playing, frame = c.reset, c.requested, c.playing, c.frame
            c.reset, c.requested = False, None
        if reset:
            self.frames.reset()
            self.show(0)
            return
        if requested is not None:
            self.show(min(requested, self.frames.available - 1))
            return
        if not playing:
            return
        nxt = frame + 1
        if nxt >= self.frames.total:
            nxt = 0  # loop
        elif nxt >= self.frames.available and not self.frames.advance():
            nxt = 0 if not self.frames.error else frame
        self.show(nxt)

    def run(self, *, duration: float | None = None) -> None:
        """Play until interrupted (or for `duration` seconds), at the frame rate at most."""
        started = time.perf_counter()
        period = 1.0 / self.frames.fps
        while duration is None or time.perf_counter() - started < duration:
            tick = time.perf_counter()
            self.step()
            wait = period if self.controls.playing else IDLE_POLL
            time.sleep(max(0.0, wait - (time.perf_counter() - tick)))

    def close(self) -> None:
        self.server.stop()


def serve(source: Scene | Result, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> int:
    """Start the viewer, print the address to open, play until Ctrl+C; return exit status 0."""
    viewer = Viewer(source, host=host, port=port)
    what = "result" if isinstance(source, Result) else "simulation"
    print(f"clothsim: viewer of the {what} at {viewer.url} -- open it in a browser; Ctrl+C stops", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"clothsim: listening on {host}: other machines can connect", file=sys.stderr)
    try:
        viewer.run()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0
