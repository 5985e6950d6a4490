"""Rendering, videos and stills: what the pixels show, and what the files hold when read back.

The renderer needs moderngl, imageio[ffmpeg] and Mesa's EGL; where they are missing these tests
are skipped, except under CI (CI=true), where a missing one is a failure.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from clothsim.cli import main
from clothsim.cloth import build_cloth
from clothsim.results import ResultWriter, load_result
from clothsim.scene import (
    BoxSpec,
    CapsuleSpec,
    ClothSpec,
    CylinderSpec,
    MeshSpec,
    PlaneSpec,
    RenderSettings,
    Scene,
    SceneError,
    SimulationSettings,
    SphereSpec,
)

SIZE = (320, 180)

FRONT, BACK = (0.10, 0.25, 0.95), (0.95, 0.25, 0.10)
"""Cloth colours far apart in hue, so that shaded pixels of each side are told apart by which of
red and blue dominates."""

HUE_MARGIN = 60
"""A pixel is of the front (back) colour when blue exceeds red (red exceeds blue) by this much
[0..255]; the grey ground, background and colliders differ by less than 30."""


def _require(module: str):
    if os.environ.get("CI"):
        return __import__(module)
    return pytest.importorskip(module)


@pytest.fixture(scope="module", autouse=True)
def _gl():
    _require("moderngl")
    _require("imageio_ffmpeg")
    from clothsim.io.dependencies import MissingDependencyError
    from clothsim.render.renderer import create_context

    try:
        create_context().release()
    except MissingDependencyError as exc:
        if os.environ.get("CI"):
            raise
        pytest.skip(str(exc))


def _scene(colliders=(), *, resolution=(16, 16), size=(0.6, 0.6), center=(0.0, 0.6, 0.0), **render) -> Scene:
    settings = dict(resolution=SIZE, cloth_front=FRONT, cloth_back=BACK)
    settings.update(render)
    return Scene(
        simulation=SimulationSettings(duration=0.2),
        cloth=ClothSpec(resolution=resolution, size=size, center=center),
        colliders=tuple(colliders),
        render=RenderSettings(**settings),
    ).validated()


def _cloth(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    topology = build_cloth(scene.cloth)
    return topology.rest_q.astype(np.float32), topology.tri_indices


def _render(scene: Scene, q: np.ndarray, faces: np.ndarray, time: float = 0.0, *, framing=None) -> np.ndarray:
    from clothsim.render import Renderer

    with Renderer(scene, faces, q if framing is None else framing) as renderer:
        return renderer.render(q, time).astype(int)


def _front_back_counts(image: np.ndarray) -> tuple[int, int]:
    r, b = image[..., 0], image[..., 2]
    return int(np.sum(b - r > HUE_MARGIN)), int(np.sum(r - b > HUE_MARGIN))


def _project(renderer, points: np.ndarray) -> np.ndarray:
    """Pixel (column, row) of world points, the way the renderer's camera maps them."""
    width, height = renderer.size
    m = renderer.camera.projection_matrix(width / height) @ renderer.camera.view_matrix()
    clip = np.c_[points, np.ones(len(points))] @ m.T
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) / 2 * width, (1 - ndc[:, 1]) / 2 * height]


# ---- pixels -------------------------------------------------------------------------------


def test_image_has_requested_size_and_shows_the_cloth_from_above_in_its_front_colour():
    scene = _scene([PlaneSpec(point=(0, 0, 0))])
    q, faces = _cloth(scene)
    image = _render(scene, q, faces)
    assert image.shape == (SIZE[1], SIZE[0], 3)
    front, back = _front_back_counts(image)
    # The grid's triangles are counter-clockwise seen from +y (its front), and the default camera
    # looks from above: the cloth shows its front only.
    assert front > 0.02 * image.shape[0] * image.shape[1]
    assert back == 0


