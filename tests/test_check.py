"""The independent checker (clothsim.check): exact triangle-triangle tests on hand-made pairs, the
broad phase against brute force, collider penetration, results on disk and `clothsim check`."""

from __future__ import annotations

import argparse
import itertools
import json
from fractions import Fraction

import numpy as np
import pytest

from clothsim.check import (
    PENETRATION_TOLERANCE,
    _classify_pair,
    _exact_triangles_intersect,
    _pose,
    add_check_command,
    check_result,
    intersecting_pairs,
    triangles_intersect,
)
from clothsim.materials import MATERIAL_PRESETS
from clothsim.results import ResultWriter
from clothsim.scene import ClothSpec, KeyframeSpec, PlaneSpec, Scene, SphereSpec

A = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""The reference triangle in the plane z = 0."""

# (name, triangle B, whether it has a point in common with A). Touching counts (closed triangles).
CASES = [
    ("piercing", [[0.25, 0.25, -0.5], [0.25, 0.25, 0.5], [1.0, 1.0, 0.5]], True),
    ("parallel above", A + [0.0, 0.0, 1e-3], False),
    ("parallel a hair above", A + [0.0, 0.0, 1e-12], False),
    ("vertex on the face", [[0.25, 0.25, 0.0], [0.25, 0.25, 1.0], [0.5, 0.1, 1.0]], True),
    ("vertex a hair above the face", [[0.25, 0.25, 1e-15], [0.25, 0.25, 1.0], [0.5, 0.1, 1.0]], False),
    ("edge through an edge", [[0.5, -0.5, -0.5], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5]], True),
    ("edge past an edge", [[0.5, -0.5 - 1e-9, -0.5], [0.5, 0.5 - 1e-9, 0.5], [0.5, -0.5 - 1e-9, 0.5]], False),
    ("beside, plane crossing", [[2.0, 2.0, -1.0], [2.0, 2.0, 1.0], [3.0, 2.0, 0.0]], False),
    ("coplanar overlap", [[0.2, 0.2, 0.0], [2.0, 0.2, 0.0], [0.2, 2.0, 0.0]], True),
    ("coplanar inside", [[0.1, 0.1, 0.0], [0.3, 0.1, 0.0], [0.1, 0.3, 0.0]], True),
    ("coplanar apart", A + [1.5, 0.0, 0.0], False),
    ("coplanar edge along an edge", [[0.5, 0.0, 0.0], [1.5, 0.0, 0.0], [1.0, -1.0, 0.0]], True),
    ("coplanar edge a hair off", [[0.5, -1e-12, 0.0], [1.5, -1e-12, 0.0], [1.0, -1.0, 0.0]], False),
    ("common corner point", [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.0, 1.0]], True),
    ("zero area, piercing", [[0.2, 0.2, -1.0], [0.2, 0.2, 1.0], [0.2, 0.2, 0.5]], True),
    ("zero area, apart", [[0.2, 0.2, 1.0], [0.2, 0.2, 2.0], [0.2, 0.2, 1.5]], False),
]


@pytest.mark.parametrize("name, other, expected", CASES, ids=[c[0] for c in CASES])
def test_hand_made_pairs(name, other, expected):
    """Every case, in both orders and for every cyclic vertex order (the answer is a property of
    the two point sets), and through the exact integer test alone."""
    b = np.asarray(other, float)
    for rot in range(3):
        ra, rb = np.roll(A, rot, axis=0), np.roll(b, rot, axis=0)
        assert triangles_intersect(ra, rb) is expected
        assert triangles_intersect(rb, ra) is expected
        assert triangles_intersect(ra[::-1], rb) is expected
    assert _exact_triangles_intersect(A, b) is expected


def _orient(a, b, c, d) -> int:
    """Exact sign of det[a - d, b - d, c - d] in rational arithmetic (the test's own predicate)."""
    m = [[Fraction(float(x)) - Fraction(float(y)) for x, y in zip(p, d, strict=True)] for p in (a, b, c)]
    det = (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )
    return (det > 0) - (det < 0)


def _generic_reference(a, b) -> bool:
    """Two triangles in general position meet iff an edge of one crosses the other (no touching)."""
    for s, t in ((a, b), (b, a)):
        for k in range(3):
            p, q = s[k], s[(k + 1) % 3]
            if _orient(*t, p) * _orient(*t, q) < 0:
                signs = {_orient(p, q, t[i], t[(i + 1) % 3]) for i in range(3)}
                if len(signs) == 1:
                    return True
    return False


def test_random_pairs_agree_with_a_rational_reference():
    """Random pairs in general position (at unit scale and squeezed to near-touching): the fast
    path, where it decides, and the exact path agree with an edge-crossing test in rational
    arithmetic."""
    rng = np.random.default_rng(7)
    scratch = (np.empty((3, 3)), np.empty((3, 3)), np.empty((17, 3)), np.empty(17))
    decided = 0
    for k in range(600):
        a = rng.uniform(-1, 1, (3, 3))
        b = rng.uniform(-1, 1, (3, 3))
        if k % 2:  # near-coplanar, nearly touching pairs: the filter must hand these on
            normal = np.cross(a[1] - a[0], a[2] - a[0])
            weights = rng.uniform(-0.5, 1.5, (3, 3))
            b = weights @ a / weights.sum(axis=1, keepdims=True)
            b += rng.uniform(-1e-9, 1e-9, (3, 1)) * normal / np.linalg.norm(normal)
        expected = _generic_reference(a, b)
        p = np.concatenate([a, b])
        state, _ = _classify_pair(p, np.arange(3), np.arange(3, 6), *scratch)
        if state >= 0:
            decided += 1
            assert bool(state) is expected
        assert _exact_triangles_intersect(a, b) is expected
        assert triangles_intersect(a, b) is expected
    assert decided > 300  # the filter decides most pairs by itself


def _grid(n: int, size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    from clothsim.cloth import grid_cloth

    g = grid_cloth((size, size), (n, n), (0.0, 0.0, 0.0))
    return g.rest_q.copy(), g.tri_indices


def _brute_force_pairs(q, faces) -> set[tuple[int, int]]:
    out = set()
    for a, b in itertools.combinations(range(len(faces)), 2):
        if set(faces[a]) & set(faces[b]):
            continue
        if triangles_intersect(q[faces[a]], q[faces[b]]):
            out.add((a, b))
    return out


def test_flat_and_wavy_cloth_have_no_intersections():
    q, faces = _grid(32)
    assert len(intersecting_pairs(q, faces)[0]) == 0
    q[:, 1] = 0.01 * np.sin(12.0 * q[:, 0]) * np.cos(9.0 * q[:, 2])
    assert len(intersecting_pairs(q, faces)[0]) == 0


def test_crossing_sheets_match_brute_force():
    """Two sheets of one mesh crossing at an angle: the grid broad phase finds exactly the pairs an
    all-pairs search finds, no pair shares a vertex, and the deepest come first."""
    qa, fa = _grid(7, 0.6)
    qb, fb = _grid(7, 0.6)
    qb = qb[:, [1, 0, 2]] + [0.05, 0.013, 0.1]  # the second sheet stands upright through the first
    q = np.concatenate([qa, qb])
    faces = np.concatenate([fa, fb + len(qa)])
    pairs, depth = intersecting_pairs(q, faces)
    assert {tuple(p) for p in pairs.tolist()} == _brute_force_pairs(q, faces)
    assert len(pairs) > 0
    assert all(not set(faces[a]) & set(faces[b]) for a, b in pairs)
    assert np.all(np.diff(depth) <= 0) and depth[0] > 0


def test_neighbours_are_excluded_but_folds_are_not():
    """A triangle folded flat onto its neighbour shares an edge with it (excluded); folding the
    third triangle of a strip back through the first is an intersection."""
    q = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 2, 0], [1, 2, 0]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    assert len(intersecting_pairs(q, faces)[0]) == 0
    folded = q.copy()
    folded[4] = [0.2, 0.3, 0.1]  # triangle 2 (2, 3, 4) folds back over triangle 0 ...
    folded[5] = [0.9, 0.3, -0.1]  # ... and triangle 3 (3, 5, 4) crosses it
    pairs = {tuple(p) for p in intersecting_pairs(folded, faces)[0].tolist()}
    assert pairs == _brute_force_pairs(folded, faces)
    assert (0, 3) in pairs


# --------------------------------------------------------------------------------------------
# Results on disk.


def _write_result(directory, scene: Scene, frames: list[np.ndarray], faces, times=None):
    writer = ResultWriter(
        directory, scene=scene.to_dict(), faces=faces, particle_count=len(frames[0]), fps=30.0
    )
    with writer:
        for k, q in enumerate(frames):
            writer.write_frame(k / 30.0 if times is None else times[k], q)
    return directory


def _strip_scene(colliders=()) -> Scene:
    return Scene(cloth=ClothSpec(resolution=(6, 2)), colliders=tuple(colliders)).validated()


def _strip(n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A 6 x 2 grid cloth's vertices (index j * 6 + i) flat in z = 0 (x = i, y = j) and its faces."""
    from clothsim.cloth import grid_cloth

    g = grid_cloth((5.0, 1.0), (n, 2), (2.5, 0.0, 0.5))
    q = g.rest_q[:, [0, 2, 1]].copy()  # x along the strip, y across, z = 0
    return q, g.tri_indices


def _looped(q: np.ndarray) -> np.ndarray:
    """The strip's last three columns turned upright through its first cell."""
    out = q.copy()
    for j in range(2):
        for i, z in zip(range(3, 6), (1.0, 0.05, -1.0), strict=True):
            out[j * 6 + i] = [0.4 + 0.05 * i, j, z]
    return out


def test_check_result_reports_intersections_and_penetration(tmp_path):
    q, faces = _strip()
    scene = _strip_scene([PlaneSpec(point=(0.0, 0.0, -0.5), normal=(0.0, 0.0, 1.0))])
    sunk = q.copy()
    sunk[0, 2] = -0.5 - 0.002  # vertex 0 two millimetres behind the plane
    out = _write_result(tmp_path / "r", scene, [q, _looped(q), sunk], faces)
    report = check_result(out)
    assert report.frame_count == 3
    assert report.pair_count[0] == 0 and report.pair_count[2] == 0
    assert report.pair_count[1] > 0
    a, b, depth = report.worst_pairs[1][0]
    assert not set(faces[a]) & set(faces[b]) and depth > 0
    thickness = scene.cloth.resolved_material().thickness
    # Frame 1 reaches down to z = -1, half a metre behind the plane.
    assert report.penetration[1] == pytest.approx(0.5, abs=1e-6)  # positions are stored as float32
    assert report.penetration[2] == pytest.approx(0.002, abs=1e-6)
    assert report.thickness_violation[2] == pytest.approx(0.002 + thickness, abs=1e-6)
    assert report.penetration[0] == 0.0 and report.thickness_violation[0] == 0.0
    assert report.failed_frames == [1, 2] and not report.ok
    assert "FAIL" in report.frame_line(1) and "FAIL" not in report.frame_line(0)


def test_sphere_penetration_is_measured_on_the_surface(tmp_path):
    """A flat cloth whose vertex 0 lies 1 mm inside a sphere right below it: the closest point of
    the cloth to the centre is that vertex, so the penetration is 1 mm; a shallower dip, within
    the tolerance, passes."""
    q, faces = _strip()
    r = 0.3
    centre = q[0] - [0.0, 0.0, r - 0.001]
    deep = Scene(cloth=ClothSpec(resolution=(6, 2)), colliders=(SphereSpec(center=tuple(centre), radius=r),))
    report = check_result(_write_result(tmp_path / "deep", deep.validated(), [q], faces))
    assert report.penetration[0] == pytest.approx(0.001, abs=1e-9)
    assert report.penetration_collider[0] == "#1 sphere"
    centre = q[0] - [0.0, 0.0, r - 0.5 * PENETRATION_TOLERANCE]
    shallow = Scene(
        cloth=ClothSpec(resolution=(6, 2)), colliders=(SphereSpec(center=tuple(centre), radius=r),)
    )
    assert check_result(_write_result(tmp_path / "shallow", shallow.validated(), [q], faces)).ok


def test_moving_collider_is_checked_at_each_frame_time(tmp_path):
    """A sphere moving up at 1 m/s reaches the cloth 0.1 m above it between frames 3 and 4."""
    q, faces = _strip()
    centre = q[0] - [0.0, 0.0, 0.4]
    scene = Scene(
        cloth=ClothSpec(resolution=(6, 2)),
        colliders=(SphereSpec(center=tuple(centre), radius=0.3, velocity=(0.0, 0.0, 1.0)),),
    ).validated()
    report = check_result(
        _write_result(tmp_path / "r", scene, [q] * 5, faces, times=[0.0, 0.03, 0.06, 0.09, 0.12])
    )
    assert report.penetration[:4].max() == 0.0
    assert report.penetration[4] == pytest.approx(0.02, abs=1e-9)


def test_checker_poses_agree_with_the_solvers_motion():
    """The checker evaluates collider motion itself; it must agree with clothsim.keyframes."""
    from clothsim.keyframes import Keyframes, RigidMotion, quat_from_rotvec

    rng = np.random.default_rng(3)
    for _ in range(5):
        r0, r1, v, w = rng.normal(size=(4, 3))
        keyed = SphereSpec(
            keyframes=(KeyframeSpec(0.0, (0, 0, 0), tuple(r0)), KeyframeSpec(1.0, (1, 2, 3), tuple(r1)))
        )
        motion = RigidMotion(
            position=np.zeros(3),
            rotation=quat_from_rotvec(r0),
            keyframes=Keyframes(
                np.array([0.0, 1.0]),
                np.array([[0, 0, 0], [1, 2, 3.0]]),
                np.array([quat_from_rotvec(r0), quat_from_rotvec(r1)]),
            ),
        )
        spinning = SphereSpec(rotation=tuple(r0), velocity=tuple(v), angular_velocity=tuple(w))
        turning = RigidMotion(
            position=np.zeros(3), rotation=quat_from_rotvec(r0), velocity=v, angular_velocity=w
        )
        for t in (0.0, 0.3, 0.77, 1.5):
            for spec, reference in ((keyed, motion), (spinning, turning)):
                p, rot = _pose(spec, (0.0, 0.0, 0.0), t)
                p_ref, rot_ref = reference.pose(t)
                np.testing.assert_allclose(p, p_ref, atol=1e-12)
                np.testing.assert_allclose(rot, rot_ref, atol=1e-9)


# --------------------------------------------------------------------------------------------
# The command line.


def _run_cli(*argv) -> int:
    parser = argparse.ArgumentParser(prog="clothsim")
    add_check_command(parser.add_subparsers())
    args = parser.parse_args(list(argv))
    return args.func(args)


def test_cli_exit_status_and_output(tmp_path, capsys):
    q, faces = _strip()
    clean = _write_result(tmp_path / "clean", _strip_scene(), [q, q], faces)
    assert _run_cli("check", str(clean)) == 0
    out = capsys.readouterr().out
    assert "2 frames checked" in out and "OK" in out
    bad = _write_result(tmp_path / "bad", _strip_scene(), [q, _looped(q)], faces)
    report_file = tmp_path / "report.json"
    assert _run_cli("check", str(bad), "--json", str(report_file)) == 1
    out = capsys.readouterr().out
    assert "frame    1" in out and "intersecting triangle pair" in out and "FAIL" in out
    data = json.loads(report_file.read_text())
    assert data["ok"] is False and data["frames"][1]["intersecting_pairs"] > 0
    assert _run_cli("check", str(bad), "--all-frames") == 1
    assert "frame    0" in capsys.readouterr().out


@pytest.mark.parametrize("what", ["missing", "not a result"])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, what):
    target = tmp_path / "nothing"
    if what == "not a result":
        target.mkdir()
        (target / "notes.txt").write_text("hello")
    assert _run_cli("check", str(target)) == 2
    err = capsys.readouterr().err
    assert err.startswith("clothsim check: ") and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_result_of_several_cloths_with_a_missing_mesh_is_still_checked(tmp_path):
    """A result of a `[[cloth]]` scene whose cloth OBJ is gone (moved to another machine): the
    checker still reads the cloths' shared material and the analytic colliders from the header."""
    q, faces = _strip()
    scene = _strip_scene([PlaneSpec(point=(0.0, 0.0, -0.5), normal=(0.0, 0.0, 1.0))])
    data = scene.to_dict()
    mesh_cloth = {"shape": "mesh", "mesh": str(tmp_path / "gone.obj"), "material": "denim"}
    data["cloth"] = [mesh_cloth, dict(mesh_cloth)]
    writer = ResultWriter(tmp_path / "r", scene=data, faces=faces, particle_count=len(q), fps=30.0)
    with writer:
        writer.write_frame(0.0, q)
    report = check_result(tmp_path / "r")
    assert report.ok and report.colliders == ["#1 plane"]
    assert report.thickness == MATERIAL_PRESETS["denim"].thickness
