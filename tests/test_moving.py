"""Contact with moving colliders and fast cloth, animated pins, and every bundled contact scene at
a small size, each with its own physical assertions."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import clothsim
from clothsim.colliders import P_POSITION, P_POSITION_START, P_ROTATION, P_ROTATION_START, P_THICKNESS
from clothsim.scene import (
    BoxSpec,
    ClothSpec,
    MeshSpec,
    PinKeyframeSpec,
    PinSpec,
    PlaneSpec,
    Scene,
    SimulationSettings,
    SolverName,
    SphereSpec,
)

SCENES = Path(clothsim.__file__).parent / "scenes"

FLOAT32_POSITION = 1e-6
"""Rounding of float32 coordinates of order 1 m (6e-8) after a float64 projection, with margin:
how far inside the offset surface a particle that was projected onto it may read."""

SOLVERS = [SolverName.XPBD, SolverName.MASS_SPRING]


def _scene(name: str, resolution: int, duration: float, **simulation) -> Scene:
    scene = clothsim.load_scene(SCENES / f"{name}.toml")
    nx, nz = scene.cloth.resolution
    res = (resolution, max(2, round(resolution * nz / nx)))
    return replace(
        scene,
        cloth=replace(scene.cloth, resolution=res),
        simulation=replace(scene.simulation, duration=duration, **simulation),
    )


def _local(params, q, start: bool) -> np.ndarray:
    """Points (N, 3) in a collider's frame at the substep's start or end pose."""
    o = P_POSITION_START if start else P_POSITION
    r = P_ROTATION_START if start else P_ROTATION
    return (np.asarray(q, np.float64) - params[o : o + 3]) @ params[r : r + 9].reshape(3, 3)


class Checked:
    """Runs a simulation substep by substep and checks after every one that no particle is
    closer to any collider than the reach (cloth + collider thickness), and that no particle's
    path relative to a thin collider (`thin`: collider index -> (axis, half extents)) went
    through it: crossed its mid-plane inside its footprint."""

    def __init__(self, scene: Scene, thin: dict[int, tuple[int, np.ndarray]] | None = None):
        self.sim = clothsim.Simulation(scene)
        self.thin = thin or {}
        self.reach = (
            scene.cloth.resolved_material().thickness + self.sim.colliders.arrays.params[:, P_THICKNESS]
        )
        self.worst = np.inf
        self.crossings = 0

    def substep(self) -> None:
        sim = self.sim
        start = sim.state.particle_q.astype(np.float64)
        sim.substep()
        end = sim.state.particle_q
        self.worst = min(self.worst, float((sim.colliders.signed_distances(end) - self.reach).min()))
        params = sim.colliders.arrays.params
        for c, (axis, half) in self.thin.items():
            a, b = _local(params[c], start, True), _local(params[c], end, False)
            flip = np.sign(a[:, axis]) != np.sign(b[:, axis])
            u = a[flip, axis] / (a[flip, axis] - b[flip, axis])
            x = a[flip] + u[:, None] * (b[flip] - a[flip])
            others = [k for k in range(3) if k != axis]
            self.crossings += int(np.all(np.abs(x[:, others]) < half[others], axis=1).sum())

    def run(self, seconds: float) -> clothsim.Simulation:
        for _ in range(round(seconds / self.sim.frame_dt) * self.sim.substeps):
            self.substep()
        return self.sim

    def assert_clear(self) -> None:
        assert self.crossings == 0, f"{self.crossings} particle paths went through a thin collider"
        assert self.worst >= -FLOAT32_POSITION, (
            f"a particle came {-self.worst:.3g} m inside the offset surface"
        )


def _angular_velocity_y(sim) -> float:
    """The cloth's angular velocity about the y axis: L_y / I_yy over the particles, with
    L_y = sum m (z vx - x vz) and I_yy = sum m (x^2 + z^2)."""
    q, v, m = sim.state.particle_q, sim.state.particle_qd, sim.model.particle_mass
    lever = q[:, 0] ** 2 + q[:, 2] ** 2
    return float((m * (q[:, 2] * v[:, 0] - q[:, 0] * v[:, 2])).sum() / (m * lever).sum())


# --------------------------------------------------------------------------------------------
# Bundled scenes.


def test_rotating_sphere_friction_drags_the_cloth_round():
    """Sphere r = 0.3 spinning at pi rad/s about y, cloth dropped on it (12x12). With mu = 1
    static friction holds the cloth to the surface: after 1 s the whole cloth turns at the
    sphere's rate (within 3 %: the cloth's skirt still swings). With mu = 0 nothing can exert a
    torque about y (normal forces of a sphere pass through its centre, gravity is along y), so
    the cloth's angular momentum stays at its initial zero up to rounding and whatever the
    drape's asymmetry adds: below 1 % of pi. mu = 0.3 limits the friction torque: the cloth
    spins up more slowly than with mu = 1, then turns with the sphere too (nothing resists)."""
    omega = {}
    for mu in ("0", "0_3", "1"):
        checked = Checked(_scene(f"rotating_sphere_mu{mu}", 12, 1.5))
        early = None
        for frame in range(45):
            for _ in range(checked.sim.substeps):
                checked.substep()
            if frame == 8:  # t = 0.3 s: 0.16 s after the cloth lands
                early = _angular_velocity_y(checked.sim)
            if frame == 29:
                omega[mu] = (early, _angular_velocity_y(checked.sim))
        checked.assert_clear()
        omega[mu] += (_angular_velocity_y(checked.sim),)
    assert omega["1"][1] == pytest.approx(math.pi, rel=0.03)
    assert abs(omega["0"][1]) < 0.01 * math.pi
    assert omega["0_3"][0] < omega["1"][0]
    assert omega["0_3"][2] == pytest.approx(math.pi, rel=0.05)


def test_tablecloth_rests_on_the_table_top():
    """The cloth over the table top rests at the top's height plus the cloth's thickness
    (0.75 + 0.004 m; float32 rounding and the g dt^2 sag of one substep, 2.7e-5 m, aside) and
    hangs below it beyond the edges."""
    checked = Checked(_scene("table", 16, 1.5))
    sim = checked.run(1.5)
    checked.assert_clear()
    q = sim.state.particle_q
    over_top = (np.abs(q[:, 0]) < 0.5) & (np.abs(q[:, 2]) < 0.3)
    assert over_top.sum() > 20
    thickness = sim.model.thickness
    assert q[over_top, 1] == pytest.approx(0.75 + thickness, abs=5e-5)
    assert q[:, 1].min() < 0.75 - 0.1  # the overhang hangs down
    assert np.linalg.norm(sim.state.particle_qd[over_top], axis=1).max() < 0.05


def test_mesh_drop_cloth_comes_to_rest_on_the_ring():
    """The cloth dropped on the ring mesh rests on it: the particles touching the ring are at
    the reach from the mesh (cloth thickness), the cloth is above the ring's top point there,
    and it has stopped (speeds below a few g dt)."""
    checked = Checked(_scene("mesh_drop", 16, 2.0))
    sim = checked.run(2.0)
    checked.assert_clear()
    d = sim.colliders.signed_distances(sim.state.particle_q)[:, 0]
    touching = d < sim.model.thickness + 1e-4
    assert touching.sum() > 10
    assert d.min() >= sim.model.thickness - FLOAT32_POSITION
    # the ring's top (tube centre line tilted by 20 deg, plus the tube radius)
    top = 0.22 + 0.25 * math.sin(math.radians(20.0)) + 0.1
    assert sim.state.particle_q[:, 1].max() == pytest.approx(top + sim.model.thickness, abs=0.01)
    assert np.linalg.norm(sim.state.particle_qd, axis=1).mean() < 0.05


@pytest.mark.parametrize("solver", SOLVERS)
def test_pick_up_pin_follows_its_path_exactly(solver):
    """The corner pin is on its keyframed path after every substep (positions linear between
    keyframes; float32 rounding), moving with the path's velocity; the cloth hangs from it and
    its far corner still lies on the floor at t = 1.5 s (the diagonal, 1.13 m, exceeds the
    1 m lift)."""
    scene = _scene("pick_up", 12, 2.0, solver=solver)
    checked = Checked(scene)
    sim = checked.sim
    corner = sim.pin_paths.paths[0].vertices[0]
    rest = sim.model.particle_rest_q[corner].astype(np.float64)
    keys = np.array([0.0, 1.5, 3.0]), np.array([[0, 0, 0], [0, 1.0, 0], [-0.6, 1.0, 0]])

    def target(t):
        return rest + np.array([np.interp(t, keys[0], keys[1][:, k]) for k in range(3)])

    worst = worst_velocity = 0.0
    for _ in range(round(1.5 / sim.frame_dt) * sim.substeps):
        checked.substep()
        worst = max(worst, float(np.abs(sim.state.particle_q[corner] - target(sim.time)).max()))
        worst_velocity = max(
            worst_velocity, float(np.abs(sim.state.particle_qd[corner] - [0, 1 / 1.5, 0]).max())
        )
    checked.assert_clear()
    assert worst < FLOAT32_POSITION
    assert worst_velocity < 1e-3  # (target(t1) - target(t0)) / dt in float32: 1e-7 / 1.7e-3 s
    q = sim.state.particle_q
    far = 0  # corner-x0z0, opposite the pin
    assert q[far, 1] == pytest.approx(sim.model.thickness, abs=1e-3)
    assert q[:, 1].max() == pytest.approx(q[corner, 1], abs=1e-6)


# --------------------------------------------------------------------------------------------
# Fast cloth, fast colliders.


def _free_cloth(solver, *, resolution=12, size=0.3, center=(0.0, 0.05, 0.0), velocity=(0.0, 0.0, 0.0), **sim):
    return ClothSpec(
        resolution=(resolution, resolution), size=(size, size), center=center, velocity=velocity
    ), SimulationSettings(solver=solver, **sim)


@pytest.mark.parametrize("solver", SOLVERS)
def test_cloth_at_20_m_s_does_not_pass_through_a_1_mm_plate(solver):
    """A cloth thrown down at 20 m/s onto a 1 mm thick plate (0.2 m square) moves 33 mm per
    substep, 33 times the plate's thickness: continuous detection stops every particle on the
    top side. No particle path crosses the plate's mid-plane inside the plate, none ends inside
    the offset plate, and the centre of the cloth lies on top of it."""
    cloth, settings = _free_cloth(solver, center=(0.0, 0.1, 0.0), velocity=(0.0, -20.0, 0.0))
    plate = BoxSpec(center=(0.0, 0.0, 0.0), size=(0.2, 0.001, 0.2), friction=0.5)
    checked = Checked(
        Scene(simulation=settings, cloth=cloth, colliders=(plate,)),
        thin={0: (1, np.array([0.1, 0.0005, 0.1]))},
    )
    sim = checked.run(0.1)
    checked.assert_clear()
    q = sim.state.particle_q
    centre = (np.abs(q[:, 0]) < 0.05) & (np.abs(q[:, 2]) < 0.05)
    assert centre.sum() > 0 and (q[centre, 1] > 0.0005).all()


def _sheet_obj(path: Path, half: float, n: int) -> Path:
    """An open square sheet in the plane y = 0, n x n quads."""
    xs = np.linspace(-half, half, n + 1)
    v = [(x, 0.0, z) for z in xs for x in xs]
    f = []
    for j in range(n):
        for i in range(n):
            a, b, c, d = (
                j * (n + 1) + i,
                j * (n + 1) + i + 1,
                (j + 1) * (n + 1) + i,
                (j + 1) * (n + 1) + i + 1,
            )
            f += [(a, c, b), (b, c, d)]
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("solver", SOLVERS)
def test_cloth_at_20_m_s_stays_on_its_side_of_an_open_sheet(solver, tmp_path):
    """The same throw onto an open mesh sheet of zero thickness (a 0.2 m square of 32
    triangles): no particle path crosses the sheet, and the centre of the cloth ends above it."""
    cloth, settings = _free_cloth(solver, center=(0.0, 0.1, 0.0), velocity=(0.0, -20.0, 0.0))
    sheet = MeshSpec(mesh=str(_sheet_obj(tmp_path / "sheet.obj", 0.1, 4)), friction=0.5)
    checked = Checked(
        Scene(simulation=settings, cloth=cloth, colliders=(sheet,)), thin={0: (1, np.array([0.1, 0.0, 0.1]))}
    )
    assert not checked.sim.colliders.meshes[0].closed
    sim = checked.run(0.1)
    checked.assert_clear()
    q = sim.state.particle_q
    centre = (np.abs(q[:, 0]) < 0.05) & (np.abs(q[:, 2]) < 0.05)
    assert centre.sum() > 0 and (q[centre, 1] >= sim.model.thickness - FLOAT32_POSITION).all()


def test_plate_at_20_m_s_through_a_resting_cloth_carries_it():
    """A 1 mm plate moving up at 20 m/s hits a cloth floating at rest (no gravity): in the
    plate's frame this is the cloth hitting a resting plate at 20 m/s, and continuous detection
    in that frame keeps every particle above the plate: the cloth is carried along at the
    plate's speed, none of it passes through."""
    cloth, settings = _free_cloth(SolverName.XPBD, center=(0.0, 0.0, 0.0), gravity=(0.0, 0.0, 0.0))
    plate = BoxSpec(center=(0.0, -0.05, 0.0), size=(0.2, 0.001, 0.2), velocity=(0.0, 20.0, 0.0))
    checked = Checked(
        Scene(simulation=settings, cloth=cloth, colliders=(plate,)),
        thin={0: (1, np.array([0.1, 0.0005, 0.1]))},
    )
    sim = checked.run(0.1)
    checked.assert_clear()
    q, v = sim.state.particle_q, sim.state.particle_qd
    plate_y = -0.05 + 20.0 * sim.time
    centre = (np.abs(q[:, 0]) < 0.05) & (np.abs(q[:, 2]) < 0.05)
    assert (q[centre, 1] > plate_y).all()
    assert v[centre, 1] == pytest.approx(20.0, rel=1e-3)


