"""Simulation: builds model, state, colliders and solver from a scene and runs the frame loop."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from clothsim.cloth import build_cloth, merge_topologies
from clothsim.colliders import build_colliders
from clothsim.contact import Contacts
from clothsim.model import Model, build_model
from clothsim.pins import build_pin_paths
from clothsim.results import ResultWriter
from clothsim.scene import Precision, Scene, SceneError
from clothsim.self_collision import SelfCollision
from clothsim.solvers import make_solver
from clothsim.state import State

__all__ = ["Simulation", "SimulationError", "RUNAWAY_SPEED"]

RUNAWAY_SPEED = 500.0
"""A particle faster than this [m/s] means the simulation has blown up (a cloth falling 100 m
reaches 45 m/s; nothing in a cloth scene comes near this)."""


class SimulationError(RuntimeError):
    """The simulation became unstable; the message says what to change."""


def _pinned_indices(scene: Scene, topologies, offsets) -> np.ndarray:
    """Every pinned vertex of the merged cloths: each cloth's `pinned` (its own indices and names,
    shifted by its offset) and the vertices of the animated pins (of the first cloth)."""
    out: list[int] = []
    animated = tuple(v for path in scene.pins for v in path.vertices)
    for k, (spec, topology, offset) in enumerate(zip(scene.cloths, topologies, offsets, strict=True)):
        names = topology.pin_names()
        for pin in spec.pinned + (animated if k == 0 else ()):
            out.extend(int(offset) + i for i in (names[pin] if isinstance(pin, str) else [pin]))
    return np.unique(np.asarray(out, dtype=np.int64))


class Simulation:
    """A running simulation of one scene.

    Args:
        scene: the scene; it is validated again (a Python-built scene gets the same checks as a
            file).

    Attributes:
        scene: the validated scene.
        model: static arrays (`clothsim.model.Model`).
        state: current `State`.
        substeps: solver steps per frame.
        frame: frames simulated so far.
        colliders: the colliders (`clothsim.colliders.ColliderSet`), posed for the current substep.
        pin_paths: the animated pins (`clothsim.pins.PinPaths`).
        self_collision: the cloth's self-collision stage (`clothsim.self_collision.SelfCollision`),
            run by the solver; disabled when the scene turns it off.
    """

    def __init__(self, scene: Scene):
        self.scene = scene.validated()
        sim = self.scene.simulation
        # Several cloths are one model of concatenated particles: they collide with each other
        # exactly as a cloth collides with itself.
        topologies = [build_cloth(spec) for spec in self.scene.cloths]
        topology = merge_topologies(topologies)
        offsets = np.cumsum([0] + [t.particle_count for t in topologies])
        dtype = np.float64 if sim.precision is Precision.FLOAT64 else np.float32
        self.pinned = _pinned_indices(self.scene, topologies, offsets[:-1])
        self.model: Model = build_model(
            topology,
            self.scene.cloth.resolved_material(),
            pinned=self.pinned,
            gravity=sim.gravity,
            dtype=dtype,
        )
        self.pin_paths = build_pin_paths(self.scene.pins, topology.rest_q, topologies[0].pin_names())
        self.colliders = build_colliders(self.scene.colliders)
        self.contacts = Contacts.allocate(self.colliders, self.model.particle_count)
        self.self_collision = SelfCollision(
            self.model, colliders=self.colliders, enabled=self.scene.cloth.self_collision
        )
        self.solver = make_solver(sim.solver, self.model, self_collision=self.self_collision)
        self.frame_dt = 1.0 / sim.fps
        self.substeps = sim.substeps or self.solver.default_substeps(self.model, self.frame_dt)
        self.state = State(self.model.particle_rest_q.copy(), np.zeros_like(self.model.particle_rest_q))
        for spec, start, end in zip(self.scene.cloths, offsets[:-1], offsets[1:], strict=True):
            self.state.particle_qd[start:end] = np.asarray(spec.velocity, dtype)
        self.state.particle_qd[self.pinned] = 0.0
        self.pin_paths.apply(self.state, 0.0, 0.0)
        self._next = self.state.copy()
        self.frame = 0
        self.time = 0.0
        self._failsafe_speed = 0.0

    # ---- current state ---------------------------------------------------------------------
    @property
    def positions(self) -> np.ndarray:
        """Current positions [m], shape (V, 3) (a copy)."""
        return self.state.particle_q.copy()

    @property
    def velocities(self) -> np.ndarray:
        """Current velocities [m/s], shape (V, 3) (a copy)."""
        return self.state.particle_qd.copy()

    @property
    def faces(self) -> np.ndarray:
        """Triangles, shape (T, 3), int32."""
        return self.model.tri_indices

    @property
    def frame_count(self) -> int:
        """Frames the scene asks for (after the initial frame)."""
        return self.scene.simulation.frame_count

    @property
    def has_animated_pins(self) -> bool:
        """True when some pinned vertices follow keyframed paths ([[pins]]) instead of staying put."""
        return bool(self.pin_paths.paths)

    # ---- stepping --------------------------------------------------------------------------
    def substep(self, dt: float | None = None) -> None:
        """Advance one solver step of dt [s] (default: frame time / substeps)."""
        dt = self.frame_dt / self.substeps if dt is None else dt
        # Moving colliders and animated pins: their poses at the substep's start and end.
        self.colliders.update(self.time, self.time + dt)
        self.pin_paths.apply(self.state, self.time, self.time + dt)
        self.solver.step(self.model, self.state, self._next, self.contacts, dt)
        self.state, self._next = self._next, self.state
        self.time += dt
        # The fastest motion the self-collision failsafe was given: it may have stopped an
        # exploding cloth, which must still be reported as a blow-up (`_check_stable`).
        self._failsafe_speed = max(self._failsafe_speed, self.self_collision.take_peak_step() / dt)

    def step_frame(self) -> None:
        """Advance one output frame (`substeps` solver steps).

        Raises:
            SimulationError: positions became NaN or a particle runs away.
        """
        for _ in range(self.substeps):
            self.substep()
        self.frame += 1
        self.time = self.frame * self.frame_dt
        self._check_stable()

    def _check_stable(self) -> None:
        q, qd = self.state.particle_q, self.state.particle_qd
        failsafe_speed, self._failsafe_speed = self._failsafe_speed, 0.0
        if np.isfinite(q).all() and np.isfinite(qd).all():
            speed = float(np.sqrt(np.max(np.einsum("ij,ij->i", qd, qd))))
            if speed <= RUNAWAY_SPEED and failsafe_speed <= RUNAWAY_SPEED:
                return
            what = f"a particle moves at {max(speed, failsafe_speed):.3g} m/s"
            if failsafe_speed > speed:
                what += " (before the self-collision failsafe stopped it)"
        else:
            what = "positions became NaN"
        raise SimulationError(
            f"the simulation became unstable at frame {self.frame} (t = {self.time:.3f} s): {what}. "
            f"Use more substeps (now {self.substeps} per frame; [simulation] substeps or --substeps), "
            f'lower the cloth\'s stretch_stiffness, or the "xpbd" solver, which is stable at any stiffness.'
        )

    def run(
        self,
        out: str | Path | None = None,
        *,
        frames: int | None = None,
        on_frame: Callable[[int, int], None] | None = None,
    ) -> Path:
        """Simulate the whole scene, streaming every frame (the initial one included) to `out`.

        Args:
            out: result directory; default the scene's `[output] directory`.
            frames: number of frames to simulate; default the scene's duration times fps.
            on_frame: called as on_frame(frames_done, frames_total) after each frame.

        Returns:
            the result directory. On SimulationError or KeyboardInterrupt the frames before it are
            already on disk and the header records the status; the exception propagates.
        """
        out = Path(out if out is not None else self.scene.output.directory)
        total = self.frame_count if frames is None else frames
        if total < 1:
            raise SceneError(f"frames = {total}: must be an integer >= 1")
        writer = ResultWriter(
            out,
            scene=self.scene.to_dict(),
            faces=self.faces,
            particle_count=self.model.particle_count,
            fps=1.0 / self.frame_dt,
            dtype=self.model.dtype,
            extra={"substeps": self.substeps, "solver": self.solver.name},
        )
        started = time.perf_counter()
        with writer:
            writer.write_frame(self.time, self.state.particle_q)
            for done in range(1, total + 1):
                try:
                    self.step_frame()
                except SimulationError as exc:
                    writer.close("failed", message=str(exc), wall_time=time.perf_counter() - started)
                    raise
                writer.write_frame(self.time, self.state.particle_q)
                if on_frame is not None:
                    on_frame(done, total)
            writer.close("complete", wall_time=time.perf_counter() - started)
        return out

    def realtime_factor(self, wall_time: float) -> float:
        """Simulated time per wall-clock time for the frames simulated so far."""
        return self.time / wall_time if wall_time > 0 else math.inf
