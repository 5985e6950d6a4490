"""Triangle-mesh colliders: signed distance and normal from a bounding volume hierarchy.

A mesh collider answers the question every collider answers, signed distance and outward normal
at a point, for any triangle mesh:

- a closed mesh (every edge shared by exactly two consistently oriented triangles) is a solid: the
  sign comes from the angle-weighted pseudo-normal of the nearest feature (face, edge or vertex),
  which is exact for watertight meshes (Baerentzen & Aanaes 2005, "Signed distance computation
  using the angle weighted pseudonormal", IEEE TVCG 11(3));
- an open mesh (a sheet, a terrain patch, a mesh with holes) has no inside: the distance is
  unsigned and the normal points from the nearest surface point towards the query point, so the
  cloth is kept on whichever side it is on. Continuous detection (`clothsim.contact`) stops it
  from crossing.

Queries descend an axis-aligned bounding box tree built once per mesh by median splits along the
longest axis of the triangle centroids (balanced, depth ceil(log2(T / leaf size))). Children are
visited nearer first and boxes farther than the best distance so far, or than the caller's
`max_distance`, are skipped, so a query near the surface touches O(log T) nodes and a query far
from the mesh stops at the root: a mesh of 100k triangles costs little more than one of 1k.

Storage (every mesh collider of a scene packed into the same arrays, float64 / int32):
    tri_vertices (T, 9): the three corners a, b, c of each triangle [m], collider frame, in BVH
        leaf order.
    tri_normals (T, 21): unit pseudo-normals by feature, 3 numbers each: face, edges ab, bc, ca,
        vertices a, b, c (the feature codes of `closest_point_on_triangle`).
    bvh_bounds (N, 6): node box (min xyz, max xyz) [m].
    bvh_nodes (N, 3): inner node: (left child, right child, 0); leaf: (first triangle, count, 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

__all__ = [
    "BVH_LEAF_SIZE",
    "MESH_QUERY_STACK_SIZE",
    "MeshGeometry",
    "load_collider_mesh",
    "mesh_geometry",
    "pack_meshes",
    "closest_point_on_triangle",
    "mesh_closest_point",
    "mesh_distance",
    "mesh_within",
    "query_stack",
    "clear_hint",
    "HINT",
    "FEATURE_FACE",
]

BVH_LEAF_SIZE = 4
"""Triangles per BVH leaf (at most)."""

_STACK_PAIRS = 64
"""Pending (node, distance^2) pairs a query's traversal can hold; a balanced tree needs one per
level (up to 2^64 leaves)."""

HINT = 2 * _STACK_PAIRS
"""Index in a query stack of the nearest triangle of the last closest-point query (or -1): a
query near the last one starts with the distance to that triangle as its bound, which prunes
most of the tree. `clear_hint` before querying another mesh collider."""

MESH_QUERY_STACK_SIZE = HINT + 1
"""float64 entries of a query's scratch (`query_stack`)."""

FEATURE_FACE = 0
"""Feature code of a triangle's interior; 1-3 are the edges ab, bc, ca and 4-6 the vertices a, b, c."""

_DEGENERATE_AREA = 1e-14
"""Triangles with less area than this [m^2] (after scaling) are dropped: they have no normal."""

_ON_SURFACE = 1e-12
"""A point closer to the mesh than this times its coordinates' size is on the surface: its
direction to the surface is undefined, so the nearest feature's pseudo-normal is the normal."""


# --------------------------------------------------------------------------------------------
# Building (once per mesh, NumPy).


def load_collider_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OBJ file as a collider: (vertices (V, 3) float64, triangles (T, 3) int64).

    Coincident vertices are merged so that the mesh's connectivity (closed or open) is known.

    Raises:
        ValueError: the file is missing, unreadable, malformed or has no faces; the message
            names the file and says what is wrong.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(path, file_type="obj", force="mesh", process=True, skip_materials=True)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
    except Exception as exc:  # trimesh raises many kinds of error on a malformed file
        raise ValueError(f"{path}: malformed OBJ file ({type(exc).__name__}: {exc})") from None
    if faces.ndim != 2 or len(faces) == 0 or faces.shape[1] != 3:
        raise ValueError(f"{path}: malformed OBJ file: no faces (a mesh collider needs 'f' lines)")
    if not np.isfinite(vertices).all():
        raise ValueError(f"{path}: malformed OBJ file: a vertex coordinate is not a finite number")
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    if not (np.linalg.norm(np.cross(b - a, c - a), axis=1) > 2.0 * _DEGENERATE_AREA).any():
        raise ValueError(f"{path}: every triangle has zero area (a mesh collider needs a surface)")
    return vertices, faces


