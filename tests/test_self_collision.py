"""Self-collision (clothsim.self_collision): the broad phase against brute force, the proximity
response, continuous detection, and whole stress scenes checked by the independent checker."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
import pytest

import clothsim
from clothsim.check import check_result, intersecting_pairs
from clothsim.cli import bundled_scene_path
from clothsim.cloth import grid_cloth, mesh_cloth
from clothsim.colliders import build_colliders
from clothsim.materials import MATERIAL_PRESETS
from clothsim.model import build_model
from clothsim.scene import ClothSpec, Scene, SimulationSettings, SolverName, SphereSpec, grid_pin_names
from clothsim.self_collision import (
    ACTIVATE_PARALLEL_MIN,
    CCD_GAP_FACTOR,
    FAILSAFE_PARALLEL_MIN,
    REFRESH_MAX_VERTICES,
    SKIN_COARSE_FACTOR,
    SKIN_FINE_FACTOR,
    SKIN_GAP_FRACTION,
    SKIN_GROWTH,
    SKIN_LEAD,
    SKIN_LEAD_REACH,
    SKIN_MIN_FACTOR,
    SelfCollision,
    _activate,
    _activate_ee,
    _activate_vt,
    _build_lists,
    _cell_key,
    _ee_apart,
    _ensure_lists,
    _first_unsafe,
    _next_unsafe,
    _pair_arrays,
    _spread,
    _triangles_apart,
    _vt_apart,
    _within_skins,
    cloth_edges,
    neighbour_pairs,
    owned_items,
    pair_buffers,
    point_triangle_closest,
    prevent_self_crossing,
    segment_segment_closest,
    skin_floor,
    solve_self_contacts,
)

PILE_SCENE = bundled_scene_path("pile")

COTTON = MATERIAL_PRESETS["cotton"]
THICKNESS = COTTON.thickness


def _model(vertices, faces, *, pinned=None, friction=None):
    material = COTTON if friction is None else COTTON.with_overrides(friction=friction)
    topology = mesh_cloth(np.asarray(vertices, float), np.asarray(faces, np.int32))
    return build_model(topology, material, pinned=pinned, dtype=np.float64)


def _stage(sc: SelfCollision, model, q_prev, q, *, proximity: bool = True) -> np.ndarray:
    """One substep's self-collision stages on q (a copy is returned), repeated as a solver repeats
    a substep whose pair buffers overflowed (`SelfCollision.needs_retry`)."""
    while True:
        out = q.copy()
        touched = np.zeros(len(q), np.uint8)
        done = not proximity or solve_self_contacts(q_prev, out, model.particle_inv_mass, touched, sc.arrays)
        done = done and prevent_self_crossing(q_prev, out, model.particle_inv_mass, touched, sc.arrays)
        if done:
            return out
        assert sc.needs_retry()


# --------------------------------------------------------------------------------------------
# Broad phase.


def _brute_force(a, qb):
    """Every vertex-triangle and edge-edge pair (sharing no vertex) closer than thickness plus
    both sides' half-skins, by testing all of them."""
    tris, edges, skin, th = a.tri_indices, a.edge_indices, a.skin, a.thickness[0]
    vt, ee = set(), set()
    for t, (x, y, z) in enumerate(tris):
        for v in range(len(qb)):
            if v in (x, y, z):
                continue
            d2, _, _, _ = point_triangle_closest(tuple(qb[v]), tuple(qb[x]), tuple(qb[y]), tuple(qb[z]))
            if math.sqrt(d2) < th + skin[v] + max(skin[x], skin[y], skin[z]):
                vt.add((v, t))
    for e in range(len(edges)):
        for f in range(e + 1, len(edges)):
            (a0, a1), (b0, b1) = edges[e], edges[f]
            if len({a0, a1, b0, b1}) < 4:
                continue
            d2, _, _ = segment_segment_closest(tuple(qb[a0]), tuple(qb[a1]), tuple(qb[b0]), tuple(qb[b1]))
            if math.sqrt(d2) < th + max(skin[a0], skin[a1]) + max(skin[b0], skin[b1]):
                ee.add((e, f))
    return vt, ee


def test_separating_axis_rejects_only_pairs_at_least_the_reach_apart():
    """`_vt_apart` and `_ee_apart` (the broad phase's test along the axis through the items'
    centres, taken from the positions) on random pairs in a 2 cm box: every pair they call apart
    is at least the reach away by the exact distance, and they do reject many (the test is not
    vacuous)."""
    rng = np.random.default_rng(7)
    rejected = [0, 0]
    for _ in range(3000):
        q = rng.uniform(-0.01, 0.01, size=(7, 3))
        reach = rng.uniform(0.0005, 0.01)
        if _vt_apart(q, 0, 1, 2, 3, reach):
            rejected[0] += 1
            d2, _, _, _ = point_triangle_closest(tuple(q[0]), tuple(q[1]), tuple(q[2]), tuple(q[3]))
            assert math.sqrt(d2) >= reach
        if _ee_apart(q, 3, 4, 5, 6, reach):
            rejected[1] += 1
            d2, _, _ = segment_segment_closest(tuple(q[3]), tuple(q[4]), tuple(q[5]), tuple(q[6]))
            assert math.sqrt(d2) >= reach
    assert min(rejected) > 300


def _triangle_distance(q, t1, t2):
    """The distance between triangles t1 and t2 (index triples into q): the least over their
    vertex-triangle and edge-edge pairs, which is the distance unless they intersect (then 0 is
    right and no separating axis exists)."""
    p1, p2 = [tuple(q[i]) for i in t1], [tuple(q[i]) for i in t2]
    best = min(
        min(point_triangle_closest(x, *p2)[0] for x in p1), min(point_triangle_closest(x, *p1)[0] for x in p2)
    )
    for a0, a1 in ((p1[0], p1[1]), (p1[1], p1[2]), (p1[2], p1[0])):
        for b0, b1 in ((p2[0], p2[1]), (p2[1], p2[2]), (p2[2], p2[0])):
            best = min(best, segment_segment_closest(a0, a1, b0, b1)[0])
    return math.sqrt(best)


def test_triangle_axis_rejects_only_triangles_at_least_the_reach_apart():
    """`_triangles_apart` (the broad phase's test of a pair of triangles before the items they own
    are tested) on random triangles in a 2 cm box with random paddings: every pair it calls apart
    is at least the sum of the paddings away (so is every pair of items they hold), and it rejects
    many."""
    rng = np.random.default_rng(11)
    rejected = 0
    for _ in range(6000):
        q = rng.uniform(-0.01, 0.01, size=(6, 3))
        pad = rng.uniform(0.0002, 0.005, size=2)
        if _triangles_apart(q, pad, 0, 1, 0, 1, 2, 3, 4, 5):
            rejected += 1
            assert _triangle_distance(q, (0, 1, 2), (3, 4, 5)) >= pad.sum()
    assert rejected > 300


