"""Shared pieces of every controller: nominal axis model, velocity estimate, the two-axis wrapper."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy import signal

from hilservo.shared.commands import Commands

PAPER_NOMINAL = {
    "x": (0.58522, 32.385),  # J_xid V/(m/s^2), B_xid V/(m/s), Section V-A
    "y": (0.7216, 32.19),
}
PAPER_FRICTION_V = {"x": 0.22, "y": 0.24}  # f_xM, f_yM of eq. (29)


@dataclass(frozen=True)
class AxisNominal:
    """The nominal model J_n y'' + B_n y' = mu of eq. (8)."""

    jn: float
    bn: float

    @property
    def lam(self) -> float:
        """lambda = B_n / J_n of eq. (9)."""
        return self.bn / self.jn


class VelocityEstimator:
    """Difference of two consecutive positions through a first-order low-pass at ``corner_rad_s``
    (Section V-A: 3750 rad/s), discretised ``zoh`` (v(k) = a v(k-1) + (1 - a) raw(k), a = e^{-w T}: the
    recursive filter a DSP runs) or ``bilinear`` (a zero at z = -1 that also removes the Nyquist part)."""

    __slots__ = ("a1", "b0", "b1", "period", "raw_prev", "v", "y_prev")

    def __init__(self, period_s: float, corner_rad_s: float = 3750.0, method: str = "zoh"):
        if method not in ("zoh", "bilinear"):
            raise ValueError(f"unknown velocity filter discretisation {method!r} (zoh, bilinear)")
        num, den, _ = signal.cont2discrete(([corner_rad_s], [1.0, corner_rad_s]), period_s, method=method)
        num = np.pad(num.ravel(), (2 - num.size, 0))
        if method == "zoh":  # the sample of raw(k) acts at once (the difference is already a step behind)
            num = num[::-1]
        self.b0, self.b1 = float(num[0] / den[0]), float(num[1] / den[0])
        self.a1 = float(den[1] / den[0])
        self.period = period_s
        self.reset(0.0)

    def reset(self, y0: float) -> None:
        self.y_prev, self.raw_prev, self.v = y0, 0.0, 0.0

    def update(self, y: float, gap: int = 1) -> float:
        """The estimate after position ``y``, ``gap`` periods after the previous one (1 unless cycles were
        skipped)."""
        raw = (y - self.y_prev) / (self.period if gap == 1 else gap * self.period)
        self.v = self.b0 * raw + self.b1 * self.raw_prev - self.a1 * self.v
        self.y_prev, self.raw_prev = y, raw
        return self.v


def cosine_stop(p0: float, v0: float, t: float, stop_s: float) -> tuple[float, float, float]:
    """Position, velocity and acceleration ``t`` into a stop from (``p0``, ``v0``): the velocity ramps to
    zero as (1 + cos(pi t / stop_s)) / 2 (no jerk step at the end), then the position holds."""
    t = min(t, stop_s)
    pos = p0 + v0 / 2 * (t + stop_s / math.pi * math.sin(math.pi * t / stop_s))
    vel = v0 * (1 + math.cos(math.pi * t / stop_s)) / 2
    acc = -v0 * math.pi / (2 * stop_s) * math.sin(math.pi * t / stop_s) if t < stop_s else 0.0
    return pos, vel, acc


class AxisLaw(Protocol):
    name: str
    r: list  # the reference the law tracks (logged)
    d_hat: float
    j_hat: float

    def reset(self) -> None: ...

    def step(self, k: int, y: float, v: float) -> float: ...

    def plan_stop(self, k: int, end: int, stop_s: float, desired: list) -> None:
        """From cycle ``k``, come to rest in ``stop_s`` (``cosine_stop``) and hold to ``end``; ``desired``,
        the loop's desired positions of this axis, is rewritten with the law's own."""


class XYController:
    """Two axis laws fed by encoder counts; ``step`` returns both commands: in volts, or, where the laws
    command positions (``commands = Commands.POSITION``: the drive's own loop, ``hilservo.controllers.drive_loop``),
    target positions in encoder counts from the start.

    The desired positions (for the tracking error e = y_d - y, logged by the runner) are the trajectory's.
    """

    def __init__(self, laws: Sequence[AxisLaw], resolution_m: Sequence[float], period_s: float,
                 velocity_corner_rad_s: float = 3750.0, velocity_filter: str = "zoh"):
        self.laws = tuple(laws)
        self.name = self.laws[0].name
        kinds = {Commands.of(getattr(law, "commands", Commands.VOLTS)) for law in self.laws}
        if len(kinds) > 1:
            raise ValueError(f"the axes' laws command different things ({', '.join(sorted(map(str, kinds)))})")
        self.commands: Commands = kinds.pop()
        self.resolution = tuple(float(r) for r in resolution_m)
        self.estimators = tuple(VelocityEstimator(period_s, velocity_corner_rad_s, velocity_filter) for _ in self.laws)
        self.period = period_s
        self.v = [0.0, 0.0]
        self.k_prev = -1

    def reset(self, counts: Sequence[int] = (0, 0)) -> None:
        self.k_prev = -1
        for law, est, c, res in zip(self.laws, self.estimators, counts, self.resolution):
            law.reset()
            est.reset(c * res)

    def plan_stop(self, k: int, desired: Sequence[Any], stop_s: float, settle_cycles: int) -> int:
        """Replace the run from cycle ``k`` by a controlled stop: each axis comes to rest in ``stop_s`` and
        holds for ``settle_cycles``; each law plans its own (``AxisLaw.plan_stop``) and rewrites ``desired``.
        Returns the cycle at which the run ends."""
        n = len(desired[0])
        end = min(n, k + max(1, int(round(stop_s / self.period))) + settle_cycles)
        for law, d in zip(self.laws, desired):
            law.plan_stop(k, end, stop_s, d)
        return end

    def step(self, k: int, cx: int, cy: int) -> tuple[float, float]:
        lx, ly = self.laws
        ex, ey = self.estimators
        yx = cx * self.resolution[0]
        yy = cy * self.resolution[1]
        gap = k - self.k_prev if self.k_prev >= 0 else 1
        self.k_prev = k
        vx = ex.update(yx, gap)
        vy = ey.update(yy, gap)
        self.v[0], self.v[1] = vx, vy
        if self.commands is Commands.POSITION:  # target positions, in encoder counts from the start
            return round(lx.step(k, yx, vx) / self.resolution[0]), round(ly.step(k, yy, vy) / self.resolution[1])
        return lx.step(k, yx, vx), ly.step(k, yy, vy)

