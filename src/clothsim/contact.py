"""Contact between cloth particles and colliders: detection, then response.

Detection (`detect_contacts`) lists the particle-collider pairs whose predicted position is within
reach of the surface. Response (`resolve_contacts`) runs after the solver's constraint or force
stage: it re-evaluates the signed distance at the final position, projects the particle onto the
surface offset by the cloth's thickness (the lecture's projection, generalised to any signed
distance) and applies Coulomb friction in position form (Macklin et al. 2014, "Unified particle
physics for real-time applications", section 6.1): the tangential displacement relative to the
collider's surface is removed entirely while it is below mu times the normal correction (static
friction), and shortened by mu times the normal correction otherwise (kinetic friction). Because
the normal correction of a substep is the normal velocity change times dt, this is exactly
Coulomb's law on the velocity: |dv_t| <= mu |dv_n|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from clothsim.colliders import ColliderSet, collider_signed_distance, collider_surface_velocity

__all__ = ["Contacts", "detect_contacts", "resolve_contacts", "CONTACT_MARGIN_FACTOR"]

CONTACT_MARGIN_FACTOR = 2.0
"""Detection reach, in multiples of (thickness + distance moved this substep): a pair is listed when
the predicted position is closer than this to the offset surface, so that constraint corrections
made after detection cannot carry a particle into a collider unnoticed."""


@dataclass
class Contacts:
    """Particle-collider contact candidates of one substep (filled by `detect_contacts`).

    Attributes:
        colliders: the colliders the contacts refer to.
        contact_particle: particle index of each contact, shape (capacity,), int32.
        contact_collider: collider index of each contact, shape (capacity,), int32.
        contact_count: number of valid entries, shape (1,), int64 (an array so kernels can set it).
    """

    colliders: ColliderSet
    contact_particle: np.ndarray
    contact_collider: np.ndarray
    contact_count: np.ndarray

    @classmethod
    def allocate(cls, colliders: ColliderSet, particle_count: int) -> Contacts:
        capacity = max(1, particle_count * colliders.collider_count)
        return cls(
            colliders,
            np.zeros(capacity, np.int32),
            np.zeros(capacity, np.int32),
            np.zeros(1, np.int64),
        )


@njit(cache=True)
def detect_contacts(
    collider_kind,
    collider_params,
    q,
    q_pred,
    thickness,
    contact_particle,
    contact_collider,
    contact_count,
):
    """List every (particle, collider) pair with d(q_pred) < thickness + margin.

    q, q_pred: positions at the start of the substep and predicted [m], (V, 3).
    """
    count = 0
    for i in range(q.shape[0]):
        dx = q_pred[i, 0] - q[i, 0]
        dy = q_pred[i, 1] - q[i, 1]
        dz = q_pred[i, 2] - q[i, 2]
        reach = thickness + CONTACT_MARGIN_FACTOR * (thickness + math.sqrt(dx * dx + dy * dy + dz * dz))
        for c in range(collider_kind.shape[0]):
            d, _, _, _ = collider_signed_distance(
                collider_kind[c], collider_params[c], q_pred[i, 0], q_pred[i, 1], q_pred[i, 2]
            )
            if d < reach:
                contact_particle[count] = i
                contact_collider[count] = c
                count += 1
    contact_count[0] = count


@njit(cache=True)
def resolve_contacts(
    collider_kind,
    collider_params,
    collider_friction,
    collider_velocity,
    collider_angular_velocity,
    q_prev,
    q,
    inv_mass,
    thickness,
    dt,
    contact_particle,
    contact_collider,
    contact_count,
    touched,
):
    """Project contacting particles out of the colliders and apply friction; in place on q.

    q_prev: positions at the start of the substep [m]; q: positions after the solver [m].
    touched (V,) uint8 is set to 1 for every particle that was moved (the mass-spring solver
    recomputes those particles' velocities from their positions).
    """
    for k in range(contact_count[0]):
        i = contact_particle[k]
        if inv_mass[i] == 0.0:
            continue
        c = contact_collider[k]
        kind = collider_kind[c]
        p = collider_params[c]
        d, n0, n1, n2 = collider_signed_distance(kind, p, q[i, 0], q[i, 1], q[i, 2])
        depth = thickness - d
        if depth <= 0.0:
            continue
        touched[i] = 1
        q[i, 0] += depth * n0
        q[i, 1] += depth * n1
        q[i, 2] += depth * n2
        # Coulomb friction on the displacement relative to the surface over this substep.
        vs0, vs1, vs2 = collider_surface_velocity(
            p, collider_velocity[c], collider_angular_velocity[c], q[i, 0], q[i, 1], q[i, 2]
        )
        r0 = q[i, 0] - q_prev[i, 0] - vs0 * dt
        r1 = q[i, 1] - q_prev[i, 1] - vs1 * dt
        r2 = q[i, 2] - q_prev[i, 2] - vs2 * dt
        rn = r0 * n0 + r1 * n1 + r2 * n2
        t0, t1, t2 = r0 - rn * n0, r1 - rn * n1, r2 - rn * n2
        slip = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        limit = collider_friction[c] * depth
        scale = 1.0 if slip <= limit else limit / slip
        q[i, 0] -= scale * t0
        q[i, 1] -= scale * t1
        q[i, 2] -= scale * t2
        # On a curved surface the tangential move can end slightly inside; push out along the
        # normal only, so no particle ends the substep inside.
        d, n0, n1, n2 = collider_signed_distance(kind, p, q[i, 0], q[i, 1], q[i, 2])
        if d < thickness:
            q[i, 0] += (thickness - d) * n0
            q[i, 1] += (thickness - d) * n1
            q[i, 2] += (thickness - d) * n2