def test_separating_axis_on_a_flat_sheet_and_at_coincident_centres():
    """Two parallel edges side by side 1 cm apart (the common pair of a flat grid) are apart for a
    reach below 1 cm and not above; crossing edges, whose midpoints coincide, never are; a vertex
    1 cm above a triangle's centroid is apart exactly when the reach is below 1 cm."""
    q = np.array([[0.0, 0, 0], [0.02, 0, 0], [0.0, 0, 0.01], [0.02, 0, 0.01]])
    assert _ee_apart(q, 0, 1, 2, 3, 0.009)
    assert not _ee_apart(q, 0, 1, 2, 3, 0.011)
    crossing = np.array([[-0.01, 0, 0], [0.01, 0, 0], [0.0, 0, -0.01], [0.0, 0, 0.01]])
    assert not _ee_apart(crossing, 0, 1, 2, 3, 1e-6)
    tri = np.array([[0.0, 0.01, 0.0], [-0.01, 0, -0.01], [0.01, 0, -0.01], [0.0, 0, 0.02]])
    assert _vt_apart(tri, 0, 1, 2, 3, 0.0099)
    assert not _vt_apart(tri, 0, 1, 2, 3, 0.0101)


@pytest.mark.parametrize("largest_skin", [0.01, 0.08])
def test_broad_phase_lists_exactly_the_close_pairs(largest_skin):
    """Crumpled cloths with uneven skins (large ones put many cells of one box in one bucket of
    the small test table): the hashed grid lists every close pair, once, and nothing else."""
    rng = np.random.default_rng(1)
    topology = grid_cloth((0.3, 0.3), (10, 10), (0.0, 0.0, 0.0))
    model = build_model(topology, COTTON, dtype=np.float64)
    sc = SelfCollision(model)
    for trial in range(3):
        q = topology.rest_q + rng.normal(scale=0.01 * (trial + 1), size=topology.rest_q.shape)
        skin = rng.uniform(0.001, largest_skin, size=len(q))
        sc.arrays.build_q[:] = q
        sc.arrays.skin[:] = skin
        sc.search()  # grows the buffers (new arrays, the same positions and skins) until they fit
        a = sc.arrays
        vt = [(int(v), int(t)) for v, t in a.vt_pairs[: a.counts[0]]]
        ee = [tuple(sorted((int(e), int(f)))) for e, f in a.ee_pairs[: a.counts[1]]]
        expected_vt, expected_ee = _brute_force(a, q)
        assert len(vt) == len(set(vt)) and len(ee) == len(set(ee))
        assert set(vt) == expected_vt
        assert set(ee) == expected_ee


def test_grid_buckets_hold_each_triangle_cell_once_in_decreasing_triangle_order():
    """After a rebuild of a crumpled cloth, on one thread and on two (the grid's passes run in
    chunks of the triangles): the grid has one entry for each cell that a triangle's box
    overlaps, each bucket holds its triangles in decreasing order (the order in which the search
    visits them, and `_bucket_order` takes a bucket's last as its lowest), and the entries are
    the same on both."""
    rng = np.random.default_rng(3)
    topology = grid_cloth((0.3, 0.3), (12, 12), (0.0, 0.0, 0.0))
    model = build_model(topology, COTTON, dtype=np.float64)
    q = topology.rest_q + rng.normal(scale=0.01, size=topology.rest_q.shape)
    grids = []
    threads = numba.get_num_threads()
    try:
        for n in (1, 2):
            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
            sc = SelfCollision(model)
            sc.arrays.build_q[:] = q
            sc.arrays.skin[:] = 0.003
            sc.search()
            a = sc.arrays
            grids.append((a.cell_start.copy(), a.cell_entries[: a.counts[2]].copy()))
    finally:
        numba.set_num_threads(threads)
    (start, entries), (start_2, entries_2) = grids
    assert np.array_equal(start, start_2) and np.array_equal(entries, entries_2)
    inv = a.state[2]
    t0 = len(q) + len(a.edge_indices)
    expected = []
    for t in range(len(a.tri_indices)):
        lo = np.floor(a.item_lo[t0 + t] * inv).astype(np.int64)
        hi = np.floor(a.item_hi[t0 + t] * inv).astype(np.int64)
        expected += [(t, _cell_key(*(lo + np.array(c)))) for c in np.ndindex(*(hi - lo + 1))]
    assert sorted(map(tuple, entries[:, :2].tolist())) == sorted(expected)
    for h in range(len(start) - 1):
        assert np.all(np.diff(entries[start[h] : start[h + 1], 0]) <= 0)


def test_neighbour_pairs_are_the_item_pairs_of_triangles_sharing_a_vertex():
    """`neighbour_pairs` on a small mesh with a fan, against all pairs of triangles tested one by
    one: each owned vertex of one against the other triangle when it does not hold it, each owned
    edge of one against each of the other's that shares no vertex with it; each pair once."""
    topology = grid_cloth((0.3, 0.3), (6, 5), (0.0, 0.0, 0.0))
    fan = np.array([[0, 1, 7], [0, 7, 6], [0, 6, 12]], np.int32)  # extra triangles around vertex 0
    tris = np.concatenate([topology.tri_indices, fan]).astype(np.int32)
    edges = cloth_edges(tris)
    owned = owned_items(tris, edges, len(topology.rest_q))
    vt, ee = neighbour_pairs(tris, edges, owned)
    expected_vt, expected_ee = set(), set()
    for t1 in range(len(tris)):
        for t2 in range(t1 + 1, len(tris)):
            if not set(tris[t1]) & set(tris[t2]):
                continue
            for ta, tb in ((t1, t2), (t2, t1)):
                expected_vt |= {(int(v), tb) for v in owned[ta, :3] if v >= 0 and v not in tris[tb]}
            for e in owned[t1, 3:]:
                for f in owned[t2, 3:]:
                    if e >= 0 and f >= 0 and not set(edges[e]) & set(edges[f]):
                        expected_ee.add((int(min(e, f)), int(max(e, f))))
    assert len(vt) == len(expected_vt) and {tuple(p) for p in vt.tolist()} == expected_vt
    assert len(ee) == len(expected_ee) and {tuple(p) for p in ee.tolist()} == expected_ee


