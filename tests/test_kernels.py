"""The solver kernels against slow, obviously correct references.

- The dihedral angle's analytic gradient against central finite differences.
- The quadratic bending weights against the geometry of a folding hinge.
- The flat hinges' bending factors (`flat_bending_factors`) against the XPBD denominator.
- One XPBD substep and one mass-spring substep of a small cloth touching a sphere, against plain
  NumPy/Python re-implementations in float64: serial Gauss-Seidel in the model's stored order (the
  order the block layout processes the constraints in: blocks of one colour share no particle, so
  running them in parallel gives the same result as running them one after the other), and
  Coulomb friction on the sphere. The kernels run once in float64 (they must agree to rounding of
  order 1e-16 relative) and once in float32 (they must agree to float32 rounding).
- The XPBD grid stencil against the block layout on grids large enough for its parallel rows,
  and the grid's structural colours (no two springs of a colour share a particle).
- The parallel kernels give bitwise the same result on one thread and on several.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from conftest import hand_topology, small_scene

import clothsim
from clothsim.cloth import grid_cloth
from clothsim.constraints import dihedral_angle, dihedral_angle_and_gradient
from clothsim.materials import Material
from clothsim.model import BEND_FLAT_ANGLE, build_model, grid_directions
from clothsim.scene import SolverName, SphereSpec
from clothsim.solvers.common import (
    NORMALS_PARALLEL_MIN,
    accumulate_vertex_normals,
    normal_gather,
    scatter_vertex_normals,
)
from clothsim.solvers.xpbd import (
    STENCIL_PARALLEL_MIN,
    STENCIL_ROW_COLORS,
    STENCIL_TILE_ROWS,
    XPBDSolver,
    flat_bending_factors,
    skewed_rows,
    solve_distance_constraints,
    solve_distance_stencil,
)

RADIUS = 0.3
FRICTION = 0.5
FLOAT32_ULP = 2.0**-23


# --------------------------------------------------------------------------------------------
# Dihedral gradient


def _random_hinges(rng, count):
    """Well-conditioned random hinges: edge and wings of length ~1, no near-degenerate triangle
    (area > 0.05) and no angle near +-pi (where the angle wraps and a difference quotient across
    the cut is meaningless)."""
    out = []
    while len(out) < count:
        x = rng.normal(size=(4, 3))
        n1 = np.cross(x[1] - x[0], x[2] - x[0])
        n2 = np.cross(x[3] - x[0], x[1] - x[0])
        if min(np.linalg.norm(n1), np.linalg.norm(n2)) < 0.1:
            continue
        if abs(dihedral_angle(*map(tuple, x))) > 3.0:
            continue
        out.append(x)
    return out


def test_dihedral_angle_matches_the_angle_between_the_normals():
    """|theta| is the angle between the two triangles' normals, and the sign is that of
    (n1 x n2) . e (the convention of `clothsim.constraints`)."""
    for x in _random_hinges(np.random.default_rng(1), 50):
        e = x[1] - x[0]
        n1 = np.cross(e, x[2] - x[0])
        n2 = np.cross(x[3] - x[0], e)
        cos = n1 @ n2 / (np.linalg.norm(n1) * np.linalg.norm(n2))
        expected = math.copysign(math.acos(np.clip(cos, -1, 1)), np.cross(n1, n2) @ e)
        # acos is ill-conditioned near 0 and pi: its error is eps / sin(theta) ~ 1e-16 / 1e-3.
        assert dihedral_angle(*map(tuple, x)) == pytest.approx(expected, abs=1e-10)


def test_dihedral_gradient_matches_central_differences():
    """d theta / d x_k against (theta(x + h e) - theta(x - h e)) / 2h.

    Central differences err by h^2 theta''' / 6 (~1e-12 for h = 1e-6 on a hinge of size ~1) plus
    rounding eps |theta| / h (~1e-10): 1e-7 leaves a wide margin and still catches any wrong term
    (a sign or a missing factor is an O(1) error)."""
    h = 1e-6
    for x in _random_hinges(np.random.default_rng(2), 100):
        theta0 = dihedral_angle(*map(tuple, x))
        ok, c, *grads = dihedral_angle_and_gradient(*map(tuple, x), 1.0, 0.0)
        assert ok
        assert c == pytest.approx(theta0, abs=1e-14)
        for k in range(4):
            for d in range(3):
                xp, xm = x.copy(), x.copy()
                xp[k, d] += h
                xm[k, d] -= h
                fd = (dihedral_angle(*map(tuple, xp)) - dihedral_angle(*map(tuple, xm))) / (2 * h)
                assert grads[k][d] == pytest.approx(fd, abs=1e-7)


def test_dihedral_constraint_is_wrapped_relative_to_the_rest_angle():
    """C = theta - theta0 mapped into (-pi, pi]: a hinge at 3 rad with rest angle -3 rad is
    2 pi - 6 = 0.283 rad from rest, not 6 rad."""
    x = _random_hinges(np.random.default_rng(3), 1)[0]
    theta = dihedral_angle(*map(tuple, x))
    for rest in (-3.0, -1.0, 0.5, 3.0):
        _, c, *_ = dihedral_angle_and_gradient(*map(tuple, x), math.cos(rest), math.sin(rest))
        expected = (theta - rest + math.pi) % (2 * math.pi) - math.pi
        assert c == pytest.approx(expected, abs=1e-12)


# --------------------------------------------------------------------------------------------
# Reference substeps (float64, plain loops)


def _normals(q, tris):
    """Area-weighted unit vertex normals."""
    n = np.zeros_like(q)
    face = np.cross(q[tris[:, 1]] - q[tris[:, 0]], q[tris[:, 2]] - q[tris[:, 0]])
    for k in range(3):
        np.add.at(n, tris[:, k], face)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _predict(model, q, qd, accel, dt):
    """v' = v + dt a, then v'_n *= exp(-drag dt); x' = x + dt v' (pinned particles keep v)."""
    free = model.particle_inv_mass > 0
    v = qd.copy()
    v[free] += dt * accel[free]
    n = _normals(q, model.tri_indices)
    vn = np.einsum("ij,ij->i", v, n)
    v[free] -= (1 - math.exp(-model.drag * dt)) * vn[free, None] * n[free]
    return q + dt * v, v


def _hinge_angle(x0, x1, x2, x3):
    e = x1 - x0
    n1 = np.cross(e, x2 - x0)
    n2 = np.cross(x3 - x0, e)
    return math.atan2(np.cross(n1, n2) @ e / np.linalg.norm(e), n1 @ n2)


def _resolve_sphere(q_prev, x, inv_mass, reach):
    """The lecture's projection onto the sphere offset by the reach, with Coulomb friction in
    position form on the substep's displacement (the sphere is at rest at the origin): the
    tangential displacement is removed while it is below mu times the normal correction, else
    shortened by mu times it; then, on the curved surface, pushed out along the normal again."""
    x = x.copy()
    for i in range(len(x)):
        r = np.linalg.norm(x[i])
        depth = reach - (r - RADIUS)
        if inv_mass[i] == 0 or depth <= 0:
            continue
        n = x[i] / r
        x[i] += depth * n
        disp = x[i] - q_prev[i]
        tangential = disp - (disp @ n) * n
        slip = np.linalg.norm(tangential)
        limit = FRICTION * depth
        x[i] -= tangential if slip <= limit else tangential * (limit / slip)
        r = np.linalg.norm(x[i])
        if r - RADIUS < reach:
            x[i] += (reach - (r - RADIUS)) * x[i] / r
    return x


def _cotangent_weights(x0, x1, x2, x3):
    """Bergou et al. 2006's weights of the hinge (edge x0-x1, wings x2, x3) divided by |e|, from
    the angles of its two triangles (the model computes them from dot and cross products)."""

    def angle(at, a, b):
        u, v = a - at, b - at
        return math.acos(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))

    c01, c02 = 1 / math.tan(angle(x0, x1, x2)), 1 / math.tan(angle(x0, x1, x3))
    c03, c04 = 1 / math.tan(angle(x1, x0, x2)), 1 / math.tan(angle(x1, x0, x3))
    return np.array([c03 + c04, c01 + c02, -c01 - c03, -c02 - c04]) / np.linalg.norm(x1 - x0)


def reference_xpbd_substep(model, q, qd, dt, stretch_iterations):
    """One XPBD substep (Macklin et al. 2016, eqs. 18 and 26; Macklin et al. 2019): predict,
    `stretch_iterations` serial Gauss-Seidel sweeps over the distance constraints with the
    multipliers accumulated, one over the bending constraints, sphere contact,
    v = (x - x_prev) / dt. A hinge the model marks flat (a nonzero row of `bend_weights`) has the
    quadratic constraint C = sum_i w_i x_i with weights from `_cotangent_weights` of the rest
    shape, one multiplier per component; any other the dihedral angle, its gradient by central
    differences (independent of the kernel's analytic one)."""
    w = model.particle_inv_mass.astype(np.float64)
    gravity = np.broadcast_to(model.gravity, q.shape)
    x, _ = _predict(model, q, qd, gravity, dt)
    gamma = model.damping_time / dt
    lam = np.zeros(model.spring_count)
    for _ in range(stretch_iterations):
        for s, (i, j) in enumerate(model.spring_indices):
            k = float(model.spring_stiffness[s])
            if w[i] + w[j] == 0 or k <= 0:
                continue
            d = x[j] - x[i]
            length = np.linalg.norm(d)
            grad = d / length
            alpha = 1.0 / (k * dt * dt)
            c_dot = grad @ ((x[j] - q[j]) - (x[i] - q[i]))
            c = length - float(model.spring_rest_length[s])
            dl = -(c + alpha * lam[s] + gamma * c_dot) / ((1 + gamma) * (w[i] + w[j]) + alpha)
            lam[s] += dl
            x[i] -= w[i] * dl * grad
            x[j] += w[j] * dl * grad
    h = 1e-7
    rest = model.particle_rest_q.astype(np.float64)
    for e, idx in enumerate(model.bend_indices):
        k = float(model.bend_stiffness[e])
        if k <= 0 or w[idx].sum() == 0:
            continue
        alpha = 1.0 / (k * dt * dt)
        if np.any(model.bend_weights[e] != 0):
            kw = _cotangent_weights(*rest[idx])
            c = kw @ x[idx]
            c_dot = c - kw @ q[idx]
            gwg = np.sum(w[idx] * kw * kw)
            dl = -(c + gamma * c_dot) / ((1 + gamma) * gwg + alpha)
            x[idx] += (w[idx] * kw)[:, None] * dl[None, :]
            continue
        c = _hinge_angle(*x[idx]) - float(model.bend_rest_angle[e])
        c = (c + math.pi) % (2 * math.pi) - math.pi
        grad = np.zeros((4, 3))
        for a in range(4):
            for b in range(3):
                xp, xm = x[idx].copy(), x[idx].copy()
                xp[a, b] += h
                xm[a, b] -= h
                grad[a, b] = (_hinge_angle(*xp) - _hinge_angle(*xm)) / (2 * h)
        c_dot = np.sum(grad * (x[idx] - q[idx]))
        gwg = np.sum(w[idx] * np.sum(grad * grad, axis=1))
        dl = -(c + gamma * c_dot) / ((1 + gamma) * gwg + alpha)
        x[idx] += w[idx, None] * grad * dl
    x = _resolve_sphere(q, x, w, model.thickness)
    return x, (x - q) / dt


def reference_mass_spring_substep(model, q, qd, dt):
    """One semi-implicit Euler substep of the spring-damper cloth (Provot 1995): forces summed
    spring by spring, a = f / m + g, predict, sphere contact, and the velocity of a particle the
    contact moved = its displacement / dt."""
    w = model.particle_inv_mass.astype(np.float64)
    force = np.zeros_like(q)
    for indices, rest, stiffness, damping in (
        (model.spring_indices, model.spring_rest_length, model.spring_stiffness, model.spring_damping),
        (
            model.bend_spring_indices,
            model.bend_spring_rest_length,
            model.bend_spring_stiffness,
            model.bend_spring_damping,
        ),
    ):
        for s, (i, j) in enumerate(indices):
            d = q[j] - q[i]
            length = np.linalg.norm(d)
            u = d / length
            f = stiffness[s] * (length - rest[s]) + damping[s] * (u @ (qd[j] - qd[i]))
            force[i] += f * u
            force[j] -= f * u
    accel = force * w[:, None] + model.gravity
    x, v = _predict(model, q, qd, accel, dt)
    resolved = _resolve_sphere(q, x, w, model.thickness)
    moved = np.any(resolved != x, axis=1)
    v[moved] = (resolved[moved] - q[moved]) / dt
    return resolved, v


# --------------------------------------------------------------------------------------------
# Quadratic bending weights


def _hinge_model(x):
    """The model of one hinge (edge x0-x1, wings x2, x3), built through an OBJ-like topology."""
    topology = hand_topology(x, [[0, 1, 2], [1, 0, 3]], bend=[[0, 1, 2, 3]])
    return build_model(topology, Material(), dtype=np.float64)


def _random_flat_hinge(rng):
    """A hinge in the plane y = 0 with wings on both sides of its edge, no angle below 20 deg."""
    while True:
        x = np.zeros((4, 3))
        x[1, 0] = rng.uniform(0.5, 1.5)
        x[2, [0, 2]] = rng.uniform(-0.5, 1.5), rng.uniform(0.3, 1.0)
        x[3, [0, 2]] = rng.uniform(-0.5, 1.5), -rng.uniform(0.3, 1.0)
        angles = []
        for tri in ((0, 1, 2), (0, 1, 3)):
            for k in range(3):
                a, b, c = x[tri[k]], x[tri[(k + 1) % 3]], x[tri[(k + 2) % 3]]
                u, v = b - a, c - a
                angles.append(math.acos(u @ v / np.linalg.norm(u) / np.linalg.norm(v)))
        if min(angles) > math.radians(20):
            return x


def test_quadratic_bending_measures_the_fold_and_ignores_in_plane_motion():
    """For a flat hinge, C = sum_i w_i x_i is zero for any affine in-plane map (the cotangent
    Laplacian is exact on linear functions, and sum_i w_i = 0) and has length 2 sin(theta / 2)
    when the wing x3 rotates by theta about the edge (an isometric fold: only x3 moves, by
    2 sin(theta / 2) h_B, and w_3 = -1 / h_B). 1e-12: float64 rounding of terms of order 1."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = _random_flat_hinge(rng)
        w = _hinge_model(x).bend_weights[0]
        assert np.allclose(w, _cotangent_weights(*x), rtol=1e-12, atol=0)
        stretch = np.array([[1.3, 0.0, 0.2], [0.0, 1.0, 0.0], [-0.1, 0.0, 0.8]])  # in the plane y = 0
        assert np.abs(w @ (x @ stretch.T + rng.normal(size=3))).max() < 1e-12
        for theta in (0.01, 0.5, 1.5, 3.0):
            c, s = math.cos(theta), math.sin(theta)
            folded = x.copy()
            folded[3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ x[3]
            assert np.linalg.norm(w @ folded) == pytest.approx(2 * math.sin(theta / 2), rel=1e-12)


def test_hinges_curved_at_rest_keep_the_dihedral_model():
    """A hinge whose rest angle exceeds BEND_FLAT_ANGLE gets a zero row of weights."""
    x = _random_flat_hinge(np.random.default_rng(5))
    for theta, flat in ((0.5 * BEND_FLAT_ANGLE, True), (2 * BEND_FLAT_ANGLE, False), (0.8, False)):
        bent = x.copy()
        bent[3] = (
            np.array(
                [[1, 0, 0], [0, math.cos(theta), -math.sin(theta)], [0, math.sin(theta), math.cos(theta)]]
            )
            @ x[3]
        )
        assert bool(np.any(_hinge_model(bent).bend_weights[0] != 0)) is flat


# --------------------------------------------------------------------------------------------
# Kernels against the references


def _touching_cloth(solver, precision):
    """A 6x6 cloth, 10 cm wide, its middle 0.5 mm above the sphere's reach (the thickness), its
    particles jittered by 0.3 mm (so that every spring and hinge is off its rest state) and moving
    down at 1.5 m/s and sideways: in the substep (2.5 mm of motion) the middle particles reach the
    sphere, some stick and some slide. One corner pinned."""
    scene = small_scene(
        solver=solver,
        resolution=6,
        size=0.1,
        center=(0.0, RADIUS + 0.0042, 0.0),
        colliders=(SphereSpec(radius=RADIUS, friction=FRICTION),),
        precision=precision,
        substeps=20,
        self_collision=False,
        pinned=("corner-x0z0",),
    )
    sim = clothsim.Simulation(scene)
    rng = np.random.default_rng(7)
    q = sim.state.particle_q.astype(np.float64) + rng.normal(scale=3e-4, size=sim.state.particle_q.shape)
    qd = np.tile([0.1, -1.5, 0.0], (len(q), 1)) + rng.normal(scale=0.1, size=q.shape)
    q[sim.pinned] = sim.state.particle_q[sim.pinned]
    qd[sim.pinned] = 0.0
    sim.state.particle_q[:] = q
    sim.state.particle_qd[:] = qd
    # Start from the values the kernel sees (rounded to its precision).
    return sim, sim.state.particle_q.astype(np.float64), sim.state.particle_qd.astype(np.float64)


def _tolerances(precision, q, dt):
    """Position and velocity tolerances [m], [m/s].

    float64: the kernels and the reference do the same arithmetic in a different order, and the
    reference's bending gradient is a central difference (relative error ~1e-9 on corrections of
    ~1e-5 m): 1e-12 m. float32: each position is rounded to an ulp of |x| (2^-23 * 0.31 m =
    3.7e-8 m) at every write; a particle takes part in ~20 constraints per sweep, each of which
    rounds its position again and passes its rounding on to its neighbours through C, so we allow
    64 ulps of the largest coordinate. Velocities are position differences over dt."""
    if precision == "float64":
        atol = 1e-12
    else:
        atol = 64 * FLOAT32_ULP * float(np.abs(q).max())
    return atol, atol / dt


def _on_the_sphere(sim, x):
    """Particles the contact left on the offset surface (to 1 um: the friction step moves them
    along the tangent, off the curved surface by up to |t|^2 / 2r)."""
    return np.sum(np.abs(np.linalg.norm(x, axis=1) - RADIUS - sim.model.thickness) < 1e-6)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("stretch_iterations, hinges", [(1, "flat"), (2, "flat"), (3, "mixed")])
def test_xpbd_substep_matches_the_reference(precision, stretch_iterations, hinges):
    """Two substeps, each against the reference from the kernel's previous state. The grid's
    hinges are all flat at rest (quadratic bending); "mixed" marks every other one as not flat,
    so that the kernel's dihedral branch runs next to the quadratic one."""
    sim, q, qd = _touching_cloth(SolverName.XPBD, precision)
    sim.solver.stretch_iterations = stretch_iterations
    if hinges == "mixed":
        sim.model.bend_weights[::2] = 0.0
    dt = sim.frame_dt / sim.substeps
    atol, vtol = _tolerances(precision, q, dt)
    for _ in range(2):
        x_ref, v_ref = reference_xpbd_substep(sim.model, q, qd, dt, stretch_iterations)
        sim.substep()
        # the case is not trivial: the sphere moved some particles, and the constraints moved all
        assert _on_the_sphere(sim, x_ref) >= 2
        np.testing.assert_allclose(sim.state.particle_q, x_ref, rtol=0, atol=atol)
        np.testing.assert_allclose(sim.state.particle_qd, v_ref, rtol=0, atol=vtol)
        q = sim.state.particle_q.astype(np.float64)
        qd = sim.state.particle_qd.astype(np.float64)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_xpbd_substeps_of_changing_length_match_the_reference(precision):
    """The flat hinges' factors depend on the substep's length (`flat_bending_factors`): a substep
    of another length than the one before must use its own. Three substeps, of dt, dt / 3 and dt
    again, each against the reference."""
    sim, q, qd = _touching_cloth(SolverName.XPBD, precision)
    dt = sim.frame_dt / sim.substeps
    for step in (dt, dt / 3, dt):
        atol, vtol = _tolerances(precision, q, step)
        x_ref, v_ref = reference_xpbd_substep(sim.model, q, qd, step, sim.solver.stretch_iterations)
        sim.substep(step)
        np.testing.assert_allclose(sim.state.particle_q, x_ref, rtol=0, atol=atol)
        np.testing.assert_allclose(sim.state.particle_qd, v_ref, rtol=0, atol=vtol)
        q = sim.state.particle_q.astype(np.float64)
        qd = sim.state.particle_qd.astype(np.float64)


def test_flat_bending_factors_give_the_xpbd_denominator_and_skip_what_the_sweep_skips():
    """scale = w_i k_i and inv_den = 1 / ((1 + gamma) sum_i w_i k_i^2 + 1 / (k dt^2)) for a flat
    hinge; inv_den = 0 for a hinge that is not flat, has no stiffness or has only pinned
    vertices."""
    indices = np.array([[0, 1, 2, 3]] * 4)
    weights = np.array([[1.0, 2.0, -1.5, -1.5]] * 3 + [[0.0, 0.0, 0.0, 0.0]])
    stiffness = np.array([2e-3, 0.0, 2e-3, 2e-3])
    inv_mass = np.array([10.0, 20.0, 30.0, 40.0])
    dt, damping_time = 1e-3, 2e-4
    scale, inv_den = flat_bending_factors(indices, inv_mass, weights, stiffness, damping_time, dt, np.float64)
    np.testing.assert_array_equal(scale[0], inv_mass * weights[0])
    gamma = damping_time / dt
    expected = 1.0 / ((1.0 + gamma) * np.sum(inv_mass * weights[0] ** 2) + 1.0 / (2e-3 * dt * dt))
    assert inv_den[0] == pytest.approx(expected, rel=1e-15)
    assert inv_den[1] == 0.0  # no stiffness
    assert inv_den[3] == 0.0  # not flat: the dihedral branch
    pinned = flat_bending_factors(indices, np.zeros(4), weights, stiffness, damping_time, dt, np.float32)
    assert pinned[1].dtype == np.float32 and not pinned[1].any()


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_mass_spring_substep_matches_the_reference(precision):
    sim, q, qd = _touching_cloth(SolverName.MASS_SPRING, precision)
    dt = sim.frame_dt / sim.substeps
    x_ref, v_ref = reference_mass_spring_substep(sim.model, q, qd, dt)
    sim.substep()
    atol, vtol = _tolerances(precision, q, dt)
    assert _on_the_sphere(sim, x_ref) >= 2
    np.testing.assert_allclose(sim.state.particle_q, x_ref, rtol=0, atol=atol)
    np.testing.assert_allclose(sim.state.particle_qd, v_ref, rtol=0, atol=vtol)


@pytest.mark.parametrize("solver", [SolverName.XPBD, SolverName.MASS_SPRING])
def test_result_does_not_depend_on_the_thread_count(solver):
    """Blocks of one colour share no particle and each block runs serially in a fixed order, so
    the parallel kernels give bitwise the same substep on one thread as on several."""
    results = []
    threads = numba.get_num_threads()
    try:
        for n in (1, max(2, threads)):
            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
            sim, _, _ = _touching_cloth(solver, "float32")
            sim.solver.launch.forced = n > 1  # parallel launches on several threads, not the chooser's pick
            for _ in range(3):
                sim.substep()
            results.append(sim.state.particle_q.tobytes() + sim.state.particle_qd.tobytes())
    finally:
        numba.set_num_threads(threads)
    assert results[0] == results[1]


# --------------------------------------------------------------------------------------------
# The XPBD grid stencil


def _jittered_grid(shape, precision):
    """A grid cloth of shape (nx, nz), 1 cm apart, with the whole first row and the two far
    corners pinned (so some springs join two pinned particles), its positions jittered by 3 mm
    (30 % of the spacing: every spring is off its rest length) and the substep's start 1 mm
    away."""
    nx, nz = shape
    topology = grid_cloth(((nx - 1) * 0.01, (nz - 1) * 0.01), shape, (0.0, 0.5, 0.0))
    pinned = np.concatenate([[nx * (nz - 1), nx * nz - 1], np.arange(nx)])
    model = build_model(topology, Material(), pinned=pinned, dtype=np.dtype(precision))
    rng = np.random.default_rng(11)
    q = (model.particle_rest_q + rng.normal(scale=3e-3, size=model.particle_rest_q.shape)).astype(model.dtype)
    q_prev = (q + rng.normal(scale=1e-3, size=q.shape)).astype(model.dtype)
    return model, q, q_prev


def _stencil_sweeps(model, q, q_prev, iterations, dt, parallel=True):
    """The positions and the multipliers (4, V) after `solve_distance_stencil`."""
    solver = XPBDSolver(model, layout="stencil")
    nx, rows, rest, stiffness, lam, work = solver._stencil
    x = q.copy()
    solve_distance_stencil(
        x,
        q_prev,
        model.particle_inv_mass,
        rows,
        rest,
        stiffness,
        lam,
        work,
        nx,
        iterations,
        model.damping_time,
        dt,
        parallel,
    )
    return x, lam


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("shape", [(260, 140), (61, 37), (2, 5)])
def test_xpbd_grid_stencil_equals_the_block_layout(precision, shape):
    """Three Gauss-Seidel sweeps of the grid stencil against the model's blocks, the layout that
    the reference above checks: both sweep the same springs in the same colour order, with the
    same arithmetic per spring, so they agree to rounding (`_tolerances`). 260 x 140: an even nx
    (runs along x over several rows), in parallel tiles, the last of them longer; 61 x 37: an odd
    nx (one row per run) and an odd nz, in two tiles; 2 x 5: one spring per row along x, on the
    calling thread."""
    model, q, q_prev = _jittered_grid(shape, precision)
    nx, nz = shape
    if shape == (260, 140):
        assert nx * nz >= STENCIL_PARALLEL_MIN and nz % STENCIL_TILE_ROWS != 0
    if shape == (61, 37):
        assert nx * nz >= STENCIL_PARALLEL_MIN and nz // STENCIL_TILE_ROWS == 2
    if shape == (2, 5):
        assert nx * nz < STENCIL_PARALLEL_MIN
    dt = 1.0 / 900
    blocks = q.copy()
    lam_blocks = np.zeros(model.spring_count, model.dtype)
    solve_distance_constraints(
        blocks,
        q_prev,
        model.particle_inv_mass,
        model.spring_indices.astype(np.uint32),
        model.spring_rest_length,
        model.spring_stiffness,
        lam_blocks,
        model.damping_time,
        model.spring_block_offsets,
        model.spring_block_color_offsets,
        3,
        dt,
        True,
    )
    stencil, lam_stencil = _stencil_sweeps(model, q, q_prev, 3, dt)
    assert np.abs(blocks - q).max() > 1e-4  # the sweeps did move the particles
    atol, _ = _tolerances(precision, q, dt)
    np.testing.assert_allclose(stencil, blocks, rtol=0, atol=atol)
    # Each sweep changes a multiplier by -C / ((1 + gamma) w + alpha~) for C computed from
    # positions that agree to atol, so C to 2 atol: three sweeps bound the difference.
    start, slot = grid_directions(model.spring_indices, nx)
    i, j = model.spring_indices[:, 0], model.spring_indices[:, 1]
    w = (model.particle_inv_mass[i] + model.particle_inv_mass[j]).astype(np.float64)
    k = model.spring_stiffness.astype(np.float64)
    bound = 3 * 2 * atol / ((1 + model.damping_time / dt) * w + 1 / (k * dt * dt))
    live = w > 0
    assert np.all(np.abs(lam_stencil[slot, start] - lam_blocks)[live] <= bound[live])
    pinned = model.particle_inv_mass == 0
    np.testing.assert_array_equal(stencil[pinned], q[pinned])


@pytest.mark.parametrize("shape", [(64, 64), (61, 37), (2, 5), (3, 2)])
def test_grid_colours_share_no_particle(shape):
    """The grid's structural spring colours are valid Gauss-Seidel colours: within one, every
    particle belongs to one spring at most; and there are eight of them (four directions times two
    parities) at most."""
    topology = grid_cloth((1.0, 1.0), shape, (0.0, 0.0, 0.0))
    model = build_model(topology, Material())
    blocks, colors = model.spring_block_offsets, model.spring_block_color_offsets
    assert len(colors) - 1 <= 8
    for c in range(len(colors) - 1):
        springs = model.spring_indices[blocks[colors[c]] : blocks[colors[c + 1]]]
        assert len(np.unique(springs)) == springs.size


@pytest.mark.parametrize("shape", [(260, 140), (61, 37), (64, 32), (48, 47)])
def test_xpbd_grid_stencil_gives_the_same_bits_on_one_thread_and_several(shape):
    """The tiles of a sweep and then its seams give each spring the positions that the sweep
    colour by colour gives it, and the rows of a colour share no particle, so the parallel tiles
    give bitwise what one thread gives, and so does the serial path (parallel=False: the colours
    one after another in one call, no parallel launch). 260 x 140: eight tiles, six of them with
    two inner edges; 61 x 37: an odd nx and nz; 64 x 32: two tiles of 16 rows, the fewest
    particles that run in tiles; 48 x 47: two tiles, the second 31 rows. Tiles of at least
    2 STENCIL_ROW_COLORS rows keep two seams apart."""
    model, q, q_prev = _jittered_grid(shape, "float32")
    assert shape[0] * shape[1] >= STENCIL_PARALLEL_MIN and shape[1] >= 2 * STENCIL_TILE_ROWS
    assert STENCIL_TILE_ROWS >= 2 * STENCIL_ROW_COLORS
    threads = numba.get_num_threads()
    results = []
    try:
        for n, parallel in ((1, True), (max(2, threads), True), (max(2, threads), False)):
            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
            x, lam = _stencil_sweeps(model, q, q_prev, 2, 1.0 / 900, parallel)
            results.append(x.tobytes() + lam.tobytes())
    finally:
        numba.set_num_threads(threads)
    assert results[0] == results[1] == results[2]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("length", [1, 15, 16, 4097, 16385])
def test_skewed_rows_begin_on_cache_lines_an_odd_number_apart(dtype, length):
    """Every row of `skewed_rows` begins on a 64-byte line, the rows an odd number of lines apart:
    the first elements of 64 consecutive rows fall in 64 different sets of a cache with 64 sets
    of 64-byte lines."""
    a = skewed_rows(3, length, dtype)
    assert a.flags.c_contiguous and a.shape[0] == 3 and a.shape[1] >= length and not a.any()
    assert a.ctypes.data % 64 == 0
    lines, rest = divmod(a.strides[0], 64)
    assert rest == 0 and lines % 2 == 1
    assert a.shape[1] * a.itemsize - length * a.itemsize < 2 * 64
    sets = {(k * a.strides[0] // 64) % 64 for k in range(64)}
    assert len(sets) == 64


def test_xpbd_uses_the_stencil_for_a_grid_and_blocks_for_a_mesh():
    grid = build_model(grid_cloth((1.0, 1.0), (8, 6), (0.0, 0.0, 0.0)), Material())
    assert XPBDSolver(grid).layout == "stencil" and XPBDSolver(grid, layout="blocks").layout == "blocks"
    q = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1], [0.5, 0, 0.5]], float)
    mesh = build_model(hand_topology(q, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]), Material())
    assert XPBDSolver(mesh).layout == "blocks"
    with pytest.raises(ValueError, match="grid"):
        XPBDSolver(mesh, layout="stencil")


@pytest.mark.parametrize("precision", [np.float32, np.float64])
def test_parallel_vertex_normals_equal_the_serial_scatter(precision):
    """The parallel gather of vertex normals (a cloth of NORMALS_PARALLEL_MIN triangles or more)
    adds the same triangle normals in the same order as the serial scatter: the same bits, on a
    crumpled 100 x 100 grid (19 602 triangles)."""
    topology = grid_cloth((1.0, 1.0), (100, 100), (0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    q = (topology.rest_q + rng.normal(scale=0.004, size=topology.rest_q.shape)).astype(precision)
    tris = topology.tri_indices.astype(np.uint32)
    starts, incident, tri_normals = normal_gather(tris, len(q), precision)
    assert len(tris) >= NORMALS_PARALLEL_MIN and len(tri_normals) == len(tris)
    gathered = np.zeros_like(q)
    accumulate_vertex_normals(q, tris, gathered, starts, incident, tri_normals)
    scattered = np.zeros_like(q)
    scatter_vertex_normals(q, tris, scattered)
    assert np.array_equal(gathered, scattered)
    a, b, c = (q[tris[:, k]].astype(np.float64) for k in range(3))
    expected = np.zeros((len(q), 3))
    for k in range(3):
        np.add.at(expected, tris[:, k], np.cross(b - a, c - a))
    # Cross products of ~1.6e-4 m^2 (1 cm edges), summed six at a time: float32 rounds at ~1e-11.
    assert np.allclose(gathered, expected, rtol=0, atol=1e-9 if precision is np.float32 else 1e-15)
