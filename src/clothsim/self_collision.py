"""Self-collision of a cloth: vertex-triangle and edge-edge contact within the cloth's thickness.

A substep calls two stages, both compiled and deterministic (serial but for the search of a list
rebuild, see Broad phase):

1. `solve_self_contacts`, after the solver's constraint (or force) stage and before collider
   contacts: every vertex-triangle and edge-edge pair closer than `thickness` is pushed apart to
   `thickness` along the contact normal (a position-based inequality constraint, Gauss-Seidel over
   the pairs; Mueller, Heidelberger, Hennix & Ratcliff 2007, "Position based dynamics", section 4.4,
   and Bridson, Fedkiw & Anderson 2002, "Robust treatment of collisions, contact and friction for
   cloth animation", section 7.1, for the pair types), with Coulomb friction in position form
   (the same law as collider contact in `clothsim.contact`: the relative tangential displacement
   of the substep is removed while it is below mu times the normal correction). Which side a vertex
   belongs on is taken from the substep's start positions, which are free of intersections, so a
   vertex that has crossed a triangle during the substep is pushed back, not through.
2. `prevent_self_crossing`, after collider contacts (the last change to positions in a substep):
   continuous collision detection of every vertex-triangle and edge-edge pair along the straight
   path from the start to the end positions of the substep, by additive CCD (Li, Kaufman & Jiang
   2021, "Codimensional incremental potential contact", section 5: step forward in time by the
   current distance over a bound on the relative speed, so no contact closer than a gap is missed,
   whatever the motion, with no polynomial roots and no degenerate cases). The vertices of a pair
   that would come closer than the gap stop short on their paths, before the time up to which
   the pair is certainly apart (a failsafe in the spirit of Bridson's impact zones, but without
   rigid motion: a vertex only ever shortens its own straight step, so the start state, which is
   intersection-free, bounds what can happen); the pairs of every vertex so stopped are tested
   again until none is left, and after `FAILSAFE_MAX_PASSES` passes every free vertex stays at its
   start. A vertex stopped short falls behind the cloth's mean motion and may leave the skin within
   which the pair lists hold all its pairs (see Broad phase): then the lists are rebuilt for the
   paths as they now are and the failsafe runs again (`FAILSAFE_REBUILDS`). Pinned (kinematic)
   vertices are never moved. A shortened step ends on the chord between two points outside the
   colliders, which can dip into a curved collider's offset surface (by the chord's sagitta, tens
   of micrometres on the lecture's sphere): every vertex the failsafe moves is projected back out
   of the colliders (`clothsim.contact.resolve_contact`, without friction), and as that bends its
   path, its pairs are tested again like those of a shortened vertex. So no vertex ends a substep
   inside a collider, whichever stage moved it last (where a moving collider sweeps a vertex
   against the cloth, the collider wins).

Broad phase (Ten Minute Physics, "Spatial hashing", with boxes instead of points): the boxes of all
vertices, edges and triangles are padded by half the thickness plus a per-vertex half-skin. Only
the triangles' boxes are counting-sorted into a hashed grid: every vertex and every edge is owned
by one triangle that holds it, whose box holds the item's box, so two items whose boxes overlap
have owners whose boxes overlap. Within each bucket, the pairs of triangles whose boxes overlap and
that share no vertex are taken, each pair in the one bucket that holds the lower corner of the
boxes' overlap; they are first tested along the axis through their centroids (`_triangles_apart`),
and then the vertices each owns are tested against the other triangle and the edges each owns
against the other's edges (their boxes, then a separating axis through their centres,
`_axis_apart`, then the exact distance); pairs closer than thickness plus both half-skins are
listed. The item pairs of triangles that share a vertex (the cloth's own neighbours, most of what
the grid finds in a smooth sheet, of which few are ever within reach) are fixed by the mesh and
kept in lists of their own (`neighbour_pairs`), each with a lower bound on its distance at the last
rebuild: a rebuild lowers the bound by how far the pair's vertices have moved since, relative to
the mean motion, and tests only the pairs whose bound is then within reach (the axis, then the
exact distance, which become the new bound). The cost is linear in the number of primitives, and
the buckets and the neighbour lists are searched in parallel, in chunks whose lists are joined in
a fixed order (the same lists on any number of threads). The lists are reused over
substeps while no vertex has moved more than its half-skin relative to the cloth's mean motion
since they were built (a pair's distance is invariant under a common translation and changes by at
most the two sides' relative displacements, so every pair that can come within `thickness` is
listed); the half-skin of a vertex grows with its motion, so fast motion rebuilds the lists with a
longer reach instead of being capped, and its build position leads the middle of the substep's
path along its step (`SKIN_LEAD`), so that a vertex keeping its motion passes through its skin
rather than starting from its middle. When only a few vertices have left their skins, the lists are
refreshed instead (`_refresh_lists`): those vertices get new build positions and half-skins, and
their pairs are dropped and searched anew in the last rebuild's grid; the other pairs keep theirs,
so the lists again hold every pair within reach. On the lecture's scene at 64 x 64 this replaced
half of the rebuilds (430 -> 211) by refreshes, each a few per cent of a rebuild's cost.

Pair lists live in preallocated buffers; when a rebuild needs more room the stage sets a flag, and
`SelfCollision.needs_retry` grows the buffers so that the solver repeats the substep from the same
input state, with the lists rebuilt at its start (a run that grows its buffers is as deterministic
as any other). A refresh that would overflow them rebuilds instead.

Pairs that are closer than `thickness` in the cloth's rest shape (neighbours on a fine mesh) get no
proximity response, which would fight the cloth's own elasticity; they still get continuous
detection.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from clothsim.colliders import P_THICKNESS, ColliderSet, build_colliders
from clothsim.constraints import cross3, dot3, sub3
from clothsim.contact import resolve_contact
from clothsim.mesh_collider import query_stack

__all__ = [
    "SelfCollision",
    "SelfCollisionArrays",
    "solve_self_contacts",
    "prevent_self_crossing",
    "point_triangle_closest",
    "segment_segment_closest",
    "cloth_edges",
    "owned_items",
    "neighbour_pairs",
    "pair_buffers",
    "SELF_CONTACT_ITERATIONS",
    "SKIN_MIN_FACTOR",
    "SKIN_COARSE_FACTOR",
    "SKIN_FINE_FACTOR",
    "SKIN_GAP_FRACTION",
    "skin_floor",
    "SKIN_GROWTH",
    "SKIN_LEAD",
    "SKIN_LEAD_REACH",
    "CCD_GAP_FACTOR",
    "CCD_SEPARATION",
    "CCD_MAX_ITERATIONS",
    "FAILSAFE_MAX_PASSES",
    "FAILSAFE_REBUILDS",
    "REFRESH_MAX_VERTICES",
    "REFRESH_MOVED_FRACTION",
    "REFRESH_ROUNDS",
    "ACTIVATE_PARALLEL_MIN",
    "FAILSAFE_PARALLEL_MIN",
]

SELF_CONTACT_ITERATIONS = 2
"""Gauss-Seidel passes over the self-contact pairs per substep (before the friction pass). One
pass saves no time: the lecture at 64 x 64 took 1.049 of the time with one (`compare_builds.py`,
frames 2-60, two threads; 132 list rebuilds against 129)."""

SKIN_MIN_FACTOR = 0.25
"""Smallest skin (twice the half-skin) of a vertex, in multiples of the thickness, where it keeps
the reach short of the mesh's rest gap (`skin_floor`) ..."""

SKIN_COARSE_FACTOR = 1.5
"""... raised up to this many where the mesh leaves room for it ..."""

SKIN_FINE_FACTOR = 1.0
"""... and this many on a mesh so fine that even the smallest skin's reach spans the gap: every
rest neighbour is listed whatever the skin, and a longer one rebuilds less often."""

SKIN_GAP_FRACTION = 0.9
"""`skin_floor` keeps the reach (thickness plus two half-skins) below this fraction of the rest
distance between the nearest primitives that share no vertex. 0.95 (a half-skin of 0.645 mm
instead of 0.505 on the lecture at 128 x 128) took its frames 2-40 17.2-17.7 s against
17.1-19.0 (360 rebuilds against 373): at rest there it is the moving vertices' grown skins that
run out, not the floor."""

SKIN_GROWTH = 4.0
"""A vertex's half-skin, in multiples of its displacement (relative to the cloth's mean motion)
from the middle of the substep in which the lists are built: with the build position led ahead
(SKIN_LEAD), they stay valid for about (1 + SKIN_LEAD_REACH) SKIN_GROWTH / 2 - 1 more substeps of
the same motion (2.5; without the lead, (SKIN_GROWTH - 1) / 2). A shorter growth rebuilds more
often, a longer one lists more pairs at every rebuild: measured on the lecture at 64 x 64 against 4
(`compare_builds.py`, frames 2-60, two threads), before the lead: 3 took 1.15x the time (287
rebuilds against 210), 5 took 1.06x (205) and 6 took 1.07x (183); growing by 6 only at the
rebuilds that more than REFRESH_MAX_VERTICES vertices out of their skins call for (the impact,
where most of the cloth moves against its mean) took 1.05x (188). With the lead, 5 took 1.036x
(121 rebuilds against 129; the pile 1.00x, 224 both). The larger lists cost more in the substeps
that use them (at frame 12, 10 of the 73 thousand listed pairs are active, at 4.3 mm in a 4 mm
cloth) than the rebuilds they save.

A growth adapted at every rebuild (counts only: a rebuild's work, its grid entries and neighbour
pairs at two listed pairs each, over the substeps the old lists lasted, against the listed pairs;
times or over 1.5 where one was more than twice the other, between 4 and 16) took the lecture at
128 x 128 1.076x the time over frames 2-40 (214 rebuilds against 373) and 0.90 over frames 27-40
(`compare_builds.py`): the lists of the free fall are empty, so the impact's first rebuilds raised
the growth to 13.5 and listed 0.96 million pairs; at rest it stayed there, listing every rest
neighbour of the moving vertices (0.3 million pairs against 11 thousand).

Deviations from a smooth displacement field instead of the mean motion (a quadratic B-spline on a
10 cm grid, fitted to the vertices' displacements; each deviation raised by the field's Lipschitz
and Hessian bounds, which keeps the lists valid) were half as large on the lecture's impact at
64 x 64, but so were the skins grown from the steps against the field: emulated on the positions
of frames 8-24, the lists were rebuilt 146-151 times against 73-98 from the mean (growth 4-8);
with trilinear interpolation and its Lipschitz bound alone, 233 against 98 (140 on a 20 cm grid)."""

SKIN_LEAD = 4.0
"""A rebuild, and a refresh, put each vertex's build position up to this many of its steps of the
substep (relative to the cloth's mean step) ahead of the middle of the substep's path ..."""

SKIN_LEAD_REACH = 0.75
"""... but no farther than keeps the path's start within this fraction of the vertex's half-skin.
A vertex that keeps its motion then passes through the middle of its skin instead of starting
there: one whose half-skin is SKIN_GROWTH 4 half steps leads by one step and keeps within its
skin for three substeps instead of two (its deviation is 1.5 steps at the start of the substep,
0.5 at the end, and the half-skin 2 steps), one whose motion is slow against the smallest skin
leads by SKIN_LEAD steps. Any build positions will do for the lists (a pair's distance changes by
at most its vertices' motions relative to them); these only make them last longer. Measured
(`compare_builds.py`, two threads) against building at the middle of the path: the lecture at
64 x 64, frames 2-60, 0.885-0.888 of the time (129 rebuilds against 210; a lead of one step for
every vertex: 0.93-0.96, 157; SKIN_LEAD 2 and 8: 0.95, 140 and 130); the pile's first 30 frames
0.862 (224 against 356). A longer reach leaves the vertex less room when its motion changes, and a
shorter one leads it less: against 0.75, 0.9 took 1.016x the time on the lecture (141 rebuilds)
and 1.077x on the pile (260), 0.6 took 1.08x and 1.10x."""

CCD_GAP_FACTOR = 0.1
"""Continuous detection reports a pair that comes closer than this times the thickness ..."""

CCD_SEPARATION = 0.1
"""... or closer than this fraction of its distance at the start of the substep, whichever is
smaller (so pairs already closer than the gap may not close in further either)."""

CCD_MAX_ITERATIONS = 64
"""Additive CCD steps per pair; a pair not decided within them counts as colliding (conservative)."""

FAILSAFE_MAX_PASSES = 32
"""Passes of the failsafe before every free vertex goes back to its start position."""

FAILSAFE_REBUILDS = 4
"""Updates of the lists in one substep for vertices that the failsafe stopped out of their skins,
before every free vertex goes back to its start position."""

REFRESH_MAX_VERTICES = 64
"""When at most this many vertices have left their skins, only their pairs are searched anew
(`_refresh_lists`); more rebuild the lists. On the lecture at 64 x 64 at rest (frames 31-50) 77 %
of the substeps refresh, about 16 vertices at the median, in about 70 + 85 per round + 12 us per
vertex (serial: finding the vertices out, dropping their pairs and the deviations after each
round; then the near triangles, about 5.5 us a vertex, gathering their items, 2.7, and testing
them, 5.5).

Searching the vertices of a refresh of 8 or more in four parallel chunks, packed in order (the
same lists bit for bit), took the rest 0.967-0.986 of the time, the impact (frames 8-20) 0.996
and the pile 1.005 (`compare_builds.py`, two threads): too little of a refresh is shared.
1024 (where a rebuild of the lecture at 128 x 128 costs about as much as refreshing 2000
vertices) took its frames 2-40 18.9 s against 17.1-19.0 (344 rebuilds against 373, ten times the
vertices refreshed): at rest there about 4000 of the 16 thousand vertices move 0.2 mm or more a
substep, and refreshing them one at a time costs what the rebuilds cost. Nor would a partial
rebuild pay there (a new grid, but only the pairs of the vertices out of their skins, or beyond
half of them, searched anew): at each rebuild over frames 26-30 a median 4150 of the 16.4
thousand vertices were out of their skins (of 0.71 mm at their median, with deviations of
0.89 mm), and 7830 beyond half of them."""

REFRESH_MOVED_FRACTION = 0.25
"""The lists are rebuilt, not refreshed, when a refresh would leave more than this fraction of the
triangles (at least 64) away from the boxes the grid holds them by: every refresh's search tests
each of those triangles."""

ACTIVATE_PARALLEL_MIN = 2048
"""With fewer listed pairs the activation (`_activate`) tests each list in one chunk on the calling
thread (the same active pairs in the same order): the work would not pay for a parallel launch.
Measured on the lecture at 64 x 64, two threads, parallel against serial: no pairs (free fall)
11.1 against 5.9 us, 504 pairs 29 against 22, 1414 pairs 26 against 19, 2404 pairs 27.5 against
28.1, 5595 pairs 51 against 60."""

FAILSAFE_PARALLEL_MIN = 4096
"""The same for the failsafe's search for the first pair it stops short (`_first_unsafe`), whose
test of a pair is cheaper (most are settled by their bound): no pairs 8.3 against 0.4 us, 504
pairs 18 against 7, 2404 pairs 22 against 14, 5595 pairs 30 against 27.5, 6276 pairs 30 against
36.5."""

REFRESH_ROUNDS = 2
"""Refreshes in a row for one list update before it rebuilds instead (a refresh shifts the mean
motion a little, which can take another vertex out of its skin). Most of the lecture's rebuilds
at rest (frames 30-44) come after two rounds that left one to three vertices out, but they are
few: 4 rounds made 203 rebuilds of 210 over the lecture at 64 x 64, in 1.056x the time (within
the noise of `compare_builds.py`)."""

CCD_BACKOFF = 0.8
"""A pair that would come too close stops at this fraction of the time up to which it is safe."""

FAILSAFE_MIN_STEP = 1e-3
"""A vertex whose step the failsafe shortens below this fraction stays at its start position."""

_PARALLEL_EPS = 1e-12
"""Relative size of |a x b|^2 / (|a|^2 |b|^2) below which two edges count as parallel."""

_CELL_FACTOR = 1.0
"""Grid cell size in units of (mean edge length + twice the median vertex padding). On saved states
of the lecture at 64 x 64 (frames 12 and 45) 0.7 gives the grid 1.8x the entries (93 against 52
thousand) and 1.3 leaves 0.72 of them, and none of 0.7, 0.85 and 1.3 searched clearly faster than
1.0 (the differences within the noise of one-off timings). At 128 x 128 at rest (frame 28: 199
thousand entries, 17.6 a bucket searched) the serial search took about 1.4x the time with 0.7,
1.2x with 0.8 and 0.9x with 1.15 and 1.3; whole runs with 1.3 (`compare_builds.py`; the lists'
order, and so the bits, differ from frame 8 or 11 on): the lecture at 128 x 128 0.968 (frames
2-40), at 64 x 64 1.027, the pile 0.918 (214 rebuilds against 224), so no clear gain."""

_UNKNOWN = 2
"""`*_rest_close` value of a pair whose rest distance has not been needed yet."""

_PLANE_MARGIN = 1e-3
"""`_apply_pairs` skips a pair whose sides are apart along its reference normal by this fraction
of the thickness more than the thickness: 4 um for cotton, above the rounding of float32
positions of a metre-sized scene (so the full test, in that rounding, skips each of them too).
On the pile at rest it skips 59 % of the active vertex-triangle and 87 % of the edge-edge pairs
(46 % and 71 % with 1e-2; most of the rest are resting contacts, at the thickness)."""

_AXIS_MARGIN = 1.0 + 1e-9
"""`_axis_apart` rejects a pair only when it is this many times the reach apart along the axis."""

_TINY = 1e-30
"""Squared lengths [m^2] below this count as zero (guards every division by a length)."""

