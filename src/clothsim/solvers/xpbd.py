"""Extended position-based dynamics with small steps.

Macklin, Mueller & Chentanez 2016, "XPBD: position-based simulation of compliant constrained
dynamics"; Macklin, Storey, Lu, Terdiman, Chentanez, Jeschke & Mueller 2019, "Small steps in
physics simulation": many substeps of one constraint iteration each, which converges faster than
many iterations of one step and makes the stiffness independent of the iteration count.

A substep: predict -> detect contacts -> solve stretch -> solve bending -> self-contact ->
resolve contacts -> self-crossing failsafe -> update velocities (`clothsim.self_collision`).
Constraints are solved Gauss-Seidel, one colour at a time, each colour in parallel (no two
constraints of a colour share a particle), so the result is deterministic.
"""

from __future__ import annotations

import math

from numba import njit, prange

from clothsim.constraints import (
    EPSILON_LENGTH,
    dihedral_angle,
    dihedral_angle_gradient,
    dot3,
    wrap_angle,
    xpbd_delta_lambda,
)
from clothsim.contact import detect_contacts, resolve_contacts
from clothsim.self_collision import prevent_self_crossing, solve_self_contacts
from clothsim.solvers.base import Solver
from clothsim.solvers.common import (
    integrate_velocity,
    predict_positions,
    velocities_from_positions,
    vertex_normals,
)

__all__ = ["XPBDSolver", "XPBD_SUBSTEP_RATE"]

XPBD_SUBSTEP_RATE = 600.0
"""Default substeps per simulated second [1/s] (20 per frame at 30 fps). Measured on the lecture's
scene at 64x64 (cotton): mean spring strain 0.7 %, 99th percentile 9 %, at the sphere's top where
friction holds the cloth; more substeps lower it (40 per frame: 99th percentile 4 %)."""


@njit(cache=True, parallel=True)
def solve_distance_constraints(q, q_prev, inv_mass, indices, rest, stiffness, damping_time, offsets, dt):
    """One Gauss-Seidel pass over distance constraints C = |x_j - x_i| - rest, compliance 1/k."""
    gamma = damping_time / dt  # alpha~ beta~ / dt with beta = damping_time * k
    for color in range(offsets.shape[0] - 1):
        for s in prange(offsets[color], offsets[color + 1]):
            i, j = indices[s, 0], indices[s, 1]
            wi, wj = inv_mass[i], inv_mass[j]
            w = wi + wj
            k = stiffness[s]
            if w == 0.0 or k <= 0.0:
                continue
            dx, dy, dz = q[j, 0] - q[i, 0], q[j, 1] - q[i, 1], q[j, 2] - q[i, 2]
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            if length < EPSILON_LENGTH:
                continue
            nx, ny, nz = dx / length, dy / length, dz / length
            c_dot_dt = (
                nx * ((q[j, 0] - q_prev[j, 0]) - (q[i, 0] - q_prev[i, 0]))
                + ny * ((q[j, 1] - q_prev[j, 1]) - (q[i, 1] - q_prev[i, 1]))
                + nz * ((q[j, 2] - q_prev[j, 2]) - (q[i, 2] - q_prev[i, 2]))
            )
            dl = xpbd_delta_lambda(length - rest[s], w, 1.0 / (k * dt * dt), gamma, c_dot_dt)
            q[i, 0] -= wi * dl * nx
            q[i, 1] -= wi * dl * ny
            q[i, 2] -= wi * dl * nz
            q[j, 0] += wj * dl * nx
            q[j, 1] += wj * dl * ny
            q[j, 2] += wj * dl * nz


