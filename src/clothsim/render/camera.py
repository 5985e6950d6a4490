"""Cameras: view and projection matrices, and a default camera that frames the scene.

Matrices are 4x4 float64, column vectors (x_clip = P @ V @ x_world), OpenGL clip conventions
(right-handed eye space looking down -z, depth in [-1, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clothsim.scene import RenderSettings, Scene

__all__ = ["Camera", "look_at", "perspective", "orthographic", "up_direction", "frame_camera"]

FRAMING_MARGIN = 1.05
"""The default camera stands this much further back than the closest distance at which the framed
points just touch the image border, so the scene keeps a small border."""

VIEW_DIRECTION = (0.55, 0.45, 1.0)
"""Direction from the framed scene's centre to the default camera, in the (right, up, front)
frame of the up direction: front-right and above, so the top of the cloth and the ground show."""

GROUND_REACH = 6.0
"""Far clipping distance in multiples of the distance to the farthest framed corner: planes are
drawn out to this, fading into the background."""

NEAR_FAR_RATIO = 1e-4
"""near = far * NEAR_FAR_RATIO. A 24-bit depth buffer then resolves z^2 / (near 2^24): 0.2 mm at
2 m from a camera whose far plane is 15 m away, finer than a cloth's contact thickness."""

EPSILON = 1e-9


def _normalize(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > EPSILON else v


def look_at(eye, target, up) -> np.ndarray:
    """View matrix of a camera at `eye` [m] looking at `target` [m] with `up` towards the image top."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = _normalize(target - eye)
    s = _normalize(np.cross(f, up))
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y_degrees: float, aspect: float, near: float, far: float) -> np.ndarray:
    """Perspective projection with a vertical field of view [degrees] and width/height `aspect`."""
    f = 1.0 / math.tan(math.radians(fov_y_degrees) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def orthographic(half_width: float, half_height: float, near: float, far: float) -> np.ndarray:
    """Orthographic projection of the eye-space box [-w, w] x [-h, h] x [-far, -near]."""
    m = np.eye(4)
    m[0, 0], m[1, 1] = 1.0 / half_width, 1.0 / half_height
    m[2, 2] = -2.0 / (far - near)
    m[2, 3] = -(far + near) / (far - near)
    return m


def up_direction(scene: Scene) -> np.ndarray:
    """The scene's up: `[render] camera_up`, else opposite to gravity, else +y (unit vector)."""
    if scene.render.camera_up is not None:
        return _normalize(np.asarray(scene.render.camera_up, np.float64))
    g = np.asarray(scene.simulation.gravity, np.float64)
    return -g / np.linalg.norm(g) if np.linalg.norm(g) > EPSILON else np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        position: eye point [m], (3,).
        target: point looked at [m], (3,).
        up: direction towards the image top, (3,).
        fov: vertical field of view [degrees].
        near, far: clipping distances [m].
    """

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float
    near: float
    far: float

    def view_matrix(self) -> np.ndarray:
        return look_at(self.position, self.target, self.up)

    def projection_matrix(self, aspect: float) -> np.ndarray:
        return perspective(self.fov, aspect, self.near, self.far)


def frame_camera(settings: RenderSettings, up: np.ndarray, points: np.ndarray) -> Camera:
    """The camera of `settings`, with what it leaves unset chosen to frame `points` [m], (N, 3).

    Unset position: looking along -`VIEW_DIRECTION`, at the smallest distance at which every point
    lies inside the view, times `FRAMING_MARGIN`; with the target unset as well, the target is
    also moved sideways and up or down so that the points sit in the middle of the image. Unset
    target with a set position: the centre of the points' bounding box.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    given_target = settings.camera_target is not None
    target = np.asarray(settings.camera_target if given_target else centre, np.float64)
    width, height = settings.resolution
    tan_y = math.tan(math.radians(settings.fov) / 2)
    tan_x = tan_y * width / height
    if settings.camera_position is not None:
        eye = np.asarray(settings.camera_position, np.float64)
    else:
        front = np.array([0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        front = _normalize(front - (front @ up) * up)
        right = np.cross(up, front)
        a, b, c = VIEW_DIRECTION
        back = _normalize(a * right + b * up + c * front)  # from the target towards the eye
        cam_right = _normalize(np.cross(-back, up))
        cam_up = np.cross(cam_right, -back)
        rel = points - target
        depth = rel @ back
        # A point at (x, y) across the view and z towards the camera is inside the view of a
        # camera at distance D whose target moved by (tx, ty) when |x - tx| <= (D - z) tan_x and
        # |y - ty| <= (D - z) tan_y. The least D over tx is (A + B) / 2 at tx = tan_x (A - B) / 2,
        # with A = max(x / tan_x + z) and B = max(-x / tan_x + z); the same for y.
        distance, shift = 0.0, np.zeros(3)
        for axis, tan in ((cam_right, tan_x), (cam_up, tan_y)):
            across = rel @ axis / tan
            high, low = float(np.max(across + depth)), float(np.max(-across + depth))
            distance = max(distance, (high + low) / 2)
            if not given_target:
                shift += axis * tan * (high - low) / 2
        target = target + shift
        eye = target + max(distance, EPSILON) * FRAMING_MARGIN * back
    reach = float(np.max(np.linalg.norm(points - eye, axis=1)))
    far = GROUND_REACH * reach  # the ground plane reaches beyond the framed points
    near = far * NEAR_FAR_RATIO
    return Camera(tuple(eye), tuple(target), tuple(up), settings.fov, near, far)
