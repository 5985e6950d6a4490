"""Scenes: dataclasses, TOML loading and validation.

A scene is plain data. `load_scene` reads a TOML file, `Scene.from_dict` validates a dict of the
same shape (the TOML tables), and `Scene.to_dict` gives it back, so a scene built in Python, one
read from a file and one stored in a result all pass the same checks. Every problem is reported as
a `SceneError` that names the file, the key, the value and what is allowed.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any

from clothsim.materials import MATERIAL_PRESETS, Material

__all__ = [
    "SceneError",
    "SolverName",
    "Precision",
    "ClothShape",
    "SimulationSettings",
    "ClothSpec",
    "ColliderSpec",
    "SphereSpec",
    "PlaneSpec",
    "BoxSpec",
    "CapsuleSpec",
    "CylinderSpec",
    "MeshSpec",
    "KeyframeSpec",
    "PinSpec",
    "PinKeyframeSpec",
    "OutputSettings",
    "RenderSettings",
    "Scene",
    "load_scene",
    "grid_pin_names",
]


class SceneError(ValueError):
    """A scene (file, dict or dataclass) is invalid; the message says where, what and what is allowed."""


class SolverName(StrEnum):
    """Solvers selectable with `[simulation] solver`."""

    XPBD = "xpbd"
    MASS_SPRING = "mass-spring"


class Precision(StrEnum):
    """Floating-point type of the simulation state."""

    FLOAT32 = "float32"
    FLOAT64 = "float64"


class ClothShape(StrEnum):
    GRID = "grid"
    MESH = "mesh"


# --------------------------------------------------------------------------------------------
# A small schema: each key has a parser that returns the value or raises _Bad(allowed).


class _Bad(Exception):
    def __init__(self, allowed: str):
        self.allowed = allowed


_REQUIRED = object()


def _number(x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise _Bad("a number")
    if not math.isfinite(x):
        raise _Bad("a finite number")
    return float(x)


def _positive(x: Any) -> float:
    x = _number(x)
    if x <= 0:
        raise _Bad("a number > 0")
    return x


def _nonnegative(x: Any) -> float:
    x = _number(x)
    if x < 0:
        raise _Bad("a number >= 0")
    return x


def _integer(minimum: int) -> Callable[[Any], int]:
    def parse(x: Any) -> int:
        if isinstance(x, bool) or not isinstance(x, int) or x < minimum:
            raise _Bad(f"an integer >= {minimum}")
        return int(x)

    return parse


def _vector(n: int, item: Callable[[Any], Any] = _number, what: str = "numbers") -> Callable:
    def parse(x: Any) -> tuple:
        if not isinstance(x, (list, tuple)) or len(x) != n:
            raise _Bad(f"a list of {n} {what}")
        try:
            return tuple(item(v) for v in x)
        except _Bad:
            raise _Bad(f"a list of {n} {what}") from None

    return parse


def _unit_vector(x: Any) -> tuple[float, float, float]:
    v = _vector(3)(x)
    norm = math.sqrt(sum(c * c for c in v))
    if norm < 1e-12:
        raise _Bad("a non-zero vector of 3 numbers")
    return tuple(c / norm for c in v)


def _enum(enum: type[Enum]) -> Callable[[Any], Enum]:
    def parse(x: Any) -> Enum:
        try:
            return enum(x)
        except ValueError:
            raise _Bad("one of " + ", ".join(f'"{e.value}"' for e in enum)) from None

    return parse


def _string(x: Any) -> str:
    if not isinstance(x, str) or not x:
        raise _Bad("a non-empty string")
    return x


def _material_name(x: Any) -> str:
    if x not in MATERIAL_PRESETS:
        raise _Bad("one of " + ", ".join(f'"{m}"' for m in MATERIAL_PRESETS))
    return x


def _pin_list(x: Any) -> tuple:
    if not isinstance(x, (list, tuple)):
        raise _Bad('a list of vertex indices (integers >= 0) or names such as "corner-x0z0"')
    out = []
    for v in x:
        if isinstance(v, bool) or not isinstance(v, (int, str)) or (isinstance(v, int) and v < 0):
            raise _Bad('a list of vertex indices (integers >= 0) or names such as "corner-x0z0"')
        out.append(v)
    return tuple(out)


@dataclass(frozen=True)
class _Key:
    name: str
    parse: Callable[[Any], Any]
    default: Any = _REQUIRED


def _read_table(raw: Any, keys: list[_Key], where: str, origin: str) -> dict[str, Any]:
    """Parse one table: every known key checked, unknown keys rejected, defaults filled in."""
    if not isinstance(raw, Mapping):
        raise SceneError(f"{origin}: {where} must be a table, got {raw!r}")
    known = {k.name: k for k in keys}
    for name in raw:
        if name not in known:
            raise SceneError(f"{origin}: {where} has unknown key {name!r}; allowed keys: {', '.join(known)}")
    out = {}
    for key in keys:
        if key.name in raw:
            value = raw[key.name]
            try:
                out[key.name] = key.parse(value)
            except _Bad as bad:
                raise SceneError(f"{origin}: {where} {key.name} = {value!r}: must be {bad.allowed}") from None
        elif key.default is _REQUIRED:
            raise SceneError(f"{origin}: {where} is missing the required key {key.name!r}")
        else:
            out[key.name] = key.default
    return out


# --------------------------------------------------------------------------------------------
# The scene's dataclasses. Field names are the TOML keys.


@dataclass(frozen=True)
class SimulationSettings:
    """`[simulation]`: time, gravity and solver.

    Attributes:
        duration: simulated time [s].
        fps: frames per second written to the result.
        substeps: solver steps per frame; None lets the solver choose (see each solver's
            `default_substeps`).
        gravity: gravitational acceleration [m/s^2].
        solver: "xpbd" (default) or "mass-spring".
        precision: "float32" (default) or "float64" state.
    """

    duration: float = 2.0
    fps: int = 30
    substeps: int | None = None
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    solver: SolverName = SolverName.XPBD
    precision: Precision = Precision.FLOAT32

    @property
    def frame_count(self) -> int:
        """Number of frames after the initial one (frame 0 is the start state)."""
        return max(1, round(self.duration * self.fps))


_MATERIAL_KEYS = [f.name for f in fields(Material)]


@dataclass(frozen=True)
class ClothSpec:
    """`[cloth]`: the cloth's shape, material and pins.

    Attributes:
        shape: "grid" (a rectangle in the plane y = center.y) or "mesh" (an OBJ file).
        size: grid extent along x and z [m].
        resolution: grid vertices along x and z.
        center: grid centre [m].
        mesh: OBJ path for shape = "mesh" (relative paths are relative to the scene file).
        translate: offset added to the mesh's vertices [m].
        velocity: initial velocity of every vertex [m/s].
        material: preset name; `overrides` replaces single fields of it.
        overrides: material fields given in the scene (density, stretch_stiffness, ...).
        pinned: vertex indices, or grid names ("corner-x0z0", "edge-x1", ...).
        self_collision: keep the cloth from passing through itself (`clothsim.self_collision`);
            default true: any free cloth can fold onto itself, so it is on unless a scene turns
            it off (for speed, where the cloth provably cannot touch itself).
    """

    shape: ClothShape = ClothShape.GRID
    size: tuple[float, float] = (1.0, 1.0)
    resolution: tuple[int, int] = (64, 64)
    center: tuple[float, float, float] = (0.0, 0.6, 0.0)
    mesh: str | None = None
    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: str = "cotton"
    overrides: Mapping[str, float] = field(default_factory=dict)
    pinned: tuple = ()
    self_collision: bool = True

    def resolved_material(self) -> Material:
        return MATERIAL_PRESETS[self.material].with_overrides(**dict(self.overrides))


@dataclass(frozen=True)
class KeyframeSpec:
    """`[[colliders.keyframes]]`: a collider's pose at one time. Between keyframes the position
    is interpolated linearly and the rotation by slerp; before the first and after the last
    keyframe the collider holds that keyframe's pose.

    Attributes:
        time: [s], >= 0, increasing from one keyframe to the next.
        position: where the collider's origin (its center, point or translate) is [m]; default
            the collider's own.
        rotation: the collider's orientation as a rotation vector (axis times angle [rad]);
            default the collider's own `rotation`.
    """

    time: float
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class ColliderSpec:
    """The keys every collider shape has (all optional, keyword-only in Python).

    A collider is a shape in its own frame, placed at its origin (center, point or translate)
    and turned by `rotation`; it moves with constant `velocity` and `angular_velocity` (about
    its origin), or along `keyframes`, not both.

    Attributes:
        thickness: extra distance [m] that contact keeps between the cloth and this collider,
            on top of the cloth's own thickness (a thin sheet with thickness 0.005 acts as a
            1 cm slab).
        rotation: orientation at t = 0 as a rotation vector (axis times angle [rad]).
        velocity: linear velocity of the origin [m/s].
        angular_velocity: angular velocity about the origin [rad/s], world axes.
        keyframes: poses over time (KeyframeSpec, ...), instead of velocity and angular_velocity.
    """

    thickness: float = 0.0
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    keyframes: tuple[KeyframeSpec, ...] = ()


@dataclass(frozen=True)
class SphereSpec(ColliderSpec):
    """`[[colliders]] shape = "sphere"`: centre [m], radius [m], Coulomb friction coefficient."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.3
    friction: float = 0.4
    shape: str = "sphere"


