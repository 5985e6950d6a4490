"""Stages shared by the solvers: vertex normals, prediction with gravity and air drag, the contact
stages, velocities."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from clothsim.constraints import EPSILON_LENGTH
from clothsim.contact import detect_contacts, resolve_contacts
from clothsim.self_collision import _build_lists, _refresh_lists, prevent_self_crossing, solve_self_contacts

__all__ = [
    "accumulate_vertex_normals",
    "scatter_vertex_normals",
    "normal_gather",
    "NORMALS_PARALLEL_MIN",
    "vertex_normals",
    "integrate_and_predict",
    "velocities_from_positions",
    "resolve_all_contacts",
    "HELPER_STAGES",
    "LIST_REFRESH_STAGE",
    "SUBSTEP_STAGES",
    "drag_normal_velocity",
    "FUSED_MULTIPLY_ADD",
]

FUSED_MULTIPLY_ADD = {"contract"}
"""Numba fastmath flags of the solver kernels: only the contraction of a * b + c into one fused
multiply-add (one rounding instead of two). No reassociation, no approximate functions, NaN and
infinity kept; the kernels run 10-20 per cent faster and stay deterministic on a given machine."""


NORMALS_PARALLEL_MIN = 16384
"""A cloth with at least this many triangles gathers its vertex normals in parallel
(`accumulate_vertex_normals`). Measured on the lecture's cloth, two threads, against the serial
scatter (`scatter_vertex_normals`): 38 -> 37 us at 64 x 64 (7938 triangles), 150 -> 88 us at
128 x 128, 635 -> 378 us at 256 x 256."""


def normal_gather(tri_indices: np.ndarray, vertex_count: int, dtype) -> tuple[np.ndarray, ...]:
    """The arrays of `accumulate_vertex_normals`'s parallel gather for a mesh: the triangles at
    each vertex in ascending order (starts (V + 1,) int64 into incident (3 T,) int32) and a scratch
    of triangle normals (T, 3); empty arrays (the serial scatter) for fewer than
    NORMALS_PARALLEL_MIN triangles."""
    tris = np.asarray(tri_indices, np.int64)
    if len(tris) < NORMALS_PARALLEL_MIN:
        return np.zeros(1, np.int64), np.zeros(0, np.int32), np.zeros((0, 3), dtype)
    corners = tris.ravel()
    incident = (np.argsort(corners, kind="stable") // 3).astype(np.int32)  # per vertex, ascending
    starts = np.zeros(vertex_count + 1, np.int64)
    np.add.at(starts, corners + 1, 1)
    return np.cumsum(starts), incident, np.zeros((len(tris), 3), dtype)


@njit(cache=True, fastmath=FUSED_MULTIPLY_ADD, inline="always")
def _triangle_normal(q, a, b, c):
    """(b - a) x (c - a) of the triangle abc of q (V, 3) (twice its area times its unit normal)."""
    e1x, e1y, e1z = q[b, 0] - q[a, 0], q[b, 1] - q[a, 1], q[b, 2] - q[a, 2]
    e2x, e2y, e2z = q[c, 0] - q[a, 0], q[c, 1] - q[a, 1], q[c, 2] - q[a, 2]
    return e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x


@njit(cache=True, fastmath=FUSED_MULTIPLY_ADD)
def scatter_vertex_normals(q, tri_indices, normals):
    """Unnormalised vertex normals into normals (V, 3): at each vertex, the sum of the cross
    products (b - a) x (c - a) of its triangles (twice the area-weighted normal); q (V, 3) [m],
    tri_indices (T, 3). A serial scatter over the triangles: a few nanoseconds per triangle, less
    than a parallel launch on a cloth of a few thousand particles."""
    normals[:] = 0.0
    for t in range(tri_indices.shape[0]):
        a, b, c = tri_indices[t, 0], tri_indices[t, 1], tri_indices[t, 2]
        nx, ny, nz = _triangle_normal(q, a, b, c)
        normals[a, 0] += nx
        normals[a, 1] += ny
        normals[a, 2] += nz
        normals[b, 0] += nx
        normals[b, 1] += ny
        normals[b, 2] += nz
        normals[c, 0] += nx
        normals[c, 1] += ny
        normals[c, 2] += nz


@njit(cache=True, parallel=True, fastmath=FUSED_MULTIPLY_ADD)
def accumulate_vertex_normals(q, tri_indices, normals, starts, incident, tri_normals):
    """`scatter_vertex_normals`, in parallel when starts, incident and tri_normals
    (`normal_gather`) are not empty: the cross products go into tri_normals and each vertex sums
    its own in ascending triangle order, the same additions in the same order as the scatter, so
    the same bits."""
    if tri_normals.shape[0] == 0:
        scatter_vertex_normals(q, tri_indices, normals)
        return
    for t in prange(tri_indices.shape[0]):
        tri_normals[t, 0], tri_normals[t, 1], tri_normals[t, 2] = _triangle_normal(
            q, tri_indices[t, 0], tri_indices[t, 1], tri_indices[t, 2]
        )
    zero = normals.dtype.type(0.0)
    for i in prange(normals.shape[0]):
        s0, s1, s2 = zero, zero, zero
        for k in range(starts[i], starts[i + 1]):
            t = incident[k]
            s0 += tri_normals[t, 0]
            s1 += tri_normals[t, 1]
            s2 += tri_normals[t, 2]
        normals[i, 0], normals[i, 1], normals[i, 2] = s0, s1, s2


@njit(cache=True)
def vertex_normals(q, tri_indices, normals):
    """Area-weighted unit vertex normals into normals (V, 3) (zero for a vertex whose triangles
    are all degenerate); q (V, 3) [m], tri_indices (T, 3)."""
    scatter_vertex_normals(q, tri_indices, normals)
    one = normals.dtype.type(1.0)
    for i in range(normals.shape[0]):
        length = math.sqrt(normals[i, 0] ** 2 + normals[i, 1] ** 2 + normals[i, 2] ** 2)
        if length > EPSILON_LENGTH**2:
            inv = one / length
            normals[i, 0] *= inv
            normals[i, 1] *= inv
            normals[i, 2] *= inv


@njit(cache=True, inline="always")
def drag_normal_velocity(v0, v1, v2, n0, n1, n2, keep):
    """Air drag on a particle's velocity v: its component along the vertex normal n (of any
    length) shrinks by the fraction keep = 1 - exp(-drag dt) (v_n *= exp(-drag dt),
    unconditionally stable); unchanged where the normal is degenerate. Written with a select, not
    a branch, so that a loop over particles that calls it can compile to SIMD (the mass-spring
    stencil's `_euler_rows`)."""
    nn = n0 * n0 + n1 * n1 + n2 * n2
    vn = keep * (v0 * n0 + v1 * n1 + v2 * n2) / nn
    drag = nn > EPSILON_LENGTH**4
    return (v0 - vn * n0 if drag else v0), (v1 - vn * n1 if drag else v1), (v2 - vn * n2 if drag else v2)


@njit(cache=True, parallel=True, fastmath=FUSED_MULTIPLY_ADD)
def integrate_and_predict(q, qd, accel, inv_mass, normals, drag, dt, q_out, qd_out):
    """Semi-implicit Euler prediction: qd_out = qd + dt * accel with air drag on the component
    along the vertex normal (v_n *= exp(-drag dt), unconditionally stable), then
    q_out = q + dt * qd_out.

    accel [m/s^2] is (1, 3) (gravity only) or (V, 3) (per particle); normals (V, 3), of any
    length (`accumulate_vertex_normals`), are read only when drag > 0 [1/s]. Pinned particles
    (inv_mass 0) are kinematic: they keep their velocity (zero for a fixed pin, the path's for an
    animated one, see clothsim.pins).
    """
    real = q.dtype.type
    dt_r = real(dt)
    keep = real(1.0 - math.exp(-drag * dt))
    per_particle = accel.shape[0] == qd.shape[0] and qd.shape[0] > 1
    for i in prange(qd.shape[0]):
        v0, v1, v2 = qd[i, 0], qd[i, 1], qd[i, 2]
        if inv_mass[i] != 0.0:
            if per_particle:
                v0 += dt_r * accel[i, 0]
                v1 += dt_r * accel[i, 1]
                v2 += dt_r * accel[i, 2]
            else:
                v0 += dt_r * accel[0, 0]
                v1 += dt_r * accel[0, 1]
                v2 += dt_r * accel[0, 2]
            if drag > 0.0:
                n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
                v0, v1, v2 = drag_normal_velocity(v0, v1, v2, n0, n1, n2, keep)
        qd_out[i, 0], qd_out[i, 1], qd_out[i, 2] = v0, v1, v2
        q_out[i, 0] = q[i, 0] + dt_r * v0
        q_out[i, 1] = q[i, 1] + dt_r * v1
        q_out[i, 2] = q[i, 2] + dt_r * v2


@njit(cache=True, inline="always")
def resolve_all_contacts(
    colliders, q_prev, q, inv_mass, thickness, contact_particle, contact_collider, contact_count, touched, sc
):
    """The contact stages of a substep, in place on q, in their order: self-contact proximity
    (`clothsim.self_collision.solve_self_contacts`), collider contacts on the listed pairs
    (`clothsim.contact.resolve_contacts`), then continuous self-collision, which must be the last
    change to q (`clothsim.self_collision.prevent_self_crossing`; skipped when the first stage
    overflowed its buffers, for the solver's `needs_retry` to repeat the substep). q_prev: the
    substep's start positions; touched (V,) uint8 marks every particle moved; sc: the
    `SelfCollisionArrays`."""
    lists_ok = solve_self_contacts(q_prev, q, inv_mass, touched, sc)
    if colliders.kind.shape[0] > 0:
        resolve_contacts(
            colliders,
            q_prev,
            q,
            inv_mass,
            thickness,
            contact_particle,
            contact_collider,
            contact_count,
            touched,
        )
    if lists_ok:
        prevent_self_crossing(q_prev, q, inv_mass, touched, sc)


HELPER_STAGES = (
    (_build_lists, "self_collision"),
    (
        detect_contacts,
        "colliders q q_out thickness contact_particle contact_collider contact_count",
    ),
    (solve_self_contacts, "q q_out inv_mass touched self_collision"),
)
"""The stages of both solvers' substep kernels that a first compile on an empty cache leaves to
its helper process (`clothsim.kernel_cache.compile_kernel`), in this order, each as (stage, the
names of the kernel's parameters it is passed): the pair lists' rebuild
(`clothsim.self_collision._build_lists`, about 40 s), collider detection (10 s) and self-contact
(`solve_self_contacts`, 94 s on its own, 60 of them the rebuild and the lists' refresh).
Self-contact there and the failsafe here both call the rebuild and the refresh, so each process
compiles one of the two first (this one the refresh, `LIST_REFRESH_STAGE`), and the stage that
calls both then loads the other from the cache instead of compiling it again. The lecture's first
frame with an empty cache, in three rounds one after the other: 95.9, 100.9 and 90.6 s (in the
last the helper was done at 69 s, this process at 80 s), against 98.8, 118.1 and 113.1 s with
self-contact alone in the helper (the rebuild then compiled in both processes), 105.6 and 107.0 s
with detection left here, and 98.9, 90.9 and 98.2 s with collider response moved to the helper
instead of detection (the helper then last)."""

LIST_REFRESH_STAGE = (_refresh_lists, "q q_out self_collision")
"""The pair lists' refresh (`clothsim.self_collision._refresh_lists`, 19-25 s of a first
compile) as both solvers' stages call it: this process compiles it first, ahead of each solver's
own stages, so that the helper's self-contact finds it in the cache (see HELPER_STAGES)."""

SUBSTEP_STAGES = (
    (accumulate_vertex_normals, "q tri_indices normals normal_starts normal_incident tri_normals"),
    (
        resolve_contacts,
        "colliders q q_out inv_mass thickness contact_particle contact_collider contact_count touched",
    ),
    (prevent_self_crossing, "q q_out inv_mass touched self_collision"),
)
"""The other stages that both solvers' substep kernels call with the same parameters, as
HELPER_STAGES: compiled in this process, after each solver's own stages
(`Solver.compile_stages`). The failsafe last: it calls the pair lists' rebuild, which the helper
compiles first."""


@njit(cache=True, parallel=True)
def velocities_from_positions(q_prev, q, inv_mass, dt, qd_out):
    """qd_out = (q - q_prev) / dt (position-based velocity update). A pinned particle moved only
    by its own kinematic velocity, so this gives it back (zero for a fixed pin); inv_mass is
    not needed."""
    inv_dt = q.dtype.type(1.0 / dt)
    for i in prange(q.shape[0]):
        for k in range(3):
            qd_out[i, k] = (q[i, k] - q_prev[i, k]) * inv_dt
