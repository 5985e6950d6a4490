"""Exports: every format read back with the format's own library gives every frame's vertices and
faces; USD carries the frame rate, the time range and the colliders."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest
from conftest import lecture_scene

import clothsim
from clothsim.cli import main
from clothsim.cloth import build_cloth
from clothsim.io import EXPORTERS, ExportError, export, export_formats
from clothsim.io.exporters import FIRST_FRAME_NUMBER
from clothsim.results import ResultWriter, load_result
from clothsim.scene import BoxSpec, PlaneSpec, SphereSpec

OBJ_TOLERANCE = 1e-6
"""[m] OBJ stores decimal text with 7 digits after the point; PLY and USD store float32 exactly."""


def _require(module: str):
    if os.environ.get("CI"):
        return __import__(module)
    return pytest.importorskip(module)


def _falling_result(directory, scene: clothsim.Scene, frames: int):
    """A result of the scene's cloth falling freely (y = y0 - g t^2 / 2), written without
    simulating: exports only read results, and this one changes in every frame."""
    topology = build_cloth(scene.cloth)
    q, faces, fps = topology.rest_q, topology.tri_indices, scene.simulation.fps
    with ResultWriter(directory, scene=scene.to_dict(), faces=faces, particle_count=len(q), fps=fps) as w:
        for k in range(frames):
            t = k / fps
            w.write_frame(t, q - np.array([0.0, 0.5 * 9.81 * t * t, 0.0]))
    return load_result(directory)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    """The lecture's scene at 8 x 8 for 4 frames, plus a box that slides along x at 0.3 m/s."""
    scene = lecture_scene(8, duration=0.1)
    scene = clothsim.Scene(
        simulation=scene.simulation,
        cloth=scene.cloth,
        colliders=(
            *scene.colliders,
            BoxSpec(center=(0.6, -0.5, 0.0), size=(0.1, 0.2, 0.1), velocity=(0.3, 0, 0)),
        ),
    )
    return _falling_result(tmp_path_factory.mktemp("export") / "drop", scene, 4)


def _read_sequence(paths, result):
    import trimesh

    frames = []
    for path in paths:
        mesh = trimesh.load(path, process=False, maintain_order=True)
        np.testing.assert_array_equal(mesh.faces, result.faces)
        frames.append(np.asarray(mesh.vertices))
    return np.stack(frames)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_mesh_sequence_reads_back_every_frame(result, tmp_path, fmt):
    written = export(result, fmt, tmp_path / fmt)
    cloth = sorted(p for p in written if p.name.startswith("drop."))
    # NAME.0001.EXT ...: a fixed prefix and zero-padded frame numbers from 1, which Houdini reads
    # as drop.$F4.EXT and Blender's sequence importers by the trailing number.
    assert [p.name for p in cloth] == [
        f"drop.{k + FIRST_FRAME_NUMBER:04d}.{fmt}" for k in range(result.frame_count)
    ]
    assert all(re.fullmatch(rf"drop\.\d{{4}}\.{fmt}", p.name) for p in cloth)
    tolerance = OBJ_TOLERANCE if fmt == "obj" else 0.0
    np.testing.assert_allclose(_read_sequence(cloth, result), result.positions, atol=tolerance, rtol=0)
    # The box moves, so the colliders come as a sequence too, one file per frame.
    colliders = sorted(p for p in written if p.name.startswith("colliders."))
    assert len(colliders) == result.frame_count


def test_static_colliders_are_one_file_placed_where_the_scene_puts_them(tmp_path):
    import trimesh

    scene = lecture_scene(6, duration=0.05)
    written = export(_falling_result(tmp_path / "still", scene, 2), "obj", tmp_path / "obj")
    assert (tmp_path / "obj" / "colliders.obj") in written
    mesh = trimesh.load(tmp_path / "obj" / "colliders.obj", force="mesh", process=False)
    sphere = next(c for c in scene.colliders if isinstance(c, SphereSpec))
    on_sphere = np.abs(np.linalg.norm(mesh.vertices - sphere.center, axis=1) - sphere.radius) < 1e-6
    ground = next(c for c in scene.colliders if isinstance(c, PlaneSpec))
    on_ground = np.abs(mesh.vertices[:, 1] - ground.point[1]) < 1e-9
    assert (on_sphere | on_ground).all() and on_sphere.sum() > 100 and on_ground.sum() == 4


def test_usd_stage_plays_every_frame_at_the_result_frame_rate(result, tmp_path):
    _require("pxr")
    from pxr import Usd, UsdGeom

    (path,) = export(result, "usd", tmp_path / "drop.usda")
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == result.fps
    assert stage.GetStartTimeCode() == FIRST_FRAME_NUMBER
    assert stage.GetEndTimeCode() == FIRST_FRAME_NUMBER + result.frame_count - 1
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == "/World"

    cloth = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth"))
    counts = np.asarray(cloth.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(cloth.GetFaceVertexIndicesAttr().Get())
    assert (counts == 3).all()
    np.testing.assert_array_equal(indices.reshape(-1, 3), result.faces)
    points = cloth.GetPointsAttr()
    assert points.GetNumTimeSamples() == result.frame_count
    for k in range(result.frame_count):
        q = np.asarray(points.Get(Usd.TimeCode(k + FIRST_FRAME_NUMBER)))
        np.testing.assert_array_equal(q, result.positions[k])

    # every collider is a prim; the moving box has a time-sampled transform
    prims = {p.GetName(): p for p in stage.GetPrimAtPath("/World/Colliders").GetChildren()}
    assert sorted(prims) == ["collider_1_sphere", "collider_2_plane", "collider_3_box"]
    assert UsdGeom.Sphere(prims["collider_1_sphere"]).GetRadiusAttr().Get() == pytest.approx(0.3)
    box = UsdGeom.Xformable(prims["collider_3_box"])
    last = Usd.TimeCode(FIRST_FRAME_NUMBER + result.frame_count - 1)
    moved = box.ComputeLocalToWorldTransform(last).ExtractTranslation()[0]
    start = box.ComputeLocalToWorldTransform(Usd.TimeCode(FIRST_FRAME_NUMBER)).ExtractTranslation()[0]
    # x = x0 + v t with v = 0.3 m/s, over the result's last time
    assert moved - start == pytest.approx(0.3 * result.times[-1], abs=1e-9)


def test_export_command_writes_each_format_and_says_where(result, tmp_path, capsys):
    _require("pxr")
    for fmt in export_formats():
        out = tmp_path / (f"d.{fmt}" if fmt == "usd" else fmt)
        assert main(["export", str(result.directory), "--format", fmt, "--out", str(out), "--quiet"]) == 0
        assert out.exists()
        assert str(out) in capsys.readouterr().out


def test_registry_and_errors(result, tmp_path, capsys):
    assert set(EXPORTERS) >= {"obj", "ply", "usd"}
    with pytest.raises(ExportError, match="must be one of"):
        export(result, "fbx")
    with pytest.raises(SystemExit) as exit_:
        main(["export", str(result.directory), "--format", "fbx"])
    assert exit_.value.code == 2
    assert main(["export", str(result.directory), "--format", "obj", "--frames", "9:"]) == 2
    assert "selects no frame" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nothing"), "--format", "obj"]) == 2