@dataclass(frozen=True)
class PlaneSpec(ColliderSpec):
    """`[[colliders]] shape = "plane"`: a point on it [m], the unit normal pointing to the free side."""

    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, 1.0, 0.0)
    friction: float = 0.5
    shape: str = "plane"


@dataclass(frozen=True)
class BoxSpec(ColliderSpec):
    """`[[colliders]] shape = "box"`: an oriented box; centre [m], full edge lengths along its
    own x, y, z axes [m] (turned by `rotation`), Coulomb friction coefficient."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    size: tuple[float, float, float] = (1.0, 1.0, 1.0)
    friction: float = 0.4
    shape: str = "box"


@dataclass(frozen=True)
class CapsuleSpec(ColliderSpec):
    """`[[colliders]] shape = "capsule"`: the points within `radius` [m] of a segment of `length`
    [m] through `center` [m] along `axis` (then turned by `rotation`)."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.1
    length: float = 0.5
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    friction: float = 0.4
    shape: str = "capsule"


@dataclass(frozen=True)
class CylinderSpec(ColliderSpec):
    """`[[colliders]] shape = "cylinder"`: a solid cylinder with flat caps; centre [m], radius
    [m], height [m] along `axis` (then turned by `rotation`)."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.1
    height: float = 0.5
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    friction: float = 0.4
    shape: str = "cylinder"


@dataclass(frozen=True)
class MeshSpec(ColliderSpec):
    """`[[colliders]] shape = "mesh"`: a triangle mesh from an OBJ file (relative paths are
    relative to the scene file), scaled by `scale` about the file's origin, turned by `rotation`
    and placed with that origin at `translate` [m]. A closed mesh is a solid; an open one (a
    sheet) is a surface the cloth stays on one side of."""

    mesh: str = ""
    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    friction: float = 0.4
    shape: str = "mesh"


@dataclass(frozen=True)
class PinKeyframeSpec:
    """`[[pins.keyframes]]`: where a pin's vertices are at one time (exactly one of `offset` and
    `position`). Between keyframes the targets move in straight lines at constant speed.

    Attributes:
        time: [s], >= 0, increasing from one keyframe to the next.
        offset: displacement of every vertex of the pin from its rest position [m].
        position: where the centroid of the pin's vertices is [m] (they keep their rest shape).
    """

    time: float
    offset: tuple[float, float, float] | None = None
    position: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class PinSpec:
    """`[[pins]]`: cloth vertices held on a keyframed path (animated pins). The vertices are
    pinned (inverse mass 0): the cloth follows them, they never follow the cloth.

    Attributes:
        vertices: vertex indices or grid names ("corner-x1z1", "edge-z0", ...).
        keyframes: the path (PinKeyframeSpec, ...); before the first keyframe the vertices hold
            its target, after the last one the last target.
        angular_velocity: the vertices also turn rigidly about their rest centroid (carried along
            the path) at this angular velocity [rad/s], world axes, from time 0.
    """

    vertices: tuple = ()
    keyframes: tuple[PinKeyframeSpec, ...] = ()
    angular_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class OutputSettings:
    """`[output]`: where `run` writes the result (relative to the working directory)."""

    directory: str = "out/scene"


_SIMULATION_KEYS = [
    _Key("duration", _positive, 2.0),
    _Key("fps", _integer(1), 30),
    _Key("substeps", _integer(1), None),
    _Key("gravity", _vector(3), (0.0, -9.81, 0.0)),
    _Key("solver", _enum(SolverName), SolverName.XPBD),
    _Key("precision", _enum(Precision), Precision.FLOAT32),
]

_CLOTH_KEYS = [
    _Key("shape", _enum(ClothShape), ClothShape.GRID),
    _Key("size", _vector(2, _positive, "numbers > 0"), (1.0, 1.0)),
    _Key("resolution", _vector(2, _integer(2), "integers >= 2"), (64, 64)),
    _Key("center", _vector(3), (0.0, 0.6, 0.0)),
    _Key("mesh", _string, None),
    _Key("translate", _vector(3), (0.0, 0.0, 0.0)),
    _Key("velocity", _vector(3), (0.0, 0.0, 0.0)),
    _Key("material", _material_name, "cotton"),
    _Key("pinned", _pin_list, ()),
    _Key("self_collision", lambda x: _boolean(x), True),  # _boolean is defined with the [render] keys
] + [_Key(name, _number, None) for name in _MATERIAL_KEYS]


def _table_list(x: Any) -> tuple:
    if not isinstance(x, (list, tuple)) or not all(isinstance(v, Mapping) for v in x):
        raise _Bad("an array of tables")
    return tuple(x)


_COLLIDER_COMMON_KEYS = [
    _Key("thickness", _nonnegative, 0.0),
    _Key("rotation", _vector(3), (0.0, 0.0, 0.0)),
    _Key("velocity", _vector(3), (0.0, 0.0, 0.0)),
    _Key("angular_velocity", _vector(3), (0.0, 0.0, 0.0)),
    _Key("keyframes", _table_list, ()),
]

COLLIDER_SCHEMAS: dict[str, tuple[type, list[_Key]]] = {
    "sphere": (
        SphereSpec,
        [
            _Key("center", _vector(3), (0.0, 0.0, 0.0)),
            _Key("radius", _positive),
            _Key("friction", _nonnegative, 0.4),
        ],
    ),
    "plane": (
        PlaneSpec,
        [
            _Key("point", _vector(3), (0.0, 0.0, 0.0)),
            _Key("normal", _unit_vector, (0.0, 1.0, 0.0)),
            _Key("friction", _nonnegative, 0.5),
        ],
    ),
    "box": (
        BoxSpec,
        [
            _Key("center", _vector(3), (0.0, 0.0, 0.0)),
            _Key("size", _vector(3, _positive, "numbers > 0")),
            _Key("friction", _nonnegative, 0.4),
        ],
    ),
    "capsule": (
        CapsuleSpec,
        [
            _Key("center", _vector(3), (0.0, 0.0, 0.0)),
            _Key("radius", _positive),
            _Key("length", _nonnegative),
            _Key("axis", _unit_vector, (0.0, 1.0, 0.0)),
            _Key("friction", _nonnegative, 0.4),
        ],
    ),
    "cylinder": (
        CylinderSpec,
        [
            _Key("center", _vector(3), (0.0, 0.0, 0.0)),
            _Key("radius", _positive),
            _Key("height", _positive),
            _Key("axis", _unit_vector, (0.0, 1.0, 0.0)),
            _Key("friction", _nonnegative, 0.4),
        ],
    ),
    "mesh": (
        MeshSpec,
        [
            _Key("mesh", _string),
            _Key("translate", _vector(3), (0.0, 0.0, 0.0)),
            _Key("scale", _positive, 1.0),
            _Key("friction", _nonnegative, 0.4),
        ],
    ),
}
"""Collider shapes by scene name: the spec dataclass and its keys (besides `shape`); every shape
also has the keys of `_COLLIDER_COMMON_KEYS` (ColliderSpec)."""

_COLLIDER_ORIGIN_KEY = {"plane": "point", "mesh": "translate"}
"""The key that places a collider's origin, where it is not `center`."""

