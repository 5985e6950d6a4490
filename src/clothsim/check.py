"""An independent checker of results: cloth self-intersections and penetration into colliders.

`clothsim check DIR` reads a result written by `Simulation.run` and reports, for every frame, the
pairs of the cloth's triangles that intersect and the deepest penetration of the cloth into any
collider. It shares no code with the solver's collision handling (`clothsim.self_collision`,
`clothsim.contact`, `clothsim.colliders`): it has its own broad phase, its own exact geometric
predicates and its own analytic collider distances, so a mistake in the solver's detection cannot
hide itself here.

Triangle pairs
--------------
Triangles are closed sets: two triangles intersect when they have at least one point in common,
so touching (a vertex on the other triangle, two edges crossing, coplanar overlap) counts as an
intersection. Pairs that share a vertex (neighbours in the mesh) are excluded, as they always
touch. The test is exact for the stored coordinates:

- a broad phase of its own: a uniform grid of triangle bounding boxes, sorted by cell key (each pair
  is tested once, in the cell that holds the lower corner of the two boxes' overlap);
- a floating-point filter: the separating axis test over the 17 candidate axes of two triangles
  (both normals, the in-plane edge normals n x e of each, and the 9 edge-edge cross products; a
  complete set for non-degenerate triangles, coplanar ones included) decides "disjoint" when some
  axis separates by more than a forward error bound; a proper crossing of an edge through the
  other triangle, proved with Shewchuk's filtered orient3d (Shewchuk 1997, "Adaptive precision
  floating-point arithmetic and fast robust geometric predicates", errboundA), decides
  "intersecting";
- every pair the filter cannot decide (touching within rounding, parallel edges) is decided again in
  exact integer arithmetic (the coordinates are dyadic rationals, so scaling them to integers loses
  nothing) with the same separating axis test.

A triangle of exactly zero area gets additional axes (its edge directions and the in-plane normals
of edge pairs); for such a triangle the test is conservative: it may report a touch where only the
rarest parallel configurations have a gap, never the reverse.

For intersecting pairs, `depth` is the smallest overlap of the two triangles along the candidate
axes (normalised): the distance one triangle would have to move to come free, up to the candidate
set, in metres. Reports list the deepest pairs first.

Colliders
---------
Each collider of the result's scene is evaluated analytically here, at its pose at the frame's
time (its own evaluation of the scene's motion keys: constant velocity and angular velocity, or
keyframes with linear positions and shortest-arc rotations). A sphere is measured by the distance
from its centre to the closest point of each triangle (Ericson 2004, "Real-time collision
detection", 5.1.5) minus the radius; a plane, a box, a capsule and a cylinder by their exact signed
distance functions at the vertices (a plane's distance is smallest at a vertex; for the curved
shapes the cloth may bulge between vertices by the sagitta of a triangle, a fraction of a
millimetre). A collider's own `thickness` grows its shape. Mesh colliders are not checked (the
report lists them). For every frame the report holds the surface penetration max(0, -d) of the
cloth into any collider and the thickness violation max(0, thickness - d), where thickness is the
cloth's collision thickness from its material. The solver keeps the cloth `thickness` away from
colliders, so a thickness violation is informational; the check fails on a surface penetration
above `PENETRATION_TOLERANCE`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

__all__ = [
    "CheckReport",
    "check_result",
    "check_frame",
    "intersecting_pairs",
    "triangles_intersect",
    "add_check_command",
    "run_check_command",
    "PENETRATION_TOLERANCE",
    "WORST_PAIRS_REPORTED",
]

PENETRATION_TOLERANCE = 1e-5
"""Surface penetration [m] into a collider above which a frame fails the check: a few float32
roundings of coordinates of order 1 m, far below any cloth thickness."""

WORST_PAIRS_REPORTED = 5
"""Intersecting triangle pairs listed per frame (the deepest)."""

GRID_ENTRIES_PER_TRIANGLE = 16
"""The broad phase's cell size is doubled until the triangles' boxes cover at most this many grid
cells per triangle on average (keeps a stretched or exploded mesh from filling memory)."""

_EPS = 2.0**-53
"""Unit roundoff of float64."""

_ORIENT3D_ERRBOUND = (7.0 + 56.0 * _EPS) * _EPS
"""Shewchuk's errboundA for orient3d: |det - fl(det)| <= this * permanent."""

_SAT_ERRBOUND = 1024.0 * _EPS
"""Forward error bound of a separating-axis margin, in units of S * M, where S bounds the
coordinates after translating to the first vertex and M the magnitude of the axis' terms. A first
order analysis gives about 20 roundings; the factor 1024 leaves a wide safety margin (a pair the
filter cannot decide goes to the exact test, so a generous bound only costs time)."""


# --------------------------------------------------------------------------------------------
# Floating-point filter (Numba).