def test_rebuilds_that_carry_the_neighbour_bounds_list_exactly_the_close_pairs():
    """A crumpling cloth rebuilt again and again, each rebuild carrying the neighbour pairs'
    distance bounds from the one before (not forgotten as in `SelfCollision.search`): every
    rebuild lists exactly the close pairs (brute force), and the bounds do spare exact tests (some
    bound is below its pair's true distance, which only a pair skipped on its bound keeps)."""
    rng = np.random.default_rng(7)
    topology = grid_cloth((0.3, 0.3), (10, 10), (0.0, 0.0, 0.0))
    model = build_model(topology, COTTON, dtype=np.float64)
    sc = SelfCollision(model)
    q = topology.rest_q.copy()
    spared = 0
    for step in range(12):
        # A slow crumple (the pairs close in over several rebuilds), then a jump (large shifts).
        scale = 0.04 if step == 8 else 0.002
        q = q + rng.normal(scale=scale, size=q.shape)
        sc.arrays.build_q[:] = q
        sc.arrays.skin[:] = rng.uniform(0.001, 0.004, size=len(q))
        while True:
            _build_lists(sc.arrays)
            if not sc.needs_retry():
                break
        a = sc.arrays
        vt = {(int(v), int(t)) for v, t in a.vt_pairs[: a.counts[0]]}
        ee = {tuple(sorted((int(e), int(f)))) for e, f in a.ee_pairs[: a.counts[1]]}
        assert len(vt) == a.counts[0] and len(ee) == a.counts[1]
        assert (vt, ee) == _brute_force(a, q)
        n_vt = len(a.neighbour_vt)
        true_vt = [
            math.sqrt(point_triangle_closest(*(tuple(q[i]) for i in (v, *a.tri_indices[t])))[0])
            for v, t in a.neighbour_vt
        ]
        assert np.all(a.neighbour_bound[:n_vt] <= np.array(true_vt) + 1e-12)
        spared += int(np.sum(a.neighbour_bound[:n_vt] < np.array(true_vt) - 1e-9))
    assert spared > 0


# --------------------------------------------------------------------------------------------
# Proximity response and continuous detection, kernel by kernel.


def _two_sheets(n: int = 8, gap: float = 0.02, size: float = 0.2):
    """A lower sheet in y = 0 (pinned) and a free upper one `gap` above it, over the lower one's
    interior (which is wider by two cells) and shifted by a third of a cell so that its vertices
    lie over the lower sheet's triangles."""
    cell = size / (n - 1)
    lower = grid_cloth((size + 2 * cell, size + 2 * cell), (n + 2, n + 2), (0.0, 0.0, 0.0))
    upper = grid_cloth((size, size), (n, n), (cell / 3, gap, cell / 3))
    vertices = np.concatenate([lower.rest_q, upper.rest_q])
    faces = np.concatenate([lower.tri_indices, upper.tri_indices + len(lower.rest_q)])
    return vertices, faces, np.arange(len(lower.rest_q))


@pytest.mark.parametrize("n", [32, 64, 80, 128, 256])
def test_skin_floor_stays_inside_the_rest_gap_of_the_mesh(n):
    """The smallest half-skin of a 1 m grid of n x n vertices: a right triangle of legs h has the
    altitude h / sqrt 2, the rest distance of a vertex from the triangle across the diagonal, and
    the reach (thickness plus two half-skins) ends at SKIN_GAP_FRACTION of it where the skin lies
    between SKIN_MIN_FACTOR and SKIN_COARSE_FACTOR thicknesses, stays below it at the coarse
    factor, and only where even the smallest skin would reach across is the skin SKIN_FINE_FACTOR
    thicknesses."""
    topology = grid_cloth((1.0, 1.0), (n, n), (0.0, 0.0, 0.0))
    half = skin_floor(topology.rest_q, topology.tri_indices, THICKNESS)
    low, high = 0.5 * SKIN_MIN_FACTOR * THICKNESS, 0.5 * SKIN_COARSE_FACTOR * THICKNESS
    gap = SKIN_GAP_FRACTION / (n - 1) / math.sqrt(2.0)
    if THICKNESS + 2.0 * low > gap:
        assert half == 0.5 * SKIN_FINE_FACTOR * THICKNESS
    else:
        assert low <= half <= high
        assert THICKNESS + 2.0 * half <= gap * (1.0 + 1e-12)
        assert half == high or THICKNESS + 2.0 * half == pytest.approx(gap)
    # 4 mm cotton: the coarse grids get the larger skin, 256 (gap 2.8 mm, below the thickness)
    # the fine one; in between (the gap 5.6 mm at 128) the reach ends at the gap
    if n <= 64:
        assert half == high
    elif n >= 256:
        assert half == 0.5 * SKIN_FINE_FACTOR * THICKNESS
    else:
        assert low < half < high


def test_sheets_pushed_together_stay_a_thickness_apart():
    """The upper sheet is driven 1 mm a substep into the pinned lower one for 40 substeps (4 cm,
    ten thicknesses): it ends up a thickness above it (each contact is projected onto its
    inequality exactly; two Gauss-Seidel passes leave a residual far below 0.1 %), and mostly just
    that (a triangle pushed up by a vertex below it lifts its other corners a little too)."""
    vertices, faces, lower = _two_sheets()
    model = _model(vertices, faces, pinned=lower)
    sc = SelfCollision(model)
    q = model.particle_rest_q.copy()
    upper = np.arange(len(lower), len(q))
    for _ in range(40):
        target = q.copy()
        target[upper, 1] -= 0.001
        q = _stage(sc, model, q, target)
    assert q[upper, 1].min() >= 0.999 * THICKNESS
    assert np.median(q[upper, 1]) == pytest.approx(THICKNESS, rel=0.05)
    assert q[upper, 1].max() < 1.5 * THICKNESS
    assert len(intersecting_pairs(q, faces)[0]) == 0


def _slope_scene(tmp_path, mu: float, angle: float, duration: float) -> Scene:
    """A 0.2 m sheet resting on a pinned 0.4 m sheet, with gravity tilted by `angle` [rad] from
    the sheets' normal: a block on an incline, both sheets in one mesh cloth."""
    lower = grid_cloth((0.4, 0.4), (13, 13), (0.0, 0.0, 0.0))
    upper = grid_cloth((0.2, 0.2), (7, 7), (0.0, 1.05 * THICKNESS, 0.0))
    v = np.concatenate([lower.rest_q, upper.rest_q])
    f = np.concatenate([lower.tri_indices, upper.tri_indices + len(lower.rest_q)])
    obj = tmp_path / f"slope_{mu}.obj"
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"f {a} {b} {c}" for a, b, c in f + 1]
    obj.write_text("\n".join(lines) + "\n", encoding="utf-8")
    g = 9.81
    return Scene(
        simulation=SimulationSettings(
            duration=duration, fps=30, gravity=(g * math.sin(angle), -g * math.cos(angle), 0.0)
        ),
        cloth=ClothSpec(
            shape="mesh", mesh=str(obj), pinned=tuple(range(len(lower.rest_q))), overrides={"friction": mu}
        ),
    ).validated()


