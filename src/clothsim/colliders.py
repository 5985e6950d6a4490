"""Collider shapes: signed distance, outward normal and surface velocity.

Colliders are packed into flat arrays (`ColliderSet`) so that detection and response run in
compiled code. Each shape is one branch of `collider_signed_distance`; the shape codes are an
internal detail of this module (the scene names shapes by string).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numba import njit

from clothsim.constraints import EPSILON_LENGTH
from clothsim.scene import PlaneSpec, SphereSpec

__all__ = [
    "ColliderKind",
    "ColliderSet",
    "build_colliders",
    "collider_signed_distance",
    "collider_surface_velocity",
    "PARAM_COUNT",
]

PARAM_COUNT = 8
"""Width of a row of `ColliderSet.collider_params`."""


class ColliderKind(IntEnum):
    """Internal shape codes used inside kernels (the scene uses the names)."""

    SPHERE = 0
    PLANE = 1


@dataclass(frozen=True)
class ColliderSet:
    """All colliders of a scene as arrays (structure of arrays, float64).

    Attributes:
        collider_kind: shape code (ColliderKind), shape (C,), int32.
        collider_params: shape parameters, shape (C, PARAM_COUNT), float64. Sphere: centre [m]
            (0:3), radius [m] (3). Plane: point [m] (0:3), unit normal (3:6).
        collider_friction: Coulomb friction coefficient, shape (C,), float64.
        collider_velocity: linear velocity [m/s] of the collider's surface, shape (C, 3).
        collider_angular_velocity: angular velocity [rad/s] about the collider's origin
            (params 0:3), shape (C, 3).
    """

    collider_kind: np.ndarray
    collider_params: np.ndarray
    collider_friction: np.ndarray
    collider_velocity: np.ndarray
    collider_angular_velocity: np.ndarray

    @property
    def collider_count(self) -> int:
        return len(self.collider_kind)


def build_colliders(specs) -> ColliderSet:
    """Pack collider specs (SphereSpec, PlaneSpec) into a ColliderSet."""
    count = len(specs)
    kind = np.zeros(count, np.int32)
    params = np.zeros((count, PARAM_COUNT))
    friction = np.zeros(count)
    for k, spec in enumerate(specs):
        if isinstance(spec, SphereSpec):
            kind[k] = ColliderKind.SPHERE
            params[k, 0:3] = spec.center
            params[k, 3] = spec.radius
        elif isinstance(spec, PlaneSpec):
            kind[k] = ColliderKind.PLANE
            params[k, 0:3] = spec.point
            n = np.asarray(spec.normal, float)
            params[k, 3:6] = n / np.linalg.norm(n)
        else:
            raise TypeError(f"unknown collider spec {spec!r}")
        friction[k] = spec.friction
    return ColliderSet(kind, params, friction, np.zeros((count, 3)), np.zeros((count, 3)))


@njit(cache=True, inline="always")
def collider_signed_distance(kind: int, p: np.ndarray, x0: float, x1: float, x2: float):
    """Signed distance [m] of the point (x0, x1, x2) to one collider, negative inside, and the
    outward unit normal of the nearest surface point: returns (d, n0, n1, n2).
    """
    if kind == 0:  # sphere: d = |x - c| - r (the lecture's test)
        dx, dy, dz = x0 - p[0], x1 - p[1], x2 - p[2]
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        if r < EPSILON_LENGTH:  # at the centre every direction is nearest; pick +y
            return -p[3], 0.0, 1.0, 0.0
        return r - p[3], dx / r, dy / r, dz / r
    # plane: d = (x - p) . n
    d = (x0 - p[0]) * p[3] + (x1 - p[1]) * p[4] + (x2 - p[2]) * p[5]
    return d, p[3], p[4], p[5]


@njit(cache=True, inline="always")
def collider_surface_velocity(p: np.ndarray, v: np.ndarray, w: np.ndarray, x0: float, x1: float, x2: float):
    """Velocity [m/s] of the collider's material at the point x: v + w x (x - origin)."""
    rx, ry, rz = x0 - p[0], x1 - p[1], x2 - p[2]
    return (
        v[0] + w[1] * rz - w[2] * ry,
        v[1] + w[2] * rx - w[0] * rz,
        v[2] + w[0] * ry - w[1] * rx,
    )