@njit(cache=True, inline="always")
def _orient3d_sign(p, a, b, c, d) -> int:
    """Sign of det[a - d, b - d, c - d] for rows of p: +1 or -1 when certain, 0 when not."""
    adx, ady, adz = p[a, 0] - p[d, 0], p[a, 1] - p[d, 1], p[a, 2] - p[d, 2]
    bdx, bdy, bdz = p[b, 0] - p[d, 0], p[b, 1] - p[d, 1], p[b, 2] - p[d, 2]
    cdx, cdy, cdz = p[c, 0] - p[d, 0], p[c, 1] - p[d, 1], p[c, 2] - p[d, 2]
    det = adx * (bdy * cdz - bdz * cdy) + bdx * (cdy * adz - cdz * ady) + cdx * (ady * bdz - adz * bdy)
    permanent = (
        (abs(bdy * cdz) + abs(bdz * cdy)) * abs(adx)
        + (abs(cdy * adz) + abs(cdz * ady)) * abs(bdx)
        + (abs(ady * bdz) + abs(adz * bdy)) * abs(cdx)
    )
    bound = _ORIENT3D_ERRBOUND * permanent
    if det > bound:
        return 1
    if -det > bound:
        return -1
    return 0


@njit(cache=True)
def _edge_crosses_triangle(p, e0, e1, a, b, c) -> bool:
    """True when the segment e0-e1 certainly passes through the interior of triangle abc."""
    s0 = _orient3d_sign(p, a, b, c, e0)
    s1 = _orient3d_sign(p, a, b, c, e1)
    if s0 == 0 or s0 != -s1:
        return False
    t0 = _orient3d_sign(p, e0, e1, a, b)
    if t0 == 0:
        return False
    return _orient3d_sign(p, e0, e1, b, c) == t0 and _orient3d_sign(p, e0, e1, c, a) == t0


@njit(cache=True)
def _sat_axes(u, v, axes, scale):
    """Fill axes (17, 3) for triangles u, v (3, 3) (coordinates relative to a common origin):
    normals, in-plane edge normals and edge-edge cross products; scale[k] is the magnitude of
    axis k's terms (for the error bound). Returns the coordinate bound S."""
    s = 0.0
    for k in range(3):
        for d in range(3):
            s = max(s, abs(u[k, d]), abs(v[k, d]))
    eu = np.empty((3, 3))
    ev = np.empty((3, 3))
    for k in range(3):
        for d in range(3):
            eu[k, d] = u[(k + 1) % 3, d] - u[k, d]
            ev[k, d] = v[(k + 1) % 3, d] - v[k, d]
    m1 = 8.0 * s * s  # |component of e x f| <= 2 (2S)^2
    m2 = 4.0 * m1 * s  # |component of (e x f) x e| <= 2 m1 (2S)
    n = 0
    for t in range(2):
        e = eu if t == 0 else ev
        axes[n, 0] = e[0, 1] * e[1, 2] - e[0, 2] * e[1, 1]
        axes[n, 1] = e[0, 2] * e[1, 0] - e[0, 0] * e[1, 2]
        axes[n, 2] = e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0]
        scale[n] = m1
        n += 1
    for t in range(2):
        e = eu if t == 0 else ev
        for k in range(3):
            nx, ny, nz = axes[t, 0], axes[t, 1], axes[t, 2]
            axes[n, 0] = ny * e[k, 2] - nz * e[k, 1]
            axes[n, 1] = nz * e[k, 0] - nx * e[k, 2]
            axes[n, 2] = nx * e[k, 1] - ny * e[k, 0]
            scale[n] = m2
            n += 1
    for i in range(3):
        for j in range(3):
            axes[n, 0] = eu[i, 1] * ev[j, 2] - eu[i, 2] * ev[j, 1]
            axes[n, 1] = eu[i, 2] * ev[j, 0] - eu[i, 0] * ev[j, 2]
            axes[n, 2] = eu[i, 0] * ev[j, 1] - eu[i, 1] * ev[j, 0]
            scale[n] = m1
            n += 1
    return s


@njit(cache=True)
def _classify_pair(p, ta, tb, u, v, axes, scale):
    """Decide one triangle pair: returns (state, depth) with state 0 = certainly disjoint,
    1 = certainly intersecting (depth [m] as in the module docstring), -1 = undecided."""
    for k in range(3):
        for d in range(3):
            u[k, d] = p[ta[k], d] - p[ta[0], d]
            v[k, d] = p[tb[k], d] - p[ta[0], d]
    s = _sat_axes(u, v, axes, scale)
    depth = np.inf
    for k in range(axes.shape[0]):
        ax, ay, az = axes[k, 0], axes[k, 1], axes[k, 2]
        amin = amax = u[0, 0] * ax + u[0, 1] * ay + u[0, 2] * az
        bmin = bmax = v[0, 0] * ax + v[0, 1] * ay + v[0, 2] * az
        for i in range(1, 3):
            pa = u[i, 0] * ax + u[i, 1] * ay + u[i, 2] * az
            pb = v[i, 0] * ax + v[i, 1] * ay + v[i, 2] * az
            amin, amax = min(amin, pa), max(amax, pa)
            bmin, bmax = min(bmin, pb), max(bmax, pb)
        margin = max(bmin - amax, amin - bmax)
        if margin > _SAT_ERRBOUND * s * scale[k] * 3.0:
            return 0, 0.0
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm > 1e-6 * scale[k]:
            depth = min(depth, -margin / norm)
    for k in range(3):
        e0, e1 = ta[k], ta[(k + 1) % 3]
        if _edge_crosses_triangle(p, e0, e1, tb[0], tb[1], tb[2]):
            return 1, max(depth, 0.0)
        e0, e1 = tb[k], tb[(k + 1) % 3]
        if _edge_crosses_triangle(p, e0, e1, ta[0], ta[1], ta[2]):
            return 1, max(depth, 0.0)
    return -1, max(depth, 0.0)


