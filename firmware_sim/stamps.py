"""A frame's receive stamp (CLOCK_REALTIME, the kernel's) on the node's own clock (``time.perf_counter``).

The offset between the two clocks is sampled by reading the wall clock on both sides of the node's clock:
only a bracket tight enough (``TIGHT_S``) is believed, so a pause of the host between two readings (steal
time on a virtual machine, a preemption) never shifts an arrival. Reading the two clocks once each, in turn,
had it shifted by the whole pause: a drive stalled for a millisecond between them took the master's next
SYNC for one sent a millisecond too soon, a second master's.
"""

from __future__ import annotations

import time
from collections.abc import Callable

TIGHT_S = 20e-6  # the wall clock's two readings this close: the bracket is believed (error at most half)


class StampClock:
    def __init__(self, perf: Callable[[], float] = time.perf_counter, wall: Callable[[], float] = time.time):
        self.perf, self.wall = perf, wall
        self.offset: float | None = None  # perf - wall, from the latest tight bracket
        self.sample()

    def sample(self) -> None:
        """One bracket: wall, perf, wall; kept if tight."""
        w1 = self.wall()
        p = self.perf()
        w2 = self.wall()
        if w2 - w1 <= TIGHT_S or (self.offset is None and w2 >= w1):
            self.offset = p - 0.5 * (w1 + w2)

    def arrival(self, stamp: float) -> float:
        """The receive stamp ``stamp`` (wall-clock seconds) on the perf clock."""
        self.sample()
        assert self.offset is not None
        return stamp + self.offset
