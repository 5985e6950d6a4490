"""The interface every solver implements."""

from __future__ import annotations

import time

import numba
import numpy as np

from clothsim import kernel_cache
from clothsim.self_collision import SelfCollision
from clothsim.solvers.common import HELPER_STAGES, LIST_REFRESH_STAGE, normal_gather
from clothsim.solvers.launch import LaunchChooser

__all__ = ["Solver"]


class Solver:
    """A cloth solver: advances a State by one substep.

    Subclasses implement `_substep` (predict -> detect contacts -> solve -> resolve contacts ->
    update velocities, in compiled code) and `default_substeps`; `step` runs `_substep` on all of
    Numba's threads or on one, whichever is faster now (`launch`), and repeats it when the
    self-collision buffers had to grow.

    Attributes:
        self_collision: the self-collision stage (`clothsim.self_collision.SelfCollision`) that
            `step` runs inside every substep; a disabled one until `use_self_collision`.
        launch: the choice between parallel and serial substeps
            (`clothsim.solvers.launch.LaunchChooser`).
        parallel: whether the substep being run has all of Numba's threads (set by `step`): on
            one thread, kernels whose parallel loops would only add launch overhead take their
            serial path instead (the result is bitwise the same).
    """

    name = "solver"

    compile_stages = ()
    """The stages that the substep kernel calls, but for those of
    `clothsim.solvers.common.HELPER_STAGES`, each as (stage, the names of the substep kernel's
    parameters it is passed, separated by spaces): a first compile compiles them in this process,
    in this order after the pair lists' refresh (`clothsim.solvers.common.LIST_REFRESH_STAGE`),
    while a helper process compiles the others (`clothsim.kernel_cache.compile_kernel`)."""

    def __init__(self, model):
        # Scratch buffers, allocated once: nothing is allocated on the hot path.
        self._normals = np.zeros((model.particle_count, 3), model.dtype)
        self._touched = np.zeros(model.particle_count, np.uint8)
        self._gravity = model.gravity.reshape(1, 3).astype(model.dtype)
        # Unsigned copies of index arrays: Numba checks every signed index for wraparound.
        self._tri_indices = model.tri_indices.astype(np.uint32)
        self._normal_gather = normal_gather(model.tri_indices, model.particle_count, model.dtype)
        self.self_collision = SelfCollision(model, enabled=False)
        self._threads = numba.get_num_threads()
        self.launch = LaunchChooser(enabled=self._threads > 1)
        self.parallel = self.launch.enabled
        self._entry_key = None
        self._entry = None

    def use_self_collision(self, self_collision: SelfCollision) -> None:
        """Run `self_collision` (built for this solver's model) inside every substep from now on."""
        self.self_collision = self_collision

    def default_substeps(self, model, frame_dt: float) -> int:
        """Substeps per frame of length frame_dt [s] when the scene does not say."""
        raise NotImplementedError

    def step(self, model, state_in, state_out, contacts, dt: float) -> None:
        """Advance state_in by dt [s] into state_out (the caller swaps them)."""
        parallel = self.launch.choose()
        self.parallel = parallel
        if not parallel:
            numba.set_num_threads(1)
        rebuilds = self.self_collision.rebuilds
        started = time.perf_counter()
        try:
            self._substep(model, state_in, state_out, contacts, dt)
        finally:
            if not parallel:
                numba.set_num_threads(self._threads)
        elapsed = time.perf_counter() - started
        self.launch.record(parallel, elapsed, typical=self.self_collision.rebuilds == rebuilds)
        if self.self_collision.needs_retry():  # the pair buffers were grown: run the substep again
            self.step(model, state_in, state_out, contacts, dt)

    def _substep(self, model, state_in, state_out, contacts, dt: float) -> None:
        """One substep from state_in into state_out, on the current number of Numba threads."""
        raise NotImplementedError

    def _run_compiled(self, kernel, args, tuples) -> None:
        """kernel(*args) through its compiled entry point for these arguments' types; tuples: the
        collider and self-collision arrays among them; args[:8]: the state and scratch arrays.

        Numba's dispatcher types every argument on every call, and the collider and
        self-collision namedtuples have dozens of fields: calling the compiled entry point
        directly saves ~8 us per substep (measured: 29 -> 21 us for a 32 x 32 mass-spring cloth,
        a third of its substep). The argument types change only when one of those namedtuples is
        replaced (buffers grown) or a state array is swapped for one of another type, so the entry
        point is looked up again only then.
        """
        arrays = tuple((a.dtype, a.ndim, a.flags.c_contiguous, a.flags.writeable) for a in args[:8])
        cached = self._entry_key
        if (
            cached is None
            or cached[0][0] is not tuples[0]
            or cached[0][1] is not tuples[1]
            or cached[1] != arrays
        ):
            types = tuple(kernel.typeof_pyval(a) for a in args)
            if types not in kernel.overloads:
                own = (LIST_REFRESH_STAGE, *self.compile_stages)
                kernel_cache.compile_kernel(kernel, types, args, HELPER_STAGES, own)
            self._entry = kernel.overloads[types].entry_point
            self._entry_key = (tuples, arrays)  # holds the tuples: `is` cannot match a new one
        self._entry(*args)
