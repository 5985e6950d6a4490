"""The classic mass-spring reference problem (benchmarks/scenes/reference.toml), the scene keys
that express it (springs in N/m, particle masses in kg), and the fast mass-spring step on it.

- The scene builds exactly the stated springs, masses and pins.
- The discrete keys are validated like the rest of the scene.
- The grid-stencil and adjacency layouts of the mass-spring substep both equal a plain NumPy
  semi-implicit Euler spring step (tests/test_kernels.py checks the same solver with drag and
  sphere contact on a fabric material; this is the path of the reference problem: springs given
  directly, no colliders, no drag, and a cloth large enough for the parallel chunks).
- Statics: one cell hanging from its top edge settles where its springs carry its weight.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import clothsim
from clothsim.scene import Scene, SceneError
from clothsim.solvers.launch import (
    LAUNCH_PROBE_INTERVAL,
    LAUNCH_PROBE_INTERVAL_MAX,
    LAUNCH_PROBE_LENGTH,
    LAUNCH_PROBE_SPARE,
    LaunchChooser,
)
from clothsim.solvers.mass_spring import (
    STENCIL_CHUNK,
    STENCIL_PARALLEL_CHUNKS,
    MassSpringSolver,
)

REFERENCE = Path(__file__).resolve().parent.parent / "benchmarks" / "scenes" / "reference.toml"
SPACING = 0.1  # m
PARTICLE_MASS = 0.1  # kg
STIFFNESS = 1000.0  # N/m
DAMPING = 10.0  # N s/m
FLOAT32_EPS = 2.0**-23


def reference_scene(nx: int, nz: int | None = None, **simulation) -> Scene:
    """The reference problem with an nx x nz grid, spacing kept at 0.1 m."""
    base = clothsim.load_scene(REFERENCE)
    nz = nx if nz is None else nz
    cloth = replace(base.cloth, resolution=(nx, nz), size=((nx - 1) * SPACING, (nz - 1) * SPACING))
    return replace(base, cloth=cloth, simulation=replace(base.simulation, **simulation)).validated()


# --------------------------------------------------------------------------------------------
# The scene


def test_reference_scene_builds_exactly_the_stated_problem():
    n = 32
    sim = clothsim.Simulation(clothsim.load_scene(REFERENCE))
    m = sim.model
    assert m.particle_count == n * n
    assert sim.substeps == 16 and sim.frame_dt == pytest.approx(1 / 60) and sim.frame_count == 60
    assert sim.solver.name == "mass-spring" and sim.solver.layout == "stencil"
    np.testing.assert_array_equal(m.gravity, [0.0, -9.81, 0.0])
    assert m.drag == 0.0 and sim.scene.colliders == () and not sim.scene.cloth.self_collision
    # Stretch (n (n-1) along each axis), shear (two diagonals per cell), bend (skip-one along each).
    stretch, shear, bend = 2 * n * (n - 1), 2 * (n - 1) ** 2, 2 * n * (n - 2)
    assert m.spring_count == stretch + shear and len(m.bend_spring_indices) == bend
    rest = np.concatenate([m.spring_rest_length, m.bend_spring_rest_length])
    counts = {r: int(np.sum(np.isclose(rest, r, rtol=1e-6))) for r in (0.1, 0.1 * np.sqrt(2), 0.2)}
    assert counts == {0.1: stretch, 0.1 * np.sqrt(2): shear, 0.2: bend}
    for k in (m.spring_stiffness, m.bend_spring_stiffness):
        np.testing.assert_array_equal(k, np.float32(STIFFNESS))
    for c in (m.spring_damping, m.bend_spring_damping):
        np.testing.assert_array_equal(c, np.float32(DAMPING))
    np.testing.assert_array_equal(m.particle_mass, np.float32(PARTICLE_MASS))
    # The two corners of the first row (j = 0: indices 0 and n - 1) and nothing else.
    np.testing.assert_array_equal(np.flatnonzero(m.particle_inv_mass == 0), [0, n - 1])
    np.testing.assert_allclose(m.particle_inv_mass[1:-1][m.particle_inv_mass[1:-1] > 0], 1 / PARTICLE_MASS)
    q = m.particle_rest_q
    np.testing.assert_allclose(q[1] - q[0], [SPACING, 0, 0], atol=1e-6)
    np.testing.assert_allclose(q[n] - q[0], [0, 0, SPACING], atol=1e-6)


def test_reference_scene_round_trips():
    scene = clothsim.load_scene(REFERENCE)
    again = Scene.from_dict(scene.to_dict())
    assert again.to_dict() == scene.to_dict()
    assert again.cloth.resolved_material().spring_stiffness == STIFFNESS


@pytest.mark.parametrize(
    ("cloth", "simulation", "message"),
    [
        ({"spring_stiffness": -1.0}, {}, "spring_stiffness = -1.0: must be a number > 0"),
        ({"spring_stiffness": 0.0}, {}, "spring_stiffness = 0.0: must be a number > 0"),
        ({"particle_mass": 0.0}, {}, "particle_mass = 0.0: must be a number > 0"),
        ({"spring_stiffness": "stiff"}, {}, "spring_stiffness = 'stiff': must be a number"),
        (
            {"spring_stiffness": 1e3, "spring_damping": -2.0},
            {},
            "spring_damping = -2.0: must be a number >= 0",
        ),
        ({"spring_damping": 5.0}, {}, "spring_damping = 5.0: must be given together with spring_stiffness"),
        (
            {"spring_stiffness": 1e3, "stretch_stiffness": 5e3},
            {},
            "stretch_stiffness = 5000.0: must be left out when spring_stiffness is given",
        ),
        (
            {"spring_stiffness": 1e3, "bend_stiffness": 1e-5},
            {},
            "bend_stiffness = 1e-05: must be left out when spring_stiffness is given",
        ),
        ({"particle_mass": 0.1, "density": 0.2}, {}, "density = 0.2: must be left out when particle_mass"),
        (
            {"spring_stiffness": 1e3},
            {"solver": "xpbd"},
            'spring_stiffness = 1000.0: only allowed with [simulation] solver = "mass-spring"',
        ),
    ],
)
def test_bad_discrete_keys_name_the_key_the_value_and_what_is_allowed(cloth, simulation, message):
    data = {"simulation": {"solver": "mass-spring", **simulation}, "cloth": cloth}
    with pytest.raises(SceneError) as info:
        Scene.from_dict(data, source="bad.toml")
    assert message in str(info.value) and "bad.toml" in str(info.value)


def test_particle_mass_alone_works_with_xpbd():
    """A mass is a mass: only the springs are specific to the mass-spring solver."""
    scene = Scene.from_dict({"cloth": {"resolution": [4, 4], "particle_mass": 0.01}})
    sim = clothsim.Simulation(scene)
    np.testing.assert_array_equal(sim.model.particle_mass, np.float32(0.01))


# --------------------------------------------------------------------------------------------
# The fast step against a plain NumPy step


def numpy_spring_substep(model, q, qd, dt):
    """Semi-implicit Euler of the spring-damper cloth (Provot 1995), written the obvious way in
    float64: f_i = sum_j (k (|d| - L) + c u . (v_j - v_i)) u with d = x_j - x_i, u = d / |d|;
    v' = v + dt (f / m + g) for free particles, v' = v for pinned ones; x' = x + dt v'."""
    idx = np.concatenate([model.spring_indices, model.bend_spring_indices]).astype(np.int64)
    rest = np.concatenate([model.spring_rest_length, model.bend_spring_rest_length]).astype(np.float64)
    k = np.concatenate([model.spring_stiffness, model.bend_spring_stiffness]).astype(np.float64)
    c = np.concatenate([model.spring_damping, model.bend_spring_damping]).astype(np.float64)
    d = q[idx[:, 1]] - q[idx[:, 0]]
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    f = k * (length - rest) + c * np.einsum("ij,ij->i", u, qd[idx[:, 1]] - qd[idx[:, 0]])
    force = np.zeros_like(q)
    np.add.at(force, idx[:, 0], f[:, None] * u)
    np.add.at(force, idx[:, 1], -f[:, None] * u)
    w = model.particle_inv_mass.astype(np.float64)
    free = w > 0
    v = qd.copy()
    v[free] += dt * (force[free] * w[free, None] + model.gravity)
    return q + dt * v, v


def _jittered(sim, rng):
    """Positions jittered by 3 mm (1/30 of the spacing: every spring off its rest length) and
    random velocities of 0.3 m/s, pinned particles left at rest where they are."""
    q = sim.state.particle_q.astype(np.float64) + rng.normal(scale=3e-3, size=sim.state.particle_q.shape)
    qd = rng.normal(scale=0.3, size=q.shape)
    q[sim.pinned] = sim.state.particle_q[sim.pinned]
    qd[sim.pinned] = 0.0
    sim.state.particle_q[:] = q
    sim.state.particle_qd[:] = qd
    return sim.state.particle_q.astype(np.float64), sim.state.particle_qd.astype(np.float64)


def _tolerances(precision, model, q, qd, dt):
    """Position and velocity tolerances [m], [m/s].

    float64: the same arithmetic summed in another order, ~1e-16 relative: 1e-12. float32: a
    spring's force k (|d| - L) loses a few ulps of |d| (the difference of positions, the norm,
    the subtraction of L), i.e. k * 8 eps |d|_max; a particle sums at most 12 springs, and the
    acceleration error w * 12 k * 8 eps |d|_max becomes dt times that in v (plus the rounding
    of v itself, 2 ulps); x = x + dt v adds 2 ulps of |x|."""
    if precision == "float64":
        return 1e-12, 1e-12
    d_max = 2.5 * SPACING
    w_max = float(model.particle_inv_mass.max())
    vtol = dt * w_max * 12 * STIFFNESS * 8 * FLOAT32_EPS * d_max + 2 * FLOAT32_EPS * np.abs(qd).max() + 1e-9
    xtol = 2 * FLOAT32_EPS * np.abs(q).max() + dt * vtol
    return xtol, vtol


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("layout", ["stencil", "adjacency"])
@pytest.mark.parametrize(
    "shape",
    [(7, 5), (190, 110), (300, 28)],
    ids=["7x5-serial", "190x110-parallel", "300x28-short-last-chunk"],
)
def test_fast_mass_spring_step_equals_the_numpy_step(precision, layout, shape):
    """Non-square grids, so that a swapped nx and nz would show; 190 x 110 = 20900 particles is
    more than STENCIL_PARALLEL_CHUNKS chunks, with chunk boundaries in the middle of rows; in
    300 x 28 = 8400 particles the last chunk is shorter than the springs two rows long, so all of
    its springs from below start in the chunk before it."""
    scene = reference_scene(*shape, precision=precision)
    sim = clothsim.Simulation(scene)
    if shape == (190, 110):
        assert sim.model.particle_count > STENCIL_PARALLEL_CHUNKS * STENCIL_CHUNK
    if shape == (300, 28):
        assert 0 < sim.model.particle_count - STENCIL_CHUNK < 2 * shape[0]
    sim.solver = MassSpringSolver(sim.model, layout=layout)
    assert sim.solver.layout == layout
    q, qd = _jittered(sim, np.random.default_rng(11))
    dt = sim.frame_dt / sim.substeps
    for _ in range(2):  # two substeps, each from the kernel's previous state
        x_ref, v_ref = numpy_spring_substep(sim.model, q, qd, dt)
        xtol, vtol = _tolerances(precision, sim.model, q, qd, dt)
        sim.substep()
        # the case is not trivial: the springs changed the velocities by far more than the tolerance
        assert np.abs(v_ref - qd).max() > 100 * vtol
        np.testing.assert_allclose(sim.state.particle_q, x_ref, rtol=0, atol=xtol)
        np.testing.assert_allclose(sim.state.particle_qd, v_ref, rtol=0, atol=vtol)
        q = sim.state.particle_q.astype(np.float64)
        qd = sim.state.particle_qd.astype(np.float64)


def test_serial_and_parallel_stencil_give_the_same_bits():
    """`LaunchChooser` may switch modes at any substep: that must never change a result."""
    results = []
    for parallel in (False, True):
        sim = clothsim.Simulation(reference_scene(190, 110))
        _jittered(sim, np.random.default_rng(5))
        sim.solver.launch = LaunchChooser(enabled=True, forced=parallel)
        for _ in range(3):
            sim.substep()
        results.append(sim.state.particle_q.tobytes() + sim.state.particle_qd.tobytes())
    assert results[0] == results[1]


def _chosen_modes(
    steps: int, cost: dict, change_at: int, changed: dict, rebuild_every: int = 0
) -> list[bool]:
    """The modes a `LaunchChooser` picks over `steps` substeps that take cost[mode] seconds, and
    changed[mode] from substep change_at on (synthetic timings); with rebuild_every, every
    rebuild_every-th substep rebuilds the self-collision lists and takes ten times as long."""
    chooser = LaunchChooser(enabled=True)
    modes = []
    for step in range(steps):
        now = cost if step < change_at else changed
        mode = chooser.choose()
        rebuilt = rebuild_every > 0 and step % rebuild_every == 0
        chooser.record(mode, now[mode] * (10.0 if rebuilt else 1.0), typical=not rebuilt)
        modes.append(mode)
    return modes


def _probes_within(substeps: int) -> int:
    """The most probes that can start in `substeps` substeps once the probes are at least
    LAUNCH_PROBE_INTERVAL apart (each probe runs LAUNCH_PROBE_LENGTH substeps)."""
    return substeps // (LAUNCH_PROBE_INTERVAL + LAUNCH_PROBE_LENGTH) + 1


def test_launch_chooser_follows_the_faster_mode():
    """Synthetic timings: parallel 1 ms and serial 3 ms, then the parallel launches stall (8 ms)."""
    modes = _chosen_modes(400, {True: 1e-3, False: 3e-3}, 200, {True: 8e-3, False: 3e-3})
    # mostly parallel while it is faster (a probe of the other mode now and then)
    assert sum(modes[20:200]) >= 180 - LAUNCH_PROBE_LENGTH * _probes_within(180)
    # serial within a few substeps of the stall, apart from the probes
    assert modes[200 + LAUNCH_PROBE_LENGTH + 1 :].count(True) <= LAUNCH_PROBE_LENGTH * _probes_within(200)
    assert sum(modes[200:220]) <= 2 * LAUNCH_PROBE_LENGTH
    assert LaunchChooser(enabled=False).choose() is False


def test_launch_chooser_is_not_misled_by_the_substeps_that_rebuild():
    """Parallel 1 ms against serial 1.3 ms, and every fifth substep rebuilds the self-collision
    lists (ten times as long, in either mode). Timed with the others, a rebuild in the mode in
    use made a probe of the slower one look faster; left out, the probes keep losing and thin
    out (at most the probes of doubling intervals from LAUNCH_PROBE_INTERVAL on)."""
    modes = _chosen_modes(4000, {True: 1e-3, False: 1.3e-3}, 4000, {}, rebuild_every=5)
    doublings = (LAUNCH_PROBE_INTERVAL_MAX // LAUNCH_PROBE_INTERVAL).bit_length()
    probes = doublings + 4000 // LAUNCH_PROBE_INTERVAL_MAX + 1
    # a probe runs LAUNCH_PROBE_LENGTH typical substeps and the rebuilds among them
    assert modes.count(False) <= probes * (LAUNCH_PROBE_LENGTH + LAUNCH_PROBE_SPARE)


def test_launch_chooser_leaves_a_mode_that_becomes_slow_at_once():
    """Parallel 1.0 ms against serial 1.2 ms: the serial probes lose and thin out, up to
    LAUNCH_PROBE_INTERVAL_MAX apart. When the parallel substeps slow to 1.5 ms (another process
    now holds a core), serial takes over within a few substeps, not at the next scheduled probe."""
    modes = _chosen_modes(3000, {True: 1.0e-3, False: 1.2e-3}, 2000, {True: 1.5e-3, False: 1.2e-3})
    assert modes[1000:2000].count(False) <= LAUNCH_PROBE_LENGTH * (1000 // LAUNCH_PROBE_INTERVAL_MAX + 1)
    switched = 2000 + modes[2000:].index(False)
    assert switched - 2000 <= LAUNCH_PROBE_LENGTH
    assert modes[switched + LAUNCH_PROBE_LENGTH :].count(True) <= LAUNCH_PROBE_LENGTH * _probes_within(1000)


def test_launch_chooser_probes_a_slow_mode_ever_more_rarely_and_returns_when_it_is_fast():
    """Synthetic timings of a busy machine: parallel launches stall (50 ms against 0.7 ms on one
    thread), so each probe of the parallel mode costs as much as 70 serial substeps. It ends after
    its first substep (LAUNCH_STALLED), and the probe interval doubles from
    LAUNCH_PROBE_INTERVAL to LAUNCH_PROBE_INTERVAL_MAX: over 20000 substeps that is 5 probes to
    reach the cap and one per LAUNCH_PROBE_INTERVAL_MAX after it. When the load goes (parallel
    0.4 ms), the next probe switches back."""
    modes = _chosen_modes(30000, {True: 50e-3, False: 0.7e-3}, 20000, {True: 0.4e-3, False: 0.7e-3})
    doublings = (LAUNCH_PROBE_INTERVAL_MAX // LAUNCH_PROBE_INTERVAL).bit_length() - 1
    # the first LAUNCH_PROBE_LENGTH + 1 substeps are parallel (the first is not timed)
    assert sum(modes[LAUNCH_PROBE_LENGTH + 1 : 20000]) <= doublings + 20000 // LAUNCH_PROBE_INTERVAL_MAX + 1
    # parallel from the first probe after the load went, and no serial probe wins against it
    back = 20000 + modes[20000:].index(True)
    assert back - 20000 <= LAUNCH_PROBE_INTERVAL_MAX
    assert sum(modes[back:]) >= (30000 - back) * (1 - 1 / LAUNCH_PROBE_INTERVAL)


def test_stencil_falls_back_to_adjacency_for_a_mesh_cloth(tmp_path):
    """A mesh cloth has no grid directions: the solver uses its adjacency lists."""
    mesh = tmp_path / "square.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nv 0.5 0 0.5\nf 1 2 5\nf 2 3 5\nf 3 4 5\nf 4 1 5\n")
    scene = Scene.from_dict(
        {"simulation": {"solver": "mass-spring"}, "cloth": {"shape": "mesh", "mesh": str(mesh)}}
    )
    assert clothsim.Simulation(scene).solver.layout == "adjacency"


# --------------------------------------------------------------------------------------------
# Statics


def _cell_static_residual(z, b, g):
    """Net force per unit k on free particle 3 = (b/2, z) of one hanging cell, pins at
    (-0.05, 0) and (0.05, 0), particle 2 at (-b/2, z) by symmetry, gravity g [N/k] along +z:
    the cross spring 2-3 (rest 0.1), the side 1-3 (rest 0.1) and the diagonal 0-3 (rest 0.1 sqrt 2)."""
    h = SPACING
    x = b / 2
    total = np.array([-(b - h), 0.0])  # spring 2-3 pulls towards particle 2 when stretched
    for px, rest in ((h / 2, h), (-h / 2, h * np.sqrt(2))):
        d = np.array([x - px, z])
        length = np.linalg.norm(d)
        total -= (length - rest) * d / length
    return total + np.array([0.0, g])


def test_one_cell_hangs_where_its_springs_carry_its_weight():
    """A 2 x 2 reference cell (both particles of the first row pinned) under gravity along +z
    (in the cloth's plane): the free row settles, by the x mirror symmetry, at (-b/2, z),
    (b/2, z), where the force balance of `_cell_static_residual` holds; solved here by Newton's
    method. The dampers (c = 10 N s/m on m = 0.1 kg: decay rate ~ c / m = 100 /s) bring the cell
    to rest well within the 1 s simulated, so the remaining error is float32 rounding of the
    positions (~1e-8 m) plus the semi-implicit fixed point, which is the exact force balance."""
    g = 9.81
    scene = reference_scene(2, gravity=(0.0, 0.0, g), precision="float64")
    sim = clothsim.Simulation(scene)
    for _ in range(sim.frame_count):
        sim.step_frame()
    z0 = sim.model.particle_rest_q[2, 2]
    y = np.array([SPACING, SPACING])
    for _ in range(30):
        r = _cell_static_residual(*y, PARTICLE_MASS * g / STIFFNESS)
        jac = np.empty((2, 2))
        for k in range(2):
            step = np.zeros(2)
            step[k] = 1e-7
            jac[:, k] = (_cell_static_residual(*(y + step), PARTICLE_MASS * g / STIFFNESS) - r) / 1e-7
        y = y - np.linalg.solve(jac, r)
    z, b = y
    q = sim.positions
    # the cell stretched by about its weight over the two springs that carry it (~0.7 mm)
    assert 3e-4 < z - SPACING < 1.5e-3
    np.testing.assert_allclose(q[2], [-b / 2, 0.0, z0 - SPACING + z], atol=1e-9)
    np.testing.assert_allclose(q[3], [b / 2, 0.0, z0 - SPACING + z], atol=1e-9)
    np.testing.assert_allclose(sim.velocities, 0.0, atol=1e-9)
