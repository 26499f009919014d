"""A frame's receive stamp (CLOCK_REALTIME, the kernel's) on the node's own clock (``time.perf_counter``).

The offset between the two clocks is sampled by reading the wall clock on both sides of the node's clock:
only a bracket tight enough (``TIGHT_S``) is believed, so a pause of the host between two readings (steal
time on a virtual machine, a preemption) never shifts an arrival. Reading the two clocks once each, in turn,
had it shifted by the whole pause: a drive stalled for a millisecond between them took the master's next
SYNC for one sent a millisecond too soon, a second master's.

A step of the wall clock (NTP, a hypervisor setting the guest's time) changes the offset at once, and a
frame stamped before the step but read after it would map by the step: ahead, a SYNC waiting in the socket
looked sent too soon. The clock keeps the offset before the latest step and the span of the node's clock in
which it happened: stamped before the step, a frame maps on the old offset to no later than the span's end;
after it, on the new one to no earlier than its start. Where only one offset fits, it places the frame;
where both fit (a stamp within the step's size of it) or none, it cannot be placed (NaN: the node takes
its own receive time, and judges nothing by it).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

TIGHT_S = 20e-6  # the wall clock's two readings this close: the bracket is believed (error at most half)
STEP_S = 100e-6  # the offset moved this much between two believed brackets: the wall clock stepped


class StampClock:
    def __init__(self, perf: Callable[[], float] = time.perf_counter, wall: Callable[[], float] = time.time):
        self.perf, self.wall = perf, wall
        self.offset: float | None = None  # perf - wall, from the latest tight bracket
        self.at = 0.0  # the perf reading of that bracket
        self.before: float | None = None  # the offset before the latest step of the wall clock
        self.step_span = (0.0, 0.0)  # the perf readings between which it stepped
        self.sample()

    def sample(self) -> None:
        """One bracket: wall, perf, wall; kept if tight."""
        w1 = self.wall()
        p = self.perf()
        w2 = self.wall()
        if w2 - w1 <= TIGHT_S or (self.offset is None and w2 >= w1):
            offset = p - 0.5 * (w1 + w2)
            if self.offset is not None and abs(offset - self.offset) > STEP_S:
                self.before, self.step_span = self.offset, (self.at, p)
            self.offset, self.at = offset, p

    def arrival(self, stamp: float) -> float:
        """The receive stamp ``stamp`` (wall-clock seconds) on the perf clock; NaN for a stamp taken while
        the wall clock stepped, which neither offset places."""
        self.sample()
        assert self.offset is not None
        new = stamp + self.offset
        if self.before is None:
            return new
        old = stamp + self.before
        # stamped before the step, the old offset places it by the step's end; after, the new one from its start
        fits_old, fits_new = old <= self.step_span[1], new >= self.step_span[0]
        if fits_new and not fits_old:
            return new
        if fits_old and not fits_new:
            return old
        return math.nan
