"""A feed-, acceleration- and jerk-limited motion along a chain of lines and arcs, sampled at the period.

Every block starts and ends at rest (exact stop, G61: no blending across corners). Its speed ramps up and
down with the septic smoothstep of the circle's ramps (``hilservo.motion.trajectory``), s(tau) = 35 tau^4 -
84 tau^5 + 70 tau^6 - 20 tau^7, so acceleration and jerk are continuous and zero at both ends. A ramp to
speed V lasts Tr = max(2.1875 V / A, sqrt(7.5132 V / J)): 2.1875 and 7.5132 are the largest s' and |s''|,
so the path's acceleration stays within A and its jerk within J. A block too short to reach its feed runs
at the highest speed that fits; on an arc the feed is also capped at sqrt(A R), the speed whose
centripetal acceleration is A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hilservo.motion.trajectory import Trajectory, _smoothstep7

S1_MAX = 35.0 / 16.0  # max s'(tau)
S2_MAX = 7.513188403792246  # max |s''(tau)|


@dataclass(frozen=True)
class FeedLimits:
    rapid_m_s: float = 10.0 / 60.0  # G0's feed
    max_acc_m_s2: float = 1.5
    max_jerk_m_s3: float = 30.0


@dataclass(frozen=True)
class Segment:
    """A line (``radius`` 0) or an arc from ``start``; ``feed`` in m/s (0: a dwell of ``dwell_s``)."""

    start: tuple[float, float]
    end: tuple[float, float]
    feed: float
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    sweep: float = 0.0  # signed angle of an arc (+ counter-clockwise)
    dwell_s: float = 0.0
    line_no: int = 0

    @property
    def length(self) -> float:
        if self.dwell_s:
            return 0.0
        if self.radius:
            return abs(self.sweep) * self.radius
        return math.dist(self.start, self.end)

    def point(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position (x, y) and unit tangent (tx, ty) at arc lengths ``s`` along the segment."""
        if self.radius:
            sign = 1.0 if self.sweep > 0 else -1.0
            a0 = math.atan2(self.start[1] - self.center[1], self.start[0] - self.center[0])
            a = a0 + sign * s / self.radius
            x = self.center[0] + self.radius * np.cos(a)
            y = self.center[1] + self.radius * np.sin(a)
            return x, y, -sign * np.sin(a), sign * np.cos(a)
        length = self.length or 1.0
        ux, uy = (self.end[0] - self.start[0]) / length, (self.end[1] - self.start[1]) / length
        return self.start[0] + ux * s, self.start[1] + uy * s, np.full_like(s, ux), np.full_like(s, uy)


def ramp_time(v: float, limits: FeedLimits) -> float:
    return max(S1_MAX * v / limits.max_acc_m_s2, math.sqrt(S2_MAX * v / limits.max_jerk_m_s3))


def block_speed(seg: Segment, limits: FeedLimits) -> float:
    """The block's top speed: its feed, capped on an arc, lowered until both ramps fit in its length."""
    v = seg.feed
    if seg.radius:
        v = min(v, math.sqrt(limits.max_acc_m_s2 * seg.radius))
    length = seg.length
    if v * ramp_time(v, limits) <= length:  # the two ramps cover v * Tr
        return v
    lo, hi = 0.0, v
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mid * ramp_time(mid, limits) <= length:
            lo = mid
        else:
            hi = mid
    return lo


def sample(segments: list[Segment], period_s: float, limits: FeedLimits, dwell_s: float,
           name: str) -> Trajectory:
    """The motion along ``segments``, then ``dwell_s`` at rest, at the period, relative to the start."""
    plans = []
    t = 0.0
    for seg in segments:
        if seg.dwell_s:
            plans.append((seg, t, seg.dwell_s, 0.0, 0.0))
            t += seg.dwell_s
            continue
        if seg.length <= 0.0:
            continue
        v = block_speed(seg, limits)
        tr = ramp_time(v, limits)
        cruise = max(seg.length - v * tr, 0.0) / v
        plans.append((seg, t, 2 * tr + cruise, v, tr))
        t += 2 * tr + cruise
    n = int(math.ceil((t + dwell_s) / period_s)) + 1
    times = np.arange(n) * period_s
    start = segments[0].start if segments else (0.0, 0.0)
    pos = np.empty((2, n))
    vel = np.zeros((2, n))
    pos[0, :], pos[1, :] = start
    for seg, t0, dur, v, tr in plans:
        inside = (times >= t0) & (times < t0 + dur)
        end_x, end_y = seg.end
        pos[0, times >= t0 + dur], pos[1, times >= t0 + dur] = end_x, end_y
        if not np.any(inside) or seg.dwell_s:
            continue
        tau = times[inside] - t0
        s, speed = _along(tau, dur, v, tr, seg.length)
        x, y, tx, ty = seg.point(s)
        pos[0, inside], pos[1, inside] = x, y
        vel[0, inside], vel[1, inside] = speed * tx, speed * ty
    pos -= np.array([[start[0]], [start[1]]])
    return Trajectory(period_s, times, pos, vel, name)


def _along(tau: np.ndarray, dur: float, v: float, tr: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance and speed at local times ``tau`` of a rest-to-rest block (ramp, cruise, ramp)."""
    s = np.empty_like(tau)
    speed = np.empty_like(tau)
    up = tau < tr
    sv, si = _smoothstep7(tau[up] / tr)
    speed[up], s[up] = v * sv, v * tr * si
    down = tau > dur - tr
    sv, si = _smoothstep7((dur - tau[down]) / tr)
    speed[down], s[down] = v * sv, length - v * tr * si
    mid = ~up & ~down
    speed[mid], s[mid] = v, v * tr / 2 + v * (tau[mid] - tr)
    return s, speed
