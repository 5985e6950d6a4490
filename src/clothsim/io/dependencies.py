"""Optional dependencies: imported where they are used, failing with what to install.

Rendering, video, USD export and the live viewer need packages that the simulator does not. They
are imported inside the functions that use them through `require`, so `import clothsim` and the
simulator work without them, and a missing one is reported as a `MissingDependencyError` whose
message names the pip package (and, for system libraries, the Debian packages) to install. The
command line prints that message as one line and exits with status 2.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingDependencyError", "require", "GL_APT_PACKAGES"]

GL_APT_PACKAGES = "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
"""Debian/Ubuntu packages that give an OpenGL context without a display or GPU: EGL and OpenGL
through libglvnd, with Mesa's EGL driver and its software rasteriser (llvmpipe)."""


class MissingDependencyError(ImportError):
    """An optional dependency is missing; the message says what to install."""


def require(module: str, *, pip: str, purpose: str, extra: str = "render") -> ModuleType:
    """Import `module`, or raise MissingDependencyError naming the pip package to install.

    Args:
        module: the module to import, e.g. "moderngl".
        pip: the pip requirement that provides it, e.g. "moderngl>=5.10".
        purpose: what needs it, for the message ("rendering", "USD export", ...).
        extra: the clothsim optional-dependency group that includes it.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(
            f"{purpose} needs the Python package {pip.split('>')[0].split('[')[0]} ({exc}); "
            f"install it with: pip install '{pip}' (or pip install 'clothsim[{extra}]')"
        ) from None
