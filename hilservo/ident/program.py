"""The identification run: a schedule of tests per axis and the law that runs it, within a safe envelope.

Both axes run the same schedule at once (the axes are mechanically independent). Per axis:

1. **friction sweep**: constant-velocity moves out and back at each speed of ``speeds_m_s``; at constant
   velocity the command is what friction and damping take, u = B v + f(v) (eq. (7) with y'' = 0);
2. **breakaway**: at rest and released (u = 0), the voltage ramps at ``breakaway_rate_v_s`` until the
   encoder has moved ``breakaway_m`` (two counts of a 1 um encoder); then the loop holds where it is.
   Three times in each direction;
3. **frequency response**: a multisine (random phases, lines ``frf_lines``) added to the loop's command
   while the axis moves at ``frf_speed_m_s``, so that friction keeps one sign and the axis stays linear.
   One period to settle, then ``frf_periods`` measured, in each direction.

Between and during the tests a PD loop on the schedule's reference holds the axis, with gains from
``gain_inertia`` (a guess of J, V per m/s^2; the loop stays stable and stiff enough from half to twice it).
The envelope: the axis stays within ``travel_m`` of where it started and below twice the fastest
sweep speed (``OVERSPEED_CYCLES`` in a row above it ends it), the command within ``max_volts``; leaving it
raises ``EnvelopeExceeded`` and the cycle loop stops the run and disables the drive, with the reason.
``amplitude`` scales the multisine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from hilservo.motion.trajectory import Trajectory
from hilservo.shared.pacing import PERIOD_S

SETTLE_S = 0.15
# over the speed limit this many cycles in a row: in strict real time a late SYNC stretches one cycle's
# difference (the estimate divides by the period), a runaway stays fast
OVERSPEED_CYCLES = 10
# the holding loop's error is clamped here: in strict real time a pause of the host moves the reference on
# while the axis coasts, and an unclamped loop would catch up at a run (the schedule's own largest is 0.3 mm)
MAX_ERROR_M = 0.5e-3


class EnvelopeExceeded(Exception):
    """The axis left the identification's envelope; the message says where and by how much."""


@dataclass(frozen=True)
class Segment:
    kind: str  # "sweep", "breakaway", "frf"
    start: int  # first cycle
    stop: int  # one past the last cycle
    direction: int  # +1 or -1
    speed_m_s: float = 0.0  # sweep, frf: the constant velocity (the measured window is [start, stop))
    ramp_from: int = 0  # breakaway: the cycle the ramp starts at (released from ``start``)


