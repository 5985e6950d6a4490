"""Shared helpers for the tests: small scenes built in Python."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from clothsim.cloth import ClothTopology
from clothsim.scene import ClothSpec, PlaneSpec, Scene, SimulationSettings, SolverName, SphereSpec

SOLVERS = [SolverName.XPBD, SolverName.MASS_SPRING]


def hand_topology(rest_q, tri_indices, *, stretch=None, bend=None) -> ClothTopology:
    """A hand-made mesh topology (vertex areas 1 m^2, no shear or bending springs): stretch
    springs (S, 2) of weight 1 and dihedral elements (B, 4) of weight 1, none where not given."""
    stretch = np.zeros((0, 2), np.int32) if stretch is None else np.asarray(stretch, np.int32)
    bend = np.zeros((0, 4), np.int32) if bend is None else np.asarray(bend, np.int32)
    return ClothTopology(
        rest_q=np.asarray(rest_q, np.float64),
        tri_indices=np.asarray(tri_indices, np.int32),
        vertex_area=np.ones(len(rest_q)),
        stretch_indices=stretch,
        stretch_weight=np.ones(len(stretch)),
        shear_indices=np.zeros((0, 2), np.int32),
        shear_weight=np.zeros(0),
        bend_spring_indices=np.zeros((0, 2), np.int32),
        bend_spring_half_length=np.zeros(0),
        bend_indices=bend,
        bend_weight=np.ones(len(bend)),
        grid_shape=None,
        shear_in_stretch=True,
    )


def small_scene(
    *,
    solver: SolverName = SolverName.XPBD,
    resolution: int = 12,
    size: float = 0.3,
    center=(0.0, 0.6, 0.0),
    colliders=(),
    duration: float = 0.5,
    substeps: int | None = None,
    gravity=(0.0, -9.81, 0.0),
    precision: str = "float32",
    **cloth_keys,
) -> Scene:
    """A small grid cloth scene; extra keyword arguments are [cloth] keys (material overrides too)."""
    overrides = {k: cloth_keys.pop(k) for k in list(cloth_keys) if k in _MATERIAL_FIELDS}
    return Scene(
        simulation=SimulationSettings(
            duration=duration, solver=solver, substeps=substeps, gravity=gravity, precision=precision
        ),
        cloth=ClothSpec(
            resolution=(resolution, resolution),
            size=(size, size),
            center=center,
            overrides=overrides,
            **cloth_keys,
        ),
        colliders=tuple(colliders),
    ).validated()


_MATERIAL_FIELDS = {
    "density",
    "stretch_stiffness",
    "shear_stiffness",
    "bend_stiffness",
    "damping",
    "internal_damping",
    "thickness",
    "friction",
}


def lecture_scene(resolution: int = 32, **kw) -> Scene:
    """The lecture's scene (sphere r = 0.3 at the origin, ground at y = -0.6) at a small size."""
    return small_scene(
        resolution=resolution,
        size=1.0,
        center=(0.0, 0.6, 0.0),
        colliders=(
            SphereSpec(center=(0, 0, 0), radius=0.3, friction=0.4),
            PlaneSpec(point=(0, -0.6, 0), normal=(0, 1, 0), friction=0.5),
        ),
        **kw,
    )


def signed_distances(q: np.ndarray, colliders) -> np.ndarray:
    """Signed distance of every particle to every collider spec, shape (V, C), computed here
    independently of the solver's kernels."""
    out = []
    for c in colliders:
        if isinstance(c, SphereSpec):
            out.append(np.linalg.norm(q - np.asarray(c.center), axis=1) - c.radius)
        elif isinstance(c, PlaneSpec):
            out.append((q - np.asarray(c.point)) @ np.asarray(c.normal))
    return np.stack(out, axis=1)


@pytest.fixture
def tmp_out(tmp_path):
    return tmp_path / "result"


__all__ = ["SOLVERS", "small_scene", "lecture_scene", "signed_distances", "replace"]
