"""Collider shapes: signed distance, outward normal and surface velocity, at rest or moving.

Colliders are packed into flat arrays (`ColliderArrays`, held by a `ColliderSet`) so that
detection and response run in compiled code. Every collider is a shape in its own frame placed by
a rigid pose (origin and rotation) that can change over time: constant linear and angular
velocity, or keyframes (`clothsim.keyframes`). Each substep `ColliderSet.update(t0, t1)` writes
the poses at the substep's start and end into the arrays, and the velocities that carry one onto
the other; contact (`clothsim.contact`) works in the collider's frame, where a moving collider is
at rest and the cloth's motion relative to it is a straight sweep.

Shapes, in the collider frame (all distances exact Euclidean, negative inside):
    sphere    radius r about the origin.
    plane     through the origin with unit normal n (the free side is where n points).
    box       half extents (hx, hy, hz) about the origin, faces along the axes.
    capsule   the points within r of the segment from (0, -h, 0) to (0, h, 0).
    cylinder  radius r about the y axis, flat caps at y = -h and y = h.
    mesh      a triangle mesh (`clothsim.mesh_collider`): signed if closed, unsigned if open.
The shape codes are an internal detail of this module: scenes name shapes by string.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple

import numpy as np
from numba import njit

from clothsim.constraints import EPSILON_LENGTH
from clothsim.keyframes import Keyframes, RigidMotion, quat_from_rotvec, rotation_between
from clothsim.mesh_collider import (
    MeshGeometry,
    load_collider_mesh,
    mesh_distance,
    mesh_geometry,
    mesh_within,
    pack_meshes,
    query_stack,
)
from clothsim.scene import BoxSpec, CapsuleSpec, CylinderSpec, MeshSpec, PlaneSpec, SphereSpec

__all__ = [
    "ColliderKind",
    "ColliderArrays",
    "ColliderSet",
    "build_colliders",
    "collider_signed_distance",
    "collider_surface_velocity",
    "signed_distances",
    "shape_distance",
    "shape_within",
    "sphere_distance",
    "plane_distance",
    "box_distance",
    "capsule_distance",
    "cylinder_distance",
    "to_collider_frame",
    "from_collider_frame",
    "still_colliders",
    "STILL_BITS",
    "world_path_length2",
    "PARAM_COUNT",
    "P_POSITION",
    "P_ROTATION",
    "P_POSITION_START",
    "P_ROTATION_START",
    "P_THICKNESS",
    "P_SHAPE",
]

P_POSITION = 0
"""`collider_params` columns 0:3: the collider's origin at the end of the substep [m]."""
P_ROTATION = 3
"""Columns 3:12: rotation matrix from the collider frame to world at the end of the substep,
row-major (world = R local + origin)."""
P_POSITION_START = 12
"""Columns 12:15: origin at the start of the substep [m]."""
P_ROTATION_START = 15
"""Columns 15:24: rotation at the start of the substep."""
P_THICKNESS = 24
"""Column 24: the collider's thickness [m], added to the cloth's: contact keeps particles this
much farther from the shape (a sheet with thickness 0.01 is a 2 cm slab)."""
P_SHAPE = 25
"""Columns 25:29: shape parameters in the collider frame. Sphere: r. Plane: n (3). Box: hx, hy,
hz. Capsule: r, h (half the length between the cap centres). Cylinder: r, h (half the height).
Mesh: root node of its BVH in the mesh arrays, 1.0 if closed else 0.0."""
SHAPE_PARAM_COUNT = 4
PARAM_COUNT = P_SHAPE + SHAPE_PARAM_COUNT
"""Width of a row of `collider_params`."""


class ColliderKind(IntEnum):
    """Internal shape codes used inside kernels (the scene uses the names)."""

    SPHERE = 0
    PLANE = 1
    BOX = 2
    CAPSULE = 3
    CYLINDER = 4
    MESH = 5


_SPHERE = int(ColliderKind.SPHERE)
_PLANE = int(ColliderKind.PLANE)
_BOX = int(ColliderKind.BOX)
_CAPSULE = int(ColliderKind.CAPSULE)
_CYLINDER = int(ColliderKind.CYLINDER)
_MESH = int(ColliderKind.MESH)


