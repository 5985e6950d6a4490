"""Contact between cloth particles and colliders: detection, then response, continuous in time.

Everything happens in the collider's frame, where a moving collider is at rest: a particle's
motion over a substep relative to the collider is the straight path from its start position
(mapped with the collider's pose at the substep's start) to its end position (mapped with the pose
at the end). A collider moving fast through a resting cloth is then the same problem as a cloth
moving fast onto a resting collider.

Detection (`detect_contacts`, after the prediction) lists the particle-collider pairs whose
relative path could come within reach of the surface: the signed distance is 1-Lipschitz, so a
path of length L ending at distance d stays farther than d - L from the surface all along, and a
pair is skipped only when d - L exceeds the reach by a margin (`CONTACT_MARGIN_FACTOR`) meant to
cover the constraint corrections made after detection. The guarantee does not rest on that
margin: a particle that the constraints carried farther than it could go unnoticed is checked
again at response (`UNLISTED_SAFE_MOVE`). Most particles of a cloth are far from every collider
and settled by the length of their path alone; against a collider whose pose the substep does not
change, that length is the same in world axes and needs no transform (`still_colliders`).

Response (`resolve_contacts`, after the solver's constraint or force stage) follows each listed
pair's final path. A path that provably stays clear of the surface itself (end distance minus
path length above a small tolerance: resting and sliding contact) is resolved at its end point
as the lecture does, by projecting onto the surface offset by the reach (cloth thickness +
collider thickness) along the signed distance's normal. Any other path is swept (`sweep`:
conservative advancement along the segment, Mirtich 1996, "Impulse-based dynamic simulation of
rigid body systems", ch. 4) to find where it first comes within reach of the surface and whether
it goes on into the shape or through a sheet; if it stayed outside, the end-point projection
applies. A path that crossed, with an end point on the far side or past the middle of a thin
shape where the nearest surface is the wrong one, is projected instead onto the plane that
touches the shape where the path entered: so a particle that hits a 1 mm plate or an open sheet
at 20 m/s ends on the side it came from. For a convex shape that plane bounds the whole shape,
so the projected particle is outside it.

Friction is Coulomb's law in position form (Macklin et al. 2014, "Unified particle physics for
real-time applications", section 6.1) on the displacement relative to the collider's surface
(the path in the collider frame, so a spinning or moving collider drags the cloth along): the
tangential displacement is removed entirely while it is below mu times the normal correction
(static friction) and shortened by mu times the normal correction otherwise (kinetic friction).
Because the normal correction of a substep is the normal velocity change times dt, this is
exactly Coulomb's law on the velocity: |dv_t| <= mu |dv_n|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from clothsim.colliders import (
    P_POSITION,
    P_POSITION_START,
    P_ROTATION,
    P_ROTATION_START,
    P_THICKNESS,
    STILL_BITS,
    ColliderSet,
    from_collider_frame,
    shape_distance,
    shape_within,
    still_colliders,
    to_collider_frame,
    world_path_length2,
)
from clothsim.mesh_collider import clear_hint, query_stack

__all__ = [
    "Contacts",
    "detect_contacts",
    "resolve_contacts",
    "resolve_contact",
    "sweep",
    "CONTACT_MARGIN_FACTOR",
    "SWEEP_TOLERANCE",
    "SWEEP_CROSSING",
    "SWEEP_MAX_STEPS",
    "UNLISTED_SAFE_MOVE",
]

CONTACT_MARGIN_FACTOR = 2.0
"""Detection reach, in multiples of (reach + length of the relative path this substep), beyond the
reach itself: a pair is listed when the predicted position is closer than this to the offset
surface, so that the constraint corrections made after detection rarely carry a particle in from
beyond it (those that do are caught at response, see UNLISTED_SAFE_MOVE)."""

SWEEP_TOLERANCE = 0.25
"""The sweep's first contact is the first point of the path closer than (1 + this) times the
reach to the surface: it only chooses the surface point and normal of entry, so it need not be
exact, and the tolerance bounds the number of steps along a path that grazes the surface."""

SWEEP_CROSSING = 0.01
"""A path that comes closer to the surface than this fraction of the reach counts as entering
the shape (or crossing a sheet)."""

SWEEP_MAX_STEPS = 64
"""Conservative advancement steps along one path; a path not decided by then counts as entering
at the last point reached (conservative: it is then held on the side it came from)."""

UNLISTED_SAFE_MOVE = 0.5 * (CONTACT_MARGIN_FACTOR - SWEEP_TOLERANCE)
"""A pair detection did not list needs no sweep when the particle's final path relative to the
collider is at most this many reaches long. Unlisted means d(b) >= (1 + F)(r + m) at the
predicted end b (F = CONTACT_MARGIN_FACTOR, reach r, predicted path length m); a final end b'
with path length L is within L + m of b, so the final path stays farther than
d(b) - (L + m) - L >= (1 + F) r - 2 L from the surface: out of the sweep's reach,
(1 + SWEEP_TOLERANCE) r, whenever L <= (F - SWEEP_TOLERANCE) r / 2."""

CHUNK_SIZE = 256
"""Particles per parallel work item."""


@dataclass
class Contacts:
    """Particle-collider contact candidates of one substep (filled by `detect_contacts`).

    Attributes:
        colliders: the colliders the contacts refer to.
        contact_particle: particle index of each contact, shape (capacity,), int32, ascending.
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
def sweep(colliders, c, a0, a1, a2, b0, b1, b2, reach, stack):
    """Continuous detection along the straight path a -> b (collider frame) against collider c.

    Conservative advancement: from a point at distance d > reach the path cannot come within
    reach before it has moved d - reach farther (the signed distance is 1-Lipschitz); after
    the first contact it cannot reach the surface itself before moving d.

    Returns (hit, crossed, s0, s1, s2, m0, m1, m2): hit when some point of the path comes within
    (1 + SWEEP_TOLERANCE) reach of the surface, with s the nearest surface point to the first
    such point and m the outward normal there; crossed when the path goes on to within
    SWEEP_CROSSING reach of the surface (into the shape, or through a sheet).
    """
    e0, e1, e2 = b0 - a0, b1 - a1, b2 - a2
    length = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    near = reach * (1.0 + SWEEP_TOLERANCE)
    touch = reach * SWEEP_CROSSING
    hit = False
    s0 = s1 = s2 = 0.0
    m0, m1, m2 = 0.0, 1.0, 0.0
    x0, x1, x2 = a0, a1, a2
    d, n0, n1, n2 = reach, 0.0, 1.0, 0.0
    u = 0.0
    for _ in range(SWEEP_MAX_STEPS):
        x0, x1, x2 = a0 + u * e0, a1 + u * e1, a2 + u * e2
        remaining = (1.0 - u) * length
        d, n0, n1, n2 = shape_distance(colliders, c, x0, x1, x2, near + remaining, stack)
        if not hit and d < near:
            hit = True
            s0, s1, s2 = x0 - d * n0, x1 - d * n1, x2 - d * n2
            m0, m1, m2 = n0, n1, n2
        if d <= touch:
            return True, True, s0, s1, s2, m0, m1, m2
        step = d if hit else d - reach
        if step >= remaining:
            return hit, False, s0, s1, s2, m0, m1, m2
        u += step / length
    if not hit:
        s0, s1, s2 = x0 - d * n0, x1 - d * n1, x2 - d * n2
        m0, m1, m2 = n0, n1, n2
    return True, True, s0, s1, s2, m0, m1, m2