_KEYFRAME_KEYS = [
    _Key("time", _nonnegative),
    _Key("position", _vector(3), None),
    _Key("rotation", _vector(3), None),
]

_PIN_KEYS = [
    _Key("vertices", _pin_list),
    _Key("keyframes", _table_list),
    _Key("angular_velocity", _vector(3), (0.0, 0.0, 0.0)),
]

_PIN_KEYFRAME_KEYS = [
    _Key("time", _nonnegative),
    _Key("offset", _vector(3), None),
    _Key("position", _vector(3), None),
]

_OUTPUT_KEYS = [_Key("directory", _string, "out/scene")]


# --------------------------------------------------------------------------------------------
# [render]: how `clothsim render`, `run --video` and the stills look. Read only by the renderer.


def _color(x: Any) -> tuple[float, float, float]:
    """An sRGB colour: [r, g, b] with components in [0, 1], or a "#rrggbb" string."""
    allowed = 'a colour: [r, g, b] with numbers in 0..1, or "#rrggbb"'
    if isinstance(x, str):
        text = x[1:] if x.startswith("#") else ""
        if len(text) != 6 or any(c not in "0123456789abcdefABCDEF" for c in text):
            raise _Bad(allowed)
        return tuple(int(text[k : k + 2], 16) / 255.0 for k in (0, 2, 4))
    try:
        rgb = _vector(3)(x)
    except _Bad:
        raise _Bad(allowed) from None
    if any(not 0.0 <= c <= 1.0 for c in rgb):
        raise _Bad(allowed)
    return rgb


