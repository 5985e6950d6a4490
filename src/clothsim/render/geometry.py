"""The scene's colliders as triangle meshes, for drawing and export, through a registry keyed by shape.

Each collider is meshed once in its own frame (the frame its signed distance is written in, see
`clothsim.colliders`) and placed at every frame by its rigid pose at that time, so moving and
keyframed colliders are drawn where the cloth met them. Planes, being unbounded, are cut to a
square around the part of the scene the camera shows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "TriangleMesh",
    "ColliderGeometry",
    "SceneGeometry",
    "COLLIDER_MESHES",
    "register_collider_mesh",
    "scene_geometry",
    "vertex_normals",
    "SPHERE_SUBDIVISIONS",
    "ROUND_SEGMENTS",
    "MESH_CREASE_ANGLE",
    "GROUND_EXTENT",
    "BOUNDS_TIME_SAMPLES",
]

SPHERE_SUBDIVISIONS = 4
"""Icosphere subdivisions of a sphere collider (2,562 vertices): its silhouette deviates from the
true circle by about 0.1 % of the radius."""

ROUND_SEGMENTS = 48
"""Segments around capsules and cylinders."""

MESH_CREASE_ANGLE = 0.5
"""[rad] (29 degrees): mesh colliders are shaded smooth across edges with a smaller dihedral angle,
sharp across larger ones."""

GROUND_EXTENT = 4.0
"""Planes are drawn as squares of this many scene radii (half-size) around the framed scene."""

BOUNDS_TIME_SAMPLES = 16
"""Times, evenly spread over the scene's duration, at which moving colliders are placed to find
the box the default camera frames."""


@dataclass(frozen=True)
class TriangleMesh:
    """A triangle mesh with smooth vertex normals.

    Attributes:
        vertices: positions [m], shape (N, 3), float32.
        normals: unit vertex normals, shape (N, 3), float32.
        faces: counter-clockwise triangles seen from outside, shape (T, 3), int32.
    """

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray

    def transformed(self, matrix: np.ndarray) -> TriangleMesh:
        """This mesh moved by a rigid 4x4 transform."""
        r, t = matrix[:3, :3], matrix[:3, 3]
        return _mesh(self.vertices @ r.T + t, self.normals @ r.T, self.faces)


def _mesh(vertices, normals, faces) -> TriangleMesh:
    return TriangleMesh(
        np.ascontiguousarray(vertices, np.float32),
        np.ascontiguousarray(normals, np.float32),
        np.ascontiguousarray(faces, np.int32),
    )


def _from_trimesh(mesh) -> TriangleMesh:
    return _mesh(mesh.vertices, mesh.vertex_normals, mesh.faces)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh, float32 (V, 3); zero where undefined."""
    from clothsim.solvers.common import vertex_normals as kernel

    out = np.empty((len(vertices), 3), np.float32) if out is None else out
    kernel(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.int32), out)
    return out


# ---- one builder per shape, in the collider's own frame -------------------------------------

MeshBuilder = Callable[..., TriangleMesh]
"""builder(spec, *, centre, extent) -> TriangleMesh in the collider's frame; centre [m] (in that
frame) and extent [m] give the region the camera shows, to which unbounded shapes are cut."""

COLLIDER_MESHES: dict[str, MeshBuilder] = {}
"""Mesh builders by collider shape name (the scene's `shape = "..."`)."""


def register_collider_mesh(shape: str) -> Callable[[MeshBuilder], MeshBuilder]:
    """Decorator: register `builder(spec, *, centre, extent)` as the mesh of collider `shape`."""

    def register(builder: MeshBuilder) -> MeshBuilder:
        COLLIDER_MESHES[shape] = builder
        return builder

    return register


_Z_TO_Y = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
"""Turns trimesh's z-axis primitives onto the y axis that capsules and cylinders use."""


@register_collider_mesh("sphere")
def sphere_mesh(spec, **_) -> TriangleMesh:
    import trimesh

    unit = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
    normals = np.asarray(unit.vertices)
    return _mesh(normals * spec.radius, normals, unit.faces)


