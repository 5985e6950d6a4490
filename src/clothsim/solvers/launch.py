"""Choosing, substep by substep, between a parallel and a serial run of a solver's kernels."""

from __future__ import annotations

__all__ = ["LaunchChooser", "LAUNCH_PROBE_INTERVAL", "LAUNCH_AVERAGE_WEIGHT"]

LAUNCH_PROBE_INTERVAL = 32
"""Every this many substeps, `LaunchChooser` runs one in the mode it does not use."""

LAUNCH_AVERAGE_WEIGHT = 0.25
"""Weight of the newest substep time in `LaunchChooser`'s exponential averages."""


class LaunchChooser:
    """Runs a solver's substeps on all threads or on one, whichever measured faster.

    A parallel launch pays on an idle machine (about 2x on two cores), but when another process
    holds a core every launch waits for the descheduled thread, for up to a scheduler time slice:
    measured on the shared two-core machine, the mass-spring grid stencil took 8 ms per substep at
    any size from 128 x 128 to 512 x 512 against 0.3-10 ms on one thread, and the XPBD substep of
    a 128 x 128 cloth (some thirty launches) 10.6 ms against 3.1 ms. So each mode's substep
    time is tracked (an exponential average, weight LAUNCH_AVERAGE_WEIGHT) and the faster one
    used, with one substep in the other mode every LAUNCH_PROBE_INTERVAL substeps to follow a
    change of load. The two modes compute identically (no kernel's split of the work depends on
    the thread count), so the choice never changes a result, only the wall time. The first
    substep of each mode (compilation or cache loading) is not counted.

    Attributes:
        enabled: False (one chunk, or one thread) always chooses serial.
        cost: average wall time [s] of a substep per mode (True = parallel), None until known.
        forced: a mode to use always instead of measuring (None: measure), for tests and
            benchmarks that compare the modes.
    """

    def __init__(self, *, enabled: bool, forced: bool | None = None):
        self.enabled = enabled
        self.forced = forced
        self.cost: dict[bool, float | None] = {True: None, False: None}
        self._runs = {True: 0, False: 0}
        self._count = 0

    def choose(self) -> bool:
        """The mode of the next substep (True = parallel)."""
        if self.forced is not None:
            return self.forced
        if not self.enabled:
            return False
        self._count += 1
        for mode in (True, False):
            if self._runs[mode] < 2:
                return mode
        best = self.cost[True] <= self.cost[False]
        return (not best) if self._count % LAUNCH_PROBE_INTERVAL == 0 else best

    def record(self, parallel: bool, seconds: float) -> None:
        """Account a substep of `seconds` [s] run in mode `parallel`."""
        self._runs[parallel] += 1
        if not self.enabled or self._runs[parallel] == 1:
            return
        old = self.cost[parallel]
        self.cost[parallel] = seconds if old is None else old + LAUNCH_AVERAGE_WEIGHT * (seconds - old)