@njit(cache=True, parallel=True)
def solve_bending_constraints(q, q_prev, inv_mass, indices, rest_angle, stiffness, damping_time, offsets, dt):
    """One Gauss-Seidel pass over dihedral constraints C = theta - theta0, compliance 1/k."""
    gamma = damping_time / dt
    for color in range(offsets.shape[0] - 1):
        for e in prange(offsets[color], offsets[color + 1]):
            k = stiffness[e]
            if k <= 0.0:
                continue
            i0, i1, i2, i3 = indices[e, 0], indices[e, 1], indices[e, 2], indices[e, 3]
            w0, w1, w2, w3 = inv_mass[i0], inv_mass[i1], inv_mass[i2], inv_mass[i3]
            if w0 + w1 + w2 + w3 == 0.0:
                continue
            x0 = (q[i0, 0], q[i0, 1], q[i0, 2])
            x1 = (q[i1, 0], q[i1, 1], q[i1, 2])
            x2 = (q[i2, 0], q[i2, 1], q[i2, 2])
            x3 = (q[i3, 0], q[i3, 1], q[i3, 2])
            ok, g0, g1, g2, g3 = dihedral_angle_gradient(x0, x1, x2, x3)
            if not ok:
                continue
            c = wrap_angle(dihedral_angle(x0, x1, x2, x3) - rest_angle[e])
            gwg = w0 * dot3(g0, g0) + w1 * dot3(g1, g1) + w2 * dot3(g2, g2) + w3 * dot3(g3, g3)
            if gwg < EPSILON_LENGTH:
                continue
            c_dot_dt = (
                dot3(g0, (x0[0] - q_prev[i0, 0], x0[1] - q_prev[i0, 1], x0[2] - q_prev[i0, 2]))
                + dot3(g1, (x1[0] - q_prev[i1, 0], x1[1] - q_prev[i1, 1], x1[2] - q_prev[i1, 2]))
                + dot3(g2, (x2[0] - q_prev[i2, 0], x2[1] - q_prev[i2, 1], x2[2] - q_prev[i2, 2]))
                + dot3(g3, (x3[0] - q_prev[i3, 0], x3[1] - q_prev[i3, 1], x3[2] - q_prev[i3, 2]))
            )
            dl = xpbd_delta_lambda(c, gwg, 1.0 / (k * dt * dt), gamma, c_dot_dt)
            for d in range(3):
                q[i0, d] += w0 * g0[d] * dl
                q[i1, d] += w1 * g1[d] * dl
                q[i2, d] += w2 * g2[d] * dl
                q[i3, d] += w3 * g3[d] * dl


@njit(cache=True)
def xpbd_substep(
    q,
    qd,
    q_out,
    qd_out,
    normals,
    touched,
    inv_mass,
    tri_indices,
    gravity,
    drag,
    damping_time,
    thickness,
    spring_indices,
    spring_rest,
    spring_stiffness,
    spring_offsets,
    bend_indices,
    bend_rest,
    bend_stiffness,
    bend_offsets,
    colliders,
    contact_particle,
    contact_collider,
    contact_count,
    self_collision,
    dt,
):
    """One XPBD substep from (q, qd) to (q_out, qd_out)."""
    if drag > 0.0:
        vertex_normals(q, tri_indices, normals)
    integrate_velocity(qd, gravity, inv_mass, normals, drag, dt, qd_out)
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
    solve_distance_constraints(
        q_out,
        q,
        inv_mass,
        spring_indices,
        spring_rest,
        spring_stiffness,
        damping_time,
        spring_offsets,
        dt,
    )
    solve_bending_constraints(
        q_out, q, inv_mass, bend_indices, bend_rest, bend_stiffness, damping_time, bend_offsets, dt
    )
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
    velocities_from_positions(q, q_out, inv_mass, dt, qd_out)


class XPBDSolver(Solver):
    """XPBD with small steps: stretch/shear distance constraints and dihedral bending."""

    name = "xpbd"

    def default_substeps(self, model, frame_dt: float) -> int:
        return max(1, math.ceil(XPBD_SUBSTEP_RATE * frame_dt - 1e-9))

    def step(self, model, state_in, state_out, contacts, dt: float) -> None:
        xpbd_substep(
            state_in.particle_q,
            state_in.particle_qd,
            state_out.particle_q,
            state_out.particle_qd,
            self._normals,
            self._touched,
            model.particle_inv_mass,
            model.tri_indices,
            self._gravity,
            model.drag,
            model.damping_time,
            model.thickness,
            model.spring_indices,
            model.spring_rest_length,
            model.spring_stiffness,
            model.spring_color_offsets,
            model.bend_indices,
            model.bend_rest_angle,
            model.bend_stiffness,
            model.bend_color_offsets,
            contacts.colliders.arrays,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
            self.self_collision.arrays,
            dt,
        )
        if self.self_collision.needs_retry():  # the pair buffers were grown: run the substep again
            self.step(model, state_in, state_out, contacts, dt)
