"""Collider shapes: signed distance, normals and surface velocity against closed-form answers; the
mesh collider against brute force; keyframe interpolation; the scene keys of every shape."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

import clothsim
from clothsim.colliders import build_colliders, still_colliders
from clothsim.contact import resolve_contacts
from clothsim.keyframes import (
    Keyframes,
    quat_from_matrix,
    quat_from_rotvec,
    quat_to_matrix,
    rotation_between,
    rotvec_from_quat,
)
from clothsim.mesh_collider import mesh_geometry, query_stack
from clothsim.scene import (
    BoxSpec,
    CapsuleSpec,
    CylinderSpec,
    KeyframeSpec,
    MeshSpec,
    PinKeyframeSpec,
    PinSpec,
    PlaneSpec,
    Scene,
    SceneError,
    SphereSpec,
)

EXACT = 1e-12
"""Closed-form shapes evaluated in float64: agreement to rounding of coordinates of order 1 m."""

ROTATED = 1e-9
"""Through a rotation matrix built from a quaternion (a few ulps per product): still rounding."""

RNG = np.random.default_rng(7)


def _rotate(rotvec, points):
    return np.asarray(points, float) @ quat_to_matrix(quat_from_rotvec(rotvec)).T


def _answers(spec, points):
    colliders = build_colliders([spec])
    return colliders.signed_distance(np.asarray(points, float), 0)


# --------------------------------------------------------------------------------------------
# Analytic shapes at hand-picked points: faces, edges, corners, inside and outside.

# Box of size (2, 1, 0.5) (half extents h = (1, 0.5, 0.25)) about (0.5, 0, 0), turned 30 deg
# about z. Points in the box's frame, with the distance and normal worked out by hand:
# outside a face: d = q_k; outside an edge or corner: d = |max(q, 0)| with q = |x| - h;
# inside: d = max_k q_k, the normal of that face.
BOX_CASES = [
    ((1.2, 0.1, 0.0), 0.2, (1, 0, 0)),  # off the +x face
    ((-1.3, 0.2, -0.1), 0.3, (-1, 0, 0)),  # off the -x face
    ((1.3, 0.9, 0.0), 0.5, (0.6, 0.8, 0)),  # off the (+x, +y) edge: (0.3, 0.4) from it
    ((1.1, 0.7, 0.45), 0.3, (1 / 3, 2 / 3, 2 / 3)),  # off the (+x, +y, +z) corner: (0.1, 0.2, 0.2)
    ((-1.1, -0.7, -0.45), 0.3, (-1 / 3, -2 / 3, -2 / 3)),  # the opposite corner
    ((0.9, 0.0, 0.0), -0.1, (1, 0, 0)),  # inside, nearest the +x face
    ((0.2, 0.45, 0.1), -0.05, (0, 1, 0)),  # inside, nearest the +y face
    ((0.0, 0.0, -0.2), -0.05, (0, 0, -1)),  # inside, nearest the -z face
    ((1.0, 0.5, 0.25), 0.0, None),  # on the corner
]


def test_box_distance_and_normal_at_faces_edges_and_corners():
    rotvec = (0.0, 0.0, math.radians(30.0))
    center = np.array([0.5, 0.0, 0.0])
    spec = BoxSpec(center=tuple(center), size=(2.0, 1.0, 0.5), rotation=rotvec)
    local = np.array([c[0] for c in BOX_CASES])
    d, n = _answers(spec, _rotate(rotvec, local) + center)
    for k, (_, distance, normal) in enumerate(BOX_CASES):
        assert d[k] == pytest.approx(distance, abs=ROTATED)
        if normal is not None:
            assert n[k] == pytest.approx(_rotate(rotvec, [normal])[0], abs=ROTATED)


def test_sphere_and_plane_distance_and_normal():
    # sphere: d = |x - c| - r, n = (x - c) / |x - c|
    center = np.array([1.0, 2.0, 3.0])
    dirs = RNG.normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = RNG.uniform(0.01, 1.0, size=50)
    d, n = _answers(SphereSpec(center=tuple(center), radius=0.3), center + radii[:, None] * dirs)
    assert d == pytest.approx(radii - 0.3, abs=EXACT)
    assert n == pytest.approx(dirs, abs=1e-12)
    # plane: d = (x - p) . n, the same normal everywhere
    normal = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    points = RNG.uniform(-1, 1, size=(50, 3))
    d, n = _answers(PlaneSpec(point=(0.0, 1.0, 0.0), normal=tuple(normal)), points)
    assert d == pytest.approx((points - [0.0, 1.0, 0.0]) @ normal, abs=EXACT)
    assert np.allclose(n, normal, atol=EXACT)


def test_plane_turned_by_rotation():
    """A plane's normal is given in its own frame; `rotation` turns it: +y turned 90 deg about x
    is +z."""
    d, n = _answers(PlaneSpec(normal=(0.0, 1.0, 0.0), rotation=(math.pi / 2, 0.0, 0.0)), [[0.3, 0.7, 0.2]])
    assert d[0] == pytest.approx(0.2, abs=ROTATED)
    assert n[0] == pytest.approx([0.0, 0.0, 1.0], abs=ROTATED)


# Capsule r = 0.1 around the segment from (-0.3, 0, 0) to (0.3, 0, 0) (axis x, length 0.6):
# d = |x - c| - r with c the nearest point of the segment.
CAPSULE_CASES = [
    ((0.1, 0.25, 0.0), 0.15, (0, 1, 0)),  # beside the side
    ((0.5, 0.0, 0.0), 0.1, (1, 0, 0)),  # beyond the +x cap, on the axis
    ((0.4, 0.1, 0.1), math.sqrt(0.03) - 0.1, (1 / math.sqrt(3),) * 3),  # off the cap, diagonally
    ((0.0, 0.05, 0.0), -0.05, (0, 1, 0)),  # inside, above the axis
    (
        (-0.35, 0.0, -0.03),
        math.hypot(0.05, 0.03) - 0.1,
        (-0.05 / math.hypot(0.05, 0.03), 0, -0.03 / math.hypot(0.05, 0.03)),
    ),
]

# Cylinder r = 0.2, height 0.4 about the z axis: dr = rho - r, dz = |z| - h; both > 0: the rim,
# d = sqrt(dr^2 + dz^2); otherwise d = max(dr, dz).
CYLINDER_CASES = [
    ((0.3, 0.0, 0.1), 0.1, (1, 0, 0)),  # beside the side
    ((0.05, 0.0, 0.35), 0.15, (0, 0, 1)),  # above the +z cap
    ((0.0, -0.1, -0.3), 0.1, (0, 0, -1)),  # below the -z cap
    ((0.23, 0.0, 0.24), 0.05, (0.6, 0, 0.8)),  # off the rim: (0.03, 0.04) from it
    ((0.0, 0.15, 0.0), -0.05, (0, 1, 0)),  # inside, nearest the side
    ((0.0, 0.0, 0.18), -0.02, (0, 0, 1)),  # inside, nearest the cap
]


@pytest.mark.parametrize(
    ("spec", "cases"),
    [
        (CapsuleSpec(radius=0.1, length=0.6, axis=(1.0, 0.0, 0.0)), CAPSULE_CASES),
        (CylinderSpec(radius=0.2, height=0.4, axis=(0.0, 0.0, 1.0)), CYLINDER_CASES),
    ],
    ids=["capsule", "cylinder"],
)
def test_capsule_and_cylinder_distance_and_normal(spec, cases):
    d, n = _answers(spec, [c[0] for c in cases])
    for k, (_, distance, normal) in enumerate(cases):
        assert d[k] == pytest.approx(distance, abs=ROTATED)
        assert n[k] == pytest.approx(normal, abs=ROTATED)


# Independent formulations of each shape's signed distance, for random points: the distance to
# the nearest point of the solid (clamping) outside, minus the distance to the nearest face inside.
def _box_reference(x, h):
    outside = np.linalg.norm(x - np.clip(x, -h, h), axis=1)
    inside = np.min(h - np.abs(x), axis=1)
    return np.where(outside > 0, outside, -inside)


def _capsule_reference(x, r, h):
    c = np.zeros_like(x)
    c[:, 1] = np.clip(x[:, 1], -h, h)
    return np.linalg.norm(x - c, axis=1) - r


def _cylinder_reference(x, r, h):
    rho = np.hypot(x[:, 0], x[:, 2])
    dr, dy = rho - r, np.abs(x[:, 1]) - h
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dy, 0))
    return np.where((dr > 0) | (dy > 0), outside, np.maximum(dr, dy))


@pytest.mark.parametrize(
    ("spec", "reference"),
    [
        (BoxSpec(size=(0.6, 0.2, 0.4)), lambda x: _box_reference(x, np.array([0.3, 0.1, 0.2]))),
        (CapsuleSpec(radius=0.15, length=0.3), lambda x: _capsule_reference(x, 0.15, 0.15)),
        (CylinderSpec(radius=0.25, height=0.3), lambda x: _cylinder_reference(x, 0.25, 0.15)),
        (SphereSpec(radius=0.3), lambda x: np.linalg.norm(x, axis=1) - 0.3),
    ],
    ids=["box", "capsule", "cylinder", "sphere"],
)
def test_random_points_against_a_reference_and_normals_are_gradients(spec, reference):
    """Random points inside and outside, moved and turned with the collider: the distance matches
    an independent formula, and the normal is the distance's gradient (central differences,
    error O(eps^2) + rounding/eps ~ 1e-6) wherever the gradient is defined (|grad| = 1)."""
    rotvec, center = (0.3, -0.5, 0.8), np.array([0.1, 0.2, -0.3])
    moved = type(spec)(**{**spec.__dict__, "rotation": rotvec, "center": tuple(center)})
    local = RNG.uniform(-0.5, 0.5, size=(400, 3))
    world = _rotate(rotvec, local) + center
    d, n = _answers(moved, world)
    assert d == pytest.approx(reference(local), abs=ROTATED)
    eps = 1e-6
    grad = np.stack(
        [
            (_answers(moved, world + eps * e)[0] - _answers(moved, world - eps * e)[0]) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )
    regular = np.abs(np.linalg.norm(grad, axis=1) - 1.0) < 1e-4  # off the medial axis
    assert regular.mean() > 0.9
    assert n[regular] == pytest.approx(grad[regular], abs=1e-5)


# --------------------------------------------------------------------------------------------
# Mesh collider against brute force.


def _closest_points_brute_force(points, triangles):
    """Nearest point of any triangle to each point: the projection onto the triangle's plane when
    it falls inside, else the nearest point of the three edges (all triangles, all points)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    best = np.full(len(points), np.inf)
    nearest = np.zeros_like(points)
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    for k, p in enumerate(points):
        proj = p - ((p - a) * normal).sum(1, keepdims=True) * normal
        inside = np.ones(len(a), bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(v - u, proj - u) * normal).sum(1) >= 0
        candidates = [np.where(inside[:, None], proj, np.inf)]
        for u, v in ((a, b), (b, c), (c, a)):
            t = np.clip(((p - u) * (v - u)).sum(1) / ((v - u) ** 2).sum(1), 0, 1)
            candidates.append(u + t[:, None] * (v - u))
        for cand in candidates:
            dist = np.linalg.norm(cand - p, axis=1)
            j = int(np.argmin(dist))
            if dist[j] < best[k]:
                best[k], nearest[k] = dist[j], cand[j]
    return best, nearest


