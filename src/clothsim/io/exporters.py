"""The exporter registry and the built-in formats: OBJ and PLY sequences, USD.

Numbering: exported frame n (n = 1, 2, ...) is result frame n - 1, at time (n - 1) / fps. File
sequences are named NAME.0001.obj, NAME.0002.obj, ... (Houdini reads them as NAME.$F4.obj,
Blender's sequence importers by their trailing number) and USD time codes run from 1 as well,
so every format starts at the first frame of Blender's and Houdini's default timelines.
Colliders go into one static file beside a sequence (colliders.obj, colliders.ply) and into
their own prims in USD.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clothsim.io.dependencies import require
from clothsim.results import Result

__all__ = [
    "EXPORTERS",
    "Exporter",
    "ExportError",
    "export",
    "export_formats",
    "register_exporter",
    "sequence_file_name",
    "FIRST_FRAME_NUMBER",
]

FIRST_FRAME_NUMBER = 1
"""Exported number of result frame 0 (file numbers and USD time codes)."""

SEQUENCE_DIGITS = 4
"""Minimum digits of a sequence's frame numbers (Houdini's $F4)."""


class ExportError(ValueError):
    """An export cannot be done as asked; the message says why."""


@dataclass(frozen=True)
class Exporter:
    """One export format.

    Attributes:
        name: the format's name (`--format NAME`).
        description: one line for help texts.
        write: write(result, out, frames, progress) -> list of files written; `out` is a folder
            for sequences, a file otherwise.
        default_out: default `out` for a result directory.
    """

    name: str
    description: str
    write: Callable[[Result, Path, Sequence[int], Callable[[], None]], list[Path]]
    default_out: Callable[[Path], Path]


EXPORTERS: dict[str, Exporter] = {}
"""Exporters by format name."""


def register_exporter(name: str, *, description: str, default_out: Callable[[Path], Path]):
    """Decorator: register write(result, out, frames, tick) as the exporter of format `name`."""

    def register(write):
        EXPORTERS[name] = Exporter(name, description, write, default_out)
        return write

    return register


def export_formats() -> list[str]:
    """Names of the registered formats."""
    return list(EXPORTERS)


def export(
    result: Result,
    format: str,
    out: str | Path | None = None,
    *,
    frames: Sequence[int] | None = None,
    progress: bool = False,
) -> list[Path]:
    """Export a result in `format` ("obj", "ply", "usd", ...); return the files written.

    Args:
        result: from `clothsim.load_result`.
        format: a registered format name.
        out: folder (sequences) or file (USD); default inside the result directory: obj/, ply/,
            NAME.usd.
        frames: result frame indices to export; default all.
        progress: show a progress bar on stderr.

    Raises:
        ExportError: unknown format, or a result without frames.
    """
    exporter = EXPORTERS.get(format)
    if exporter is None:
        allowed = ", ".join(f'"{f}"' for f in EXPORTERS)
        raise ExportError(f"format {format!r}: must be one of {allowed}")
    if result.frame_count == 0:
        raise ExportError(f"{result.directory}: the result has no frames to export")
    frames = list(range(result.frame_count)) if frames is None else list(frames)
    out = Path(out) if out is not None else exporter.default_out(Path(result.directory))
    from tqdm import tqdm

    disable = None if progress else True  # None: shown only on a terminal
    with tqdm(
        total=len(frames), unit="frame", desc=f"exporting {format}", disable=disable, file=sys.stderr
    ) as bar:
        return exporter.write(result, out, frames, lambda: bar.update(1))


def _name(result: Result) -> str:
    return Path(result.directory).resolve().name


def sequence_file_name(name: str, frame: int, extension: str, frame_count: int) -> str:
    """NAME.0001.EXT for result frame 0 (see the module docstring for the numbering)."""
    digits = max(SEQUENCE_DIGITS, len(str(frame_count - 1 + FIRST_FRAME_NUMBER)))
    return f"{name}.{frame + FIRST_FRAME_NUMBER:0{digits}d}.{extension}"


def _trimesh(vertices: np.ndarray, faces: np.ndarray):
    import trimesh

    return trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)


def _scene_geometry(result: Result):
    from clothsim.render.geometry import scene_geometry

    return scene_geometry(result.scene, result.positions[0])


def _colliders_at(geometry, time: float, extension: str):
    """All colliders placed at `time` [s], as one object: a trimesh.Scene of named meshes for OBJ
    (each becomes an `o` object), one merged mesh for PLY (which holds one)."""
    import trimesh

    meshes = {}
    for c in geometry.colliders:
        placed = c.world_mesh(time)
        meshes[c.name] = _trimesh(placed.vertices, placed.faces)
    if extension == "obj":
        return trimesh.Scene(meshes)
    return trimesh.util.concatenate(list(meshes.values()))


def _write_sequence(result: Result, out: Path, frames: Sequence[int], tick, extension: str, write_mesh):
    """NAME.0001.EXT, ... and the colliders: colliders.EXT if they stand still, else a sequence
    colliders.0001.EXT, ... beside the cloth's."""
    out.mkdir(parents=True, exist_ok=True)
    name = _name(result)
    geometry = _scene_geometry(result)
    written = []
    for index in frames:
        path = out / sequence_file_name(name, index, extension, result.frame_count)
        write_mesh(path, _trimesh(result.positions[index], result.faces))
        written.append(path)
        if geometry.colliders and not geometry.is_static:
            path = out / sequence_file_name("colliders", index, extension, result.frame_count)
            write_mesh(path, _colliders_at(geometry, float(result.times[index]), extension))
            written.append(path)
        tick()
    if geometry.colliders and geometry.is_static:
        path = out / f"colliders.{extension}"
        write_mesh(path, _colliders_at(geometry, 0.0, extension))
        written.append(path)
    return written