def test_two_sided_cloth_shows_front_and_back_colours_in_one_image():
    # The grid rolled into an open tube (300 degrees around the z axis): seen obliquely from the
    # tube's end, its outside and, through the gap and the open end, its inside are both visible.
    scene = _scene(camera_position=(0.25, 0.95, 1.1), camera_target=(0.0, 0.6, 0.0))
    q, faces = _cloth(scene)
    angle = np.radians(300) * (q[:, 0] - q[:, 0].min()) / np.ptp(q[:, 0]) - np.radians(150)
    radius = 0.15
    tube = np.c_[radius * np.sin(angle), 0.6 + radius * np.cos(angle), q[:, 2]].astype(np.float32)
    front, back = _front_back_counts(_render(scene, tube, faces))
    pixels = SIZE[0] * SIZE[1]
    assert front > 0.01 * pixels
    assert back > 0.01 * pixels


def test_shadow_on_the_ground_is_darker_than_the_open_ground():
    from clothsim.render import Renderer

    # Light from straight above: the sheet's shadow falls right below it, at the ground point
    # under its centre; the camera looks at that point at a low angle, under the sheet's edge.
    scene = _scene(
        [PlaneSpec(point=(0, 0, 0))],
        size=(0.4, 0.4),
        center=(0.0, 0.3, 0.0),
        light_direction=(0.0, 1.0, 0.0),
        camera_position=(0.0, 0.35, 1.2),
        camera_target=(0.0, 0.0, 0.0),
    )
    q, faces = _cloth(scene)
    away = q + np.float32([50.0, 0.0, 0.0])  # the same sheet far outside the view and the light
    with Renderer(scene, faces, q) as renderer:
        shaded = renderer.render(q).astype(int)
        open_ground = renderer.render(away).astype(int)
        column, row = np.round(_project(renderer, np.array([[0.0, 0.0, 0.0]]))[0]).astype(int)
    patch = (slice(row - 2, row + 3), slice(column - 2, column + 3))
    in_shadow, lit = shaded[patch].mean(), open_ground[patch].mean()
    # The key light carries most of the ground's light (ambient is about a third of it), so the
    # shadowed ground is far darker; 25 levels of 255 is a wide margin.
    assert in_shadow < lit - 25
    # ... and that point is ground in both images, not the cloth (which would be blue).
    assert _front_back_counts(shaded[patch])[0] == 0


def test_image_changes_where_the_vertices_move_and_not_otherwise():
    scene = _scene([PlaneSpec(point=(0, 0, 0)), SphereSpec(center=(0, 0.2, 0), radius=0.15)])
    q, faces = _cloth(scene)
    from clothsim.render import Renderer

    with Renderer(scene, faces, q) as renderer:
        a = renderer.render(q).astype(int)
        again = renderer.render(q).astype(int)
        moved = q.copy()
        moved[:, 1] -= 0.2  # the sheet drops 20 cm
        b = renderer.render(moved).astype(int)
    np.testing.assert_array_equal(a, again)  # deterministic
    changed = np.abs(a - b).max(axis=2) > 10
    assert changed.mean() > 0.01