@njit(cache=True)
def _cell_size(lo, hi, grid_entries_per_triangle):
    """Median box extent, doubled until the boxes cover few enough cells (and keys fit int64)."""
    t = lo.shape[0]
    extent = np.empty(t)
    for i in range(t):
        extent[i] = max(hi[i, 0] - lo[i, 0], hi[i, 1] - lo[i, 1], hi[i, 2] - lo[i, 2])
    size = max(np.median(extent), 1e-12)
    span = 0.0
    for d in range(3):
        span = max(span, hi[:, d].max() - lo[:, d].min())
    while True:
        if span / size < 2.0e6:  # (2e6)^3 < 2^63: cell keys fit in int64
            count = 0.0
            for i in range(t):
                c = 1.0
                for d in range(3):
                    c *= math.floor(hi[i, d] / size) - math.floor(lo[i, d] / size) + 1.0
                count += c
            if count <= grid_entries_per_triangle * t:
                return size
        size *= 2.0


@njit(cache=True)
def _frame_pairs(p, faces, grid_entries_per_triangle):
    """All intersecting pairs of one frame (fast path), and the pairs left undecided.

    Returns (pairs (K, 2) int64, depth (K,), undecided (U, 2) int64), pairs with a < b.
    """
    t = faces.shape[0]
    lo = np.empty((t, 3))
    hi = np.empty((t, 3))
    for i in range(t):
        for d in range(3):
            a, b, c = p[faces[i, 0], d], p[faces[i, 1], d], p[faces[i, 2], d]
            lo[i, d] = min(a, b, c)
            hi[i, d] = max(a, b, c)
    size = _cell_size(lo, hi, grid_entries_per_triangle)
    origin = np.empty(3, np.int64)
    dims = np.empty(3, np.int64)
    for d in range(3):
        origin[d] = math.floor(lo[:, d].min() / size)
        dims[d] = math.floor(hi[:, d].max() / size) - origin[d] + 1
    count = 0
    for i in range(t):
        c = 1
        for d in range(3):
            c *= math.floor(hi[i, d] / size) - math.floor(lo[i, d] / size) + 1
        count += c
    keys = np.empty(count, np.int64)
    owner = np.empty(count, np.int64)
    n = 0
    for i in range(t):
        c0 = np.empty(3, np.int64)
        c1 = np.empty(3, np.int64)
        for d in range(3):
            c0[d] = math.floor(lo[i, d] / size) - origin[d]
            c1[d] = math.floor(hi[i, d] / size) - origin[d]
        for x in range(c0[0], c1[0] + 1):
            for y in range(c0[1], c1[1] + 1):
                for z in range(c0[2], c1[2] + 1):
                    keys[n] = x + dims[0] * (y + dims[1] * z)
                    owner[n] = i
                    n += 1
    order = np.argsort(keys)
    u = np.empty((3, 3))
    v = np.empty((3, 3))
    axes = np.empty((17, 3))
    scale = np.empty(17)
    found = []
    undecided = []
    start = 0
    while start < count:
        key = keys[order[start]]
        end = start + 1
        while end < count and keys[order[end]] == key:
            end += 1
        for ii in range(start, end):
            a = owner[order[ii]]
            for jj in range(ii + 1, end):
                b = owner[order[jj]]
                overlap = True
                for d in range(3):
                    if lo[a, d] > hi[b, d] or lo[b, d] > hi[a, d]:
                        overlap = False
                if not overlap:
                    continue
                # Test the pair only in the cell holding the lower corner of the boxes' overlap.
                corner = (math.floor(max(lo[a, 0], lo[b, 0]) / size) - origin[0]) + dims[0] * (
                    (math.floor(max(lo[a, 1], lo[b, 1]) / size) - origin[1])
                    + dims[1] * (math.floor(max(lo[a, 2], lo[b, 2]) / size) - origin[2])
                )
                if corner != key:
                    continue
                shared = False
                for k in range(3):
                    for m in range(3):
                        if faces[a, k] == faces[b, m]:
                            shared = True
                if shared:
                    continue
                state, depth = _classify_pair(p, faces[a], faces[b], u, v, axes, scale)
                lo_i, hi_i = min(a, b), max(a, b)
                if state == 1:
                    found.append((lo_i, hi_i, depth))
                elif state == -1:
                    undecided.append((lo_i, hi_i))
        start = end
    pairs = np.empty((len(found), 2), np.int64)
    depths = np.empty(len(found))
    for k in range(len(found)):
        pairs[k, 0], pairs[k, 1], depths[k] = found[k]
    rest = np.empty((len(undecided), 2), np.int64)
    for k in range(len(undecided)):
        rest[k, 0], rest[k, 1] = undecided[k]
    return pairs, depths, rest


