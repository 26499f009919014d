"""The controller's clock policies: what each ``Pacing`` (``hilservo.shared.pacing``) means for the cycle loop.

Each policy is an object of its own, tested alone (as ros2_control names each sleeping policy):

- ``LockstepClock``: SYNC k goes out as soon as command k-1 was sent; no deadlines, no wall clock.
- ``StrictClock`` (``realtime``): SYNC k at the absolute deadline t0 + k T (``wait_until``: sleep, then
  spin). A loop that wakes a period late or more skips the slots that passed: the table, in wall time,
  has moved on without commands, as under a time master that lost its slots.
- ``PacedClock``: the same deadlines, but after a pause the schedule re-anchors at the current slot.
  Nothing is skipped; the drive's paced clock advances one period per SYNC, so a pause costs the rig wall
  time, not motion. It waits ``enc_wait_periods`` for an ENCODER after a cycle that had one (a lost frame
  costs a cycle and a millisecond), ``miss_wait_s`` after one that had none (a drive stalled alone is
  waited for, not flooded with SYNCs that would each cost it a period), then re-anchors: that wait is
  the rig's, not a pause of the host. A drive slower than that (an FMU whose step costs more than the
  period) is waited for as long as it takes: the short wait is at least ``REPLY_MARGIN`` times the drive's
  reply time, learned from the first SYNC on (which is waited for long), so paced is exact at any plant
  speed; the rig's wall time stretches instead. The next SYNC is then due no earlier than the drive's
  usual reply (``drive_paced_cycles``): its slowness is the drive's, not a pause of the host.

Time comes from a ``TimeSource`` (``now()``, ``sleep(s)``): the system's by default, a fake one in tests.
Every scheduled clock counts the pauses it met (``PauseMeter``) for ``timing.host_pause*``.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

from hilservo.shared.pacing import Pacing
from hilservo.shared.waiting import SPIN_S, PauseMeter, wait_until

PACED_ENC_WAIT_PERIODS = 2.5
PACED_MISS_WAIT_S = 0.02
REPLY_MARGIN = 3.0  # paced: a drive whose replies take r is waited for at least this many r before a miss
REPLY_DECAY = 1 / 64  # per reply: how fast the learned reply time comes down after a slow one (it rises at once)
TYPICAL_GAIN = 1 / 16  # per reply: the drive's usual reply time, an average a pause of the host hardly moves


class TimeSource(Protocol):
    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class SystemTime:
    """The monotonic clock (``time.perf_counter``) and ``time.sleep``."""

    now = staticmethod(time.perf_counter)
    sleep = staticmethod(time.sleep)


SYSTEM_TIME = SystemTime()


class CycleClock:
    """The controller's clock policy: when SYNC k goes out, which slots passed unserved, how long the
    ENCODER frame is waited for. Its methods are the do-nothing ones each policy overrides as it needs."""

    pacing: Pacing

    def __init__(self, period_s: float, clock: TimeSource = SYSTEM_TIME, spin_s: float = SPIN_S):
        self.period = period_s
        self.time = clock
        self.spin_s = spin_s
        self.pauses = PauseMeter(period_s)  # wake-ups more than a period late: the host paused this loop
        self.t0 = 0.0
        self.error_us = math.nan  # how late the latest SYNC went out against its deadline (NaN: none)

    def start(self, delay_s: float = 0.0) -> None:
        self.t0 = self.time.now() + delay_s

    def skipped(self, k: int, remaining: int) -> int:
        """How many slots from ``k`` (at most ``remaining``) have passed unserved and are skipped."""
        return 0

    def wait(self, k: int) -> float:
        """Wait until SYNC ``k`` is due; return the wake time."""
        return self.time.now()

    def reply_timeout(self) -> float | None:
        """How long the link waits for this cycle's ENCODER frame (None: the link's own)."""
        return None

    def replied(self, k: int, ok: bool, now: float) -> None:
        """Cycle ``k``'s ENCODER frame came (``ok``) or not, by ``now``."""

    def wall_s(self) -> float:
        return self.time.now() - self.t0

    def report(self) -> dict:
        return self.pauses.report("host_pause")


class LockstepClock(CycleClock):
    """``lockstep``: SYNC k as soon as command k-1 was sent; no deadlines, nothing skipped."""

    pacing = Pacing.LOCKSTEP


