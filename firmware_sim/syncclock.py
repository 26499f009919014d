"""The drive's sampling instants, locked to the SYNC schedule (what a drive's SYNC PLL does).

A drive does not latch its encoders when a SYNC frame happens to arrive: it samples at its own instants,
locked to the master's SYNC period. Both sides read the same monotonic clock here, so there is no
frequency to track, only the phase: the instant of slot n is ``base + n T + offset``, where ``offset`` is
the least ``arrival - base - n T`` over the last ``window`` SYNCs (the minimum filter NTP applies to its
delays). A SYNC sent or delivered late never lowers that minimum, so it does not move the sample; a
changed schedule (more than a period off the prediction, either way) locks afresh.
"""

from __future__ import annotations

from collections import deque


class SyncClock:
    def __init__(self, period_s: float, counter_modulo: int = 256, window: int = 64):
        self.period = period_s
        self.modulo = counter_modulo
        self.window = window
        self.relocks = 0
        self.reset()

    def reset(self) -> None:
        self.base = 0.0
        self.n: int | None = None  # the latest slot, counted from the lock
        self.counter = 0
        self.minima: deque = deque()  # (slot, offset), offsets increasing: a sliding minimum
        self.last: float | None = None  # the latest sampling instant
        self.scheduled: float | None = None  # the latest SYNC's instant on the schedule it came on, or broke

    @property
    def next_sample(self) -> float:
        """The instant at which the next SYNC's sample is due (infinite before the first SYNC)."""
        return float("inf") if self.last is None else self.last + self.period

    def _lock(self, counter: int, arrival: float) -> float:
        self.base, self.n, self.counter = arrival, 0, counter
        self.minima.clear()
        self.minima.append((0, 0.0))
        self.last = self.scheduled = arrival
        return arrival

    def sample(self, counter: int, arrival: float) -> float:
        """The sampling instant of SYNC ``counter`` that arrived at ``arrival`` (same clock)."""
        if self.n is None:
            return self._lock(counter, arrival)
        slots = (counter - self.counter) % self.modulo
        n = self.n + (slots or self.modulo)
        offset = arrival - self.base - n * self.period
        minima = self.minima
        if abs(offset - minima[0][1]) > self.period:  # not the schedule this clock follows
            self.relocks += 1
            predicted = self.base + n * self.period + minima[0][1]
            self._lock(counter, arrival)
            self.scheduled = predicted
            return arrival
        while minima and minima[-1][1] >= offset:
            minima.pop()
        minima.append((n, offset))
        while minima[0][0] <= n - self.window:
            minima.popleft()
        self.n, self.counter = n, counter
        self.last = self.scheduled = self.base + n * self.period + minima[0][1]
        return self.last


class SyncFloor:
    """The earliest the master's SYNC of each slot can come. The master sends SYNC n at its deadline or
    later, never before, and its schedule only ever moves later (a paced master re-anchors after a pause),
    so the least ``arrival - n T`` seen this session is a floor under every SYNC it sends; one that comes
    more than ``EARLY_FRACTION`` of a period before its slot's floor is another node's (a second master).
    The floor is known only once it has seen SYNCs on time, so nothing is judged before ``SETTLE_SYNCS`` of
    them (a master's first SYNCs may all come late). A SYNC that comes late, lost SYNCs and skipped slots are
    all consistent with it."""

    EARLY_FRACTION = 0.5
    SETTLE_SYNCS = 64

    def __init__(self, period_s: float, counter_modulo: int = 256):
        self.period = period_s
        self.modulo = counter_modulo
        self.reset()

    def reset(self) -> None:
        self.n: int | None = None  # the latest slot of the session, counted from its first SYNC
        self.counter = 0
        self.least = 0.0  # the least arrival - n T
        self.seen = 0  # SYNCs added this session

    def _slot(self, counter: int) -> int:
        assert self.n is not None
        return self.n + ((counter - self.counter) % self.modulo or self.modulo)

    def too_soon(self, counter: int, arrival: float) -> bool:
        """SYNC ``counter`` at ``arrival`` comes more than ``EARLY_FRACTION`` of a period before its slot's floor."""
        return (self.n is not None and self.seen >= self.SETTLE_SYNCS
                and arrival < self.least + (self._slot(counter) - self.EARLY_FRACTION) * self.period)

    def add(self, counter: int, arrival: float) -> None:
        """SYNC ``counter``, accepted, came at ``arrival``."""
        self.seen += 1
        if self.n is None:
            self.n, self.counter, self.least = 0, counter, arrival
            return
        self.n = self._slot(counter)
        self.counter = counter
        self.least = min(self.least, arrival - self.n * self.period)
