"""Cloth builders and the model's material conversion."""

from __future__ import annotations

import numpy as np
import pytest

from clothsim.cloth import grid_cloth, load_obj_mesh, mesh_cloth
from clothsim.materials import MATERIAL_PRESETS, Material
from clothsim.model import build_model
from clothsim.scene import grid_pin_names


def test_grid_vertex_order_matches_design():
    nx, nz, size, c = 5, 4, (2.0, 1.5), (0.1, 0.6, -0.2)
    topo = grid_cloth(size, (nx, nz), c)
    for j in range(nz):
        for i in range(nx):
            expected = (
                c[0] - size[0] / 2 + i * size[0] / (nx - 1),
                c[1],
                c[2] - size[1] / 2 + j * size[1] / (nz - 1),
            )
            np.testing.assert_allclose(topo.rest_q[j * nx + i], expected, atol=1e-12)


def test_grid_triangles_cover_the_cloth_once_facing_up():
    topo = grid_cloth((1.0, 1.0), (6, 6), (0, 0, 0))
    q, t = topo.rest_q, topo.tri_indices
    assert len(t) == 2 * 5 * 5
    normals = np.cross(q[t[:, 1]] - q[t[:, 0]], q[t[:, 2]] - q[t[:, 0]])
    assert (normals[:, 1] > 0).all()  # counter-clockwise seen from +y
    np.testing.assert_allclose(0.5 * normals[:, 1].sum(), 1.0)  # total area = 1 m^2
    np.testing.assert_allclose(topo.vertex_area.sum(), 1.0)


def test_grid_springs_and_bending_counts():
    nx, nz = 7, 5
    topo = grid_cloth((1.0, 1.0), (nx, nz), (0, 0, 0))
    assert len(topo.stretch_indices) == (nx - 1) * nz + nx * (nz - 1)
    assert len(topo.shear_indices) == 2 * (nx - 1) * (nz - 1)
    assert len(topo.bend_spring_indices) == (nx - 2) * nz + nx * (nz - 2)
    # every interior edge of the triangulation is a hinge: edges - boundary edges
    edges = (nx - 1) * nz + nx * (nz - 1) + (nx - 1) * (nz - 1)
    boundary = 2 * (nx - 1) + 2 * (nz - 1)
    assert len(topo.bend_indices) == edges - boundary


def test_mass_is_density_times_area():
    topo = grid_cloth((2.0, 0.5), (9, 5), (0, 0, 0))
    m = Material(density=0.2)
    model = build_model(topo, m, dtype=np.float64)
    np.testing.assert_allclose(model.particle_mass.sum(), 0.2 * 1.0)


def test_stiffness_is_resolution_independent():
    """The same material at two resolutions: a uniform strip stretched by 1 % stores the same
    energy (the per-spring stiffness scales so that the continuum modulus is preserved)."""
    mat = MATERIAL_PRESETS["cotton"]
    energies = []
    for n in (8, 16, 32):
        model = build_model(grid_cloth((1.0, 1.0), (n, n), (0, 0, 0)), mat, dtype=np.float64)
        q = model.particle_rest_q.copy()
        q[:, 0] *= 1.01  # 1 % strain along x, lateral fixed
        i, j = model.spring_indices.T
        ext = np.linalg.norm(q[j] - q[i], axis=1) - model.spring_rest_length
        energies.append(0.5 * np.sum(model.spring_stiffness * ext**2))
    # Continuum with lateral strain fixed: E eps^2 / 2 per area. The diagonals' share converges
    # with resolution as O(h), so allow a few per cent between resolutions.
    expected = 0.5 * mat.stretch_stiffness * 0.01**2
    for e in energies:
        assert e == pytest.approx(expected, rel=0.05)


def test_pin_names_of_grid():
    names = grid_pin_names(4, 3)
    assert names["corner-x0z0"] == [0]
    assert names["corner-x1z0"] == [3]
    assert names["corner-x0z1"] == [8]
    assert names["corner-x1z1"] == [11]
    assert names["edge-z0"] == [0, 1, 2, 3]
    assert names["edge-x0"] == [0, 4, 8]


def test_obj_cloth_with_quads(tmp_path):
    # a 3x2 quad strip: 4x3 vertices, 6 quads -> 12 triangles
    lines = [f"v {i * 0.1} 0 {j * 0.1}" for j in range(3) for i in range(4)]
    for j in range(2):
        for i in range(3):
            a = j * 4 + i + 1
            lines.append(f"f {a} {a + 4} {a + 5} {a + 1}")
    path = tmp_path / "strip.obj"
    path.write_text("\n".join(lines) + "\n")
    v, f = load_obj_mesh(path)
    assert v.shape == (12, 3) and f.shape == (12, 3)
    topo = mesh_cloth(v, f)
    edges = 3 * 3 + 4 * 2 + 6  # horizontal + vertical + one diagonal per quad
    assert len(topo.stretch_indices) == edges
    assert len(topo.bend_indices) == edges - 10  # interior edges: all minus the 10 boundary edges
    np.testing.assert_allclose(topo.vertex_area.sum(), 0.3 * 0.2)


def test_obj_cloth_closed_mesh(tmp_path):
    # a tetrahedron is closed: every edge is a hinge
    path = tmp_path / "tet.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n")
    topo = mesh_cloth(*load_obj_mesh(path))
    assert len(topo.stretch_indices) == 6 and len(topo.bend_indices) == 6