class _DeadlineClock(CycleClock):
    def start(self, delay_s: float = 0.0) -> None:
        super().start(delay_s)
        self.anchor, self.k_anchor = self.t0, 0

    def deadline(self, k: int) -> float:
        return self.anchor + (k - self.k_anchor) * self.period

    def _late(self, k: int) -> float:
        """How late slot ``k`` is now, counted as a pause when it is a period or more."""
        return self.pauses.gap(0.0, self.time.now() - self.deadline(k))

    def wait(self, k: int) -> float:
        deadline = self.deadline(k)
        woke = wait_until(deadline, self.spin_s, self.time.now, self.time.sleep)
        self.error_us = (woke - deadline) * 1e6
        return woke


class StrictClock(_DeadlineClock):
    """``realtime``: fixed deadlines; the slots a pause passed over are skipped."""

    pacing = Pacing.REALTIME

    def skipped(self, k: int, remaining: int) -> int:
        late = self._late(k)
        return min(int(late / self.period), remaining) if late else 0


class PacedClock(_DeadlineClock):
    """``paced``: deadlines re-anchored after a pause; a drive that did not answer is waited for."""

    pacing = Pacing.PACED

    def __init__(self, period_s: float, clock: TimeSource = SYSTEM_TIME, spin_s: float = SPIN_S,
                 enc_wait_periods: float = PACED_ENC_WAIT_PERIODS, miss_wait_s: float = PACED_MISS_WAIT_S):
        super().__init__(period_s, clock, spin_s)
        self.short_wait = enc_wait_periods * period_s
        self.miss_wait = miss_wait_s
        self.missed_last = True  # the first reply is waited for long: it tells how fast this drive answers
        self.reply_s = 0.0  # the drive's reply time, learned (SYNC sent -> ENCODER received): the wait
        self.typical_s = math.nan  # its usual reply time: what sets the pace of a drive slower than the period
        self.drive_paced = 0
        self.woke = 0.0

    def skipped(self, k: int, remaining: int) -> int:
        late = self._late(k)
        if late:  # the rig's time waits: carry on from this slot, one period a SYNC
            self.anchor, self.k_anchor = self.deadline(k) + late, k
        return 0

    def wait(self, k: int) -> float:
        self.woke = super().wait(k)
        return self.woke

    def reply_timeout(self) -> float | None:
        wait = max(self.short_wait, REPLY_MARGIN * self.reply_s)
        return max(wait, self.miss_wait) if self.missed_last else wait

    def replied(self, k: int, ok: bool, now: float) -> None:
        if ok:  # a reply held up by a pause of the host counts at most as long as a miss's wait
            r = min(now - self.woke, self.miss_wait)
            self.reply_s = r if r > self.reply_s else self.reply_s + (r - self.reply_s) * REPLY_DECAY
            if math.isnan(self.typical_s):
                self.typical_s = r
            else:  # a reply held up by a pause moves it by a sixteenth of itself at most: a pause stays a pause
                self.typical_s += (min(r, 2 * self.typical_s) - self.typical_s) * TYPICAL_GAIN
            # from the slot's deadline, not from the wake-up: a pause of the host before the SYNC went out
            # stays a pause (the next slot is late by it), and only the drive's usual reply moves the schedule
            due = self.deadline(k) + self.typical_s
            if self.deadline(k + 1) < due:  # a drive slower than the period: the next SYNC waits for it
                self.anchor, self.k_anchor = due, k + 1
                self.drive_paced += 1
        elif self.missed_last:  # the schedule carries on from here; the wait was ours, not the host's
            self.anchor, self.k_anchor = now, k + 1
        self.missed_last = not ok


    def report(self) -> dict:
        return {**super().report(), "drive_paced_cycles": self.drive_paced}


CLOCKS: dict[Pacing, type[CycleClock]] = {Pacing.LOCKSTEP: LockstepClock, Pacing.REALTIME: StrictClock,
                                          Pacing.PACED: PacedClock}


def cycle_clock(pacing: Pacing, period_s: float, clock: TimeSource = SYSTEM_TIME, spin_s: float = SPIN_S) -> CycleClock:
    """The controller's clock policy for ``pacing``."""
    return CLOCKS[pacing](period_s, clock, spin_s)
