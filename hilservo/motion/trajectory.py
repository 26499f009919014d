"""Desired X-Y trajectories (paper Section V-D, Fig. 5).

The circle: radius 20 mm, feed 7 m/min. The table accelerates on the circle to the feed rate, runs one full
circle, then decelerates to a stop. The angular velocity ramps follow the septic smoothstep
s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7, so the angular acceleration and its first two
derivatives are continuous ("an angular acceleration profile with continuous derivatives up to second
order"). The start point is the top of the circle, so X velocity reverses twice and Y once, at about
0.40 s and 0.94 s (X) and 0.67 s (Y) for a 0.26 s ramp (the paper: 0.4, 0.92 and 0.65 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hilservo.shared.pacing import PERIOD_S


@dataclass(frozen=True)
class Trajectory:
    """Sampled desired positions and velocities, one sample per control period, relative to the start.

    ``t``, ``pos`` and ``vel`` are arrays, or (``repeated``) produced on demand: an index or a slice of
    them costs its own length, and ``np.asarray`` the whole run. The cycle reads them by slices, so a run
    of any length holds one repetition of its path."""

    period_s: float
    t: np.ndarray
    pos: np.ndarray  # shape (2, N): x, y in m
    vel: np.ndarray  # shape (2, N): m/s
    name: str = ""

    @property
    def cycles(self) -> int:
        return self.t.size

    @property
    def pass_cycles(self) -> int:
        """The cycles of one pass of the path: a repetition of a ``repeated`` one, else all of it."""
        return self.pos.n if isinstance(self.pos, Repeating) else self.cycles


class Repeating:
    """``base`` (shape (n,) or (rows, n)) back to back ``reps`` times along its last axis, never held whole:
    indexing and slicing as a NumPy array of shape ``shape`` would, each result computed from ``base``."""

    def __init__(self, base: np.ndarray, reps: int):
        self.base, self.reps, self.n = base, reps, base.shape[-1]
        self.shape = (*base.shape[:-1], self.n * reps)
        self.ndim, self.size, self.dtype = base.ndim, int(np.prod(self.shape)), base.dtype

    def __len__(self) -> int:
        return self.shape[0]

    def _wrap(self, key) -> np.ndarray | int:
        """Indices along the last axis into ``base``."""
        total = self.shape[-1]
        if isinstance(key, slice):
            return np.arange(*key.indices(total)) % self.n
        k = int(key)
        if not -total <= k < total:
            raise IndexError(f"index {k} out of range for {total} samples")
        return (k + total if k < 0 else k) % self.n

    def __getitem__(self, key):
        if self.ndim == 1:
            return self.base[self._wrap(key)]
        row, cols = key if isinstance(key, tuple) else (key, slice(None))
        if isinstance(cols, slice) and cols == slice(None) and not isinstance(row, slice):
            return Repeating(self.base[row], self.reps)  # one row: still repeating
        return self.base[row][..., self._wrap(cols)]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = np.tile(self.base, (1,) * (self.ndim - 1) + (self.reps,))
        return whole if dtype is None else whole.astype(dtype)


class Ramp:
    """``k * period_s`` for k < ``n``, as ``np.arange(n) * period_s`` gives it, never held whole."""

    def __init__(self, n: int, period_s: float):
        self.n, self.period_s = n, period_s
        self.shape, self.ndim, self.size, self.dtype = (n,), 1, n, np.dtype(float)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key):
        if isinstance(key, slice):
            return np.arange(*key.indices(self.n)) * self.period_s
        k = int(key) + (self.n if int(key) < 0 else 0)
        if not 0 <= k < self.n:
            raise IndexError(f"index {key} out of range for {self.n} samples")
        return np.float64(k) * self.period_s

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return np.arange(self.n, dtype=dtype or float) * self.period_s


def _smoothstep7(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s(tau) and its integral S(tau) = int_0^tau s, for tau in [0, 1]."""
    s = tau**4 * (35 - 84 * tau + 70 * tau**2 - 20 * tau**3)
    integral = tau**5 * (7 - 14 * tau + 10 * tau**2 - 2.5 * tau**3)
    return s, integral


def circle(period_s: float = PERIOD_S, radius_m: float = 0.02, feed_m_per_s: float = 7.0 / 60.0,
           ramp_s: float = 0.26, dwell_s: float = 0.16) -> Trajectory:
    """One circle at constant feed between smooth ramps, then ``dwell_s`` at rest."""
    if min(period_s, radius_m, feed_m_per_s, ramp_s) <= 0 or dwell_s < 0:
        raise ValueError("period, radius, feed and ramp must be positive; dwell non-negative")
    w = feed_m_per_s / radius_m  # angular velocity at the feed rate
    ramp_angle = w * ramp_s / 2.0
    if 2 * ramp_angle > 2 * math.pi:
        raise ValueError("ramps too long for one circle")
    cruise_s = (2 * math.pi - 2 * ramp_angle) / w
    end_s = 2 * ramp_s + cruise_s
    n = int(round((end_s + dwell_s) / period_s)) + 1
    t = np.arange(n) * period_s
    theta = np.empty(n)
    omega = np.empty(n)
    a = t < ramp_s
    s, integral = _smoothstep7(t[a] / ramp_s)
    omega[a], theta[a] = w * s, w * ramp_s * integral
    c = (t >= ramp_s) & (t < ramp_s + cruise_s)
    omega[c], theta[c] = w, ramp_angle + w * (t[c] - ramp_s)
    d = (t >= ramp_s + cruise_s) & (t < end_s)
    tau = (end_s - t[d]) / ramp_s  # mirror image of the acceleration ramp
    s, integral = _smoothstep7(tau)
    omega[d], theta[d] = w * s, 2 * math.pi - w * ramp_s * integral
    e = t >= end_s
    omega[e], theta[e] = 0.0, 2 * math.pi
    phi = math.pi / 2 + theta  # start at the top of the circle
    pos = np.vstack([radius_m * np.cos(phi), radius_m * (np.sin(phi) - 1.0)])
    vel = np.vstack([-radius_m * np.sin(phi) * omega, radius_m * np.cos(phi) * omega])
    return Trajectory(period_s, t, pos, vel, f"circle r={radius_m * 1e3:g} mm, {feed_m_per_s * 60:g} m/min")