def _boolean(x: Any) -> bool:
    if not isinstance(x, bool):
        raise _Bad("true or false")
    return x


def _image_size(x: Any) -> tuple[int, int]:
    # H.264 with 4:2:0 chroma (what every player reads) needs even sizes.
    allowed = "a list of 2 even integers [width, height], each from 16 to 8192"
    try:
        size = _vector(2, _integer(16))(x)
    except _Bad:
        raise _Bad(allowed) from None
    if any(v % 2 or v > 8192 for v in size):
        raise _Bad(allowed)
    return size


def _fov(x: Any) -> float:
    x = _number(x)
    if not 1.0 <= x <= 170.0:
        raise _Bad("a number of degrees from 1 to 170")
    return x


def _one_of(values: tuple[int, ...]) -> Callable[[Any], int]:
    def parse(x: Any) -> int:
        if isinstance(x, bool) or x not in values:
            raise _Bad("one of " + ", ".join(str(v) for v in values))
        return int(x)

    return parse


def _direction(x: Any) -> tuple[float, float, float]:
    """A non-zero vector, kept as given (the renderer normalises it)."""
    v = _vector(3)(x)
    if math.sqrt(sum(c * c for c in v)) < 1e-12:
        raise _Bad("a non-zero vector of 3 numbers")
    return v