def _winding_number(points, triangles):
    """Generalised winding number: sum of the triangles' solid angles over 4 pi (Van Oosterom &
    Strackee 1983); 1 inside a closed outward-oriented mesh, 0 outside."""
    out = np.zeros(len(points))
    for k, p in enumerate(points):
        a, b, c = triangles[:, 0] - p, triangles[:, 1] - p, triangles[:, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = (a * np.cross(b, c)).sum(1)
        den = la * lb * lc + (a * b).sum(1) * lc + (a * c).sum(1) * lb + (b * c).sum(1) * la
        out[k] = 2.0 * np.arctan2(num, den).sum() / (4 * np.pi)
    return out


def _write_obj(path: Path, vertices, faces) -> Path:
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def torus_obj(tmp_path_factory):
    torus = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1, major_sections=40, minor_sections=16)
    return _write_obj(tmp_path_factory.mktemp("mesh") / "torus.obj", torus.vertices, torus.faces), torus


def test_closed_mesh_matches_brute_force_on_random_points(torus_obj):
    """Torus (1,280 triangles) moved and turned: unsigned distance and nearest point as a brute
    force search over every triangle gives them, and the sign as the winding number says (for
    points not within 1e-6 m of the surface, where the sign is a matter of rounding)."""
    path, torus = torus_obj
    rotvec, translate = np.array([0.4, 0.2, -0.3]), np.array([0.2, 0.5, -0.1])
    spec = MeshSpec(mesh=str(path), translate=tuple(translate), rotation=tuple(rotvec), scale=1.5)
    local = RNG.uniform(-0.7, 0.7, size=(300, 3))
    local[:100] *= 0.3  # many near the tube
    d, n = _answers(spec, _rotate(rotvec, local) + translate)
    triangles = 1.5 * torus.vertices[torus.faces]
    distance, nearest = _closest_points_brute_force(local, triangles)
    assert np.abs(d) == pytest.approx(distance, abs=1e-9)
    inside = _winding_number(local, triangles) > 0.5
    clear = distance > 1e-6
    assert np.array_equal((d < 0)[clear], inside[clear])
    assert inside.sum() > 10
    # the normal points from the nearest surface point to the point (outward where inside)
    sign = np.where(d < 0, -1.0, 1.0)
    direction = sign[:, None] * (local - nearest) / distance[:, None]
    assert _rotate(-rotvec, n)[clear] == pytest.approx(direction[clear], abs=1e-6)


