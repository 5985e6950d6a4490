"""Extended position-based dynamics with small steps.

Macklin, Mueller & Chentanez 2016, "XPBD: position-based simulation of compliant constrained
dynamics"; Macklin, Storey, Lu, Terdiman, Chentanez, Jeschke & Mueller 2019, "Small steps in
physics simulation": many short substeps with few constraint iterations each, which converges
faster than many iterations of one step.

A substep: predict -> detect contacts -> stretch and shear sweeps -> bending -> self-contact ->
resolve contacts -> self-crossing failsafe -> update velocities (`clothsim.self_collision`).
Constraints are solved Gauss-Seidel in the model's block layout (`clothsim.model`): blocks of one
colour share no particle and run in parallel, each in a fixed order, so the result is
deterministic and does not depend on the number of threads.

A grid cloth's distance constraints run in a fixed-neighbour stencil instead
(`solve_distance_stencil`), the same sweeps in the same colour order with the same arithmetic per
spring: four directions with a row of rest length, stiffness and multiplier each, the positions
copied into rows (structure of arrays), and every colour a set of whole grid rows, whose springs
are projected in one loop with unit strides and applied in others, all compiled to SIMD. Measured
(two sweeps, one thread, in one process): 2.3x faster than the blocks at 64 x 64 (0.29 -> 0.12 ms)
and 2.3x at 256 x 256.

A flat hinge's bending constraint is linear (`bending_blocks`), so its multiplier's denominator
and the scales by which it moves its four vertices depend only on the model and the substep's
length: they are computed once per length (`flat_bending_factors`), and the sweep gathers no
inverse masses and divides nothing for such a hinge.

Why the defaults. For every preset the cloth is far stiffer than one Gauss-Seidel sweep can
resolve (alpha~ = 1 / (k dt^2) is ~1e-3 of the inverse masses), so the stretch that remains is
the sweeps' non-convergence, not the material's compliance: after the impact on the sphere the
cloth's outer part keeps falling while the sweeps propagate the stop inwards a few springs per
sweep, the stretch peaks (50 % at 600 substeps/s, one sweep) and static friction then holds what
is left of it on the sphere. Spring strain on the lecture's scene at 64x64 after 2 s, cotton
(99th percentile, maximum): 20 substeps per frame and one sweep 9.6 %, 13.8 %; 30 and two sweeps
(the default) 3.6 %, 6.5 %; 40 and two 2.5 %, 5.8 %; silk, denim and leather at the default
3.7-3.9 %, 6.2-7.3 %. A second sweep costs far less than more substeps (no prediction, bending or
contact) and does about as much, but more sweeps do not replace substeps: without
self-collision, 30 x 2 gave 3.3 %, 5.7 %, and 20 x 4, 20 x 6, 15 x 6 and 10 x 12 gave 3.7 %,
7.7 %; 3.1 %, 8.0 %; 4.9 %, 11.6 % and 8.6 %, 23 % (the impact's stretch is set by the substep
rate). Bending is soft (at 64x64 its alpha~ exceeds
grad C^T M^-1 grad C ten times for leather and two hundred times for silk: the compliant limit of
eq. 18) and gets one sweep per substep.

What limits the stretch. A Gauss-Seidel sweep carries a correction about one spring further, so
the cloth's stop on impact spreads at c ~ sweeps x substep rate x spacing (2 x 900/s x 1.6 cm =
29 m/s at 64x64), far below the fabric's wave speed (sqrt(E / rho) ~ 80 m/s for cotton); the
outer cloth, still falling at v ~ 3 m/s, stretches the cloth that has stopped by about v / c, and
static friction on the sphere keeps that stretch after the impact (measured: the largest strains
sit on the sphere's top and do not change from 0.6 s to 4 s). At a finer spacing c drops with it:
at 128x128 and the default substeps the 99th percentile is 7.3 %, against 3.2 % at 64x64. Strain
limiting along the grid lines over 4, 16 and 64 springs (unilateral distance constraints, tried)
brought 128x128 to 5.1 % at twice the cost of the distance sweeps; a hierarchical or global
stretch solve is what would remove it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, uint64

from clothsim.constraints import (
    dihedral_angle_and_gradient,
    dot3,
    sub3,
    xpbd_delta_lambda,
    xpbd_distance_step,
)
from clothsim.contact import detect_contacts
from clothsim.model import grid_rows
from clothsim.solvers.base import Solver
from clothsim.solvers.common import (
    FUSED_MULTIPLY_ADD,
    SUBSTEP_STAGES,
    accumulate_vertex_normals,
    integrate_and_predict,
    resolve_all_contacts,
    velocities_from_positions,
)

__all__ = [
    "XPBDSolver",
    "XPBD_SUBSTEP_RATE",
    "XPBD_STRETCH_ITERATIONS",
    "BLOCK_LANES",
    "PARALLEL_MIN_DISTANCE",
    "PARALLEL_MIN_BENDING",
    "STENCIL_DIRECTIONS",
    "STENCIL_PARALLEL_MIN",
    "STENCIL_ROW_COLORS",
    "STENCIL_TASK_ROWS",
    "STENCIL_TILE_ROWS",
    "distance_stencil",
    "flat_bending_factors",
    "skewed_rows",
]

XPBD_SUBSTEP_RATE = 900.0
"""Default substeps per simulated second [1/s] (30 per frame at 30 fps): with the default sweeps
every preset at 64x64 keeps its stretch on the lecture's scene within a few per cent (99th
percentile 3.4-3.9 %, maximum 6.8-7.5 % after 2 s; see the module docstring). Fewer substeps
with more sweeps save little there, since self-collision's work follows the cloth's motion more
than the substeps: the lecture at 64 x 64, frames 2-60, alternated in one process, 24 substeps
a frame and three sweeps took 0.965 of the time of 30 and two (strain 3.6 %, 6.2 % against
3.5 %, 7.1 %), 24 and two 0.898 (4.4 %, 8.4 %); 20 and four, one run each, 1.06 (3.4 %, 8.1 %)."""

XPBD_STRETCH_ITERATIONS = 2
"""Gauss-Seidel sweeps over the stretch and shear constraints per substep (bending gets one)."""

BLOCK_LANES = 4
"""Blocks of one colour that one thread works through together, element by element (see
`distance_blocks`); a colour that runs on the calling thread takes its groups in turn (measured,
the lecture's bending sweep on one thread: 0.89 of the time of all of a colour's 15-16 blocks
at once)."""

PARALLEL_MIN_DISTANCE = 4096
"""A colour with fewer distance constraints runs on the calling thread: its work (~10 ns per
constraint) would not pay for a parallel launch (~10 us on two threads, more on a busy machine)."""

PARALLEL_MIN_BENDING = 2048
"""The same for bending constraints (~7 ns each for a flat hinge's quadratic constraint, ~40 ns
for a dihedral one)."""


STENCIL_DIRECTIONS = 4
"""The grid stencil's spring directions: the first four of `clothsim.model.GRID_DIRECTIONS`
(stretch along x and z, the two shear diagonals)."""

STENCIL_PARALLEL_MIN = 2048
"""A grid cloth with fewer particles runs the stencil's sweeps, and the copy into rows, on the
calling thread: where the work between two launches is as short as a launch, the launch does not
pay, and how short that is depends on the machine. Measured, two sweeps on two threads against
one thread, alternated in one process on the lecture's state at frame 20: on a 2 GHz two-core
EPYC (Zen 1), with a parallel launch per colour, 0.76-0.81 of the time at 64 x 64 and 0.64-0.75
at 128 x 128; on a 2.45 GHz two-core EPYC (Zen 3), in tiles (two launches a sweep), 0.65 at
64 x 64 and 0.55 at 128 x 128."""

STENCIL_TASK_ROWS = 8
"""Rows that a run along x of the grid stencil spans (`_stencil_color`)."""

STENCIL_ROW_COLORS = 2 * (STENCIL_DIRECTIONS - 1)
"""The stencil's colours of springs between two rows (along z and the two diagonals, each from
even and from odd rows), which follow the two along x in a sweep."""

STENCIL_TILE_ROWS = 16
"""Grid rows of a tile of the stencil's parallel sweep (`solve_distance_stencil`); the last tile
takes the rows left over. At least 2 STENCIL_ROW_COLORS, so that two edges' seams share no row."""


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD)
def distance_blocks(
    q, q_prev, inv_mass, indices, rest, stiffness, lambdas, gamma, inv_dt2, first, offsets, b0, b1
):
    """Gauss-Seidel over the distance constraints of blocks b0:b1 of one colour, each block in
    its stored order: gather, `xpbd_distance_step`, scatter. gamma and inv_dt2 = 1 / dt^2 are in
    the positions' dtype; first: the substep's first sweep, where the multipliers start from zero.

    The blocks share no particle, so their elements are interleaved (element n of every block,
    then element n + 1, ...): the result is that of one block after the other, and the processor
    overlaps the independent projections instead of waiting on each one's result.
    """
    zero = q.dtype.type(0.0)
    longest = 0
    for b in range(b0, b1):
        longest = max(longest, offsets[b + 1] - offsets[b])
    for n in range(longest):
        for b in range(b0, b1):
            s = offsets[b] + n
            if s >= offsets[b + 1]:
                continue
            i, j = indices[s, 0], indices[s, 1]
            wi, wj = inv_mass[i], inv_mass[j]
            k = stiffness[s]
            if wi + wj == 0.0 or k <= 0.0:
                continue
            xi = (q[i, 0], q[i, 1], q[i, 2])
            xj = (q[j, 0], q[j, 1], q[j, 2])
            vi = sub3(xi, (q_prev[i, 0], q_prev[i, 1], q_prev[i, 2]))
            vj = sub3(xj, (q_prev[j, 0], q_prev[j, 1], q_prev[j, 2]))
            lam = zero if first else lambdas[s]
            ok, dl, f, d = xpbd_distance_step(xi, xj, vi, vj, wi + wj, rest[s], inv_dt2 / k, gamma, lam)
            if not ok:
                lambdas[s] = lam
                continue
            lambdas[s] = lam + dl
            q[i, 0] -= wi * f * d[0]
            q[i, 1] -= wi * f * d[1]
            q[i, 2] -= wi * f * d[2]
            q[j, 0] += wj * f * d[0]
            q[j, 1] += wj * f * d[1]
            q[j, 2] += wj * f * d[2]