@pytest.mark.parametrize("solver", SOLVERS)
def test_moving_box_pushes_cloth_without_penetration(solver):
    """A box (0.1 x 0.3 x 0.5 m) slides along the floor at 1 m/s into a cloth lying there: the
    cloth is pushed ahead of it (taller than the cloth can climb, wider than the cloth), no
    particle gets inside the offset box or behind its front face, and the cloth's centre of
    mass is carried forward by most of the distance the box moved after reaching it."""
    cloth, settings = _free_cloth(solver, center=(0.0, 0.004, 0.0))
    box = BoxSpec(center=(-0.25, 0.15, 0.0), size=(0.1, 0.3, 0.5), velocity=(1.0, 0.0, 0.0), friction=0.3)
    floor = PlaneSpec(friction=0.3)
    checked = Checked(Scene(simulation=settings, cloth=cloth, colliders=(box, floor)))
    x0 = checked.sim.state.particle_q[:, 0].mean()
    sim = checked.run(0.5)
    checked.assert_clear()
    front = -0.25 + 0.05 + sim.time
    q = sim.state.particle_q
    assert (q[:, 0] >= front + sim.model.thickness - FLOAT32_POSITION).all()
    moved = q[:, 0].mean() - x0
    assert moved > 0.5 * (sim.time - 0.05)  # the box reaches the cloth's edge at t = 0.05 s