def test_mesh_box_matches_the_analytic_box():
    """A box as 12 triangles gives the box's exact signed distance (edges and corners included):
    the pseudo-normal sign is exact for closed meshes (Baerentzen & Aanaes 2005)."""
    box = trimesh.creation.box(extents=(0.6, 0.2, 0.4))
    mesh = mesh_geometry(box.vertices, box.faces)
    assert mesh.closed
    from clothsim.mesh_collider import mesh_distance

    stack = query_stack()
    points = RNG.uniform(-0.5, 0.5, size=(500, 3))
    d = np.array(
        [
            mesh_distance(
                mesh.tri_vertices,
                mesh.tri_normals,
                mesh.bvh_bounds,
                mesh.bvh_nodes,
                0,
                True,
                *p,
                np.inf,
                stack,
            )[0]
            for p in points
        ]
    )
    assert d == pytest.approx(_box_reference(points, np.array([0.3, 0.1, 0.2])), abs=EXACT)


def test_inside_out_closed_mesh_is_turned_outside_out():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    mesh = mesh_geometry(box.vertices, box.faces[:, ::-1])
    assert mesh.closed
    centroids = mesh.tri_vertices.reshape(-1, 3, 3).mean(axis=1)
    assert (np.einsum("ij,ij->i", centroids, mesh.tri_normals[:, 0:3]) > 0).all()