@njit(cache=True, inline="always")
def resolve_contact(colliders, c, xp0, xp1, xp2, x0, x1, x2, reach, friction, stack):
    """Contact response of one particle against collider c (see the module docstring).

    xp: the particle's position at the start of the substep [m]; x: after the solver [m];
    reach: the distance to keep from the surface [m]; friction: Coulomb coefficient.
    Returns (moved, y0, y1, y2): the corrected position [m] (x itself when not moved).
    """
    clear_hint(stack)
    p = colliders.params
    a0, a1, a2 = to_collider_frame(p, c, P_POSITION_START, P_ROTATION_START, xp0, xp1, xp2)
    b0, b1, b2 = to_collider_frame(p, c, P_POSITION, P_ROTATION, x0, x1, x2)
    length = math.sqrt((b0 - a0) ** 2 + (b1 - a1) ** 2 + (b2 - a2) ** 2)
    d, n0, n1, n2 = shape_distance(colliders, c, b0, b1, b2, reach + length, stack)
    if d - length > reach * SWEEP_CROSSING:
        # The whole path stayed clear of the surface itself (1-Lipschitz): nothing crossed, so
        # the sweep would choose the end point's projection; skip it (resting contact).
        depth = reach - d
    else:
        hit, crossed, s0, s1, s2, m0, m1, m2 = sweep(colliders, c, a0, a1, a2, b0, b1, b2, reach, stack)
        if not hit:
            return False, x0, x1, x2
        if crossed and not (d < reach and n0 * m0 + n1 * m1 + n2 * m2 > 0.0):
            # Into or through the shape and the nearest surface is not the one it came
            # through: hold it on the plane touching the shape where it entered.
            n0, n1, n2 = m0, m1, m2
            depth = reach - ((b0 - s0) * m0 + (b1 - s1) * m1 + (b2 - s2) * m2)
        else:
            depth = reach - d
    if depth <= 0.0:
        return False, x0, x1, x2
    b0 += depth * n0
    b1 += depth * n1
    b2 += depth * n2
    # Coulomb friction on the displacement relative to the collider's surface.
    r0, r1, r2 = b0 - a0, b1 - a1, b2 - a2
    rn = r0 * n0 + r1 * n1 + r2 * n2
    t0, t1, t2 = r0 - rn * n0, r1 - rn * n1, r2 - rn * n2
    slip = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    limit = friction * depth
    scale = 1.0 if slip <= limit else limit / slip
    b0 -= scale * t0
    b1 -= scale * t1
    b2 -= scale * t2
    # On a curved or concave surface the tangential move can end inside again: push out along
    # the normal only (and never towards the other side), so no particle ends the substep inside.
    d, k0, k1, k2 = shape_distance(colliders, c, b0, b1, b2, reach, stack)
    if d < reach and k0 * n0 + k1 * n1 + k2 * n2 > 0.0:
        b0 += (reach - d) * k0
        b1 += (reach - d) * k1
        b2 += (reach - d) * k2
    y0, y1, y2 = from_collider_frame(p, c, P_POSITION, P_ROTATION, b0, b1, b2)
    return True, y0, y1, y2


