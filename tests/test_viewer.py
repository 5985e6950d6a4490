"""The live viewer, driven by headless Chromium: the page shows the cloth and moves while playing.

Needs viser, playwright (the Python package; the browser is Debian's `chromium`, not one that
playwright downloads). Skipped where they are missing, except under CI (CI=true).
"""

from __future__ import annotations

import importlib
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import lecture_scene

import clothsim
from clothsim.cloth import build_cloth
from clothsim.results import ResultWriter
from clothsim.scene import RenderSettings

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

FRONT = (0.95, 0.10, 0.10)
"""A cloth colour found nowhere else on the page (viser's controls are blue and grey)."""

PAGE_TIMEOUT = 60.0
"""[s] for the page to load and the first frame to show under software WebGL."""


def _require(module: str):
    if os.environ.get("CI"):
        return importlib.import_module(module)
    return pytest.importorskip(module)


def _chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("Debian's chromium is not installed (apt-get install chromium)")
        pytest.skip("chromium is not installed")
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _red_pixels(png: bytes) -> int:
    import imageio.v3 as iio

    image = iio.imread(png).astype(int)[..., :3]
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return int(np.sum((r > 120) & (r > g + 60) & (r > b + 60)))


@pytest.fixture
def falling_result(tmp_path):
    """13 frames of a 10 x 10 cloth falling freely (y = y0 - g t^2 / 2, written without
    simulating): every frame differs from the one before."""
    scene = lecture_scene(10, duration=0.4)
    scene = clothsim.Scene(
        simulation=scene.simulation,
        cloth=scene.cloth,
        colliders=scene.colliders,
        render=RenderSettings(cloth_front=FRONT, cloth_back=FRONT),
    )
    topology = build_cloth(scene.cloth)
    q, fps = topology.rest_q, scene.simulation.fps
    directory = tmp_path / "fall"
    with ResultWriter(
        directory, scene=scene.to_dict(), faces=topology.tri_indices, particle_count=len(q), fps=fps
    ) as w:
        for k in range(13):
            w.write_frame(k / fps, q - np.array([0.0, 0.5 * 9.81 * (k / fps) ** 2, 0.0]))
    return directory


def test_viewer_page_shows_the_cloth_and_plays(falling_result, tmp_path):
    _require("viser")
    playwright = _require("playwright.sync_api")
    chromium = _chromium()
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "clothsim.cli", "view", str(falling_result), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = None
        for line in server.stdout:  # the viewer says where to point the browser
            if line.startswith("clothsim: viewer"):
                url = line.split(" at ")[1].split()[0]
                break
        assert url == f"http://127.0.0.1:{port}", url
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch_persistent_context(
                str(tmp_path / "profile"),
                executable_path=chromium,
                args=CHROMIUM_ARGS,
                headless=True,
                viewport={"width": 640, "height": 480},
            )
            try:
                page = browser.new_page()
                page.goto(url)
                page.wait_for_selector("canvas", timeout=PAGE_TIMEOUT * 1000)
                deadline = time.monotonic() + PAGE_TIMEOUT
                first = page.screenshot()
                while _red_pixels(first) < 500 and time.monotonic() < deadline:
                    time.sleep(0.5)
                    first = page.screenshot()
                assert _red_pixels(first) >= 500, "the cloth never appeared on the page"
                time.sleep(0.7)  # playing at 30 fps: several frames later
                second = page.screenshot()
                assert _red_pixels(second) >= 500
                assert first != second, "the page did not change while playing"
            finally:
                browser.close()
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_view_of_a_missing_result_or_scene_exits_2(tmp_path, capsys):
    from clothsim.cli import main

    assert main(["view", str(tmp_path / "nothing.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_live_viewer_simulates_resets_and_scrubs():
    _require("viser")
    from clothsim.viewer import Viewer

    viewer = Viewer(lecture_scene(6, duration=0.1), port=_free_port())
    try:
        assert viewer.url.startswith("http://127.0.0.1:")
        assert viewer.frames.available == 1
        for _ in range(3):
            viewer.step()  # playing: each tick simulates and shows one more frame
        assert viewer.frames.available == 4 and viewer.controls.frame == 3
        viewer.controls.requested = 1  # the slider
        viewer.step()
        assert viewer.controls.frame == 1
        viewer.controls.reset = True
        viewer.step()
        assert viewer.controls.frame == 0 and viewer.frames.available == 1
    finally:
        viewer.close()