@pytest.mark.parametrize("mu", [0.1, 0.45])
def test_sheet_on_an_incline_slides_or_sticks_by_coulomb(tmp_path, mu):
    """Cloth on cloth on an incline with tan(angle) = 0.3: with mu = 0.45 > 0.3 the upper sheet
    stays put; with mu = 0.1 it slides with the block-on-incline acceleration
    a = g (sin(angle) - mu cos(angle)), x = a t^2 / 2 (within 5 %: the first substeps before
    the contact settles, and stretch of the sheet)."""
    angle, duration = math.atan(0.3), 0.3
    sim = clothsim.Simulation(_slope_scene(tmp_path, mu, angle, duration))
    start = sim.positions
    for _ in range(sim.frame_count):
        sim.step_frame()
    upper = np.arange(13 * 13, sim.model.particle_count)
    moved = (sim.positions[upper, 0] - start[upper, 0]).mean()
    expected = max(0.0, 0.5 * 9.81 * (math.sin(angle) - mu * math.cos(angle)) * duration**2)
    if expected == 0.0:
        assert abs(moved) < 1e-3  # less than 1 mm where sliding freely would cover 13 cm
    else:
        assert moved == pytest.approx(expected, rel=0.05)
    assert sim.positions[upper, 1].min() > 0.9 * THICKNESS  # resting on the lower sheet


def _thrown(start_b, end_b, fixed):
    """A fixed (pinned) triangle and a free one moved from start_b to end_b in one substep."""
    vertices = np.concatenate([fixed, start_b])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    model = _model(vertices, faces, pinned=np.arange(3))
    sc = SelfCollision(model)
    q_prev = model.particle_rest_q.copy()
    target = np.concatenate([fixed, end_b])
    return model, sc, q_prev, target


FIXED = np.array([[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
"""A large horizontal triangle in y = 0."""


@pytest.mark.parametrize("proximity", [False, True])
def test_fast_vertex_does_not_pass_through_a_triangle(proximity):
    """A small triangle 2 cm above a large one is moved 30 cm down in one substep (75 thicknesses,
    far beyond any skin): continuous detection stops it above the large triangle, at least the
    failsafe's gap away, whether or not the proximity response runs first."""
    small = np.array([[0.0, 0.02, 0.0], [0.1, 0.05, 0.0], [0.0, 0.05, 0.1]])
    model, sc, q_prev, target = _thrown(small, small - [0.0, 0.3, 0.0], FIXED)
    q = _stage(sc, model, q_prev, target, proximity=proximity)
    assert q[3:, 1].min() >= CCD_GAP_FACTOR * THICKNESS * 0.999
    assert len(intersecting_pairs(q, model.tri_indices)[0]) == 0


def test_rebuild_leads_build_positions_along_each_vertex_step():
    """A sheet whose half at x > 0.5 steps 4 mm down per substep while the other half stays: every
    vertex moves 2 mm per substep against the mean, its half-skin is SKIN_GROWTH half steps (4 mm)
    and its build position one step ahead of the middle of the first path (as far as
    SKIN_LEAD_REACH lets it lead). Its deviation from it is then 3 mm over the first substep, 1 mm
    over the second, 3 mm over the third and 5 mm (out of the skin) over the fourth: the lists,
    which hold exactly the pairs a search at the build positions finds, last three substeps of
    steady motion where lists built at the middle of the path last two."""
    sheet = grid_cloth((0.2, 0.2), (10, 10), (0.5, 0.0, 0.0))
    model = _model(sheet.rest_q, sheet.tri_indices)
    sc = SelfCollision(model)
    a = sc.arrays
    rest = model.particle_rest_q
    step = np.where(rest[:, :1] > 0.5, [[0.0, -0.004, 0.0]], 0.0)
    assert np.sum(step[:, 1] < 0) == len(rest) // 2
    half = 0.001  # half of each vertex's 2 mm step against the mean
    assert SKIN_LEAD >= 1.0 and SKIN_GROWTH * half > a.skin_min[0]
    assert _ensure_lists(rest, rest + step, a)  # the first lists, built on the first path
    assert sc.stats["rebuilds"] == 1
    np.testing.assert_allclose(a.skin, SKIN_GROWTH * half, rtol=1e-12)
    lead = min(SKIN_LEAD, SKIN_LEAD_REACH * SKIN_GROWTH / 2.0 - 0.5)
    assert lead == pytest.approx(1.0)
    listed_vt, listed_ee = _listed_pairs(a)
    assert (set(listed_vt), set(listed_ee)) == _searched_anew(a)
    for k, deviation in enumerate([0.003, 0.001, 0.003, 0.005]):
        within = _within_skins(rest + k * step, rest + (k + 1) * step, a)
        np.testing.assert_allclose(a.deviation, deviation, rtol=1e-9)
        assert within == (k < 3)


def test_lists_are_updated_for_vertices_the_failsafe_stops_out_of_their_skins():
    """A sheet falls 16 mm in one substep (four thicknesses) while one of its vertices hits a
    pinned triangle 3 mm below it: the failsafe stops that vertex, which so falls behind the
    sheet's mean motion by more than its half-skin (the lists hold only pairs whose vertices keep
    within their skins of the mean motion). The lists are then refreshed for that vertex (its
    pairs searched anew for the path as it now is) and the failsafe tested again: afterwards
    every vertex is within its skin, and the stopped vertex is above the pinned triangle."""
    sheet = grid_cloth((0.2, 0.2), (10, 10), (0.5, 0.0, 0.0))
    corner = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.0, 0.03]])
    pinned = np.array([[-0.005, -0.003, -0.005], [0.01, -0.003, -0.005], [-0.005, -0.003, 0.01]])
    vertices = np.concatenate([sheet.rest_q, corner, pinned])
    n = len(sheet.rest_q)
    faces = np.concatenate([sheet.tri_indices, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5]]])
    model = _model(vertices, faces, pinned=[n + 3, n + 4, n + 5])
    sc = SelfCollision(model)
    q_prev = model.particle_rest_q.copy()
    target = q_prev.copy()
    target[: n + 3, 1] -= 0.016
    q = _stage(sc, model, q_prev, target, proximity=False)
    assert q[n, 1] > -0.003 + CCD_GAP_FACTOR * THICKNESS * 0.999  # stopped above the pinned one
    assert sc.stats["rebuilds"] == 1  # the first lists ...
    assert sc.stats["refreshes"] == 1  # ... and the update for the stopped vertex
    assert _within_skins(q_prev, q, sc.arrays)
    assert len(intersecting_pairs(q, faces)[0]) == 0


def test_fast_edge_does_not_pass_through_an_edge():
    """Edge against edge with no vertex ever over a face: a vertical triangle (in z = 0, below the
    x axis) and one in x = 0 whose lower edge, along z, is moved from 5 cm above the x axis to 15
    cm below it in one substep. Only edge-edge detection sees this; the edge stays above."""
    fixed = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    moving = np.array([[0.0, 0.05, -0.5], [0.0, 0.05, 0.5], [0.0, 0.5, 0.0]])
    model, sc, q_prev, target = _thrown(moving, moving - [0.0, 0.2, 0.0], fixed)
    assert len(intersecting_pairs(target, model.tri_indices)[0]) == 1  # unchecked, they would cross
    q = _stage(sc, model, q_prev, target, proximity=False)
    assert q[3, 1] > 0.0 and q[4, 1] > 0.0
    assert len(intersecting_pairs(q, model.tri_indices)[0]) == 0