def test_open_sheet_is_unsigned_on_both_sides(tmp_path):
    """An open sheet (a 0.5 m square, 8 triangles) has no inside: both sides at distance |y|
    above its interior, with the normal pointing towards the point."""
    v = np.array([[x, 0.0, z] for z in (-0.25, 0.0, 0.25) for x in (-0.25, 0.0, 0.25)])
    f = [[0, 3, 1], [1, 3, 4], [1, 4, 2], [2, 4, 5], [3, 6, 4], [4, 6, 7], [4, 7, 5], [5, 7, 8]]
    path = _write_obj(tmp_path / "sheet.obj", v, f)
    colliders = build_colliders([MeshSpec(mesh=str(path))])
    assert not colliders.meshes[0].closed
    points = RNG.uniform(-0.2, 0.2, size=(100, 3))
    d, n = colliders.signed_distance(points, 0)
    assert d == pytest.approx(np.abs(points[:, 1]), abs=EXACT)
    assert n[:, 1] == pytest.approx(np.sign(points[:, 1]), abs=EXACT)
    # off the sheet's edge: the distance to the edge line
    d, n = colliders.signed_distance([[0.35, 0.1, 0.0]], 0)
    assert d[0] == pytest.approx(math.hypot(0.1, 0.1), abs=EXACT)