@njit(cache=True, parallel=True)
def solve_distance_constraints(
    q,
    q_prev,
    inv_mass,
    indices,
    rest,
    stiffness,
    lambdas,
    damping_time,
    block_offsets,
    block_color_offsets,
    iterations,
    dt,
    parallel,
):
    """Gauss-Seidel sweeps over distance constraints C = |x_j - x_i| - rest with compliance 1/k,
    in place on q (V, 3); the XPBD multipliers accumulate over the sweeps in lambdas (S,).

    q_prev: positions at the start of the substep [m] (for the damping term); stiffness [N/m];
    damping_time [s]; blocks as in `clothsim.model.block_elements` (the blocks of one colour
    share no particle; groups of BLOCK_LANES of them run in parallel); dt [s]. parallel: False
    runs every colour on the calling thread, with no parallel launch (the solver's serial
    substeps, `clothsim.solvers.launch`); the result is bitwise the same either way.
    """
    real = q.dtype.type
    gamma = real(damping_time / dt)  # alpha~ beta~ / dt with beta = damping_time * k
    inv_dt2 = real(1.0 / (dt * dt))
    for sweep in range(iterations):
        for color in range(block_color_offsets.shape[0] - 1):
            first, last = block_color_offsets[color], block_color_offsets[color + 1]
            if not parallel or block_offsets[last] - block_offsets[first] < PARALLEL_MIN_DISTANCE:
                for b0 in range(first, last, BLOCK_LANES):  # the parallel loop's groups, in turn
                    distance_blocks(
                        q,
                        q_prev,
                        inv_mass,
                        indices,
                        rest,
                        stiffness,
                        lambdas,
                        gamma,
                        inv_dt2,
                        sweep == 0,
                        block_offsets,
                        b0,
                        min(last, b0 + BLOCK_LANES),
                    )
                continue
            for group in prange((last - first + BLOCK_LANES - 1) // BLOCK_LANES):
                b0 = first + group * BLOCK_LANES
                distance_blocks(
                    q,
                    q_prev,
                    inv_mass,
                    indices,
                    rest,
                    stiffness,
                    lambdas,
                    gamma,
                    inv_dt2,
                    sweep == 0,
                    block_offsets,
                    b0,
                    min(last, b0 + BLOCK_LANES),
                )


def distance_stencil(model) -> tuple[np.ndarray, ...] | None:
    """The model's stretch and shear springs in the grid-stencil layout
    (`clothsim.model.grid_rows`), or None when they are not a grid's: (offsets (4,) uint64,
    rest length [m], stiffness [N/m], each (4, V) in the model's dtype, zero stiffness where a
    particle has no spring that way). The model's colours (`clothsim.model.grid_spring_colors`)
    are the stencil's, so both layouts sweep the springs in the same order."""
    if model.grid_shape is None:
        return None
    return grid_rows(
        model.grid_shape,
        model.spring_indices,
        [model.spring_rest_length, model.spring_stiffness],
        STENCIL_DIRECTIONS,
        model.dtype,
    )


def skewed_rows(count: int, length: int, dtype) -> np.ndarray:
    """A C-contiguous (count, width) array of zeros, width >= length, whose rows begin on cache
    lines (64 bytes) an odd number of lines apart. A loop that reads element i of several rows
    then finds them in different sets of the L1 cache (64 sets of 64-byte lines, 4 KiB a way),
    wherever the allocator puts the array; separate arrays of one size each begin wherever it put
    them, and where a dozen of them begin at one offset in a page, element i of each falls in
    one set, more of them than the cache has ways. Measured, two sweeps of the grid stencil on
    one thread on the lecture's state, alternated in one process: separate arrays that all began
    at one offset in a page took 1.18x the time at 64 x 64 and 1.21x at 128 x 128, separate
    arrays at offsets a quarter page apart 1.00-1.02x."""
    item = np.dtype(dtype).itemsize
    per_line = 64 // item
    lines = -(-length // per_line)
    lines += 1 - lines % 2
    width = lines * per_line
    raw = np.zeros(count * width + per_line, dtype)
    start = (-(raw.ctypes.data // item)) % per_line
    return raw[start : start + count * width].reshape(count, width)


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD, inline="always")
def _stencil_projections(
    x, y, z, px, py, pz, w, rest, stiffness, lam, wf, wx, wy, wz, a0, count, o, parity, gamma, inv_dt2, first
):
    """`xpbd_distance_step` for the springs from particles a = a0 + t, t < count, to a + o,
    computed from the positions before any of them moves: f and d (x, y, z) into wf, wx, wy, wz
    at t, the multipliers into lam. Only the springs with t of the given parity take part
    (parity 2: all of them); f is zero for the others and for a spring that is absent (zero
    stiffness), joins two pinned particles or has coincident ends. Reads unit strides and writes
    nothing it reads but lam[a], so the loop compiles to SIMD (measured: only while every array
    it writes is an argument of the compiled function that holds the loop, not a view made
    inside it)."""
    zero = x.dtype.type(0.0)
    one, two = uint64(1), uint64(2)
    for t in range(count):
        a = a0 + t
        b = a + o
        xi = (x[a], y[a], z[a])
        xj = (x[b], y[b], z[b])
        vi = sub3(xi, (px[a], py[a], pz[a]))
        vj = sub3(xj, (px[b], py[b], pz[b]))
        w_sum = w[a] + w[b]
        k = stiffness[a]
        lam0 = zero if first else lam[a]
        ok, dl, f, d = xpbd_distance_step(xi, xj, vi, vj, w_sum, rest[a], inv_dt2 / k, gamma, lam0)
        mine = (parity == two) | ((t & one) == parity)
        on = mine & ok & (w_sum != zero) & (k > zero)
        wf[t] = f if on else zero
        wx[t], wy[t], wz[t] = d[0], d[1], d[2]
        lam[a] = lam0 + (dl if on else zero) if mine else lam[a]


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD)
def _stencil_color(
    x,
    y,
    z,
    px,
    py,
    pz,
    w,
    rest,
    stiffness,
    lam,
    wf,
    wx,
    wy,
    wz,
    direction,
    parity,
    r0,
    r1,
    nx,
    gamma,
    inv_dt2,
    first,
):
    """Rows r0:r1 of one colour of the grid stencil (`solve_distance_stencil`), a run of
    particles at a time: the projections (`_stencil_projections`), then the corrections
    x_i -= w_i f d and x_j += w_j f d, each component and end in a loop of its own (SIMD). The
    springs of a colour share no particle, so this is exactly their Gauss-Seidel sweep.

    A run is a whole grid row, its springs from (i, j) for every i (the missing ones at the
    borders have zero stiffness; rows (V + 1) leaves room for the one past the last particle).
    Along x (direction 0) a row's springs alternate between the two colours: the run takes the
    springs of every i and applies those of the colour's parity (twice the arithmetic, but unit
    strides), and for an even nx it spans all the rows r0:r1 at once. A run's last spring
    (i = nx - 1) reaches no particle in direction 0 and 2: its upper end, which may be another
    task's, is left alone.
    """
    one = uint64(1)
    width = uint64(nx)
    if direction == 0:
        span = STENCIL_TASK_ROWS if nx % 2 == 0 else 1  # rows per run
        o = one
        which = uint64(parity)
    else:
        span = 1
        o = width if direction == 1 else (width + one if direction == 2 else width - one)
        which = uint64(2)
    for r in range(r0, r1, span):
        j = r if direction == 0 else parity + 2 * r
        a0 = uint64(j) * width
        count = uint64(min(span, r1 - r)) * width
        upper = count - one if direction % 2 == 0 else count
        _stencil_projections(
            x,
            y,
            z,
            px,
            py,
            pz,
            w,
            rest,
            stiffness,
            lam,
            wf,
            wx,
            wy,
            wz,
            a0,
            count,
            o,
            which,
            gamma,
            inv_dt2,
            first,
        )
        for row, e in ((x, wx), (y, wy), (z, wz)):
            for t in range(count):
                row[a0 + t] -= w[a0 + t] * wf[t] * e[t]
            for t in range(upper):
                row[a0 + o + t] += w[a0 + o + t] * wf[t] * e[t]


@njit(cache=True)
def _stencil_task(rows, rest, stiffness, lambdas, work, task, s, parity, r0, r1, nx, gamma, inv_dt2, first):
    """`_stencil_color` for rows r0:r1 of the colour (direction s, parity), with the scratch
    work[task]. The rows are passed on as separate arrays: the loops that write them vectorise
    only when each is an argument of the function that holds them (`_stencil_projections`)."""
    _stencil_color(
        rows[0],
        rows[1],
        rows[2],
        rows[3],
        rows[4],
        rows[5],
        rows[6],
        rest[s],
        stiffness[s],
        lambdas[s],
        work[task, 0],
        work[task, 1],
        work[task, 2],
        work[task, 3],
        s,
        parity,
        r0,
        r1,
        nx,
        gamma,
        inv_dt2,
        first,
    )


@njit(cache=True)
def _stencil_row_color(rows, rest, stiffness, lambdas, work, task, c, lo, hi, nx, gamma, inv_dt2, first):
    """Colour c of the springs between two rows (direction 1 + c // 2, rows j and j + 1 for j of
    parity c % 2) on the rows j with lo <= j <= hi (`_stencil_task` on the r with
    j = parity + 2 r)."""
    parity = c % 2
    r0, r1 = (lo - parity + 1) // 2, (hi - parity) // 2 + 1
    if r0 < r1:
        _stencil_task(
            rows, rest, stiffness, lambdas, work, task, 1 + c // 2, parity, r0, r1, nx, gamma, inv_dt2, first
        )


@njit(cache=True)
def _stencil_tile(rows, rest, stiffness, lambdas, work, task, a, b, nz, nx, gamma, inv_dt2, first):
    """The first stage of a sweep (`solve_distance_stencil`) on the tile of grid rows a:b: the
    springs along x in its rows, from even and then from odd columns, then each colour c of the
    springs between two rows (`_stencil_row_color`) on the rows j of the tile that are at least c
    rows from an inner edge of the tile (no such margin at the grid's first and last rows). Each
    of these springs sees what the sweep in colour order would give it: the earlier springs that
    share a particle with it are the tile's and have run, and no later one has."""
    x_axis = np.int64(0)  # not a constant (see clothsim.kernel_cache)
    for p in range(2):
        _stencil_task(rows, rest, stiffness, lambdas, work, task, x_axis, p, a, b, nx, gamma, inv_dt2, first)
    for c in range(STENCIL_ROW_COLORS):
        lo = a + c if a > 0 else a
        hi = b - 2 - c if b < nz else nz - 2
        _stencil_row_color(rows, rest, stiffness, lambdas, work, task, c, lo, hi, nx, gamma, inv_dt2, first)


@njit(cache=True)
def _stencil_seam(rows, rest, stiffness, lambdas, work, task, edge, nz, nx, gamma, inv_dt2, first):
    """The second stage of a sweep: the springs between two rows that `_stencil_tile` left at the
    edge between two tiles (row `edge` begins the upper tile), each colour c on the rows j with
    edge - 1 - c <= j <= edge - 1 + c, in colour order. Two edges' seams share no particle
    (tiles have at least STENCIL_TILE_ROWS rows)."""
    for c in range(STENCIL_ROW_COLORS):
        lo, hi = max(edge - 1 - c, 0), min(edge - 1 + c, nz - 2)
        _stencil_row_color(rows, rest, stiffness, lambdas, work, task, c, lo, hi, nx, gamma, inv_dt2, first)


@njit(cache=True)
def _state_to_rows(q, q_prev, inv_mass, rows, start, end):
    """rows[0:3] = q, rows[3:6] = q_prev (structure of arrays), rows[6] = inv_mass, for the
    particles start:end."""
    for i in range(start, end):
        rows[0, i], rows[1, i], rows[2, i] = q[i, 0], q[i, 1], q[i, 2]
        rows[3, i], rows[4, i], rows[5, i] = q_prev[i, 0], q_prev[i, 1], q_prev[i, 2]
        rows[6, i] = inv_mass[i]


@njit(cache=True)
def _rows_to_state(rows, q, start, end):
    """q = rows[0:3] for the particles start:end."""
    for i in range(start, end):
        q[i, 0], q[i, 1], q[i, 2] = rows[0, i], rows[1, i], rows[2, i]


@njit(cache=True, parallel=True)
def solve_distance_stencil(
    q, q_prev, inv_mass, rows, rest, stiffness, lambdas, work, nx, iterations, damping_time, dt, parallel
):
    """`solve_distance_constraints` for a grid cloth with nx particles along x, in the stencil
    layout (`distance_stencil`: rest, stiffness and the multipliers lambdas are (4, >= V)).

    The springs are swept in the model's colour order (`clothsim.model.grid_spring_colors`):
    direction s from even, then odd columns (s = 0) or rows; every colour is a set of whole rows.
    With parallel True and STENCIL_PARALLEL_MIN particles or more, a sweep runs in two parallel
    loops instead of one per colour: first each tile of STENCIL_TILE_ROWS grid rows takes all
    eight colours in order on its rows, less a margin at its inner edges that grows by a row with
    each colour of springs between two rows (`_stencil_tile`), then each edge between two tiles
    the springs left about it, colour by colour (`_stencil_seam`). A spring then sees exactly the
    positions that the sweep colour by colour gives it (every earlier spring that shares a
    particle with it has run, no later one has), so the result is bitwise that of the serial
    sweep, on any number of threads (time skewing of a stencil's steps, in trapezoidal tiles).
    Otherwise the colours run one after another on the calling thread, as in
    `solve_distance_constraints`. rows (7, >= V + 1): scratch for the positions as structure of
    arrays (`_state_to_rows`, copied in chunks of STENCIL_PARALLEL_MIN particles); work
    (tasks, 4, >= STENCIL_TASK_ROWS nx): the projections of each tile and of each seam.
    """
    real = q.dtype.type
    gamma = real(damping_time / dt)
    inv_dt2 = real(1.0 / (dt * dt))
    n = q.shape[0]
    nz = n // nx
    chunks = (n + STENCIL_PARALLEL_MIN - 1) // STENCIL_PARALLEL_MIN if parallel else 1
    # Arguments to the helpers are np.int64, never a constant or a prange index: each helper then
    # compiles once (see clothsim.kernel_cache).
    z = np.int64(0)
    if chunks == 1:
        _state_to_rows(q, q_prev, inv_mass, rows, z, n)
    else:
        for chunk in prange(chunks):
            end = min(n, (chunk + 1) * STENCIL_PARALLEL_MIN)
            _state_to_rows(q, q_prev, inv_mass, rows, chunk * STENCIL_PARALLEL_MIN, end)
    tiles = max(nz // STENCIL_TILE_ROWS, 1) if parallel and n >= STENCIL_PARALLEL_MIN else 1
    for sweep in range(iterations):
        first = sweep == 0
        if tiles == 1:
            _stencil_tile(rows, rest, stiffness, lambdas, work, z, z, nz, nz, nx, gamma, inv_dt2, first)
            continue
        for tile in prange(tiles):
            t = np.int64(tile)
            b = nz if t == tiles - 1 else (t + 1) * STENCIL_TILE_ROWS
            _stencil_tile(
                rows,
                rest,
                stiffness,
                lambdas,
                work,
                t,
                t * STENCIL_TILE_ROWS,
                b,
                nz,
                nx,
                gamma,
                inv_dt2,
                first,
            )
        for seam in prange(tiles - 1):
            t = np.int64(seam)
            _stencil_seam(
                rows,
                rest,
                stiffness,
                lambdas,
                work,
                t,
                (t + 1) * STENCIL_TILE_ROWS,
                nz,
                nx,
                gamma,
                inv_dt2,
                first,
            )
    if chunks == 1:
        _rows_to_state(rows, q, z, n)
    else:
        for chunk in prange(chunks):
            _rows_to_state(rows, q, chunk * STENCIL_PARALLEL_MIN, min(n, (chunk + 1) * STENCIL_PARALLEL_MIN))


def flat_bending_factors(indices, inv_mass, weights, stiffness, damping_time, dt, dtype):
    """The factors of the flat hinges' quadratic bending in substeps of dt [s], which depend only on
    the model and dt (`bending_blocks`): scale (B, 4), w_i k_i (each vertex's inverse mass times
    its bending weight), and inv_den (B,), 1 / ((1 + gamma) sum_i w_i k_i^2 + alpha~) with
    gamma = damping_time / dt and alpha~ = 1 / (k dt^2): the denominator of `xpbd_delta_lambda`,
    the same for the three components. inv_den is 0 for each hinge that the quadratic branch
    passes over: not flat (a zero row of weights), of zero stiffness, or with all four vertices
    pinned. Computed in float64 and rounded once to dtype.

    Measured against computing them in the sweep, alternated in one process on the lecture's
    state at frame 20 (the same arrays): the bending sweep 0.78-0.80 of the time at 64 x 64 and
    at 128 x 128 on two threads, 0.77-0.78 on one; the positions agree to float32 rounding (2e-9 m
    after a sweep)."""
    indices = np.asarray(indices, np.int64).reshape(-1, 4)
    weights = np.asarray(weights, np.float64).reshape(-1, 4)
    k = np.asarray(stiffness, np.float64)
    scale = np.asarray(inv_mass, np.float64)[indices] * weights
    weighted = np.sum(scale * weights, axis=1)
    flat = (weights[:, 2] != 0.0) & (k > 0.0) & (weighted > 0.0)
    gamma = damping_time / dt
    den = (1.0 + gamma) * weighted + 1.0 / (np.where(flat, k, 1.0) * dt * dt)
    inv_den = np.where(flat, 1.0 / np.where(flat, den, 1.0), 0.0)
    return scale.astype(dtype), inv_den.astype(dtype)


@njit(cache=True, error_model="numpy", fastmath=FUSED_MULTIPLY_ADD)
def bending_blocks(
    q,
    q_prev,
    inv_mass,
    indices,
    weights,
    flat_scale,
    flat_inv_den,
    cos_rest,
    sin_rest,
    stiffness,
    gamma,
    inv_dt2,
    offsets,
    b0,
    b1,
):
    """Gauss-Seidel over the bending constraints of blocks b0:b1 of one colour, interleaved as in
    `distance_blocks`: gather, the constraint and its gradient, `xpbd_delta_lambda`, scatter.

    A flat hinge (a nonzero row of weights, `clothsim.model`) has the vector constraint
    C = sum_i k_i x_i (k_i its weights) with energy k |C|^2 / 2: its gradient is k_i times the
    identity, so each component takes `xpbd_delta_lambda` with the denominator 1 / flat_inv_den,
    and x_i moves by flat_scale_i = k_i / m_i times the multiplier (`flat_bending_factors`, for
    this dt). Any other hinge has C = theta - theta0 (`dihedral_angle_and_gradient`).
    """
    zero = q.dtype.type(0.0)
    longest = 0
    for b in range(b0, b1):
        longest = max(longest, offsets[b + 1] - offsets[b])
    for n in range(longest):
        for b in range(b0, b1):
            e = offsets[b] + n
            if e >= offsets[b + 1]:
                continue
            i0, i1, i2, i3 = indices[e, 0], indices[e, 1], indices[e, 2], indices[e, 3]
            h = flat_inv_den[e]
            if h != 0.0:
                k0, k1, k2, k3 = weights[e, 0], weights[e, 1], weights[e, 2], weights[e, 3]
                s0, s1, s2, s3 = flat_scale[e, 0], flat_scale[e, 1], flat_scale[e, 2], flat_scale[e, 3]
                for d in range(3):
                    c = k0 * q[i0, d] + k1 * q[i1, d] + k2 * q[i2, d] + k3 * q[i3, d]
                    c_dot_dt = c - (
                        k0 * q_prev[i0, d] + k1 * q_prev[i1, d] + k2 * q_prev[i2, d] + k3 * q_prev[i3, d]
                    )
                    dl = -(c + gamma * c_dot_dt) * h
                    q[i0, d] += s0 * dl
                    q[i1, d] += s1 * dl
                    q[i2, d] += s2 * dl
                    q[i3, d] += s3 * dl
                continue
            k = stiffness[e]
            if k <= 0.0 or weights[e, 2] != 0.0:  # no stiffness, or a flat hinge of pinned vertices
                continue
            w0, w1, w2, w3 = inv_mass[i0], inv_mass[i1], inv_mass[i2], inv_mass[i3]
            if w0 + w1 + w2 + w3 == 0.0:
                continue
            x0 = (q[i0, 0], q[i0, 1], q[i0, 2])
            x1 = (q[i1, 0], q[i1, 1], q[i1, 2])
            x2 = (q[i2, 0], q[i2, 1], q[i2, 2])
            x3 = (q[i3, 0], q[i3, 1], q[i3, 2])
            ok, c, g0, g1, g2, g3 = dihedral_angle_and_gradient(x0, x1, x2, x3, cos_rest[e], sin_rest[e])
            if not ok:
                continue
            gwg = w0 * dot3(g0, g0) + w1 * dot3(g1, g1) + w2 * dot3(g2, g2) + w3 * dot3(g3, g3)
            c_dot_dt = (
                dot3(g0, sub3(x0, (q_prev[i0, 0], q_prev[i0, 1], q_prev[i0, 2])))
                + dot3(g1, sub3(x1, (q_prev[i1, 0], q_prev[i1, 1], q_prev[i1, 2])))
                + dot3(g2, sub3(x2, (q_prev[i2, 0], q_prev[i2, 1], q_prev[i2, 2])))
                + dot3(g3, sub3(x3, (q_prev[i3, 0], q_prev[i3, 1], q_prev[i3, 2])))
            )
            dl = xpbd_delta_lambda(c, gwg, inv_dt2 / k, gamma, c_dot_dt, zero)
            for d in range(3):
                q[i0, d] += w0 * g0[d] * dl
                q[i1, d] += w1 * g1[d] * dl
                q[i2, d] += w2 * g2[d] * dl
                q[i3, d] += w3 * g3[d] * dl


@njit(cache=True, parallel=True)
def solve_bending_constraints(
    q,
    q_prev,
    inv_mass,
    indices,
    weights,
    flat_scale,
    flat_inv_den,
    cos_rest,
    sin_rest,
    stiffness,
    damping_time,
    block_offsets,
    block_color_offsets,
    dt,
    parallel,
):
    """One Gauss-Seidel sweep over the bending constraints with compliance 1/k, in place on q
    (V, 3) (`bending_blocks`).

    weights: quadratic bending weights (B, 4) [1/m] (`clothsim.model.Model.bend_weights`);
    flat_scale, flat_inv_den: the flat hinges' factors for this dt (`flat_bending_factors`);
    cos_rest, sin_rest: cos and sin of the rest angles theta0, (B,); stiffness k [N m]; the rest
    as in `solve_distance_constraints`.
    """
    real = q.dtype.type
    gamma = real(damping_time / dt)
    inv_dt2 = real(1.0 / (dt * dt))
    for color in range(block_color_offsets.shape[0] - 1):
        first, last = block_color_offsets[color], block_color_offsets[color + 1]
        if not parallel or block_offsets[last] - block_offsets[first] < PARALLEL_MIN_BENDING:
            for b0 in range(first, last, BLOCK_LANES):  # the parallel loop's groups, in turn
                bending_blocks(
                    q,
                    q_prev,
                    inv_mass,
                    indices,
                    weights,
                    flat_scale,
                    flat_inv_den,
                    cos_rest,
                    sin_rest,
                    stiffness,
                    gamma,
                    inv_dt2,
                    block_offsets,
                    b0,
                    min(last, b0 + BLOCK_LANES),
                )
            continue
        for group in prange((last - first + BLOCK_LANES - 1) // BLOCK_LANES):
            b0 = first + group * BLOCK_LANES
            bending_blocks(
                q,
                q_prev,
                inv_mass,
                indices,
                weights,
                flat_scale,
                flat_inv_den,
                cos_rest,
                sin_rest,
                stiffness,
                gamma,
                inv_dt2,
                block_offsets,
                b0,
                min(last, b0 + BLOCK_LANES),
            )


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
    normal_starts,
    normal_incident,
    tri_normals,
    gravity,
    drag,
    damping_time,
    thickness,
    spring_indices,
    spring_rest,
    spring_stiffness,
    spring_lambda,
    spring_blocks,
    spring_block_colors,
    stretch_iterations,
    grid_nx,
    stencil_rows,
    stencil_rest,
    stencil_stiffness,
    stencil_lambda,
    stencil_work,
    bend_indices,
    bend_weights,
    bend_flat_scale,
    bend_flat_inv_den,
    bend_cos_rest,
    bend_sin_rest,
    bend_stiffness,
    bend_blocks,
    bend_block_colors,
    colliders,
    contact_particle,
    contact_collider,
    contact_count,
    self_collision,
    parallel,
    dt,
):
    """One XPBD substep from (q, qd) to (q_out, qd_out).

    The distance constraints run in the grid stencil when stencil_rows has columns
    (`distance_stencil`, a grid of grid_nx particles along x), else in the model's blocks; the
    other layout's arrays are then empty. parallel: False when the substep runs on one thread
    (`Solver.parallel`): the constraint sweeps then launch no parallel loops.
    """
    if drag > 0.0:
        accumulate_vertex_normals(q, tri_indices, normals, normal_starts, normal_incident, tri_normals)
    integrate_and_predict(q, qd, gravity, inv_mass, normals, drag, dt, q_out, qd_out)
    detect_contacts(
        colliders,
        q,
        q_out,
        thickness,
        contact_particle,
        contact_collider,
        contact_count,
    )
    if stencil_rows.shape[1] > 0:
        solve_distance_stencil(
            q_out,
            q,
            inv_mass,
            stencil_rows,
            stencil_rest,
            stencil_stiffness,
            stencil_lambda,
            stencil_work,
            grid_nx,
            stretch_iterations,
            damping_time,
            dt,
            parallel,
        )
    else:
        solve_distance_constraints(
            q_out,
            q,
            inv_mass,
            spring_indices,
            spring_rest,
            spring_stiffness,
            spring_lambda,
            damping_time,
            spring_blocks,
            spring_block_colors,
            stretch_iterations,
            dt,
            parallel,
        )
    solve_bending_constraints(
        q_out,
        q,
        inv_mass,
        bend_indices,
        bend_weights,
        bend_flat_scale,
        bend_flat_inv_den,
        bend_cos_rest,
        bend_sin_rest,
        bend_stiffness,
        damping_time,
        bend_blocks,
        bend_block_colors,
        dt,
        parallel,
    )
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
    velocities_from_positions(q, q_out, inv_mass, dt, qd_out)


class XPBDSolver(Solver):
    """XPBD with small steps: stretch/shear distance constraints and dihedral bending.

    Attributes:
        stretch_iterations: Gauss-Seidel sweeps over the distance constraints per substep.
        layout: "stencil" (a grid cloth's distance constraints in `solve_distance_stencil`) or
            "blocks" (`solve_distance_constraints`).
    """

    name = "xpbd"

    compile_stages = (
        (integrate_and_predict, "q qd gravity inv_mass normals drag dt q_out qd_out"),
        (
            solve_distance_stencil,
            "q_out q inv_mass stencil_rows stencil_rest stencil_stiffness stencil_lambda "
            "stencil_work grid_nx stretch_iterations damping_time dt parallel",
        ),
        (
            solve_distance_constraints,
            "q_out q inv_mass spring_indices spring_rest spring_stiffness spring_lambda "
            "damping_time spring_blocks spring_block_colors stretch_iterations dt parallel",
        ),
        (
            solve_bending_constraints,
            "q_out q inv_mass bend_indices bend_weights bend_flat_scale bend_flat_inv_den "
            "bend_cos_rest bend_sin_rest bend_stiffness damping_time bend_blocks "
            "bend_block_colors dt parallel",
        ),
        (velocities_from_positions, "q q_out inv_mass dt qd_out"),
    ) + SUBSTEP_STAGES

    def __init__(self, model, *, stretch_iterations: int = XPBD_STRETCH_ITERATIONS, layout: str = "auto"):
        """layout: "auto" (the grid stencil for a grid cloth, else blocks), "stencil" or "blocks"
        (both sweep the same constraints in the same order)."""
        super().__init__(model)
        self.stretch_iterations = stretch_iterations
        self._spring_indices = model.spring_indices.astype(np.uint32)
        self._spring_lambda = np.zeros(model.spring_count, model.dtype)
        stencil = None if layout == "blocks" else distance_stencil(model)
        if stencil is None and layout == "stencil":
            raise ValueError("the grid stencil needs a grid cloth with grid springs")
        dtype, n = model.dtype, model.particle_count
        if stencil is not None:
            self.layout = "stencil"
            nx, nz = model.grid_shape
            _, rest, stiffness = stencil
            tasks = (nz + STENCIL_TASK_ROWS - 1) // STENCIL_TASK_ROWS
            # The positions' rows, then rest lengths, stiffnesses and multipliers, one row per
            # direction, in one array of skewed rows (`skewed_rows`).
            d = STENCIL_DIRECTIONS
            rows = skewed_rows(7 + 3 * d, n + 1, dtype)
            rows[7 : 7 + d, :n] = rest
            rows[7 + d : 7 + 2 * d, :n] = stiffness
            work = skewed_rows(4 * tasks, STENCIL_TASK_ROWS * nx, dtype)
            self._stencil = (
                nx,
                rows[:7],
                rows[7 : 7 + d],
                rows[7 + d : 7 + 2 * d],
                rows[7 + 2 * d :],
                work.reshape(tasks, 4, work.shape[1]),
            )
        else:
            self.layout = "blocks"
            empty = np.zeros((STENCIL_DIRECTIONS, 0), dtype)
            self._stencil = (
                0,
                np.zeros((7, 0), dtype),
                empty,
                empty,
                empty.copy(),
                np.zeros((1, 4, 0), dtype),
            )
        self._bend_indices = model.bend_indices.astype(np.uint32)
        self._bend_cos_rest = np.cos(model.bend_rest_angle).astype(model.dtype)
        self._bend_sin_rest = np.sin(model.bend_rest_angle).astype(model.dtype)
        self._flat_bending_dt = None
        self._flat_bending_factors = None

    def _flat_bending(self, model, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """`flat_bending_factors` for substeps of dt, from the model as it is at the first substep
        of that length (recomputed only when the substep's length changes)."""
        if self._flat_bending_dt != dt:
            self._flat_bending_factors = flat_bending_factors(
                model.bend_indices,
                model.particle_inv_mass,
                model.bend_weights,
                model.bend_stiffness,
                model.damping_time,
                dt,
                model.dtype,
            )
            self._flat_bending_dt = dt
        return self._flat_bending_factors

    def default_substeps(self, model, frame_dt: float) -> int:
        return max(1, math.ceil(XPBD_SUBSTEP_RATE * frame_dt - 1e-9))

    def _substep(self, model, state_in, state_out, contacts, dt: float) -> None:
        args = (
            state_in.particle_q,
            state_in.particle_qd,
            state_out.particle_q,
            state_out.particle_qd,
            self._normals,
            self._touched,
            model.particle_inv_mass,
            self._tri_indices,
            *self._normal_gather,
            self._gravity,
            model.drag,
            model.damping_time,
            model.thickness,
            self._spring_indices,
            model.spring_rest_length,
            model.spring_stiffness,
            self._spring_lambda,
            model.spring_block_offsets,
            model.spring_block_color_offsets,
            self.stretch_iterations,
            *self._stencil,
            self._bend_indices,
            model.bend_weights,
            *self._flat_bending(model, dt),
            self._bend_cos_rest,
            self._bend_sin_rest,
            model.bend_stiffness,
            model.bend_block_offsets,
            model.bend_block_color_offsets,
            contacts.colliders.arrays,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
            self.self_collision.arrays,
            self.parallel,
            float(dt),
        )
        self._run_compiled(xpbd_substep, args, (contacts.colliders.arrays, self.self_collision.arrays))
