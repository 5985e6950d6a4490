"""Stages shared by the solvers: vertex normals, prediction with gravity and air drag, velocities."""

from __future__ import annotations

import math

from numba import njit, prange

from clothsim.constraints import EPSILON_LENGTH

__all__ = ["vertex_normals", "integrate_velocity", "predict_positions", "velocities_from_positions"]


@njit(cache=True)
def vertex_normals(q, tri_indices, normals):
    """Area-weighted vertex normals (unit length; zero for a vertex with degenerate triangles)."""
    normals[:] = 0.0
    for t in range(tri_indices.shape[0]):
        a, b, c = tri_indices[t, 0], tri_indices[t, 1], tri_indices[t, 2]
        e1x, e1y, e1z = q[b, 0] - q[a, 0], q[b, 1] - q[a, 1], q[b, 2] - q[a, 2]
        e2x, e2y, e2z = q[c, 0] - q[a, 0], q[c, 1] - q[a, 1], q[c, 2] - q[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        for v in (a, b, c):
            normals[v, 0] += nx
            normals[v, 1] += ny
            normals[v, 2] += nz
    for i in range(normals.shape[0]):
        length = math.sqrt(normals[i, 0] ** 2 + normals[i, 1] ** 2 + normals[i, 2] ** 2)
        if length > EPSILON_LENGTH**2:
            normals[i, 0] /= length
            normals[i, 1] /= length
            normals[i, 2] /= length


@njit(cache=True, parallel=True)
def integrate_velocity(qd, accel, inv_mass, normals, drag, dt, qd_out):
    """qd_out = qd + dt * accel, then air drag on the normal component: v_n *= exp(-drag dt).

    accel is (1, 3) (gravity only) or (V, 3) (per particle). The exponential makes the drag
    unconditionally stable.
    Pinned particles (inv_mass 0) are kinematic: they keep their velocity (zero for a fixed pin,
    the path's for an animated one, see clothsim.pins).
    """
    keep = 1.0 - math.exp(-drag * dt)
    per_particle = accel.shape[0] == qd.shape[0] and qd.shape[0] > 1
    for i in prange(qd.shape[0]):
        if inv_mass[i] == 0.0:
            qd_out[i, 0] = qd[i, 0]
            qd_out[i, 1] = qd[i, 1]
            qd_out[i, 2] = qd[i, 2]
            continue
        for k in range(3):
            a = accel[i, k] if per_particle else accel[0, k]
            qd_out[i, k] = qd[i, k] + dt * a
        if drag > 0.0:
            vn = qd_out[i, 0] * normals[i, 0] + qd_out[i, 1] * normals[i, 1] + qd_out[i, 2] * normals[i, 2]
            for k in range(3):
                qd_out[i, k] -= keep * vn * normals[i, k]


@njit(cache=True, parallel=True)
def predict_positions(q, qd, dt, q_out):
    """q_out = q + dt * qd (the position half of semi-implicit Euler)."""
    for i in prange(q.shape[0]):
        for k in range(3):
            q_out[i, k] = q[i, k] + dt * qd[i, k]


@njit(cache=True, parallel=True)
def velocities_from_positions(q_prev, q, inv_mass, dt, qd_out):
    """qd_out = (q - q_prev) / dt (position-based velocity update). A pinned particle moved only
    by its own kinematic velocity, so this gives it back (zero for a fixed pin); inv_mass is
    not needed."""
    inv_dt = 1.0 / dt
    for i in prange(q.shape[0]):
        for k in range(3):
            qd_out[i, k] = (q[i, k] - q_prev[i, k]) * inv_dt
