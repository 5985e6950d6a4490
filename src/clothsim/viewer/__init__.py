"""Live viewer in the browser (viser): `clothsim view SCENE` simulates and streams the cloth,
`clothsim view DIR` plays back a stored result. Needs the optional package viser.
"""

from clothsim.viewer.server import DEFAULT_HOST, DEFAULT_PORT, Viewer, ViewerError, serve

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "Viewer", "ViewerError", "serve"]