# Indices into SelfCollisionArrays.counts.
(
    _VT_COUNT,
    _EE_COUNT,
    _ENTRIES,
    _OVERFLOW,
    _REBUILDS,
    _REVERTED,
    _FAILSAFE,
    _ALL_REVERTED,
    _CONTACTS,
    _REFRESHES,
    _MOVED,
    _REFRESHED_VERTICES,
) = range(12)
_COUNTS_SIZE = 12
# Indices into SelfCollisionArrays.state.
_FORCE_REBUILD, _PEAK_STEP, _INV_CELL = 0, 1, 2
_STATE_SIZE = 3
# Bits of SelfCollisionArrays.item_flags.
_REFRESHED, _MOVED_BOX, _SEEN, _TAKEN = 1, 2, 4, 8


class SelfCollisionArrays(NamedTuple):
    """Everything the self-collision kernels read and write, passed to them as one argument.

    Attributes:
        enabled: 1 to handle self-collision, 0 to skip both stages, shape (1,), int64.
        thickness: collision thickness [m], shape (1,), float64.
        friction: cloth-on-cloth Coulomb coefficient, shape (1,), float64.
        state: a force-rebuild flag, the longest step [m] of a free vertex that the failsafe was
            given since `SelfCollision.take_peak_step` (before it shortened any) and the inverse
            cell size [1/m] of the grid, shape (3,), float64.
        colliders: the scene's colliders (`clothsim.colliders.ColliderArrays`, posed in place for
            every substep): the failsafe projects the vertices it moves out of them.
        contact_thickness: the cloth's collision thickness against colliders [m], shape (1,).
        counts: listed vertex-triangle and edge-edge pairs, grid entries, overflow flag,
            statistics (rebuilds, vertices the failsafe stopped short, failsafe events, all
            reverted, contact corrections, refreshes, vertices refreshed) and the number of
            moved_tris, shape (12,), int64.
        tri_indices: triangles, shape (T, 3), int32.
        edge_indices: unique edges, shape (E, 2), int32.
        rest_q: rest positions [m], shape (V, 3), float64.
        build_q: positions [m] at which the lists were built, shape (V, 3), float64.
        deviation: displacement [m] of each vertex from build_q relative to the mean, (V,), float64.
        skin: half-skin [m] of each vertex: the lists stay valid while deviation <= skin, (V,).
        skin_min: the smallest half-skin [m] (`skin_floor`), shape (1,), float64.
        vt_pairs: (vertex, triangle) candidates, shape (capacity, 2), int32.
        vt_distance: their distance [m] at build_q, shape (capacity,), float64.
        vt_rest_close: 1 where the pair is closer than thickness at rest, 0 where not, 2 until it
            is first needed, shape (capacity,), uint8.
        ee_pairs, ee_distance, ee_rest_close: the same for (edge, edge) candidates.
        active: indices of the pairs in reach this substep (vertex-triangle first), (2 capacity,), int64.
        active_ref: reference normal of each active pair from the start positions, (2 capacity, 3).
        active_lambda: accumulated normal correction of each active pair [m], (2 capacity,).
        item_lo, item_hi: padded boxes [m] of vertices, edges and triangles (in that order),
            shape (V + E + T, 3), float64; item_pad: their padding [m], (V + E + T,).
        cell_start: hashed grid, bucket h holds cell_entries[cell_start[h]:cell_start[h + 1]],
            shape (table + 1,), int64.
        cell_entries: rows (triangle, cell key, corner mask) of the buckets, shape (entry
            capacity, 3), int64.
        cell_tally: scratch of the grid's parallel passes, (_GRID_CHUNKS, table) int64.
        owned: the vertices (columns 0-2) and edges (3-5) that each triangle owns, each kind
            followed by -1s: every vertex and edge of the cloth is owned by the first triangle
            that holds it, shape (T, 6), int32.
        failsafe_pass: pass in which the failsafe last shortened each vertex's step (0 = not),
            shape (V,), int32.
        failsafe_step: fraction of its step each vertex keeps, shape (V,), float64.
        vertex_items_start, vertex_items: the edges and triangles that hold each vertex, as item
            indices (V + edge, V + E + triangle): vertex i's are
            vertex_items[vertex_items_start[i]:vertex_items_start[i + 1]], shapes (V + 1,) int64
            and (2 E + 3 T,) int32.
        item_flags: per item, bit 1 while a refresh searches its pairs, bit 2 (triangles) while
            its box differs from the one the grid holds it by, bits 4 and 8 scratch of a refresh,
            (V + E + T,) uint8.
        refresh_items: scratch for the items of a refresh, (V + E + T,) int64.
        moved_tris: the triangles with bit 2 set (counts holds how many), the capacity decides
            when a refresh rebuilds instead, int64.
        near_tris: scratch for the triangles near a box, (T,) int64.
        neighbour_vt, neighbour_ee: the vertex-triangle and edge-edge pairs (sharing no vertex)
            that two triangles sharing a vertex own (`neighbour_pairs`): a rebuild tests them from
            these lists, not from the grid, shapes (N, 2) and (M, 2) int32.
        neighbour_bound: a lower bound [m] on the distance of each of them (vertex-triangle first)
            at neighbour_q, -inf where none is known yet, (N + M,) float64; neighbour_listed:
            scratch of a rebuild, 1 where it lists the pair, (N + M,) uint8.
        neighbour_q: the positions [m] of the last rebuild, (V, 3) float64; neighbour_shift:
            scratch, each item's displacement since then relative to the mean [m] (the largest
            of its vertices'), (V + E + T,).
    """

    enabled: np.ndarray
    thickness: np.ndarray
    friction: np.ndarray
    state: np.ndarray
    colliders: object
    contact_thickness: np.ndarray
    counts: np.ndarray
    tri_indices: np.ndarray
    edge_indices: np.ndarray
    rest_q: np.ndarray
    build_q: np.ndarray
    deviation: np.ndarray
    skin: np.ndarray
    skin_min: np.ndarray
    vt_pairs: np.ndarray
    vt_distance: np.ndarray
    vt_rest_close: np.ndarray
    ee_pairs: np.ndarray
    ee_distance: np.ndarray
    ee_rest_close: np.ndarray
    active: np.ndarray
    active_ref: np.ndarray
    active_lambda: np.ndarray
    item_lo: np.ndarray
    item_hi: np.ndarray
    item_pad: np.ndarray
    cell_start: np.ndarray
    cell_entries: np.ndarray
    cell_tally: np.ndarray
    owned: np.ndarray
    failsafe_pass: np.ndarray
    failsafe_step: np.ndarray
    vertex_items_start: np.ndarray
    vertex_items: np.ndarray
    item_flags: np.ndarray
    refresh_items: np.ndarray
    moved_tris: np.ndarray
    near_tris: np.ndarray
    neighbour_vt: np.ndarray
    neighbour_ee: np.ndarray
    neighbour_bound: np.ndarray
    neighbour_listed: np.ndarray
    neighbour_q: np.ndarray
    neighbour_shift: np.ndarray


# --------------------------------------------------------------------------------------------
# Geometry (pure functions on 3-tuples).


@njit(cache=True, inline="always")
def _row(q, i):
    return (float(q[i, 0]), float(q[i, 1]), float(q[i, 2]))


@njit(cache=True, inline="always")
def _lerp(q0, q1, i, t):
    return (
        q0[i, 0] + t * (q1[i, 0] - q0[i, 0]),
        q0[i, 1] + t * (q1[i, 1] - q0[i, 1]),
        q0[i, 2] + t * (q1[i, 2] - q0[i, 2]),
    )


@njit(cache=True, inline="always")
def point_triangle_closest(p, a, b, c):
    """Closest point of triangle abc to p (3-tuples [m]) as barycentric weights.

    Ericson 2004, "Real-time collision detection", 5.1.5 (Voronoi regions of the triangle).
    Returns (squared distance [m^2], wa, wb, wc); a degenerate triangle falls back to its vertices.
    """
    ab, ac, ap = sub3(b, a), sub3(c, a), sub3(p, a)
    d1, d2 = dot3(ab, ap), dot3(ac, ap)
    wa, wb, wc = 1.0, 0.0, 0.0
    if d1 <= 0.0 and d2 <= 0.0:
        pass
    else:
        bp = sub3(p, b)
        d3, d4 = dot3(ab, bp), dot3(ac, bp)
        cp = sub3(p, c)
        d5, d6 = dot3(ab, cp), dot3(ac, cp)
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            wa, wb = 0.0, 1.0
        elif d6 >= 0.0 and d5 <= d6:
            wa, wc = 0.0, 1.0
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            v = d1 / (d1 - d3)
            wa, wb = 1.0 - v, v
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            w = d2 / (d2 - d6)
            wa, wc = 1.0 - w, w
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            wa, wb, wc = 0.0, 1.0 - w, w
        else:
            denom = va + vb + vc
            if denom > _TINY:
                wb, wc = vb / denom, vc / denom
                wa = 1.0 - wb - wc
            else:  # zero area: the nearest vertex
                da, db, dc = dot3(ap, ap), dot3(bp, bp), dot3(cp, cp)
                if db < da and db <= dc:
                    wa, wb = 0.0, 1.0
                elif dc < da:
                    wa, wc = 0.0, 1.0
    x = (
        wa * a[0] + wb * b[0] + wc * c[0] - p[0],
        wa * a[1] + wb * b[1] + wc * c[1] - p[1],
        wa * a[2] + wb * b[2] + wc * c[2] - p[2],
    )
    return dot3(x, x), wa, wb, wc


@njit(cache=True, inline="always")
def segment_segment_closest(p1, q1, p2, q2):
    """Closest points of segments p1-q1 and p2-q2 (3-tuples [m]).

    Ericson 2004, 5.1.9, with parallel segments handled by clamping. Returns (squared distance
    [m^2], s, t): the points are p1 + s (q1 - p1) and p2 + t (q2 - p2).
    """
    d1, d2, r = sub3(q1, p1), sub3(q2, p2), sub3(p1, p2)
    a, e, f = dot3(d1, d1), dot3(d2, d2), dot3(d2, r)
    if a <= _TINY and e <= _TINY:
        s, t = 0.0, 0.0
    elif a <= _TINY:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = dot3(d1, r)
        if e <= _TINY:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        else:
            b = dot3(d1, d2)
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > _PARALLEL_EPS * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    x = (
        p1[0] + s * d1[0] - p2[0] - t * d2[0],
        p1[1] + s * d1[1] - p2[1] - t * d2[1],
        p1[2] + s * d1[2] - p2[2] - t * d2[2],
    )
    return dot3(x, x), s, t


@njit(cache=True)
def _point_triangle_distance(p, a, b, c):
    """Distance [m] from p to triangle abc (3-tuples): `point_triangle_closest` compiled once, for
    the tests that need only the distance (a list search's exact test, a pair's rest distance,
    continuous detection), which then call it instead of each holding a copy. The copies had
    made each of those kernels take seconds longer to compile, and the search of a rebuild
    slower (0.90-0.945 of the time without them, on saved states of the lecture and the pile at
    64 x 64)."""
    return math.sqrt(point_triangle_closest(p, a, b, c)[0])


@njit(cache=True)
def _segment_distance(p1, q1, p2, q2):
    """Distance [m] between segments p1-q1 and p2-q2 (3-tuples), compiled once likewise."""
    return math.sqrt(segment_segment_closest(p1, q1, p2, q2)[0])


@njit(cache=True, inline="always")
def _vt_distance(q, v, a, b, c):
    return _point_triangle_distance(_row(q, v), _row(q, a), _row(q, b), _row(q, c))


@njit(cache=True, inline="always")
def _ee_distance(q, a0, a1, b0, b1):
    return _segment_distance(_row(q, a0), _row(q, a1), _row(q, b0), _row(q, b1))


# --------------------------------------------------------------------------------------------
# Broad phase: hashed grid, pair lists.


_M21 = np.uint64(0x1FFFFF)
_FMIX1 = np.uint64(0xFF51AFD7ED558CCD)
_FMIX2 = np.uint64(0xC4CEB9FE1A85EC53)
_S21, _S33, _S42 = np.uint64(21), np.uint64(33), np.uint64(42)


@njit(cache=True, inline="always")
def _cell_key(ix, iy, iz):
    """The cell's 21-bit coordinates packed into 64 bits (unique for cells within 2^20 of 0)."""
    return np.int64(
        ((np.uint64(ix) & _M21) << _S42) | ((np.uint64(iy) & _M21) << _S21) | (np.uint64(iz) & _M21)
    )


@njit(cache=True, inline="always")
def _hash(ix, iy, iz, mask):
    """Hash of an integer cell, masked to the table size: the packed cell key mixed by
    MurmurHash3's finaliser (fmix64), so neighbouring cells spread over the whole table (a power
    of two)."""
    x = np.uint64(_cell_key(ix, iy, iz))
    x ^= x >> _S33
    x *= _FMIX1
    x ^= x >> _S33
    x *= _FMIX2
    x ^= x >> _S33
    return np.int64(x & np.uint64(mask))


@njit(cache=True)
def _set_boxes(qb, skin, half, edges, tris, lo, hi, pad, items, first, end):
    """Box at qb of each item items[first:end] (vertex k < V, edge V + e, triangle
    V + E + t), the box padded by half plus the item's half-skin (the largest of its vertices'):
    with half = thickness / 2, two items' boxes overlap whenever the items are closer than
    thickness + their half-skins. A loop over the items with no call per item: a compiled helper
    taking the arrays, called per item, cost about 20 ns an item in reference counting."""
    v_count = qb.shape[0]
    t0 = v_count + edges.shape[0]
    for r in range(first, end):
        k = items[r]
        if k < v_count:
            i0 = i1 = i2 = k
        elif k < t0:
            i0, i1 = edges[k - v_count, 0], edges[k - v_count, 1]
            i2 = i1
        else:
            i0, i1, i2 = tris[k - t0, 0], tris[k - t0, 1], tris[k - t0, 2]
        p = half + max(skin[i0], skin[i1], skin[i2])
        pad[k] = p
        for d in range(3):
            x0, x1, x2 = qb[i0, d], qb[i1, d], qb[i2, d]
            lo[k, d] = min(x0, x1, x2) - p
            hi[k, d] = max(x0, x1, x2) + p


_BOX_CHUNKS = 16
"""`_item_boxes` sets the boxes in this many parallel chunks of items."""


@njit(cache=True, parallel=True)
def _item_boxes(sc, qb):
    """`_set_boxes` for every item (vertices, then edges, then triangles) at qb."""
    half = 0.5 * sc.thickness[0]
    items = np.arange(sc.item_lo.shape[0])
    n = items.shape[0]
    skin, edges, tris = sc.skin, sc.edge_indices, sc.tri_indices
    lo, hi, pad = sc.item_lo, sc.item_hi, sc.item_pad
    for c in prange(_BOX_CHUNKS):
        first, end = c * n // _BOX_CHUNKS, (c + 1) * n // _BOX_CHUNKS
        _set_boxes(qb, skin, half, edges, tris, lo, hi, pad, items, first, end)


_GRID_CHUNKS = 2
"""A rebuild's two grid passes split the triangles into this many chunks, run in parallel."""


@njit(cache=True)
def _grid_pass(lo, hi, t0, first, end, inv_cell, mask, tally, ent, fill) -> int:
    """Insert triangles first <= t < end into the buckets of the cells their boxes overlap (one
    entry per cell: two cells of a triangle may share a bucket, and the entries keep them apart by
    their cell keys). fill = False counts each bucket's entries (into tally, one value per
    bucket); fill = True writes cell_entries rows (triangle, cell key, corner mask), each bucket's
    from tally's value for it down. The corner mask has bit d set where the cell is the
    triangle's lowest along axis d: a pair of triangles is reported in a cell exactly when the OR
    of their masks there is 7. lo, hi: the item boxes, t0: the first triangle's item, mask: the
    table size less one. Returns the entry count."""
    total = 0
    for t in range(first, end):
        k = t0 + t
        x0, y0, z0 = (
            math.floor(lo[k, 0] * inv_cell),
            math.floor(lo[k, 1] * inv_cell),
            math.floor(lo[k, 2] * inv_cell),
        )
        for ix in range(x0, math.floor(hi[k, 0] * inv_cell) + 1):
            for iy in range(y0, math.floor(hi[k, 1] * inv_cell) + 1):
                for iz in range(z0, math.floor(hi[k, 2] * inv_cell) + 1):
                    h = _hash(ix, iy, iz, mask)
                    total += 1
                    if fill:
                        tally[h] -= 1
                        row = tally[h]
                        ent[row, 0] = t
                        ent[row, 1] = _cell_key(ix, iy, iz)
                        ent[row, 2] = (ix == x0) | ((iy == y0) << 1) | ((iz == z0) << 2)
                    else:
                        tally[h] += 1
    return total