def test_failsafe_leaves_no_vertex_inside_a_collider():
    """A small triangle slides over the top of a sphere, its lowest vertex on the sphere's offset
    surface (radius + thickness) at both ends of the substep; a pinned triangle standing across
    the path stops it halfway. The stopped vertex lies on the chord, which dips rho (1 - cos phi)
    = 0.38 mm below the offset surface in the middle: the failsafe must project it back out
    (to float64 roundoff), and still stop it before the obstacle."""
    rho, phi = 0.3 + THICKNESS, 0.05
    start = np.array([-rho * math.sin(phi), rho * math.cos(phi), 0.0])
    end = np.array([rho * math.sin(phi), rho * math.cos(phi), 0.0])

    def triangle(p):
        radial = p / np.linalg.norm(p)
        return np.array([p, p + [0.0, 0.0, 0.01], p + 0.01 * radial])

    obstacle = np.array([[0.0, 0.28, -0.05], [0.0, 0.28, 0.05], [0.0, 0.36, 0.0]])
    model, _, q_prev, target = _thrown(triangle(start), triangle(end), obstacle)
    colliders = build_colliders([SphereSpec(center=(0.0, 0.0, 0.0), radius=0.3, friction=0.0)])
    sc = SelfCollision(model, colliders=colliders)
    halfway = 0.5 * (q_prev + target)
    assert len(intersecting_pairs(halfway, model.tri_indices)[0]) == 1  # unchecked, it passes through
    q = _stage(sc, model, q_prev, target, proximity=False)
    assert sc.stats["failsafe_events"] == 1
    assert np.linalg.norm(q[3:], axis=1).min() >= rho - 1e-12
    assert q[3, 0] < 0.0  # stopped before the obstacle in x = 0
    assert len(intersecting_pairs(q, model.tri_indices)[0]) == 0


def test_blow_up_is_reported_with_self_collision_on():
    """Mass-spring at one substep a frame explodes; the failsafe stops the vertices it sees
    crossing, but the simulation still stops with the blow-up advice instead of freezing."""
    scene = Scene(
        simulation=SimulationSettings(solver=SolverName.MASS_SPRING, substeps=1, duration=1.0),
        cloth=ClothSpec(resolution=(16, 16), self_collision=True),
    ).validated()
    sim = clothsim.Simulation(scene)
    with pytest.raises(clothsim.SimulationError, match="more substeps"):
        for _ in range(scene.simulation.frame_count):
            sim.step_frame()


# --------------------------------------------------------------------------------------------
# Whole scenes: the pile (bundled) and the twist, at sizes CI can afford.


def _load_benchmark(name: str):
    """A script of benchmarks/ as a module, for the scene builders the benchmarks and tests share."""
    path = Path(__file__).resolve().parent.parent / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


write_pile_cloth = _load_benchmark("bench_self_collision").write_pile_cloth
"""The pile scene's cloth at n x n vertices, written as the benchmark writes it."""


def _pile(tmp_path, n=16, *, duration=1.5, solver=SolverName.XPBD, self_collision=True):
    obj = tmp_path / f"pile_{n}.obj"
    write_pile_cloth(obj, n)
    scene = clothsim.load_scene(PILE_SCENE)
    substeps = scene.simulation.substeps if solver is SolverName.XPBD else None  # its stable default
    return replace(
        scene,
        simulation=replace(scene.simulation, duration=duration, solver=solver, substeps=substeps),
        cloth=replace(scene.cloth, mesh=str(obj), self_collision=self_collision),
    ).validated()


def _vertex_layer_distance(q, faces, rest, thickness):
    """For every vertex, the distance [m] to the nearest triangle that is not its neighbour on the
    cloth (rest distance at least 3 thicknesses)."""
    out = np.full(len(q), np.inf)
    for a, b, c in faces:
        for v in np.flatnonzero(np.linalg.norm(q - q[[a, b, c]].mean(0), axis=1) < 0.1):
            if v in (a, b, c):
                continue
            rest_d2 = point_triangle_closest(tuple(rest[v]), tuple(rest[a]), tuple(rest[b]), tuple(rest[c]))[
                0
            ]
            if rest_d2 < (3 * thickness) ** 2:
                continue
            d2 = point_triangle_closest(tuple(q[v]), tuple(q[a]), tuple(q[b]), tuple(q[c]))[0]
            out[v] = min(out[v], math.sqrt(d2))
    return out


@pytest.mark.parametrize("solver", [SolverName.XPBD, SolverName.MASS_SPRING])
def test_pile_has_no_self_intersection_at_any_frame(tmp_path, solver):
    """The pile folds onto itself (parts of the cloth come to rest on other parts), the checker
    finds no intersecting triangles and no penetration of the ground in any frame, and where
    layers touch they are at least 3/4 of the thickness apart (the response restores the full
    thickness every substep; the next substep's constraint solve takes back a fraction of it)."""
    scene = _pile(tmp_path, solver=solver, duration=1.5 if solver is SolverName.XPBD else 1.0)
    sim = clothsim.Simulation(scene)
    out = sim.run(tmp_path / "out")
    report = check_result(out)
    assert report.ok, report.summary()
    assert report.frame_count == scene.simulation.frame_count + 1
    positions = np.asarray(clothsim.load_result(out).positions, np.float64)
    # The contact response must not tear the cloth apart: 2.5 % is the largest spring strain over
    # all frames at this size (the bundled 32 x 32 scene keeps it within 10 %, tested with the
    # bundled scenes).
    i, j = sim.model.spring_indices.T
    strain = np.linalg.norm(positions[:, j] - positions[:, i], axis=2) / sim.model.spring_rest_length - 1.0
    assert strain.max() < 0.05
    # The layer distances of the last three frames (a tenth of a second): a few vertices' contacts
    # come and go as the pile settles, so one frame alone samples them by chance.
    d = np.concatenate(
        [_vertex_layer_distance(q, sim.faces, sim.model.particle_rest_q, THICKNESS) for q in positions[-3:]]
    )
    touching = d[d < 2 * THICKNESS]
    assert len(touching) > 10  # it did fold onto itself
    assert touching.min() >= 0.75 * THICKNESS


