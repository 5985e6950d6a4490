"""Choosing, substep by substep, between a parallel and a serial run of a solver's kernels."""

from __future__ import annotations

__all__ = [
    "LaunchChooser",
    "LAUNCH_PROBE_INTERVAL",
    "LAUNCH_PROBE_INTERVAL_MAX",
    "LAUNCH_CLEARLY_SLOWER",
    "LAUNCH_AVERAGE_WEIGHT",
]

LAUNCH_PROBE_INTERVAL = 32
"""Substeps between two runs of the mode `LaunchChooser` does not use, after a probe that found
it faster (and at the start) ..."""

LAUNCH_PROBE_INTERVAL_MAX = 1024
"""... doubling after every probe that finds it clearly slower, up to this many substeps."""

LAUNCH_CLEARLY_SLOWER = 1.5
"""A probe this many times slower than the average of the mode in use is clearly slower; a
closer one (within the noise of a shared machine) keeps the interval at LAUNCH_PROBE_INTERVAL."""

LAUNCH_AVERAGE_WEIGHT = 0.25
"""Weight of the newest substep time in `LaunchChooser`'s exponential average of the mode in use."""


class LaunchChooser:
    """Runs a solver's substeps on all threads or on one, whichever measured faster.

    A parallel launch pays on an idle machine (about 2x on two cores), but when another process
    holds a core every launch waits for the descheduled thread, for up to a scheduler time slice:
    measured on the shared two-core machine, the mass-spring grid stencil took 8 ms per substep at
    any size from 128 x 128 to 512 x 512 against 0.3-10 ms on one thread, and the XPBD substep of
    a 64 x 64 cloth (a dozen launches) 47 ms against 0.75 ms while another process ran. So the
    substep time of the mode in use is tracked (an exponential average, weight
    LAUNCH_AVERAGE_WEIGHT) and, to follow a change of load, the other mode is run once (a probe)
    every `interval` substeps. A probe that is faster than the average of the mode in use
    switches to its mode; one that is clearly slower (LAUNCH_CLEARLY_SLOWER) doubles the
    interval, from LAUNCH_PROBE_INTERVAL up to LAUNCH_PROBE_INTERVAL_MAX, since on a busy machine
    a probe of the parallel mode can cost more than the dozens of substeps between probes (the
    47 ms above, every 32 substeps, doubled the average substep); a close one keeps it short.
    The two modes compute identically (no kernel's split of the work depends on the thread
    count), so the choice never changes a result, only the wall time. The first substep of each
    mode (compilation or cache loading) is not counted.

    Attributes:
        enabled: False (one chunk, or one thread) always chooses serial.
        cost: wall time [s] of a substep per mode (True = parallel): the average of the mode in
            use, the latest probe of the other; None until known.
        interval: substeps from one probe to the next.
        forced: a mode to use always instead of measuring (None: measure), for tests and
            benchmarks that compare the modes.
    """

    def __init__(self, *, enabled: bool, forced: bool | None = None):
        self.enabled = enabled
        self.forced = forced
        self.cost: dict[bool, float | None] = {True: None, False: None}
        self.interval = LAUNCH_PROBE_INTERVAL
        self._runs = {True: 0, False: 0}
        self._since_probe = 0
        self._probing = False

    def choose(self) -> bool:
        """The mode of the next substep (True = parallel)."""
        if self.forced is not None:
            return self.forced
        if not self.enabled:
            return False
        for mode in (True, False):
            if self._runs[mode] < 2:
                return mode
        best = self.cost[True] <= self.cost[False]
        self._since_probe += 1
        self._probing = self._since_probe >= self.interval
        if self._probing:
            self._since_probe = 0
            return not best
        return best

    def record(self, parallel: bool, seconds: float) -> None:
        """Account a substep of `seconds` [s] run in mode `parallel` (the one `choose` gave)."""
        self._runs[parallel] += 1
        if not self.enabled or self._runs[parallel] == 1:
            return
        if self._probing:
            self._probing = False
            self.cost[parallel] = seconds  # the mode's old average is stale
            if seconds > LAUNCH_CLEARLY_SLOWER * self.cost[not parallel]:
                self.interval = min(2 * self.interval, LAUNCH_PROBE_INTERVAL_MAX)
            else:
                self.interval = LAUNCH_PROBE_INTERVAL
            return
        old = self.cost[parallel]
        self.cost[parallel] = seconds if old is None else old + LAUNCH_AVERAGE_WEIGHT * (seconds - old)