@dataclass(frozen=True)
class RenderSettings:
    """`[render]`: image size, camera, colours and lighting of rendered images and videos.

    Colours are sRGB, [r, g, b] in 0..1 or "#rrggbb". Every key is optional.

    Attributes:
        resolution: image [width, height] in pixels, even numbers (default 1280 x 720).
        camera_position: eye point [m]; None (default) frames the scene: the camera looks at it
            from the front-right and above, far enough back that the cloth and every bounded
            collider fit in the view.
        camera_target: point looked at [m]; None (default) is the centre of the framed scene.
        camera_up: the image's up direction (any length); None (default) is opposite to gravity (+y without
            gravity).
        fov: vertical field of view [degrees] (default 40).
        cloth_front: colour of the cloth's front side, the side its triangles' normals point to.
        cloth_back: colour of the cloth's back side.
        collider_color: colour of bounded colliders (spheres, boxes, meshes, ...).
        ground_color: colour of planes.
        background: colour behind the scene.
        light_direction: direction towards the (distant) key light; need not be unit length.
        shadows: soft shadows from the key light (default true).
        samples: anti-aliasing samples per pixel: 1, 2, 4 or 8 (default 4; more than the
            graphics driver offers is reduced to its maximum).
        gif_width: width of GIFs in pixels (height keeps the aspect ratio; default 480).
    """

    resolution: tuple[int, int] = (1280, 720)
    camera_position: tuple[float, float, float] | None = None
    camera_target: tuple[float, float, float] | None = None
    camera_up: tuple[float, float, float] | None = None
    fov: float = 40.0
    cloth_front: tuple[float, float, float] = (0.80, 0.22, 0.18)
    cloth_back: tuple[float, float, float] = (0.96, 0.78, 0.30)
    collider_color: tuple[float, float, float] = (0.62, 0.66, 0.72)
    ground_color: tuple[float, float, float] = (0.80, 0.80, 0.78)
    background: tuple[float, float, float] = (0.93, 0.95, 0.98)
    light_direction: tuple[float, float, float] = (0.35, 1.0, 0.45)
    shadows: bool = True
    samples: int = 4
    gif_width: int = 480


_RENDER_KEYS = [
    _Key("resolution", _image_size, (1280, 720)),
    _Key("camera_position", _vector(3), None),
    _Key("camera_target", _vector(3), None),
    _Key("camera_up", _direction, None),
    _Key("fov", _fov, 40.0),
    _Key("cloth_front", _color, RenderSettings.cloth_front),
    _Key("cloth_back", _color, RenderSettings.cloth_back),
    _Key("collider_color", _color, RenderSettings.collider_color),
    _Key("ground_color", _color, RenderSettings.ground_color),
    _Key("background", _color, RenderSettings.background),
    _Key("light_direction", _direction, RenderSettings.light_direction),
    _Key("shadows", _boolean, True),
    _Key("samples", _one_of((1, 2, 4, 8)), 4),
    _Key("gif_width", _integer(16), 480),
]


def _read_render(raw: Any, origin: str) -> RenderSettings:
    values = _read_table(raw, _RENDER_KEYS, "[render]", origin)
    eye, target, up = values["camera_position"], values["camera_target"], values["camera_up"]
    if eye is not None and target is not None:
        view = [t - e for e, t in zip(eye, target, strict=True)]
        length = math.sqrt(sum(c * c for c in view))
        if length < 1e-9:
            raise SceneError(
                f"{origin}: [render] camera_position = {list(eye)!r}: must differ from camera_target"
            )
        up_dot_view = sum(u * c for u, c in zip(up or view, view, strict=True))
        up_length = math.sqrt(sum(u * u for u in up or view))
        if up is not None and abs(up_dot_view) > (1 - 1e-6) * length * up_length:
            raise SceneError(
                f"{origin}: [render] camera_up = {list(up)!r}: must not be parallel to the line of sight "
                "from camera_position to camera_target"
            )
    return RenderSettings(**values)


_TABLES = ("simulation", "cloth", "colliders", "pins", "output", "render")


def grid_pin_names(nx: int, nz: int) -> dict[str, list[int]]:
    """Named vertex sets of an nx x nz grid (vertex (i, j) has index j * nx + i)."""
    last_i, last_j = nx - 1, nz - 1
    return {
        "corner-x0z0": [0],
        "corner-x1z0": [last_i],
        "corner-x0z1": [last_j * nx],
        "corner-x1z1": [last_j * nx + last_i],
        "edge-x0": [j * nx for j in range(nz)],
        "edge-x1": [j * nx + last_i for j in range(nz)],
        "edge-z0": list(range(nx)),
        "edge-z1": [last_j * nx + i for i in range(nx)],
    }