@dataclass(frozen=True)
class MeshGeometry:
    """One mesh collider, ready for queries (see the module docstring for the arrays).

    Attributes:
        tri_vertices: (T, 9) float64, triangle corners [m] in BVH order.
        tri_normals: (T, 21) float64, pseudo-normals per feature.
        bvh_bounds: (N, 6) float64; node 0 is the root.
        bvh_nodes: (N, 3) int32.
        closed: True for a watertight, consistently oriented mesh (signed distance).
    """

    tri_vertices: np.ndarray
    tri_normals: np.ndarray
    bvh_bounds: np.ndarray
    bvh_nodes: np.ndarray
    closed: bool

    @property
    def tri_count(self) -> int:
        return len(self.tri_vertices)


def _unit_rows(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(length > 0.0, length, 1.0)


def _is_closed(faces: np.ndarray, vertex_count: int) -> bool:
    """Every directed edge appears once and its reverse once: watertight and consistently oriented."""
    starts = faces.reshape(-1)
    ends = faces[:, [1, 2, 0]].reshape(-1)
    directed = starts * vertex_count + ends
    reverse = ends * vertex_count + starts
    if len(np.unique(directed)) != len(directed):
        return False
    return bool(np.array_equal(np.sort(directed), np.sort(reverse)))


def mesh_geometry(vertices: np.ndarray, faces: np.ndarray) -> MeshGeometry:
    """Pseudo-normals and BVH of a triangle mesh (vertices in the collider's frame [m]).

    A closed mesh whose triangles face inwards (negative volume) is turned inside out, so that
    normals always point out of the solid.

    Raises:
        ValueError: no triangle has a non-zero area.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    keep = 0.5 * np.linalg.norm(cross, axis=1) > _DEGENERATE_AREA
    if not keep.any():
        raise ValueError("the mesh has no triangle with a non-zero area")
    f = f[keep]
    closed = _is_closed(f, len(v))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    if closed and np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0.0:
        f = f[:, [0, 2, 1]]
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    face_n = _unit_rows(np.cross(b - a, c - a))

    # Vertex pseudo-normals: incident face normals weighted by the incident angle.
    corners = (a, b, c)
    vertex_n = np.zeros_like(v)
    for k in range(3):
        e1 = corners[(k + 1) % 3] - corners[k]
        e2 = corners[(k + 2) % 3] - corners[k]
        cosine = np.einsum("ij,ij->i", _unit_rows(e1), _unit_rows(e2))
        angle = np.arccos(np.clip(cosine, -1.0, 1.0))
        np.add.at(vertex_n, f[:, k], angle[:, None] * face_n)
    vertex_n = _unit_rows(vertex_n)

    # Edge pseudo-normals: the sum of the (one or two) adjacent face normals.
    starts = f.reshape(-1)
    ends = f[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(starts, ends) * len(v) + np.maximum(starts, ends)
    _, inverse = np.unique(key, return_inverse=True)
    edge_sum = np.zeros((inverse.max() + 1, 3))
    np.add.at(edge_sum, inverse, np.repeat(face_n, 3, axis=0))
    edge_n = _unit_rows(edge_sum)[inverse].reshape(-1, 9)

    tri_vertices = np.concatenate([a, b, c], axis=1)
    tri_normals = np.concatenate([face_n, edge_n, vertex_n[f].reshape(-1, 9)], axis=1)
    tri_min = np.minimum(np.minimum(a, b), c)
    tri_max = np.maximum(np.maximum(a, b), c)
    order, bounds, nodes = _build_bvh(tri_min, tri_max, (a + b + c) / 3.0, BVH_LEAF_SIZE)
    return MeshGeometry(
        tri_vertices=np.ascontiguousarray(tri_vertices[order]),
        tri_normals=np.ascontiguousarray(tri_normals[order]),
        bvh_bounds=bounds,
        bvh_nodes=nodes,
        closed=closed,
    )


@njit(cache=True)
def _build_bvh(tri_min, tri_max, centroid, leaf_size):
    """Median-split AABB tree: (triangle order, node bounds (N, 6), nodes (N, 3))."""
    t = tri_min.shape[0]
    order = np.arange(t)
    capacity = 2 * t
    bounds = np.empty((capacity, 6))
    nodes = np.zeros((capacity, 3), np.int32)
    todo_node = np.empty(capacity, np.int64)
    todo_lo = np.empty(capacity, np.int64)
    todo_hi = np.empty(capacity, np.int64)
    todo_node[0], todo_lo[0], todo_hi[0] = 0, 0, t
    top, count = 1, 1
    while top > 0:
        top -= 1
        n, lo, hi = todo_node[top], todo_lo[top], todo_hi[top]
        cmin = np.full(3, np.inf)
        cmax = np.full(3, -np.inf)
        for k in range(3):
            bounds[n, k] = np.inf
            bounds[n, 3 + k] = -np.inf
        for m in range(lo, hi):
            tri = order[m]
            for k in range(3):
                bounds[n, k] = min(bounds[n, k], tri_min[tri, k])
                bounds[n, 3 + k] = max(bounds[n, 3 + k], tri_max[tri, k])
                cmin[k] = min(cmin[k], centroid[tri, k])
                cmax[k] = max(cmax[k], centroid[tri, k])
        if hi - lo <= leaf_size:
            nodes[n, 0], nodes[n, 1], nodes[n, 2] = lo, hi - lo, 1
            continue
        axis = int(np.argmax(cmax - cmin))
        part = order[lo:hi].copy()
        order[lo:hi] = part[np.argsort(centroid[part, axis], kind="mergesort")]
        mid = (lo + hi) // 2
        left, right = count, count + 1
        count += 2
        nodes[n, 0], nodes[n, 1], nodes[n, 2] = left, right, 0
        todo_node[top], todo_lo[top], todo_hi[top] = right, mid, hi
        todo_node[top + 1], todo_lo[top + 1], todo_hi[top + 1] = left, lo, mid
        top += 2
    return order, bounds[:count].copy(), nodes[:count].copy()


def pack_meshes(
    meshes: list[MeshGeometry],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Concatenate meshes into one set of arrays: (tri_vertices, tri_normals, bvh_bounds,
    bvh_nodes, root node of each mesh). With no meshes the arrays are empty (right shapes)."""
    tri_vertices, tri_normals, bounds, nodes, roots = [], [], [], [], []
    tri_offset = node_offset = 0
    for mesh in meshes:
        n = mesh.bvh_nodes.copy()
        inner = n[:, 2] == 0
        n[inner, 0:2] += node_offset
        n[~inner, 0] += tri_offset
        roots.append(node_offset)
        tri_vertices.append(mesh.tri_vertices)
        tri_normals.append(mesh.tri_normals)
        bounds.append(mesh.bvh_bounds)
        nodes.append(n)
        tri_offset += mesh.tri_count
        node_offset += len(n)
    if not meshes:
        return np.zeros((0, 9)), np.zeros((0, 21)), np.zeros((0, 6)), np.zeros((0, 3), np.int32), []
    return (
        np.ascontiguousarray(np.concatenate(tri_vertices)),
        np.ascontiguousarray(np.concatenate(tri_normals)),
        np.ascontiguousarray(np.concatenate(bounds)),
        np.ascontiguousarray(np.concatenate(nodes).astype(np.int32)),
        roots,
    )


# --------------------------------------------------------------------------------------------
# Queries (Numba).


@njit(cache=True, inline="always")
def closest_point_on_triangle(p0, p1, p2, tri_vertices, t):
    """Closest point of triangle t of tri_vertices (T, 9: corners a, b, c) to p, and its feature.

    Voronoi-region tests of Ericson 2005, "Real-Time Collision Detection", section 5.1.5.
    Returns (c0, c1, c2, feature): 0 interior, 1-3 edges ab, bc, ca, 4-6 vertices a, b, c.
    """
    ax, ay, az = tri_vertices[t, 0], tri_vertices[t, 1], tri_vertices[t, 2]
    abx, aby, abz = tri_vertices[t, 3] - ax, tri_vertices[t, 4] - ay, tri_vertices[t, 5] - az
    acx, acy, acz = tri_vertices[t, 6] - ax, tri_vertices[t, 7] - ay, tri_vertices[t, 8] - az
    apx, apy, apz = p0 - ax, p1 - ay, p2 - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, 4
    bpx, bpy, bpz = p0 - tri_vertices[t, 3], p1 - tri_vertices[t, 4], p2 - tri_vertices[t, 5]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return tri_vertices[t, 3], tri_vertices[t, 4], tri_vertices[t, 5], 5
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz, 1
    cpx, cpy, cpz = p0 - tri_vertices[t, 6], p1 - tri_vertices[t, 7], p2 - tri_vertices[t, 8]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return tri_vertices[t, 6], tri_vertices[t, 7], tri_vertices[t, 8], 6
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz, 3
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (
            tri_vertices[t, 3] + w * (tri_vertices[t, 6] - tri_vertices[t, 3]),
            tri_vertices[t, 4] + w * (tri_vertices[t, 7] - tri_vertices[t, 4]),
            tri_vertices[t, 5] + w * (tri_vertices[t, 8] - tri_vertices[t, 5]),
            2,
        )
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return ax + v * abx + w * acx, ay + v * aby + w * acy, az + v * abz + w * acz, 0


@njit(cache=True, inline="always")
def _box_distance2(bounds, n, p0, p1, p2):
    """Squared distance from p to the box of node n (0 inside)."""
    d0 = max(bounds[n, 0] - p0, 0.0, p0 - bounds[n, 3])
    d1 = max(bounds[n, 1] - p1, 0.0, p1 - bounds[n, 4])
    d2 = max(bounds[n, 2] - p2, 0.0, p2 - bounds[n, 5])
    return d0 * d0 + d1 * d1 + d2 * d2


@njit(cache=True, inline="always")
def query_stack():
    """Scratch for one thread's mesh queries: MESH_QUERY_STACK_SIZE float64 (allocate once per
    thread, not per query)."""
    stack = np.empty(MESH_QUERY_STACK_SIZE)
    stack[HINT] = -1.0
    return stack


@njit(cache=True, inline="always")
def clear_hint(stack):
    """Forget the last nearest triangle (before queries against another collider)."""
    stack[HINT] = -1.0


@njit(cache=True)
def mesh_closest_point(tri_vertices, bvh_bounds, bvh_nodes, root, p0, p1, p2, max_distance, stack):
    """Nearest point of one mesh to p, searched within max_distance [m].

    Depth first, nearer child first; a pending node is stored with its box's squared distance
    (stack entries are (node, distance^2) pairs) and skipped when that is no longer below the
    best distance found, which starts at the distance to the stack's hint triangle (the last
    query's nearest, see HINT). stack: `query_stack()`; its hint must belong to this mesh.
    Returns (tri, distance^2, c0, c1, c2, feature); tri = -1 when no point is within max_distance.
    """
    best = max_distance * max_distance
    best_tri, best_feature = -1, 0
    b0 = b1 = b2 = 0.0
    hint = int(stack[HINT])
    if hint >= 0:
        c0, c1, c2, feature = closest_point_on_triangle(p0, p1, p2, tri_vertices, hint)
        d2 = (p0 - c0) ** 2 + (p1 - c1) ** 2 + (p2 - c2) ** 2
        if d2 < best:
            best, best_tri, best_feature = d2, hint, feature
            b0, b1, b2 = c0, c1, c2
    d_root = _box_distance2(bvh_bounds, root, p0, p1, p2)
    if d_root >= best:
        stack[HINT] = best_tri
        return best_tri, best, b0, b1, b2, best_feature
    stack[0], stack[1] = root, d_root
    top = 1
    while top > 0:
        top -= 1
        if stack[2 * top + 1] >= best:
            continue
        n = int(stack[2 * top])
        while bvh_nodes[n, 2] == 0:  # descend to a leaf, keeping the farther children for later
            near, far = bvh_nodes[n, 0], bvh_nodes[n, 1]
            d_near = _box_distance2(bvh_bounds, near, p0, p1, p2)
            d_far = _box_distance2(bvh_bounds, far, p0, p1, p2)
            if d_far < d_near:
                near, far, d_near, d_far = far, near, d_far, d_near
            if d_near >= best:
                n = -1
                break
            if d_far < best:
                stack[2 * top], stack[2 * top + 1] = far, d_far
                top += 1
            n = near
        if n < 0:
            continue
        first = bvh_nodes[n, 0]
        for t in range(first, first + bvh_nodes[n, 1]):
            c0, c1, c2, feature = closest_point_on_triangle(p0, p1, p2, tri_vertices, t)
            d2 = (p0 - c0) ** 2 + (p1 - c1) ** 2 + (p2 - c2) ** 2
            if d2 < best:
                best, best_tri, best_feature = d2, t, feature
                b0, b1, b2 = c0, c1, c2
    stack[HINT] = best_tri
    return best_tri, best, b0, b1, b2, best_feature


@njit(cache=True)
def mesh_within(tri_vertices, bvh_bounds, bvh_nodes, root, p0, p1, p2, radius, stack):
    """True when some point of the mesh is closer than radius [m] to p: the search stops at the
    first one (detection needs only yes or no). stack: `query_stack()`."""
    limit = radius * radius
    if _box_distance2(bvh_bounds, root, p0, p1, p2) >= limit:
        return False
    stack[0] = root
    top = 1
    while top > 0:
        top -= 1
        n = int(stack[2 * top])
        if bvh_nodes[n, 2] == 1:
            first = bvh_nodes[n, 0]
            for t in range(first, first + bvh_nodes[n, 1]):
                c0, c1, c2, _ = closest_point_on_triangle(p0, p1, p2, tri_vertices, t)
                if (p0 - c0) ** 2 + (p1 - c1) ** 2 + (p2 - c2) ** 2 < limit:
                    return True
            continue
        for child in (bvh_nodes[n, 1], bvh_nodes[n, 0]):
            if _box_distance2(bvh_bounds, child, p0, p1, p2) < limit:
                stack[2 * top] = child
                top += 1
    return False


@njit(cache=True)
def mesh_distance(
    tri_vertices, tri_normals, bvh_bounds, bvh_nodes, root, closed, p0, p1, p2, max_distance, stack
):
    """Distance of p to a mesh and the outward unit normal: (d, n0, n1, n2), collider frame.

    Closed mesh: signed (negative inside, by the pseudo-normal of the nearest feature). Open
    mesh: unsigned, the normal pointing from the surface to p. When nothing lies within
    max_distance, d = max_distance (a lower bound of the unsigned distance) and n = +y.
    """
    tri, d2, c0, c1, c2, feature = mesh_closest_point(
        tri_vertices, bvh_bounds, bvh_nodes, root, p0, p1, p2, max_distance, stack
    )
    if tri < 0:
        return max_distance, 0.0, 1.0, 0.0
    k = 3 * feature
    m0, m1, m2 = tri_normals[tri, k], tri_normals[tri, k + 1], tri_normals[tri, k + 2]
    dist = math.sqrt(d2)
    e0, e1, e2 = p0 - c0, p1 - c1, p2 - c2
    if dist <= _ON_SURFACE * (1.0 + abs(c0) + abs(c1) + abs(c2)):
        return 0.0, m0, m1, m2
    n0, n1, n2 = e0 / dist, e1 / dist, e2 / dist
    if closed and e0 * m0 + e1 * m1 + e2 * m2 < 0.0:
        return -dist, -n0, -n1, -n2
    return dist, n0, n1, n2