class ColliderArrays(NamedTuple):
    """What the kernels see of the colliders: one argument, read-only inside a substep.

    Attributes:
        kind: shape code (ColliderKind), shape (C,), int32.
        params: poses, thickness and shape parameters (see P_*), shape (C, PARAM_COUNT), float64.
        friction: Coulomb friction coefficient of cloth on each collider, shape (C,), float64.
        velocity: linear velocity [m/s] of each collider's origin over the substep, (C, 3), float64.
        angular_velocity: angular velocity [rad/s] about the origin, world axes, (C, 3), float64.
        mesh_tri_vertices, mesh_tri_normals, mesh_bvh_bounds, mesh_bvh_nodes: every mesh
            collider's triangles and BVH (`clothsim.mesh_collider`), (T, 9), (T, 21), (N, 6)
            float64 and (N, 3) int32; empty without mesh colliders.
    """

    kind: np.ndarray
    params: np.ndarray
    friction: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    mesh_tri_vertices: np.ndarray
    mesh_tri_normals: np.ndarray
    mesh_bvh_bounds: np.ndarray
    mesh_bvh_nodes: np.ndarray


@dataclass
class ColliderSet:
    """All colliders of a scene: the kernels' arrays and, for moving colliders, their motion.

    Attributes:
        arrays: the arrays the kernels read (`ColliderArrays`); `update` rewrites their poses
            and velocities in place.
        motions: the motion of each collider (`clothsim.keyframes.RigidMotion`), shape (C,).
        meshes: the geometry of each mesh collider, in collider order.
    """

    arrays: ColliderArrays
    motions: tuple[RigidMotion, ...] = ()
    meshes: tuple[MeshGeometry, ...] = ()
    _moving: tuple[int, ...] = field(init=False, default=(), repr=False)

    def __post_init__(self) -> None:
        self._moving = tuple(k for k, m in enumerate(self.motions) if not m.is_static)
        for k in range(self.collider_count):
            self._write_pose(k, 0.0, 0.0)

    @property
    def collider_count(self) -> int:
        return len(self.arrays.kind)

    def signed_distance(self, points: np.ndarray, collider: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance [m] of points (N, 3) [m] to one collider's surface at its current pose
        (negative inside; unsigned for an open mesh; thickness not included), shape (N,), and
        the outward unit normals, shape (N, 3), float64."""
        points = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        d = np.empty(len(points))
        n = np.empty((len(points), 3))
        _signed_distance_points(self.arrays, collider, points, d, n)
        return d, n

    def signed_distances(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [m] of points (N, 3) [m] to every collider, shape (N, C), float64."""
        points = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        out = np.empty((len(points), self.collider_count))
        signed_distances(self.arrays, points, out)
        return out

    def update(self, t0: float, t1: float) -> None:
        """Write every moving collider's poses at t0 (substep start) and t1 (end) [s], and the
        velocities that carry one onto the other, into `arrays`."""
        for k in self._moving:
            self._write_pose(k, t0, t1)

    def _write_pose(self, k: int, t0: float, t1: float) -> None:
        params = self.arrays.params
        motion = self.motions[k]
        p0, r0 = motion.pose(t0)
        p1, r1 = (p0, r0) if t1 == t0 else motion.pose(t1)
        params[k, P_POSITION_START : P_POSITION_START + 3] = p0
        params[k, P_ROTATION_START : P_ROTATION_START + 9] = r0.reshape(-1)
        params[k, P_POSITION : P_POSITION + 3] = p1
        params[k, P_ROTATION : P_ROTATION + 9] = r1.reshape(-1)
        v, w = motion.velocities(t0, t1)
        self.arrays.velocity[k] = v
        self.arrays.angular_velocity[k] = w


def _spec_origin(spec) -> tuple[float, float, float]:
    if isinstance(spec, PlaneSpec):
        return spec.point
    if isinstance(spec, MeshSpec):
        return spec.translate
    return spec.center


def _spec_motion(spec, shape_rotation: np.ndarray) -> RigidMotion:
    keyframes = None
    if spec.keyframes:
        keyframes = Keyframes(
            times=np.array([k.time for k in spec.keyframes], np.float64),
            positions=np.array([k.position for k in spec.keyframes], np.float64),
            rotations=np.array([quat_from_rotvec(k.rotation) for k in spec.keyframes], np.float64),
        )
    return RigidMotion(
        position=np.asarray(_spec_origin(spec), np.float64),
        rotation=quat_from_rotvec(spec.rotation),
        velocity=np.asarray(spec.velocity, np.float64),
        angular_velocity=np.asarray(spec.angular_velocity, np.float64),
        keyframes=keyframes,
        shape_rotation=shape_rotation,
    )


def build_colliders(specs) -> ColliderSet:
    """Pack collider specs (SphereSpec, PlaneSpec, BoxSpec, CapsuleSpec, CylinderSpec,
    MeshSpec) into a ColliderSet; mesh files are read and their BVHs built here.

    Raises:
        ValueError: a mesh file cannot be read or has no usable triangle (scene validation
            reports these as SceneError first).
    """
    count = len(specs)
    kind = np.zeros(count, np.int32)
    params = np.zeros((count, PARAM_COUNT))
    friction = np.zeros(count)
    motions, meshes = [], []
    s = P_SHAPE
    for k, spec in enumerate(specs):
        shape_rotation = np.eye(3)
        if isinstance(spec, SphereSpec):
            kind[k] = ColliderKind.SPHERE
            params[k, s] = spec.radius
        elif isinstance(spec, PlaneSpec):
            kind[k] = ColliderKind.PLANE
            n = np.asarray(spec.normal, float)
            params[k, s : s + 3] = n / np.linalg.norm(n)
        elif isinstance(spec, BoxSpec):
            kind[k] = ColliderKind.BOX
            params[k, s : s + 3] = 0.5 * np.asarray(spec.size, float)
        elif isinstance(spec, (CapsuleSpec, CylinderSpec)):
            kind[k] = ColliderKind.CAPSULE if isinstance(spec, CapsuleSpec) else ColliderKind.CYLINDER
            params[k, s] = spec.radius
            params[k, s + 1] = 0.5 * (spec.length if isinstance(spec, CapsuleSpec) else spec.height)
            shape_rotation = rotation_between((0.0, 1.0, 0.0), spec.axis)
        elif isinstance(spec, MeshSpec):
            kind[k] = ColliderKind.MESH
            vertices, faces = load_collider_mesh(spec.mesh)
            meshes.append(mesh_geometry(vertices * spec.scale, faces))
            params[k, s + 1] = 1.0 if meshes[-1].closed else 0.0
        else:
            raise TypeError(f"unknown collider spec {spec!r}")
        params[k, P_THICKNESS] = spec.thickness
        friction[k] = spec.friction
        motions.append(_spec_motion(spec, shape_rotation))
    tri_vertices, tri_normals, bounds, nodes, roots = pack_meshes(meshes)
    mesh_colliders = np.flatnonzero(kind == ColliderKind.MESH)
    params[mesh_colliders, s] = roots
    arrays = ColliderArrays(
        kind=kind,
        params=params,
        friction=friction,
        velocity=np.zeros((count, 3)),
        angular_velocity=np.zeros((count, 3)),
        mesh_tri_vertices=tri_vertices,
        mesh_tri_normals=tri_normals,
        mesh_bvh_bounds=bounds,
        mesh_bvh_nodes=nodes,
    )
    return ColliderSet(arrays, tuple(motions), tuple(meshes))


# --------------------------------------------------------------------------------------------
# Shapes in their own frame: pure functions of the point, (d, n0, n1, n2) with d < 0 inside.


@njit(cache=True, inline="always")
def sphere_distance(r, x0, x1, x2):
    """Sphere of radius r about the origin: d = |x| - r, n = x / |x| (the lecture's test)."""
    length = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if length < EPSILON_LENGTH:  # at the centre every direction is nearest; pick +y
        return -r, 0.0, 1.0, 0.0
    return length - r, x0 / length, x1 / length, x2 / length


@njit(cache=True, inline="always")
def plane_distance(n0, n1, n2, x0, x1, x2):
    """Plane through the origin with unit normal n: d = x . n."""
    return x0 * n0 + x1 * n1 + x2 * n2, n0, n1, n2


@njit(cache=True)
def box_distance(hx, hy, hz, x0, x1, x2):
    """Box of half extents h about the origin. With q = |x| - h per axis: outside,
    d = |max(q, 0)| and n points from the nearest face, edge or corner; inside, d = max_k q_k < 0
    and n is the normal of the nearest face (Quilez, "distance functions": exact)."""
    q0, q1, q2 = abs(x0) - hx, abs(x1) - hy, abs(x2) - hz
    s0 = 1.0 if x0 >= 0.0 else -1.0
    s1 = 1.0 if x1 >= 0.0 else -1.0
    s2 = 1.0 if x2 >= 0.0 else -1.0
    if q0 > 0.0 or q1 > 0.0 or q2 > 0.0:
        m0, m1, m2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
        d = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        return d, s0 * m0 / d, s1 * m1 / d, s2 * m2 / d
    if q0 >= q1 and q0 >= q2:
        return q0, s0, 0.0, 0.0
    if q1 >= q2:
        return q1, 0.0, s1, 0.0
    return q2, 0.0, 0.0, s2


@njit(cache=True)
def capsule_distance(r, h, x0, x1, x2):
    """Capsule: d = |x - c| - r with c the nearest point of the segment (0, +-h, 0)."""
    c1 = min(max(x1, -h), h)
    e1 = x1 - c1
    length = math.sqrt(x0 * x0 + e1 * e1 + x2 * x2)
    if length < EPSILON_LENGTH:  # on the axis: every radial direction is nearest; pick +x
        return -r, 1.0, 0.0, 0.0
    return length - r, x0 / length, e1 / length, x2 / length


@njit(cache=True)
def cylinder_distance(r, h, x0, x1, x2):
    """Capped cylinder of radius r about the y axis, |y| <= h. With dr = rho - r (rho the
    distance from the axis) and dy = |y| - h: outside both, d = sqrt(dr^2 + dy^2) (the rim);
    otherwise d = max(dr, dy), the nearer of the side and the cap."""
    rho = math.sqrt(x0 * x0 + x2 * x2)
    u0, u2 = 1.0, 0.0  # on the axis every radial direction is nearest; pick +x
    if rho > EPSILON_LENGTH:
        u0, u2 = x0 / rho, x2 / rho
    dr = rho - r
    dy = abs(x1) - h
    sy = 1.0 if x1 >= 0.0 else -1.0
    if dr > 0.0 and dy > 0.0:
        d = math.sqrt(dr * dr + dy * dy)
        return d, dr * u0 / d, dy * sy / d, dr * u2 / d
    if dr > dy:
        return dr, u0, 0.0, u2
    return dy, 0.0, sy, 0.0


@njit(cache=True, inline="always")
def shape_distance(colliders, c, x0, x1, x2, max_distance, stack):
    """Distance of the point x (collider frame) to collider c's shape and the outward unit
    normal there (collider frame): (d, n0, n1, n2), d < 0 inside.

    max_distance [m] bounds a mesh query (the analytic shapes ignore it): a mesh with no point
    within it answers d = max_distance. stack: `clothsim.mesh_collider.query_stack()`.
    """
    kind = colliders.kind[c]
    p = colliders.params
    s = P_SHAPE
    if kind == _SPHERE:
        return sphere_distance(p[c, s], x0, x1, x2)
    if kind == _PLANE:
        return plane_distance(p[c, s], p[c, s + 1], p[c, s + 2], x0, x1, x2)
    if kind == _BOX:
        return box_distance(p[c, s], p[c, s + 1], p[c, s + 2], x0, x1, x2)
    if kind == _CAPSULE:
        return capsule_distance(p[c, s], p[c, s + 1], x0, x1, x2)
    if kind == _CYLINDER:
        return cylinder_distance(p[c, s], p[c, s + 1], x0, x1, x2)
    return mesh_distance(
        colliders.mesh_tri_vertices,
        colliders.mesh_tri_normals,
        colliders.mesh_bvh_bounds,
        colliders.mesh_bvh_nodes,
        int(p[c, s]),
        p[c, s + 1] > 0.5,
        x0,
        x1,
        x2,
        max_distance,
        stack,
    )


@njit(cache=True, inline="always")
def shape_within(colliders, c, x0, x1, x2, radius, stack):
    """True when the point x (collider frame) is closer than radius [m] to collider c's surface,
    or inside it. A mesh answers from the first triangle found within radius (a closed mesh's
    deep inside, farther than radius from every triangle, reads as outside). A sphere and a plane
    answer without the distance's square root and normal (the test detection runs on every
    particle)."""
    kind = colliders.kind[c]
    p = colliders.params
    if kind == _SPHERE:  # |x| - r < radius
        reach = p[c, P_SHAPE] + radius
        return reach > 0.0 and x0 * x0 + x1 * x1 + x2 * x2 < reach * reach
    if kind == _PLANE:
        return x0 * p[c, P_SHAPE] + x1 * p[c, P_SHAPE + 1] + x2 * p[c, P_SHAPE + 2] < radius
    if kind == _MESH:
        return mesh_within(
            colliders.mesh_tri_vertices,
            colliders.mesh_bvh_bounds,
            colliders.mesh_bvh_nodes,
            int(p[c, P_SHAPE]),
            x0,
            x1,
            x2,
            radius,
            stack,
        )
    return shape_distance(colliders, c, x0, x1, x2, radius, stack)[0] < radius


# --------------------------------------------------------------------------------------------
# Frames.


@njit(cache=True, inline="always")
def to_collider_frame(params, c, origin, rotation, x0, x1, x2):
    """World point -> frame of collider c, local = R^T (x - o), with o = params[c, origin:origin+3]
    and R row-major at params[c, rotation:rotation+9] (pass P_POSITION, P_ROTATION for the
    substep's end pose, P_POSITION_START, P_ROTATION_START for its start)."""
    d0, d1, d2 = x0 - params[c, origin], x1 - params[c, origin + 1], x2 - params[c, origin + 2]
    r = rotation
    return (
        params[c, r] * d0 + params[c, r + 3] * d1 + params[c, r + 6] * d2,
        params[c, r + 1] * d0 + params[c, r + 4] * d1 + params[c, r + 7] * d2,
        params[c, r + 2] * d0 + params[c, r + 5] * d1 + params[c, r + 8] * d2,
    )


STILL_BITS = 63
"""Colliders from this index on never count as still (`still_colliders` packs the flags into an
int64)."""


@njit(cache=True)
def still_colliders(params) -> int:
    """Bit c set where collider c has the same pose at the substep's start and end (a static
    collider, or a moving one at rest): the map into its frame is then one rigid motion, so a
    particle's path in that frame is as long as in the world, and its length needs no transform."""
    still = 0
    for c in range(min(params.shape[0], STILL_BITS)):
        same = True
        for k in range(3):
            same &= params[c, P_POSITION + k] == params[c, P_POSITION_START + k]
        for k in range(9):
            same &= params[c, P_ROTATION + k] == params[c, P_ROTATION_START + k]
        if same:
            still |= 1 << c
    return still


@njit(cache=True, inline="always")
def world_path_length2(q_prev, q, i) -> float:
    """Squared length [m^2] of particle i's path q_prev[i] -> q[i] in world axes, in float64
    like the collider-frame lengths (`still_colliders`)."""
    d0 = float(q[i, 0]) - float(q_prev[i, 0])
    d1 = float(q[i, 1]) - float(q_prev[i, 1])
    d2 = float(q[i, 2]) - float(q_prev[i, 2])
    return d0 * d0 + d1 * d1 + d2 * d2


@njit(cache=True, inline="always")
def from_collider_frame(params, c, origin, rotation, l0, l1, l2):
    """Frame of collider c -> world, x = R local + o (origin = -1: rotate only, for directions)."""
    r = rotation
    x0 = params[c, r] * l0 + params[c, r + 1] * l1 + params[c, r + 2] * l2
    x1 = params[c, r + 3] * l0 + params[c, r + 4] * l1 + params[c, r + 5] * l2
    x2 = params[c, r + 6] * l0 + params[c, r + 7] * l1 + params[c, r + 8] * l2
    if origin < 0:
        return x0, x1, x2
    return x0 + params[c, origin], x1 + params[c, origin + 1], x2 + params[c, origin + 2]


# --------------------------------------------------------------------------------------------
# World-space answers at the current (end of substep) pose.


@njit(cache=True)
def collider_signed_distance(colliders, c, x0, x1, x2):
    """Signed distance [m] of the world point x to collider c's surface (negative inside; the
    collider's thickness not included) and the outward unit normal in world axes: (d, n0, n1, n2).
    An open mesh has no inside: its distance is unsigned."""
    p = colliders.params
    l0, l1, l2 = to_collider_frame(p, c, P_POSITION, P_ROTATION, x0, x1, x2)
    stack = query_stack()
    d, n0, n1, n2 = shape_distance(colliders, c, l0, l1, l2, np.inf, stack)
    w0, w1, w2 = from_collider_frame(p, c, -1, P_ROTATION, n0, n1, n2)
    return d, w0, w1, w2


@njit(cache=True)
def collider_surface_velocity(colliders, c, x0, x1, x2):
    """Velocity [m/s] of collider c's material at the world point x: v + w x (x - origin)."""
    p, v, w = colliders.params, colliders.velocity, colliders.angular_velocity
    r0, r1, r2 = x0 - p[c, P_POSITION], x1 - p[c, P_POSITION + 1], x2 - p[c, P_POSITION + 2]
    return (
        v[c, 0] + w[c, 1] * r2 - w[c, 2] * r1,
        v[c, 1] + w[c, 2] * r0 - w[c, 0] * r2,
        v[c, 2] + w[c, 0] * r1 - w[c, 1] * r0,
    )


@njit(cache=True)
def _signed_distance_points(colliders, c, points, d, n):
    for i in range(points.shape[0]):
        d[i], n[i, 0], n[i, 1], n[i, 2] = collider_signed_distance(
            colliders, c, points[i, 0], points[i, 1], points[i, 2]
        )


@njit(cache=True)
def signed_distances(colliders, q, out):
    """Signed distance of every point of q (V, 3) to every collider, into out (V, C) [m]
    (a checking and analysis tool, not used on the hot path)."""
    for i in range(q.shape[0]):
        for c in range(colliders.kind.shape[0]):
            out[i, c] = collider_signed_distance(colliders, c, q[i, 0], q[i, 1], q[i, 2])[0]
