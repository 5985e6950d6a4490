"""Exporters: a result written to other programs' formats, through one registry keyed by format.

    from clothsim.io import export
    export(clothsim.load_result("out/sphere"), "usd")      # -> out/sphere/sphere.usd

Formats: "obj" and "ply" (one file per frame, named NAME.0001.obj, ... as Blender's and Houdini's
sequence importers expect) and "usd" (one stage with time-sampled points). Add a format with
`register_exporter`.
"""

from clothsim.io.dependencies import MissingDependencyError
from clothsim.io.exporters import EXPORTERS, Exporter, ExportError, export, export_formats, register_exporter

__all__ = [
    "EXPORTERS",
    "ExportError",
    "Exporter",
    "MissingDependencyError",
    "export",
    "export_formats",
    "register_exporter",
]