def test_mesh_query_with_a_bound_stops_at_the_root(torus_obj):
    """A bounded query far from the mesh answers the bound (a lower bound of the distance)."""
    from clothsim.colliders import shape_distance

    colliders = build_colliders([MeshSpec(mesh=str(torus_obj[0]))])
    stack = query_stack()
    d = shape_distance(colliders.arrays, 0, 5.0, 5.0, 5.0, 0.1, stack)[0]
    assert d == 0.1


# --------------------------------------------------------------------------------------------
# Motion: keyframes, surface velocity.


def test_rotations_round_trip():
    for v in RNG.normal(size=(20, 3)):
        v = v / np.linalg.norm(v) * RNG.uniform(0.0, math.pi * 0.99)
        q = quat_from_rotvec(v)
        assert rotvec_from_quat(q) == pytest.approx(v, abs=1e-12)
        m = quat_to_matrix(q)
        assert m @ m.T == pytest.approx(np.eye(3), abs=1e-12)
        assert abs(np.dot(quat_from_matrix(m), q)) == pytest.approx(1.0, abs=1e-12)
    assert rotation_between((0, 1, 0), (0, -1, 0)) @ [0, 1, 0] == pytest.approx([0, -1, 0], abs=1e-12)


def test_keyframes_interpolate_linearly_and_by_slerp():
    """Half-way between a pose and the same turned 90 deg about y, the rotation is 45 deg about y
    (slerp keeps a constant angular velocity) and the position is the midpoint; outside the
    keyframes the first and last poses hold."""
    k = Keyframes(
        times=np.array([1.0, 3.0]),
        positions=np.array([[0.0, 0.0, 0.0], [2.0, 4.0, 0.0]]),
        rotations=np.array([quat_from_rotvec([0, 0, 0]), quat_from_rotvec([0, math.pi / 2, 0])]),
    )
    assert k.position(2.0) == pytest.approx([1.0, 2.0, 0.0])
    assert k.position(1.5) == pytest.approx([0.5, 1.0, 0.0])
    assert rotvec_from_quat(k.rotation(2.0)) == pytest.approx([0, math.pi / 4, 0], abs=1e-12)
    assert rotvec_from_quat(k.rotation(1.5)) == pytest.approx([0, math.pi / 8, 0], abs=1e-12)
    assert k.position(0.0) == pytest.approx([0, 0, 0]) and k.position(9.0) == pytest.approx([2, 4, 0])
    assert rotvec_from_quat(k.rotation(9.0)) == pytest.approx([0, math.pi / 2, 0], abs=1e-12)


def test_keyframed_collider_pose_and_velocity():
    """A box keyframed from x = 0 to x = 1 m in 2 s while turning a quarter turn about y: at
    t = 1 s it is half-way, moving at 0.5 m/s and turning at pi/4 rad/s; the surface velocity
    at a point r from its centre is v + w x r."""
    box = BoxSpec(
        size=(0.2, 0.2, 0.2),
        keyframes=(
            KeyframeSpec(0.0, (0, 0, 0), (0, 0, 0)),
            KeyframeSpec(2.0, (1, 0, 0), (0, math.pi / 2, 0)),
        ),
    )
    colliders = build_colliders([box])
    colliders.update(1.0, 1.0 + 1e-3)
    a = colliders.arrays
    assert a.params[0, 0:3] == pytest.approx([0.5 + 0.5e-3, 0, 0], abs=1e-12)
    assert a.velocity[0] == pytest.approx([0.5, 0, 0], abs=1e-9)
    assert a.angular_velocity[0] == pytest.approx([0, math.pi / 4, 0], abs=1e-9)
    from clothsim.colliders import collider_surface_velocity

    x = a.params[0, 0:3] + np.array([0.0, 0.0, 0.1])
    v = collider_surface_velocity(a, 0, *x)
    assert v == pytest.approx(a.velocity[0] + np.cross(a.angular_velocity[0], [0, 0, 0.1]), abs=1e-12)
    # The face point at +x, 0.1 from the centre, is at the surface (d = 0) at the end pose.
    tip = a.params[0, 0:3] + quat_to_matrix(quat_from_rotvec([0, math.pi / 4 * (1 + 1e-3), 0])) @ [0.1, 0, 0]
    assert colliders.signed_distance([tip], 0)[0][0] == pytest.approx(0.0, abs=1e-9)


