"""Rendering: images, videos and stills of a result, offscreen (no display, no GPU needed).

    from clothsim.render import render_result
    render_result(clothsim.load_result("out/sphere"), gif=True)   # out/sphere/sphere.mp4 and .gif

`Renderer` draws single frames; `clothsim.render.video` turns frames into MP4, GIF and PNG files.
Needs the optional packages moderngl and imageio[ffmpeg] (`pip install 'clothsim[render]'`) and
Mesa's EGL and OpenGL libraries.
"""

from clothsim.render.camera import Camera, frame_camera, scene_bounds
from clothsim.render.geometry import COLLIDER_MESHES, TriangleMesh, collider_mesh, register_collider_mesh
from clothsim.render.renderer import Renderer, RenderError
from clothsim.render.video import (
    FrameRecorder,
    default_video_path,
    parse_frame_selection,
    render_result,
    render_stills,
    write_png,
)

__all__ = [
    "COLLIDER_MESHES",
    "Camera",
    "FrameRecorder",
    "RenderError",
    "Renderer",
    "TriangleMesh",
    "collider_mesh",
    "default_video_path",
    "frame_camera",
    "parse_frame_selection",
    "register_collider_mesh",
    "render_result",
    "render_stills",
    "scene_bounds",
    "write_png",
]