@njit(cache=True, parallel=True)
def _fill_grid(sc, inv_cell) -> int:
    """Counting-sort every triangle into the hashed grid by its box (`_grid_pass`, both passes in
    _GRID_CHUNKS parallel chunks of the triangles, each counting into its own row of
    sc.cell_tally): bucket h gets cell_entries[cell_start[h]:cell_start[h + 1]], each bucket's
    entries in decreasing triangle order as one serial pass by decrement leaves them (chunk c's
    below those of the chunks before it), whatever the thread count. Returns the entry count;
    when it is more than cell_entries holds, nothing is written."""
    lo, hi, ent, tally, cell_start = sc.item_lo, sc.item_hi, sc.cell_entries, sc.cell_tally, sc.cell_start
    t0 = sc.build_q.shape[0] + sc.edge_indices.shape[0]
    n_t = sc.tri_indices.shape[0]
    table = cell_start.shape[0] - 1
    mask = table - 1
    tally[:] = 0
    totals = np.zeros(_GRID_CHUNKS, np.int64)
    for c in prange(_GRID_CHUNKS):
        first, end = (c * n_t) // _GRID_CHUNKS, ((c + 1) * n_t) // _GRID_CHUNKS
        totals[c] = _grid_pass(lo, hi, t0, first, end, inv_cell, mask, tally[c], ent, np.bool_(False))
    total = totals.sum()
    if total > ent.shape[0]:
        return total
    # Each chunk's tally becomes the row below which it fills its entries of the bucket.
    running = 0
    for h in range(table):
        for c in range(_GRID_CHUNKS):
            running += tally[c, h]
        top = running
        for c in range(_GRID_CHUNKS):
            n = tally[c, h]
            tally[c, h] = top
            top -= n
        cell_start[h] = top
    cell_start[table] = running
    for c in prange(_GRID_CHUNKS):
        first, end = (c * n_t) // _GRID_CHUNKS, ((c + 1) * n_t) // _GRID_CHUNKS
        _grid_pass(lo, hi, t0, first, end, inv_cell, mask, tally[c], ent, np.bool_(True))
    return total


@njit(cache=True, inline="always")
def _overlapping_pairs(lo, hi, pairs, count, first, second) -> int:
    """Keep, in order, the pairs (i, j) of pairs[:, :count] whose items first + i and second + j
    have overlapping boxes; returns how many are kept (a loop with no branch per pair)."""
    kept = 0
    for r in range(count):
        i, j = first + pairs[0, r], second + pairs[1, r]
        pairs[0, kept], pairs[1, kept] = pairs[0, r], pairs[1, r]
        kept += (
            (not lo[i, 0] > hi[j, 0])
            & (not lo[i, 1] > hi[j, 1])
            & (not lo[i, 2] > hi[j, 2])
            & (not lo[j, 0] > hi[i, 0])
            & (not lo[j, 1] > hi[i, 1])
            & (not lo[j, 2] > hi[i, 2])
        )
    return kept


@njit(cache=True, inline="always")
def _axis_apart(m, extent, reach) -> bool:
    """A separating-axis test along m, the vector from one item's centre to the other's: True when
    the items' projections on m are at least reach apart, so the items are too. extent: |m| times
    how far the two projections reach towards each other from the centres (the gap along the axis
    is |m| - extent / |m|), without a square root. Rounding cannot make it reject a pair that the
    exact distance would list: reach is raised by _AXIS_MARGIN."""
    ll = dot3(m, m)
    gap = ll - extent
    r = reach * _AXIS_MARGIN
    return gap > 0.0 and gap * gap >= r * r * ll


@njit(cache=True, inline="always")
def _centroid(q, a, b, c):
    """The centroid of triangle abc at q [m], as a 3-tuple."""
    return (
        (q[a, 0] + q[b, 0] + q[c, 0]) / 3.0,
        (q[a, 1] + q[b, 1] + q[c, 1]) / 3.0,
        (q[a, 2] + q[b, 2] + q[c, 2]) / 3.0,
    )


@njit(cache=True, inline="always")
def _midpoint(q, a, b):
    """The midpoint of edge ab at q [m], as a 3-tuple."""
    return (0.5 * (q[a, 0] + q[b, 0]), 0.5 * (q[a, 1] + q[b, 1]), 0.5 * (q[a, 2] + q[b, 2]))


# The separating axes run through the items' centres, computed from the build positions where
# they are needed rather than kept per item: the search then gathers one array fewer per
# candidate (the corners' rows it reads anyway), and the rebuild and the refresh set none.


@njit(cache=True, inline="always")
def _vt_axis(qb, v, a, b, c):
    """The separating axis m of vertex v and triangle abc, from the triangle's centroid to the
    vertex, and the extent of `_axis_apart` along it: the triangle reaches
    max_k (x_k - centroid) . m towards the vertex."""
    g = _centroid(qb, a, b, c)
    m = sub3(_row(qb, v), g)
    extent = max(dot3(sub3(_row(qb, a), g), m), dot3(sub3(_row(qb, b), g), m), dot3(sub3(_row(qb, c), g), m))
    return m, extent


@njit(cache=True, inline="always")
def _ee_axis(qb, a0, a1, b0, b1):
    """The separating axis m of edges a0-a1 and b0-b1, through their midpoints, and the extent of
    `_axis_apart` along it: each edge reaches half its projection on it."""
    m = sub3(_midpoint(qb, a0, a1), _midpoint(qb, b0, b1))
    extent = 0.5 * (
        abs(dot3(sub3(_row(qb, a1), _row(qb, a0)), m)) + abs(dot3(sub3(_row(qb, b1), _row(qb, b0)), m))
    )
    return m, extent


@njit(cache=True, inline="always")
def _vt_apart(qb, v, a, b, c, reach) -> bool:
    """`_axis_apart` for vertex v and triangle abc along `_vt_axis`. In a flat sheet the
    vertices and triangles next to one another (the most common pairs that the boxes leave) are
    apart along it."""
    m, extent = _vt_axis(qb, v, a, b, c)
    return _axis_apart(m, extent, reach)


@njit(cache=True, inline="always")
def _ee_apart(qb, a0, a1, b0, b1, reach) -> bool:
    """`_axis_apart` for edges a0-a1 and b0-b1 along `_ee_axis`. Parallel edges
    side by side, the most common pairs that the boxes leave in a flat sheet, are apart along it."""
    m, extent = _ee_axis(qb, a0, a1, b0, b1)
    return _axis_apart(m, extent, reach)


@njit(cache=True, inline="always")
def _triangles_apart(qb, pad, k1, k2, a1, b1, c1, a2, b2, c2) -> bool:
    """`_axis_apart` for triangles a1 b1 c1 and a2 b2 c2 (items k1 and k2) along the axis through
    their centroids, with the reach of their boxes' paddings added (thickness plus each one's
    largest half-skin): no pair of the items they own can then be within reach either, since an
    item's points lie in its triangle and an item pair's reach is at most that sum. In a flat
    sheet it rejects almost all the triangles near one another that share no vertex (the lecture
    at 64 x 64, frame 18: 26.6 of 27.8 thousand), before their items are tested one by one. The
    search passes the corners from its bucket's arrays: reading them from the triangle rows
    instead took its serial search 1.07-1.09x the time on saved states (the lecture at 128 x 128
    at rest, frame 28, where 135 thousand pairs are tested, and at 64 x 64 at its impact, frame
    12, 80 thousand; the same lists); whole runs were within their noise (`compare_builds.py`:
    0.995 at 128 x 128, frames 2-40, 1.007 over the impact at 64 x 64)."""
    g1, g2 = _centroid(qb, a1, b1, c1), _centroid(qb, a2, b2, c2)
    m = sub3(g2, g1)
    x1, y1, z1 = sub3(_row(qb, a1), g1), sub3(_row(qb, b1), g1), sub3(_row(qb, c1), g1)
    x2, y2, z2 = sub3(g2, _row(qb, a2)), sub3(g2, _row(qb, b2)), sub3(g2, _row(qb, c2))
    extent = max(dot3(x1, m), dot3(y1, m), dot3(z1, m)) + max(dot3(x2, m), dot3(y2, m), dot3(z2, m))
    return _axis_apart(m, extent, pad[k1] + pad[k2])


@njit(cache=True, inline="always")
def _vt_listed_distance(qb, skin, thickness, v, a, b, c):
    """The distance [m] at qb of vertex v from triangle abc when it is within reach
    (thickness plus the two sides' half-skins), else inf: `_vt_apart` first, then the exact
    distance. The test of a candidate pair that the search of a rebuild and of a refresh share."""
    reach = thickness + skin[v] + max(skin[a], skin[b], skin[c])
    if _vt_apart(qb, v, a, b, c, reach):
        return math.inf
    d = _vt_distance(qb, v, a, b, c)
    return d if d < reach else math.inf


@njit(cache=True, inline="always")
def _ee_listed_distance(qb, skin, thickness, a0, a1, b0, b1):
    """The same for edges a0-a1 and b0-b1."""
    reach = thickness + max(skin[a0], skin[a1]) + max(skin[b0], skin[b1])
    if _ee_apart(qb, a0, a1, b0, b1, reach):
        return math.inf
    d = _ee_distance(qb, a0, a1, b0, b1)
    return d if d < reach else math.inf


@njit(cache=True)
def _grid_arrays(sc):
    """The arrays that `_bucket_pairs` uses, as a plain tuple (a parallel loop cannot take the
    whole `SelfCollisionArrays`, which holds the colliders' named tuple)."""
    return (
        sc.build_q,
        sc.tri_indices,
        sc.edge_indices,
        sc.owned,
        sc.thickness,
        sc.skin,
        sc.cell_entries,
        sc.item_lo,
        sc.item_hi,
        sc.cell_start,
        sc.item_pad,
        sc.vt_pairs,
        sc.vt_distance,
        sc.vt_rest_close,
        sc.ee_pairs,
        sc.ee_distance,
        sc.ee_rest_close,
    )


_BUILD_CHUNKS = 64
"""The buckets are split into this many chunks of about equal entry counts, searched in parallel;
each writes its pairs into its own slice of the pair buffers (sized by its share of the entries),
and the slices are then packed in chunk order, so the lists do not depend on the thread count.
A power of two (see `_spread`)."""


@njit(cache=True, inline="always")
def _spread(i, count):
    """The chunk that index i of a parallel loop over count chunks (a power of two) works on: i with
    its bits reversed. Numba hands each thread one contiguous range of a loop's indices, and the
    chunks of a list in order are regions of the cloth, whose work differs widely (a crumpled
    part against a flat one); reversed, the indices of each range take chunks from all over the
    list (on two threads one takes the even chunks, the other the odd ones). Measured on the pile
    at 64 x 64, frame 30, two threads: the pair search 0.81-0.84 of the time with the chunks in
    order, whose first half held 63 % of the work."""
    r = np.int64(0)
    bit = np.int64(1)
    while bit < count:
        r = (r << 1) | (i & 1)
        i >>= 1
        bit <<= 1
    return r


@njit(cache=True)
def _bucket_pairs(g, order, p0, p1, vt0, vt1, ee0, ee1) -> tuple[int, int]:
    """List the close pairs that the triangle pairs of buckets order[p0:p1] own (see
    `_build_lists`) into rows vt0 <= k < vt1 of the vertex-triangle buffers and ee0 <= k < ee1 of
    the edge-edge ones. Returns how many pairs of each kind the buckets hold (pairs beyond a slice
    are counted, not written). g: the `_grid_arrays` tuple."""
    qb, tris, edges, owned, thickness_, skin, ent, lo, hi, cell_start, pad = g[:11]
    vt_pairs, vt_distance, vt_rest_close, ee_pairs, ee_distance, ee_rest_close = g[11:]
    thickness = thickness_[0]
    v_count = qb.shape[0]
    t0 = v_count + edges.shape[0]
    group_start = np.zeros(9, np.int64)
    group_fill = np.zeros(8, np.int64)
    # A bucket's entries in mask order, with their triangles' boxes (structure of arrays): the
    # scan over the partners of a triangle reads them with unit strides and keeps the partners
    # whose boxes overlap without a branch per partner. Measured against reading the boxes by
    # triangle, alternated in one process on saved states of the lecture and the pile at 64 x 64:
    # the same lists, the search 0.92-0.99x the time on one thread and 0.93-0.98x on two. This
    # setup (gathering each entry's corners and box) is 1.0-1.6 ms of a serial search's 6.6-11.8
    # (the lecture at rest and at its impact, the pile): writing corners and boxes into the entry
    # rows when the grid is filled, so that it reads them in order, took the lecture at 64 x 64
    # 1.075x the time (`compare_builds.py`, bitwise equal): the fill's scattered writes cost more.
    largest = 0
    for p in range(p0, p1):
        largest = max(largest, cell_start[order[p] + 1] - cell_start[order[p]])
    tri = np.empty(largest, np.int64)
    key = np.empty(largest, np.int64)
    corner = np.empty((3, largest), np.int64)
    box = np.empty((6, largest))
    partner = np.empty(largest, np.int64)
    # Candidate item pairs of one triangle and its partners: (vertex, triangle) and (edge, edge).
    vt_cand = np.empty((2, 6 * largest), np.int64)
    ee_cand = np.empty((2, 9 * largest), np.int64)
    n_vt = vt0
    n_ee = ee0
    for p in range(p0, p1):
        h = order[p]
        first, end = cell_start[h], cell_start[h + 1]
        # Sort the bucket's entries by corner mask so that only pairs whose masks OR to 7 (the
        # pairs this cell reports) are visited.
        group_start[:] = 0
        for i in range(first, end):
            group_start[ent[i, 2] + 1] += 1
        for m in range(8):
            group_start[m + 1] += group_start[m]
            group_fill[m] = group_start[m]
        for i in range(first, end):
            row = group_fill[ent[i, 2]]
            t = ent[i, 0]
            tri[row] = t
            key[row] = ent[i, 1]
            for u in range(3):
                corner[u, row] = tris[t, u]
            for d in range(3):
                box[d, row] = lo[t0 + t, d]
                box[3 + d, row] = hi[t0 + t, d]
            group_fill[ent[i, 2]] += 1
        x_lo, y_lo, z_lo, x_hi, y_hi, z_hi = box[0], box[1], box[2], box[3], box[4], box[5]
        c0, c1, c2 = corner[0], corner[1], corner[2]
        # Group pairs with an empty partner group, and triangles that found no partner, are passed
        # over before their setup: on the lecture at 64 x 64 at rest, 34 of the 85 thousand scans
        # of a rebuild had no partner group, and the other 51 thousand found 36 thousand partners
        # in all. The same pairs in the same order; the search alone on one thread 0.89-0.95 of
        # the time (the lecture at rest and at its impact, the pile at rest).
        for m1 in range(8):
            for m2 in range(m1, 8):
                if m1 | m2 != 7 or group_start[m2 + 1] == group_start[m2]:
                    continue
                for i1 in range(group_start[m1], group_start[m1 + 1]):
                    t1 = tri[i1]
                    k1 = key[i1]
                    ax, ay, az = x_lo[i1], y_lo[i1], z_lo[i1]
                    bx, by, bz = x_hi[i1], y_hi[i1], z_hi[i1]
                    j0 = i1 + 1 if m1 == m2 else group_start[m2]
                    u0, u1, u2 = c0[i1], c1[i1], c2[i1]
                    found = 0
                    for i2 in range(j0, group_start[m2 + 1]):
                        # The same cell (not another one in the bucket), overlapping boxes and no
                        # vertex in common (the pairs of triangles that share one are the
                        # neighbour lists').
                        partner[found] = i2
                        w0, w1, w2 = c0[i2], c1[i2], c2[i2]
                        found += (
                            (key[i2] == k1)
                            & (u0 != w0)
                            & (u0 != w1)
                            & (u0 != w2)
                            & (u1 != w0)
                            & (u1 != w1)
                            & (u1 != w2)
                            & (u2 != w0)
                            & (u2 != w1)
                            & (u2 != w2)
                            & (not ax > x_hi[i2])
                            & (not ay > y_hi[i2])
                            & (not az > z_hi[i2])
                            & (not x_lo[i2] > bx)
                            & (not y_lo[i2] > by)
                            & (not z_lo[i2] > bz)
                        )
                    # The candidate item pairs of t1 and its partners, in the order in which
                    # they are listed, then their boxes tested in one loop (no branch per pair),
                    # then the pairs whose boxes overlap tested one by one. Measured against a
                    # branch per candidate (its box test, then its distance), a rebuild of the
                    # lecture at 64 x 64 on one thread, the same lists: 8.7-9.1 ms against 11.4
                    # at frame 30, 16.8-17.1 against 19.8-20.6 at frame 12.
                    if found == 0:
                        continue
                    n_vc = 0
                    n_ec = 0
                    for f2 in range(found):
                        p2 = partner[f2]
                        t2 = tri[p2]
                        if _triangles_apart(qb, pad, t0 + t1, t0 + t2, u0, u1, u2, c0[p2], c1[p2], c2[p2]):
                            continue
                        # The vertices each triangle owns against the other triangle (which
                        # holds none of them, nor an end of an edge of the first).
                        for side in range(2):
                            ta, tb = (t1, t2) if side == 0 else (t2, t1)
                            for o in range(3):
                                v = owned[ta, o]
                                if v < 0:
                                    break
                                vt_cand[0, n_vc] = v
                                vt_cand[1, n_vc] = tb
                                n_vc += 1
                        # The edges of one against the edges of the other. No test of bounding
                        # spheres, for either kind of pair: of the pairs the boxes leave, they
                        # rejected almost no edge pair (the lecture at 64 x 64, frame 30: 53 of 54
                        # thousand pass) and a third of the vertex-triangle pairs, which the
                        # separating axis rejects too; the search is 2-4 % faster without them
                        # (measured for each kind).
                        for o1 in range(3, 6):
                            e = owned[t1, o1]
                            if e < 0:
                                break
                            for o2 in range(3, 6):
                                f = owned[t2, o2]
                                if f < 0:
                                    break
                                ee_cand[0, n_ec] = e
                                ee_cand[1, n_ec] = f
                                n_ec += 1
                    n_vc = _overlapping_pairs(lo, hi, vt_cand, n_vc, 0, t0)
                    n_ec = _overlapping_pairs(lo, hi, ee_cand, n_ec, v_count, v_count)
                    for r in range(n_vc):
                        v, tb = vt_cand[0, r], vt_cand[1, r]
                        a, b, c = tris[tb, 0], tris[tb, 1], tris[tb, 2]
                        d = _vt_listed_distance(qb, skin, thickness, v, a, b, c)
                        if d == math.inf:
                            continue
                        if n_vt < vt1:
                            vt_pairs[n_vt, 0] = v
                            vt_pairs[n_vt, 1] = tb
                            vt_distance[n_vt] = d
                            vt_rest_close[n_vt] = _UNKNOWN
                        n_vt += 1
                    for r in range(n_ec):
                        e, f = ee_cand[0, r], ee_cand[1, r]
                        a0, a1, b0, b1 = edges[e, 0], edges[e, 1], edges[f, 0], edges[f, 1]
                        d = _ee_listed_distance(qb, skin, thickness, a0, a1, b0, b1)
                        if d == math.inf:
                            continue
                        if n_ee < ee1:
                            ee_pairs[n_ee, 0] = min(e, f)
                            ee_pairs[n_ee, 1] = max(e, f)
                            ee_distance[n_ee] = d
                            ee_rest_close[n_ee] = _UNKNOWN
                        n_ee += 1
    return n_vt - vt0, n_ee - ee0