@register_collider_mesh("box")
def box_mesh(spec, **_) -> TriangleMesh:
    import trimesh

    # Unshared corners so that each face keeps its flat normal.
    box = trimesh.creation.box(extents=spec.size)
    v = box.vertices[box.faces].reshape(-1, 3)
    return _mesh(v, np.repeat(box.face_normals, 3, axis=0), np.arange(len(v)).reshape(-1, 3))


@register_collider_mesh("capsule")
def capsule_mesh(spec, **_) -> TriangleMesh:
    import trimesh

    mesh = trimesh.creation.capsule(height=spec.length, radius=spec.radius, count=[ROUND_SEGMENTS] * 2)
    return _from_trimesh(mesh.apply_transform(_Z_TO_Y))


@register_collider_mesh("cylinder")
def cylinder_mesh(spec, **_) -> TriangleMesh:
    import trimesh

    # Side and caps as separate vertices: smooth around, flat on the caps.
    mesh = trimesh.creation.cylinder(radius=spec.radius, height=spec.height, sections=ROUND_SEGMENTS)
    mesh.apply_transform(_Z_TO_Y)
    v = mesh.vertices[mesh.faces].reshape(-1, 3)
    face_n = np.repeat(mesh.face_normals, 3, axis=0)
    radial = v * np.array([1.0, 0.0, 1.0])
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
    normals = np.where(np.abs(face_n[:, 1:2]) > 0.5, face_n, radial)
    return _mesh(v, normals, np.arange(len(v)).reshape(-1, 3))


@register_collider_mesh("mesh")
def file_mesh(spec, **_) -> TriangleMesh:
    import trimesh

    from clothsim.mesh_collider import load_collider_mesh

    vertices, faces = load_collider_mesh(spec.mesh)
    mesh = trimesh.Trimesh(vertices * spec.scale, faces, process=False)
    # Smooth across gentle bends, sharp at creases: vertices are split where faces meet at more
    # than MESH_CREASE_ANGLE.
    return _from_trimesh(trimesh.graph.smooth_shade(mesh, angle=MESH_CREASE_ANGLE))


