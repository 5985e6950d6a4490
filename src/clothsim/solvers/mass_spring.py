"""Mass-spring cloth with semi-implicit (symplectic) Euler: the classic model.

Provot 1995, "Deformation constraints in a mass-spring model to describe rigid cloth behavior":
structural, shear and bending springs, each a linear spring with a damper along its axis,
    f_ij = (k (|x_j - x_i| - L) + c (v_j - v_i) . n) n,   n = (x_j - x_i) / |x_j - x_i|,
integrated as v' = v + dt f / m, x' = x + dt v'. Explicit, so the substep must resolve the
stiffest spring: `default_substeps` picks it from a bound on the highest eigenfrequency.

A substep: forces -> integrate velocities -> predict positions -> detect contacts -> self-contact ->
resolve contacts -> self-crossing failsafe (`clothsim.self_collision`) -> velocities of the
particles that contact moved.

The force stage runs without colours or atomics, and its result does not depend on the thread
count. Two layouts of the same springs:

- a grid cloth (`grid_stencil`): six spring directions (di, dj) (stretch x and z, both shear
  diagonals, bend x and z), each a (V,) row of rest length, stiffness and damping, zero where a
  particle has no spring that way. The other end of direction s is particle i + offset[s], so the
  loop over a chunk of particles reads positions with unit stride and compiles to SIMD (AVX-512
  on the benchmark machine, ~4x the scalar gather). Each spring is evaluated once, into a row of
  forces that both ends then add with opposite signs (`_stencil_chunk`).
- any other cloth (`spring_adjacency`): a CSR list of each particle's springs (indices, rest
  length, stiffness, damping), a scalar gather that evaluates every spring from each end.

On the grid the forces and the integration run fused, chunk by chunk (`STENCIL_CHUNK`
particles, whose forces and force sums stay in small scratch rows in cache), in one parallel
launch per substep; a cloth of one chunk runs serially (a launch costs more than its work).
Nothing is allocated per substep, and a substep without colliders or self-collision skips those
stages.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import get_thread_id, njit, prange, uint64

from clothsim.constraints import EPSILON_LENGTH, spring_force
from clothsim.contact import detect_contacts
from clothsim.model import GRID_DIRECTIONS, grid_rows
from clothsim.solvers.base import Solver
from clothsim.solvers.common import (
    FUSED_MULTIPLY_ADD,
    SUBSTEP_STAGES,
    accumulate_vertex_normals,
    drag_normal_velocity,
    integrate_and_predict,
    resolve_all_contacts,
)

__all__ = [
    "MassSpringSolver",
    "MASS_SPRING_STABILITY_SAFETY",
    "GRID_DIRECTIONS",
    "grid_stencil",
    "spring_adjacency",
]

MASS_SPRING_STABILITY_SAFETY = 0.8
"""Fraction of the explicit stability limit used by the default substep (1 = on the limit)."""

PARTICLE_CHUNK = 256
"""Particles per parallel work item of the force stage (adjacency layout)."""

STENCIL_CHUNK = 8192
"""Particles per work item of the grid stencil. Its forces and force sums (6 rows of float32,
~200 KiB with the reach below it) stay in L2. A chunk evaluates the springs that reach into it
from below again (up to two grid rows per direction, `_stencil_chunk`), so larger chunks waste
less: at 512 x 512, two threads, 8192 took 0.88x the time of 4096 and 16384 about the same as
8192 (measured, noisy); at 128 x 128, 16384 would leave one chunk and one thread."""

STENCIL_PARALLEL_CHUNKS = 2
"""Fewest stencil chunks for which the grid solver tries parallel substeps at all
(`clothsim.solvers.launch.LaunchChooser`): a cloth of one chunk (up to 90 x 90) has no work to
split between threads, and its substep, some tens of microseconds on one core, would only pay for
the launch (on a loaded machine, the wait for the second thread)."""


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


def grid_stencil(model) -> tuple[np.ndarray, ...] | None:
    """The model's springs in the grid-stencil layout, or None when they are not a grid's.

    Returns (offsets (6,) uint64, rest, stiffness, damping (6, V) in the model's dtype): the
    spring of direction s = GRID_DIRECTIONS[s] from particle p goes to p + offsets[s], with the
    parameters [s, p]; zero stiffness and damping where p has no spring that way (borders). None
    for a mesh cloth, or when a spring does not join grid neighbours of one of the six directions,
    or two springs share a direction and particle (then `spring_adjacency` is used;
    `clothsim.model.grid_rows`).
    """
    if model.grid_shape is None:
        return None
    return grid_rows(
        model.grid_shape,
        np.concatenate([model.spring_indices, model.bend_spring_indices]),
        [
            np.concatenate([model.spring_rest_length, model.bend_spring_rest_length]),
            np.concatenate([model.spring_stiffness, model.bend_spring_stiffness]),
            np.concatenate([model.spring_damping, model.bend_spring_damping]),
        ],
        len(GRID_DIRECTIONS),
        model.dtype,
    )


def allocate_stencil_scratch(particle_count: int, offsets: np.ndarray, dtype) -> np.ndarray:
    """The scratch of `stencil_forces_and_predict` for a grid of particle_count particles with the
    stencil's offsets: a slot of 6 rows per Numba thread (get_thread_id() < get_num_threads() <=
    NUMBA_NUM_THREADS), each as wide as a chunk and the springs that reach into it from below."""
    reach = max((int(o) for o in offsets if o < particle_count), default=0)
    width = min(particle_count, STENCIL_CHUNK) + reach
    return np.zeros((numba.config.NUMBA_NUM_THREADS, 6, width), dtype)


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD, inline="always")
def _direction_forces(qf, qdf, rest, stiffness, damping, forces, first, count, offset):
    """The forces of the springs from particles first:first + count along one direction
    (`spring_force`, Provot 1995: f d with f = (k (L - rest) L + c d . (v_j - v_i)) / L^2,
    d = x_j - x_i, x_j the particle i + offset, parameters row[i]): the force on particle i goes
    to column i - first of forces (rows x, y, z).

    qf, qdf: positions and velocities flattened to (3 V,). Unit strides, unsigned indices (no
    wraparound checks) and three rows written: the loop compiles to SIMD.
    """
    fx, fy, fz = forces
    zero = qf.dtype.type(0.0)
    tiny = qf.dtype.type(EPSILON_LENGTH * EPSILON_LENGTH)
    one, two, three = uint64(1), uint64(2), uint64(3)
    for t in range(count):
        i = first + t
        a, b = three * i, three * (i + offset)
        dx = qf[b] - qf[a]
        dy = qf[b + one] - qf[a + one]
        dz = qf[b + two] - qf[a + two]
        ux = qdf[b] - qdf[a]
        uy = qdf[b + one] - qdf[a + one]
        uz = qdf[b + two] - qdf[a + two]
        length2 = dx * dx + dy * dy + dz * dz
        length = math.sqrt(length2)
        f = (
            stiffness[i] * (length - rest[i]) * length + damping[i] * (dx * ux + dy * uy + dz * uz)
        ) / length2
        f = f if length2 >= tiny else zero  # coincident ends: no direction, no force
        fx[t] = f * dx
        fy[t] = f * dy
        fz[t] = f * dz


@njit(cache=True, error_model="numpy", inline="always")
def _add_forces(sums, forces, first, count, own, below, terms):
    """sums[first + t] = (sums[first + t] + forces[own + t]) - forces[below + t] for t < count, in
    each of the three rows; terms = 1 leaves out the second term, terms = 2 the first, 3 takes
    both. One loop per row, which compiles to SIMD. Both terms in one pass read and write the
    sums once instead of twice, in the same order of operations (the same bits): measured,
    alternated in one process, the whole chunk 0.88x the time of two passes at 512 x 512 (one
    and two threads) and 0.92x at 256 x 256."""
    for k in range(3):
        total, part = sums[k], forces[k]
        if terms == 3:
            for t in range(count):
                total[first + t] = (total[first + t] + part[own + t]) - part[below + t]
        elif terms == 1:
            for t in range(count):
                total[first + t] += part[own + t]
        else:
            for t in range(count):
                total[first + t] -= part[below + t]


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD)
def _stencil_chunk(
    q,
    qd,
    inv_mass,
    gravity,
    normals,
    drag,
    dt,
    offsets,
    rest,
    stiffness,
    damping,
    scratch,
    start,
    end,
    q_out,
    qd_out,
):
    """Forces and semi-implicit Euler for particles start:end (one chunk): the grid layout of
    `spring_accelerations` followed by `integrate_and_predict` (the same forces, summed in
    another order).

    Each direction's springs are evaluated once, from their lower end i (`_direction_forces`),
    for i from offset below the chunk to its end; particle i then adds the force of its spring to
    i + offset and subtracts that of the spring from i - offset (the force is odd in the
    difference vectors, so this is exactly what i would compute for it). A spring whose lower
    end lies in the chunk below is evaluated in both chunks, a few per cent more work, so the
    chunks share nothing and a particle's sum depends neither on where the chunks begin nor on
    the thread. Against
    evaluating every spring from both ends this halves the square roots and divisions, which
    bound the loop while the data is in cache (measured, the kernel alone, alternated in one
    process: 1.25x faster at 128 x 128, 1.17x at 256 x 256, 1.1x at 512 x 512 on two threads,
    where the memory traffic bounds it).

    The Euler step at the end (`_euler_rows`) repeats `integrate_and_predict`'s arithmetic on the
    chunk's sums.

    scratch (6, W), W >= end - start + the largest offset below V: one direction's forces
    (rows 0-2) and the chunk's force sums (rows 3-5).
    """
    n = uint64(q.shape[0])
    first, last = uint64(start), uint64(end)
    qf = q.reshape(q.size)
    qdf = qd.reshape(qd.size)
    forces = (scratch[0], scratch[1], scratch[2])
    sums = (scratch[3], scratch[4], scratch[5])
    zero = q.dtype.type(0.0)
    for k in range(3, 6):
        for t in range(last - first):
            scratch[k, t] = zero
    for s in range(offsets.shape[0]):
        o = offsets[s]
        if o >= n:
            continue
        low = first - min(first, o)  # the lowest lower end of a spring into the chunk
        top = max(min(last, n - o), low)  # lower ends up to the chunk's end, with i + o < n
        _direction_forces(qf, qdf, rest[s], stiffness[s], damping[s], forces, low, top - low, o)
        # In the chunk's columns c = i - first: particle i adds its own spring (to i + o) for
        # c < own_end and subtracts the spring from i - o for c >= below_start (i >= o); the
        # spring from j is column j - low of forces.
        own_end = max(top, first) - first
        below_start = max(first, o) - first
        size = last - first
        shift = first - low
        if own_end > below_start:  # both (own_end <= size)
            both = own_end - below_start
            _add_forces(sums, forces, below_start, both, shift + below_start, shift + below_start - o, 3)
        if min(own_end, below_start) > 0:  # own springs only
            _add_forces(sums, forces, uint64(0), min(own_end, below_start), shift, shift, 1)
        after = max(own_end, below_start)
        if size > after:  # springs from below only
            _add_forces(sums, forces, after, size - after, shift, shift + after - o, 2)
    real = q.dtype.type
    keep = real(1.0 - math.exp(-drag * dt))
    nf = normals.reshape(normals.size)
    q_outf, qd_outf = q_out.reshape(q_out.size), qd_out.reshape(qd_out.size)
    if drag > 0.0:
        _euler_rows(qf, qdf, inv_mass, gravity, nf, keep, real(dt), sums, first, last, True, q_outf, qd_outf)
    else:
        _euler_rows(qf, qdf, inv_mass, gravity, nf, keep, real(dt), sums, first, last, False, q_outf, qd_outf)


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD, inline="always")
def _euler_rows(qf, qdf, inv_mass, gravity, nf, keep, dt, sums, first, last, with_drag, q_outf, qd_outf):
    """Semi-implicit Euler for particles first:last from their force sums (rows x, y, z, column
    i - first): `integrate_and_predict`'s arithmetic, with `drag_normal_velocity` when with_drag
    (a constant at both call sites), written without branches (a pinned particle, inv_mass 0,
    keeps its velocity by a select, and `drag_normal_velocity` selects too) on the flattened
    (3 V,) positions qf, velocities qdf and normals nf, so that the loop compiles to SIMD. The
    same bits as the per-particle loop with branches, which was a quarter of the grid substep
    (measured at 512 x 512)."""
    zero = qf.dtype.type(0.0)
    one, two, three = uint64(1), uint64(2), uint64(3)
    g0, g1, g2 = gravity[0, 0], gravity[0, 1], gravity[0, 2]
    sx, sy, sz = sums
    for t in range(last - first):
        i = first + t
        a = three * i
        w = inv_mass[i]
        u0, u1, u2 = qdf[a], qdf[a + one], qdf[a + two]
        v0 = u0 + dt * (sx[t] * w + g0)
        v1 = u1 + dt * (sy[t] * w + g1)
        v2 = u2 + dt * (sz[t] * w + g2)
        if with_drag:
            v0, v1, v2 = drag_normal_velocity(v0, v1, v2, nf[a], nf[a + one], nf[a + two], keep)
        free = w != zero
        v0 = v0 if free else u0
        v1 = v1 if free else u1
        v2 = v2 if free else u2
        qd_outf[a], qd_outf[a + one], qd_outf[a + two] = v0, v1, v2
        q_outf[a] = qf[a] + dt * v0
        q_outf[a + one] = qf[a + one] + dt * v1
        q_outf[a + two] = qf[a + two] + dt * v2


@njit(cache=True, parallel=True)
def stencil_forces_and_predict(
    q, qd, inv_mass, gravity, normals, drag, dt, offsets, rest, stiffness, damping, scratch, q_out, qd_out
):
    """Spring forces, gravity, drag and the semi-implicit Euler prediction of a grid cloth into
    (q_out, qd_out), fused chunk by chunk of STENCIL_CHUNK particles (the chunks in parallel,
    `_stencil_chunk`). scratch (threads, 6, min(V, STENCIL_CHUNK) + the largest offset below
    V), one slot per Numba thread (`allocate_stencil_scratch`), holds the forces and force sums
    of the chunk that thread runs: a thread reuses its slot for all its chunks, so the slot stays
    in that core's cache instead of each chunk's rows being written back to memory (measured at
    512 x 512: 0.91-0.96 of the time of a slot per chunk). A chunk's arithmetic does not depend
    on the thread or the slot, so the result does not depend on the number of threads."""
    n = q.shape[0]
    for chunk in prange((n + STENCIL_CHUNK - 1) // STENCIL_CHUNK):
        _stencil_chunk(
            q,
            qd,
            inv_mass,
            gravity,
            normals,
            drag,
            dt,
            offsets,
            rest,
            stiffness,
            damping,
            scratch[get_thread_id()],
            chunk * STENCIL_CHUNK,
            min(n, (chunk + 1) * STENCIL_CHUNK),
            q_out,
            qd_out,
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
    normal_starts,
    normal_incident,
    tri_normals,
    gravity,
    drag,
    thickness,
    adjacency_offsets,
    adjacency,
    adjacency_rest,
    adjacency_stiffness,
    adjacency_damping,
    stencil_offsets,
    stencil_rest,
    stencil_stiffness,
    stencil_damping,
    stencil_scratch,
    colliders,
    contact_particle,
    contact_collider,
    contact_count,
    self_collision,
    dt,
):
    """One semi-implicit Euler substep from (q, qd) to (q_out, qd_out).

    The forces come from the grid stencil when stencil_scratch has rows (`grid_stencil`), else
    from the adjacency lists (`spring_adjacency`); the other layout's arrays are then empty.
    """
    if drag > 0.0:
        accumulate_vertex_normals(q, tri_indices, normals, normal_starts, normal_incident, tri_normals)
    if stencil_scratch.shape[0] > 0:
        stencil_forces_and_predict(
            q,
            qd,
            inv_mass,
            gravity,
            normals,
            drag,
            dt,
            stencil_offsets,
            stencil_rest,
            stencil_stiffness,
            stencil_damping,
            stencil_scratch,
            q_out,
            qd_out,
        )
    else:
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
        integrate_and_predict(q, qd, accel, inv_mass, normals, drag, dt, q_out, qd_out)
    has_colliders = colliders.kind.shape[0] > 0
    if has_colliders:
        detect_contacts(
            colliders,
            q,
            q_out,
            thickness,
            contact_particle,
            contact_collider,
            contact_count,
        )
    else:
        contact_count[0] = 0
    if not has_colliders and self_collision.enabled[0] == 0:
        return  # nothing moves a particle after the prediction
    touched[:] = 0
    resolve_all_contacts(
        colliders,
        q,
        q_out,
        inv_mass,
        thickness,
        contact_particle,
        contact_collider,
        contact_count,
        touched,
        self_collision,
    )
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

    compile_stages = (
        (
            stencil_forces_and_predict,
            "q qd inv_mass gravity normals drag dt stencil_offsets stencil_rest "
            "stencil_stiffness stencil_damping stencil_scratch q_out qd_out",
        ),
        (
            spring_accelerations,
            "q qd inv_mass gravity adjacency_offsets adjacency adjacency_rest "
            "adjacency_stiffness adjacency_damping accel",
        ),
        (integrate_and_predict, "q qd accel inv_mass normals drag dt q_out qd_out"),
    ) + SUBSTEP_STAGES

    def __init__(self, model, *, layout: str = "auto"):
        """layout: "auto" (the grid stencil for a grid cloth, else adjacency lists), "stencil" or
        "adjacency" (both give the same forces up to the order of the float sums)."""
        super().__init__(model)
        dtype = model.dtype
        springs = [
            (model.spring_indices, model.spring_rest_length, model.spring_stiffness, model.spring_damping),
            (
                model.bend_spring_indices,
                model.bend_spring_rest_length,
                model.bend_spring_stiffness,
                model.bend_spring_damping,
            ),
        ]
        stencil = None if layout == "adjacency" else grid_stencil(model)
        if stencil is None and layout == "stencil":
            raise ValueError("the grid stencil needs a grid cloth with grid springs")
        n = model.particle_count
        if stencil is not None:
            self.layout = "stencil"
            self._stencil = stencil
            self._scratch = allocate_stencil_scratch(n, stencil[0], dtype)
            empty = np.zeros(0, dtype)
            self._adjacency = (np.zeros(1, np.int64), np.zeros(0, np.uint32), empty, empty, empty)
            self._accel = np.zeros((0, 3), dtype)
        else:
            self.layout = "adjacency"
            empty = np.zeros((len(GRID_DIRECTIONS), 0), dtype)
            self._stencil = (np.zeros(0, np.uint64), empty, empty, empty)
            self._scratch = np.zeros((0, 6, STENCIL_CHUNK), dtype)
            self._adjacency = spring_adjacency(n, springs)
            self._accel = np.zeros((n, 3), dtype)
        self._drag = float(model.drag)
        self._thickness = float(model.thickness)
        chunks = (n + STENCIL_CHUNK - 1) // STENCIL_CHUNK if self.layout == "stencil" else 0
        self.launch.enabled = self.launch.enabled and chunks >= STENCIL_PARALLEL_CHUNKS

    def default_substeps(self, model, frame_dt: float) -> int:
        dt = MASS_SPRING_STABILITY_SAFETY * stable_time_step(model)
        return max(1, math.ceil(frame_dt / dt - 1e-9)) if math.isfinite(dt) else 1

    def _substep(self, model, state_in, state_out, contacts, dt: float) -> None:
        args = (
            state_in.particle_q,
            state_in.particle_qd,
            state_out.particle_q,
            state_out.particle_qd,
            self._normals,
            self._touched,
            self._accel,
            model.particle_inv_mass,
            self._tri_indices,
            *self._normal_gather,
            self._gravity,
            self._drag,
            self._thickness,
            *self._adjacency,
            *self._stencil,
            self._scratch,
            contacts.colliders.arrays,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
            self.self_collision.arrays,
            float(dt),
        )
        self._run_compiled(mass_spring_substep, args, (contacts.colliders.arrays, self.self_collision.arrays))