def test_every_collider_shape_is_drawn_at_its_pose(tmp_path):
    from clothsim.render import Renderer

    obj = tmp_path / "tetra.obj"
    obj.write_text("v 0 0 0\nv 0.2 0 0\nv 0 0.2 0\nv 0 0 0.2\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    colliders = [
        SphereSpec(center=(-0.9, 0.15, 0.0), radius=0.12),
        BoxSpec(center=(-0.45, 0.15, 0.0), size=(0.2, 0.2, 0.2)),
        CapsuleSpec(center=(0.0, 0.15, 0.0), radius=0.06, length=0.15),
        CylinderSpec(center=(0.45, 0.15, 0.0), radius=0.1, height=0.2),
        MeshSpec(mesh=str(obj), translate=(0.85, 0.1, -0.05)),
        # moves 0.5 m along -z per second: at t = 1 s it stands in front of the row
        SphereSpec(center=(0.0, 0.15, 0.6), radius=0.08, velocity=(0.0, 0.0, -0.5)),
    ]
    centres = np.array([[-0.9, 0.15, 0], [-0.45, 0.15, 0], [0, 0.15, 0], [0.45, 0.15, 0], [0.9, 0.16, 0.0]])
    scene = _scene(
        [*colliders, PlaneSpec(point=(0, 0, 0))],
        collider_color=(0.1, 0.8, 0.1),
        center=(0.0, 1.5, -2.0),  # the cloth out of the way, behind and above
        camera_position=(0.0, 0.5, 2.0),
        camera_target=(0.0, 0.15, 0.0),
        shadows=False,
    )
    q, faces = _cloth(scene)

    def is_collider(image, points):
        px = np.round(_project(renderer, points)).astype(int)
        rgb = image[px[:, 1], px[:, 0]]
        return (rgb[:, 1] - np.maximum(rgb[:, 0], rgb[:, 2])) > HUE_MARGIN  # green

    with Renderer(scene, faces, q) as renderer:
        at_start = renderer.render(q, 0.0).astype(int)
        later = renderer.render(q, 1.0).astype(int)
        assert is_collider(at_start, centres).all()
        moving_at = lambda t: np.array([[0.0, 0.15, 0.6 - 0.5 * t]])  # noqa: E731
        assert is_collider(at_start, moving_at(0.0)).all()
        assert not is_collider(later, moving_at(0.0)).any()
        assert is_collider(later, moving_at(1.0)).all()


def test_default_camera_frames_the_cloth_and_the_colliders():
    from clothsim.render import Renderer

    scene = _scene(
        [SphereSpec(center=(0.4, 0.1, 0.0), radius=0.2), PlaneSpec(point=(0, -0.2, 0))],
        center=(-0.3, 0.8, 0.1),
    )
    q, faces = _cloth(scene)
    with Renderer(scene, faces, q) as renderer:
        sphere_box = np.array([[x, y, z] for x in (0.2, 0.6) for y in (-0.1, 0.3) for z in (-0.2, 0.2)])
        px = _project(renderer, np.concatenate([q, sphere_box]))
    width, height = SIZE
    assert (px[:, 0] > 0).all() and (px[:, 0] < width).all()
    assert (px[:, 1] > 0).all() and (px[:, 1] < height).all()


# ---- files --------------------------------------------------------------------------------


def _write_result(directory: Path, scene: Scene, frames: int = 8, fps: int = 30) -> Path:
    """A result of a sheet falling freely (y = y0 - g t^2 / 2), written without simulating."""
    q, faces = _cloth(scene)
    with ResultWriter(directory, scene=scene.to_dict(), faces=faces, particle_count=len(q), fps=fps) as w:
        for k in range(frames):
            t = k / fps
            w.write_frame(t, q - np.float32([0.0, 0.5 * 9.81 * t * t, 0.0]))
    return directory


def _frames_of(path: Path) -> list[np.ndarray]:
    import imageio.v3 as iio

    plugin = "FFMPEG" if path.suffix == ".mp4" else "pillow"
    return [np.asarray(f) for f in iio.imiter(path, plugin=plugin)]


def test_result_renders_to_mp4_and_gif_with_every_frame_at_the_asked_size(tmp_path):
    from clothsim.render import render_result

    scene = _scene([PlaneSpec(point=(0, 0, 0))], gif_width=160)
    result = load_result(_write_result(tmp_path / "fall", scene, frames=8))
    mp4, gif = render_result(result, mp4=tmp_path / "v.mp4", gif=tmp_path / "v.gif")
    video = _frames_of(mp4)
    assert len(video) == 8
    assert video[0].shape == (180, 320, 3)
    animation = _frames_of(gif)
    assert len(animation) == 8
    assert animation[0].shape[:2] == (90, 160)
    # the sheet falls: the last frame differs from the first
    assert np.abs(video[0].astype(int) - video[-1].astype(int)).max() > 50


