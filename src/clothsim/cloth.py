"""Cloth builders: a rectangular grid, or a triangle mesh read from an OBJ file.

A builder returns a `ClothTopology`: rest positions, triangles, and the springs and bending
elements of the cloth together with the purely geometric weights that `clothsim.model` multiplies
by the material's moduli. Keeping geometry (here) apart from material (there) is what makes the
same material give the same drape at every resolution.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clothsim.scene import ClothShape, ClothSpec, SceneError, grid_pin_names

__all__ = ["ClothTopology", "grid_cloth", "mesh_cloth", "build_cloth", "merge_topologies", "load_obj_mesh"]


@dataclass(frozen=True)
class ClothTopology:
    """Geometry of a cloth at rest. float64 positions, int32 indices.

    Attributes:
        rest_q: rest positions [m], shape (V, 3).
        tri_indices: triangles, counter-clockwise, shape (T, 3).
        vertex_area: area lumped to each vertex (a third of each adjacent triangle) [m^2], (V,).
        stretch_indices, stretch_weight: stretch springs (S, 2) and their weights (S,) [1]; the
            spring stiffness is weight * (stretch modulus - shear modulus) for a grid, weight *
            stretch modulus for a mesh (see `shear_in_stretch`).
        shear_indices, shear_weight: shear springs (cell diagonals of a grid; none for a mesh).
        bend_spring_indices, bend_spring_half_length: bending springs across two edges (skip-one
            springs of a grid, wing-to-wing springs of a mesh) and half their rest length [m].
        bend_indices: dihedral elements (edge v0, edge v1, wing A, wing B), shape (B, 4).
        bend_weight: |e|^2 / (A1 + A2) of each dihedral element [1].
        grid_shape: (nx, nz) for a grid cloth, None for a mesh.
        shear_in_stretch: True when the stretch springs also carry the shear modulus (mesh).
    """

    rest_q: np.ndarray
    tri_indices: np.ndarray
    vertex_area: np.ndarray
    stretch_indices: np.ndarray
    stretch_weight: np.ndarray
    shear_indices: np.ndarray
    shear_weight: np.ndarray
    bend_spring_indices: np.ndarray
    bend_spring_half_length: np.ndarray
    bend_indices: np.ndarray
    bend_weight: np.ndarray
    grid_shape: tuple[int, int] | None
    shear_in_stretch: bool

    @property
    def particle_count(self) -> int:
        return len(self.rest_q)

    def pin_names(self) -> dict[str, list[int]]:
        return grid_pin_names(*self.grid_shape) if self.grid_shape else {}


def _triangle_areas(q: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = q[tris[:, 0]], q[tris[:, 1]], q[tris[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _vertex_areas(q: np.ndarray, tris: np.ndarray, areas: np.ndarray) -> np.ndarray:
    out = np.zeros(len(q))
    for k in range(3):
        np.add.at(out, tris[:, k], areas / 3.0)
    return out


def _dihedral_elements(q: np.ndarray, tris: np.ndarray, areas: np.ndarray):
    """Interior edges shared by exactly two triangles, as (e0, e1, wingA, wingB) and weights.

    Edges shared by more than two triangles (non-manifold) get no bending element.
    """
    t = len(tris)
    # Edge k of triangle f runs tris[f, k] -> tris[f, k+1]; its wing is tris[f, k+2].
    starts = tris.reshape(-1)
    ends = tris[:, [1, 2, 0]].reshape(-1)
    wings = tris[:, [2, 0, 1]].reshape(-1)
    face = np.repeat(np.arange(t), 3)
    lo, hi = np.minimum(starts, ends), np.maximum(starts, ends)
    key = lo.astype(np.int64) * (len(q) + 1) + hi
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    _, first, counts = np.unique(key_sorted, return_index=True, return_counts=True)
    pair = first[counts == 2]
    a, b = order[pair], order[pair + 1]
    e0, e1 = starts[a], ends[a]
    quads = np.stack([e0, e1, wings[a], wings[b]], axis=1).astype(np.int32)
    edge_len2 = np.sum((q[e1] - q[e0]) ** 2, axis=1)
    weight = edge_len2 / (areas[face[a]] + areas[face[b]])
    edges_unique = np.stack([lo[order[first]], hi[order[first]]], axis=1)
    adjacent_area = np.add.reduceat(areas[face[order]], first)
    return quads, weight, edges_unique.astype(np.int32), adjacent_area


def _check_triangles(q: np.ndarray, tris: np.ndarray, areas: np.ndarray, origin: str) -> None:
    tiny = 1e-12 * max(1.0, float(np.ptp(q, axis=0).max()) ** 2)
    bad = np.flatnonzero(areas <= tiny)
    if len(bad):
        raise SceneError(
            f"{origin}: triangle {int(bad[0])} {tris[bad[0]].tolist()} has zero area; "
            "every triangle must have three distinct, non-collinear vertices"
        )
    used = np.zeros(len(q), bool)
    used[tris.reshape(-1)] = True
    if not used.all():
        raise SceneError(
            f"{origin}: vertex {int(np.flatnonzero(~used)[0])} is not used by any face; "
            "every vertex must belong to a face"
        )


def grid_cloth(
    size: tuple[float, float], resolution: tuple[int, int], center: tuple[float, float, float]
) -> ClothTopology:
    """A horizontal rectangle; vertex (i, j) has index j * nx + i (DESIGN.md).

    Structural springs join grid neighbours, shear springs the two diagonals of each cell and
    bending springs every second vertex along x and z (Provot 1995). Cells are split into two
    triangles with alternating diagonals so that the drape has no preferred diagonal.
    """
    nx, nz = resolution
    sx, sz = size
    hx, hz = sx / (nx - 1), sz / (nz - 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(nz))
    q = np.stack(
        [
            center[0] - sx / 2 + i * hx,
            np.full(i.shape, float(center[1])),
            center[2] - sz / 2 + j * hz,
        ],
        axis=-1,
    ).reshape(-1, 3)
    idx = (j * nx + i).astype(np.int32)

    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()  # (i, j), (i+1, j)
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()  # (i, j+1), (i+1, j+1)
    flip = ((i[:-1, :-1] + j[:-1, :-1]) % 2).ravel().astype(bool)
    tris_bc = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    tris_ad = np.concatenate([np.stack([a, c, d], 1), np.stack([a, d, b], 1)])
    keep = np.concatenate([~flip, ~flip])
    tris = np.where(keep[:, None], tris_bc, tris_ad).astype(np.int32)
    # Put the two triangles of a cell next to each other: cell-major order.
    cells = len(a)
    tris = tris.reshape(2, cells, 3).transpose(1, 0, 2).reshape(-1, 3)

    # Structural springs, weighted by the width of cloth each one represents (half at borders).
    sx_i = np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1)
    wx = np.where((j[:, :-1].ravel() == 0) | (j[:, :-1].ravel() == nz - 1), 0.5, 1.0) * hz / hx
    sz_i = np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], 1)
    wz = np.where((i[:-1, :].ravel() == 0) | (i[:-1, :].ravel() == nx - 1), 0.5, 1.0) * hx / hz
    stretch = np.concatenate([sx_i, sz_i]).astype(np.int32)
    stretch_w = np.concatenate([wx, wz])
    # Two diagonals per cell: the pair gives shear modulus G for a square cell (see model.py).
    shear = np.concatenate([np.stack([a, d], 1), np.stack([b, c], 1)]).astype(np.int32)
    shear_w = np.full(len(shear), 2 * hx * hz / (hx * hx + hz * hz))
    bx = np.stack([idx[:, :-2].ravel(), idx[:, 2:].ravel()], 1)
    bz = np.stack([idx[:-2, :].ravel(), idx[2:, :].ravel()], 1)
    bend_springs = np.concatenate([bx, bz]).astype(np.int32).reshape(-1, 2)
    bend_half = np.concatenate([np.full(len(bx), hx), np.full(len(bz), hz)])

    areas = _triangle_areas(q, tris)
    quads, weight, _, _ = _dihedral_elements(q, tris, areas)
    return ClothTopology(
        rest_q=q,
        tri_indices=tris,
        vertex_area=_vertex_areas(q, tris, areas),
        stretch_indices=stretch,
        stretch_weight=stretch_w,
        shear_indices=shear,
        shear_weight=shear_w,
        bend_spring_indices=bend_springs,
        bend_spring_half_length=bend_half,
        bend_indices=quads,
        bend_weight=weight,
        grid_shape=(nx, nz),
        shear_in_stretch=False,
    )


def load_obj_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OBJ triangle/polygon mesh with trimesh: (vertices (V, 3) float64, faces (T, 3) int32).

    Polygons are triangulated; vertex order is kept as in the file (no merging, no splitting at
    texture seams), so vertex indices in the scene refer to the file's `v` lines.

    Raises:
        SceneError: the file is missing, unreadable, malformed, or has no faces.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(
            path,
            file_type="obj",
            force="mesh",
            process=False,
            maintain_order=True,
            skip_materials=True,
        )
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
    except Exception as exc:  # trimesh raises many kinds of error on a malformed file
        raise SceneError(f"{path}: malformed OBJ file ({type(exc).__name__}: {exc})") from None
    if faces.ndim != 2 or len(faces) == 0 or faces.shape[1] != 3:
        raise SceneError(f"{path}: malformed OBJ file: no faces (an OBJ cloth needs 'f' lines)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise SceneError(f"{path}: malformed OBJ file: a face refers to a vertex that does not exist")
    if not np.isfinite(vertices).all():
        raise SceneError(f"{path}: malformed OBJ file: a vertex coordinate is not a finite number")
    return vertices, faces.astype(np.int32)


def mesh_cloth(vertices: np.ndarray, faces: np.ndarray, *, origin: str = "mesh") -> ClothTopology:
    """Cloth from a triangle mesh (open or closed).

    Every edge is a stretch spring weighted by the area of its adjacent triangles over its length
    squared (so its stiffness, like a grid's, does not change with refinement); every interior
    edge gets a dihedral bending element and a wing-to-wing bending spring.
    """
    q = np.asarray(vertices, dtype=np.float64)
    tris = np.asarray(faces, dtype=np.int32)
    areas = _triangle_areas(q, tris)
    _check_triangles(q, tris, areas, origin)
    quads, weight, edges, adjacent_area = _dihedral_elements(q, tris, areas)
    edge_len2 = np.sum((q[edges[:, 1]] - q[edges[:, 0]]) ** 2, axis=1)
    wing_len = np.linalg.norm(q[quads[:, 3]] - q[quads[:, 2]], axis=1)
    return ClothTopology(
        rest_q=q,
        tri_indices=tris,
        vertex_area=_vertex_areas(q, tris, areas),
        stretch_indices=edges,
        stretch_weight=adjacent_area / edge_len2,
        shear_indices=np.zeros((0, 2), np.int32),
        shear_weight=np.zeros(0),
        bend_spring_indices=quads[:, 2:4].copy(),
        bend_spring_half_length=0.5 * wing_len,
        bend_indices=quads,
        bend_weight=weight,
        grid_shape=None,
        shear_in_stretch=True,
    )


def build_cloth(spec: ClothSpec) -> ClothTopology:
    """The topology for a scene's `[cloth]` table."""
    if spec.shape is ClothShape.GRID:
        return grid_cloth(spec.size, spec.resolution, spec.center)
    vertices, faces = load_obj_mesh(spec.mesh)
    vertices = vertices + np.asarray(spec.translate)
    return mesh_cloth(vertices, faces, origin=str(spec.mesh))


def merge_topologies(topologies) -> ClothTopology:
    """Several cloths as one topology: their particles one after the other (cloth k's vertex i has
    index i plus the vertex counts of the cloths before it), every element's indices offset the same
    way. The result is a mesh (grid_shape None) even when every part is a grid; the parts must agree
    on `shear_in_stretch` (all grids or all meshes). One cloth is returned as it is."""
    topologies = list(topologies)
    if len(topologies) == 1:
        return topologies[0]
    if len({t.shear_in_stretch for t in topologies}) != 1:
        raise ValueError("cannot merge grid and mesh cloths: their stretch springs carry different moduli")
    offsets = np.cumsum([0] + [t.particle_count for t in topologies[:-1]])

    def indices(name: str) -> np.ndarray:
        parts = [getattr(t, name) + o for t, o in zip(topologies, offsets, strict=True)]
        return np.concatenate(parts).astype(getattr(topologies[0], name).dtype)

    def values(name: str) -> np.ndarray:
        return np.concatenate([getattr(t, name) for t in topologies])

    return ClothTopology(
        rest_q=values("rest_q"),
        tri_indices=indices("tri_indices"),
        vertex_area=values("vertex_area"),
        stretch_indices=indices("stretch_indices"),
        stretch_weight=values("stretch_weight"),
        shear_indices=indices("shear_indices"),
        shear_weight=values("shear_weight"),
        bend_spring_indices=indices("bend_spring_indices"),
        bend_spring_half_length=values("bend_spring_half_length"),
        bend_indices=indices("bend_indices"),
        bend_weight=values("bend_weight"),
        grid_shape=None,
        shear_in_stretch=topologies[0].shear_in_stretch,
    )