@pytest.mark.parametrize("solver", SOLVERS)
def test_keyframed_rotating_paddle_sweeps_cloth_aside(solver):
    """A thin paddle (2 mm box) keyframed to turn a quarter turn about y in 0.2 s while the
    cloth falls onto it: its tip moves at 0.4 * (pi / 2) / 0.2 = 3.1 m/s; no particle gets
    inside it or through it."""
    cloth, settings = _free_cloth(solver, center=(0.0, 0.1, 0.0))
    from clothsim.scene import KeyframeSpec

    paddle = BoxSpec(
        size=(0.8, 0.002, 0.05),
        keyframes=(
            KeyframeSpec(0.0, (0, 0, 0), (0, 0, 0)),
            KeyframeSpec(0.2, (0, 0, 0), (0, math.pi / 2, 0)),
        ),
    )
    checked = Checked(
        Scene(simulation=settings, cloth=cloth, colliders=(paddle,)),
        thin={0: (1, np.array([0.4, 0.001, 0.025]))},
    )
    checked.run(0.4)
    checked.assert_clear()


def test_pins_keyframes_position_moves_the_centroid():
    """A [[pins]] keyframe `position` places the pin vertices' centroid; the vertices keep their
    rest shape (an edge held by its centroid)."""
    scene = Scene(
        cloth=ClothSpec(resolution=(6, 6), size=(0.5, 0.5), center=(0.0, 1.0, 0.0)),
        pins=(
            PinSpec(
                vertices=("edge-z0",),
                keyframes=(
                    PinKeyframeSpec(0.0, position=(0.0, 1.0, -0.25)),
                    PinKeyframeSpec(0.5, position=(0.0, 1.5, 0.0)),
                ),
            ),
        ),
        colliders=(SphereSpec(center=(0.0, -1.0, 0.0), radius=0.1),),
    )
    sim = clothsim.Simulation(scene)
    for _ in range(round(0.5 / sim.frame_dt)):
        sim.step_frame()
    edge = sim.pin_paths.paths[0].vertices
    rest = sim.model.particle_rest_q[edge]
    assert sim.state.particle_q[edge] == pytest.approx(rest + [0.0, 0.5, 0.25], abs=FLOAT32_POSITION)


@pytest.mark.parametrize("solver", SOLVERS)
def test_collider_thickness_adds_to_the_cloths(solver):
    """A plane with thickness 0.01 m: the cloth comes to rest at its own thickness plus the
    plane's above it (0.004 + 0.01 m; the projection is exact, so float32 rounding and one
    substep's g dt^2 = 2.7e-5 m sag aside)."""
    cloth, settings = _free_cloth(solver, resolution=6, center=(0.0, 0.05, 0.0))
    checked = Checked(Scene(simulation=settings, cloth=cloth, colliders=(PlaneSpec(thickness=0.01),)))
    sim = checked.run(0.5)
    checked.assert_clear()
    assert sim.state.particle_q[:, 1] == pytest.approx(0.014, abs=3e-5)
