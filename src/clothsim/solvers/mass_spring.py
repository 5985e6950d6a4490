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

from clothsim.constraints import EPSILON_LENGTH
from clothsim.contact import detect_contacts, resolve_contacts
from clothsim.self_collision import prevent_self_crossing, solve_self_contacts
from clothsim.solvers.base import Solver
from clothsim.solvers.common import integrate_velocity, predict_positions, vertex_normals

__all__ = ["MassSpringSolver", "MASS_SPRING_STABILITY_SAFETY"]

MASS_SPRING_STABILITY_SAFETY = 0.8
"""Fraction of the explicit stability limit used by the default substep (1 = on the limit)."""


@njit(cache=True, parallel=True)
def accumulate_spring_forces(q, qd, indices, rest, stiffness, damping, offsets, force):
    """Add the spring-damper forces [N] of every spring to force (V, 3), one colour at a time."""
    for color in range(offsets.shape[0] - 1):
        for s in prange(offsets[color], offsets[color + 1]):
            i, j = indices[s, 0], indices[s, 1]
            dx, dy, dz = q[j, 0] - q[i, 0], q[j, 1] - q[i, 1], q[j, 2] - q[i, 2]
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            if length < EPSILON_LENGTH:
                continue
            nx, ny, nz = dx / length, dy / length, dz / length
            closing = nx * (qd[j, 0] - qd[i, 0]) + ny * (qd[j, 1] - qd[i, 1]) + nz * (qd[j, 2] - qd[i, 2])
            f = stiffness[s] * (length - rest[s]) + damping[s] * closing
            force[i, 0] += f * nx
            force[i, 1] += f * ny
            force[i, 2] += f * nz
            force[j, 0] -= f * nx
            force[j, 1] -= f * ny
            force[j, 2] -= f * nz


@njit(cache=True, parallel=True)
def forces_to_accelerations(force, inv_mass, gravity, accel):
    """accel = force / m + g [m/s^2]."""
    for i in prange(force.shape[0]):
        for k in range(3):
            accel[i, k] = force[i, k] * inv_mass[i] + gravity[0, k]


@njit(cache=True)
def mass_spring_substep(
    q,
    qd,
    q_out,
    qd_out,
    normals,
    touched,
    force,
    accel,
    inv_mass,
    tri_indices,
    gravity,
    drag,
    thickness,
    spring_indices,
    spring_rest,
    spring_stiffness,
    spring_damping,
    spring_offsets,
    bend_indices,
    bend_rest,
    bend_stiffness,
    bend_damping,
    bend_offsets,
    colliders,
    contact_particle,
    contact_collider,
    contact_count,
    self_collision,
    dt,
):
    """One semi-implicit Euler substep from (q, qd) to (q_out, qd_out)."""
    force[:] = 0.0
    accumulate_spring_forces(
        q, qd, spring_indices, spring_rest, spring_stiffness, spring_damping, spring_offsets, force
    )
    accumulate_spring_forces(
        q, qd, bend_indices, bend_rest, bend_stiffness, bend_damping, bend_offsets, force
    )
    forces_to_accelerations(force, inv_mass, gravity, accel)
    if drag > 0.0:
        vertex_normals(q, tri_indices, normals)
    integrate_velocity(qd, accel, inv_mass, normals, drag, dt, qd_out)
    predict_positions(q, qd_out, dt, q_out)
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
    for i in range(q.shape[0]):
        if touched[i]:
            for k in range(3):
                qd_out[i, k] = (q_out[i, k] - q[i, k]) / dt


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
        self._force = np.zeros((model.particle_count, 3), model.dtype)
        self._accel = np.zeros((model.particle_count, 3), model.dtype)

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
            self._force,
            self._accel,
            model.particle_inv_mass,
            model.tri_indices,
            self._gravity,
            model.drag,
            model.thickness,
            model.spring_indices,
            model.spring_rest_length,
            model.spring_stiffness,
            model.spring_damping,
            model.spring_color_offsets,
            model.bend_spring_indices,
            model.bend_spring_rest_length,
            model.bend_spring_stiffness,
            model.bend_spring_damping,
            model.bend_spring_color_offsets,
            contacts.colliders.arrays,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
            self.self_collision.arrays,
            dt,
        )
        if self.self_collision.needs_retry():  # the pair buffers were grown: run the substep again
            self.step(model, state_in, state_out, contacts, dt)
