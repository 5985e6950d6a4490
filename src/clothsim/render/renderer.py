"""Offscreen renderer: OpenGL 3.3 through EGL (moderngl), so it needs neither a display nor a GPU.

On a machine without a GPU, Mesa's llvmpipe rasterises on the CPU. One `Renderer` holds one
OpenGL context with the scene's static meshes (colliders, ground) uploaded once; each call to
`render` uploads the cloth's vertices and normals and draws a shadow pass and a multisampled
shaded pass.
"""

from __future__ import annotations

import numpy as np

from clothsim.io.dependencies import GL_APT_PACKAGES, MissingDependencyError, require
from clothsim.render.camera import Camera, frame_camera, look_at, orthographic, up_direction
from clothsim.render.geometry import (
    GROUND_EXTENT,
    SceneGeometry,
    TriangleMesh,
    plane_axes,
    scene_geometry,
    vertex_normals,
)
from clothsim.render.shaders import SHADOW_FRAGMENT, SHADOW_VERTEX, SURFACE_FRAGMENT, SURFACE_VERTEX
from clothsim.scene import RenderSettings, Scene

__all__ = ["Renderer", "RenderError", "create_context", "srgb_to_linear"]

SHADOW_MAP_SIZE = 2048
"""Shadow map resolution [texels] along each side."""

SHADOW_SOFTNESS = 0.012
"""Radius [m] of the shadow filter: the width of the soft edge of a shadow."""

LIGHT_COVER = 1.3
"""The shadow map covers the framed scene's bounding sphere times this (the cloth moves)."""

FADE_START = 0.5
"""Planes fade into the background from this fraction of their drawn half-size outwards."""

CHECKER_CELLS = 8
"""Checker squares per scene diameter on planes."""

CHECKER_CONTRAST = 0.06
"""Relative darkening of the dark checker squares."""

LIGHTING = {
    "key_strength": 0.85,
    "sky_ambient": (0.36, 0.38, 0.42),
    "ground_ambient": (0.16, 0.15, 0.14),
    "specular": 0.12,
    "shininess": 40.0,
}
"""Light intensities (linear RGB): the key light's, the ambient from above and from below, and
the Blinn-Phong highlight's strength and exponent."""

CLOTH, SOLID, GROUND = 0, 1, 2
"""Surface kinds known to the fragment shader."""

IDENTITY = np.eye(4)


class RenderError(RuntimeError):
    """Rendering failed; the message says why."""


def srgb_to_linear(color) -> tuple[float, float, float]:
    """sRGB [0, 1] to linear light (the 2.2 power the shaders invert)."""
    return tuple(float(c) ** 2.2 for c in color)


def create_context():
    """A standalone OpenGL 3.3 context through EGL, or MissingDependencyError saying what to install."""
    moderngl = require("moderngl", pip="moderngl>=5.10", purpose="rendering")
    try:
        return moderngl.create_context(standalone=True, backend="egl", require=330)
    except Exception as exc:
        raise MissingDependencyError(
            f"rendering needs OpenGL 3.3 through EGL, which could not start ({str(exc).strip()}); on Debian "
            f"or Ubuntu install Mesa's EGL and OpenGL libraries: apt-get install {GL_APT_PACKAGES}"
        ) from None


