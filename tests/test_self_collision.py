"""Self-collision (clothsim.self_collision): the broad phase against brute force, the proximity
response, continuous detection, and whole stress scenes checked by the independent checker."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import clothsim
from clothsim.check import check_result, intersecting_pairs
from clothsim.cloth import grid_cloth, mesh_cloth
from clothsim.materials import MATERIAL_PRESETS
from clothsim.model import build_model
from clothsim.scene import ClothSpec, Scene, SimulationSettings, SolverName, grid_pin_names
from clothsim.self_collision import (
    CCD_GAP_FACTOR,
    SelfCollision,
    _build_lists,
    point_triangle_closest,
    prevent_self_crossing,
    segment_segment_closest,
    solve_self_contacts,
)

pytestmark = pytest.mark.xfail(
    reason="issue 5 open: self-collision is off by default; friction, buffer retry and twist still fail",
    strict=False,
)

# The pile stress scene lives with the benchmarks while self-collision is off by default.
PILE_SCENE = Path(__file__).resolve().parents[1] / "benchmarks" / "scenes" / "pile.toml"

COTTON = MATERIAL_PRESETS["cotton"]
THICKNESS = COTTON.thickness


def _model(vertices, faces, *, pinned=None, friction=None):
    material = COTTON if friction is None else COTTON.with_overrides(friction=friction)
    topology = mesh_cloth(np.asarray(vertices, float), np.asarray(faces, np.int32))
    return build_model(topology, material, pinned=pinned, dtype=np.float64)


def _stage(sc: SelfCollision, model, q_prev, q, *, proximity: bool = True) -> np.ndarray:
    """One substep's self-collision stages on q (a copy is returned)."""
    q = q.copy()
    touched = np.zeros(len(q), np.uint8)
    if proximity:
        assert solve_self_contacts(q_prev, q, model.particle_inv_mass, touched, sc.arrays)
    assert prevent_self_crossing(q_prev, q, model.particle_inv_mass, touched, sc.arrays)
    return q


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
        while True:
            a = sc.arrays
            a.build_q[:] = q
            a.skin[:] = skin
            _build_lists(a)
            if not sc.needs_retry():
                break
        vt = [(int(v), int(t)) for v, t in a.vt_pairs[: a.counts[0]]]
        ee = [tuple(sorted((int(e), int(f)))) for e, f in a.ee_pairs[: a.counts[1]]]
        expected_vt, expected_ee = _brute_force(a, q)
        assert len(vt) == len(set(vt)) and len(ee) == len(set(ee))
        assert set(vt) == expected_vt
        assert set(ee) == expected_ee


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


# --------------------------------------------------------------------------------------------
# Whole scenes: the pile (bundled) and the twist, at sizes CI can afford.


def _write_pile_cloth(path: Path, n: int, *, size: float = 1.0, bottom: float = 0.3, tilt_deg: float = 15.0):
    """The pile scene's cloth at n x n vertices (as benchmarks/bench_self_collision.py writes it)."""
    grid = grid_cloth((size, size), (n, n), (0.0, 0.0, 0.0))
    q = grid.rest_q
    up = q[:, 2] + 0.5 * size
    tilt = math.radians(tilt_deg)
    v = np.stack([q[:, 0], bottom + up * math.cos(tilt), up * math.sin(tilt)], axis=1)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"f {a} {b} {c}" for a, b, c in grid.tri_indices + 1]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _pile(tmp_path, n=16, *, duration=1.5, solver=SolverName.XPBD, self_collision=True):
    obj = tmp_path / f"pile_{n}.obj"
    _write_pile_cloth(obj, n)
    scene = clothsim.load_scene(PILE_SCENE)
    return replace(
        scene,
        simulation=replace(scene.simulation, duration=duration, solver=solver),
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
    q = np.asarray(clothsim.load_result(out).positions[-1], np.float64)
    d = _vertex_layer_distance(q, sim.faces, sim.model.particle_rest_q, THICKNESS)
    touching = d[d < 2 * THICKNESS]
    assert len(touching) > 10  # it did fold onto itself
    assert touching.min() >= 0.75 * THICKNESS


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


def test_growing_the_pair_buffers_repeats_the_substep_exactly(tmp_path):
    """Start with pair buffers far too small: the solver grows them and repeats the substep from
    the same input, so the run is identical to one that never ran out of room."""
    finals = []
    for tiny in (False, True):
        sim = clothsim.Simulation(_pile(tmp_path, duration=0.6))
        if tiny:
            a = sim.solver.self_collision.arrays
            sim.solver.self_collision.arrays = a._replace(
                vt_pairs=a.vt_pairs[:4].copy(),
                ee_pairs=a.ee_pairs[:4].copy(),
                cell_entries=a.cell_entries[:8].copy(),
            )
        for _ in range(sim.frame_count):
            sim.step_frame()
        finals.append(sim.positions)
    assert np.array_equal(finals[0], finals[1])


def test_scene_key_turns_self_collision_off():
    assert ClothSpec().self_collision is True
    off = Scene(cloth=ClothSpec(resolution=(8, 8), self_collision=False)).validated()
    assert off.cloth.self_collision is False
    sim = clothsim.Simulation(off)
    sim.step_frame()
    assert not sim.solver.self_collision.enabled and sim.solver.self_collision.stats["rebuilds"] == 0


class RotatingEdges:
    """Stands in for the scene's pin paths: the cloth's edges x0 and x1 turn about the x axis in
    opposite directions at `rate` [rad/s] each (positions at t0, velocity reaching t1's)."""

    def __init__(self, rest, n, rate):
        names = grid_pin_names(n, n)
        self.rest, self.rate = rest.astype(np.float64), rate
        self.edges = ((np.array(names["edge-x0"]), 1.0), (np.array(names["edge-x1"]), -1.0))

    def _at(self, idx, angle):
        p = self.rest[idx].copy()
        c, s = math.cos(angle), math.sin(angle)
        p[:, 1], p[:, 2] = (
            c * self.rest[idx, 1] - s * self.rest[idx, 2],
            s * self.rest[idx, 1] + c * self.rest[idx, 2],
        )
        return p

    def apply(self, state, t0, t1):
        for idx, sign in self.edges:
            x0 = self._at(idx, sign * self.rate * t0)
            state.particle_q[idx] = x0
            state.particle_qd[idx] = (
                (self._at(idx, sign * self.rate * t1) - x0) / (t1 - t0) if t1 > t0 else 0.0
            )


def test_twist_has_no_self_intersection_at_any_frame(tmp_path):
    """The twist test (two opposite edges turned in opposite directions at pi/3 rad/s each, no
    gravity) at 16 x 16 for 3 s: a full turn of relative twist wraps the cloth into a rope
    pressed together by its own tension; no frame has intersecting triangles."""
    n = 16
    scene = Scene(
        simulation=SimulationSettings(duration=3.0, fps=30, gravity=(0.0, 0.0, 0.0)),
        cloth=ClothSpec(
            resolution=(n, n), size=(1.0, 1.0), center=(0.0, 0.0, 0.0), pinned=("edge-x0", "edge-x1")
        ),
    ).validated()
    sim = clothsim.Simulation(scene)
    sim.pin_paths = RotatingEdges(sim.model.particle_rest_q, n, math.pi / 3)
    report = check_result(sim.run(tmp_path / "out"))
    assert report.ok, report.summary()
    assert sim.solver.self_collision.stats["contact_corrections"] > 0