@dataclass(frozen=True)
class Scene:
    """A whole scene. Build it in Python with the same fields as the TOML tables.

    Attributes:
        simulation: time, gravity and solver settings.
        cloth: the cloth (the first one of a `[[cloth]]` array).
        extra_cloths: the further cloths of a `[[cloth]]` array (ClothSpec, ...); the simulation
            merges all of them into one model (`clothsim.cloth.merge_topologies`), so they collide
            with each other as with themselves. They share one material; `[[pins]]` refer to the
            first cloth.
        colliders: collider specs (SphereSpec, PlaneSpec, BoxSpec, CapsuleSpec, CylinderSpec,
            MeshSpec).
        pins: animated pins (PinSpec, ...): cloth vertices that follow keyframed paths.
        output: where results go.
        render: how rendered images and videos look (`[render]`).
        source: the file it was loaded from, if any (used in error messages and for relative
            mesh paths).
    """

    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    cloth: ClothSpec = field(default_factory=ClothSpec)
    extra_cloths: tuple = ()
    colliders: tuple = ()
    pins: tuple = ()
    output: OutputSettings = field(default_factory=OutputSettings)
    render: RenderSettings = field(default_factory=RenderSettings)
    source: str | None = None

    # ---- dict round trip -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The scene as TOML-shaped plain data (enums as their names)."""

        def plain(v: Any) -> Any:
            if isinstance(v, Enum):
                return v.value
            if isinstance(v, tuple):
                return [plain(x) for x in v]
            if is_dataclass(v):  # keyframes, pins
                items = ((f.name, getattr(v, f.name)) for f in fields(v))
                return {name: plain(x) for name, x in items if x is not None}
            return v

        sim = {f.name: plain(getattr(self.simulation, f.name)) for f in fields(self.simulation)}
        sim = {k: v for k, v in sim.items() if v is not None}

        def cloth_table(spec: ClothSpec) -> dict[str, Any]:
            table = {f.name: plain(getattr(spec, f.name)) for f in fields(spec) if f.name != "overrides"}
            table = {k: v for k, v in table.items() if v is not None}
            table.update(dict(spec.overrides))
            return table

        cloth: Any = cloth_table(self.cloth)
        if self.extra_cloths:
            cloth = [cloth] + [cloth_table(c) for c in self.extra_cloths]
        colliders = [{f.name: plain(getattr(c, f.name)) for f in fields(c)} for c in self.colliders]
        out = {
            "simulation": sim,
            "cloth": cloth,
            "colliders": colliders,
            "output": {"directory": self.output.directory},
            "render": {
                f.name: plain(getattr(self.render, f.name))
                for f in fields(self.render)
                if getattr(self.render, f.name) is not None
            },
        }
        if self.pins:
            out["pins"] = [plain(p) for p in self.pins]
        return out

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], *, source: str | None = None, base_dir: Path | None = None
    ) -> Scene:
        """Validate TOML-shaped data and build a Scene; raise SceneError on any problem."""
        origin = source or "scene"
        if not isinstance(data, Mapping):
            raise SceneError(f"{origin}: a scene must be a table of tables")
        for name in data:
            if name not in _TABLES:
                raise SceneError(f"{origin}: unknown table [{name}]; allowed tables: {', '.join(_TABLES)}")
        sim = SimulationSettings(
            **_read_table(data.get("simulation", {}), _SIMULATION_KEYS, "[simulation]", origin)
        )
        cloths = _read_cloths(data.get("cloth", {}), origin, base_dir)
        cloth = cloths[0]
        for spec in cloths:
            for key in ("spring_stiffness", "spring_damping"):
                if key in spec.overrides and sim.solver is not SolverName.MASS_SPRING:
                    raise SceneError(
                        f"{origin}: [cloth] {key} = {spec.overrides[key]!r}: only allowed with "
                        f'[simulation] solver = "mass-spring" (the solver is "{sim.solver.value}")'
                    )
        raw_colliders = data.get("colliders", [])
        if not isinstance(raw_colliders, list):
            raise SceneError(f"{origin}: colliders must be an array of tables ([[colliders]])")
        colliders = tuple(
            _read_collider(raw, f"[[colliders]] #{i + 1}", origin, base_dir)
            for i, raw in enumerate(raw_colliders)
        )
        pins = _read_pins(data.get("pins", []), origin, cloth)
        output = OutputSettings(**_read_table(data.get("output", {}), _OUTPUT_KEYS, "[output]", origin))
        render = _read_render(data.get("render", {}), origin)
        return cls(
            simulation=sim,
            cloth=cloth,
            extra_cloths=cloths[1:],
            colliders=colliders,
            pins=pins,
            output=output,
            render=render,
            source=source,
        )

    @property
    def cloths(self) -> tuple[ClothSpec, ...]:
        """Every cloth of the scene: `cloth`, then `extra_cloths`."""
        return (self.cloth, *self.extra_cloths)

    def validated(self) -> Scene:
        """Run a Python-built scene through the same checks as a file; return the checked copy."""
        base = Path(self.source).parent if self.source else None
        return Scene.from_dict(self.to_dict(), source=self.source, base_dir=base)