class Renderer:
    """Draws frames of one scene's cloth into images.

    Args:
        scene: the scene (colliders, `[render]` settings, gravity for the up direction).
        faces: cloth triangles, (T, 3) int.
        framing_positions: cloth vertices [m], (V, 3) or (frames, V, 3), that the default camera
            frames together with the colliders; use the first frame so that a video rendered
            while simulating and one rendered from the result afterwards are the same.
        settings: `[render]` settings to use instead of the scene's.

    Attributes:
        settings: the render settings in use.
        camera: the camera (the scene's, completed by `frame_camera`).
        size: (width, height) in pixels.
    """

    def __init__(
        self,
        scene: Scene,
        faces: np.ndarray,
        framing_positions: np.ndarray,
        *,
        settings: RenderSettings | None = None,
    ):
        self.settings = settings or scene.render
        self.size = tuple(self.settings.resolution)
        self.ctx = create_context()
        try:
            self._setup(scene, np.asarray(faces, np.int32), np.asarray(framing_positions))
        except Exception:
            self.ctx.release()
            raise

    # ---- set-up ---------------------------------------------------------------------------
    def _setup(self, scene: Scene, faces: np.ndarray, framing_positions: np.ndarray) -> None:
        ctx, s = self.ctx, self.settings
        up = up_direction(scene)
        self.geometry: SceneGeometry = scene_geometry(scene, framing_positions)
        centre, radius = self.geometry.centre, self.geometry.radius
        self.camera: Camera = frame_camera(s, up, self.geometry.points)

        self._surface = ctx.program(vertex_shader=SURFACE_VERTEX, fragment_shader=SURFACE_FRAGMENT)
        self._depth = ctx.program(vertex_shader=SHADOW_VERTEX, fragment_shader=SHADOW_FRAGMENT)

        self.vertex_count = int(framing_positions.shape[-2])
        self._faces = faces
        self._cloth_q = ctx.buffer(reserve=max(self.vertex_count, 1) * 12, dynamic=True)
        self._cloth_n = ctx.buffer(reserve=max(self.vertex_count, 1) * 12, dynamic=True)
        self._normals = np.zeros((self.vertex_count, 3), np.float32)
        cloth_ibo = ctx.buffer(faces.astype(np.int32).tobytes())
        self._cloth = self._vertex_arrays(self._cloth_q, self._cloth_n, cloth_ibo)
        # Colliders: bounded ones cast shadows, planes only receive them.
        self._colliders = [(self._upload(c.mesh), c) for c in self.geometry.colliders]

        # The key light: an orthographic shadow camera around the scene's bounding sphere.
        light = np.asarray(s.light_direction, np.float64)
        light /= np.linalg.norm(light)
        cover = LIGHT_COVER * radius
        light_up = up if abs(light @ up) < 0.99 else np.array([1.0, 0.0, 0.0])
        light_view = look_at(centre + light * 3 * cover, centre, light_up)
        light_view_proj = orthographic(cover, cover, 0.01 * cover, 6 * cover) @ light_view
        texel = 2 * cover / SHADOW_MAP_SIZE
        self._shadow_map = ctx.depth_texture((SHADOW_MAP_SIZE, SHADOW_MAP_SIZE))
        self._shadow_map.compare_func = "<="
        self._shadow_map.repeat_x = self._shadow_map.repeat_y = False
        self._shadow_fbo = ctx.framebuffer(depth_attachment=self._shadow_map)

        samples = min(s.samples, max(1, ctx.max_samples)) if s.samples > 1 else 0
        self._msaa_fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(self.size, 4, samples=samples)],
            depth_attachment=ctx.depth_renderbuffer(self.size, samples=samples),
        )
        self._resolve_fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(self.size, 4)])

        view_proj = self.camera.projection_matrix(self.size[0] / self.size[1]) @ self.camera.view_matrix()
        uniforms = {
            "view_proj": view_proj,
            "light_view_proj": light_view_proj,
            "eye": self.camera.position,
            "up": up,
            "light_direction": light,
            "background": srgb_to_linear(s.background),
            "shadows": bool(s.shadows),
            "shadow_radius": SHADOW_SOFTNESS / (2 * cover),
            "normal_offset": 1.5 * texel,
            "depth_bias": 1.0 / SHADOW_MAP_SIZE,
            "checker_size": 2 * radius / CHECKER_CELLS,
            "checker_contrast": CHECKER_CONTRAST,
            "fade_start": FADE_START * GROUND_EXTENT * radius,
            "fade_end": GROUND_EXTENT * radius,
            **LIGHTING,
        }
        for name, value in uniforms.items():
            _set_uniform(self._surface, name, value)
        _set_uniform(self._depth, "light_view_proj", light_view_proj)
        self._surface["shadow_map"].value = 0

    def _upload(self, mesh: TriangleMesh):
        ctx = self.ctx
        return self._vertex_arrays(
            ctx.buffer(mesh.vertices.tobytes()),
            ctx.buffer(mesh.normals.tobytes()),
            ctx.buffer(mesh.faces.tobytes()),
        )

    def _vertex_arrays(self, q, n, ibo):
        ctx = self.ctx
        shaded = ctx.vertex_array(self._surface, [(q, "3f", "in_position"), (n, "3f", "in_normal")], ibo, 4)
        depth = ctx.vertex_array(self._depth, [(q, "3f", "in_position")], ibo, 4)
        return shaded, depth

    # ---- drawing --------------------------------------------------------------------------
    def render(self, positions: np.ndarray, time: float = 0.0) -> np.ndarray:
        """Draw the cloth at `positions` [m], (V, 3), and the colliders at their poses at `time`
        [s]; return the image, (height, width, 3) uint8 sRGB."""
        import moderngl

        q = np.ascontiguousarray(positions, np.float32)
        if q.shape != (self.vertex_count, 3):
            raise RenderError(f"positions have shape {q.shape}; the cloth has {self.vertex_count} vertices")
        vertex_normals(q, self._faces, self._normals)
        self._cloth_q.write(q.tobytes())
        self._cloth_n.write(self._normals.tobytes())
        poses = [(vaos, c, c.matrix(time)) for vaos, c in self._colliders]
        ctx, s = self.ctx, self.settings
        ctx.enable_only(moderngl.DEPTH_TEST)

        if s.shadows:
            self._shadow_fbo.use()
            self._shadow_fbo.clear(depth=1.0)
            _set_uniform(self._depth, "model", IDENTITY)
            self._cloth[1].render()
            for (_, depth), collider, matrix in poses:
                if not collider.is_plane:
                    _set_uniform(self._depth, "model", matrix)
                    depth.render()

        self._msaa_fbo.use()
        self._msaa_fbo.clear(*s.background, 1.0)  # written as is: already sRGB
        self._shadow_map.use(location=0)
        self._draw(self._cloth[0], IDENTITY, CLOTH, s.cloth_front, s.cloth_back)
        for (shaded, _), collider, matrix in poses:
            if collider.is_plane:
                plane = collider.mesh
                origin = plane.vertices.astype(np.float64).mean(axis=0)
                axes = plane_axes(plane.normals[0].astype(np.float64))
                for name, value in (("ground_origin", origin), ("ground_u", axes[0]), ("ground_v", axes[1])):
                    _set_uniform(self._surface, name, value)
                self._draw(shaded, matrix, GROUND, s.ground_color)
            else:
                self._draw(shaded, matrix, SOLID, s.collider_color)
        ctx.copy_framebuffer(self._resolve_fbo, self._msaa_fbo)
        width, height = self.size
        data = self._resolve_fbo.read(components=3, alignment=1)
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)[::-1].copy()

    def _draw(self, vao, model: np.ndarray, surface: int, front, back=None) -> None:
        _set_uniform(self._surface, "model", model)
        self._surface["surface"].value = surface
        self._surface["front_color"].value = srgb_to_linear(front)
        self._surface["back_color"].value = srgb_to_linear(back or front)
        vao.render()

    # ---- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        """Release the OpenGL context and everything in it."""
        if self.ctx is not None:
            self.ctx.release()
            self.ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _set_uniform(program, name: str, value) -> None:
    if name not in program:  # the GLSL compiler drops uniforms a program does not use
        return
    value = np.asarray(value)
    if value.shape == (4, 4):
        program[name].write(value.T.astype(np.float32).tobytes())  # GLSL matrices are column-major
    elif value.ndim == 0:
        program[name].value = value.item()
    else:
        program[name].value = tuple(float(v) for v in value)
