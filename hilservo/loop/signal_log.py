"""The controller's per-cycle log: a preallocated array memory-mapped onto ``signals.npy``.

Rows are written in place as the loop runs, so a killed process leaves every completed cycle on disk
(the kernel writes back the mapped pages); unwritten rows keep ``cycle = -1``. ``to_csv`` writes the
human-readable copy at the end.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

COLUMNS = (
    "cycle", "t_s", "yd_x_m", "yd_y_m", "r_x_m", "r_y_m", "x_count", "y_count", "v_x_m_s", "v_y_m_s",
    "u_x_v", "u_y_v", "e_x_m", "e_y_m", "period_error_us", "enc_wait_us", "compute_us", "enc_ok",
    "dhat_x_v", "dhat_y_v", "jhat_x", "jhat_y",
)
INDEX = {name: i for i, name in enumerate(COLUMNS)}


def cycle_row(cycle, t_s, yd_x_m, yd_y_m, r_x_m, r_y_m, x_count, y_count, v_x_m_s, v_y_m_s, u_x_v, u_y_v, e_x_m,
              e_y_m, period_error_us, enc_wait_us, compute_us, enc_ok, dhat_x_v, dhat_y_v, jhat_x, jhat_y) -> tuple:
    """One row of ``COLUMNS``, its arguments named and ordered as the columns are (a test holds it)."""
    return (cycle, t_s, yd_x_m, yd_y_m, r_x_m, r_y_m, x_count, y_count, v_x_m_s, v_y_m_s, u_x_v, u_y_v, e_x_m,
            e_y_m, period_error_us, enc_wait_us, compute_us, enc_ok, dhat_x_v, dhat_y_v, jhat_x, jhat_y)


NAN = math.nan


def missed_row(cycle: int, t_s: float, yd_x_m: float, yd_y_m: float, r_x_m: float, r_y_m: float,
               period_error_us: float) -> tuple:
    """The row of a cycle without a measurement or without a command: the desired motion and the SYNC's
    lateness, NaN where nothing was measured or sent, ``enc_ok`` 0."""
    return cycle_row(cycle, t_s, yd_x_m, yd_y_m, r_x_m, r_y_m, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN,
                     period_error_us, NAN, NAN, 0.0, NAN, NAN, NAN, NAN)


class SignalLog:
    def __init__(self, rows: int, path: Path | str | None = None):
        self.path = Path(path) if path is not None else None
        shape = (rows, len(COLUMNS))
        self.storage = "memory"
        data: np.ndarray | None = None
        fresh = None
        if self.path is not None:
            fresh = self.path.with_name(self.path.name + ".new")
            try:
                data = np.lib.format.open_memmap(fresh, mode="w+", dtype=np.float64, shape=shape)
                self.storage = "memory-mapped file, written as the loop runs"
            except OSError:  # some filesystems (9p, some network mounts) cannot map files shared
                self.storage = "memory, saved at the end (this filesystem cannot memory-map)"
        self.data: np.ndarray = np.empty(shape) if data is None else data
        self.data[:] = np.nan
        self.data[:, 0] = -1.0
        if data is not None and fresh is not None and self.path is not None:
            # under its name only once every row says "not written": a reader (the console) never sees the
            # zeros of a new file as rows of cycle 0
            os.replace(fresh, self.path)
        self.rows_written = 0

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.rows_written, INDEX[name]]

    def close(self) -> None:
        if isinstance(self.data, np.memmap):
            self.data.flush()
        elif self.path is not None:
            np.save(self.path, self.data)

    def to_csv(self, path: Path | str) -> None:
        data = self.data[: self.rows_written]
        np.savetxt(path, data, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.10g")

    @staticmethod
    def load(path: Path | str) -> np.ndarray:
        """The rows a (possibly killed) run left in ``signals.npy``."""
        data = np.load(path, mmap_mode="r")
        return np.asarray(data[data[:, 0] >= 0])