@njit(cache=True, parallel=True)
def detect_contacts(colliders, q, q_pred, thickness, contact_particle, contact_collider, contact_count):
    """List every (particle, collider) pair whose relative path may come within reach.

    colliders: `ColliderArrays`; q, q_pred: positions at the start of the substep and predicted
    [m], (V, 3); thickness: the cloth's collision thickness [m]. Fills contact_particle,
    contact_collider (sorted by particle) and contact_count. contact_collider (capacity V times
    the colliders, `Contacts.allocate`) first holds a flag per pair, which the compaction then
    overwrites from the front, each entry after its flag was read: no scratch is allocated.
    """
    n = q.shape[0]
    count_c = colliders.kind.shape[0]
    flags = contact_collider
    still = still_colliders(colliders.params)
    for chunk in prange((n + CHUNK_SIZE - 1) // CHUNK_SIZE):
        stack = query_stack()
        for i in range(chunk * CHUNK_SIZE, min(n, (chunk + 1) * CHUNK_SIZE)):
            world_move = -1.0
            for c in range(count_c):
                p = colliders.params
                reach = thickness + p[c, P_THICKNESS]
                b0, b1, b2 = to_collider_frame(
                    p, c, P_POSITION, P_ROTATION, q_pred[i, 0], q_pred[i, 1], q_pred[i, 2]
                )
                if (still >> c) & 1:
                    if world_move < 0.0:
                        world_move = math.sqrt(world_path_length2(q, q_pred, i))
                    move = world_move
                else:
                    a0, a1, a2 = to_collider_frame(
                        p, c, P_POSITION_START, P_ROTATION_START, q[i, 0], q[i, 1], q[i, 2]
                    )
                    move = math.sqrt((b0 - a0) ** 2 + (b1 - a1) ** 2 + (b2 - a2) ** 2)
                limit = reach + move + CONTACT_MARGIN_FACTOR * (reach + move)
                flags[i * count_c + c] = shape_within(colliders, c, b0, b1, b2, limit, stack)
    count = 0
    for k in range(n * count_c):
        if flags[k]:  # read before row count <= k is written
            contact_particle[count] = k // count_c
            contact_collider[count] = k % count_c
            count += 1
    contact_count[0] = count


@njit(cache=True, inline="always")
def _resolve_particle(colliders, i, q_prev, q, thickness, contact_collider, k0, k1, still, stack):
    """Resolve particle i against every collider, one after the other; contact_collider[k0:k1]
    are the colliders detection listed for it (ascending); still: `still_colliders`. A particle
    that two or more colliders moved gets a second, frictionless pass (see `resolve_contacts`).
    Returns how many colliders moved it in the first pass."""
    first_pass = 0
    for sweep_pass in range(2):
        moved_count = 0
        k = k0
        world_move2 = -1.0
        for c in range(colliders.kind.shape[0]):
            listed = k < k1 and contact_collider[k] == c
            if listed:
                k += 1
            p = colliders.params
            reach = thickness + p[c, P_THICKNESS]
            if not listed:
                if (still >> c) & 1:
                    # The path is as long as in world axes: most particles stop here, untransformed.
                    if world_move2 < 0.0:
                        world_move2 = world_path_length2(q_prev, q, i)
                    if world_move2 <= (UNLISTED_SAFE_MOVE * reach) ** 2:
                        continue
                a0, a1, a2 = to_collider_frame(
                    p, c, P_POSITION_START, P_ROTATION_START, q_prev[i, 0], q_prev[i, 1], q_prev[i, 2]
                )
                b0, b1, b2 = to_collider_frame(p, c, P_POSITION, P_ROTATION, q[i, 0], q[i, 1], q[i, 2])
                move = math.sqrt((b0 - a0) ** 2 + (b1 - a1) ** 2 + (b2 - a2) ** 2)
                if move <= UNLISTED_SAFE_MOVE * reach:
                    continue
                if not shape_within(colliders, c, b0, b1, b2, reach * (1.0 + SWEEP_TOLERANCE) + move, stack):
                    continue
            moved, y0, y1, y2 = resolve_contact(
                colliders,
                c,
                q_prev[i, 0],
                q_prev[i, 1],
                q_prev[i, 2],
                q[i, 0],
                q[i, 1],
                q[i, 2],
                reach,
                colliders.friction[c] if sweep_pass == 0 else 0.0,
                stack,
            )
            if moved:
                q[i, 0] = y0
                q[i, 1] = y1
                q[i, 2] = y2
                moved_count += 1
        if sweep_pass == 0:
            first_pass = moved_count
            if moved_count < 2:
                break
    return first_pass


@njit(cache=True, parallel=True)
def resolve_contacts(
    colliders,
    q_prev,
    q,
    inv_mass,
    thickness,
    contact_particle,
    contact_collider,
    contact_count,
    touched,
):
    """Move contacting particles out of the colliders and apply friction; in place on q.

    q_prev: positions at the start of the substep [m]; q: positions after the solver [m].
    touched (V,) uint8 is set to 1 for every particle that was moved (the mass-spring solver
    recomputes those particles' velocities from their positions).

    Every pair that detection listed is swept. A pair it did not list is swept too when the
    particle's final relative path is longer than UNLISTED_SAFE_MOVE times the reach, which
    only happens when the constraints dragged it far after detection: so no particle escapes
    contact, however large the solver's corrections. A particle's contacts are resolved one
    collider after the other by one thread, so the result is deterministic; a particle that
    two or more colliders moved (a corner: cloth pressed by a moving box onto the floor) gets a
    second, frictionless pass, because friction along one collider's surface can carry it into
    another.
    """
    n = q.shape[0]
    count = contact_count[0]
    listed_particles = contact_particle[:count]
    count_c = colliders.kind.shape[0]
    still = still_colliders(colliders.params)
    # Most particles are far from every collider and listed for none: when every collider is
    # still, a path shorter than UNLISTED_SAFE_MOVE times the smallest reach settles that at once.
    all_still = count_c <= STILL_BITS and still == (1 << count_c) - 1
    safe_move = np.inf
    for c in range(count_c):
        safe_move = min(safe_move, UNLISTED_SAFE_MOVE * (thickness + colliders.params[c, P_THICKNESS]))
    for chunk in prange((n + CHUNK_SIZE - 1) // CHUNK_SIZE):
        i0 = chunk * CHUNK_SIZE
        k = np.searchsorted(listed_particles, i0)
        stack = query_stack()
        for i in range(i0, min(n, i0 + CHUNK_SIZE)):
            k_end = k
            while k_end < count and contact_particle[k_end] == i:
                k_end += 1
            far = k_end == k and all_still and world_path_length2(q_prev, q, i) <= safe_move * safe_move
            if inv_mass[i] != 0.0 and not far:
                moved = _resolve_particle(
                    colliders, i, q_prev, q, thickness, contact_collider, k, k_end, still, stack
                )
                if moved:
                    touched[i] = 1
            k = k_end