def _close_pairs(q, tris, edges, reach):
    """The vertex-triangle and edge-edge pairs (sharing no vertex) closer than reach at q: the
    candidates whose bounding spheres come within reach, then the exact distance."""
    centroid = q[tris].mean(axis=1)
    tri_radius = np.linalg.norm(q[tris] - centroid[:, None], axis=2).max(axis=1)
    near = np.linalg.norm(q[:, None] - centroid[None], axis=2) < reach + tri_radius[None]
    vt = set()
    for v, t in zip(*np.nonzero(near), strict=True):
        a, b, c = tris[t]
        if v not in (a, b, c):
            d2 = point_triangle_closest(tuple(q[v]), tuple(q[a]), tuple(q[b]), tuple(q[c]))[0]
            if math.sqrt(d2) < reach:
                vt.add((int(v), int(t)))
    mid = q[edges].mean(axis=1)
    half = 0.5 * np.linalg.norm(q[edges[:, 1]] - q[edges[:, 0]], axis=1)
    near = np.linalg.norm(mid[:, None] - mid[None], axis=2) < reach + half[:, None] + half[None]
    ee = set()
    for e, f in zip(*np.nonzero(np.triu(near, 1)), strict=True):
        (a0, a1), (b0, b1) = edges[e], edges[f]
        if len({a0, a1, b0, b1}) == 4:
            d2 = segment_segment_closest(tuple(q[a0]), tuple(q[a1]), tuple(q[b0]), tuple(q[b1]))[0]
            if math.sqrt(d2) < reach:
                ee.add((int(e), int(f)))
    return vt, ee


def _listed_pairs(a):
    """The (vertex-triangle, edge-edge) pairs that arrays a list, in list order, as lists of
    tuples."""
    return (
        [tuple(p) for p in a.vt_pairs[: a.counts[0]].tolist()],
        [tuple(p) for p in a.ee_pairs[: a.counts[1]].tolist()],
    )


def _searched_anew(a):
    """The (vertex-triangle, edge-edge) pair sets that a rebuild's search finds at the build
    positions and half-skins of arrays a, searched on a copy with room enough."""
    b = a._replace(**{f: getattr(a, f).copy() for f in a._fields if isinstance(getattr(a, f), np.ndarray)})
    b = b._replace(
        **pair_buffers(8 * a.vt_pairs.shape[0]),
        cell_entries=np.zeros((4 * a.cell_entries.shape[0], 3), np.int64),
    )
    b.neighbour_bound[:] = -np.inf  # every neighbour pair tested exactly
    _build_lists(b)
    assert not b.counts[3]  # no overflow
    vt, ee = _listed_pairs(b)
    return set(vt), set(ee)


def test_lists_hold_every_touching_pair_at_every_substep(tmp_path):
    """The pair lists, reused over substeps while no vertex has left its skin and refreshed for the
    vertices that have, hold at the end of every substep of the pile, while the cloth falls, lands
    and folds:
    - every pair closer than the thickness (brute force);
    - every pair that a rebuild would list at the same build positions and half-skins, each once.
    They are reused (far fewer rebuilds than substeps), and mostly refreshed instead of rebuilt."""
    sim = clothsim.Simulation(_pile(tmp_path, n=12, duration=1.0))
    sc = sim.solver.self_collision
    tris, edges = sc.arrays.tri_indices, sc.arrays.edge_indices
    touching = 0
    for _ in range(sim.frame_count * sim.substeps):
        sim.substep()
        a = sc.arrays
        vt, ee = _close_pairs(sim.state.particle_q.astype(np.float64), tris, edges, THICKNESS)
        listed_vt, listed_ee = _listed_pairs(a)
        assert len(set(listed_vt)) == len(listed_vt) and len(set(listed_ee)) == len(listed_ee)
        assert vt <= set(listed_vt) and ee <= set(listed_ee)
        full_vt, full_ee = _searched_anew(a)
        assert full_vt <= set(listed_vt) and full_ee <= set(listed_ee)
        touching += len(vt) + len(ee)
    assert touching > 1000  # layers did touch
    assert sc.stats["rebuilds"] < 0.5 * sim.frame_count * sim.substeps
    assert sc.stats["refreshes"] > sc.stats["rebuilds"]


def test_refresh_lists_what_a_search_anew_finds():
    """Two sheets 5 mm apart, the upper one's pairs with the lower one listed; then a patch of 24
    vertices of the upper sheet steps 3 mm along x, out of its skins. One refresh updates the
    lists for the patch (their old pairs dropped, the edges and triangles around them searched
    anew), and they then hold exactly the pairs, each once, that a rebuild's search finds at the
    same build positions and half-skins."""
    lower = grid_cloth((0.2, 0.2), (20, 20), (0.0, 0.0, 0.0))
    upper = grid_cloth((0.2, 0.2), (20, 20), (0.0, 0.005, 0.0))
    n = len(lower.rest_q)
    vertices = np.concatenate([lower.rest_q, upper.rest_q])
    model = _model(vertices, np.concatenate([lower.tri_indices, upper.tri_indices + n]))
    sc = SelfCollision(model)
    rest = model.particle_rest_q
    while not _ensure_lists(rest, rest, sc.arrays):  # the first lists, in buffers grown to fit
        assert sc.needs_retry()
    a = sc.arrays
    assert a.counts[0] > 0 and a.counts[1] > 0  # the layers' pairs
    rebuilds = sc.stats["rebuilds"]
    patch = n + np.nonzero((np.abs(upper.rest_q[:, 0]) < 0.025) & (np.abs(upper.rest_q[:, 2]) < 0.035))[0]
    assert len(patch) == 24 and len(patch) <= REFRESH_MAX_VERTICES
    target = rest.copy()
    target[patch, 0] += 0.003
    assert _ensure_lists(rest, target, a)
    assert sc.stats["rebuilds"] == rebuilds and sc.stats["refreshes"] == 1
    assert sc.stats["refreshed_vertices"] == len(patch)
    listed_vt, listed_ee = _listed_pairs(a)
    assert len(set(listed_vt)) == len(listed_vt) and len(set(listed_ee)) == len(listed_ee)
    moved = set(patch.tolist())
    assert sum(v in moved for v, _ in listed_vt) > len(patch)  # the patch over the lower sheet
    assert (set(listed_vt), set(listed_ee)) == _searched_anew(a)


def test_pile_without_self_collision_passes_through_itself(tmp_path):
    """The same scene with `self_collision = false`: the checker catches the layers passing through
    each other (so the test above tests something)."""
    report = check_result(clothsim.Simulation(_pile(tmp_path, self_collision=False)).run(tmp_path / "out"))
    assert report.pair_count.max() > 0 and not report.ok


def test_self_collision_is_deterministic(tmp_path):
    """Two runs of the same pile give bit-identical positions (serial response, fixed pair order)."""
    finals = []
    for _ in range(2):
        sim = clothsim.Simulation(_pile(tmp_path, duration=0.8))
        for _ in range(sim.frame_count):
            sim.step_frame()
        finals.append(sim.positions)
        assert sim.solver.self_collision.stats["contact_corrections"] > 0
    assert np.array_equal(finals[0], finals[1])