@njit(cache=True)
def _bucket_order(sc):
    """The buckets with at least two entries, in the order of the lowest triangle they hold, and
    before[p], the entries of order[:p]. Neighbouring triangles have neighbouring indices in a
    cloth (grid rows, the faces of a mesh file), so in this order the items that one bucket's
    pairs read are mostly in cache from the buckets before it; the hash alone would scatter the
    visits over memory."""
    cell_start, ent = sc.cell_start, sc.cell_entries
    n_tris = sc.tri_indices.shape[0]
    lowest = np.empty(cell_start.shape[0] - 1, np.int64)
    tally = np.zeros(n_tris + 1, np.int64)
    for h in range(lowest.shape[0]):
        # A bucket's entries are in decreasing triangle order (`_fill_grid`): its last is lowest.
        m = ent[cell_start[h + 1] - 1, 0] if cell_start[h + 1] - cell_start[h] >= 2 else n_tris
        lowest[h] = m
        tally[m] += 1
    used = lowest.shape[0] - tally[n_tris]
    running = 0
    for t in range(n_tris):
        running += tally[t]
        tally[t] = running - tally[t]  # first position of the buckets whose lowest triangle is t
    order = np.empty(used, np.int64)
    for h in range(lowest.shape[0]):
        if lowest[h] < n_tris:
            order[tally[lowest[h]]] = h
            tally[lowest[h]] += 1
    before = np.empty(used + 1, np.int64)
    before[0] = 0
    for p in range(used):
        before[p + 1] = before[p] + cell_start[order[p] + 1] - cell_start[order[p]]
    return order, before


@njit(cache=True, inline="always")
def _pack_rows(pairs, distance, rest_close, source, target, count):
    """Move rows source ... source + count - 1 of a pair buffer down to target (target <= source)."""
    for k in range(count):
        pairs[target + k, 0] = pairs[source + k, 0]
        pairs[target + k, 1] = pairs[source + k, 1]
        distance[target + k] = distance[source + k]
        rest_close[target + k] = rest_close[source + k]


@njit(cache=True, inline="always")
def _mean_difference(x, y):
    """The mean of x[i] - y[i] over the rows of two (V, 3) arrays, as a tuple of three float64 (0
    for V = 0): the mean displacement from y to x, which the skins and bounds are relative to
    (a common translation changes no distance). Scalar sums in row order on the flattened
    arrays, with unsigned indices."""
    xf, yf = x.reshape(x.size), y.reshape(y.size)
    one, two, three = np.uint64(1), np.uint64(2), np.uint64(3)
    s0 = s1 = s2 = 0.0
    for i in range(np.uint64(x.shape[0])):
        a = three * i
        s0 += xf[a] - yf[a]
        s1 += xf[a + one] - yf[a + one]
        s2 += xf[a + two] - yf[a + two]
    n = max(x.shape[0], 1)
    return s0 / n, s1 / n, s2 / n


@njit(cache=True)
def _neighbour_shifts(sc):
    """Fill sc.neighbour_shift for a rebuild at sc.build_q: each vertex's displacement from
    sc.neighbour_q relative to the mean displacement (a common translation changes no distance),
    in length, and each edge's and triangle's the largest of its corners' (the points of an edge
    or a triangle move by a convex combination of their corners' displacements). A pair's
    distance at build_q is then at least its distance at neighbour_q less its two items'
    shifts."""
    qb, nq, shift = sc.build_q, sc.neighbour_q, sc.neighbour_shift
    edges, tris = sc.edge_indices, sc.tri_indices
    v_count = qb.shape[0]
    t0 = v_count + edges.shape[0]
    m = _mean_difference(qb, nq)
    for i in range(v_count):
        s = 0.0
        for d in range(3):
            x = qb[i, d] - nq[i, d] - m[d]
            s += x * x
        shift[i] = math.sqrt(s)
    for e in range(edges.shape[0]):
        shift[v_count + e] = max(shift[edges[e, 0]], shift[edges[e, 1]])
    for t in range(tris.shape[0]):
        shift[t0 + t] = max(shift[tris[t, 0]], shift[tris[t, 1]], shift[tris[t, 2]])


@njit(cache=True, inline="always")
def _axis_gap(m, extent):
    """A lower bound [m] on the distance of two items that `_axis_apart` tests along m with the
    given extent: the gap between their projections on m, less its rounding (0 when they
    overlap along m)."""
    ll = dot3(m, m)
    gap = ll - extent
    if not (gap > 0.0 and ll > _TINY):
        return 0.0
    return gap / (math.sqrt(ll) * _AXIS_MARGIN)


@njit(cache=True)
def _neighbour_vt(qb, pad, t0, tris, skin, thickness, shift, pairs, bound, listed, k0, k1) -> int:
    """Rows k0 <= k < k1 of the neighbour vertex-triangle pairs at the build positions qb (item
    centres and paddings set there): each pair's lower bound on its distance moves from the last
    rebuild's positions to qb (less its items' shifts, `_neighbour_shifts`). A pair whose bound is
    still beyond its reach (thickness plus the two sides' half-skins: the sum of the items'
    paddings, raised by _AXIS_MARGIN against rounding) is not listed; for any other the
    separating axis of `_vt_apart` gives a new bound, and where that is not beyond reach either,
    the exact distance, which lists the pair (listed[k] = 1) when it is within reach. In a flat
    sheet the axis's bound is the exact distance of the nearest neighbours (a vertex across an
    edge from a triangle, parallel edges side by side). Returns how many are listed."""
    n = 0
    for k in range(k0, k1):
        v, kt = pairs[k, 0], t0 + pairs[k, 1]
        far = (pad[v] + pad[kt]) * _AXIS_MARGIN
        low = bound[k] - shift[v] - shift[kt]
        listed[k] = 0
        if not low > far:
            t = pairs[k, 1]
            a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
            m, extent = _vt_axis(qb, v, a, b, c)
            low = _axis_gap(m, extent)
            if not low > far:
                low = _vt_distance(qb, v, a, b, c)
                listed[k] = low < thickness + skin[v] + max(skin[a], skin[b], skin[c])
                n += listed[k]
        bound[k] = low
    return n


@njit(cache=True)
def _neighbour_ee(qb, pad, v_count, edges, skin, thickness, shift, pairs, bound, listed, k0, k1) -> int:
    """The same for rows k0 <= k < k1 of the neighbour edge-edge pairs (bound and listed: their
    rows in the arrays shared with the vertex-triangle pairs, which come first), with the axis of
    `_ee_apart`."""
    n = 0
    for k in range(k0, k1):
        ke, kf = v_count + pairs[k, 0], v_count + pairs[k, 1]
        far = (pad[ke] + pad[kf]) * _AXIS_MARGIN
        low = bound[k] - shift[ke] - shift[kf]
        listed[k] = 0
        if not low > far:
            e, f = pairs[k, 0], pairs[k, 1]
            a0, a1, b0, b1 = edges[e, 0], edges[e, 1], edges[f, 0], edges[f, 1]
            m, extent = _ee_axis(qb, a0, a1, b0, b1)
            low = _axis_gap(m, extent)
            if not low > far:
                low = _ee_distance(qb, a0, a1, b0, b1)
                listed[k] = low < thickness + max(skin[a0], skin[a1]) + max(skin[b0], skin[b1])
                n += listed[k]
        bound[k] = low
    return n


@njit(cache=True)
def _append_neighbours(pairs, distance, rest_close, n, neighbours, bound, listed):
    """Append the listed neighbour pairs (listed[k] set) to a pair buffer from row n, with their
    distances (their bounds, exact for every listed pair); the caller has made room for them."""
    for k in range(neighbours.shape[0]):
        if listed[k]:
            pairs[n, 0] = neighbours[k, 0]
            pairs[n, 1] = neighbours[k, 1]
            distance[n] = bound[k]
            rest_close[n] = _UNKNOWN
            n += 1
    return n


