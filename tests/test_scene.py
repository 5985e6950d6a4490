"""Scene files: loading, defaults, round trips, and a clear error for every kind of bad input."""

from __future__ import annotations

import textwrap

import pytest

import clothsim
from clothsim.cli import bundled_scene_names, bundled_scene_path
from clothsim.scene import ClothShape, Scene, SceneError, SolverName


def write(tmp_path, text: str, name: str = "scene.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def test_lecture_scene_matches_the_lecture():
    scene = clothsim.load_scene(bundled_scene_path("sphere"))
    assert scene.cloth.size == (1.0, 1.0)
    assert scene.cloth.center == (0.0, 0.6, 0.0)
    sphere = scene.colliders[0]
    assert sphere.shape == "sphere" and sphere.radius == 0.3 and sphere.center == (0.0, 0.0, 0.0)
    assert scene.colliders[1].shape == "plane"
    assert scene.simulation.solver is SolverName.XPBD


@pytest.mark.parametrize("name", bundled_scene_names())
def test_every_bundled_scene_loads_and_round_trips(name):
    scene = clothsim.load_scene(bundled_scene_path(name))
    again = Scene.from_dict(scene.to_dict())
    assert again.to_dict() == scene.to_dict()


def test_defaults_fill_in_an_empty_scene(tmp_path):
    scene = clothsim.load_scene(write(tmp_path, ""))
    assert scene.simulation.duration == 2.0 and scene.simulation.fps == 30
    assert scene.cloth.shape is ClothShape.GRID and scene.cloth.resolution == (64, 64)
    assert scene.colliders == ()


def test_material_overrides_replace_single_fields(tmp_path):
    scene = clothsim.load_scene(
        write(
            tmp_path,
            """
        [cloth]
        material = "denim"
        density = 0.5
    """,
        )
    )
    m = scene.cloth.resolved_material()
    assert m.density == 0.5
    assert m.stretch_stiffness == clothsim.MATERIAL_PRESETS["denim"].stretch_stiffness


BAD = [
    # (scene text, words the message must contain)
    ("[cloth]\nresolution = [1, 64]\n", ["resolution", "[1, 64]", "integers >= 2"]),
    ("[cloth]\nresolution = [64.5, 64]\n", ["resolution", "integers >= 2"]),
    ("[cloth]\nsize = [1.0, -1.0]\n", ["size", "> 0"]),
    ("[cloth]\ncolour = 'red'\n", ["unknown key", "colour", "allowed keys"]),
    ("[clothes]\n", ["unknown table", "clothes"]),
    ("[simulation]\nsolver = 'verlet'\n", ["solver", "verlet", '"xpbd"', '"mass-spring"']),
    ("[simulation]\nduration = 'long'\n", ["duration", "'long'", "a number"]),
    ("[simulation]\nduration = nan\n", ["duration", "nan", "finite"]),
    ("[simulation]\nfps = 0\n", ["fps", "0", ">= 1"]),
    ("[simulation]\ngravity = [0, -9.81]\n", ["gravity", "3 numbers"]),
    ("[cloth]\nmaterial = 'tweed'\n", ["material", "tweed", '"cotton"']),
    ("[cloth]\ndensity = -0.1\n", ["density", "-0.1", "> 0"]),
    ("[cloth]\nthickness = 0.0\n", ["thickness", "> 0"]),
    ("[cloth]\npinned = ['corner-top']\n", ["pinned", "corner-top", "corner-x0z0"]),
    ("[cloth]\nresolution = [4, 4]\npinned = [16]\n", ["pinned", "16", "16 vertices"]),
    ("[[colliders]]\nshape = 'sphere'\nradius = 0.0\n", ["radius", "0.0", "> 0"]),
    ("[[colliders]]\nshape = 'sphere'\nradius = -1\n", ["radius", "-1", "> 0"]),
    ("[[colliders]]\nshape = 'sphere'\n", ["missing", "radius"]),
    ("[[colliders]]\nshape = 'blob'\n", ["shape", "blob", '"sphere"']),
    ("[[colliders]]\nshape = 'plane'\nnormal = [0, 0, 0]\n", ["normal", "non-zero"]),
    ("[[colliders]]\nshape = 'sphere'\nradius = 1\nfriction = -0.2\n", ["friction", ">= 0"]),
    ("[cloth]\nshape = 'mesh'\n", ["mesh", "needs"]),
    ("[cloth]\nshape = 'mesh'\nmesh = 'nothere.obj'\n", ["nothere.obj", "not found"]),
    ("[cloth\n", ["not valid TOML"]),
]


@pytest.mark.parametrize("text,words", BAD, ids=[b[0].split("\n")[-2][:30] for b in BAD])
def test_bad_input_gets_a_clear_error(tmp_path, text, words):
    path = write(tmp_path, text)
    with pytest.raises(SceneError) as err:
        clothsim.load_scene(path)
    message = str(err.value)
    assert str(path) in message
    for word in words:
        assert word in message, (word, message)


def test_missing_scene_file():
    with pytest.raises(SceneError, match="nope.toml: scene file not found"):
        clothsim.load_scene("nope.toml")


def test_malformed_obj_is_rejected(tmp_path):
    (tmp_path / "bad.obj").write_text("v 0 0\nf 1 2 3\n")
    path = write(tmp_path, "[cloth]\nshape = 'mesh'\nmesh = 'bad.obj'\n")
    with pytest.raises(SceneError, match=r"bad\.obj: malformed OBJ"):
        clothsim.load_scene(path)


def test_obj_without_faces_is_rejected(tmp_path):
    (tmp_path / "pts.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 0 1\n")
    path = write(tmp_path, "[cloth]\nshape = 'mesh'\nmesh = 'pts.obj'\n")
    with pytest.raises(SceneError, match=r"pts\.obj: malformed OBJ file: no faces"):
        clothsim.load_scene(path)


def test_python_built_scene_gets_the_same_checks():
    bad = Scene(cloth=clothsim.ClothSpec(resolution=(1, 3)))
    with pytest.raises(SceneError, match="resolution"):
        clothsim.Simulation(bad)
