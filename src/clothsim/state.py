"""State: the time-varying arrays of a cloth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["State"]


@dataclass
class State:
    """Positions and velocities of every particle.

    Attributes:
        particle_q: positions [m], shape (particle_count, 3), float32 or float64 (the model's dtype).
        particle_qd: velocities [m/s], shape (particle_count, 3), same dtype.
    """

    particle_q: np.ndarray
    particle_qd: np.ndarray

    @classmethod
    def zeros(cls, particle_count: int, dtype: np.dtype | type = np.float32) -> State:
        return cls(np.zeros((particle_count, 3), dtype), np.zeros((particle_count, 3), dtype))

    def copy(self) -> State:
        return State(self.particle_q.copy(), self.particle_qd.copy())

    def assign(self, other: State) -> None:
        """Copy `other`'s arrays into this state's arrays (no reallocation)."""
        self.particle_q[:] = other.particle_q
        self.particle_qd[:] = other.particle_qd
