"""Paths from the user: G-code part programs and sampled CSV paths, turned into a ``Trajectory`` at the
control period. ``load_path(file)`` picks the reader by the file's ending (.csv, else G-code)."""

from __future__ import annotations

from pathlib import Path

from hilservo.motion.feed import FeedLimits
from hilservo.shared.pacing import PERIOD_S


def load_path(path: Path | str, period_s: float = PERIOD_S, limits: FeedLimits | None = None,
              dwell_s: float = 0.1):
    from hilservo.motion.csvpath import load_csv
    from hilservo.motion.gcode import load_gcode

    path = Path(path)
    if path.suffix.lower() == ".csv":
        return load_csv(path, period_s, dwell_s)
    return load_gcode(path, period_s, limits or FeedLimits(), dwell_s)


__all__ = ["FeedLimits", "load_path"]
