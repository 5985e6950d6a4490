"""Animated pins: cloth vertices that follow keyframed paths.

A pinned vertex has inverse mass 0, so the solvers never move it by constraint or contact; it
moves kinematically. Before each substep from t0 to t1, `PinPaths.apply` puts every animated pin
vertex at its target for t0 and gives it the velocity (target(t1) - target(t0)) / (t1 - t0): the
solver's prediction x + v dt then lands it exactly on its target for t1, the constraints see it
there (so the cloth is pulled along within the same substep) and the damping sees its true
velocity. Targets are piecewise linear in time between keyframes; a pin with an angular velocity
also turns rigidly about its vertices' rest centroid (the twist test's rotating edges).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from clothsim.scene import PinSpec

__all__ = ["PinPath", "PinPaths", "build_pin_paths"]


@dataclass(frozen=True)
class PinPath:
    """One pin: vertices moving rigidly (translation only) along a keyframed path.

    Attributes:
        vertices: vertex indices, shape (P,), int64.
        rest: rest positions of those vertices [m], shape (P, 3), float64.
        times: keyframe times [s], shape (K,), strictly increasing.
        offsets: displacement of every vertex from its rest position at each keyframe [m], (K, 3).
        angular_velocity: rotation rate [rad/s] about the rest centroid, world axes, shape (3,).
    """

    vertices: np.ndarray
    rest: np.ndarray
    times: np.ndarray
    offsets: np.ndarray
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def offset(self, t: float) -> np.ndarray:
        """Displacement [m] at time t [s], linear between keyframes, held outside them."""
        return np.array([np.interp(t, self.times, self.offsets[:, k]) for k in range(3)])

    def targets(self, t: float) -> np.ndarray:
        """Target positions [m] of the pin's vertices at time t [s], shape (P, 3)."""
        if not self.angular_velocity.any():
            return self.rest + self.offset(t)
        centroid = self.rest.mean(axis=0)
        return centroid + (self.rest - centroid) @ _rotation(t * self.angular_velocity).T + self.offset(t)


@dataclass(frozen=True)
class PinPaths:
    """Every animated pin of a scene.

    Attributes:
        paths: the pins.
    """

    paths: tuple[PinPath, ...] = ()

    @property
    def vertices(self) -> np.ndarray:
        """Every animated vertex, shape (N,), int64."""
        if not self.paths:
            return np.zeros(0, np.int64)
        return np.concatenate([p.vertices for p in self.paths])

    def apply(self, state, t0: float, t1: float) -> None:
        """Put the pins' vertices of `state` at their targets for t0 [s], moving towards their
        targets for t1 [s] (velocity zero when t1 == t0)."""
        q, qd = state.particle_q, state.particle_qd
        for path in self.paths:
            x0 = path.targets(t0)
            q[path.vertices] = x0
            qd[path.vertices] = (path.targets(t1) - x0) / (t1 - t0) if t1 > t0 else 0.0


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector [rad] (Rodrigues' formula), shape (3, 3)."""
    angle = float(np.linalg.norm(rotvec))
    if angle == 0.0:
        return np.eye(3)
    k = rotvec / angle
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * cross + (1.0 - math.cos(angle)) * cross @ cross


def build_pin_paths(specs: tuple[PinSpec, ...], rest_q: np.ndarray, names: dict[str, list[int]]) -> PinPaths:
    """Resolve the scene's [[pins]] against the cloth: vertex names, rest positions, offsets.

    Args:
        specs: the validated pin specs.
        rest_q: the cloth's rest positions [m], shape (V, 3).
        names: the cloth's named vertex sets (empty for a mesh cloth).
    """
    paths = []
    for spec in specs:
        vertices: list[int] = []
        for ref in spec.vertices:
            vertices.extend(names[ref] if isinstance(ref, str) else [ref])
        index = np.unique(np.asarray(vertices, np.int64))
        rest = np.asarray(rest_q[index], np.float64)
        centroid = rest.mean(axis=0)
        offsets = [
            np.asarray(k.offset, np.float64) if k.offset is not None else np.asarray(k.position) - centroid
            for k in spec.keyframes
        ]
        paths.append(
            PinPath(
                vertices=index,
                rest=rest,
                times=np.array([k.time for k in spec.keyframes], np.float64),
                offsets=np.array(offsets, np.float64).reshape(-1, 3),
                angular_velocity=np.asarray(spec.angular_velocity, np.float64),
            )
        )
    return PinPaths(tuple(paths))
