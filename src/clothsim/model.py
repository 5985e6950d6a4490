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
- dihedral bending (XPBD): E = k (theta - theta0)^2 / 2 with k = B |e|^2 / (A1 + A2) (discrete
  shells, Grinspun et al. 2003; the constant makes a cylinder of curvature kappa store B kappa^2 / 2
  per unit area on a regular grid);
- bending springs (mass-spring): a spring across two edges of length 2h shortens by
  h^3 kappa^2 / 3 when the cloth bends to curvature kappa, so its energy is quartic in kappa; its
  stiffness 9 B / (h^4 kappa_ref^2) matches the continuum's B kappa^2 / 2 at the reference
  curvature kappa_ref and keeps the drape independent of the resolution (the energy per area
  k h^4 kappa^4 / 18 does not depend on h);
- damping: c = internal_damping * k for every spring (Rayleigh damping).

Springs and bending elements are stored sorted by colour: no two elements of one colour share a
particle, so a colour can be processed in parallel, in a fixed order, with no races.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from clothsim.cloth import ClothTopology
from clothsim.constraints import dihedral_angle
from clothsim.materials import Material

__all__ = ["Model", "build_model", "color_elements", "BEND_REFERENCE_CURVATURE"]

BEND_REFERENCE_CURVATURE = 20.0
"""Curvature [1/m] at which the mass-spring model's bending springs match the fabric's bending
rigidity (a 5 cm bend radius, typical of drapes and folds)."""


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
        spring_color_offsets: springs of colour c are [offsets[c], offsets[c+1]), int64.
        bend_spring_indices, bend_spring_rest_length, bend_spring_stiffness [N/m],
        bend_spring_damping [N s/m], bend_spring_color_offsets: bending springs (mass-spring).
        bend_indices: dihedral elements (edge v0, edge v1, wing A, wing B), shape (B, 4), int32.
        bend_rest_angle: rest dihedral angle [rad], shape (B,).
        bend_stiffness: hinge stiffness k [N m] of each element (energy k (theta - theta0)^2 / 2,
            theta in rad), shape (B,).
        bend_color_offsets: colour ranges of the dihedral elements.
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
    spring_color_offsets: np.ndarray
    bend_spring_indices: np.ndarray
    bend_spring_rest_length: np.ndarray
    bend_spring_stiffness: np.ndarray
    bend_spring_damping: np.ndarray
    bend_spring_color_offsets: np.ndarray
    bend_indices: np.ndarray
    bend_rest_angle: np.ndarray
    bend_stiffness: np.ndarray
    bend_color_offsets: np.ndarray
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


def color_elements(elements: np.ndarray, particle_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (order, offsets): `elements[order]` is sorted by colour, colour c spans
    offsets[c]:offsets[c+1], and no two elements of one colour share a particle."""
    if len(elements) == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64)
    colors = _greedy_colors(np.ascontiguousarray(elements, dtype=np.int64), particle_count)
    order = np.argsort(colors, kind="stable")
    offsets = np.zeros(colors.max() + 2, np.int64)
    np.add.at(offsets, colors + 1, 1)
    return order, np.cumsum(offsets)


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
    mass = material.density * topology.vertex_area
    inv_mass = 1.0 / mass
    if pinned is not None and len(pinned):
        inv_mass[np.asarray(pinned, dtype=np.int64)] = 0.0

    e, g = material.stretch_stiffness, material.shear_stiffness
    stretch_modulus = e if topology.shear_in_stretch else e - g
    springs = np.concatenate([topology.stretch_indices, topology.shear_indices])
    k = np.concatenate([topology.stretch_weight * stretch_modulus, topology.shear_weight * g])
    order, spring_offsets = color_elements(springs, n)
    springs, k = springs[order], k[order]
    rest = np.linalg.norm(q[springs[:, 1]] - q[springs[:, 0]], axis=1)

    bsprings = topology.bend_spring_indices
    h = topology.bend_spring_half_length
    kb = 9.0 * material.bend_stiffness / (h**4 * BEND_REFERENCE_CURVATURE**2)
    border, bend_spring_offsets = color_elements(bsprings, n)
    bsprings, kb = bsprings[border], kb[border]
    brest = np.linalg.norm(q[bsprings[:, 1]] - q[bsprings[:, 0]], axis=1)

    quads = topology.bend_indices
    qorder, bend_offsets = color_elements(quads, n)
    quads = quads[qorder]
    kq = material.bend_stiffness * topology.bend_weight[qorder]

    return Model(
        particle_count=n,
        particle_rest_q=q.astype(dtype),
        particle_mass=mass.astype(dtype),
        particle_inv_mass=inv_mass.astype(dtype),
        tri_indices=np.ascontiguousarray(topology.tri_indices, np.int32),
        spring_indices=np.ascontiguousarray(springs, np.int32),
        spring_rest_length=rest.astype(dtype),
        spring_stiffness=k.astype(dtype),
        spring_damping=(material.internal_damping * k).astype(dtype),
        spring_color_offsets=spring_offsets,
        bend_spring_indices=np.ascontiguousarray(bsprings, np.int32),
        bend_spring_rest_length=brest.astype(dtype),
        bend_spring_stiffness=kb.astype(dtype),
        bend_spring_damping=(material.internal_damping * kb).astype(dtype),
        bend_spring_color_offsets=bend_spring_offsets,
        bend_indices=np.ascontiguousarray(quads, np.int32),
        bend_rest_angle=_rest_angles(q, quads).astype(dtype),
        bend_stiffness=kq.astype(dtype),
        bend_color_offsets=bend_offsets,
        gravity=np.asarray(gravity, np.float64),
        drag=float(material.damping),
        damping_time=float(material.internal_damping),
        thickness=float(material.thickness),
        material=material,
        grid_shape=topology.grid_shape,
    )
