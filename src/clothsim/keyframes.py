"""Rigid motion over time: rotations, keyframe interpolation and the pose of a moving collider.

Rotations are unit quaternions (w, x, y, z) inside this module and rotation vectors (axis times
angle [rad]) in scene files. Keyframed positions are interpolated linearly and keyframed rotations
by spherical linear interpolation (Shoemake 1985, "Animating rotation with quaternion curves",
SIGGRAPH), so a collider between two keyframes moves at constant velocity and turns at constant
angular velocity about a fixed axis. Before the first keyframe the pose is the first keyframe's,
after the last the last one's.

This module is plain NumPy: it runs once per substep per moving collider, not per particle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ROTATION_EPSILON",
    "quat_from_rotvec",
    "rotvec_from_quat",
    "quat_multiply",
    "quat_to_matrix",
    "quat_from_matrix",
    "quat_slerp",
    "rotation_between",
    "Keyframes",
    "RigidMotion",
]

ROTATION_EPSILON = 1e-12
"""Rotation angles [rad] (and quaternion vector parts) below this count as zero: the axis of so
small a rotation is undefined and is not divided by."""


def quat_from_rotvec(v) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the rotation by |v| [rad] about v / |v|."""
    v = np.asarray(v, np.float64)
    angle = float(np.linalg.norm(v))
    if angle < ROTATION_EPSILON:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]]) / math.sqrt(1.0 + 0.25 * angle * angle)
    axis = v / angle
    return np.concatenate([[math.cos(0.5 * angle)], math.sin(0.5 * angle) * axis])


def rotvec_from_quat(q) -> np.ndarray:
    """Rotation vector (axis times angle in [0, pi] [rad]) of a unit quaternion."""
    q = np.asarray(q, np.float64)
    if q[0] < 0.0:  # q and -q are the same rotation; take the one with the smaller angle
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < ROTATION_EPSILON:
        return 2.0 * q[1:]
    return 2.0 * math.atan2(s, q[0]) * q[1:] / s


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a b (the rotation b followed by a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_to_matrix(q) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(m) -> np.ndarray:
    """Unit quaternion of a rotation matrix (Shepperd's method: the largest of w, x, y, z first)."""
    m = np.asarray(m, np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = [trace, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def quat_slerp(q0, q1, u: float) -> np.ndarray:
    """Spherical linear interpolation from q0 (u = 0) to q1 (u = 1) along the shorter arc."""
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 1.0 - ROTATION_EPSILON:  # (nearly) the same rotation: the arc is a point
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    s = math.sin(theta)
    return (math.sin((1.0 - u) * theta) * q0 + math.sin(u * theta) * q1) / s


def rotation_between(a, b) -> np.ndarray:
    """Rotation matrix turning the direction a onto the direction b by the smallest angle."""
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < ROTATION_EPSILON:
        if c > 0.0:
            return np.eye(3)
        # Opposite directions: half a turn about any axis perpendicular to a.
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
        perp = np.cross(a, helper)
        return quat_to_matrix(quat_from_rotvec(math.pi * perp / np.linalg.norm(perp)))
    return quat_to_matrix(quat_from_rotvec(math.atan2(s, c) * axis / s))


@dataclass(frozen=True)
class Keyframes:
    """Poses at increasing times.

    Attributes:
        times: keyframe times [s], shape (K,), strictly increasing, float64.
        positions: positions [m], shape (K, 3), float64.
        rotations: unit quaternions (w, x, y, z), shape (K, 4), float64.
    """

    times: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray

    def _segment(self, t: float) -> tuple[int, float]:
        """(k, u): t lies a fraction u of the way from keyframe k to keyframe k + 1."""
        times = self.times
        if len(times) == 1 or t <= times[0]:
            return 0, 0.0
        if t >= times[-1]:
            return len(times) - 2, 1.0
        k = int(np.searchsorted(times, t, side="right")) - 1
        return k, (t - times[k]) / (times[k + 1] - times[k])

    def position(self, t: float) -> np.ndarray:
        """Linearly interpolated position [m] at time t [s]."""
        if len(self.times) == 1:
            return self.positions[0].copy()
        k, u = self._segment(t)
        return (1.0 - u) * self.positions[k] + u * self.positions[k + 1]

    def rotation(self, t: float) -> np.ndarray:
        """Slerp-interpolated unit quaternion at time t [s]."""
        if len(self.times) == 1:
            return self.rotations[0].copy()
        k, u = self._segment(t)
        return quat_slerp(self.rotations[k], self.rotations[k + 1], u)


@dataclass(frozen=True)
class RigidMotion:
    """The pose of a rigid body over time: constant linear and angular velocity, or keyframes.

    Without keyframes the body's origin moves as position + velocity t and its orientation turns
    about the origin as R(t) = Rot(angular_velocity t) R0 (angular velocity in world axes).
    With keyframes they alone give the pose.

    Attributes:
        position: origin at t = 0 [m], shape (3,).
        rotation: orientation at t = 0, unit quaternion (w, x, y, z).
        velocity: linear velocity of the origin [m/s], shape (3,).
        angular_velocity: angular velocity about the origin [rad/s], world axes, shape (3,).
        keyframes: keyframed poses, or None.
        shape_rotation: fixed rotation from the shape's own frame to the body frame (e.g. turning
            a capsule's local y axis onto its `axis`), shape (3, 3); applied before the motion.
    """

    position: np.ndarray
    rotation: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    keyframes: Keyframes | None = None
    shape_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def is_static(self) -> bool:
        return self.keyframes is None and not np.any(self.velocity) and not np.any(self.angular_velocity)

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(origin [m] (3,), rotation matrix from the shape frame to world (3, 3)) at time t [s]."""
        if self.keyframes is not None:
            position = self.keyframes.position(t)
            rotation = quat_to_matrix(self.keyframes.rotation(t))
        else:
            position = self.position + self.velocity * t
            turn = quat_from_rotvec(self.angular_velocity * t)
            rotation = quat_to_matrix(quat_multiply(turn, self.rotation))
        return position, rotation @ self.shape_rotation

    def velocities(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean linear [m/s] and angular [rad/s] velocity over [t0, t1] (at t0 when t1 == t0):
        the velocities that carry the pose at t0 exactly onto the pose at t1."""
        if self.keyframes is None:
            return self.velocity.copy(), self.angular_velocity.copy()
        if t1 <= t0:  # the derivative from the right: the velocities of the segment after t0
            times = self.keyframes.times
            later = times[times > t0]
            if len(later) == 0:
                return np.zeros(3), np.zeros(3)
            t1 = float(later[0])
        p0, p1 = self.keyframes.position(t0), self.keyframes.position(t1)
        r0, r1 = self.keyframes.rotation(t0), self.keyframes.rotation(t1)
        relative = quat_multiply(r1, r0 * np.array([1.0, -1.0, -1.0, -1.0]))
        return (p1 - p0) / (t1 - t0), rotvec_from_quat(relative) / (t1 - t0)
