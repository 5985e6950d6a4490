"""Triangle meshes of the colliders, for drawing and for export, through a registry keyed by shape.

Every collider shape of a scene gets a mesh: spheres and planes have exact builders here; other
shapes use the builder registered for them with `register_collider_mesh`, and a shape with none
is meshed from its signed distance (the same function the contact code uses) by surface nets
inside the region the camera shows, so that a new collider shape is drawn from the day it can
collide.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = [
    "TriangleMesh",
    "COLLIDER_MESHES",
    "register_collider_mesh",
    "collider_mesh",
    "collider_bounds",
    "vertex_normals",
    "SPHERE_SUBDIVISIONS",
    "SDF_MESH_CELLS",
]

SPHERE_SUBDIVISIONS = 4
"""Icosphere subdivisions of a sphere collider (2,562 vertices): its silhouette deviates from the
true circle by less than 0.1 % of the radius."""

SDF_MESH_CELLS = 64
"""Cells along the longest side of the region meshed from a signed distance (shapes without a
builder of their own)."""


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


MeshBuilder = Callable[..., TriangleMesh]
"""builder(spec, *, centre, extent) -> TriangleMesh; centre [m] and extent [m] describe the region
the camera shows (unbounded shapes such as planes are cut to it)."""

COLLIDER_MESHES: dict[str, MeshBuilder] = {}
"""Mesh builders by collider shape name (the scene's `shape = "..."`)."""


def register_collider_mesh(shape: str) -> Callable[[MeshBuilder], MeshBuilder]:
    """Decorator: register `builder(spec, *, centre, extent)` as the mesh of collider `shape`."""

    def register(builder: MeshBuilder) -> MeshBuilder:
        COLLIDER_MESHES[shape] = builder
        return builder

    return register


def _mesh(vertices, normals, faces) -> TriangleMesh:
    return TriangleMesh(
        np.ascontiguousarray(vertices, np.float32),
        np.ascontiguousarray(normals, np.float32),
        np.ascontiguousarray(faces, np.int32),
    )


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh, float32 (V, 3); zero where undefined."""
    from clothsim.solvers.common import vertex_normals as kernel

    out = np.empty((len(vertices), 3), np.float32) if out is None else out
    kernel(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.int32), out)
    return out


@register_collider_mesh("sphere")
def sphere_mesh(spec, *, centre=None, extent=None) -> TriangleMesh:
    import trimesh

    unit = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
    normals = np.asarray(unit.vertices)
    return _mesh(normals * spec.radius + np.asarray(spec.center), normals, unit.faces)


@register_collider_mesh("plane")
def plane_mesh(spec, *, centre, extent) -> TriangleMesh:
    """A square of half-size `extent` [m] on the plane, centred where `centre` projects onto it."""
    n = np.asarray(spec.normal, np.float64)
    n /= np.linalg.norm(n)
    p0 = np.asarray(spec.point, np.float64)
    c = np.asarray(centre, np.float64)
    c = c - ((c - p0) @ n) * n
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    corners = [c + extent * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    if np.cross(corners[1] - corners[0], corners[2] - corners[0]) @ n < 0:
        faces = faces[:, ::-1]
    return _mesh(corners, np.tile(n, (4, 1)), faces)


def collider_bounds(spec) -> tuple[np.ndarray, np.ndarray] | None:
    """Box (lower, upper) [m] around a bounded collider of a known shape; None for planes and for
    shapes whose extent is not known here."""
    if spec.shape == "sphere":
        c, r = np.asarray(spec.center, np.float64), spec.radius
        return c - r, c + r
    return None


def collider_mesh(spec, *, centre, extent: float) -> TriangleMesh:
    """The mesh of one collider spec; see the module docstring for how each shape gets one.

    Args:
        spec: a collider spec (SphereSpec, PlaneSpec, ...).
        centre: centre of the region the camera shows [m], (3,).
        extent: half-size of that region [m].
    """
    builder = COLLIDER_MESHES.get(spec.shape)
    if builder is not None:
        return builder(spec, centre=centre, extent=extent)
    return sdf_mesh(spec, centre=centre, extent=extent)


# ---- shapes without a builder: surface nets on the signed distance ----------------------------


def _sdf_function(spec) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    from clothsim.colliders import build_colliders, collider_signed_distance

    colliders = build_colliders([spec])
    kind = int(colliders.collider_kind[0])
    params = np.ascontiguousarray(colliders.collider_params[0])

    @njit  # not cached: numba's cache would not notice changes to the inlined collider function
    def evaluate(points, distance, normal):
        for i in range(points.shape[0]):
            d, n0, n1, n2 = collider_signed_distance(kind, params, points[i, 0], points[i, 1], points[i, 2])
            distance[i] = d
            normal[i, 0], normal[i, 1], normal[i, 2] = n0, n1, n2

    def sdf(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = np.ascontiguousarray(points, np.float64)
        distance, normal = np.empty(len(points)), np.empty((len(points), 3))
        evaluate(points, distance, normal)
        return distance, normal

    return sdf


_CUBE_EDGES = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]
)
"""The 12 edges of a cell as pairs of its corners; corner c sits at offset (c & 1, c >> 1 & 1, c >> 2 & 1)."""


def sdf_mesh(spec, *, centre, extent: float, cells: int = SDF_MESH_CELLS) -> TriangleMesh:
    """Mesh the zero level set of a collider's signed distance inside the cube centre +- extent.

    Naive surface nets (Gibson 1998, "Constrained elastic surface nets"): one vertex per cell that
    the surface crosses, at the mean of the crossings on the cell's edges, then moved onto the
    surface along the signed distance's normal; one quad per crossed grid edge joining the four
    cells around it.
    """
    from clothsim.render import RenderError

    try:
        sdf = _sdf_function(spec)
    except Exception as exc:
        raise RenderError(
            f"cannot draw a collider of shape {spec.shape!r}: it has no mesh builder and its signed "
            f"distance cannot be evaluated here ({exc}); register one with "
            "clothsim.render.register_collider_mesh"
        ) from None
    n = cells
    axis = np.linspace(-extent, extent, n + 1)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1) + np.asarray(centre, np.float64)
    d, _ = sdf(grid.reshape(-1, 3))
    d = d.reshape(n + 1, n + 1, n + 1)
    corner = [(c & 1, c >> 1 & 1, c >> 2 & 1) for c in range(8)]

    def at(c):  # values / positions of corner c of every cell, (n, n, n, ...)
        i, j, k = corner[c]
        return d[i : i + n, j : j + n, k : k + n], grid[i : i + n, j : j + n, k : k + n]

    total = np.zeros((n, n, n, 3))
    count = np.zeros((n, n, n))
    for a, b in _CUBE_EDGES:
        (da, pa), (db, pb) = at(a), at(b)
        crossed = (da < 0) != (db < 0)
        t = np.where(crossed, da / np.where(crossed, da - db, 1.0), 0.0)
        total += np.where(crossed[..., None], pa + t[..., None] * (pb - pa), 0.0)
        count += crossed
    cell_index = -np.ones((n, n, n), np.int64)
    used = count > 0
    cell_index[used] = np.arange(int(used.sum()))
    vertices = total[used] / count[used][:, None]
    dist, normals = sdf(vertices)
    vertices = vertices - dist[:, None] * normals  # onto the surface
    dist, normals = sdf(vertices)

    quads = []
    inside = d < 0
    for ax in range(3):
        # grid edges along `ax` from node m to m + e_ax, away from the region's border
        lo = [slice(1, n)] * 3
        lo[ax] = slice(0, n)
        hi = list(lo)
        hi[ax] = slice(1, n + 1)
        crossed = inside[tuple(lo)] != inside[tuple(hi)]
        idx = np.argwhere(crossed)
        idx[:, [a for a in range(3) if a != ax]] += 1
        u, v = [a for a in range(3) if a != ax]
        ring = []
        for du, dv in ((1, 1), (0, 1), (0, 0), (1, 0)):
            cell = idx.copy()
            cell[:, u] -= du
            cell[:, v] -= dv
            ring.append(cell_index[cell[:, 0], cell[:, 1], cell[:, 2]])
        quads.append(np.stack(ring, axis=1))
    quads = np.concatenate(quads) if quads else np.zeros((0, 4), np.int64)
    quads = quads[(quads >= 0).all(axis=1)]
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    # Orient every triangle outwards: its normal must agree with the signed distance's gradient.
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    facing = np.einsum("ij,ij->i", np.cross(v1 - v0, v2 - v0), normals[faces].sum(axis=1))
    faces[facing < 0] = faces[facing < 0][:, ::-1]
    return _mesh(vertices, normals, faces)
