"""Rendering: images, videos and stills of a result, offscreen (no display, no GPU needed).

    from clothsim.render import Renderer, render_result
    result = clothsim.load_result("out/sphere")
    render_result(result)                                  # out/sphere/sphere.mp4
    render_result(result, gif="sphere.gif")                # a GIF only
    with Renderer(result.scene, result.faces, result.positions[0]) as renderer:
        image = renderer.render(result.positions[-1], result.times[-1])   # (720, 1280, 3) uint8

`Renderer` draws single frames; `clothsim.render.video` turns frames into MP4, GIF and PNG files.
Needs the optional packages moderngl and imageio[ffmpeg] (`pip install 'clothsim[render]'`) and
Mesa's EGL and OpenGL libraries.
"""

from clothsim.render.camera import Camera, frame_camera
from clothsim.render.geometry import (
    COLLIDER_MESHES,
    SceneGeometry,
    TriangleMesh,
    register_collider_mesh,
    scene_geometry,
)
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
    "SceneGeometry",
    "TriangleMesh",
    "default_video_path",
    "frame_camera",
    "parse_frame_selection",
    "register_collider_mesh",
    "render_result",
    "render_stills",
    "scene_geometry",
    "write_png",
]