def test_render_command_writes_video_gif_and_stills(tmp_path, capsys):
    scene = _scene([PlaneSpec(point=(0, 0, 0))])
    directory = _write_result(tmp_path / "fall", scene, frames=6)
    assert main(["render", str(directory), "--gif", "--frames", "0:4", "--quiet"]) == 0
    assert len(_frames_of(directory / "fall.mp4")) == 4
    assert len(_frames_of(directory / "fall.gif")) == 4
    assert main(["render", str(directory), "--still", "0", "-1", "--size", "160", "90", "--quiet"]) == 0
    import imageio.v3 as iio

    stills = sorted(directory.glob("fall.*.png"))
    assert [p.name for p in stills] == ["fall.0000.png", "fall.0005.png"]
    assert iio.imread(stills[0]).shape == (90, 160, 3)
    assert main(["render", str(directory), "--out", str(tmp_path / "only.gif"), "--quiet"]) == 0
    assert len(_frames_of(tmp_path / "only.gif")) == 6
    assert not (tmp_path / "only.mp4").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "7:"], "selects no frame"),
        (["--frames", "x"], "must be"),
        (["--still", "9"], "must be"),
        (["--size", "321", "180"], "must be even"),
        (["--out", "video.avi"], ".mp4 or .gif"),
    ],
)
def test_render_command_rejects_bad_input_in_one_line(tmp_path, capsys, args, message):
    directory = _write_result(tmp_path / "fall", _scene(), frames=6)
    assert main(["render", str(directory), "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_missing_optional_dependency_exits_2_with_the_install_hint(tmp_path, capsys, monkeypatch):
    import importlib

    directory = _write_result(tmp_path / "fall", _scene(), frames=2)
    real = importlib.import_module

    def no_moderngl(name, *args):
        if name == "moderngl":
            raise ImportError("No module named 'moderngl'")
        return real(name, *args)

    monkeypatch.setattr(importlib, "import_module", no_moderngl)
    assert main(["render", str(directory), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install" in err and "moderngl" in err and "\n" not in err


def test_run_with_video_renders_every_simulated_frame(tmp_path, capsys):
    scene_file = tmp_path / "small.toml"
    scene_file.write_text(
        "[simulation]\nduration = 0.1\nfps = 30\n"
        "[cloth]\nresolution = [8, 8]\nsize = [0.5, 0.5]\n"
        '[[colliders]]\nshape = "plane"\npoint = [0.0, 0.0, 0.0]\n'
        "[render]\nresolution = [160, 90]\n"
    )
    out = tmp_path / "small"
    assert main(["run", str(scene_file), "--out", str(out), "--video", "--quiet"]) == 0
    assert "s of it rendering the video, the simulation alone" in capsys.readouterr().out
    result = load_result(out)
    assert result.frame_count == 4
    video = _frames_of(out / "small.mp4")
    assert len(video) == result.frame_count and video[0].shape == (90, 160, 3)


def test_run_with_video_into_a_foreign_directory_writes_nothing(tmp_path, capsys):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    assert (
        main(["run", "sphere", "--frames", "1", "--resolution", "4", "--out", str(foreign), "--video"]) == 2
    )
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


# ---- the [render] table -------------------------------------------------------------------


def test_render_table_round_trips_through_a_result(tmp_path):
    scene = _scene(camera_position=(1.0, 2.0, 3.0), cloth_back="#00ff80", samples=2, shadows=False)
    assert scene.render.cloth_back == (0.0, 1.0, 128 / 255)
    result = load_result(_write_result(tmp_path / "r", scene, frames=1))
    assert result.scene.render == scene.render


@pytest.mark.parametrize(
    "key, value",
    [
        ("resolution", [641, 480]),
        ("resolution", [8, 8]),
        ("fov", 180),
        ("cloth_front", [1.5, 0, 0]),
        ("cloth_back", "red"),
        ("samples", 3),
        ("shadows", "yes"),
        ("light_direction", [0, 0, 0]),
        ("gif_width", 0),
        ("colour", 1),
    ],
)
def test_bad_render_values_name_file_key_value_and_what_is_allowed(key, value):
    data = replace(_scene()).to_dict()
    data["render"] = {key: value}
    with pytest.raises(SceneError) as err:
        Scene.from_dict(data, source="scene.toml")
    text = str(err.value)
    assert text.startswith("scene.toml: [render]") and key in text
    assert "must be" in text or "allowed keys" in text
