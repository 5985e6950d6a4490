"""Model: everything about a cloth that does not change during a run, as flat arrays.

`build_model` turns a `ClothTopology` (geometry) and a `Material` (fabric, SI units) into
per-particle masses and per-spring / per-element stiffnesses:

- mass: areal density times the area lumped to each vertex;
- stretch springs: k = w (E - G) on a grid (the two shear diagonals of a cell already add G to the
  tensile modulus: a pair of diagonals of stiffness G stores G eps^2 h^2 / 2 under a tensile strain
  eps, as a spring of stiffness G along the edge would), k = w E on a mesh, where w is the width
  of cloth the spring represents over its length;
- shear springs: k = w G (a square cell's two diagonals of stiffness G store G gamma^2 h^2 / 2
  under a shear strain gamma, the continuum's shear energy);
- hinge bending (XPBD): E = k (theta - theta0)^2 / 2 with k = B |e|^2 / (A1 + A2) (discrete
  shells, Grinspun et al. 2003; the constant makes a cylinder of curvature kappa store B kappa^2 / 2
  per unit area on a regular grid). A hinge that is flat at rest (|theta0| <= BEND_FLAT_ANGLE, every
  hinge of a grid) uses the isometric quadratic model of the same energy instead (Bergou, Wardetzky,
  Harmon, Zorin & Grinspun 2006, "A quadratic bending model for inextensible surfaces"):
  E = k |sum_i w_i x_i|^2 / 2 with the cotangent weights of the rest hinge divided by |e|
  (`bend_weights`). The sum is zero for any flat, in-plane deformed hinge and has length
  2 sin(theta / 2) when the hinge folds isometrically by theta, so E = 2 k sin^2(theta / 2): the
  dihedral energy to within 2 % up to theta = 40 deg, 19 % softer at 90 deg. It is linear in the
  positions, so its XPBD step needs no angle, no normals and no square root;
- bending springs (mass-spring): a spring across two edges of length 2h shortens by
  h^3 kappa^2 / 3 when the cloth bends to curvature kappa, so its energy is quartic in kappa; its
  stiffness 9 B / (h^4 kappa_ref^2) matches the continuum's B kappa^2 / 2 at the reference
  curvature kappa_ref and keeps the drape independent of the resolution (the energy per area
  k h^4 kappa^4 / 18 does not depend on h);
- damping: c = internal_damping * k for every spring (Rayleigh damping).
- the discrete model given directly (`clothsim.materials.DISCRETE_FIELDS`): spring_stiffness and
  spring_damping replace every spring's k and c (stretch, shear and bending springs alike), and
  particle_mass every particle's mass.

Constraint layouts for race-free parallel Gauss-Seidel, deterministic whatever the number of
threads: elements are grouped into blocks, and the blocks into colours such that no two blocks of
one colour share a particle; a colour's blocks run in parallel, each block serially in its stored
order, and the colours one after the other.

- Springs (`color_blocks`): one colour per element colour, cut into blocks of
  COLOR_BLOCK_SIZE. This is plain colour-by-colour Gauss-Seidel. The order matters beyond speed:
  the position-based solver conserves angular momentum only to first order in the corrections,
  and of the orders we measured (colours, rows of strips, strips sorted by colour, interleaved)
  the colour order gave both the least stretch and the least spurious spin of a symmetric drape.
  A mesh's springs are coloured greedily in input order. A grid's take the eight colours of its
  structure (`grid_spring_colors`): the springs along x from even columns, from odd columns, then
  those along z, and along each diagonal, from even rows and from odd rows. The greedy colouring
  of a grid gave the same eight colours in the same order of directions, but with 13 % of the
  springs (at 64 x 64: those along the borders and, following them, a quarter of the diagonals)
  in the other parity of their direction; in the structural colours every colour is a set of
  whole rows, which the XPBD grid stencil (`clothsim.solvers.xpbd`) sweeps with unit strides.
- Dihedral bending elements (`block_elements`): the particles are cut into strips along the
  cloth's longest side; the elements inside one strip form its block and the elements across
  two strips an interface block; the strips' blocks take one colour and the interfaces another.
  A sweep costs two parallel launches instead of one per element colour (eighteen on a grid),
  and the bending order does not change the drape measurably (bending is soft).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from clothsim.cloth import ClothTopology
from clothsim.constraints import dihedral_angle
from clothsim.materials import Material

__all__ = [
    "Model",
    "build_model",
    "block_elements",
    "color_blocks",
    "particle_strips",
    "BEND_FLAT_ANGLE",
    "BEND_REFERENCE_CURVATURE",
    "BLOCK_STRIP_ROWS",
    "BLOCK_COLORS_MAX",
    "COLOR_BLOCK_SIZE",
    "GRID_DIRECTIONS",
    "grid_directions",
    "grid_rows",
    "grid_spring_colors",
]

BEND_FLAT_ANGLE = 1e-3
"""Rest dihedral angles [rad] up to this count as flat and get the quadratic bending model; the
flat model's rest shape is exactly flat, an error in rest curvature of at most this angle per edge
length (0.06 1/m on a 64x64 metre of cloth, against drape curvatures of 10-100 1/m)."""

BEND_REFERENCE_CURVATURE = 20.0
"""Curvature [1/m] at which the mass-spring model's bending springs match the fabric's bending
rigidity (a 5 cm bend radius, typical of drapes and folds)."""

BLOCK_STRIP_ROWS = 4
"""Target thickness of a block's strip, in particle rows (a square cloth of V particles has
sqrt(V) rows): a dihedral element reaches at most two rows across, so strips at least this thick
keep every interface block apart from the next one and the blocks need only two colours."""

COLOR_BLOCK_SIZE = 512
"""Elements per block of a colour layout (`color_blocks`)."""

BLOCK_COLORS_MAX = 64
"""Upper bound on block colours (a mesh whose vertex strips interleave badly needs more than two)."""

GRID_DIRECTIONS = ((1, 0), (0, 1), (1, 1), (-1, 1), (2, 0), (0, 2))
"""Spring directions (di, dj) of a grid cloth (`clothsim.cloth.grid_cloth`): stretch along x and
z, the two shear diagonals, bend along x and z. Vertex (i, j) has index j * nx + i."""


@dataclass
class Model:
    """Static arrays of one cloth. Positions and stiffnesses are float64 unless the simulation's
    precision is float32, in which case `particle_*` and `*_rest_*` arrays are float32 too.

    Attributes:
        particle_count: number of particles V.
        particle_rest_q: rest positions [m], shape (V, 3).
        particle_mass: mass [kg], shape (V,).
        particle_inv_mass: inverse mass [1/kg], shape (V,); 0 for pinned particles.
        tri_indices: triangles, shape (T, 3), int32.
        spring_indices: stretch and shear springs, shape (S, 2), int32, sorted by colour.
        spring_rest_length: rest length [m], shape (S,).
        spring_stiffness: stiffness [N/m], shape (S,).
        spring_damping: damping coefficient [N s/m], shape (S,).
        spring_block_offsets: springs of block b are [offsets[b], offsets[b+1]), int64
            (`color_blocks` layout).
        spring_block_color_offsets: blocks of colour c are [offsets[c], offsets[c+1]), int64.
        bend_spring_indices, bend_spring_rest_length, bend_spring_stiffness [N/m],
        bend_spring_damping [N s/m]: bending springs (mass-spring), in the builder's order.
        bend_indices: dihedral elements (edge v0, edge v1, wing A, wing B), shape (B, 4), int32.
        bend_rest_angle: rest dihedral angle [rad], shape (B,).
        bend_stiffness: hinge stiffness k [N m] of each element (energy k (theta - theta0)^2 / 2,
            theta in rad), shape (B,).
        bend_weights: quadratic bending weights w_i of each element (energy k |sum_i w_i x_i|^2 / 2)
            [1/m], shape (B, 4); a row of zeros marks a hinge that is not flat at rest, which keeps
            the dihedral energy (for a flat one w_2 = -1 / h_A, h_A the height of wing A over the
            edge, is never zero).
        bend_block_offsets, bend_block_color_offsets: blocks of the dihedral elements
            (`block_elements` layout), int64.
        gravity: gravitational acceleration [m/s^2], shape (3,), float64.
        drag: air drag rate on motion normal to the cloth [1/s].
        damping_time: stiffness-proportional damping time [s] of the springs.
        thickness: collision thickness [m].
        material: the material the arrays were built from.
    """

    particle_count: int
    particle_rest_q: np.ndarray
    particle_mass: np.ndarray
    particle_inv_mass: np.ndarray
    tri_indices: np.ndarray
    spring_indices: np.ndarray
    spring_rest_length: np.ndarray
    spring_stiffness: np.ndarray
    spring_damping: np.ndarray
    spring_block_offsets: np.ndarray
    spring_block_color_offsets: np.ndarray
    bend_spring_indices: np.ndarray
    bend_spring_rest_length: np.ndarray
    bend_spring_stiffness: np.ndarray
    bend_spring_damping: np.ndarray
    bend_indices: np.ndarray
    bend_rest_angle: np.ndarray
    bend_stiffness: np.ndarray
    bend_weights: np.ndarray
    bend_block_offsets: np.ndarray
    bend_block_color_offsets: np.ndarray
    gravity: np.ndarray
    drag: float
    damping_time: float
    thickness: float
    material: Material
    grid_shape: tuple[int, int] | None = None

    @property
    def dtype(self) -> np.dtype:
        return self.particle_rest_q.dtype

    @property
    def spring_count(self) -> int:
        return len(self.spring_indices)

    @property
    def tri_count(self) -> int:
        return len(self.tri_indices)


@njit(cache=True)
def _greedy_colors(elements: np.ndarray, particle_count: int) -> np.ndarray:
    """Greedy colouring: each element takes the lowest colour none of its particles has yet."""
    words = 4  # up to 256 colours
    used = np.zeros((particle_count, words), np.uint64)
    colors = np.empty(elements.shape[0], np.int64)
    for e in range(elements.shape[0]):
        mask = np.zeros(words, np.uint64)
        for k in range(elements.shape[1]):
            for w in range(words):
                mask[w] |= used[elements[e, k], w]
        color = -1
        for w in range(words):
            if mask[w] != np.uint64(0xFFFFFFFFFFFFFFFF):
                for b in range(64):
                    if (mask[w] >> np.uint64(b)) & np.uint64(1) == 0:
                        color = w * 64 + b
                        break
                break
        if color < 0:
            raise ValueError("more than 256 colours needed: a vertex has too many neighbours")
        for k in range(elements.shape[1]):
            used[elements[e, k], color // 64] |= np.uint64(1) << np.uint64(color % 64)
        colors[e] = color
    return colors


def color_blocks(
    elements: np.ndarray, particle_count: int, colors: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour layout of elements (E, k), in the format of `block_elements`: the elements are
    coloured greedily in input order unless colors (E,) gives their colours (no two elements of
    one colour may share a particle), and each colour is cut into blocks of COLOR_BLOCK_SIZE
    elements, which run in parallel."""
    if len(elements) == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64)
    if colors is None:
        colors = _greedy_colors(np.ascontiguousarray(elements, dtype=np.int64), particle_count)
    order = np.argsort(colors, kind="stable")
    counts = np.bincount(colors)
    block_offsets, color_offsets = [0], [0]
    for count in counts:
        start = block_offsets[-1]
        block_offsets.extend(
            start + np.minimum(np.arange(COLOR_BLOCK_SIZE, count + COLOR_BLOCK_SIZE, COLOR_BLOCK_SIZE), count)
        )
        color_offsets.append(len(block_offsets) - 1)
    return order, np.asarray(block_offsets, np.int64), np.asarray(color_offsets, np.int64)


