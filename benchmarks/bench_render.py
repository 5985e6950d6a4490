"""Rendering benchmark: milliseconds per 1280x720 frame, and `clothsim demo` from start to video.

    python benchmarks/bench_render.py [--frames N] [--no-demo]

Rendered scene: the lecture's (sphere r = 0.3 m at the origin, ground at y = -0.6 m) with the
default [render] settings (1280 x 720, 4x multisampling, soft shadows), and a 64 x 64 and a
128 x 128 cloth draped over the sphere. The drape is made analytically, not simulated, so that
the benchmark measures the renderer alone: the grid's distance from its centre is laid along the
sphere's surface down to its equator, and the rest hangs straight down, swaying from frame to
frame so every frame uploads new vertices. Reported per cloth: the renderer alone
(`Renderer.render`, image read back to NumPy) and with MP4 encoding (`FrameRecorder`, x264 in
ffmpeg's own process). The demo is timed as a subprocess, from start to the finished
out/sphere/sphere.mp4, in a temporary directory.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import clothsim
from clothsim.cli import bundled_scene_path
from clothsim.cloth import build_cloth
from clothsim.render import FrameRecorder, Renderer


def draped(scene: clothsim.Scene, n: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(frames, V, 3) positions of an n x n cloth hanging over the scene's sphere, and its faces."""
    from dataclasses import replace

    cloth = replace(scene.cloth, resolution=(n, n))
    topology = build_cloth(cloth)
    q0 = topology.rest_q
    sphere = next(c for c in scene.colliders if c.shape == "sphere")
    c, radius = np.asarray(sphere.center), sphere.radius + 0.004
    dx, dz = q0[:, 0] - c[0], q0[:, 2] - c[2]
    s, theta = np.hypot(dx, dz), np.arctan2(dz, dx)
    quarter = np.pi * radius / 2
    out = []
    for k in range(frames):
        sway = 0.05 * np.sin(2 * np.pi * k / frames)
        phi = np.minimum(s, quarter) / radius
        hang = np.maximum(s - quarter, 0.0)
        x = radius * np.sin(phi) * np.cos(theta) + sway * hang
        y = radius * np.cos(phi) - hang
        z = radius * np.sin(phi) * np.sin(theta)
        out.append(np.c_[x + c[0], y + c[1], z + c[2]])
    return np.asarray(out, np.float32), topology.tri_indices


def time_rendering(scene: clothsim.Scene, n: int, frames: int) -> tuple[float, float]:
    q, faces = draped(scene, n, frames)
    with Renderer(scene, faces, q[0]) as renderer:
        renderer.render(q[0])  # first frame: shader compilation and uploads
        started = time.perf_counter()
        for frame in q:
            renderer.render(frame)
        alone = (time.perf_counter() - started) / frames
    with tempfile.TemporaryDirectory() as tmp:
        recorder = FrameRecorder(scene, faces, q[0], mp4=Path(tmp) / "bench.mp4", fps=30)
        recorder.add(q[0])
        started = time.perf_counter()
        with recorder:
            for frame in q:
                recorder.add(frame)
        encoded = (time.perf_counter() - started) / frames
    return alone * 1e3, encoded * 1e3


def time_demo() -> float:
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "clothsim.cli", "demo", "--quiet"], cwd=tmp, check=True)
        wall = time.perf_counter() - started
        assert (Path(tmp) / "out" / "sphere" / "sphere.mp4").exists()
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames rendered per cloth size (default 60)")
    parser.add_argument("--no-demo", action="store_true", help="skip timing `clothsim demo`")
    args = parser.parse_args()
    scene = clothsim.load_scene(bundled_scene_path("sphere"))
    from clothsim.render.renderer import create_context

    ctx = create_context()
    print(f"OpenGL: {ctx.info['GL_RENDERER']}, {os.cpu_count()} CPUs")
    ctx.release()
    width, height = scene.render.resolution
    for n in (64, 128):
        alone, encoded = time_rendering(scene, n, args.frames)
        print(
            f"{n}x{n} cloth, {width}x{height}, {scene.render.samples}x MSAA, soft shadows: "
            f"{alone:.0f} ms/frame rendering, {encoded:.0f} ms/frame rendering + MP4 encoding"
        )
    if not args.no_demo:
        print(f"clothsim demo (simulate 60 frames of 64x64 + render sphere.mp4): {time_demo():.1f} s")


if __name__ == "__main__":
    main()