def test_self_collision_does_not_depend_on_the_thread_count(tmp_path):
    """The pair search, the activation and the failsafe's first pass run in fixed chunks of the
    lists that are joined, or searched for their first hit, in list order: the pile gives the same
    bits on one thread as on several (parallel launches forced in both runs)."""
    threads = numba.get_num_threads()
    finals = []
    try:
        for n in (1, max(2, threads)):
            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
            sim = clothsim.Simulation(_pile(tmp_path, 24, duration=0.8))
            sim.solver.launch.forced = True
            for _ in range(sim.frame_count):
                sim.step_frame()
            stats = sim.solver.self_collision.stats
            assert stats["rebuilds"] > 0 and stats["contact_corrections"] > 0
            finals.append((sim.positions.tobytes(), sim.velocities.tobytes(), stats))
    finally:
        numba.set_num_threads(threads)
    assert finals[0] == finals[1]


def test_parallel_activation_and_failsafe_search_equal_one_pass_over_the_lists():
    """With ACTIVATE_PARALLEL_MIN listed pairs or more the activation tests the lists in parallel
    chunks, and with FAILSAFE_PARALLEL_MIN or more the failsafe searches them so for its first
    pair; with fewer, each runs as one pass over each list on the calling thread. Both ways give
    the same: the same active pairs in the same rows with the same reference normals, and the same
    first pair to stop short. Two sheets 2 mm apart, the upper one moving 2 mm down (into
    contact) and one of its vertices through the lower sheet; then the whole cloth moving up."""
    vertices, faces, lower = _two_sheets(24, gap=0.5 * THICKNESS)
    model = _model(vertices, faces, pinned=lower)
    sc = SelfCollision(model)
    q_prev = model.particle_rest_q.copy()
    q = q_prev.copy()
    q[len(lower) :, 1] -= 0.002
    crossing = len(lower) + 24 * 12 + 12
    q[crossing, 1] = -0.01
    while not _ensure_lists(q_prev, q, sc.arrays):
        assert sc.needs_retry()
    a = sc.arrays
    n_vt, n_ee = sc.stats["vertex_triangle_pairs"], sc.stats["edge_edge_pairs"]
    assert n_vt + n_ee >= max(ACTIVATE_PARALLEL_MIN, FAILSAFE_PARALLEL_MIN)
    got = _activate(q_prev, q, a)
    active, ref = a.active[: got[1]].copy(), a.active_ref[: got[1]].copy()
    g = _pair_arrays(a)
    zero = np.int64(0)
    k_vt = _activate_vt(q_prev, q, g, zero, np.int64(n_vt))
    k_ee = _activate_ee(q_prev, q, g, zero, np.int64(n_ee), np.int64(n_vt))
    rows = np.concatenate([np.arange(k_vt), n_vt + np.arange(k_ee)])
    assert got == (k_vt, k_vt + k_ee) and k_vt > 0 and k_ee > 0
    assert np.array_equal(active, a.active[rows]) and np.array_equal(ref, a.active_ref[rows])
    a.failsafe_pass[:] = 0
    first = np.int64(1)
    for end in (q, q_prev + [0.0, 0.001, 0.0]):  # into contact; the whole cloth up, nothing to stop
        while not _ensure_lists(q_prev, end, sc.arrays):
            assert sc.needs_retry()
        g = _pair_arrays(sc.arrays)
        n_vt = np.int64(sc.stats["vertex_triangle_pairs"])
        n = n_vt + sc.stats["edge_edge_pairs"]
        one_pass = _next_unsafe(q_prev, end, g, zero, n, n_vt, first, first)[0]
        assert (one_pass < n) == (end is q)
        assert _first_unsafe(q_prev, end, g, n_vt, n, first) == one_pass