def _read_cloths(raw: Any, origin: str, base_dir: Path | None) -> tuple[ClothSpec, ...]:
    """A `[cloth]` table, or a `[[cloth]]` array of them (several cloths in one scene)."""
    if not isinstance(raw, list):
        return (_read_cloth(raw, origin, base_dir),)
    if not raw:
        raise SceneError(f"{origin}: [[cloth]] is empty: give at least one cloth")
    cloths = tuple(
        _read_cloth(table, f"{origin}: [[cloth]] #{k + 1}", base_dir) for k, table in enumerate(raw)
    )
    first = cloths[0]
    for k, spec in enumerate(cloths[1:], start=2):
        # One model holds all of them: one material, and one kind of spring layout.
        if spec.resolved_material() != first.resolved_material():
            raise SceneError(
                f"{origin}: [[cloth]] #{k}: material differs from [[cloth]] #1; the cloths of a scene "
                "share one material (same preset and the same material keys)"
            )
        if (spec.shape is ClothShape.GRID) != (first.shape is ClothShape.GRID):
            raise SceneError(
                f'{origin}: [[cloth]] #{k} shape = "{spec.shape.value}": the cloths of a scene are '
                f'either all grids or all meshes ([[cloth]] #1 has shape = "{first.shape.value}")'
            )
        if spec.self_collision != first.self_collision:
            raise SceneError(
                f"{origin}: [[cloth]] #{k} self_collision = {str(spec.self_collision).lower()}: the "
                "cloths of a scene are either all self-colliding or none"
            )
    return cloths


def _read_cloth(raw: Any, origin: str, base_dir: Path | None) -> ClothSpec:
    values = _read_table(raw, _CLOTH_KEYS, "[cloth]", origin)
    overrides = {k: values.pop(k) for k in _MATERIAL_KEYS if values[k] is not None}
    for k in _MATERIAL_KEYS:
        values.pop(k, None)
    material = MATERIAL_PRESETS[values["material"]].with_overrides(**overrides)
    for name, value, allowed in material.validate():
        raise SceneError(f"{origin}: [cloth] {name} = {value!r}: must be {allowed}")
    _check_discrete_overrides(overrides, origin)
    if values["shape"] is ClothShape.MESH:
        if values["mesh"] is None:
            raise SceneError(f'{origin}: [cloth] shape = "mesh" needs the key mesh = "path/to/cloth.obj"')
        path = Path(values["mesh"])
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        values["mesh"] = str(path.resolve())
        # Imported here, not at module level: scene parsing must not depend on the builders.
        from clothsim.cloth import load_obj_mesh

        try:
            vertices, _ = load_obj_mesh(path)
        except SceneError as exc:
            raise SceneError(f"{origin}: [cloth] mesh = {raw['mesh']!r}: {exc}") from None
        vertex_count = len(vertices)
        names: dict[str, list[int]] = {}
    else:
        if values["mesh"] is not None:
            raise SceneError(f'{origin}: [cloth] mesh is only allowed with shape = "mesh"')
        nx, nz = values["resolution"]
        vertex_count = nx * nz
        names = grid_pin_names(nx, nz)
    for pin in values["pinned"]:
        if isinstance(pin, str) and pin not in names:
            allowed = ", ".join(names) if names else "vertex indices only for a mesh cloth"
            raise SceneError(f"{origin}: [cloth] pinned has unknown name {pin!r}; allowed: {allowed}")
        if isinstance(pin, int) and pin >= vertex_count:
            raise SceneError(
                f"{origin}: [cloth] pinned has vertex index {pin}; the cloth has {vertex_count} "
                f"vertices (0 to {vertex_count - 1})"
            )
    return ClothSpec(**values, overrides=overrides)


_REPLACED_BY = {
    "spring_stiffness": ("stretch_stiffness", "shear_stiffness", "bend_stiffness", "internal_damping"),
    "particle_mass": ("density",),
}
"""Fabric keys that a discrete key makes meaningless: giving both is a contradiction."""


def _check_discrete_overrides(overrides: Mapping[str, float], origin: str) -> None:
    """Reject a scene that gives a discrete spring/mass key and a fabric key it replaces."""
    for key, replaced in _REPLACED_BY.items():
        for other in replaced:
            if key in overrides and other in overrides:
                raise SceneError(
                    f"{origin}: [cloth] {other} = {overrides[other]!r}: must be left out when {key} "
                    f"is given ({key} = {overrides[key]!r} replaces it)"
                )


def _read_collider(raw: Any, where: str, origin: str, base_dir: Path | None = None):
    if not isinstance(raw, Mapping):
        raise SceneError(f"{origin}: {where} must be a table")
    shape = raw.get("shape")
    if shape not in COLLIDER_SCHEMAS:
        allowed = ", ".join(f'"{s}"' for s in COLLIDER_SCHEMAS)
        raise SceneError(f"{origin}: {where} shape = {shape!r}: must be one of {allowed}")
    spec_type, keys = COLLIDER_SCHEMAS[shape]
    rest = {k: v for k, v in raw.items() if k != "shape"}
    where = f'{where} (shape = "{shape}")'
    values = _read_table(rest, keys + _COLLIDER_COMMON_KEYS, where, origin)
    if shape == "mesh":
        values["mesh"] = _check_collider_mesh(values["mesh"], where, origin, base_dir)
    values["keyframes"] = _read_keyframes(values, _COLLIDER_ORIGIN_KEY.get(shape, "center"), where, origin)
    return spec_type(**values)


