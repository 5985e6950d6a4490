"""Every bundled scene, shrunk to a size CI can afford, with its own physical assertions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import clothsim
from clothsim.cli import bundled_scene_names, bundled_scene_path
from clothsim.scene import ClothShape


def shrunk(name: str, *, resolution: int = 16, duration: float = 1.0):
    scene = clothsim.load_scene(bundled_scene_path(name))
    cloth = scene.cloth
    if cloth.shape is ClothShape.GRID and max(cloth.resolution) > resolution:
        # Pins given as indices refer to the full-size grid; scenes that use them keep their size.
        if all(isinstance(p, str) for p in cloth.pinned):
            cloth = replace(cloth, resolution=(resolution, resolution))
    sim = replace(scene.simulation, duration=min(scene.simulation.duration, duration))
    return replace(scene, simulation=sim, cloth=cloth).validated()


def run(scene):
    sim = clothsim.Simulation(scene)
    start = sim.positions
    for _ in range(scene.simulation.frame_count):
        sim.step_frame()
    return sim, start


# The twist scene forces stretch: its pinned edges stay 1 m apart while they turn by +-pi/6 in
# 0.5 s, so a fibre at r = 0.5 m from the axis becomes a helix of strain sqrt(1 + (r pi/3)^2) - 1
# = 13 %, concentrated next to the pins (19 % measured at 16 x 16); 10 % on top of that.
FORCED_STRAIN = {"twist": 0.13}


@pytest.mark.parametrize("name", bundled_scene_names())
def test_bundled_scene_runs_within_its_invariants(name):
    """Finite, pins fixed, and no stretch beyond 10 % anywhere at the end (a cloth that tears or
    explodes fails this long before it fails 'finite'), beyond what the scene forces."""
    scene = shrunk(name, duration=0.5)
    sim, start = run(scene)
    q = sim.positions
    assert np.isfinite(q).all()
    if len(sim.pinned) and not getattr(sim, "has_animated_pins", False):
        assert np.array_equal(q[sim.pinned], start[sim.pinned])
    m = sim.model
    i, j = m.spring_indices.T
    strain = np.linalg.norm(q[j] - q[i], axis=1) / m.spring_rest_length - 1.0
    assert strain.max() < 0.10 + FORCED_STRAIN.get(name, 0.0)


def test_sphere_scene_drapes_over_the_sphere():
    """The lecture's scene: after 2 s the cloth's centre rests on the sphere top at r + thickness,
    its edges hang below the equator, nothing is inside the sphere."""
    scene = shrunk("sphere", resolution=24, duration=2.0)
    sim, _ = run(scene)
    q = sim.positions
    thickness = scene.cloth.resolved_material().thickness
    centre = q[12 * 24 + 12]
    assert np.linalg.norm(centre) == pytest.approx(0.3 + thickness, abs=1e-5)
    assert q[:, 1].min() < 0.0  # the edges fall past the equator
    assert (np.linalg.norm(q, axis=1) >= 0.3 + thickness - 1e-5).all()


def test_hanging_scene_hangs_from_its_pins():
    """Two top corners pinned: the cloth swings down and hangs below the pin line; the far edge
    hangs about one cloth length (1 m) below the pins, as an almost inextensible sheet must
    (within 5 %: the sag of the top edge between the pins shortens the drop a little; stretch
    lengthens it)."""
    scene = shrunk("hanging", resolution=16, duration=3.0)
    sim, start = run(scene)
    q = sim.positions
    pin_y = start[sim.pinned, 1].mean()
    drop = pin_y - q[:, 1].min()
    assert drop == pytest.approx(1.0, rel=0.05)
    assert q[:, 1].mean() < pin_y - 0.3