@pytest.mark.parametrize("count", [2, 32, 64])
def test_spread_deals_every_chunk_once_and_each_thread_chunks_from_all_over(count):
    """`_spread` is a permutation of the chunks; the first half of the loop's indices (one
    thread's share of two) takes every other chunk, so both halves of the list."""
    order = [_spread(np.int64(i), count) for i in range(count)]
    assert sorted(order) == list(range(count))
    assert sorted(order[: count // 2]) == list(range(0, count, 2))


def test_pair_buffers_grow_on_demand(tmp_path):
    """Start with pair and grid buffers far too small: the solver grows them and repeats the
    substep (the lists are then rebuilt at its start, so the run differs from one that never ran
    out of room, but not from another run that did), and no frame has intersecting triangles."""
    finals = []
    for _ in range(2):
        sim = clothsim.Simulation(_pile(tmp_path, duration=0.6))
        a = sim.solver.self_collision.arrays
        sim.solver.self_collision.arrays = a._replace(
            vt_pairs=a.vt_pairs[:4].copy(),
            ee_pairs=a.ee_pairs[:4].copy(),
            cell_entries=a.cell_entries[:8].copy(),
        )
        report = check_result(sim.run(tmp_path / "out"))
        assert report.ok, report.summary()
        assert sim.solver.self_collision.arrays.ee_pairs.shape[0] > 4
        finals.append(sim.positions)
    assert np.array_equal(finals[0], finals[1])


@pytest.mark.parametrize("on", [True, False])
def test_scene_key_switches_self_collision(on):
    """Self-collision is on by default; `[cloth] self_collision` survives the dict round trip
    (results store it) and decides whether the stage runs."""
    assert ClothSpec().self_collision is True
    scene = Scene(cloth=ClothSpec(resolution=(8, 8), self_collision=on)).validated()
    assert Scene.from_dict(scene.to_dict()).cloth.self_collision is on
    sim = clothsim.Simulation(scene)
    sim.step_frame()
    assert sim.solver.self_collision is sim.self_collision
    assert sim.self_collision.enabled is on
    assert (sim.self_collision.stats["rebuilds"] > 0) is on


def test_twist_has_no_self_intersection_at_any_frame(tmp_path):
    """The bundled twist scene (two opposite edges turned in opposite directions at pi/3 rad/s
    each, no gravity) at 16 x 16 for 3 s: a full turn of relative twist winds the cloth into a
    rope pressed together by its own tension. No frame has intersecting triangles, the rope's
    layers touch (self-contact corrections) and the pinned edges are exactly on their circles
    (the pins are kinematic: an edge vertex at distance r from the axis has turned by pi/3 t)."""
    n = 16
    scene = clothsim.load_scene(bundled_scene_path("twist"))
    assert scene.cloth.self_collision and scene.simulation.gravity == (0.0, 0.0, 0.0)
    scene = replace(
        scene,
        simulation=replace(scene.simulation, duration=3.0),
        cloth=replace(scene.cloth, resolution=(n, n)),
    ).validated()
    sim = clothsim.Simulation(scene)
    out = sim.run(tmp_path / "out")
    report = check_result(out)
    assert report.ok, report.summary()
    assert sim.self_collision.stats["contact_corrections"] > 0
    rest = sim.model.particle_rest_q
    names = grid_pin_names(n, n)
    angle = math.pi / 3 * sim.time
    for edge, sign in (("edge-x0", 1.0), ("edge-x1", -1.0)):
        idx = np.array(names[edge])
        y, z = rest[idx, 1] - 1.0, rest[idx, 2]
        c, s_ = math.cos(sign * angle), math.sin(sign * angle)
        expected = np.stack([rest[idx, 0], 1.0 + c * y - s_ * z, s_ * y + c * z], axis=1)
        np.testing.assert_allclose(sim.positions[idx], expected, atol=1e-6)  # float32 positions
    # The rope: far from the pins the cloth has wound up; its largest distance from the axis, 0.5 m
    # while flat, is below half of that (0.15 m measured).
    q = sim.positions
    middle = np.abs(rest[:, 0]) < 0.2
    assert np.hypot(q[middle, 1] - 1.0, q[middle, 2]).max() < 0.25


# --------------------------------------------------------------------------------------------
# Several cloths in one scene.


def _two_cloths(*, self_collision: bool = True, n: int = 24, duration: float = 1.5) -> Scene:
    """Two cloths dropped on the lecture's sphere, the smaller one 5 cm above the larger."""
    lower = ClothSpec(
        resolution=(n, n), size=(1.0, 1.0), center=(0.0, 0.45, 0.0), self_collision=self_collision
    )
    upper = replace(lower, size=(0.8, 0.8), center=(0.03, 0.5, -0.02))
    return Scene(
        simulation=SimulationSettings(duration=duration),
        cloth=lower,
        extra_cloths=(upper,),
        colliders=(SphereSpec(center=(0.0, 0.0, 0.0), radius=0.3, friction=0.4),),
    ).validated()


def test_two_cloths_on_the_sphere_do_not_pass_through_each_other(tmp_path):
    """Both cloths are one model (the second one's vertices follow the first one's): no frame has
    intersecting triangles, within or between them, and at the end the upper cloth lies on the
    lower one on the sphere top, at least 3/4 of the thickness above it (as in the pile); without
    self-collision the upper one falls through the lower one onto the sphere. (24 x 24: the checker
    measures the sphere against whole triangles, and a triangle's diagonal of 6 cm sags 1.6 mm
    between its vertices, within the thickness they keep; at 12 x 12 it would sag 7 mm, into the
    sphere. The same sag is why the upper cloth is measured against the lower cloth's triangles,
    not against the sphere: above the middle of a lower triangle it is up to 1.6 mm, 0.4
    thicknesses, nearer the sphere than the lower cloth's vertices are.)"""
    n = 24
    sim = clothsim.Simulation(_two_cloths(n=n))
    assert sim.model.particle_count == 2 * n * n
    report = check_result(sim.run(tmp_path / "on"))
    assert report.ok, report.summary()
    q = sim.positions
    lower, upper = q[: n * n], q[n * n :]
    # Near the top of the sphere (within 5 cm of its vertical axis) the lower cloth rests on the
    # sphere at radius + thickness, and the upper one on the lower one.
    near_top = [np.hypot(c[:, 0], c[:, 2]) < 0.05 for c in (lower, upper)]
    radius_lower = np.linalg.norm(lower[near_top[0]], axis=1)
    assert radius_lower.min() == pytest.approx(0.3 + THICKNESS, abs=1e-5)
    lower_faces = sim.faces[sim.faces.max(axis=1) < n * n]
    gap = [
        min(
            math.sqrt(point_triangle_closest(tuple(p), tuple(lower[a]), tuple(lower[b]), tuple(lower[c]))[0])
            for a, b, c in lower_faces
            if np.linalg.norm(lower[[a, b, c]].mean(axis=0) - p) < 0.1
        )
        for p in upper[near_top[1]]
    ]
    assert min(gap) >= 0.75 * THICKNESS  # kept apart
    assert np.median(gap) < 2 * THICKNESS  # and lying on it
    off = check_result(clothsim.Simulation(_two_cloths(n=n, self_collision=False)).run(tmp_path / "off"))
    assert off.pair_count.max() > 0


def test_cloth_array_round_trip_and_single_table(tmp_path):
    """`[[cloth]]` gives several cloths, a single `[cloth]` table stays one; the dict round trip
    keeps them; cloths of different materials cannot share one model."""
    scene = _two_cloths()
    assert len(scene.cloths) == 2 and isinstance(scene.to_dict()["cloth"], list)
    assert Scene.from_dict(scene.to_dict()).cloths == scene.cloths
    single = Scene(cloth=ClothSpec(resolution=(8, 8))).validated()
    assert single.cloths == (single.cloth,) and isinstance(single.to_dict()["cloth"], dict)
    path = tmp_path / "two.toml"
    path.write_text(
        "[[cloth]]\nresolution = [8, 8]\n[[cloth]]\nresolution = [6, 6]\ncenter = [0.0, 0.7, 0.0]\n"
        'material = "silk"\n'
    )
    with pytest.raises(clothsim.SceneError, match="share one material"):
        clothsim.load_scene(path)


def test_stack_scene_has_no_intersection_at_any_frame(tmp_path):
    """The bundled stack (three cloths dropped onto the sphere, one onto the other) at about 24 x 24
    each for 1.5 s: no frame has intersecting triangles or a penetration of the sphere, and on the
    sphere top the three cloths lie in their order, each at least 3/4 of the thickness above the
    one below (resolutions as in the two-cloth test, for the checker's whole-triangle sphere test)."""
    scene = clothsim.load_scene(bundled_scene_path("stack"))
    resolutions = ((24, 24), (22, 22), (20, 20))
    cloths = [replace(c, resolution=r) for c, r in zip(scene.cloths, resolutions, strict=True)]
    scene = replace(
        scene,
        simulation=replace(scene.simulation, duration=1.5),
        cloth=cloths[0],
        extra_cloths=tuple(cloths[1:]),
    ).validated()
    sim = clothsim.Simulation(scene)
    report = check_result(sim.run(tmp_path / "out"))
    assert report.ok, report.summary()
    q = sim.positions
    bounds = np.cumsum([0] + [r[0] * r[1] for r in resolutions])
    radii = []
    for start, end in zip(bounds[:-1], bounds[1:], strict=True):
        part = q[start:end]
        near_top = np.hypot(part[:, 0], part[:, 2]) < 0.05
        radii.append(np.linalg.norm(part[near_top], axis=1).min())
    assert radii[0] == pytest.approx(0.3 + THICKNESS, abs=1e-5)
    assert radii[1] >= radii[0] + 0.75 * THICKNESS and radii[2] >= radii[1] + 0.75 * THICKNESS