def _write_obj(path: Path, mesh) -> None:
    import trimesh

    text = trimesh.exchange.obj.export_obj(mesh, include_normals=True, include_texture=False, digits=7)
    path.write_text(text, encoding="utf-8")


def _write_ply(path: Path, mesh) -> None:
    import trimesh

    path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True))


@register_exporter(
    "obj",
    description="OBJ sequence, one file per frame (NAME.0001.obj, ...)",
    default_out=lambda d: d / "obj",
)
def export_obj_sequence(result: Result, out: Path, frames: Sequence[int], tick) -> list[Path]:
    return _write_sequence(result, out, frames, tick, "obj", _write_obj)


@register_exporter(
    "ply",
    description="binary PLY sequence, one file per frame (NAME.0001.ply, ...)",
    default_out=lambda d: d / "ply",
)
def export_ply_sequence(result: Result, out: Path, frames: Sequence[int], tick) -> list[Path]:
    return _write_sequence(result, out, frames, tick, "ply", _write_ply)


@register_exporter(
    "usd",
    description="USD stage with time-sampled points and the colliders (NAME.usd)",
    default_out=lambda d: d / f"{d.resolve().name}.usd",
)
def export_usd(result: Result, out: Path, frames: Sequence[int], tick) -> list[Path]:
    """One stage: /World/Cloth (a mesh with time-sampled points, normals and extent) and
    /World/Colliders/* (spheres as UsdGeom.Sphere, other shapes as meshes); Y or Z up as the
    scene's gravity says, metres, time codes at the result's frames per second."""
    require("pxr", pip="usd-core>=24.5", purpose="USD export", extra="all")
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    from clothsim.render.camera import up_direction
    from clothsim.render.geometry import vertex_normals
    from clothsim.render.renderer import srgb_to_linear

    scene = result.scene
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix not in (".usd", ".usda", ".usdc"):
        raise ExportError(f"{out}: a USD file name must end in .usd, .usda or .usdc")
    tmp = out.with_name(f".{out.stem}.partial{out.suffix}")
    stage = Usd.Stage.CreateNew(str(tmp))
    up = up_direction(scene)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if abs(up[2]) > abs(up[1]) else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    stage.SetTimeCodesPerSecond(result.fps)
    stage.SetFramesPerSecond(result.fps)
    stage.SetStartTimeCode(frames[0] + FIRST_FRAME_NUMBER)
    stage.SetEndTimeCode(frames[-1] + FIRST_FRAME_NUMBER)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())

    cloth = UsdGeom.Mesh.Define(stage, "/World/Cloth")
    faces = np.asarray(result.faces, np.int32)
    cloth.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    cloth.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.ravel()))
    cloth.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    cloth.CreateDoubleSidedAttr(True)
    cloth.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*srgb_to_linear(scene.render.cloth_front))]))
    cloth.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    points, normals, extent = cloth.CreatePointsAttr(), cloth.CreateNormalsAttr(), cloth.CreateExtentAttr()
    for index in frames:
        code = Usd.TimeCode(index + FIRST_FRAME_NUMBER)
        q = np.ascontiguousarray(result.positions[index], np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(q), code)
        normals.Set(Vt.Vec3fArray.FromNumpy(vertex_normals(q, faces)), code)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([q.min(axis=0), q.max(axis=0)])), code)
        tick()

    UsdGeom.Scope.Define(stage, "/World/Colliders")
    for c in _scene_geometry(result).colliders:
        path = f"/World/Colliders/{c.name}"
        if c.spec.shape == "sphere":
            prim = UsdGeom.Sphere.Define(stage, path)
            prim.CreateRadiusAttr(float(c.spec.radius))
            prim.CreateExtentAttr([Gf.Vec3f(-float(c.spec.radius)), Gf.Vec3f(float(c.spec.radius))])
        else:
            prim = UsdGeom.Mesh.Define(stage, path)
            v, f = c.mesh.vertices, c.mesh.faces
            prim.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v))
            prim.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)))
            prim.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.ravel()))
            prim.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(c.mesh.normals))
            prim.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
            prim.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            prim.CreateDoubleSidedAttr(c.is_plane)
            prim.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([v.min(axis=0), v.max(axis=0)])))
        color = scene.render.ground_color if c.is_plane else scene.render.collider_color
        prim.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*srgb_to_linear(color))]))
        # USD matrices act on row vectors: the transpose of ours.
        transform = prim.AddTransformOp()
        if c.is_static:
            transform.Set(Gf.Matrix4d(c.matrix(0.0).T.tolist()))
        else:
            for index in frames:
                code = Usd.TimeCode(index + FIRST_FRAME_NUMBER)
                transform.Set(Gf.Matrix4d(c.matrix(float(result.times[index])).T.tolist()), code)
        prim.GetPrim().SetCustomDataByKey("clothsim:shape", c.spec.shape)
        prim.GetPrim().CreateAttribute("clothsim:friction", Sdf.ValueTypeNames.Double).Set(
            float(c.spec.friction)
        )
    stage.GetRootLayer().Save()
    del stage
    tmp.replace(out)
    return [out]