@register_collider_mesh("plane")
def plane_mesh(spec, *, centre, extent) -> TriangleMesh:
    """A square of half-size `extent` [m] on the plane (through the frame's origin, normal
    `spec.normal`), centred where `centre` projects onto it."""
    n = np.asarray(spec.normal, np.float64)
    n /= np.linalg.norm(n)
    c = np.asarray(centre, np.float64)
    c = c - (c @ n) * n
    a, b = plane_axes(n)
    corners = [c + extent * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return _mesh(corners, np.tile(n, (4, 1)), [[0, 1, 2], [0, 2, 3]])


def plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (a, b) spanning the plane of this unit normal, with a x b = normal."""
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(normal, a)


# ---- the scene ------------------------------------------------------------------------------


def _pose_matrix(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, position
    return m


@dataclass(frozen=True)
class ColliderGeometry:
    """One collider: its mesh in its own frame and its motion.

    Attributes:
        name: "collider_K_SHAPE" (K from 1, in scene order), for exported objects.
        spec: the scene's collider spec.
        mesh: the mesh in the collider's frame.
        motion: the rigid motion (`clothsim.keyframes.RigidMotion`): `pose(t)`.
    """

    name: str
    spec: object
    mesh: TriangleMesh
    motion: object

    @property
    def is_plane(self) -> bool:
        return self.spec.shape == "plane"

    @property
    def is_static(self) -> bool:
        return bool(self.motion.is_static)

    def matrix(self, time: float) -> np.ndarray:
        """Rigid transform from the collider's frame to world at `time` [s], (4, 4) float64."""
        return _pose_matrix(*self.motion.pose(float(time)))

    def world_mesh(self, time: float) -> TriangleMesh:
        """The mesh placed at its pose at `time` [s]."""
        return self.mesh.transformed(self.matrix(time))


@dataclass(frozen=True)
class SceneGeometry:
    """The colliders of a scene, and what the default camera frames.

    Attributes:
        colliders: one ColliderGeometry per collider, in scene order.
        points: what the default camera frames [m], (N, 3): the cloth's framing positions, the
            bounded colliders' vertices along their paths, and the footprint of both on every
            plane (where the cloth lands and the shadows fall).
        lower, upper: corners [m] of the box around `points`.
    """

    colliders: tuple[ColliderGeometry, ...]
    points: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return (self.lower + self.upper) / 2

    @property
    def radius(self) -> float:
        """Half the box's diagonal [m] (at least 1 mm)."""
        return max(float(np.linalg.norm(self.upper - self.lower)) / 2, 1e-3)

    @property
    def is_static(self) -> bool:
        return all(c.is_static for c in self.colliders)


def scene_geometry(scene, cloth_positions: np.ndarray) -> SceneGeometry:
    """Mesh every collider of `scene` and find the framed box.

    Args:
        scene: a clothsim.Scene.
        cloth_positions: cloth vertices [m] to frame, (V, 3) or (frames, V, 3).

    Raises:
        clothsim.render.RenderError: a collider shape has no mesh builder, or its mesh cannot
            be built (e.g. its OBJ file is gone).
    """
    from clothsim.colliders import build_colliders
    from clothsim.render.renderer import RenderError

    try:
        motions = build_colliders(scene.colliders).motions
    except (ValueError, OSError) as exc:
        raise RenderError(f"cannot place the colliders: {exc}") from None
    duration = scene.simulation.duration
    times = np.linspace(0.0, duration, BOUNDS_TIME_SAMPLES)
    points = [np.asarray(cloth_positions, np.float64).reshape(-1, 3)]
    built: dict[int, TriangleMesh] = {}
    for k, (spec, motion) in enumerate(zip(scene.colliders, motions, strict=True)):
        if spec.shape == "plane":
            continue
        built[k] = _build(spec, centre=np.zeros(3), extent=1.0)
        local = built[k].vertices.astype(np.float64)
        for t in times if not motion.is_static else times[:1]:
            position, rotation = motion.pose(float(t))
            points.append(local @ rotation.T + position)
    points = np.concatenate(points)
    points = points[np.isfinite(points).all(axis=1)]
    footprints = [points]
    for spec, motion in zip(scene.colliders, motions, strict=True):
        if spec.shape == "plane":
            position, rotation = motion.pose(0.0)
            normal = rotation @ np.asarray(spec.normal, np.float64)
            normal /= np.linalg.norm(normal)
            footprints.append(points - np.outer((points - position) @ normal, normal))
    points = np.concatenate(footprints)
    lower, upper = points.min(axis=0), points.max(axis=0)
    centre = (lower + upper) / 2
    extent = GROUND_EXTENT * max(float(np.linalg.norm(upper - lower)) / 2, 1e-3)
    colliders = []
    for k, (spec, motion) in enumerate(zip(scene.colliders, motions, strict=True)):
        if k not in built:
            position, rotation = motion.pose(0.0)
            built[k] = _build(spec, centre=rotation.T @ (centre - position), extent=extent)
        colliders.append(ColliderGeometry(f"collider_{k + 1}_{spec.shape}", spec, built[k], motion))
    return SceneGeometry(tuple(colliders), points, lower, upper)


def _build(spec, *, centre, extent) -> TriangleMesh:
    from clothsim.render.renderer import RenderError

    builder = COLLIDER_MESHES.get(spec.shape)
    if builder is None:
        known = ", ".join(f'"{s}"' for s in COLLIDER_MESHES)
        raise RenderError(
            f"no mesh for colliders of shape {spec.shape!r} (known: {known}); register one with "
            "clothsim.render.register_collider_mesh"
        )
    try:
        return builder(spec, centre=centre, extent=extent)
    except (ValueError, OSError) as exc:
        raise RenderError(f"cannot mesh the {spec.shape} collider: {exc}") from None
