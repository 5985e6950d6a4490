"""The interface every solver implements."""

from __future__ import annotations

import numpy as np

from clothsim.self_collision import SelfCollision

__all__ = ["Solver"]


class Solver:
    """A cloth solver: advances a State by one substep.

    Subclasses implement `step` (predict -> detect contacts -> solve -> resolve contacts ->
    update velocities) and `default_substeps`.

    Attributes:
        self_collision: the self-collision stage (`clothsim.self_collision.SelfCollision`) that
            `step` runs inside every substep; a disabled one until `use_self_collision`.
    """

    name = "solver"

    def __init__(self, model):
        # Scratch buffers, allocated once: nothing is allocated on the hot path.
        self._normals = np.zeros((model.particle_count, 3), model.dtype)
        self._touched = np.zeros(model.particle_count, np.uint8)
        self._gravity = model.gravity.reshape(1, 3).astype(model.dtype)
        # Unsigned copies of index arrays: Numba checks every signed index for wraparound.
        self._tri_indices = model.tri_indices.astype(np.uint32)
        self.self_collision = SelfCollision(model, enabled=False)

    def use_self_collision(self, self_collision: SelfCollision) -> None:
        """Run `self_collision` (built for this solver's model) inside every substep from now on."""
        self.self_collision = self_collision

    def default_substeps(self, model, frame_dt: float) -> int:
        """Substeps per frame of length frame_dt [s] when the scene does not say."""
        raise NotImplementedError

    def step(self, model, state_in, state_out, contacts, dt: float) -> None:
        """Advance state_in by dt [s] into state_out (the caller swaps them)."""
        raise NotImplementedError
