"""Mass-spring cloth with semi-implicit (symplectic) Euler: the classic model.

Provot 1995, "Deformation constraints in a mass-spring model to describe rigid cloth behavior":
structural, shear and bending springs, each a linear spring with a damper along its axis,
    f_ij = (k (|x_j - x_i| - L) + c (v_j - v_i) . n) n,   n = (x_j - x_i) / |x_j - x_i|,
integrated as v' = v + dt f / m, x' = x + dt v'. Explicit, so the substep must resolve the
stiffest spring: `default_substeps` picks it from a bound on the highest eigenfrequency.

A substep: forces -> integrate velocities -> predict positions -> detect contacts -> self-contact ->
resolve contacts -> self-crossing failsafe (`clothsim.self_collision`) -> velocities of the
particles that contact moved.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from clothsim.constraints import spring_force
from clothsim.contact import detect_contacts, resolve_contacts
from clothsim.self_collision import prevent_self_crossing, solve_self_contacts
from clothsim.solvers.base import Solver
from clothsim.solvers.common import FUSED_MULTIPLY_ADD, accumulate_vertex_normals, integrate_and_predict

__all__ = ["MassSpringSolver", "MASS_SPRING_STABILITY_SAFETY", "spring_adjacency"]

MASS_SPRING_STABILITY_SAFETY = 0.8
"""Fraction of the explicit stability limit used by the default substep (1 = on the limit)."""

PARTICLE_CHUNK = 256
"""Particles per parallel work item of the force stage."""


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD)
def particle_accelerations(
    q, qd, inv_mass, gravity, adjacency_offsets, adjacency, rest, stiffness, damping, accel, start, end
):
    """`spring_accelerations` for the particles start:end."""
    zero = q.dtype.type(0.0)
    for i in range(start, end):
        f0, f1, f2 = zero, zero, zero
        xi = (q[i, 0], q[i, 1], q[i, 2])
        vi = (qd[i, 0], qd[i, 1], qd[i, 2])
        for k in range(adjacency_offsets[i], adjacency_offsets[i + 1]):
            j = adjacency[k]
            ok, f, d = spring_force(
                xi,
                (q[j, 0], q[j, 1], q[j, 2]),
                vi,
                (qd[j, 0], qd[j, 1], qd[j, 2]),
                rest[k],
                stiffness[k],
                damping[k],
            )
            if ok:
                f0 += f * d[0]
                f1 += f * d[1]
                f2 += f * d[2]
        w = inv_mass[i]
        accel[i, 0] = f0 * w + gravity[0, 0]
        accel[i, 1] = f1 * w + gravity[0, 1]
        accel[i, 2] = f2 * w + gravity[0, 2]


@njit(cache=True, parallel=True)
def spring_accelerations(
    q, qd, inv_mass, gravity, adjacency_offsets, adjacency, rest, stiffness, damping, accel
):
    """accel = (sum of the spring-damper forces on the particle) / m + g [m/s^2], (V, 3).

    Each particle gathers its own springs (`spring_adjacency`): spring k of particle i joins it to
    adjacency[k] with rest length rest[k] [m], stiffness [N/m] and damping [N s/m]. Every spring
    is evaluated once from each end, so the particles run in parallel (in chunks of
    PARTICLE_CHUNK) without colours or atomics, in a fixed order, and the two ends get exactly
    opposite forces (`spring_force` is odd in the difference vectors).
    """
    n = q.shape[0]
    for chunk in prange((n + PARTICLE_CHUNK - 1) // PARTICLE_CHUNK):
        particle_accelerations(
            q,
            qd,
            inv_mass,
            gravity,
            adjacency_offsets,
            adjacency,
            rest,
            stiffness,
            damping,
            accel,
            chunk * PARTICLE_CHUNK,
            min(n, (chunk + 1) * PARTICLE_CHUNK),
        )


def spring_adjacency(particle_count: int, spring_sets) -> tuple[np.ndarray, ...]:
    """Per-particle spring lists for `spring_accelerations`.

    spring_sets: (indices (S, 2), rest (S,), stiffness (S,), damping (S,)) tuples. Returns
    (offsets (V+1,) int64, other end (K,) uint32, rest, stiffness, damping (K,)) with K twice the
    number of springs; particle i's springs are offsets[i]:offsets[i+1], in input order.
    """
    ends, others, params = [], [], []
    for indices, rest, stiffness, damping in spring_sets:
        ends.append(np.concatenate([indices[:, 0], indices[:, 1]]))
        others.append(np.concatenate([indices[:, 1], indices[:, 0]]))
        params.append(np.stack([np.tile(rest, 2), np.tile(stiffness, 2), np.tile(damping, 2)], axis=1))
    end = np.concatenate(ends)
    order = np.argsort(end, kind="stable")
    offsets = np.searchsorted(end[order], np.arange(particle_count + 1)).astype(np.int64)
    values = np.concatenate(params)[order]
    dtype = spring_sets[0][1].dtype
    return (
        offsets,
        np.concatenate(others)[order].astype(np.uint32),
        np.ascontiguousarray(values[:, 0], dtype),
        np.ascontiguousarray(values[:, 1], dtype),
        np.ascontiguousarray(values[:, 2], dtype),
    )


@njit(cache=True)
def mass_spring_substep(
    q,
    qd,
    q_out,
    qd_out,
    normals,
    touched,
    accel,
    inv_mass,
    tri_indices,
    gravity,
    drag,
    thickness,
    adjacency_offsets,
    adjacency,
    adjacency_rest,
    adjacency_stiffness,
    adjacency_damping,
    colliders,
    contact_particle,
    contact_collider,
    contact_count,
    self_collision,
    dt,
):
    """One semi-implicit Euler substep from (q, qd) to (q_out, qd_out)."""
    spring_accelerations(
        q,
        qd,
        inv_mass,
        gravity,
        adjacency_offsets,
        adjacency,
        adjacency_rest,
        adjacency_stiffness,
        adjacency_damping,
        accel,
    )
    if drag > 0.0:
        accumulate_vertex_normals(q, tri_indices, normals)
    integrate_and_predict(q, qd, accel, inv_mass, normals, drag, dt, q_out, qd_out)
    detect_contacts(
        colliders,
        q,
        q_out,
        thickness,
        contact_particle,
        contact_collider,
        contact_count,
    )
    touched[:] = 0
    lists_ok = solve_self_contacts(q, q_out, inv_mass, touched, self_collision)
    resolve_contacts(
        colliders,
        q,
        q_out,
        inv_mass,
        thickness,
        contact_particle,
        contact_collider,
        contact_count,
        touched,
    )
    if lists_ok:
        prevent_self_crossing(q, q_out, inv_mass, touched, self_collision)
    # The contact response is an impulse: the velocity of a moved particle is its displacement / dt.
    inv_dt = q.dtype.type(1.0 / dt)
    for i in range(q.shape[0]):
        if touched[i]:
            for k in range(3):
                qd_out[i, k] = (q_out[i, k] - q[i, k]) * inv_dt


def stable_time_step(model) -> float:
    """Largest stable semi-implicit Euler step [s] for the model's springs.

    Gershgorin's bound on the stiffness eigenvalues, omega^2 <= max_i 2 sum_j k_ij / m_i, and the
    stability limit of symplectic Euler with stiffness-proportional damping zeta = beta omega / 2:
    dt < (2 / omega) (sqrt(1 + zeta^2) - zeta).
    """
    n = model.particle_count
    row = np.zeros(n)
    for idx, k in (
        (model.spring_indices, model.spring_stiffness),
        (model.bend_spring_indices, model.bend_spring_stiffness),
    ):
        np.add.at(row, idx[:, 0], k)
        np.add.at(row, idx[:, 1], k)
    free = model.particle_inv_mass > 0
    if not free.any() or row[free].max() <= 0:
        return math.inf
    omega = math.sqrt(float(np.max(2.0 * row[free] * model.particle_inv_mass[free])))
    zeta = model.damping_time * omega / 2.0
    return 2.0 / omega * (math.sqrt(1.0 + zeta * zeta) - zeta)


class MassSpringSolver(Solver):
    """Structural, shear and bending springs with dampers; semi-implicit Euler."""

    name = "mass-spring"

    def __init__(self, model):
        super().__init__(model)
        self._accel = np.zeros((model.particle_count, 3), model.dtype)
        self._adjacency = spring_adjacency(
            model.particle_count,
            [
                (
                    model.spring_indices,
                    model.spring_rest_length,
                    model.spring_stiffness,
                    model.spring_damping,
                ),
                (
                    model.bend_spring_indices,
                    model.bend_spring_rest_length,
                    model.bend_spring_stiffness,
                    model.bend_spring_damping,
                ),
            ],
        )

    def default_substeps(self, model, frame_dt: float) -> int:
        dt = MASS_SPRING_STABILITY_SAFETY * stable_time_step(model)
        return max(1, math.ceil(frame_dt / dt - 1e-9)) if math.isfinite(dt) else 1

    def step(self, model, state_in, state_out, contacts, dt: float) -> None:
        mass_spring_substep(
            state_in.particle_q,
            state_in.particle_qd,
            state_out.particle_q,
            state_out.particle_qd,
            self._normals,
            self._touched,
            self._accel,
            model.particle_inv_mass,
            self._tri_indices,
            self._gravity,
            model.drag,
            model.thickness,
            *self._adjacency,
            contacts.colliders.arrays,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
            self.self_collision.arrays,
            dt,
        )
        if self.self_collision.needs_retry():  # the pair buffers were grown: run the substep again
            self.step(model, state_in, state_out, contacts, dt)
