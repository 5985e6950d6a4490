"""Physics of the core: analytic answers, contact invariants, pins, determinism.

Each tolerance is derived in a comment next to the assertion.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import SOLVERS, hand_topology, lecture_scene, signed_distances, small_scene

import clothsim
from clothsim.cli import bundled_scene_path
from clothsim.colliders import build_colliders
from clothsim.contact import Contacts
from clothsim.materials import Material
from clothsim.model import build_model
from clothsim.scene import PlaneSpec, SolverName, SphereSpec
from clothsim.solvers import make_solver
from clothsim.state import State

G = 9.81


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_free_fall_follows_the_parabola(solver, precision):
    """Unpinned cloth, no colliders, no air drag: the centre of mass falls as y0 - g t^2 / 2.

    Semi-implicit Euler (and XPBD's prediction) gives y_n = y0 - g dt^2 n (n + 1) / 2, i.e. the
    parabola plus a first-order error g t dt / 2; the springs stay at rest length, so internal
    forces add nothing. We check the exact discrete answer (rounding only) and that its
    distance to the parabola is the integrator's g t dt / 2.
    """
    # XPBD is stable at any step; the explicit mass-spring solver takes its stable default.
    substeps = 10 if solver is SolverName.XPBD else None
    scene = small_scene(
        solver=solver, resolution=8, damping=0.0, precision=precision, duration=0.5, substeps=substeps
    )
    sim = clothsim.Simulation(scene)
    y0 = sim.positions[:, 1].mean()
    for _ in range(scene.simulation.frame_count):
        sim.step_frame()
    n = scene.simulation.frame_count * sim.substeps
    dt = sim.frame_dt / sim.substeps
    t = n * dt
    y = sim.positions[:, 1].mean()
    discrete = y0 - G * dt * dt * n * (n + 1) / 2
    # Rounding: XPBD's velocity (q_out - q) / dt carries the position's rounding (up to one ulp
    # of |y| < 1 m, 2^-23) into every later step, so independent roundings accumulate like a
    # random walk of n steps each carried over ~n steps: ulp * n^(3/2) (2.2e-4 m for n = 150 in
    # float32; 4e-13 m in float64, where we allow 1e-10).
    ulp = 2.0**-23 if precision == "float32" else 2.0**-52
    tol = max(ulp * n**1.5, 1e-10)
    assert abs(y - discrete) < tol
    assert abs(y - (y0 - G * t * t / 2) - (-G * t * dt / 2)) < tol
    assert sim.velocities[:, 1].mean() == pytest.approx(-G * t, abs=tol / dt)


def _one_spring_model(k: float, m: float, length: float, damping_ratio: float):
    """Two particles joined by one spring, the top one pinned (inverse mass 0)."""
    q = np.array([[0.0, 1.0, 0.0], [0.0, 1.0 - length, 0.0]])
    tris = np.array([[0, 1, 0]], np.int32)  # unused: no drag, no bending
    topo = hand_topology(q, tris, stretch=[[0, 1]])
    # Rayleigh damping c = beta k with beta = 2 zeta sqrt(m / k): damping ratio zeta.
    beta = 2 * damping_ratio * math.sqrt(m / k)
    material = Material(
        density=m,
        stretch_stiffness=k,
        shear_stiffness=0.0,
        bend_stiffness=0.0,
        damping=0.0,
        internal_damping=beta,
    )
    return build_model(topo, material, pinned=np.array([0]), dtype=np.float64)


@pytest.mark.parametrize("solver", SOLVERS)
def test_hanging_spring_static_stretch_is_mg_over_k(solver):
    """A mass m on a spring of stiffness k hangs stretched by m g / k.

    Both integrators have the static equilibrium as an exact fixed point (mass-spring: zero net
    force; XPBD small steps: the correction -C / (w + alpha~) balances the g dt^2 drop exactly
    when the stretch is g / (k w) = m g / k), so after the oscillation has decayed the stretch
    matches to the decay residue: with damping ratio 0.5 and 3 s (omega = 31.6 rad/s) the
    residue is e^-47 of the initial amplitude, far below the 1e-6 relative tolerance.
    """
    k, m, length = 100.0, 0.1, 0.5
    model = _one_spring_model(k, m, length, damping_ratio=0.5)
    solver_ = make_solver(solver, model)
    contacts = Contacts.allocate(build_colliders(()), model.particle_count)
    state = State(model.particle_rest_q.copy(), np.zeros((2, 3)))
    other = state.copy()
    dt = 1e-3
    for _ in range(3000):
        solver_.step(model, state, other, contacts, dt)
        state, other = other, state
    stretch = np.linalg.norm(state.particle_q[1] - state.particle_q[0]) - length
    assert stretch == pytest.approx(m * G / k, rel=1e-6)
    assert np.array_equal(state.particle_q[0], model.particle_rest_q[0])


def _settle_on_sphere(solver):
    scene = small_scene(
        solver=solver,
        resolution=7,
        size=0.12,
        center=(0.0, 0.31, 0.0),
        colliders=(SphereSpec(radius=0.3, friction=0.8),),
        duration=1.5,
    )
    sim = clothsim.Simulation(scene)
    for _ in range(scene.simulation.frame_count):
        sim.step_frame()
    return scene, sim


@pytest.mark.parametrize(
    "solver",
    [
        SolverName.XPBD,
        SolverName.MASS_SPRING,
    ],
)
def test_cloth_rests_on_the_sphere_top_at_radius_plus_thickness(solver):
    """A small cloth laid on the top of the sphere settles with its centre at r + thickness and
    stays at rest: friction 0.8 holds it (the slope under its edge is atan(0.06/0.3) = 11 deg,
    tan = 0.2 < 0.8)."""
    scene, sim = _settle_on_sphere(solver)
    thickness = scene.cloth.resolved_material().thickness
    centre = sim.positions[3 * 7 + 3]
    # The projection puts contacting particles exactly at r + thickness; float32 rounding of a
    # ~0.3 m radius is ~3e-8 m, the sqrt/normalise adds a few ulps: 1e-6 m.
    assert np.linalg.norm(centre) == pytest.approx(0.3 + thickness, abs=1e-6)
    # At rest, no jitter: every particle moves less than 0.1 mm per frame (a tenth of a pixel of a
    # 1280-pixel view of a 1 m scene), i.e. speed < 0.1 mm * 30 fps = 3 mm/s; and no creep: over
    # one more second the mean displacement stays below 0.1 mm.
    start = sim.positions
    speeds = []
    for _ in range(30):
        sim.step_frame()
        speeds.append(np.linalg.norm(sim.velocities, axis=1).max())
    assert max(speeds) < 1e-4 / sim.frame_dt
    assert np.linalg.norm(sim.positions - start, axis=1).mean() < 1e-4


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("speed", [0.0, 10.0])
def test_no_particle_inside_a_collider_after_any_substep(solver, speed):
    """The lecture's scene (32x32), also with the cloth thrown down at 10 m/s: after every
    substep every particle is at least the thickness away from the sphere and the plane (minus
    float32 rounding of coordinates of order 1 m: 1e-6 m)."""
    scene = lecture_scene(32, solver=solver, velocity=(0.0, -speed, 0.0), duration=0.6)
    sim = clothsim.Simulation(scene)
    thickness = scene.cloth.resolved_material().thickness
    worst = np.inf
    for _ in range(scene.simulation.frame_count * sim.substeps):
        sim.substep()
        worst = min(worst, signed_distances(sim.state.particle_q, scene.colliders).min())
    assert worst >= thickness - 1e-6
    # and the cloth did reach the sphere: some particle touches it
    assert signed_distances(sim.state.particle_q, scene.colliders)[:, 0].min() < thickness + 1e-4


def _slope_run(solver, angle_deg: float, mu: float, seconds: float = 0.5):
    """A cloth lying on a plane with gravity tilted by `angle` (the same as a plane tilted by
    `angle` under vertical gravity)."""
    a = math.radians(angle_deg)
    thickness = 0.004
    scene = small_scene(
        solver=solver,
        resolution=8,
        size=0.2,
        center=(0.0, thickness, 0.0),
        colliders=(PlaneSpec(point=(0, 0, 0), normal=(0, 1, 0), friction=mu),),
        gravity=(G * math.sin(a), -G * math.cos(a), 0.0),
        duration=seconds,
        thickness=thickness,
        damping=0.0,
        precision="float64",
    )
    sim = clothsim.Simulation(scene)
    x0 = sim.positions[:, 0].mean()
    for _ in range(scene.simulation.frame_count):
        sim.step_frame()
    return sim, x0, a


@pytest.mark.parametrize("solver", SOLVERS)
def test_friction_holds_a_cloth_when_mu_exceeds_tan(solver):
    """mu >= tan(angle): static friction, the cloth does not move at all."""
    sim, x0, a = _slope_run(solver, 20.0, mu=1.05 * math.tan(math.radians(20.0)))
    # Static friction removes the whole tangential displacement every substep: only rounding.
    assert abs(sim.positions[:, 0].mean() - x0) < 1e-12
    assert np.abs(sim.velocities).max() < 1e-9


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("mu", [0.0, 0.2])
def test_friction_slides_at_the_coulomb_acceleration(solver, mu):
    """mu < tan(angle): the cloth slides with a = g (sin t - mu cos t).

    Kinetic friction shortens each substep's tangential step by mu times the normal correction,
    which is mu g cos t dt^2: the velocity gains exactly a dt per substep, so v(t) = a t up to
    rounding (float64: 1e-9 relative).
    """
    sim, _, a = _slope_run(solver, 30.0, mu=mu)
    expected = G * (math.sin(a) - mu * math.cos(a))
    assert sim.velocities[:, 0].mean() / sim.time == pytest.approx(expected, rel=1e-6)
    assert np.abs(sim.velocities[:, 1]).max() < 1e-9  # no motion off the plane


@pytest.mark.parametrize("solver", SOLVERS)
def test_pinned_vertices_never_move(solver):
    scene = small_scene(solver=solver, resolution=10, pinned=("corner-x0z0", "corner-x1z0", 55), duration=0.2)
    sim = clothsim.Simulation(scene)
    pins = sim.pinned
    assert list(pins) == [0, 9, 55]
    start = sim.positions[pins]
    for _ in range(sim.frame_count * sim.substeps):
        sim.substep()
        assert np.array_equal(sim.state.particle_q[pins], start)
    assert np.abs(sim.positions[:, 1] - 0.6).max() > 0.02  # the rest of the cloth did fall (g t^2/2 = 0.2 m)


@pytest.mark.parametrize("solver", SOLVERS)
def test_runs_are_bitwise_deterministic(solver):
    scene = lecture_scene(24, solver=solver, duration=0.5)
    finals = []
    for _ in range(2):
        sim = clothsim.Simulation(scene)
        for _ in range(scene.simulation.frame_count):
            sim.step_frame()
        finals.append(sim.positions.tobytes() + sim.velocities.tobytes())
    assert finals[0] == finals[1]


def test_blow_up_stops_with_advice():
    """Mass-spring with far too few substeps is unstable; the error says what to change."""
    scene = small_scene(solver=SolverName.MASS_SPRING, resolution=16, substeps=1, duration=1.0)
    sim = clothsim.Simulation(scene)
    with pytest.raises(clothsim.SimulationError, match="more substeps"):
        for _ in range(scene.simulation.frame_count):
            sim.step_frame()


def _radius_of_gyration(sim) -> float:
    """Mass-weighted rms distance [m] of the cloth from the vertical axis through the sphere."""
    q = sim.positions.astype(np.float64)
    m = sim.model.particle_mass.astype(np.float64)
    return float(np.sqrt(np.sum(m * (q[:, 0] ** 2 + q[:, 2] ** 2)) / m.sum()))


@pytest.mark.parametrize("solver", ["xpbd", "mass-spring"])
def test_drape_does_not_depend_on_the_resolution(solver):
    """The lecture's scene at 32x32, 64x64 and 128x128 (each solver with its default substeps),
    3 s: the cloth has settled over the sphere and onto the ground, and its radius of gyration
    about the vertical axis, a measure of how far the drape spreads, agrees with the 128x128 one
    within 4 %.

    The material is given per area and per length (`clothsim.model`), so only the discretisation
    changes; its error shrinks with the spacing h (measured: xpbd 3.0 % at 32x32 and 0.6 % at
    64x64, mass-spring 2.7 % and 0.8 %), and 4 % is the issue's "a few per cent" with room for
    the coarsest grid. Self-collision is off: it does not change this single-layer drape, and at
    128x128 it would triple the test's time."""
    base = clothsim.load_scene(bundled_scene_path("sphere"))
    measure = {}
    for n in (32, 64, 128):
        cloth = replace(base.cloth, resolution=(n, n), self_collision=False)
        simulation = replace(base.simulation, duration=3.0, solver=solver)
        scene = replace(base, cloth=cloth, simulation=simulation)
        sim = clothsim.Simulation(scene)
        for _ in range(scene.simulation.frame_count):
            sim.step_frame()
        measure[n] = _radius_of_gyration(sim)
    for n in (32, 64):
        assert measure[n] == pytest.approx(measure[128], rel=0.04), measure