@njit(cache=True, parallel=True)
def _build_lists(sc):
    """List every vertex-triangle and edge-edge pair (sharing no vertex) closer, at sc.build_q, than
    thickness plus the two sides' half-skins. Sets the overflow flag when a buffer is too small
    (counts then hold the sizes needed).

    Only triangles go into the hashed grid. Every vertex and every edge is owned by one triangle
    that holds it (`SelfCollisionArrays.owned`), whose box holds the item's box; so when a vertex's
    box overlaps a triangle's, or one edge's another's, the boxes of their owners overlap, and the
    pair is found, once, where that pair of triangles is reported (a vertex or an edge against its
    own owner shares a vertex with it). Triangles are fewer and larger than the items, so the grid
    visits several times fewer pairs than one of all vertices, edges and triangles would. The
    pairs of triangles that share a vertex are left to the neighbour lists (`_neighbour_vt`,
    `_neighbour_ee`), whose close pairs follow the grid's in the lists.

    Measured on saved states of the lecture at 64 x 64 (against the grid testing the neighbours'
    item pairs itself, alternated in one process, the same pairs listed): a rebuild 0.86-0.88 of
    the time on one thread and 0.91 on two at frame 30, 0.92-0.93 and 0.93-0.96 at frame 12.

    A second level of lists, the triangle pairs within a longer far skin found by the grid, from
    which most rebuilds would list their pairs without the grid (its fill, bucket setup and scan,
    half of a serial search at 128 x 128), does not pay either: emulated on the build positions
    and half-skins of the rebuilds of the lecture (frames 26-30 at 128 x 128, 9-20 at 64 x 64),
    with far half-skins 0.5-3 mm longer every rebuild would have needed a new far level too, for
    the vertices swinging 0.3 mm a substep against the mean (4 mm: 37 of 50 at 128 x 128, while
    the far level held 539 thousand triangle pairs after the axis test against 12 thousand; at
    64 x 64, 84 of 87 rebuilds at any of those lengths up to 6 mm)."""
    qb = sc.build_q
    edges = sc.edge_indices
    counts = sc.counts
    v_count, e_count = qb.shape[0], edges.shape[0]
    _item_boxes(sc, qb)
    # Cells about the size of a padded edge: each triangle overlaps a few cells, a cell holds few.
    length = 0.0
    for e in range(e_count):
        d = sub3(_row(qb, edges[e, 1]), _row(qb, edges[e, 0]))
        length += math.sqrt(dot3(d, d))
    cell = _CELL_FACTOR * (length / max(e_count, 1) + 2.0 * np.median(sc.item_pad[:v_count]))
    inv = 1.0 / cell
    sc.state[_INV_CELL] = inv
    t0 = v_count + e_count
    for m in range(counts[_MOVED]):  # the grid holds every triangle by its box again
        sc.item_flags[t0 + sc.moved_tris[m]] &= ~_MOVED_BOX
    counts[_MOVED] = 0
    total = _fill_grid(sc, inv)
    counts[_ENTRIES] = total
    if total > sc.cell_entries.shape[0]:
        counts[_OVERFLOW] = 1
        return

    # Chunks of about equal entry counts of the bucket order; chunk c searches the buckets
    # order[bucket[c]:bucket[c + 1]] and writes into its share of each pair buffer.
    order, before = _bucket_order(sc)
    searched = before[order.shape[0]]  # entries of the buckets searched (two or more entries)
    bucket = np.searchsorted(before, (np.arange(_BUILD_CHUNKS + 1) * searched) // _BUILD_CHUNKS)
    bucket[0] = 0
    bucket[_BUILD_CHUNKS] = order.shape[0]
    # Chunk c's share of a pair buffer, by its share of the entries: rows slot[c] <= k < slot[c + 1].
    slot_vt = (sc.vt_pairs.shape[0] * before[bucket]) // max(searched, 1)
    slot_ee = (sc.ee_pairs.shape[0] * before[bucket]) // max(searched, 1)
    found_vt = np.zeros(_BUILD_CHUNKS, np.int64)
    found_ee = np.zeros(_BUILD_CHUNKS, np.int64)
    g = _grid_arrays(sc)
    # The neighbour pairs, in the same chunks (of equal row counts): their bounds move to
    # build_q, and those within reach are flagged, to follow the grid's pairs in the lists.
    _neighbour_shifts(sc)
    tris, skin, shift, thickness = sc.tri_indices, sc.skin, sc.neighbour_shift, sc.thickness[0]
    pad = sc.item_pad
    nb_vt, nb_ee = sc.neighbour_vt, sc.neighbour_ee
    n_nb_vt, n_nb_ee = nb_vt.shape[0], nb_ee.shape[0]
    bound_vt, bound_ee = sc.neighbour_bound[:n_nb_vt], sc.neighbour_bound[n_nb_vt:]
    listed_vt, listed_ee = sc.neighbour_listed[:n_nb_vt], sc.neighbour_listed[n_nb_vt:]
    near_vt = np.zeros(_BUILD_CHUNKS, np.int64)
    near_ee = np.zeros(_BUILD_CHUNKS, np.int64)
    for i in prange(_BUILD_CHUNKS):
        c = _spread(np.int64(i), _BUILD_CHUNKS)  # not a prange index (see clothsim.kernel_cache)
        found_vt[c], found_ee[c] = _bucket_pairs(
            g, order, bucket[c], bucket[c + 1], slot_vt[c], slot_vt[c + 1], slot_ee[c], slot_ee[c + 1]
        )
        k0, k1 = (c * n_nb_vt) // _BUILD_CHUNKS, ((c + 1) * n_nb_vt) // _BUILD_CHUNKS
        near_vt[c] = _neighbour_vt(
            qb, pad, t0, tris, skin, thickness, shift, nb_vt, bound_vt, listed_vt, k0, k1
        )
        k0, k1 = (c * n_nb_ee) // _BUILD_CHUNKS, ((c + 1) * n_nb_ee) // _BUILD_CHUNKS
        near_ee[c] = _neighbour_ee(
            qb, pad, v_count, edges, skin, thickness, shift, nb_ee, bound_ee, listed_ee, k0, k1
        )
    sc.neighbour_q[:] = qb  # where the bounds now hold
    # Pack the slices in chunk order; a chunk whose slice was too small gives the buffer size
    # that would have made its slice big enough.
    n_vt = 0
    n_ee = 0
    need_vt = 0
    need_ee = 0
    for c in range(_BUILD_CHUNKS):
        if found_vt[c] > slot_vt[c + 1] - slot_vt[c] or found_ee[c] > slot_ee[c + 1] - slot_ee[c]:
            counts[_OVERFLOW] = 1
            share = max(before[bucket[c + 1]] - before[bucket[c]], 1)
            need_vt = max(need_vt, (found_vt[c] * searched) // share + 1)
            need_ee = max(need_ee, (found_ee[c] * searched) // share + 1)
        if not counts[_OVERFLOW]:
            _pack_rows(sc.vt_pairs, sc.vt_distance, sc.vt_rest_close, slot_vt[c], n_vt, found_vt[c])
            _pack_rows(sc.ee_pairs, sc.ee_distance, sc.ee_rest_close, slot_ee[c], n_ee, found_ee[c])
        n_vt += found_vt[c]
        n_ee += found_ee[c]
    # The neighbour pairs after them, in their lists' order.
    more_vt, more_ee = near_vt.sum(), near_ee.sum()
    if n_vt + more_vt > sc.vt_pairs.shape[0] or n_ee + more_ee > sc.ee_pairs.shape[0]:
        counts[_OVERFLOW] = 1
    if not counts[_OVERFLOW]:
        _append_neighbours(sc.vt_pairs, sc.vt_distance, sc.vt_rest_close, n_vt, nb_vt, bound_vt, listed_vt)
        _append_neighbours(sc.ee_pairs, sc.ee_distance, sc.ee_rest_close, n_ee, nb_ee, bound_ee, listed_ee)
    counts[_REBUILDS] += 1
    if counts[_OVERFLOW]:
        counts[_VT_COUNT] = max(n_vt, need_vt) + more_vt
        counts[_EE_COUNT] = max(n_ee, need_ee) + more_ee
    else:
        counts[_VT_COUNT] = n_vt + more_vt
        counts[_EE_COUNT] = n_ee + more_ee


@njit(cache=True)
def _within_skins(q_prev, q, sc) -> bool:
    """Fill sc.deviation for the paths q_prev -> q: each vertex's larger displacement from build_q
    at the two ends, relative to the mean displacement there (a common translation, which changes
    no distance; along the straight paths the deviation is largest at an end). Returns whether
    every vertex keeps within its half-skin, so that the lists hold every pair that can come
    within the thickness on these paths.

    It runs before every substep's self-contact, so it is written for speed: scalar sums
    (`_mean_difference`) and the flattened (3 V,) arrays with unsigned indices, no branch in the
    second loop (SIMD). The same sums in the same order as a loop over (V, 3) rows with the sums
    in arrays, so the same bits; measured on the lecture at 64 x 64, frame 45: 0.59 of the time
    (25 against 42 us)."""
    qb, dev, skin = sc.build_q, sc.deviation, sc.skin
    v_count = q.shape[0]
    pf, qf, bf = q_prev.reshape(q_prev.size), q.reshape(q.size), qb.reshape(qb.size)
    one, two, three = np.uint64(1), np.uint64(2), np.uint64(3)
    p0, p1, p2 = _mean_difference(q_prev, qb)  # the mean displacements at the two ends
    m0, m1, m2 = _mean_difference(q, qb)
    within = True
    for i in range(np.uint64(v_count)):
        a = three * i
        x0 = pf[a] - bf[a] - p0
        x1 = pf[a + one] - bf[a + one] - p1
        x2 = pf[a + two] - bf[a + two] - p2
        y0 = qf[a] - bf[a] - m0
        y1 = qf[a + one] - bf[a + one] - m1
        y2 = qf[a + two] - bf[a + two] - m2
        d = math.sqrt(max(0.0 + x0 * x0 + x1 * x1 + x2 * x2, 0.0 + y0 * y0 + y1 * y1 + y2 * y2))
        dev[i] = d
        within &= not d > skin[i]
    return within


@njit(cache=True)
def _near_triangles(sc, box, moved_box, moved_hit, near) -> int:
    """The triangles whose boxes overlap box (lo x, y, z, hi x, y, z), into near; returns how
    many. Those that the grid holds by their current boxes are taken from the buckets of the cells
    that the box overlaps, in the order first met, the moved ones (`moved_tris`, their boxes in
    moved_box: rows lo x, y, z, hi x, y, z) are each tested, into the scratch moved_hit, and follow
    in their order.

    Each step is a loop of its own, so that the loads of the boxes do not wait on a branch per
    triangle and the test of the moved ones compiles to SIMD: first every triangle of the cells,
    once, then the test of their boxes, which keeps those that overlap in place."""
    lo, hi, flags = sc.item_lo, sc.item_hi, sc.item_flags
    cell_start, ent = sc.cell_start, sc.cell_entries
    t0 = sc.build_q.shape[0] + sc.edge_indices.shape[0]
    inv = sc.state[_INV_CELL]
    mask = cell_start.shape[0] - 2
    n = 0
    for ix in range(math.floor(box[0] * inv), math.floor(box[3] * inv) + 1):
        for iy in range(math.floor(box[1] * inv), math.floor(box[4] * inv) + 1):
            for iz in range(math.floor(box[2] * inv), math.floor(box[5] * inv) + 1):
                key = _cell_key(ix, iy, iz)
                h = _hash(ix, iy, iz, mask)
                for r in range(cell_start[h], cell_start[h + 1]):
                    t = ent[r, 0]
                    if ent[r, 1] != key or flags[t0 + t] & (_MOVED_BOX | _SEEN):
                        continue
                    flags[t0 + t] |= _SEEN
                    near[n] = t
                    n += 1
    x_lo, y_lo, z_lo, x_hi, y_hi, z_hi = box[0], box[1], box[2], box[3], box[4], box[5]
    kept = 0
    for r in range(n):
        t = near[r]
        flags[t0 + t] &= ~_SEEN
        k = t0 + t
        near[kept] = t
        kept += (
            (not lo[k, 0] > x_hi)
            & (not lo[k, 1] > y_hi)
            & (not lo[k, 2] > z_hi)
            & (not x_lo > hi[k, 0])
            & (not y_lo > hi[k, 1])
            & (not z_lo > hi[k, 2])
        )
    n = kept
    moved = sc.moved_tris
    count = sc.counts[_MOVED]
    _boxes_hit(moved_box, x_lo, y_lo, z_lo, x_hi, y_hi, z_hi, moved_hit, count)
    for m in range(count):
        if moved_hit[m]:
            near[n] = moved[m]
            n += 1
    return n


@njit(cache=True, inline="always")
def _boxes_hit(boxes, x_lo, y_lo, z_lo, x_hi, y_hi, z_hi, hit, count):
    """hit[m] = whether box m of boxes (rows lo x, y, z, hi x, y, z) overlaps the box x_lo ...
    z_hi, for m < count (a loop with no branch: SIMD)."""
    a0, a1, a2, b0, b1, b2 = boxes[0], boxes[1], boxes[2], boxes[3], boxes[4], boxes[5]
    for m in range(count):
        hit[m] = (
            (not a0[m] > x_hi)
            & (not a1[m] > y_hi)
            & (not a2[m] > z_hi)
            & (not x_lo > b0[m])
            & (not y_lo > b1[m])
            & (not z_lo > b2[m])
        )


@njit(cache=True, inline="always")
def _half_step_deviation(q_prev, q, i, step):
    """Half of vertex i's step q_prev -> q relative to the mean step (3,) [m], in length: its
    deviation from the middle of the path at either end, relative to the mean motion. A rebuild
    and a refresh grow the half-skin of a vertex they set from it (SKIN_GROWTH)."""
    s = 0.0
    for d in range(3):
        x = 0.5 * (q[i, d] - q_prev[i, d] - step[d])
        s += x * x
    return math.sqrt(s)


@njit(cache=True, inline="always")
def _set_build(q_prev, q, qb, skin, i, step, offset, smallest):
    """Vertex i's build position and half-skin, as a rebuild and a refresh set them for the path
    q_prev -> q (step: the mean step (3,) [m]): the half-skin grows with the vertex's half step
    relative to the mean (SKIN_GROWTH, at least smallest), and the build position is the middle of
    the path less offset (3,) [m], led ahead along that relative step (SKIN_LEAD)."""
    half = _half_step_deviation(q_prev, q, i, step)
    s = max(smallest, SKIN_GROWTH * half)
    skin[i] = s
    lead = 0.0
    if half > 0.0:  # the path's start then deviates (0.5 + lead) 2 half <= SKIN_LEAD_REACH s
        lead = min(SKIN_LEAD, max(0.0, SKIN_LEAD_REACH * s / (2.0 * half) - 0.5))
    for d in range(3):
        qb[i, d] = 0.5 * (q_prev[i, d] + q[i, d]) - offset[d] + lead * (q[i, d] - q_prev[i, d] - step[d])


@njit(cache=True)
def _refresh_lists(q_prev, q, sc) -> bool:
    """Update the pair lists for the vertices that have left their skins (sc.deviation filled):
    each gets a new build position (led ahead of the middle of the substep's path, less the mean
    motion since the build) and half-skin like every vertex at a rebuild (`_set_build`), every
    listed pair it belongs to is dropped, and its pairs are searched anew around the boxes of the
    vertex and of the edges and triangles that hold it. The other pairs keep their build positions
    and half-skins, so the lists again hold every pair within reach (thickness plus the two sides'
    half-skins) at the build positions. The grid is the last rebuild's: the triangles whose boxes
    have changed since are kept apart in `moved_tris` and tested one by one.

    Returns False, leaving the lists to be rebuilt, when more than REFRESH_MAX_VERTICES vertices
    are out, when moved_tris would overflow or when a pair buffer is full."""
    qb, dev, skin, flags, items = sc.build_q, sc.deviation, sc.skin, sc.item_flags, sc.refresh_items
    tris, edges, counts = sc.tri_indices, sc.edge_indices, sc.counts
    v_count = q.shape[0]
    t0 = v_count + edges.shape[0]
    # The vertices out of their skins, then the edges and triangles that hold them, once each
    # (counted from np.int64(0), not a literal: see clothsim.kernel_cache).
    n_v = np.int64(0)
    for i in range(v_count):
        if dev[i] > skin[i]:
            if n_v == REFRESH_MAX_VERTICES:
                return False
            items[n_v] = i
            n_v += 1
    n = n_v
    new_moved = 0
    for r in range(n_v):
        flags[items[r]] |= _REFRESHED
    for r in range(n_v):
        i = items[r]
        for s in range(sc.vertex_items_start[i], sc.vertex_items_start[i + 1]):
            k = sc.vertex_items[s]
            if not flags[k] & _REFRESHED:
                flags[k] |= _REFRESHED
                items[n] = k
                n += 1
                if k >= t0 and not flags[k] & _MOVED_BOX:
                    new_moved += 1
    ok = counts[_MOVED] + new_moved <= sc.moved_tris.shape[0]
    if ok:
        for r in range(n_v, n):
            k = items[r]
            if k >= t0 and not flags[k] & _MOVED_BOX:
                flags[k] |= _MOVED_BOX
                sc.moved_tris[counts[_MOVED]] = k - t0
                counts[_MOVED] += 1
        # New build positions and half-skins, as a rebuild sets them, and the items' boxes.
        mid = np.zeros(3)
        for i in range(v_count):
            for d in range(3):
                mid[d] += 0.5 * (q_prev[i, d] + q[i, d]) - qb[i, d]
        mid /= v_count
        step = _mean_difference(q, q_prev)
        smallest = sc.skin_min[0]
        for r in range(n_v):
            _set_build(q_prev, q, qb, skin, items[r], step, mid, smallest)
        _set_boxes(
            qb,
            skin,
            0.5 * sc.thickness[0],
            edges,
            tris,
            sc.item_lo,
            sc.item_hi,
            sc.item_pad,
            items,
            np.int64(0),
            n,
        )
        ok = _search_refreshed(sc, n_v, n)
    for r in range(n):
        flags[items[r]] &= ~_REFRESHED
    if ok:
        counts[_REFRESHES] += 1
        counts[_REFRESHED_VERTICES] += n_v
    return ok


@njit(cache=True, inline="always")
def _put_pair(pairs, distance, rest_close, n, i, j, d) -> bool:
    """Write pair (i, j) at distance d into row n of a pair buffer; False, writing nothing, when
    the buffer is full."""
    if n == pairs.shape[0]:
        return False
    pairs[n, 0] = i
    pairs[n, 1] = j
    distance[n] = d
    rest_close[n] = _UNKNOWN
    return True


@njit(cache=True, inline="always")
def _overlapping(lo, hi, k, boxes, count, hit) -> int:
    """The columns j < count of boxes (rows lo x, y, z, hi x, y, z) that overlap item k's box,
    into hit in order; returns how many (a loop with no branch per box)."""
    ax, ay, az, bx, by, bz = lo[k, 0], lo[k, 1], lo[k, 2], hi[k, 0], hi[k, 1], hi[k, 2]
    x_lo, y_lo, z_lo, x_hi, y_hi, z_hi = boxes[0], boxes[1], boxes[2], boxes[3], boxes[4], boxes[5]
    n = 0
    for j in range(count):
        hit[n] = j
        n += (
            (not ax > x_hi[j])
            & (not ay > y_hi[j])
            & (not az > z_hi[j])
            & (not x_lo[j] > bx)
            & (not y_lo[j] > by)
            & (not z_lo[j] > bz)
        )
    return n


@njit(cache=True, inline="always")
def _search_refreshed(sc, n_v, n) -> bool:
    """The search of `_refresh_lists` for its items sc.refresh_items[:n] (flagged _REFRESHED), the
    vertices first (n_v of them): drop the listed pairs that hold one of them, then list them anew,
    one vertex at a time with the edges and triangles that hold it and that no vertex before it
    took, against the triangles near their boxes: the vertex against the triangles, each edge
    against the edges that the triangles own, each triangle against the vertices they own. A pair
    of two refreshed items is listed from its vertex, or from its lower edge. Returns False when a
    pair buffer is full."""
    qb, skin, flags = sc.build_q, sc.skin, sc.item_flags
    lo, hi, items = sc.item_lo, sc.item_hi, sc.refresh_items
    tris, edges, owned, counts = sc.tri_indices, sc.edge_indices, sc.owned, sc.counts
    vt_pairs, vt_distance, vt_rest_close = sc.vt_pairs, sc.vt_distance, sc.vt_rest_close
    ee_pairs, ee_distance, ee_rest_close = sc.ee_pairs, sc.ee_distance, sc.ee_rest_close
    start, held = sc.vertex_items_start, sc.vertex_items
    thickness = sc.thickness[0]
    v_count = qb.shape[0]
    t0 = v_count + edges.shape[0]
    # Drop the pairs of refreshed items, keeping the order of the others (each row is copied
    # down and kept by its count, without a branch per pair: n <= k, so no row is overwritten
    # before it is read).
    n_vt = 0
    for k in range(counts[_VT_COUNT]):
        v, t = vt_pairs[k, 0], vt_pairs[k, 1]
        vt_pairs[n_vt, 0], vt_pairs[n_vt, 1] = v, t
        vt_distance[n_vt], vt_rest_close[n_vt] = vt_distance[k], vt_rest_close[k]
        n_vt += ((flags[v] | flags[t0 + t]) & _REFRESHED) == 0
    n_ee = 0
    for k in range(counts[_EE_COUNT]):
        e, f = ee_pairs[k, 0], ee_pairs[k, 1]
        ee_pairs[n_ee, 0], ee_pairs[n_ee, 1] = e, f
        ee_distance[n_ee], ee_rest_close[n_ee] = ee_distance[k], ee_rest_close[k]
        n_ee += ((flags[v_count + e] | flags[v_count + f]) & _REFRESHED) == 0
    near = sc.near_tris
    moved_box = np.empty((6, counts[_MOVED]))
    moved_hit = np.empty(counts[_MOVED], np.bool_)
    for m in range(counts[_MOVED]):
        for d in range(3):
            moved_box[d, m] = lo[t0 + sc.moved_tris[m], d]
            moved_box[3 + d, m] = hi[t0 + sc.moved_tris[m], d]
    # Vertex i's group: items mine[:n_mine], the vertex and the items holding it not yet taken.
    degree = 0
    for r in range(n_v):
        degree = max(degree, start[items[r] + 1] - start[items[r]])
    mine = np.empty(degree + 1, np.int64)
    box = np.empty(6)
    # The near triangles, and the edges and the vertices that they own, with their boxes
    # (structure of arrays, grown when more are near): each item is tested against the boxes of
    # the kind it pairs with, with unit strides and no branch per box. An item overlaps nothing
    # that a triangle owns unless it overlaps the triangle, whose box holds the owned items'.
    near_box = np.empty((6, 256))
    near_edges = np.empty(3 * 256, np.int64)
    edge_box = np.empty((6, 3 * 256))
    near_vertices = np.empty(3 * 256, np.int64)
    vertex_box = np.empty((6, 3 * 256))
    hit = np.empty(3 * 256, np.int64)
    full = False
    for r in range(n_v):
        i = items[r]
        mine[0] = i
        n_mine = 1
        for s in range(start[i], start[i + 1]):
            k = held[s]
            if flags[k] & _TAKEN:  # by a vertex before this one
                continue
            flags[k] |= _TAKEN
            mine[n_mine] = k
            n_mine += 1
        for d in range(3):
            box[d] = lo[i, d]
            box[3 + d] = hi[i, d]
        for m in range(1, n_mine):
            for d in range(3):
                box[d] = min(box[d], lo[mine[m], d])
                box[3 + d] = max(box[3 + d], hi[mine[m], d])
        found = _near_triangles(sc, box, moved_box, moved_hit, near)
        if found > near_box.shape[1]:
            near_box = np.empty((6, 2 * found))
            near_edges = np.empty(6 * found, np.int64)
            edge_box = np.empty((6, 6 * found))
            near_vertices = np.empty(6 * found, np.int64)
            vertex_box = np.empty((6, 6 * found))
            hit = np.empty(6 * found, np.int64)
        n_edges = 0
        n_vertices = 0
        for j in range(found):
            u = near[j]
            for d in range(3):
                near_box[d, j] = lo[t0 + u, d]
                near_box[3 + d, j] = hi[t0 + u, d]
            for o in range(3):
                w = owned[u, o]
                if w < 0:
                    break
                near_vertices[n_vertices] = w
                for d in range(3):
                    vertex_box[d, n_vertices] = lo[w, d]
                    vertex_box[3 + d, n_vertices] = hi[w, d]
                n_vertices += 1
            for o in range(3, 6):
                f = owned[u, o]
                if f < 0:
                    break
                near_edges[n_edges] = f
                for d in range(3):
                    edge_box[d, n_edges] = lo[v_count + f, d]
                    edge_box[3 + d, n_edges] = hi[v_count + f, d]
                n_edges += 1
        for m in range(n_mine):
            k = mine[m]
            if k < v_count:  # vertex k against the near triangles
                n_hit = _overlapping(lo, hi, k, near_box, found, hit)
                for h in range(n_hit):
                    u = near[hit[h]]
                    a, b, c = tris[u, 0], tris[u, 1], tris[u, 2]
                    if k == a or k == b or k == c:
                        continue
                    d = _vt_listed_distance(qb, skin, thickness, k, a, b, c)
                    if d == math.inf:
                        continue
                    full = not _put_pair(vt_pairs, vt_distance, vt_rest_close, n_vt, k, u, d)
                    n_vt += 1
                    if full:
                        break
            elif k < t0:  # edge k - V against the edges the near triangles own
                e = k - v_count
                a0, a1 = edges[e, 0], edges[e, 1]
                n_hit = _overlapping(lo, hi, k, edge_box, n_edges, hit)
                for h in range(n_hit):
                    f = near_edges[hit[h]]
                    if flags[v_count + f] & _REFRESHED and f < e:
                        continue
                    b0, b1 = edges[f, 0], edges[f, 1]
                    if b0 == a0 or b0 == a1 or b1 == a0 or b1 == a1:
                        continue
                    d = _ee_listed_distance(qb, skin, thickness, a0, a1, b0, b1)
                    if d == math.inf:
                        continue
                    full = not _put_pair(ee_pairs, ee_distance, ee_rest_close, n_ee, min(e, f), max(e, f), d)
                    n_ee += 1
                    if full:
                        break
            else:  # the vertices the near triangles own against triangle k - V - E
                t = k - t0
                a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
                n_hit = _overlapping(lo, hi, k, vertex_box, n_vertices, hit)
                for h in range(n_hit):
                    w = near_vertices[hit[h]]
                    if flags[w] & _REFRESHED or w == a or w == b or w == c:
                        continue
                    d = _vt_listed_distance(qb, skin, thickness, w, a, b, c)
                    if d == math.inf:
                        continue
                    full = not _put_pair(vt_pairs, vt_distance, vt_rest_close, n_vt, w, t, d)
                    n_vt += 1
                    if full:
                        break
            if full:
                break
        if full:
            break
    for r in range(n_v, n):
        flags[items[r]] &= ~_TAKEN
    if full:
        return False
    counts[_VT_COUNT] = n_vt
    counts[_EE_COUNT] = n_ee
    return True


@njit(cache=True, inline="always")
def _ensure_lists(q_prev, q, sc) -> bool:
    """Make the pair lists valid for the path q_prev -> q and fill sc.deviation (see
    `_update_lists`). Returns False when a buffer overflowed (the substep must be repeated).

    Refreshing the lists for the predicted positions on one thread while the other runs the
    constraint sweeps (a parallel loop of two tasks), so that this check of the final positions
    mostly finds them valid, does not pay on two cores: the sweeps need both threads themselves.
    Measured on the lecture at 64 x 64 at rest: the sweeps took 545 us on one thread and 350 on
    two, and the two tasks together 580 us, against 350 us plus the refresh (240) one after the
    other; the whole lecture took 1.026 of the time (`compare_builds.py`), and on one thread 1.135:
    the predicted paths refreshed more vertices (3844 in 300 substeps, then 48 more for the final
    paths, against 3425)."""
    if sc.state[_FORCE_REBUILD] == 0.0 and _within_skins(q_prev, q, sc):
        return True
    return _update_lists(q_prev, q, sc)


@njit(cache=True, inline="always")
def _update_lists(q_prev, q, sc) -> bool:
    """Make the pair lists valid for the path q_prev -> q, on which some vertex has moved more than
    its half-skin (relative to the mean motion) since the lists were built (sc.deviation filled),
    or when sc.state asks for a rebuild: refresh them for the vertices out of their skins
    (`_refresh_lists`) or, when there are many, rebuild them. Returns False when a buffer
    overflowed (the substep must be repeated)."""
    qb, skin = sc.build_q, sc.skin
    v_count = q.shape[0]
    if sc.state[_FORCE_REBUILD] == 0.0:
        for _ in range(REFRESH_ROUNDS):
            if not _refresh_lists(q_prev, q, sc):
                break
            if _within_skins(q_prev, q, sc):
                return True
    # Rebuild about the middle of the substep's path, led ahead along the vertex's step (SKIN_LEAD);
    # each vertex's half-skin grows with its own motion in this substep (relative to the mean), so
    # the lists last a few substeps.
    m = _mean_difference(q, q_prev)
    smallest = sc.skin_min[0]
    at_mean = np.zeros(3)
    for i in range(v_count):
        _set_build(q_prev, q, qb, skin, i, m, at_mean, smallest)
    sc.state[_FORCE_REBUILD] = 0.0
    _build_lists(sc)
    if sc.counts[_OVERFLOW]:
        sc.state[_FORCE_REBUILD] = 1.0
        return False
    _within_skins(q_prev, q, sc)  # each vertex's deviation from its new build position
    return True


# --------------------------------------------------------------------------------------------
# Proximity response with friction.


@njit(cache=True, inline="always")
def _drift2(q_prev, q, qb, i, j):
    """How far vertices i and j have moved relative to each other since the build, squared [m^2]:
    the larger at the two ends of the paths q_prev -> q of |(x_i - qb_i) - (x_j - qb_j)|^2 (along
    the straight paths it is largest at an end)."""
    s0 = 0.0
    s1 = 0.0
    for d in range(3):
        r = qb[j, d] - qb[i, d]
        x = q_prev[i, d] - q_prev[j, d] + r
        y = q[i, d] - q[j, d] + r
        s0 += x * x
        s1 += y * y
    return max(s0, s1)


@njit(cache=True, inline="always")
def _stays_apart(q_prev, q, qb, vertex_triangle, i0, i1, i2, i3, distance, gap) -> bool:
    """Whether a listed pair, vertex i0 and triangle (i1, i2, i3) (vertex_triangle) or edges i0-i1
    and i2-i3, at distance [m] at the build, stays farther than gap on the paths q_prev -> q: a
    point of one side minus a point of the other is a weighted mean of the differences of their
    vertices, so the distance shrinks by at most the largest relative motion of a vertex of one
    side against one of the other. Tighter than the deviations from the cloth's mean motion where
    the pair moves together (a falling part of a cloth half of which has landed)."""
    slack = distance - gap
    if slack <= 0.0:
        return False
    if vertex_triangle:
        drift = max(
            _drift2(q_prev, q, qb, i0, i1), _drift2(q_prev, q, qb, i0, i2), _drift2(q_prev, q, qb, i0, i3)
        )
    else:
        drift = max(
            _drift2(q_prev, q, qb, i0, i2),
            _drift2(q_prev, q, qb, i0, i3),
            _drift2(q_prev, q, qb, i1, i2),
            _drift2(q_prev, q, qb, i1, i3),
        )
    return drift < slack * slack


@njit(cache=True)
def _pair_arrays(sc):
    """The arrays that the activation (`_activate_vt`, `_activate_ee`) and the failsafe's search
    (`_next_unsafe`) use, as a plain tuple (see `_grid_arrays`)."""
    return (
        sc.thickness,
        sc.deviation,
        sc.tri_indices,
        sc.edge_indices,
        sc.rest_q,
        sc.build_q,
        sc.vt_pairs,
        sc.vt_distance,
        sc.vt_rest_close,
        sc.ee_pairs,
        sc.ee_distance,
        sc.ee_rest_close,
        sc.active,
        sc.active_ref,
        sc.failsafe_pass,
    )


@njit(cache=True)
def _activate_vt(q_prev, q, g, k0, k1) -> int:
    """The listed vertex-triangle pairs k0 <= k < k1 that may be closer than thickness this
    substep, with their reference normals from the start positions, into rows k0, k0 + 1, ... of
    active and active_ref (in list order). Returns how many. g: the `_pair_arrays` tuple."""
    thickness_, dev, tris, _, rest_q, qb, vt_pairs, vt_distance, vt_rest_close = g[:9]
    active, active_ref = g[12], g[13]
    thickness = thickness_[0]
    n = k0
    for k in range(k0, k1):
        if vt_rest_close[k] == 1:
            continue
        v, t = vt_pairs[k, 0], vt_pairs[k, 1]
        a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
        if vt_distance[k] - dev[v] - max(dev[a], dev[b], dev[c]) >= thickness:
            continue
        if _stays_apart(q_prev, q, qb, True, v, a, b, c, vt_distance[k], thickness):
            continue
        if vt_rest_close[k] == _UNKNOWN:
            vt_rest_close[k] = _vt_distance(rest_q, v, a, b, c) < thickness
            if vt_rest_close[k] == 1:
                continue
        pa = _row(q_prev, a)
        nrm = cross3(sub3(_row(q_prev, b), pa), sub3(_row(q_prev, c), pa))
        ln = math.sqrt(dot3(nrm, nrm))
        if ln * ln < _TINY:
            continue
        side = dot3(sub3(_row(q_prev, v), pa), nrm) / ln
        if abs(side) < 1e-6 * thickness:  # on the plane at the start: take the side it is on now
            pa_now = _row(q, a)
            nrm_now = cross3(sub3(_row(q, b), pa_now), sub3(_row(q, c), pa_now))
            side = dot3(sub3(_row(q, v), pa_now), nrm_now)
        sign = 1.0 if side >= 0.0 else -1.0
        active[n] = k
        for d in range(3):
            active_ref[n, d] = sign * nrm[d] / ln
        n += 1
    return n - k0


@njit(cache=True)
def _activate_ee(q_prev, q, g, k0, k1, row0) -> int:
    """The same for the listed edge-edge pairs k0 <= k < k1, into rows row0 + k0, ... (entries
    -1 - k)."""
    thickness_, dev, _, edges, rest_q, qb, _, _, _, ee_pairs, ee_distance, ee_rest_close = g[:12]
    active, active_ref = g[12], g[13]
    thickness = thickness_[0]
    n = row0 + k0
    for k in range(k0, k1):
        if ee_rest_close[k] == 1:
            continue
        e, f = ee_pairs[k, 0], ee_pairs[k, 1]
        a0, a1, b0, b1 = edges[e, 0], edges[e, 1], edges[f, 0], edges[f, 1]
        if ee_distance[k] - max(dev[a0], dev[a1]) - max(dev[b0], dev[b1]) >= thickness:
            continue
        if _stays_apart(q_prev, q, qb, False, a0, a1, b0, b1, ee_distance[k], thickness):
            continue
        if ee_rest_close[k] == _UNKNOWN:
            ee_rest_close[k] = _ee_distance(rest_q, a0, a1, b0, b1) < thickness
            if ee_rest_close[k] == 1:
                continue
        x0, x1, y0, y1 = _row(q_prev, a0), _row(q_prev, a1), _row(q_prev, b0), _row(q_prev, b1)
        d2, s, t = segment_segment_closest(x0, x1, y0, y1)
        r = (
            x0[0] + s * (x1[0] - x0[0]) - y0[0] - t * (y1[0] - y0[0]),
            x0[1] + s * (x1[1] - x0[1]) - y0[1] - t * (y1[1] - y0[1]),
            x0[2] + s * (x1[2] - x0[2]) - y0[2] - t * (y1[2] - y0[2]),
        )
        if d2 < (1e-6 * thickness) ** 2:  # touching at the start: use the edges' common normal
            r = cross3(sub3(x1, x0), sub3(y1, y0))
            d2 = dot3(r, r)
            if d2 < _TINY:
                continue
        ln = math.sqrt(d2)
        active[n] = -1 - k
        for d in range(3):
            active_ref[n, d] = r[d] / ln
        n += 1
    return n - row0 - k0


_ACTIVATE_CHUNKS = 32
"""`_activate` tests each kind of listed pair in this many chunks, in parallel (a fixed split, so
the same active pairs in the same order on any number of threads). A power of two (`_spread`)."""


@njit(cache=True, parallel=True)
def _activate(q_prev, q, sc) -> tuple[int, int]:
    """Collect the pairs that may be closer than thickness this substep and their reference normal
    from the start positions. Returns (vertex-triangle entries, all entries): edge-edge entries follow
    the vertex-triangle ones and hold -1 - (index of the edge-edge pair).

    The chunks of each list are tested in parallel, each into the rows of its own pairs
    (`_activate_vt`, `_activate_ee`), and then moved down, in chunk order, to follow one another:
    the order of the lists, whatever the thread count. Measured on the lecture at 64 x 64, two
    threads, against the serial loop it replaced: 0.63 of the time at frame 11 (29 thousand pairs
    listed, 7 thousand active), 0.70-0.79 at frames 30 and 45 (4-6 thousand listed); the whole
    lecture 0.98 (compare_builds, bitwise equal). Lists of fewer than ACTIVATE_PARALLEL_MIN pairs
    in all are each one chunk, on the calling thread (the same rows)."""
    g = _pair_arrays(sc)
    n_vt_listed, n_ee_listed = sc.counts[_VT_COUNT], sc.counts[_EE_COUNT]
    chunks = _ACTIVATE_CHUNKS
    first = np.zeros(2 * chunks, np.int64)  # each chunk's first row, and how many it found
    found = np.zeros(2 * chunks, np.int64)
    # Task 2i tests a chunk of the vertex-triangle list, task 2i + 1 the same chunk of the edge-edge
    # list: the threads' contiguous shares of the tasks then hold as many of each, and the chunks
    # from all over the lists (`_spread`).
    if n_vt_listed + n_ee_listed < ACTIVATE_PARALLEL_MIN:  # each list in one chunk, the same rows
        z = np.int64(0)
        found[0] = _activate_vt(q_prev, q, g, z, n_vt_listed)
        first[chunks] = n_vt_listed
        found[chunks] = _activate_ee(q_prev, q, g, z, n_ee_listed, n_vt_listed)
    else:
        for task in prange(2 * chunks):
            j = np.int64(task)  # not a prange index (see clothsim.kernel_cache)
            c = _spread(j // 2, chunks)
            if j % 2 == 0:
                k0, k1 = c * n_vt_listed // chunks, (c + 1) * n_vt_listed // chunks
                first[c] = k0
                found[c] = _activate_vt(q_prev, q, g, k0, k1)
            else:
                k0, k1 = c * n_ee_listed // chunks, (c + 1) * n_ee_listed // chunks
                first[chunks + c] = n_vt_listed + k0
                found[chunks + c] = _activate_ee(q_prev, q, g, k0, k1, n_vt_listed)
    active, active_ref, active_lambda = sc.active, sc.active_ref, sc.active_lambda
    n = 0
    n_vt = 0
    for j in range(2 * chunks):
        for r in range(first[j], first[j] + found[j]):  # r >= n: moving rows down in order is safe
            active[n] = active[r]
            for d in range(3):
                active_ref[n, d] = active_ref[r, d]
            active_lambda[n] = 0.0
            n += 1
        if j == chunks - 1:
            n_vt = n
    return n_vt, n


@njit(cache=True, inline="always")
def _vt_geometry(q, v, a, b, c, ref):
    """Signed distance [m] of vertex v above triangle abc along the normal oriented like ref, the
    normal, and the barycentric weights of v's projection (inside = all >= 0)."""
    pa = _row(q, a)
    ab, ac, ap = sub3(_row(q, b), pa), sub3(_row(q, c), pa), sub3(_row(q, v), pa)
    nrm = cross3(ab, ac)
    n2 = dot3(nrm, nrm)
    if n2 < _TINY:
        return np.inf, (0.0, 0.0, 0.0), 0.0, 0.0, 0.0
    inv = 1.0 / math.sqrt(n2)
    n = (nrm[0] * inv, nrm[1] * inv, nrm[2] * inv)
    if dot3(n, (ref[0], ref[1], ref[2])) < 0.0:
        n = (-n[0], -n[1], -n[2])
    sd = dot3(ap, n)
    wc = dot3(cross3(ab, ap), nrm) / n2
    wb = dot3(cross3(ap, ac), nrm) / n2
    return sd, n, 1.0 - wb - wc, wb, wc


@njit(cache=True, inline="always")
def _ee_geometry(q, a0, a1, b0, b1, ref):
    """Signed distance [m] between edges a0-a1 and b0-b1 along their closest-point direction
    oriented like ref (negative when they have passed through each other), the normal, and s, t."""
    x0, x1, y0, y1 = _row(q, a0), _row(q, a1), _row(q, b0), _row(q, b1)
    d2, s, t = segment_segment_closest(x0, x1, y0, y1)
    diff = (
        x0[0] + s * (x1[0] - x0[0]) - y0[0] - t * (y1[0] - y0[0]),
        x0[1] + s * (x1[1] - x0[1]) - y0[1] - t * (y1[1] - y0[1]),
        x0[2] + s * (x1[2] - x0[2]) - y0[2] - t * (y1[2] - y0[2]),
    )
    r = (ref[0], ref[1], ref[2])
    along = dot3(diff, r)
    if along > 0.0 and d2 > _TINY:
        dist = math.sqrt(d2)
        return dist, (diff[0] / dist, diff[1] / dist, diff[2] / dist), s, t
    return along, r, s, t


@njit(cache=True, inline="always")
def _pair_displacement(q, q_prev, i0, i1, i2, i3, c0, c1, c2, c3, d):
    """Component d of the relative displacement sum_i c_i (q_i - q_prev_i) of a pair [m]."""
    return (
        c0 * (q[i0, d] - q_prev[i0, d])
        + c1 * (q[i1, d] - q_prev[i1, d])
        + c2 * (q[i2, d] - q_prev[i2, d])
        + c3 * (q[i3, d] - q_prev[i3, d])
    )


@njit(cache=True, inline="always")
def _height(q, i, ref):
    """Vertex i's position along the unit vector ref [m]."""
    return q[i, 0] * ref[0] + q[i, 1] * ref[1] + q[i, 2] * ref[2]


@njit(cache=True)
def _apply_pairs(q, q_prev, inv_mass, touched, sc, n_vt, n_all, friction_pass):
    """One Gauss-Seidel pass over the active pairs (normal correction), or the friction pass.

    Two tests come before a pair's geometry and skip only pairs that the rest of the pass would
    skip too: the friction pass passes over the pairs that no normal pass corrected (most of
    them), and a normal pass over
    those whose sides are farther apart along the pair's reference normal than the thickness (by
    _PLANE_MARGIN more, for the rounding of float32 positions): every point of the one side is
    then that far above every point of the other, so the vertex is above its triangle by more
    than the thickness wherever it projects into it, and the edges' closest points are farther
    apart than it on the reference side.

    A later pass that tests only the pairs with a vertex that a pass before it moved (exact: the
    others are as the pass before left them, uncorrected) does not pay: on the lecture at 64 x 64
    at rest the first pass corrected 73 of 2440 active pairs, but their vertices belong to 2170
    of them (the active pairs crowd about the few vertices of the contacts)."""
    thickness = sc.thickness[0]
    clear = thickness * (1.0 + _PLANE_MARGIN)
    mu = sc.friction[0]
    tris, edges = sc.tri_indices, sc.edge_indices
    vt_pairs, ee_pairs = sc.vt_pairs, sc.ee_pairs
    active, active_ref, active_lambda = sc.active, sc.active_ref, sc.active_lambda
    corrections = 0
    for j in range(n_all):
        if friction_pass and active_lambda[j] <= 0.0:
            continue
        k = active[j]
        ref = active_ref[j]
        vertex_triangle = j < n_vt
        if vertex_triangle:
            tri = vt_pairs[k, 1]
            i0, i1, i2, i3 = vt_pairs[k, 0], tris[tri, 0], tris[tri, 1], tris[tri, 2]
        else:
            e, f = ee_pairs[-1 - k, 0], ee_pairs[-1 - k, 1]
            i0, i1, i2, i3 = edges[e, 0], edges[e, 1], edges[f, 0], edges[f, 1]
        if not friction_pass:
            h0, h1 = _height(q, i0, ref), _height(q, i1, ref)
            h2, h3 = _height(q, i2, ref), _height(q, i3, ref)
            if (h0 - max(h1, h2, h3) if vertex_triangle else min(h0, h1) - max(h2, h3)) >= clear:
                continue
        if vertex_triangle:
            sd, n, wa, wb, wc = _vt_geometry(q, i0, i1, i2, i3, ref)
            if wa < 0.0 or wb < 0.0 or wc < 0.0:
                continue
            c0, c1, c2, c3 = 1.0, -wa, -wb, -wc
        else:
            sd, n, sa, sb = _ee_geometry(q, i0, i1, i2, i3, ref)
            c0, c1, c2, c3 = 1.0 - sa, sa, sb - 1.0, -sb
        w0, w1, w2, w3 = inv_mass[i0], inv_mass[i1], inv_mass[i2], inv_mass[i3]
        weight = c0 * c0 * w0 + c1 * c1 * w1 + c2 * c2 * w2 + c3 * c3 * w3
        if weight <= 0.0:
            continue
        if not friction_pass:
            if sd >= thickness:
                continue
            # C(x) = sum_i c_i x_i . n - thickness >= 0 (PBD inequality constraint, zero compliance).
            lam = (thickness - sd) / weight
            active_lambda[j] += lam
            for d in range(3):
                q[i0, d] += w0 * c0 * lam * n[d]
                q[i1, d] += w1 * c1 * lam * n[d]
                q[i2, d] += w2 * c2 * lam * n[d]
                q[i3, d] += w3 * c3 * lam * n[d]
            touched[i0] = touched[i1] = touched[i2] = touched[i3] = 1
            corrections += 1
            continue
        lam = active_lambda[j]
        # Coulomb friction on the relative displacement of the substep (as in clothsim.contact),
        # distributed like the normal correction (Macklin et al. 2014, section 6.1).
        r0 = _pair_displacement(q, q_prev, i0, i1, i2, i3, c0, c1, c2, c3, 0)
        r1 = _pair_displacement(q, q_prev, i0, i1, i2, i3, c0, c1, c2, c3, 1)
        r2 = _pair_displacement(q, q_prev, i0, i1, i2, i3, c0, c1, c2, c3, 2)
        rn = r0 * n[0] + r1 * n[1] + r2 * n[2]
        rel = (r0 - rn * n[0], r1 - rn * n[1], r2 - rn * n[2])
        slip = math.sqrt(dot3(rel, rel))
        if slip * slip < _TINY:
            continue
        limit = mu * lam * weight
        scale = (1.0 if slip <= limit else limit / slip) / weight
        for d in range(3):
            q[i0, d] -= w0 * c0 * scale * rel[d]
            q[i1, d] -= w1 * c1 * scale * rel[d]
            q[i2, d] -= w2 * c2 * scale * rel[d]
            q[i3, d] -= w3 * c3 * scale * rel[d]
    sc.counts[_CONTACTS] += corrections


@njit(cache=True)
def _finite(q) -> bool:
    for i in range(q.shape[0]):
        if not (math.isfinite(q[i, 0]) and math.isfinite(q[i, 1]) and math.isfinite(q[i, 2])):
            return False
    return True


@njit(cache=True)
def solve_self_contacts(q_prev, q, inv_mass, touched, sc):
    """Push apart every vertex-triangle and edge-edge pair closer than the thickness, with friction.

    q_prev: positions at the start of the substep [m], (V, 3); q: positions after the solver's
    constraint or force stage [m], (V, 3), changed in place. touched (V,) uint8 is set to 1 for
    every particle moved. Returns False when a buffer overflowed (see `SelfCollision.needs_retry`).
    """
    if sc.enabled[0] == 0 or not _finite(q):  # a blown-up simulation is the caller's to report
        return True
    if not _ensure_lists(q_prev, q, sc):
        return False
    n_vt, n_all = _activate(q_prev, q, sc)
    for _ in range(SELF_CONTACT_ITERATIONS):
        _apply_pairs(q, q_prev, inv_mass, touched, sc, n_vt, n_all, np.bool_(False))
    if sc.friction[0] > 0.0:
        _apply_pairs(q, q_prev, inv_mass, touched, sc, n_vt, n_all, np.bool_(True))
    return True


# --------------------------------------------------------------------------------------------
# Continuous detection and failsafe.


@njit(cache=True, inline="always")
def _mean_displacement(q_prev, q, i0, i1, i2, i3):
    """Mean displacement [m] of four vertices over the substep, as a 3-tuple."""
    return (
        0.25 * _pair_displacement(q, q_prev, i0, i1, i2, i3, 1.0, 1.0, 1.0, 1.0, 0),
        0.25 * _pair_displacement(q, q_prev, i0, i1, i2, i3, 1.0, 1.0, 1.0, 1.0, 1),
        0.25 * _pair_displacement(q, q_prev, i0, i1, i2, i3, 1.0, 1.0, 1.0, 1.0, 2),
    )


@njit(cache=True, inline="always")
def _relative_displacement(q_prev, q, i, m0, m1, m2):
    x0 = q[i, 0] - q_prev[i, 0] - m0
    x1 = q[i, 1] - q_prev[i, 1] - m1
    x2 = q[i, 2] - q_prev[i, 2] - m2
    return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


@njit(cache=True, inline="always")
def _pair_distance_at(q_prev, q, vertex_triangle, i0, i1, i2, i3, t):
    """Distance [m] at time t of the path q_prev -> q between vertex i0 and triangle (i1, i2, i3)
    (vertex_triangle) or between edges i0-i1 and i2-i3."""
    p0, p1 = _lerp(q_prev, q, i0, t), _lerp(q_prev, q, i1, t)
    p2, p3 = _lerp(q_prev, q, i2, t), _lerp(q_prev, q, i3, t)
    if vertex_triangle:
        return _point_triangle_distance(p0, p1, p2, p3)
    return _segment_distance(p0, p1, p2, p3)


@njit(cache=True)
def _pair_ccd(q_prev, q, vertex_triangle, i0, i1, i2, i3, gap) -> float:
    """Additive CCD of a vertex-triangle pair (vertex i0, triangle i1 i2 i3) or an edge-edge pair
    (i0-i1, i2-i3) on the path q_prev -> q (t from 0 to 1).

    Returns 1.0 when they stay apart by min(gap, CCD_SEPARATION * d0) all along, else a time t < 1
    up to which they certainly do (where they come that close, or the step budget ran out)."""
    # Bound on the rate of change of the distance (Li et al. 2021, eq. 8): relative to the mean
    # displacement m, the largest |d_j - m| of one side plus that of the other.
    m0, m1, m2 = _mean_displacement(q_prev, q, i0, i1, i2, i3)
    r0 = _relative_displacement(q_prev, q, i0, m0, m1, m2)
    r1 = _relative_displacement(q_prev, q, i1, m0, m1, m2)
    r2 = _relative_displacement(q_prev, q, i2, m0, m1, m2)
    r3 = _relative_displacement(q_prev, q, i3, m0, m1, m2)
    rate = r0 + max(r1, r2, r3) if vertex_triangle else max(r0, r1) + max(r2, r3)
    if rate <= 0.0:
        return 1.0
    dist = _pair_distance_at(q_prev, q, vertex_triangle, i0, i1, i2, i3, 0.0)
    if dist <= 0.0:
        return 1.0  # touching already at the start: nothing this stage can restore
    target = min(gap, CCD_SEPARATION * dist)
    t = 0.0
    for _ in range(CCD_MAX_ITERATIONS):
        if dist <= target:
            return t
        # Li et al. 2021, eq. 10: no closer than target within (dist - target) / rate.
        step = (dist - target) / rate
        if t + step >= 1.0:
            return 1.0
        t += step
        dist = _pair_distance_at(q_prev, q, vertex_triangle, i0, i1, i2, i3, t)
    return t


@njit(cache=True, inline="always")
def _shorten(q, q_prev, inv_mass, alpha, touched, changed, i, beta, pass_index) -> bool:
    """Scale free vertex i's step of this substep, q - q_prev, by beta < 1 (alpha[i] is the product
    of the factors so far; below FAILSAFE_MIN_STEP the vertex goes back to its start). True when
    the step got shorter."""
    if inv_mass[i] == 0.0 or alpha[i] == 0.0:
        return False
    new = alpha[i] * beta
    factor = beta if new >= FAILSAFE_MIN_STEP else 0.0
    alpha[i] = new if new >= FAILSAFE_MIN_STEP else 0.0
    for d in range(3):
        q[i, d] = q_prev[i, d] + factor * (q[i, d] - q_prev[i, d])
    changed[i] = pass_index
    touched[i] = 1
    return True


@njit(cache=True)
def _project_out_of_colliders(q_prev, q, inv_mass, changed, pass_index, sc, stack):
    """Project every free vertex that the failsafe moved in this pass (changed == pass_index) out
    of the colliders' offset surfaces, without friction (`clothsim.contact.resolve_contact` on its
    path q_prev -> q): a shortened step ends on a chord between two points outside a collider,
    which may dip into a curved one."""
    colliders = sc.colliders
    for i in range(q.shape[0]):
        if changed[i] != pass_index or inv_mass[i] == 0.0:
            continue
        for c in range(colliders.kind.shape[0]):
            reach = sc.contact_thickness[0] + colliders.params[c, P_THICKNESS]
            moved, y0, y1, y2 = resolve_contact(
                colliders,
                c,
                q_prev[i, 0],
                q_prev[i, 1],
                q_prev[i, 2],
                q[i, 0],
                q[i, 1],
                q[i, 2],
                reach,
                0.0,
                stack,
            )
            if moved:
                q[i, 0], q[i, 1], q[i, 2] = y0, y1, y2


_FAILSAFE_CHUNKS = 64
"""The failsafe's first pass looks for the first listed pair it stops short in this many chunks of
the lists, in parallel (`_first_unsafe`). A power of two (`_spread`)."""


@njit(cache=True)
def _next_unsafe(q_prev, q, g, k0, k1, n_vt, p, first):
    """The first listed pair k0 <= k < k1 (vertex-triangle pairs k < n_vt, then the edge-edge ones)
    that pass p of the failsafe stops short: pass first tests the pairs that may come within the
    CCD gap on the paths q_prev -> q, a later pass the pairs of the vertices that the pass before
    stopped short. Returns (k, the time up to which the pair is safe, its vertices (i0, i1, i2, i3):
    vertex and triangle or edge and edge), k = k1 when there is none. g: `_pair_arrays`."""
    thickness_, dev, tris, edges, _, qb, vt_pairs, vt_distance, _, ee_pairs, ee_distance = g[:11]
    changed = g[14]
    gap = CCD_GAP_FACTOR * thickness_[0]
    for k in range(k0, k1):
        # `bound`: the pair's distance at the build less the deviations. (A shared per-pair helper
        # taking the arrays kept Numba's reference counting on every call, even inlined: the
        # lecture's run 3x slower.)
        vertex_triangle = k < n_vt
        if vertex_triangle:
            i0, t = vt_pairs[k, 0], vt_pairs[k, 1]
            i1, i2, i3 = tris[t, 0], tris[t, 1], tris[t, 2]
            distance = vt_distance[k]
            bound = distance - dev[i0] - max(dev[i1], dev[i2], dev[i3])
        else:
            e, f = ee_pairs[k - n_vt, 0], ee_pairs[k - n_vt, 1]
            i0, i1, i2, i3 = edges[e, 0], edges[e, 1], edges[f, 0], edges[f, 1]
            distance = ee_distance[k - n_vt]
            bound = distance - max(dev[i0], dev[i1]) - max(dev[i2], dev[i3])
        if p == first:
            if bound > gap or _stays_apart(q_prev, q, qb, vertex_triangle, i0, i1, i2, i3, distance, gap):
                continue
        elif max(changed[i0], changed[i1], changed[i2], changed[i3]) != p - 1:
            continue
        safe = _pair_ccd(q_prev, q, vertex_triangle, i0, i1, i2, i3, gap)
        if safe < 1.0:
            return k, safe, np.int64(i0), np.int64(i1), np.int64(i2), np.int64(i3)
    return k1, 1.0, np.int64(0), np.int64(0), np.int64(0), np.int64(0)


@njit(cache=True, parallel=True)
def _first_unsafe(q_prev, q, g, n_vt, n, first) -> int:
    """`_next_unsafe` of the failsafe's first pass over all n listed pairs, searched in parallel
    chunks: the first pair it stops short, n when there is none. The pairs before it are left as
    they are, on any number of threads, so the pass goes on from it one pair after another. Most
    substeps stop no vertex: the pass is then this search alone. Fewer than FAILSAFE_PARALLEL_MIN
    pairs are searched in one pass on the calling thread."""
    if n < FAILSAFE_PARALLEL_MIN:
        return _next_unsafe(q_prev, q, g, np.int64(0), n, n_vt, first, first)[0]
    chunks = _FAILSAFE_CHUNKS
    found = np.empty(chunks, np.int64)
    for i in prange(chunks):
        c = _spread(np.int64(i), chunks)  # not a prange index (see clothsim.kernel_cache)
        k0, k1 = c * n // chunks, (c + 1) * n // chunks
        k = _next_unsafe(q_prev, q, g, k0, k1, n_vt, first, first)[0]
        found[c] = k if k < k1 else n
    return found.min()


@njit(cache=True, inline="always")
def _failsafe_passes(q_prev, q, inv_mass, touched, sc, stack, first) -> tuple[bool, int, bool]:
    """Passes first, first + 1, ... of the failsafe (at most FAILSAFE_MAX_PASSES): the first
    tests every listed pair that may come within the CCD gap on the paths q_prev -> q, each later
    one the pairs of the vertices the pass before stopped short (`_next_unsafe`). Returns
    (whether a pass changed nothing, the last pass, whether any vertex was stopped short)."""
    g = _pair_arrays(sc)
    n_vt = sc.counts[_VT_COUNT]
    n = n_vt + sc.counts[_EE_COUNT]
    changed, alpha = sc.failsafe_pass, sc.failsafe_step
    any_change = False
    for p in range(first, first + FAILSAFE_MAX_PASSES):
        change = False
        k = _first_unsafe(q_prev, q, g, n_vt, n, first) if p == first else np.int64(0)
        while k < n:
            k, safe, i0, i1, i2, i3 = _next_unsafe(q_prev, q, g, k, n, n_vt, p, first)
            if k == n:
                break
            beta = CCD_BACKOFF * safe
            for i in (i0, i1, i2, i3):
                change |= _shorten(q, q_prev, inv_mass, alpha, touched, changed, i, beta, p)
            k += 1
        if not change:
            return True, p, any_change
        _project_out_of_colliders(q_prev, q, inv_mass, changed, p, sc, stack)
        any_change = True
    return False, first + FAILSAFE_MAX_PASSES - 1, any_change


@njit(cache=True)
def prevent_self_crossing(q_prev, q, inv_mass, touched, sc):
    """Continuous detection on the straight paths q_prev -> q; the free vertices of every pair that
    would come too close stop short, at CCD_BACKOFF times the time up to which the pair is safe
    (in place on q), are projected out of the colliders, and the pairs they belong to are tested
    again, until none is left.

    The paths stay straight (a vertex only ever shortens its own step, or is pushed out of a
    collider, and is then tested again on its new path), so a pair that passes the test on the
    final paths cannot cross; starting from an intersection-free q_prev, q is intersection-free
    too. The lists hold every pair that can come close on paths whose ends keep within the skins;
    a vertex stopped short falls behind the cloth's mean motion, so when that takes it out of its
    skin, the lists are rebuilt for the paths as they now are and tested again (at most
    FAILSAFE_REBUILDS times; then every free vertex stays at its start). Must be the last change
    to q in a substep. A q that is not finite (a blown-up simulation) is left alone, for the caller
    to report. Returns False when a buffer overflowed.
    """
    if sc.enabled[0] == 0:
        return True
    # The longest step it was given, for the caller's blow-up check: a failsafe that stopped every
    # vertex of an exploding cloth would otherwise hide the explosion.
    peak = 0.0
    for i in range(q.shape[0]):
        if inv_mass[i] == 0.0:
            continue
        s = 0.0
        for d in range(3):
            x = q[i, d] - q_prev[i, d]
            s += x * x
        if not s <= peak * peak:  # also true for NaN
            if not math.isfinite(s):
                sc.state[_PEAK_STEP] = np.inf
                return True
            peak = math.sqrt(s)
    sc.state[_PEAK_STEP] = max(sc.state[_PEAK_STEP], peak)
    if not _ensure_lists(q_prev, q, sc):
        return False
    changed, alpha = sc.failsafe_pass, sc.failsafe_step
    changed[:] = 0
    alpha[:] = 1.0
    stack = query_stack()
    any_change = False
    settled = False
    last = 0
    for attempt in range(FAILSAFE_REBUILDS + 1):
        settled, last, change = _failsafe_passes(q_prev, q, inv_mass, touched, sc, stack, last + 1)
        any_change |= change
        if not settled or not change or _within_skins(q_prev, q, sc):
            break
        if attempt == FAILSAFE_REBUILDS:
            settled = False
            break
        if not _update_lists(q_prev, q, sc):
            return False
    if not settled:
        # No fixed point within the pass budget: the start state is intersection-free, use it
        # (out of the colliders at their end pose).
        last += 1
        for i in range(q.shape[0]):
            alpha[i] = 1.0
            _shorten(q, q_prev, inv_mass, alpha, touched, changed, i, 0.0, last)
        _project_out_of_colliders(q_prev, q, inv_mass, changed, last, sc, stack)
        sc.counts[_ALL_REVERTED] += 1
    if any_change:
        sc.counts[_FAILSAFE] += 1
        for i in range(q.shape[0]):
            if changed[i] != 0:
                sc.counts[_REVERTED] += 1
    return True


# --------------------------------------------------------------------------------------------
# Python side: allocation and growth.


def cloth_edges(tri_indices: np.ndarray) -> np.ndarray:
    """Unique edges (E, 2) int32 of a triangle mesh, each as (lower index, higher index), sorted."""
    t = np.asarray(tri_indices, np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0).astype(np.int32)


def owned_items(tri_indices: np.ndarray, edge_indices: np.ndarray, vertex_count: int) -> np.ndarray:
    """(T, 6) int32: the vertices (columns 0-2) and the edges (columns 3-5, rows of edge_indices)
    whose first triangle is this one, each kind followed by -1s (see `SelfCollisionArrays.owned`)."""
    tris = np.asarray(tri_indices, np.int64)
    owned = np.full((len(tris), 6), -1, np.int32)
    if len(tris) == 0:
        return owned
    corners = tris.ravel()  # triangle t holds corners 3t, 3t + 1, 3t + 2
    _, first = np.unique(corners, return_index=True)
    owned.reshape(-1)[(first // 3) * 6 + first % 3] = corners[first]
    sides = np.sort(np.stack([tris, np.roll(tris, -1, axis=1)], axis=2), axis=2).reshape(-1, 2)
    key = sides[:, 0] * max(vertex_count, 1) + sides[:, 1]
    edge_key = edge_indices[:, 0].astype(np.int64) * max(vertex_count, 1) + edge_indices[:, 1]
    _, first = np.unique(key, return_index=True)  # sorted keys: the same order as edge_indices
    owned.reshape(-1)[(first // 3) * 6 + 3 + first % 3] = np.searchsorted(edge_key, key[first])
    # Each kind's items first, then the -1s: a loop over them stops at the first -1.
    owned[:, :3] = -np.sort(-owned[:, :3], axis=1)
    owned[:, 3:] = -np.sort(-owned[:, 3:], axis=1)
    return owned


def neighbour_pairs(tri_indices: np.ndarray, edge_indices: np.ndarray, owned: np.ndarray):
    """(vertex-triangle (N, 2) int32, edge-edge (M, 2) int32): every pair of items sharing no vertex
    that two triangles sharing a vertex own (see `SelfCollisionArrays.neighbour_vt`): each
    triangle's owned vertices against the other triangle, the owned edges of one against those of
    the other (as (lower, higher) edge). In the order of the triangle pairs (lower triangle, then
    higher), each pair's items in the order of `owned`, so that neighbouring rows read
    neighbouring vertices."""
    tris = np.asarray(tri_indices, np.int64)
    none = (np.zeros((0, 2), np.int32), np.zeros((0, 2), np.int32))
    if len(tris) < 2:
        return none
    # The triangle pairs that share a vertex: the corners sorted by vertex, each against the
    # corners of the same vertex after it, then the pairs made unique.
    corners = tris.ravel()
    order = np.argsort(corners, kind="stable")
    vertex, holder = corners[order], order // 3
    pairs = []
    for offset in range(1, len(corners)):
        same = vertex[offset:] == vertex[:-offset]
        if not same.any():
            break
        pairs.append(np.stack([holder[:-offset][same], holder[offset:][same]], axis=1))
    if not pairs:
        return none
    pairs = np.sort(np.concatenate(pairs), axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]  # a degenerate triangle holds a vertex twice
    key = np.sort(pairs[:, 0] * len(tris) + pairs[:, 1])  # by t1 (< t2), then t2
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]
    t1, t2 = key // len(tris), key % len(tris)
    owned = np.asarray(owned, np.int64)

    def holds(t, v):  # whether triangle t holds vertex v (arrays of equal length)
        return (tris[t] == v[:, None]).any(axis=1)

    # Vertex-triangle: t1's vertices against t2, then t2's against t1, for each triangle pair.
    rank, vt = [], []
    for side, (ta, tb) in enumerate(((t1, t2), (t2, t1))):
        for o in range(3):
            v = owned[ta, o]
            keep = (v >= 0) & ~holds(tb, np.maximum(v, 0))
            rank.append(np.nonzero(keep)[0] * 6 + side * 3 + o)
            vt.append(np.stack([v[keep], tb[keep]], axis=1))
    vt = np.concatenate(vt)[np.argsort(np.concatenate(rank), kind="stable")]
    # Edge-edge: each edge t1 owns against each edge t2 owns.
    edges = np.asarray(edge_indices, np.int64)
    rank, ee = [], []
    for o1 in range(3):
        for o2 in range(3):
            e, f = owned[t1, 3 + o1], owned[t2, 3 + o2]
            keep = (e >= 0) & (f >= 0)
            a, b = edges[np.maximum(e, 0)], edges[np.maximum(f, 0)]
            keep &= (a[:, :, None] != b[:, None, :]).all(axis=(1, 2))
            rank.append(np.nonzero(keep)[0] * 9 + o1 * 3 + o2)
            ee.append(np.sort(np.stack([e[keep], f[keep]], axis=1), axis=1))
    ee = np.concatenate(ee)[np.argsort(np.concatenate(rank), kind="stable")]
    return vt.astype(np.int32), ee.astype(np.int32)


def vertex_items(tri_indices: np.ndarray, edge_indices: np.ndarray, vertex_count: int):
    """(start (V + 1,) int64, items (2 E + 3 T,) int32): the edges and triangles that hold each
    vertex, as item indices (V + edge, V + E + triangle), in increasing order; vertex i's are
    items[start[i]:start[i + 1]] (see `SelfCollisionArrays.vertex_items`)."""
    v, e, t = vertex_count, len(edge_indices), len(tri_indices)
    edges, tris = np.asarray(edge_indices, np.int64), np.asarray(tri_indices, np.int64)
    holder = np.concatenate([edges.ravel(), tris.ravel()])
    item = np.concatenate([v + np.repeat(np.arange(e), 2), v + e + np.repeat(np.arange(t), 3)])
    order = np.argsort(holder, kind="stable")
    start = np.zeros(v + 1, np.int64)
    np.cumsum(np.bincount(holder, minlength=v), out=start[1:])
    return start, item[order].astype(np.int32)


def skin_floor(rest_q: np.ndarray, tri_indices: np.ndarray, thickness: float) -> float:
    """The smallest half-skin [m] of a vertex: the one whose reach (thickness plus two half-skins)
    is SKIN_GAP_FRACTION of the median triangle altitude at rest, kept between half of
    SKIN_MIN_FACTOR and half of SKIN_COARSE_FACTOR times the thickness; where even the smallest
    would reach across, half of SKIN_FINE_FACTOR times the thickness. That altitude is the rest
    distance of the nearest primitives that share no vertex (a vertex across an edge from a
    triangle: spacing / sqrt 2 on a grid). A longer skin keeps the lists valid for more substeps;
    one that reaches across that gap lists every rest neighbour, which every substep then scans.

    Measured (one run each, alternated): the lecture's first 1.5 s at 64 x 64, 6.4 / 5.0 s with a
    skin of 1.0 thickness everywhere against 5.4 / 4.0 s with 1.5 (rebuilds 509 -> 398) and
    5.9 / 5.3 s with 2.0, whose reach crosses the gap (the lists grew from 6.3 to 34 thousand
    pairs); the pile's first 0.5 s at 64 x 64, self-collision 5.6 -> 4.1 ms per substep (rebuilds
    406 -> 236). A skin shorter than one thickness that keeps the reach short of the gap, against
    1.0 that lists every rest neighbour: the lecture at 128 x 128 (cotton, 4 mm, gap 5.6 mm), 44
    frames in 20.1-20.3 s against 38.1-38.4 s (two runs each; at rest 1.2 instead of 183 thousand
    vertex-triangle pairs listed; measured again over frames 2-40: 19.0 against 28.7 s, with 180 and
    412 thousand vertex-triangle and edge-edge pairs listed at the end); leather (6 mm) at 64 x 64
    (gap 11.1 mm), 59 frames in 2.37-2.43 s against 3.37-3.53 s; the pile at 128 x 128, 30.3-30.7
    against 26.4-31.6 ms per substep (noise; rebuilds 245 -> 433). Where no skin keeps the reach
    short of the gap, a short one only rebuilds more often: the pile's first 0.4 s at 256 x 256 (gap
    2.8 mm), 269 ms per substep with a quarter of the thickness against 242 with 1.0 (rebuilds
    182 -> 313). At 128 x 128 a longer floor does not even rebuild less: with a 2 mm half-skin
    over frames 26-30 (`benchmarks/profile_substep.py`) the lists were still rebuilt in 48 of 150
    substeps (50 with the default floor), each time for 65-247 fast vertices out of their grown
    skins, while the activation took 3.4 ms and the failsafe 2.5 ms a substep (0.32 and 0.33 ms).
    """
    fine = 0.5 * SKIN_FINE_FACTOR * thickness
    if len(tri_indices) == 0:
        return fine
    a, b, c = (rest_q[tri_indices[:, k]] for k in range(3))
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)  # twice the area
    longest = np.max(
        [np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)], axis=0
    )
    altitude = float(np.median(area2 / np.maximum(longest, _TINY)))
    fit = 0.5 * (SKIN_GAP_FRACTION * altitude - thickness)  # the reach ends at the gap's fraction
    if fit < 0.5 * SKIN_MIN_FACTOR * thickness:
        return fine
    return float(min(fit, 0.5 * SKIN_COARSE_FACTOR * thickness))


def pair_buffers(capacity: int) -> dict[str, np.ndarray]:
    """Empty pair buffers (the `SelfCollisionArrays` fields vt_*, ee_* and active*) for up to
    `capacity` pairs of each kind, by field name."""
    return {
        "vt_pairs": np.zeros((capacity, 2), np.int32),
        "vt_distance": np.zeros(capacity),
        "vt_rest_close": np.zeros(capacity, np.uint8),
        "ee_pairs": np.zeros((capacity, 2), np.int32),
        "ee_distance": np.zeros(capacity),
        "ee_rest_close": np.zeros(capacity, np.uint8),
        "active": np.zeros(2 * capacity, np.int64),
        "active_ref": np.zeros((2 * capacity, 3)),
        "active_lambda": np.zeros(2 * capacity),
    }


def _table_size(n: int) -> int:
    return 1 << max(4, int(2 * max(n, 1) - 1).bit_length())


class SelfCollision:
    """Self-collision of one cloth: owns the kernels' arrays (`arrays`) and grows them on demand.

    Args:
        model: the cloth's `clothsim.model.Model` (triangles, rest positions, thickness, material).
        colliders: the scene's colliders (`clothsim.colliders.ColliderSet`), which the failsafe
            keeps the vertices it moves out of; default none.
        enabled: False gives arrays that make both stages return at once.
        thickness: collision thickness [m]; default the model's.
        friction: cloth-on-cloth Coulomb coefficient; default the model material's.

    A solver passes `arrays` to `solve_self_contacts` and `prevent_self_crossing` inside its substep
    kernel, then calls `needs_retry()`: when it returns True the buffers have been grown and the
    substep must be run again from the same input state.
    """

    def __init__(
        self,
        model,
        *,
        colliders: ColliderSet | None = None,
        enabled: bool = True,
        thickness: float | None = None,
        friction: float | None = None,
    ):
        self.enabled = bool(enabled)
        if colliders is None:
            colliders = build_colliders(())
        thickness = float(model.thickness if thickness is None else thickness)
        friction = float(model.material.friction if friction is None else friction)
        if self.enabled:
            tris = np.ascontiguousarray(model.tri_indices, np.int32)
            edges = cloth_edges(tris)
            rest = np.ascontiguousarray(model.particle_rest_q, np.float64)
        else:
            tris = np.zeros((0, 3), np.int32)
            edges = np.zeros((0, 2), np.int32)
            rest = np.zeros((0, 3), np.float64)
        v, e = len(rest), len(edges)
        items = v + e + len(tris)
        capacity = max(64, 4 * (v + e))
        held_start, held = vertex_items(tris, edges, v)
        owned = owned_items(tris, edges, v)
        near_vt, near_ee = neighbour_pairs(tris, edges, owned)
        self.arrays = SelfCollisionArrays(
            enabled=np.array([1 if self.enabled else 0], np.int64),
            thickness=np.array([thickness]),
            friction=np.array([friction]),
            state=np.array([1.0] + [0.0] * (_STATE_SIZE - 1)),
            colliders=colliders.arrays,
            contact_thickness=np.array([float(model.thickness)]),
            counts=np.zeros(_COUNTS_SIZE, np.int64),
            tri_indices=tris,
            edge_indices=edges,
            rest_q=rest,
            build_q=rest.copy(),
            deviation=np.zeros(v),
            skin=np.zeros(v),
            skin_min=np.array([skin_floor(rest, tris, thickness)]),
            **pair_buffers(capacity),
            item_lo=np.zeros((items, 3)),
            item_hi=np.zeros((items, 3)),
            item_pad=np.zeros(items),
            cell_start=np.zeros(_table_size(4 * len(tris)) + 1, np.int64),
            cell_entries=np.zeros((max(64, 8 * len(tris)), 3), np.int64),
            cell_tally=np.zeros((_GRID_CHUNKS, _table_size(4 * len(tris))), np.int64),
            owned=owned,
            failsafe_pass=np.zeros(v, np.int32),
            failsafe_step=np.ones(v),
            vertex_items_start=held_start,
            vertex_items=held,
            item_flags=np.zeros(items, np.uint8),
            refresh_items=np.zeros(items, np.int64),
            moved_tris=np.zeros(max(64, int(REFRESH_MOVED_FRACTION * len(tris))), np.int64),
            near_tris=np.zeros(len(tris), np.int64),
            neighbour_vt=near_vt,
            neighbour_ee=near_ee,
            neighbour_bound=np.full(len(near_vt) + len(near_ee), -np.inf),
            neighbour_listed=np.zeros(len(near_vt) + len(near_ee), np.uint8),
            neighbour_q=rest.copy(),
            neighbour_shift=np.zeros(items),
        )

    def needs_retry(self) -> bool:
        """After a substep: True (and the buffers grown) when it overflowed and must be repeated."""
        a = self.arrays
        if not a.counts[_OVERFLOW]:
            return False
        if a.counts[_ENTRIES] > a.cell_entries.shape[0]:
            rows = int(1.5 * a.counts[_ENTRIES]) + 64
            a = a._replace(cell_entries=np.zeros((rows, 3), np.int64))
        need = int(max(a.counts[_VT_COUNT], a.counts[_EE_COUNT]))
        capacity = max(a.vt_pairs.shape[0], int(1.5 * need) + 64)
        self.arrays = a._replace(**pair_buffers(capacity))
        self.arrays.counts[_OVERFLOW] = 0
        self.arrays.counts[_VT_COUNT] = 0
        self.arrays.counts[_EE_COUNT] = 0
        self.arrays.state[_FORCE_REBUILD] = 1.0
        return True

    def take_peak_step(self) -> float:
        """The longest step [m] of a free vertex that the failsafe was given (before shortening it)
        since the last call (inf when a position was not finite), and reset it. The caller's
        blow-up check needs it: the failsafe may stop every vertex of an exploding cloth."""
        peak = float(self.arrays.state[_PEAK_STEP])
        self.arrays.state[_PEAK_STEP] = 0.0
        return peak

    def invalidate(self) -> None:
        """Rebuild the pair lists at the next substep (after positions were set from outside)."""
        self.arrays.state[_FORCE_REBUILD] = 1.0

    def search(self) -> tuple[int, int]:
        """Search the pair lists anew at the current build positions and half-skins (the broad
        phase of a rebuild, growing the buffers until they fit) and return the (vertex-triangle,
        edge-edge) pair counts. For tests and benchmarks: the neighbour pairs' distance bounds are
        forgotten first, so on the same arrays the search is the same work every time, a first
        rebuild's; it counts as a rebuild in `stats`."""
        while True:
            self.arrays.neighbour_bound[:] = -np.inf
            _build_lists(self.arrays)
            if not self.needs_retry():
                break
        return int(self.arrays.counts[_VT_COUNT]), int(self.arrays.counts[_EE_COUNT])

    @property
    def rebuilds(self) -> int:
        """Pair-list rebuilds since construction (the `stats` entry, without building the dict)."""
        return int(self.arrays.counts[_REBUILDS])

    @property
    def stats(self) -> dict[str, int]:
        """Counters since construction: list rebuilds, refreshes and the vertices they refreshed,
        contact corrections, failsafe events (substeps in which it stopped vertices short),
        vertices it stopped short, substeps in which it reverted every vertex, and the current
        list sizes."""
        c = self.arrays.counts
        return {
            "vertex_triangle_pairs": int(c[_VT_COUNT]),
            "edge_edge_pairs": int(c[_EE_COUNT]),
            "rebuilds": int(c[_REBUILDS]),
            "refreshes": int(c[_REFRESHES]),
            "refreshed_vertices": int(c[_REFRESHED_VERTICES]),
            "contact_corrections": int(c[_CONTACTS]),
            "failsafe_events": int(c[_FAILSAFE]),
            "failsafe_vertices": int(c[_REVERTED]),
            "all_reverted": int(c[_ALL_REVERTED]),
        }