def _read_keyframes(values: dict[str, Any], origin_key: str, where: str, origin: str) -> tuple:
    keyframes = []
    for k, raw in enumerate(values["keyframes"]):
        kf = _read_table(raw, _KEYFRAME_KEYS, f"{where} keyframes #{k + 1}", origin)
        if keyframes and kf["time"] <= keyframes[-1].time:
            raise SceneError(
                f"{origin}: {where} keyframes #{k + 1} time = {kf['time']!r}: must be greater than "
                f"the time of keyframe #{k} ({keyframes[-1].time!r})"
            )
        position = values[origin_key] if kf["position"] is None else kf["position"]
        rotation = values["rotation"] if kf["rotation"] is None else kf["rotation"]
        keyframes.append(KeyframeSpec(kf["time"], tuple(position), tuple(rotation)))
    if keyframes:
        for name in ("velocity", "angular_velocity"):
            if any(values[name]):
                raise SceneError(
                    f"{origin}: {where} {name} = {list(values[name])!r}: must be [0, 0, 0] (or left "
                    "out) when the collider has keyframes; a keyframed collider's motion is its keyframes'"
                )
    return tuple(keyframes)


def _check_collider_mesh(value: str, where: str, origin: str, base_dir: Path | None) -> str:
    """The mesh file's absolute path, after checking that it reads as a triangle mesh."""
    from clothsim.mesh_collider import load_collider_mesh

    path = Path(value)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    try:
        load_collider_mesh(path)
    except ValueError as exc:
        raise SceneError(f"{origin}: {where} mesh = {value!r}: {exc}") from None
    return str(path.resolve())


def _cloth_vertex_names(cloth: ClothSpec) -> tuple[int, dict[str, list[int]]]:
    """(vertex count, named vertex sets) of the scene's cloth."""
    if cloth.shape is ClothShape.MESH:
        from clothsim.cloth import load_obj_mesh

        return len(load_obj_mesh(cloth.mesh)[0]), {}
    nx, nz = cloth.resolution
    return nx * nz, grid_pin_names(nx, nz)


def _read_pins(raw_pins: Any, origin: str, cloth: ClothSpec) -> tuple:
    if not isinstance(raw_pins, list):
        raise SceneError(f"{origin}: pins must be an array of tables ([[pins]])")
    if not raw_pins:
        return ()
    count, names = _cloth_vertex_names(cloth)

    def indices(refs, where: str) -> set[int]:
        out: set[int] = set()
        for ref in refs:
            if isinstance(ref, str) and ref not in names:
                allowed = ", ".join(names) if names else "vertex indices only for a mesh cloth"
                raise SceneError(f"{origin}: {where} vertices has unknown name {ref!r}; allowed: {allowed}")
            if isinstance(ref, int) and ref >= count:
                raise SceneError(
                    f"{origin}: {where} vertices has vertex index {ref}; the cloth has {count} "
                    f"vertices (0 to {count - 1})"
                )
            out.update(names[ref] if isinstance(ref, str) else [ref])
        return out

    taken = {v: "[cloth] pinned" for v in indices(cloth.pinned, "[cloth] pinned")}
    pins = []
    for p, raw in enumerate(raw_pins):
        where = f"[[pins]] #{p + 1}"
        values = _read_table(raw, _PIN_KEYS, where, origin)
        if not values["vertices"]:
            raise SceneError(f"{origin}: {where} vertices = []: must name at least one vertex")
        for v in sorted(indices(values["vertices"], where)):
            if v in taken:
                raise SceneError(
                    f"{origin}: {where} vertices: vertex {v} is already held by {taken[v]}; "
                    "a vertex can follow only one pin"
                )
            taken[v] = where
        if not values["keyframes"]:
            raise SceneError(f"{origin}: {where} keyframes = []: must have at least one keyframe")
        keyframes = []
        for k, raw_kf in enumerate(values["keyframes"]):
            kf_where = f"{where} keyframes #{k + 1}"
            kf = _read_table(raw_kf, _PIN_KEYFRAME_KEYS, kf_where, origin)
            if (kf["offset"] is None) == (kf["position"] is None):
                raise SceneError(f"{origin}: {kf_where} must have exactly one of the keys offset, position")
            if keyframes and kf["time"] <= keyframes[-1].time:
                raise SceneError(
                    f"{origin}: {kf_where} time = {kf['time']!r}: must be greater than the time of "
                    f"keyframe #{k} ({keyframes[-1].time!r})"
                )
            keyframes.append(PinKeyframeSpec(**kf))
        pins.append(
            PinSpec(
                vertices=values["vertices"],
                keyframes=tuple(keyframes),
                angular_velocity=values["angular_velocity"],
            )
        )
    return tuple(pins)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file.

    Raises:
        SceneError: the file is missing, is not valid TOML, or any key is missing, unknown or
            out of range; the message names the file, the key, the value and what is allowed.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(f"{path}: scene file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read scene file ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from None
    return Scene.from_dict(data, source=str(path), base_dir=path.parent)