def test_spinning_sphere_surface_velocity():
    """A sphere spinning at pi rad/s about y: its surface at (r, 0, 0) moves at (0, 0, -pi r)."""
    colliders = build_colliders([SphereSpec(radius=0.3, angular_velocity=(0.0, math.pi, 0.0))])
    colliders.update(0.5, 0.5 + 1e-3)
    from clothsim.colliders import collider_surface_velocity

    v = collider_surface_velocity(colliders.arrays, 0, 0.3, 0.0, 0.0)
    assert v == pytest.approx((0.0, 0.0, -math.pi * 0.3), abs=1e-12)


# --------------------------------------------------------------------------------------------
# Scene keys.

GRID = "[cloth]\nresolution = [4, 4]\n"


def _load(tmp_path, text: str) -> Scene:
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return clothsim.load_scene(path)


def test_every_shape_reads_from_toml_with_defaults(tmp_path, torus_obj):
    obj = tmp_path / "shape.obj"
    obj.write_text(Path(torus_obj[0]).read_text())
    scene = _load(
        tmp_path,
        GRID
        + """
[[colliders]]
shape = "box"
size = [1.0, 0.02, 0.5]
rotation = [0.0, 0.5, 0.0]
thickness = 0.001
[[colliders]]
shape = "capsule"
radius = 0.05
length = 0.4
axis = [1, 0, 0]
velocity = [0.0, 0.0, 1.0]
[[colliders]]
shape = "cylinder"
radius = 0.1
height = 0.3
angular_velocity = [0.0, 3.14, 0.0]
[[colliders]]
shape = "mesh"
mesh = "shape.obj"
scale = 2.0
[[colliders.keyframes]]
time = 0.0
[[colliders.keyframes]]
time = 1.0
position = [0.0, 1.0, 0.0]
rotation = [0.0, 1.0, 0.0]
""",
    )
    box, capsule, cylinder, mesh = scene.colliders
    assert box == BoxSpec(size=(1.0, 0.02, 0.5), rotation=(0.0, 0.5, 0.0), thickness=0.001)
    assert capsule == CapsuleSpec(radius=0.05, length=0.4, axis=(1.0, 0.0, 0.0), velocity=(0.0, 0.0, 1.0))
    assert cylinder.angular_velocity == (0.0, 3.14, 0.0) and cylinder.friction == 0.4
    assert mesh.mesh == str(obj.resolve()) and mesh.scale == 2.0
    # a keyframe without position or rotation takes the collider's own
    assert mesh.keyframes == (
        KeyframeSpec(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        KeyframeSpec(1.0, (0.0, 1.0, 0.0), (0.0, 1.0, 0.0)),
    )
    assert scene.validated() == scene  # the dict round trip keeps keyframes


def test_pins_read_from_toml_and_round_trip(tmp_path):
    scene = _load(
        tmp_path,
        GRID
        + """
[[pins]]
vertices = ["corner-x1z1", 0]
[[pins.keyframes]]
time = 0.0
offset = [0.0, 0.0, 0.0]
[[pins.keyframes]]
time = 1.0
position = [0.0, 1.0, 0.0]
""",
    )
    assert scene.pins == (
        PinSpec(
            vertices=("corner-x1z1", 0),
            keyframes=(
                PinKeyframeSpec(0.0, offset=(0.0, 0.0, 0.0)),
                PinKeyframeSpec(1.0, position=(0.0, 1.0, 0.0)),
            ),
        ),
    )
    assert scene.validated() == scene


BAD_COLLIDERS = [
    ("shape = 'box'\nsize = [1.0, 0.0, 1.0]", ["size", "[1.0, 0.0, 1.0]", "numbers > 0"]),
    ("shape = 'box'", ["missing", "size"]),
    ("shape = 'capsule'\nradius = 0.0\nlength = 1.0", ["radius", "0.0", "> 0"]),
    ("shape = 'capsule'\nradius = 0.1\nlength = -1.0", ["length", "-1.0", ">= 0"]),
    ("shape = 'capsule'\nradius = 0.1\nlength = 1.0\naxis = [0, 0, 0]", ["axis", "non-zero"]),
    ("shape = 'cylinder'\nradius = 0.1\nheight = 0", ["height", "0", "> 0"]),
    ("shape = 'sphere'\nradius = 0.1\nthickness = -0.01", ["thickness", "-0.01", ">= 0"]),
    ("shape = 'sphere'\nradius = 0.1\nangular_velocity = [1, 2]", ["angular_velocity", "list of 3 numbers"]),
    ("shape = 'sphere'\nradius = 0.1\nrotation = 'x'", ["rotation", "'x'", "list of 3 numbers"]),
    ("shape = 'mesh'\nmesh = 'nowhere.obj'", ["mesh", "nowhere.obj", "not found"]),
    ("shape = 'mesh'\nmesh = 'empty.obj'", ["mesh", "empty.obj", "no faces"]),
    ("shape = 'mesh'\nmesh = 'flat.obj'", ["mesh", "flat.obj", "zero area"]),
    ("shape = 'mesh'\nmesh = 'shape.obj'\nscale = 0", ["scale", "0", "> 0"]),
    ("shape = 'sphere'\nradius = 0.1\nkeyframes = 3", ["keyframes", "3", "array of tables"]),
    (
        "shape = 'sphere'\nradius = 0.1\n"
        "[[colliders.keyframes]]\ntime = 1.0\n[[colliders.keyframes]]\ntime = 0.5",
        ["keyframes #2", "time = 0.5", "greater than", "keyframe #1"],
    ),
    (
        "shape = 'sphere'\nradius = 0.1\n[[colliders.keyframes]]\ntime = -1.0",
        ["keyframes #1", "time", "-1.0", ">= 0"],
    ),
    (
        "shape = 'sphere'\nradius = 0.1\n[[colliders.keyframes]]\nposition = [0, 0, 0]",
        ["keyframes #1", "missing", "time"],
    ),
    (
        "shape = 'sphere'\nradius = 0.1\n[[colliders.keyframes]]\ntime = 0\nspeed = 1",
        ["keyframes #1", "unknown key", "speed"],
    ),
    (
        "shape = 'sphere'\nradius = 0.1\nvelocity = [1, 0, 0]\n[[colliders.keyframes]]\ntime = 0",
        ["velocity", "[1.0, 0.0, 0.0]", "keyframes"],
    ),
]


@pytest.mark.parametrize(("body", "words"), BAD_COLLIDERS)
def test_bad_collider_values_are_rejected_with_a_clear_error(tmp_path, body, words):
    (tmp_path / "empty.obj").write_text("# no faces\nv 0 0 0\n")
    (tmp_path / "shape.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(SceneError) as info:
        _load(tmp_path, GRID + "[[colliders]]\n" + body + "\n")
    message = str(info.value)
    assert message.startswith(str(tmp_path / "scene.toml")) and "[[colliders]] #1" in message
    for word in words:
        assert word in message


BAD_PINS = [
    (
        "vertices = ['corner-x9']\n[[pins.keyframes]]\ntime = 0\noffset = [0, 0, 0]",
        ["unknown name", "corner-x9"],
    ),
    ("vertices = [16]\n[[pins.keyframes]]\ntime = 0\noffset = [0, 0, 0]", ["vertex index 16", "16 vertices"]),
    ("vertices = []\n[[pins.keyframes]]\ntime = 0\noffset = [0, 0, 0]", ["vertices = []", "at least one"]),
    ("vertices = [1]", ["missing", "keyframes"]),
    ("vertices = [1]\n[[pins.keyframes]]\ntime = 0", ["keyframes #1", "exactly one", "offset", "position"]),
    (
        "vertices = [1]\n[[pins.keyframes]]\ntime = 0\noffset = [0, 0, 0]\nposition = [0, 0, 0]",
        ["keyframes #1", "exactly one"],
    ),
    (
        "vertices = [1]\n[[pins.keyframes]]\ntime = 1\noffset = [0, 0, 0]\n"
        "[[pins.keyframes]]\ntime = 1\noffset = [0, 0, 0]",
        ["keyframes #2", "time = 1.0", "greater than"],
    ),
    ("vertices = [5]\n[[pins.keyframes]]\ntime = 0\noffset = [0, 0, 0]", ["vertex 5", "[cloth] pinned"]),
]


@pytest.mark.parametrize(("body", "words"), BAD_PINS)
def test_bad_pins_are_rejected_with_a_clear_error(tmp_path, body, words):
    with pytest.raises(SceneError) as info:
        _load(tmp_path, GRID + "pinned = [5]\n[[pins]]\n" + body + "\n")
    message = str(info.value)
    assert message.startswith(str(tmp_path / "scene.toml")) and "[[pins]] #1" in message
    for word in words:
        assert word in message


def test_still_colliders_are_those_whose_pose_the_substep_does_not_change():
    """Contact measures a far particle's path in world axes, without the frame transforms, only
    against a collider whose start and end poses in the substep are the same: a static one, or a
    moving one at rest. A translating or a spinning collider maps the path differently at its two
    ends."""
    colliders = build_colliders(
        [
            SphereSpec(),
            BoxSpec(velocity=(1.0, 0.0, 0.0)),
            SphereSpec(angular_velocity=(0.0, 2.0, 0.0)),
            PlaneSpec(),
            BoxSpec(velocity=(0.0, 0.0, 0.0)),
        ]
    )
    colliders.update(0.0, 0.01)
    assert still_colliders(colliders.arrays.params) == 0b11001
    colliders.update(0.01, 0.01)  # a substep of no length: nothing moves
    assert still_colliders(colliders.arrays.params) == 0b11111


@pytest.mark.parametrize("moving", [False, True])
def test_response_keeps_out_a_particle_that_detection_did_not_list(moving):
    """Detection lists particles from their predicted positions; one that the constraints then
    carried far (here from 5 cm above the sphere to 2 cm inside it, listed for nothing) is swept
    at response all the same, against a still or a moving sphere, and ends at the reach from the
    surface; a far particle that barely moved is left alone."""
    thickness = 0.004
    velocity = (0.0, 0.0, 0.1) if moving else (0.0, 0.0, 0.0)
    colliders = build_colliders([SphereSpec(radius=0.3, friction=0.0, velocity=velocity)])
    colliders.update(0.0, 1e-3)
    assert still_colliders(colliders.arrays.params) == (0 if moving else 1)
    q_prev = np.array([[0.0, 0.35, 0.0], [1.0, 1.0, 1.0]], np.float32)
    q = np.array([[0.0, 0.28, 0.0], [1.0, 1.00001, 1.0]], np.float32)
    far = q[1].copy()
    touched = np.zeros(2, np.uint8)
    nothing = np.zeros(1, np.int32)
    resolve_contacts(
        colliders.arrays,
        q_prev,
        q,
        np.ones(2, np.float32),
        thickness,
        nothing,
        nothing,
        np.zeros(1, np.int64),
        touched,
    )
    assert touched.tolist() == [1, 0]
    d, _ = colliders.signed_distance(q)
    assert d[0] == pytest.approx(thickness, abs=1e-6)  # float32 coordinates of order 0.3 m
    np.testing.assert_array_equal(q[1], far)