@dataclass(frozen=True)
class Program:
    period_s: float = PERIOD_S
    speeds_m_s: tuple[float, ...] = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032)
    sweep_hold_s: float = 0.3
    accel_m_s2: float = 0.5
    breakaway_rate_v_s: float = 0.25
    breakaway_window_s: float = 1.6
    breakaway_repeats: int = 3
    breakaway_m: float = 2e-6
    frf_speed_m_s: float = 0.016
    frf_period_s: float = 0.5
    frf_periods: int = 3
    # the lines, on odd multiples of the period's 2 Hz grid: the even ones between them carry no excitation,
    # only the noise, quantisation and distortion the estimates' intervals are taken from
    frf_lines: tuple[float, ...] = field(default_factory=lambda: tuple(
        [2.0 * k for k in range(1, 50, 2)] + [110.0, 130.0, 150.0, 182.0, 210.0, 250.0, 302.0, 350.0, 402.0,
                                              462.0, 522.0, 602.0]))
    frf_volts_per_line: float = 0.012  # at 10 Hz, rising in proportion to frequency above it
    frf_volts_low: float = 0.06  # each line up to 20 Hz, where the holding loop keeps the motion small
    amplitude: float = 1.0
    travel_m: float = 0.04
    max_volts: float = 6.0
    gain_inertia: float = 0.6
    wn_rad_s: float = 100.0
    seed: int = 1

    def __post_init__(self):
        if not 0 < self.amplitude <= 1:
            raise ValueError(f"amplitude {self.amplitude:g}: must be in (0, 1]")
        if self.travel_m <= 0 or self.max_volts <= 0 or self.gain_inertia <= 0:
            raise ValueError("travel_m, max_volts and gain_inertia must be positive")
        if min(self.speeds_m_s) <= 0 or self.frf_speed_m_s <= 0:
            raise ValueError("speeds must be positive")

    @classmethod
    def from_params(cls, params: dict, period_s: float) -> Program:
        """The program a run's ``--param`` pairs name (the law and the analysis build the same one)."""
        return replace(cls(period_s=period_s), **{k: params[k] for k in cls._scalars() if k in params})

    def params(self) -> dict:
        """The scalar fields, as ``--param`` pairs carry them (the tuples keep their defaults)."""
        return {f: getattr(self, f) for f in self._scalars()}

    @classmethod
    def _scalars(cls) -> list[str]:
        return [f for f in cls.__dataclass_fields__ if f not in ("frf_lines", "speeds_m_s")]

    @property
    def frf_cycles(self) -> int:
        return int(round(self.frf_period_s / self.period_s))

    def multisine(self) -> np.ndarray:
        """One period of the excitation, V: the lines on the period's frequency grid, random phases."""
        n = self.frf_cycles
        k = np.arange(n)
        rng = np.random.default_rng(self.seed)
        out = np.zeros(n)
        df = 1.0 / (n * self.period_s)
        for f in self.frf_lines:
            line = int(round(f / df))
            if 0 < line < n // 2:
                f_line = line * df
                a = (self.frf_volts_low if f_line <= 20.0 else self.frf_volts_per_line * max(1.0, f_line / 10.0))
                a *= self.amplitude
                out += a * np.cos(2 * np.pi * line * k / n + rng.uniform(0, 2 * np.pi))
        return out

    def excited_bins(self) -> np.ndarray:
        n = self.frf_cycles
        df = 1.0 / (n * self.period_s)
        return np.array(sorted({int(round(f / df)) for f in self.frf_lines if 0 < round(f / df) < n // 2}))

    def build(self) -> tuple[Trajectory, list[Segment], np.ndarray]:
        """The reference motion (both axes alike), the segments, and the excitation (V) per cycle."""
        T = self.period_s
        pos: list[float] = [0.0]
        vel: list[float] = [0.0]
        ff: list[float] = [0.0]
        segments: list[Segment] = []

        def hold(seconds: float) -> None:
            for _ in range(int(round(seconds / T))):
                pos.append(pos[-1])
                vel.append(0.0)
                ff.append(0.0)

        def move(speed: float, direction: int, hold_s: float, kind: str, excitation: np.ndarray | None = None):
            """Smooth (cosine) acceleration to ``direction * speed``, constant speed for ``hold_s`` (the
            segment), smooth deceleration to rest."""
            ramp = max(4, int(math.ceil(math.pi * speed / (2 * self.accel_m_s2) / T)))
            v_target = direction * speed
            profile = [v_target * (1 - math.cos(math.pi * (j + 1) / ramp)) / 2 for j in range(ramp)]
            for v in profile:
                pos.append(pos[-1] + (vel[-1] + v) / 2 * T)
                vel.append(v)
                ff.append(0.0)
            start = len(pos)
            steady = int(round(hold_s / T))
            for j in range(steady):
                pos.append(pos[-1] + v_target * T)
                vel.append(v_target)
                ff.append(0.0 if excitation is None else float(excitation[j % excitation.size]))
            segments.append(Segment(kind, start, len(pos), direction, speed))
            for v in reversed(profile[:-1]):
                pos.append(pos[-1] + (vel[-1] + v) / 2 * T)
                vel.append(v)
                ff.append(0.0)
            pos.append(pos[-1] + vel[-1] / 2 * T)
            vel.append(0.0)
            ff.append(0.0)

        hold(SETTLE_S)
        for speed in self.speeds_m_s:
            for direction in (1, -1):
                move(speed, direction, self.sweep_hold_s, "sweep")
                hold(0.05)
        for direction in (1, -1):
            for _ in range(self.breakaway_repeats):
                start = len(pos)
                hold(self.breakaway_window_s)
                segments.append(Segment("breakaway", start, len(pos), direction,
                                        ramp_from=start + int(round(0.1 / T))))
        ms = self.multisine()
        for direction in (1, -1):
            move(self.frf_speed_m_s, direction, (self.frf_periods + 1) * self.frf_period_s, "frf", ms)
            hold(0.1)
        hold(SETTLE_S)
        n = len(pos)
        p, v = np.array(pos), np.array(vel)
        if np.max(np.abs(p)) > self.travel_m:
            raise ValueError(f"the schedule needs {np.max(np.abs(p)) * 1e3:.1f} mm of travel, more than "
                             f"travel_m = {self.travel_m * 1e3:g} mm: lower the speeds or raise travel_m")
        traj = Trajectory(T, np.arange(n) * T, np.vstack([p, p]), np.vstack([v, v]), "identification")
        return traj, segments, np.array(ff)


class IdentificationAxis:
    """One axis's identification law (``Program``): a PD loop on the schedule's reference, the multisine
    added, and the breakaway ramps in the open loop. Built as the built-in laws are (``plan_stop`` of its
    own: a controlled stop ends the excitation and the ramps too)."""

    zpetc = None
    d_hat = math.nan
    j_hat = math.nan

    def __init__(self, program: Program, desired_pos: np.ndarray, desired_vel: np.ndarray, axis: str):
        self.program = program
        self.name = "identification"
        self.axis = axis
        _, self.segments, ff = program.build()
        self.r = desired_pos  # the reference, the loop's own array (a stop rewrites it)
        self.desired_vel = desired_vel
        n = len(desired_pos)  # the schedule's length; another path's (a check on the circle) is cut or padded
        self.ff = ff[:n].tolist() + [0.0] * max(0, n - ff.size)
        self.friction_ff = [0.0] * len(desired_pos)
        j = program.gain_inertia
        self.kp, self.kd = j * program.wn_rad_s ** 2, 2.0 * j * program.wn_rad_s
        self.ramp = np.full(len(desired_pos), -1, dtype=np.int64)  # cycle -> breakaway segment index
        for i, s in enumerate(self.segments):
            if s.kind == "breakaway":
                self.ramp[s.start:s.stop] = i
        self.max_speed = 2.0 * max(*program.speeds_m_s, program.frf_speed_m_s)
        self.reset()

    def reset(self) -> None:
        self.released_at = math.nan  # the position at release of the current breakaway
        self.broke_away: dict[int, int] = {}  # breakaway segment -> the cycle motion was detected
        self.stopped = False
        self.fast = 0  # consecutive cycles above the speed limit

    def step(self, k: int, y: float, v: float) -> float:
        p = self.program
        if abs(y) > p.travel_m:
            raise EnvelopeExceeded(f"{self.axis} at {y * 1e3:+.3f} mm left its travel window of "
                                   f"+-{p.travel_m * 1e3:g} mm")
        self.fast = self.fast + 1 if abs(v) > self.max_speed else 0
        if self.fast >= OVERSPEED_CYCLES:
            raise EnvelopeExceeded(f"{self.axis} at {v * 1e3:+.1f} mm/s exceeded {self.max_speed * 1e3:.1f} mm/s "
                                   f"for {OVERSPEED_CYCLES} cycles")
        i = -1 if self.stopped else int(self.ramp[k])
        if i >= 0 and i not in self.broke_away:
            s = self.segments[i]
            if k == s.start:
                self.released_at = y
            if k < s.ramp_from:
                return 0.0  # released: the spring of a two-mass axis relaxes, the axis stays stuck
            if abs(y - self.released_at) >= p.breakaway_m * 0.999:
                self.broke_away[i] = k
            else:
                return min(p.max_volts, p.breakaway_rate_v_s * (k - s.ramp_from) * p.period_s) * s.direction
        if i >= 0 and k == self.broke_away.get(i):
            self.r[k:self.segments[i].stop] = y  # hold where it broke away
        e = max(-MAX_ERROR_M, min(MAX_ERROR_M, self.r[k] - y))  # after a pause, catch up gently
        u = self.kp * e + self.kd * (self.desired_vel[k] - v) + (0.0 if self.stopped else self.ff[k])
        return max(-p.max_volts, min(p.max_volts, u))

    def plan_stop(self, k: int, end: int, stop_s: float, desired: list) -> None:
        """Ctrl-C: no more excitation or ramps; the loop brings the axis to rest where it is headed."""
        from hilservo.controllers.base import cosine_stop

        self.stopped = True
        p0, v0 = desired[k], float(self.desired_vel[k])
        for j in range(k, min(len(desired), end + 1)):  # the run ends at ``end``
            pos, self.desired_vel[j], _ = cosine_stop(p0, v0, (j - k) * self.program.period_s, stop_s)
            desired[j] = self.r[j] = pos


def law(ctx) -> IdentificationAxis:
    """The plug-in factory (``--controller hilservo.ident.program:law``); ``ctx.params`` are the program's."""
    return IdentificationAxis(Program.from_params(ctx.params, ctx.period_s), ctx.desired_pos, ctx.desired_vel,
                              ctx.axis)


law.builtin = True  # type: ignore[attr-defined]  # it has what the loop reads of a law, as the built-ins do