@njit(cache=True)
def _pair_depths(p, faces, pairs):
    """Float depth (as in `_classify_pair`) of given pairs (for pairs decided exactly)."""
    u = np.empty((3, 3))
    v = np.empty((3, 3))
    axes = np.empty((17, 3))
    scale = np.empty(17)
    out = np.zeros(pairs.shape[0])
    for k in range(pairs.shape[0]):
        _, out[k] = _classify_pair(p, faces[pairs[k, 0]], faces[pairs[k, 1]], u, v, axes, scale)
    return out


# --------------------------------------------------------------------------------------------
# Exact decision (Python integers).


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _exact_triangles_intersect(tri_a: np.ndarray, tri_b: np.ndarray) -> bool:
    """Exact closed-triangle intersection by the separating axis test in integer arithmetic.

    Every float64 is m * 2^e; multiplying all 18 coordinates by a common power of two makes them
    integers without rounding, and the test is invariant under that scaling.
    """
    ratios = [float(x).as_integer_ratio() for x in np.concatenate([tri_a.ravel(), tri_b.ravel()])]
    denominator = max(d for _, d in ratios)
    ints = [n * (denominator // d) for n, d in ratios]
    a = [tuple(ints[3 * k : 3 * k + 3]) for k in range(3)]
    b = [tuple(ints[9 + 3 * k : 9 + 3 * k + 3]) for k in range(3)]
    ea = [_sub(a[(k + 1) % 3], a[k]) for k in range(3)]
    eb = [_sub(b[(k + 1) % 3], b[k]) for k in range(3)]
    na, nb = _cross(ea[0], ea[1]), _cross(eb[0], eb[1])
    axes = [na, nb] + [_cross(na, e) for e in ea] + [_cross(nb, e) for e in eb]
    axes += [_cross(e, f) for e in ea for f in eb]
    if na == (0, 0, 0) or nb == (0, 0, 0):
        # Zero-area triangle: add its edges and the in-plane normals of edge pairs (conservative).
        axes += ea + eb
        for e in ea:
            for f in eb:
                m = _cross(e, f)
                axes += [_cross(m, e), _cross(m, f)]
    for axis in axes:
        if axis == (0, 0, 0):
            continue
        pa = [_dot(x, axis) for x in a]
        pb = [_dot(x, axis) for x in b]
        if max(pa) < min(pb) or max(pb) < min(pa):
            return False
    return True


def triangles_intersect(tri_a: np.ndarray, tri_b: np.ndarray) -> bool:
    """Whether two closed triangles (3, 3) [m] have a point in common (touching counts).

    Exact for the given float coordinates; the caller decides whether shared vertices matter
    (here they are just coordinates).
    """
    p = np.ascontiguousarray(np.concatenate([tri_a, tri_b]), np.float64).reshape(6, 3)
    if not np.isfinite(p).all():
        raise ValueError("triangle coordinates must be finite")
    ta, tb = np.arange(3, dtype=np.int64), np.arange(3, 6, dtype=np.int64)
    state, _ = _classify_pair(p, ta, tb, np.empty((3, 3)), np.empty((3, 3)), np.empty((17, 3)), np.empty(17))
    if state >= 0:
        return bool(state)
    return _exact_triangles_intersect(p[:3], p[3:])


def intersecting_pairs(positions: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All intersecting pairs of a mesh's triangles that share no vertex.

    Args:
        positions: vertex positions [m], shape (V, 3), finite.
        faces: triangles, shape (T, 3), integer.

    Returns:
        (pairs, depth): pairs (K, 2) int64 of triangle indices (a < b), deepest first, and their
        depths [m] (see the module docstring).
    """
    p = np.ascontiguousarray(positions, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    if len(f) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    pairs, depth, undecided = _frame_pairs(p, f, GRID_ENTRIES_PER_TRIANGLE)
    exact = [(a, b) for a, b in undecided.tolist() if _exact_triangles_intersect(p[f[a]], p[f[b]])]
    if exact:
        extra = np.asarray(exact, np.int64)
        pairs = np.concatenate([pairs, extra])
        depth = np.concatenate([depth, _pair_depths(p, f, extra)])
    order = np.lexsort((pairs[:, 1], pairs[:, 0], -depth)) if len(pairs) else np.zeros(0, np.int64)
    return pairs[order], depth[order]


# --------------------------------------------------------------------------------------------
# Colliders, evaluated analytically here (independent of clothsim.colliders).


@njit(cache=True)
def _closest_point_distance(px, py, pz, p, a, b, c) -> float:
    """Distance from point (px, py, pz) to triangle (a, b, c) of p (Ericson 2004, 5.1.5)."""
    abx, aby, abz = p[b, 0] - p[a, 0], p[b, 1] - p[a, 1], p[b, 2] - p[a, 2]
    acx, acy, acz = p[c, 0] - p[a, 0], p[c, 1] - p[a, 1], p[c, 2] - p[a, 2]
    apx, apy, apz = px - p[a, 0], py - p[a, 1], pz - p[a, 2]
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = p[a, 0], p[a, 1], p[a, 2]
    else:
        bpx, bpy, bpz = px - p[b, 0], py - p[b, 1], pz - p[b, 2]
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - p[c, 0], py - p[c, 1], pz - p[c, 2]
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = p[b, 0], p[b, 1], p[b, 2]
        elif d6 >= 0.0 and d5 <= d6:
            qx, qy, qz = p[c, 0], p[c, 1], p[c, 2]
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            s = d1 / (d1 - d3)
            qx, qy, qz = p[a, 0] + s * abx, p[a, 1] + s * aby, p[a, 2] + s * abz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            s = d2 / (d2 - d6)
            qx, qy, qz = p[a, 0] + s * acx, p[a, 1] + s * acy, p[a, 2] + s * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            qx = p[b, 0] + s * (p[c, 0] - p[b, 0])
            qy = p[b, 1] + s * (p[c, 1] - p[b, 1])
            qz = p[b, 2] + s * (p[c, 2] - p[b, 2])
        else:
            denom = va + vb + vc
            if denom == 0.0:  # degenerate triangle: its vertices are the candidates
                return min(
                    math.sqrt(apx * apx + apy * apy + apz * apz),
                    math.sqrt(bpx * bpx + bpy * bpy + bpz * bpz),
                    math.sqrt(cpx * cpx + cpy * cpy + cpz * cpz),
                )
            v = vb / denom
            w = vc / denom
            qx = p[a, 0] + v * abx + w * acx
            qy = p[a, 1] + v * aby + w * acy
            qz = p[a, 2] + v * abz + w * acz
    dx, dy, dz = px - qx, py - qy, pz - qz
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
def _sphere_distance(p, faces, cx, cy, cz, radius) -> float:
    """Smallest signed distance [m] of the cloth surface to a sphere (negative inside)."""
    best = np.inf
    for t in range(faces.shape[0]):
        best = min(best, _closest_point_distance(cx, cy, cz, p, faces[t, 0], faces[t, 1], faces[t, 2]))
    return best - radius


@njit(cache=True)
def _plane_distance(p, origin, normal) -> float:
    """Smallest signed distance [m] of the vertices to a plane (negative behind it)."""
    best = np.inf
    for i in range(p.shape[0]):
        d = 0.0
        for k in range(3):
            d += (p[i, k] - origin[k]) * normal[k]
        best = min(best, d)
    return best


@njit(cache=True)
def _box_distance(p, origin, rotation, half) -> float:
    """Smallest signed distance [m] of the vertices to an oriented box (rotation: box axes as
    columns; half: half edge lengths): the box's exact signed distance function."""
    best = np.inf
    for i in range(p.shape[0]):
        outside = 0.0
        inside = -np.inf
        for k in range(3):
            local = 0.0
            for m in range(3):
                local += rotation[m, k] * (p[i, m] - origin[m])
            q = abs(local) - half[k]
            outside += max(q, 0.0) ** 2
            inside = max(inside, q)
        best = min(best, math.sqrt(outside) + min(inside, 0.0))
    return best


@njit(cache=True)
def _round_distance(p, origin, axis, half_length, radius, capped) -> float:
    """Smallest signed distance [m] of the vertices to a capsule (capped = False: the points within
    radius of the axis segment) or a flat-capped cylinder (capped = True)."""
    best = np.inf
    for i in range(p.shape[0]):
        along = 0.0
        for k in range(3):
            along += (p[i, k] - origin[k]) * axis[k]
        r2 = 0.0
        for k in range(3):
            x = p[i, k] - origin[k] - along * axis[k]
            r2 += x * x
        radial = math.sqrt(r2)
        if capped:
            dr, da = radial - radius, abs(along) - half_length
            d = math.sqrt(max(dr, 0.0) ** 2 + max(da, 0.0) ** 2) + min(max(dr, da), 0.0)
        else:
            da = max(abs(along) - half_length, 0.0)
            d = math.sqrt(r2 + da * da) - radius
        best = min(best, d)
    return best


def _rotation_matrix(rotvec) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis times angle [rad]), Rodrigues' formula."""
    v = np.asarray(rotvec, np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-15:
        return np.eye(3)
    k = v / angle
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * cross + (1.0 - math.cos(angle)) * cross @ cross


def _rotation_vector(r: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (angle in [0, pi])."""
    angle = math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(r) - 1.0))))
    if angle < 1e-12:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if math.pi - angle < 1e-6:  # half a turn: the axis is the eigenvector of eigenvalue 1
        vals, vecs = np.linalg.eigh(0.5 * (r + r.T))
        return angle * vecs[:, int(np.argmax(vals))]
    return angle * w / (2.0 * math.sin(angle))


def _pose(spec, origin, t: float) -> tuple[np.ndarray, np.ndarray]:
    """A collider's (origin [m], rotation matrix) at time t [s], from its scene keys: keyframes
    (position linear, rotation along the shorter arc between keyframes, held before the first and
    after the last) or constant velocity and angular velocity (world axes) from its t = 0 pose."""
    keyframes = getattr(spec, "keyframes", ())
    if keyframes:
        times = [k.time for k in keyframes]
        if t <= times[0] or len(keyframes) == 1:
            k0, k1, u = keyframes[0], keyframes[0], 0.0
        elif t >= times[-1]:
            k0, k1, u = keyframes[-1], keyframes[-1], 0.0
        else:
            j = int(np.searchsorted(times, t, side="right")) - 1
            k0, k1 = keyframes[j], keyframes[j + 1]
            u = (t - k0.time) / (k1.time - k0.time)
        r0, r1 = _rotation_matrix(k0.rotation), _rotation_matrix(k1.rotation)
        rotation = r0 @ _rotation_matrix(u * _rotation_vector(r0.T @ r1))
        position = (1.0 - u) * np.asarray(k0.position, float) + u * np.asarray(k1.position, float)
        return position, rotation
    rotation = _rotation_matrix(getattr(spec, "rotation", (0.0, 0.0, 0.0)))
    spin = _rotation_matrix(t * np.asarray(getattr(spec, "angular_velocity", (0.0, 0.0, 0.0)), float))
    velocity = np.asarray(getattr(spec, "velocity", (0.0, 0.0, 0.0)), float)
    return np.asarray(origin, float) + velocity * t, spin @ rotation


def _collider_distances(p: np.ndarray, faces: np.ndarray, colliders: list, t: float = 0.0) -> np.ndarray:
    """Smallest signed distance [m] of the cloth to each collider's surface (its shape grown by its
    own thickness) at time t [s]."""
    out = np.empty(len(colliders))
    for k, (shape, spec) in enumerate(colliders):
        origin = spec.point if shape == "plane" else spec.center
        position, rotation = _pose(spec, origin, t)
        if shape == "sphere":
            d = _sphere_distance(p, faces, *position, float(spec.radius))
        elif shape == "plane":
            normal = rotation @ np.asarray(spec.normal, float)
            d = _plane_distance(p, position, normal / np.linalg.norm(normal))
        elif shape == "box":
            d = _box_distance(p, position, rotation, 0.5 * np.asarray(spec.size, float))
        else:
            axis = rotation @ np.asarray(spec.axis, float)
            half = 0.5 * float(spec.length if shape == "capsule" else spec.height)
            d = _round_distance(
                p, position, axis / np.linalg.norm(axis), half, float(spec.radius), shape == "cylinder"
            )
        out[k] = d - float(getattr(spec, "thickness", 0.0))
    return out


_CHECKED_SHAPES = ("sphere", "plane", "box", "capsule", "cylinder")


def _collider_table(scene) -> tuple[list, list[str], list[str]]:
    """(checked colliders as (shape, spec), their labels, labels of colliders not checked)."""
    checked, labels, unchecked = [], [], []
    for k, spec in enumerate(scene.colliders):
        shape = getattr(spec, "shape", type(spec).__name__)
        label = f"#{k + 1} {shape}"
        if shape in _CHECKED_SHAPES:
            checked.append((shape, spec))
            labels.append(label)
        else:
            unchecked.append(label)
    return checked, labels, unchecked


# --------------------------------------------------------------------------------------------
# Reports.


@dataclass
class FrameCheck:
    """The check of one frame.

    Attributes:
        pairs: intersecting triangle pairs (K, 2) int64, deepest first.
        depth: their depths [m], shape (K,).
        collider_distance: smallest signed distance [m] of the cloth to each checked collider, (C,).
        finite: False when a position is NaN or infinite (nothing else is checked then).
    """

    pairs: np.ndarray
    depth: np.ndarray
    collider_distance: np.ndarray
    finite: bool = True


def check_frame(
    positions: np.ndarray, faces: np.ndarray, colliders: list | None = None, time: float = 0.0
) -> FrameCheck:
    """Check one frame at `time` [s]: intersecting triangle pairs and distances to colliders given
    as (shape, spec) pairs (see `_collider_table`)."""
    p = np.ascontiguousarray(positions, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    colliders = colliders or []
    if not np.isfinite(p).all():
        return FrameCheck(np.zeros((0, 2), np.int64), np.zeros(0), np.full(len(colliders), np.nan), False)
    pairs, depth = intersecting_pairs(p, f)
    return FrameCheck(pairs, depth, _collider_distances(p, f, colliders, time))


@dataclass
class CheckReport:
    """What `check_result` found, frame by frame.

    Attributes:
        directory: the result checked.
        times: frame times [s], shape (F,).
        pair_count: intersecting triangle pairs per frame, shape (F,), int64.
        worst_pairs: per frame, up to WORST_PAIRS_REPORTED (triangle a, triangle b, depth [m]).
        penetration: deepest surface penetration [m] of the cloth into any collider, per frame (F,).
        thickness_violation: largest max(0, thickness - d) [m] over colliders, per frame (F,).
        penetration_collider: label of the collider of `penetration` per frame ("" when none).
        finite: per frame, whether every position is finite (F,), bool.
        thickness: the cloth's collision thickness [m].
        tolerance: surface penetration [m] above which a frame fails.
        colliders: labels of the colliders checked.
        unchecked_colliders: labels of colliders of shapes this checker does not know.
    """

    directory: Path
    times: np.ndarray
    pair_count: np.ndarray
    worst_pairs: list[list[tuple[int, int, float]]]
    penetration: np.ndarray
    thickness_violation: np.ndarray
    penetration_collider: list[str]
    finite: np.ndarray
    thickness: float
    tolerance: float
    colliders: list[str] = field(default_factory=list)
    unchecked_colliders: list[str] = field(default_factory=list)

    @property
    def frame_count(self) -> int:
        return len(self.times)

    def frame_ok(self, frame: int) -> bool:
        return bool(
            self.finite[frame]
            and self.pair_count[frame] == 0
            and not self.penetration[frame] > self.tolerance
        )

    @property
    def failed_frames(self) -> list[int]:
        return [f for f in range(self.frame_count) if not self.frame_ok(f)]

    @property
    def ok(self) -> bool:
        """True when no frame has an intersecting pair, a penetration above tolerance or a NaN."""
        return not self.failed_frames

    def frame_line(self, frame: int) -> str:
        """One line describing a frame."""
        head = f"frame {frame:4d}  t = {self.times[frame]:7.3f} s: "
        if not self.finite[frame]:
            return head + "positions are not finite (NaN or infinite)"
        n = int(self.pair_count[frame])
        text = f"{n} intersecting triangle pair{'s' if n != 1 else ''}"
        if n:
            a, b, depth = self.worst_pairs[frame][0]
            text += f" (deepest: triangles {a} and {b}, {depth * 1e3:.3f} mm)"
        if self.colliders:
            text += f"; collider penetration {self.penetration[frame] * 1e3:.3f} mm"
            if self.penetration_collider[frame]:
                text += f" ({self.penetration_collider[frame]})"
            text += f", thickness violation {self.thickness_violation[frame] * 1e3:.3f} mm"
        return head + text + ("" if self.frame_ok(frame) else "  FAIL")

    def summary(self) -> str:
        """A short paragraph: frames checked, what failed and the worst values."""
        failed = self.failed_frames
        lines = [
            f"{self.directory}: {self.frame_count} frames checked, "
            f"{int(self.pair_count.sum())} intersecting triangle pairs in "
            f"{int(np.count_nonzero(self.pair_count))} frames"
        ]
        if self.colliders:
            worst = float(self.penetration.max(initial=0.0))
            lines.append(
                f"deepest collider penetration {worst * 1e3:.3f} mm (tolerance "
                f"{self.tolerance * 1e3:.3f} mm), largest thickness violation "
                f"{float(self.thickness_violation.max(initial=0.0)) * 1e3:.3f} mm of "
                f"{self.thickness * 1e3:.3f} mm"
            )
        if self.unchecked_colliders:
            lines.append("not checked (unknown shape): " + ", ".join(self.unchecked_colliders))
        if not self.finite.all():
            lines.append(f"{int((~self.finite).sum())} frames with non-finite positions")
        lines.append("FAIL: " + f"{len(failed)} frames fail" if failed else "OK: no intersections")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Plain data (for --json)."""
        return {
            "directory": str(self.directory),
            "ok": self.ok,
            "thickness": self.thickness,
            "tolerance": self.tolerance,
            "colliders": self.colliders,
            "unchecked_colliders": self.unchecked_colliders,
            "frames": [
                {
                    "frame": f,
                    "time": float(self.times[f]),
                    "finite": bool(self.finite[f]),
                    "intersecting_pairs": int(self.pair_count[f]),
                    "worst_pairs": [[a, b, d] for a, b, d in self.worst_pairs[f]],
                    "penetration": float(self.penetration[f]),
                    "penetration_collider": self.penetration_collider[f],
                    "thickness_violation": float(self.thickness_violation[f]),
                    "ok": self.frame_ok(f),
                }
                for f in range(self.frame_count)
            ],
        }


def _result_scene(result):
    """The result's scene; when its files (a cloth or collider mesh given by a relative path) cannot
    be found from here, the parts the check needs: the cloth's material and the analytic colliders
    (mesh colliders are then reported as not checked)."""
    from dataclasses import fields

    from clothsim.materials import Material
    from clothsim.scene import Scene, SceneError

    try:
        return result.scene
    except SceneError:
        data = result.header["scene"]
        material = {f.name for f in fields(Material)}
        cloth = data.get("cloth", {})
        if isinstance(cloth, list):  # several cloths share one material; the first one tells it
            cloth = cloth[0] if cloth else {}
        cloth = {k: v for k, v in cloth.items() if k in material or k == "material"}
        colliders = [c for c in data.get("colliders", []) if c.get("shape") != "mesh"]
        stripped = {"cloth": cloth, "colliders": colliders}
        scene = Scene.from_dict(stripped, source=str(result.directory))
        missing = len(data.get("colliders", [])) - len(colliders)
        return _SceneView(scene.cloth, scene.colliders + (_Unchecked(),) * missing)


@dataclass(frozen=True)
class _Unchecked:
    shape: str = "mesh"


@dataclass(frozen=True)
class _SceneView:
    cloth: object
    colliders: tuple


def check_result(directory: str | Path, *, tolerance: float = PENETRATION_TOLERANCE) -> CheckReport:
    """Check every frame of a result directory.

    Raises:
        clothsim.ResultError: the directory is not a readable result.
    """
    from clothsim.results import load_result

    result = load_result(directory)
    scene = _result_scene(result)
    thickness = float(scene.cloth.resolved_material().thickness)
    colliders, labels, unchecked = _collider_table(scene)
    faces = np.ascontiguousarray(result.faces, np.int64)
    frames = result.frame_count
    pair_count = np.zeros(frames, np.int64)
    penetration = np.zeros(frames)
    violation = np.zeros(frames)
    finite = np.ones(frames, bool)
    worst, which = [], []
    for f in range(frames):
        fc = check_frame(result.positions[f], faces, colliders, float(result.times[f]))
        finite[f] = fc.finite
        pair_count[f] = len(fc.pairs)
        worst.append(
            [
                (int(a), int(b), float(d))
                for (a, b), d in zip(fc.pairs[:WORST_PAIRS_REPORTED], fc.depth, strict=False)
            ]
        )
        label = ""
        if len(colliders) and fc.finite:
            k = int(np.argmin(fc.collider_distance))
            d = float(fc.collider_distance[k])
            penetration[f] = max(0.0, -d)
            violation[f] = max(0.0, thickness - d)
            label = labels[k] if d < 0.0 else ""
        which.append(label)
    return CheckReport(
        directory=Path(directory),
        times=np.asarray(result.times, np.float64).copy(),
        pair_count=pair_count,
        worst_pairs=worst,
        penetration=penetration,
        thickness_violation=violation,
        penetration_collider=which,
        finite=finite,
        thickness=thickness,
        tolerance=tolerance,
        colliders=labels,
        unchecked_colliders=unchecked,
    )


# --------------------------------------------------------------------------------------------
# Command line.


def add_check_command(subparsers) -> argparse.ArgumentParser:
    """Register `clothsim check DIR` on an argparse subparsers object; `func` returns the exit
    status (0 clean, 1 intersections or penetrations found, 2 bad input)."""
    parser = subparsers.add_parser(
        "check",
        help="check a result for cloth self-intersections and collider penetration",
        description=(
            "Report, per frame, the pairs of the cloth's triangles that intersect (exact tests; "
            "triangles that share a vertex are excluded) and the deepest penetration of the "
            "cloth into any collider. Exit status: 0 clean, 1 problems found, 2 bad input."
        ),
    )
    parser.add_argument("directory", metavar="DIR", help="a result directory written by `clothsim run`")
    parser.add_argument(
        "--all-frames", action="store_true", help="print a line for every frame, not only failing ones"
    )
    parser.add_argument(
        "--tolerance",
        type=float,
        default=PENETRATION_TOLERANCE,
        metavar="M",
        help=f"collider surface penetration [m] that fails a frame (default {PENETRATION_TOLERANCE:g})",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the full report as JSON to FILE")
    parser.set_defaults(func=run_check_command)
    return parser


def run_check_command(args: argparse.Namespace) -> int:
    """The `check` subcommand: print the report, return the exit status."""
    from clothsim.results import ResultError
    from clothsim.scene import SceneError

    directory = Path(args.directory)
    if not directory.is_dir():
        print(f"clothsim check: {directory}: no such directory", file=sys.stderr)
        return 2
    if not (args.tolerance >= 0.0 and math.isfinite(args.tolerance)):
        print(f"clothsim check: --tolerance {args.tolerance!r}: must be a number >= 0", file=sys.stderr)
        return 2
    try:
        report = check_result(directory, tolerance=args.tolerance)
    except (ResultError, SceneError, OSError, ValueError) as exc:
        print(f"clothsim check: {exc}", file=sys.stderr)
        return 2
    for f in range(report.frame_count):
        if args.all_frames or not report.frame_ok(f):
            print(report.frame_line(f))
    print(report.summary())
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(report.to_dict(), indent=2), encoding="utf-8")
        except OSError as exc:
            print(f"clothsim check: cannot write {args.json}: {exc}", file=sys.stderr)
            return 2
    return 0 if report.ok else 1
