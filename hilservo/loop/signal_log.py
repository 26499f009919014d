"""The controller's per-cycle log: a preallocated array memory-mapped onto ``signals.npy``.

Rows are written in place as the loop runs, so a killed process leaves every completed cycle on disk
(the kernel writes back the mapped pages). A written row's ``cycle`` is its index; the rows ahead are
made unwritten (NaN, ``cycle = -1``) a chunk at a time, and the file beyond them is a hole of zeros, so
``written_rows`` finds the end by bisection. The pages of the rows a chunk behind are handed back to the
kernel (they are in the file): a run of any length holds two chunks of its log. ``to_csv`` writes the
human-readable copy at the end.
"""

from __future__ import annotations

import math
import mmap
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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


CHUNK_ROWS = 16384  # rows made ready at a time (6.6 s at 0.4 ms, 2.9 MB)


def written_rows(data: np.ndarray) -> int:
    """How many rows of a (possibly still growing or killed) log are written: rows are written in order,
    and a written row's ``cycle`` is its index."""
    lo, hi = 0, len(data)
    while lo < hi:
        mid = (lo + hi) // 2
        if data[mid, 0] == mid:
            lo = mid + 1
        else:
            hi = mid
    return lo


def _mapping_of(data: np.ndarray) -> tuple[mmap.mmap | None, int]:
    """The file mapping under ``data`` (a ``np.memmap`` or a view of one) and where ``data`` starts in it."""
    base: Any = data
    while base is not None and not isinstance(getattr(base, "_mmap", None), mmap.mmap):
        base = getattr(base, "base", None)
    if base is None:
        return None, 0
    head = getattr(base, "offset", 0) % mmap.ALLOCATIONGRANULARITY
    return base._mmap, head + data.ctypes.data - base.ctypes.data


def blocks(data: np.ndarray, end: int | None = None, rows: int = CHUNK_ROWS) -> Iterator[np.ndarray]:
    """Rows 0..``end``-1 of ``data`` a block at a time. Where ``data`` maps a file (the log, or
    ``np.load(mmap_mode="r")`` of it), a block's pages go back to the kernel once the next is asked for:
    a pass over a log of any length holds one block (a consumer keeps copies, not views)."""
    end = len(data) if end is None else end
    mapped, head = _mapping_of(data)
    stride = data.strides[0]
    for a in range(0, end, rows):
        b = min(end, a + rows)
        yield data[a:b]
        if mapped is not None:
            lo = (head + a * stride) // mmap.PAGESIZE * mmap.PAGESIZE
            hi = (head + b * stride) // mmap.PAGESIZE * mmap.PAGESIZE
            if hi > lo:
                mapped.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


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
                data = np.lib.format.open_memmap(fresh, mode="w+", dtype=np.float64, shape=shape)  # a hole
                self.storage = "memory-mapped file, written as the loop runs"
            except OSError:  # some filesystems (9p, some network mounts) cannot map files shared
                self.storage = "memory, saved at the end (this filesystem cannot memory-map)"
        self.mapped: Any = data  # the np.memmap, flushed at the end
        # the rows as a plain array over the same pages: a row written into a np.memmap makes a memmap
        # view of it first (2 us a cycle)
        self.data: np.ndarray = np.empty(shape) if data is None else data.view(np.ndarray)
        self.rows_written = 0
        self.ready = 0  # rows made unwritten (NaN, cycle -1) so far
        self._released = 0  # bytes of the mapping handed back to the kernel
        self._mapped, self._head = _mapping_of(self.data)  # numpy's mmap of the file, for madvise
        self.prepare(0 if data is not None else rows - 1)
        if data is not None and fresh is not None and self.path is not None:
            # under its name only once its first rows say "not written": a reader (the console) never sees
            # the zeros of a new file as rows of cycle 0
            os.replace(fresh, self.path)

    def prepare(self, k: int) -> None:
        """Make the rows up to the chunk of row ``k`` unwritten, and hand back the pages a chunk behind it
        (between two cycles, once a chunk: the cycle loop calls it when ``k`` reaches ``ready``)."""
        n = len(self.data)
        while self.ready <= min(k, n - 1):
            a, b = self.ready, min(n, self.ready + CHUNK_ROWS)
            self.data[a:b] = np.nan
            self.data[a:b, 0] = -1.0
            self.ready = b
        if self._mapped is not None and k > 2 * CHUNK_ROWS:
            upto = (self._head + (k - CHUNK_ROWS) * self.data.strides[0]) // mmap.PAGESIZE * mmap.PAGESIZE
            if upto > self._released:
                self._mapped.madvise(mmap.MADV_DONTNEED, self._released, upto - self._released)
                self._released = upto

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.rows_written, INDEX[name]]

    def flush(self) -> None:
        """The rows written so far onto the file now (the kernel writes them back anyway, in its time)."""
        if self.mapped is not None:
            self.mapped.flush()

    def close(self) -> None:
        if self.mapped is not None:
            self.mapped.flush()
        elif self.path is not None:
            np.save(self.path, self.data)

    def to_csv(self, path: Path | str) -> None:
        with open(path, "w") as fh:
            fh.write(",".join(COLUMNS) + "\n")
            for block in blocks(self.data, self.rows_written):
                np.savetxt(fh, block, delimiter=",", fmt="%.10g")

    @staticmethod
    def load(path: Path | str) -> np.ndarray:
        """The rows a (possibly killed) run left in ``signals.npy``."""
        data = np.load(path, mmap_mode="r")
        return np.array(data[: written_rows(data)])