def grid_directions(indices: np.ndarray, nx: int) -> tuple[np.ndarray, np.ndarray]:
    """For springs (S, 2) of a grid with nx vertices along x: (start, slot), each (S,) int64. The
    spring leaves vertex start in the direction GRID_DIRECTIONS[slot] (the end from which it
    points to +z, or to +x along a row); slot is -1 for a spring of no grid direction."""
    indices = np.asarray(indices, np.int64).reshape(-1, 2)
    i, j = indices % nx, indices // nx
    di, dj = i[:, 1] - i[:, 0], j[:, 1] - j[:, 0]
    flip = (dj < 0) | ((dj == 0) & (di < 0))
    start = np.where(flip, indices[:, 1], indices[:, 0])
    di, dj = np.where(flip, -di, di), np.where(flip, -dj, dj)
    slot = np.full(len(indices), -1, np.int64)
    for s, (a, b) in enumerate(GRID_DIRECTIONS):
        slot[(di == a) & (dj == b)] = s
    return start, slot


def grid_spring_colors(indices: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray | None:
    """Colours (S,) of a grid's stretch and shear springs (S, 2): 2 s + p for the direction
    GRID_DIRECTIONS[s] (s < 4), with p the parity of the start's column along x and of its row
    otherwise (`grid_directions`). None when a spring is not a grid neighbour pair of those four
    directions."""
    nx = grid_shape[0]
    start, slot = grid_directions(indices, nx)
    if len(slot) and not ((slot >= 0) & (slot < 4)).all():
        return None
    parity = np.where(slot == 0, start % nx, start // nx) % 2
    return 2 * slot + parity


def grid_rows(
    grid_shape: tuple[int, int], indices: np.ndarray, values: list[np.ndarray], directions: int, dtype
) -> tuple[np.ndarray, ...] | None:
    """Per-spring values in the grid-stencil layout, or None when the springs are not a grid's.

    indices (S, 2): springs of the grid; values: arrays (S,) of per-spring parameters; the
    springs must take the first `directions` of GRID_DIRECTIONS. Returns (offsets (directions,)
    uint64, then one (directions, V) array of dtype per entry of values): the spring of direction s
    from vertex p goes to p + offsets[s], with its values at [s, p]; zero where p has no spring
    that way (borders). None when a spring is of no such direction, or two springs share a
    direction and vertex.
    """
    nx, nz = grid_shape
    n = nx * nz
    start, slot = grid_directions(indices, nx)
    if ((slot < 0) | (slot >= directions)).any():
        return None
    key = slot * n + start
    if len(np.unique(key)) != len(key):
        return None
    out = [np.zeros((directions, n), dtype) for _ in values]
    for array, value in zip(out, values, strict=True):
        array.reshape(-1)[key] = value
    offsets = np.asarray([a + b * nx for a, b in GRID_DIRECTIONS[:directions]], np.uint64)
    return (offsets, *out)


def particle_strips(rest_q: np.ndarray) -> np.ndarray:
    """Strip index of every particle, shape (V,), int64: the particles sorted along the longest
    side of the rest shape's bounding box (ties in index order, so a grid's strips are runs of
    whole rows when the sides are equal: the last of the longest axes is taken), cut into
    round(sqrt(V) / BLOCK_STRIP_ROWS) strips of equal count."""
    n = len(rest_q)
    extent = np.ptp(rest_q, axis=0) if n else np.zeros(3)
    axis = 2 - int(np.argmax(extent[::-1]))
    strips = max(1, round(np.sqrt(n) / BLOCK_STRIP_ROWS))
    order = np.argsort(rest_q[:, axis], kind="stable")
    out = np.empty(n, np.int64)
    out[order] = np.arange(n) * strips // max(n, 1)
    return out


def block_elements(elements: np.ndarray, strips: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block layout of elements (E, k) over particles in strips (V,) (see the module docstring).

    An element belongs to the block (lowest strip, highest strip) of its particles. Blocks are
    coloured greedily in that order (a block takes the lowest colour none of its particles has
    yet); within a block the elements keep their input order.

    Returns (order, block_offsets, block_color_offsets): `elements[order]` is the new layout,
    block b spans block_offsets[b]:block_offsets[b+1] of it and colour c the blocks
    block_color_offsets[c]:block_color_offsets[c+1].
    """
    if len(elements) == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64)
    elements = np.ascontiguousarray(elements, dtype=np.int64)
    element_strips = strips[elements]
    keys = np.stack([element_strips.min(axis=1), element_strips.max(axis=1)], axis=1)
    block_keys, block_of = np.unique(keys, axis=0, return_inverse=True)
    block_of = block_of.reshape(-1)
    used = np.zeros((len(strips), BLOCK_COLORS_MAX), bool)
    block_color = np.empty(len(block_keys), np.int64)
    by_block = np.argsort(block_of, kind="stable")
    starts = np.searchsorted(block_of[by_block], np.arange(len(block_keys) + 1))
    for b in range(len(block_keys)):
        particles = np.unique(elements[by_block[starts[b] : starts[b + 1]]])
        free = np.flatnonzero(~used[particles].any(axis=0))
        if len(free) == 0:
            raise ValueError(f"more than {BLOCK_COLORS_MAX} block colours needed")
        block_color[b] = free[0]
        used[particles, free[0]] = True
    # Blocks in (colour, key) order; elements by block, then in input order.
    block_rank = np.empty(len(block_keys), np.int64)
    block_rank[np.lexsort((np.arange(len(block_keys)), block_color))] = np.arange(len(block_keys))
    rank_of = block_rank[block_of]
    order = np.argsort(rank_of, kind="stable")
    block_offsets = np.searchsorted(rank_of[order], np.arange(len(block_keys) + 1)).astype(np.int64)
    color_offsets = np.searchsorted(np.sort(block_color), np.arange(block_color.max() + 2)).astype(np.int64)
    return order, block_offsets, color_offsets


@njit(cache=True)
def _rest_angles(q: np.ndarray, quads: np.ndarray) -> np.ndarray:
    out = np.empty(quads.shape[0])
    for e in range(quads.shape[0]):
        a, b, c, d = quads[e, 0], quads[e, 1], quads[e, 2], quads[e, 3]
        out[e] = dihedral_angle(
            (q[a, 0], q[a, 1], q[a, 2]),
            (q[b, 0], q[b, 1], q[b, 2]),
            (q[c, 0], q[c, 1], q[c, 2]),
            (q[d, 0], q[d, 1], q[d, 2]),
        )
    return out


def _bend_weights(q: np.ndarray, quads: np.ndarray, rest_angle: np.ndarray) -> np.ndarray:
    """Quadratic bending weights (see the module docstring), shape (B, 4), float64: with the edge
    e = x1 - x0 and the wings x2 (triangle A), x3 (triangle B), Bergou et al.'s
    K = (c03 + c04, c01 + c02, -c01 - c03, -c02 - c04), c0k and c1k the cotangents of the angles at
    x0 and x1 of the wing's triangle, divided by |e|; zero rows for hinges that are not flat."""
    x0, x1, x2, x3 = (q[quads[:, k]] for k in range(4))

    def cot(u, v):
        cross = np.linalg.norm(np.cross(u, v), axis=1)
        return np.einsum("ij,ij->i", u, v) / np.where(cross > 0.0, cross, np.inf)

    e = x1 - x0
    c01, c02 = cot(e, x2 - x0), cot(e, x3 - x0)
    c03, c04 = cot(-e, x2 - x1), cot(-e, x3 - x1)
    weights = np.stack([c03 + c04, c01 + c02, -c01 - c03, -c02 - c04], axis=1)
    weights /= np.linalg.norm(e, axis=1)[:, None]
    weights[np.abs(rest_angle) > BEND_FLAT_ANGLE] = 0.0
    return weights


def build_model(
    topology: ClothTopology,
    material: Material,
    *,
    pinned: np.ndarray | None = None,
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0),
    dtype: np.dtype | type = np.float32,
) -> Model:
    """Turn cloth geometry and a material into the solver's arrays (see the module docstring)."""
    q = topology.rest_q
    n = len(q)
    if material.particle_mass is None:
        mass = material.density * topology.vertex_area
    else:  # the discrete model given directly (`clothsim.materials.DISCRETE_FIELDS`)
        mass = np.full(n, float(material.particle_mass))
    inv_mass = 1.0 / mass
    if pinned is not None and len(pinned):
        inv_mass[np.asarray(pinned, dtype=np.int64)] = 0.0

    e, g = material.stretch_stiffness, material.shear_stiffness
    stretch_modulus = e if topology.shear_in_stretch else e - g
    springs = np.concatenate([topology.stretch_indices, topology.shear_indices])
    k = np.concatenate([topology.stretch_weight * stretch_modulus, topology.shear_weight * g])
    grid_colors = None if topology.grid_shape is None else grid_spring_colors(springs, topology.grid_shape)
    order, spring_blocks, spring_block_colors = color_blocks(springs, n, grid_colors)
    springs, k = springs[order], k[order]
    rest = np.linalg.norm(q[springs[:, 1]] - q[springs[:, 0]], axis=1)

    bsprings = topology.bend_spring_indices
    h = topology.bend_spring_half_length
    kb = 9.0 * material.bend_stiffness / (h**4 * BEND_REFERENCE_CURVATURE**2)
    brest = np.linalg.norm(q[bsprings[:, 1]] - q[bsprings[:, 0]], axis=1)
    c, cb = material.internal_damping * k, material.internal_damping * kb
    damping_time = float(material.internal_damping)
    if material.spring_stiffness is not None:  # every spring given directly in N/m, N s/m
        k, kb = np.full(len(k), material.spring_stiffness), np.full(len(kb), material.spring_stiffness)
        damping = material.spring_damping or 0.0
        c, cb = np.full(len(k), damping), np.full(len(kb), damping)
        damping_time = damping / material.spring_stiffness  # the same Rayleigh ratio c / k

    quads = topology.bend_indices
    qorder, bend_blocks, bend_block_colors = block_elements(quads, particle_strips(q))
    quads = quads[qorder]
    kq = material.bend_stiffness * topology.bend_weight[qorder]
    rest_angle = _rest_angles(q, quads)

    return Model(
        particle_count=n,
        particle_rest_q=q.astype(dtype),
        particle_mass=mass.astype(dtype),
        particle_inv_mass=inv_mass.astype(dtype),
        tri_indices=np.ascontiguousarray(topology.tri_indices, np.int32),
        spring_indices=np.ascontiguousarray(springs, np.int32),
        spring_rest_length=rest.astype(dtype),
        spring_stiffness=k.astype(dtype),
        spring_damping=c.astype(dtype),
        spring_block_offsets=spring_blocks,
        spring_block_color_offsets=spring_block_colors,
        bend_spring_indices=np.ascontiguousarray(bsprings, np.int32),
        bend_spring_rest_length=brest.astype(dtype),
        bend_spring_stiffness=kb.astype(dtype),
        bend_spring_damping=cb.astype(dtype),
        bend_indices=np.ascontiguousarray(quads, np.int32),
        bend_rest_angle=rest_angle.astype(dtype),
        bend_stiffness=kq.astype(dtype),
        bend_weights=_bend_weights(q, quads, rest_angle).astype(dtype),
        bend_block_offsets=bend_blocks,
        bend_block_color_offsets=bend_block_colors,
        gravity=np.asarray(gravity, np.float64),
        drag=float(material.damping),
        damping_time=damping_time,
        thickness=float(material.thickness),
        material=material,
        grid_shape=topology.grid_shape,
    )
