"""Choosing, substep by substep, between a parallel and a serial run of a solver's kernels."""

from __future__ import annotations

import statistics

__all__ = [
    "LaunchChooser",
    "LAUNCH_PROBE_INTERVAL",
    "LAUNCH_PROBE_INTERVAL_MAX",
    "LAUNCH_PROBE_LENGTH",
    "LAUNCH_PROBE_SPARE",
    "LAUNCH_STALLED",
]

LAUNCH_PROBE_INTERVAL = 32
"""Substeps between two probes of the mode `LaunchChooser` does not use, after a probe that found
it faster (and at the start) ..."""

LAUNCH_PROBE_INTERVAL_MAX = 1024
"""... doubling after every probe that finds it slower, up to this many substeps."""

LAUNCH_PROBE_LENGTH = 3
"""Typical substeps (see `LaunchChooser`) a probe runs in the other mode; the median of their
times is compared with the median of the last this many typical substeps of the mode in use."""

LAUNCH_PROBE_SPARE = 3
"""Substeps that are not typical a probe may meet before it is given up until the next interval."""

LAUNCH_STALLED = 4.0
"""A probe whose first substep takes this many times the mode in use's median ends there, as
slower: its mode is stalled (another process holds a core), and the rest of the probe would cost
as much again."""


class LaunchChooser:
    """Runs a solver's substeps on all threads or on one, whichever measured faster.

    A parallel launch pays on an idle machine (about 2x on two cores), but when another process
    holds a core every launch waits for the descheduled thread, for up to a scheduler time slice:
    measured on the shared two-core machine, the mass-spring grid stencil took 8 ms per substep at
    any size from 128 x 128 to 512 x 512 against 0.3-10 ms on one thread, and the XPBD substep of
    a 64 x 64 cloth (a dozen launches) 47 ms against 0.75 ms while another process ran. So the
    mode in use runs, and now and then the other mode is run for a few substeps (a probe,
    LAUNCH_PROBE_LENGTH) to follow a change of load. A probe whose median substep time is below
    the median of as many substeps of the mode in use just before it switches to its mode. One
    that is slower doubles the interval to the next, from LAUNCH_PROBE_INTERVAL up to
    LAUNCH_PROBE_INTERVAL_MAX: on a busy machine a probe of the parallel mode can cost more than
    the dozens of substeps between probes (the 47 ms above, every 32 substeps, doubled the average
    substep), and a stalled probe (LAUNCH_STALLED) ends after one substep. A long interval does not
    leave a mode that has become slow in use: as soon as its median exceeds the other mode's time
    at its last probe, the other is probed again.

    Substep times vary within a run: one that rebuilt the self-collision lists takes about ten
    times as long as the others (on the lecture's scene at 64 x 64, 5-6 ms against 0.6-1.2 ms
    on two threads), one that refreshed them up to 1.6 times. So only typical substeps (no
    rebuild; `record`) are timed, and medians of a few neighbouring ones are compared. The
    version before compared one probe substep with an exponential average of the mode in use,
    rebuilds included: one rebuild lifted the average above a probe of the slower mode, which
    then took over. On the lecture with self-collision at 64 x 64 (60 frames, 8 runs of each
    alternated in one process, two threads) it ran 17-32 % of the substeps on one thread, this
    one 2-22 %; medians 4.40 s against 4.24 s, with 4.13 s for all substeps on two threads.

    The two modes compute identically (no kernel's split of the work depends on the thread
    count), so the choice never changes a result, only the wall time. The first substep of each
    mode (compilation or cache loading) is not counted.

    Attributes:
        enabled: False (one chunk, or one thread) always chooses serial.
        cost: median wall time [s] of a typical substep per mode (True = parallel): of the last
            LAUNCH_PROBE_LENGTH of the mode in use, of the latest probe of the other; None until
            known.
        interval: substeps from one probe to the next.
        forced: a mode to use always instead of measuring (None: measure), for tests and
            benchmarks that compare the modes.
    """

    def __init__(self, *, enabled: bool, forced: bool | None = None):
        self.enabled = enabled
        self.forced = forced
        self.cost: dict[bool, float | None] = {True: None, False: None}
        self.interval = 0  # the first probe (of serial) as soon as parallel has a median
        self._mode = True
        self._recent: list[float] = []  # the last typical substep times of the mode in use
        self._probe: list[float] | None = None  # the probe's typical substep times, while probing
        self._spare = 0
        self._since_probe = 0
        self._runs = {True: 0, False: 0}

    def choose(self) -> bool:
        """The mode of the next substep (True = parallel)."""
        if self.forced is not None:
            return self.forced
        if not self.enabled:
            return False
        return self._mode if self._probe is None else not self._mode

    def record(self, parallel: bool, seconds: float, *, typical: bool = True) -> None:
        """Account a substep of `seconds` [s] run in mode `parallel` (the one `choose` gave).
        typical: False for a substep that did much more work than most (it rebuilt the
        self-collision lists), which is not timed; a probe then runs one substep more."""
        self._runs[parallel] += 1
        if self.forced is not None or not self.enabled or self._runs[parallel] == 1:
            return
        if self._probe is None:
            if typical:
                self._recent = (self._recent + [seconds])[-LAUNCH_PROBE_LENGTH:]
                self.cost[self._mode] = statistics.median(self._recent)
            self._since_probe += 1
            other = self.cost[not self._mode]
            due = self._since_probe >= self.interval or (other is not None and self.cost[self._mode] > other)
            if due and len(self._recent) == LAUNCH_PROBE_LENGTH:
                self._probe, self._spare = [], 0
            return
        if not typical:
            self._spare += 1
            if self._spare > LAUNCH_PROBE_SPARE:  # given up: the probe's mode stays unknown
                self._end_probe(self.interval)
            return
        self._probe.append(seconds)
        current = self.cost[self._mode]
        if len(self._probe) == 1 and seconds > LAUNCH_STALLED * current:
            self.cost[parallel] = seconds
            self._end_probe(2 * self.interval)
        elif len(self._probe) == LAUNCH_PROBE_LENGTH:
            probed = statistics.median(self._probe)
            self.cost[parallel] = probed
            if probed < current:
                self._mode = parallel
                self._recent = self._probe
                self._end_probe(LAUNCH_PROBE_INTERVAL)
            else:
                self._end_probe(2 * self.interval)

    def _end_probe(self, interval: int) -> None:
        self.interval = min(max(interval, LAUNCH_PROBE_INTERVAL), LAUNCH_PROBE_INTERVAL_MAX)
        self._probe = None
        self._since_probe = 0
