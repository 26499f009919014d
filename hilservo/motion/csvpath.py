"""A path as sampled points, ``t_s, x_m, y_m`` (a header line, rows at any rate), resampled to the period.

The points are joined by a cubic spline (scipy's, not-a-knot), so the desired velocity is the spline's
derivative. A time that does not increase, or a stretch that would need more than the amplifiers give
(the nominal model's J a + B v beyond 10 V on an axis), is one error line naming the row.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from hilservo.controllers.base import PAPER_NOMINAL
from hilservo.motion.trajectory import Trajectory
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.schema import ConfigError

COLUMNS = ("t_s", "x_m", "y_m")
AMPLIFIER_V = 10.0


def load_csv(path: Path | str, period_s: float = PERIOD_S, dwell_s: float = 0.1) -> Trajectory:
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    if not rows or tuple(c.strip() for c in rows[0]) != COLUMNS:
        raise ConfigError(f"{path}: row 1: the header must be {','.join(COLUMNS)}")
    data: list[tuple[int, float, float, float]] = []
    for i, row in enumerate(rows[1:], 2):
        if not row or not "".join(row).strip():
            continue
        try:
            ti, xi, yi = (float(v) for v in row)
        except ValueError:
            raise ConfigError(f"{path}: row {i}: need three numbers t_s, x_m, y_m, got {','.join(row)!r}") from None
        if not all(np.isfinite((ti, xi, yi))):
            raise ConfigError(f"{path}: row {i}: not a finite number")
        if data and ti <= data[-1][1]:
            raise ConfigError(f"{path}: row {i}: t_s = {ti:g} does not increase (the row before: {data[-1][1]:g})")
        data.append((i, ti, xi, yi))
    if len(data) < 4:
        raise ConfigError(f"{path}: need at least 4 rows of points")
    line_of = np.array([d[0] for d in data])
    t, x, y = (np.array([d[k] for d in data]) for k in (1, 2, 3))
    t = t - t[0]
    n = int(np.floor(t[-1] / period_s)) + 1
    times = np.arange(n) * period_s
    pos = np.empty((2, n + int(round(dwell_s / period_s))))
    vel = np.zeros_like(pos)
    for axis, (values, (jn, bn)) in enumerate(zip((x, y), (PAPER_NOMINAL["x"], PAPER_NOMINAL["y"]))):
        spline = CubicSpline(t, values - values[0])
        need = np.abs(jn * spline(times, 2) + bn * spline(times, 1))
        if need.max() > AMPLIFIER_V:
            k = int(np.argmax(need))
            row = line_of[min(np.searchsorted(t, times[k]), len(t) - 1)]
            raise ConfigError(f"{path}: row {row}: t_s = {times[k] + data[0][1]:g}: the path needs "
                              f"{need[k]:.1f} V on {'xy'[axis]} (the amplifiers give {AMPLIFIER_V:g} V)")
        pos[axis, :n] = spline(times)
        vel[axis, :n] = spline(times, 1)
        pos[axis, n:] = pos[axis, n - 1]
    vel[:, n - 1:] = 0.0  # the end of the path: at rest, held for the dwell
    return Trajectory(period_s, np.arange(pos.shape[1]) * period_s, pos, vel, f"CSV path {path.name}")
