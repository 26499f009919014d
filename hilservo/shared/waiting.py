"""Waiting for a deadline, and telling a host pause from a late wake-up.

One wait for every real-time loop of the rig (the controller's cycle, ``hilservo latency``'s probe): sleep
until ``spin_s`` before the deadline, then spin. On a virtual machine a sleeping process may wake late by
tens of milliseconds when the host pauses the whole machine; ``PauseMeter`` records those intervals so
that a run can say what it absorbed (``timing.host_pause*`` in summary.json) and a watchdog can judge a
silence by the time in which its own process actually ran.
"""

from __future__ import annotations

import math
import time

SPIN_S = 0.00015
PAUSE_S = 0.001  # a gap this much longer than the wait asked for: the process was not running


def wait_until(deadline: float, spin_s: float = SPIN_S, perf=time.perf_counter, sleep=time.sleep) -> float:
    """Sleep until ``spin_s`` before ``deadline`` (perf_counter seconds), spin to it; return the wake time."""
    remaining = deadline - perf()
    if remaining > spin_s:
        sleep(remaining - spin_s)
    now = perf()
    while now < deadline:
        now = perf()
    return now


class PauseMeter:
    """Intervals in which this process could not run: count, longest, total, and a running clock.

    ``gap(expected_s, actual_s)``: a wait that should have taken ``expected_s`` took ``actual_s``; beyond
    ``expected_s + threshold_s`` the difference is a pause. ``running(now)`` is ``now`` minus every pause
    so far: the clock a pause-aware watchdog reads.
    """

    def __init__(self, threshold_s: float = PAUSE_S):
        self.threshold = threshold_s
        self.count = 0
        self.total_s = 0.0
        self.max_s = 0.0

    def gap(self, expected_s: float, actual_s: float) -> float:
        extra = actual_s - max(expected_s, 0.0)
        if extra <= self.threshold:
            return 0.0
        self.count += 1
        self.total_s += extra
        if extra > self.max_s:
            self.max_s = extra
        return extra

    def running(self, now: float) -> float:
        return now - self.total_s

    def report(self, prefix: str = "host_pause") -> dict:
        return {f"{prefix}s": self.count, f"{prefix}_max_ms": round(self.max_s * 1e3, 3),
                f"{prefix}_total_ms": round(self.total_s * 1e3, 3)}


def realtime_factor(plant_s: float, wall_s: float) -> float | None:
    """Plant (rig) time per wall second: 1 in strict real time, below 1 where the rig waited out pauses."""
    return round(plant_s / wall_s, 4) if wall_s > 0 and math.isfinite(wall_s) else None