def velocity_reversals(traj: Trajectory, axis: int) -> list[float]:
    """Times at which the desired velocity of ``axis`` changes sign (not counting start and stop)."""
    v = traj.vel[axis]
    moving = np.abs(v) > 1e-9
    sign = np.sign(v[moving])
    idx = np.nonzero(np.diff(sign))[0]
    return [float(traj.t[moving][i + 1]) for i in idx]


def repeated(traj: Trajectory, seconds: float) -> Trajectory:
    """``traj`` back to back, as many whole times as it takes to last ``seconds`` (it must end where it
    starts, at rest, like the circle), held as one repetition (``Repeating``). Whole repetitions, so that
    the run ends at rest: a path cut in mid-motion leaves the ZPETC's preview a step at its end (a
    full-scale command in the last cycle)."""
    gap_m = float(np.max(np.abs(traj.pos[:, -1] - traj.pos[:, 0])))
    if gap_m > 1e-12:
        raise ValueError(f"ends {gap_m * 1e3:.4g} mm from where it starts (only a trajectory that ends at rest "
                         "where it started can be repeated)")
    if np.max(np.abs(traj.vel[:, -1])) > 0:
        raise ValueError("does not end at rest (only a trajectory that ends at rest where it started can be "
                         "repeated)")
    reps = max(1, -(-int(round(seconds / traj.period_s)) // traj.cycles))
    pos, vel = Repeating(np.asarray(traj.pos), reps), Repeating(np.asarray(traj.vel), reps)
    return Trajectory(traj.period_s, Ramp(reps * traj.cycles, traj.period_s), pos, vel,  # type: ignore[arg-type]
                      f"{traj.name}, repeated {seconds:g} s")


def tangent_circle(period_s: float = PERIOD_S, radius_m: float = 0.02, feed_m_per_s: float = 7.0 / 60.0,
                   ramp_s: float = 0.35, dwell_s: float = 0.1) -> Trajectory:
    """The Fig. 9 path: a straight acceleration segment along +Y, tangent to the circle at its +X point,
    one circle counter-clockwise at the constant feed, then a straight deceleration segment along +Y.

    On the lines the speed follows the septic smoothstep (so Y's acceleration is continuous); entering and
    leaving the circle, X's acceleration jumps between 0 and the centripetal feed^2 / radius, which is the
    discontinuity of Section V-D (at about 0.35 s and 1.42 s for the paper's circle).
    """
    if min(period_s, radius_m, feed_m_per_s, ramp_s) <= 0 or dwell_s < 0:
        raise ValueError("period, radius, feed and ramp must be positive; dwell non-negative")
    f, r = feed_m_per_s, radius_m
    ramp_len = f * ramp_s / 2.0
    circle_s = 2 * math.pi * r / f
    end_s = 2 * ramp_s + circle_s
    n = int(round((end_s + dwell_s) / period_s)) + 1
    t = np.arange(n) * period_s
    pos = np.empty((2, n))
    vel = np.empty((2, n))
    a = t < ramp_s  # accelerating along +Y towards (r, 0)
    s, integral = _smoothstep7(t[a] / ramp_s)
    pos[0, a], pos[1, a] = r, -ramp_len + f * ramp_s * integral
    vel[0, a], vel[1, a] = 0.0, f * s
    c = (t >= ramp_s) & (t < ramp_s + circle_s)
    theta = f * (t[c] - ramp_s) / r
    pos[0, c], pos[1, c] = r * np.cos(theta), r * np.sin(theta)
    vel[0, c], vel[1, c] = -f * np.sin(theta), f * np.cos(theta)
    d = t >= ramp_s + circle_s  # decelerating along +Y, mirror image of the first segment
    tau = np.clip((t[d] - ramp_s - circle_s) / ramp_s, 0.0, 1.0)
    s, integral = _smoothstep7(1.0 - tau)
    pos[0, d], pos[1, d] = r, ramp_len - f * ramp_s * integral
    vel[0, d], vel[1, d] = 0.0, f * s
    pos -= np.array([[r], [-ramp_len]])  # relative to the start
    return Trajectory(period_s, t, pos, vel,
                      f"lines tangent to a circle r={r * 1e3:g} mm, {f * 60:g} m/min")
