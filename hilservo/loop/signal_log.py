"""The controller's per-cycle log: ``signals.npy``, written in place as the loop runs.

A file run maps a window of ``WINDOW_ROWS`` rows of the file at a time, the one the loop writes in, so a
killed process leaves every completed cycle on disk (the kernel writes back the mapped pages) and a run
of any length maps one window: real time's ``mlockall`` locks and faults in every page mapped, so the
whole file mapped once locked the whole run into memory. A window's rows are made unwritten (NaN,
``cycle = -1``) when it is mapped, and the file beyond it is a hole of zeros: a written row is one whose
``cycle`` is its index, and ``written_rows`` finds the end by bisection. After the run ``rows()`` maps the
file to read, and ``blocks`` hands its pages back as a pass goes. ``to_csv`` writes the human-readable
copy at the end.
"""

from __future__ import annotations

import ctypes
import ctypes.util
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


CHUNK_ROWS = 16384  # rows a pass over the log reads at a time (``blocks``), 2.9 MB
WINDOW_ROWS = 512  # rows of the file mapped while the loop writes (0.2 s at 0.4 ms, 90 kB), and the next
FILL_ROWS = 8  # rows of the next window made ready a cycle, from half-way through this one
KEEP_EVERY_ROWS = 4096  # a keeper beside the loop is given the rows written this often


def written_rows(data: np.ndarray, start: int = 0) -> int:
    """How many rows of a (possibly still growing or killed) log are written: rows are written in order,
    and a written row's ``cycle`` is its index. ``start``: a row from which on every row written is kept
    (a keep policy's, ``DroppedSpans.end``)."""
    lo, hi = min(start, len(data)), len(data)
    while lo < hi:
        mid = (lo + hi) // 2
        if data[mid, 0] == mid:
            lo = mid + 1
        else:
            hi = mid
    return lo


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_libc.mmap.restype = ctypes.c_void_p
_libc.mmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long)
MS_SYNC = 4  # msync's flag (Linux)


def _mapping_of(data: np.ndarray) -> int | None:
    """The address of the file mapping under ``data`` (a ``np.memmap`` or a view of one), None for none."""
    base: Any = data
    while base is not None and not isinstance(getattr(base, "_mmap", None), mmap.mmap):
        base = getattr(base, "base", None)
    if base is None:
        return None
    return base.ctypes.data - getattr(base, "offset", 0) % mmap.ALLOCATIONGRANULARITY


def hand_back(mapping: int, lo: int, hi: int) -> None:
    """Give the pages ``lo``..``hi`` (bytes, page-aligned) of a shared file mapping back to the kernel:
    unlocked first (``mlockall`` locks every page, and a locked page cannot be dropped), then dropped (the
    data is in the file: a later read maps it again). Best effort: a call that fails costs memory only."""
    if hi > lo:
        address, length = ctypes.c_void_p(mapping + lo), ctypes.c_size_t(hi - lo)
        _libc.munlock(address, length)
        _libc.madvise(address, length, mmap.MADV_DONTNEED)


def _page(n: int) -> int:
    return n // mmap.PAGESIZE * mmap.PAGESIZE


def blocks(data: np.ndarray, end: int | None = None, rows: int = CHUNK_ROWS) -> Iterator[np.ndarray]:
    """Rows 0..``end``-1 of ``data`` a block at a time. Where ``data`` maps a file (the log, or
    ``np.load(mmap_mode="r")`` of it), a block's pages go back to the kernel once the next is asked for:
    a pass over a log of any length holds one block (a consumer keeps copies, not views)."""
    end = len(data) if end is None else end
    mapping = _mapping_of(data)
    start, stride = (data.ctypes.data - mapping if mapping is not None else 0), data.strides[0]
    for a in range(0, end, rows):
        b = min(end, a + rows)
        yield data[a:b]
        if mapping is not None:
            hand_back(mapping, _page(start + a * stride), _page(start + b * stride))


# A keep policy's dropped rows (``hilservo.analysis.keep``): the spans listed in ``signals.dropped`` beside
# ``signals.npy``, a ``first end`` line each; a dropped row reads as zeros, whose ``cycle`` is not its index,
# so a reader that knows nothing of the policy takes it for a row never written.


def dropped_path(npy: Path) -> Path:
    return npy.with_name(npy.stem + ".dropped")


class DroppedSpans:
    """The spans a keeper dropped from ``npy`` so far, read from ``signals.dropped`` as it grows (only its
    new lines each time)."""

    def __init__(self, npy: Path):
        self.path = dropped_path(Path(npy))
        self.spans: list[tuple[int, int]] = []
        self._read = 0

    @classmethod
    def of(cls, npy: Path | str | None) -> DroppedSpans | None:
        """The spans of ``npy`` where a keep policy dropped rows from it, else None (every row kept)."""
        return cls(Path(npy)) if npy is not None and dropped_path(Path(npy)).exists() else None

    def update(self) -> list[tuple[int, int]]:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._read)
                new = fh.read()
        except OSError:
            return self.spans
        whole = new[: new.rfind(b"\n") + 1]  # a line still being written waits for the next look
        self._read += len(whole)
        for line in whole.decode().splitlines():
            a, b = line.split()
            self.spans.append((int(a), int(b)))
        return self.spans

    def end(self, data: np.ndarray) -> int:
        """The rows written of ``data`` (the log's rows): after the last dropped span every row is kept."""
        spans = self.update()
        return written_rows(data, spans[-1][1] if spans else 0)

    def kept(self, end: int) -> Iterator[tuple[int, int]]:
        """The spans of rows kept below ``end``."""
        a = 0
        for first, last in self.update():
            if first > a:
                yield a, min(first, end)
            a = last
            if a >= end:
                return
        if a < end:
            yield a, end


def kept_blocks(data: np.ndarray, spans: DroppedSpans | None, end: int | None = None) -> Iterator[np.ndarray]:
    """The rows kept of ``data`` below ``end``, a block at a time (``signal_log.blocks``): every row
    without a keep policy's ``spans``; with them, only rows whose ``cycle`` is their index."""
    end = (spans.end(data) if spans is not None else len(data)) if end is None else end
    if spans is None:
        yield from blocks(data, end)
        return
    for a, b in spans.kept(end):
        for i, block in enumerate(blocks(data[a:b])):
            first = a + i * CHUNK_ROWS
            written = block[:, 0] == np.arange(first, first + len(block))
            yield block if written.all() else block[written]


def kept_rows(npy: Path) -> np.ndarray:
    """Every row kept in ``npy`` (a copy; each row's ``cycle`` says which it is)."""
    data = np.load(npy, mmap_mode="r")
    spans = DroppedSpans.of(npy)
    parts = [np.array(b) for b in kept_blocks(data, spans)]
    return np.concatenate(parts) if parts else np.empty((0, len(COLUMNS)))


class _Window:
    """Rows ``base``..``base + count`` of the file, mapped (libc's mmap: Python's keeps a descriptor per
    mapping, and a process's descriptors would come and go with its windows), as a plain array (a row
    written into a ``np.memmap`` makes a memmap view of it first, 2 us a cycle). Made unwritten a few rows
    at a time (``fill``) while the window before it is still written. Nothing outside holds a view of it
    (``FileRows`` hands out copies): it is unmapped when the loop moves on."""

    __slots__ = ("address", "base", "count", "filled", "length", "rows")

    def __init__(self, fd: int, offset: int, base: int, count: int):
        row_bytes = 8 * len(COLUMNS)
        start = offset + base * row_bytes
        aligned = start // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY
        self.length = start - aligned + count * row_bytes
        address = _libc.mmap(None, self.length, mmap.PROT_READ | mmap.PROT_WRITE, mmap.MAP_SHARED, fd, aligned)
        if address in (None, ctypes.c_void_p(-1).value):
            raise OSError(ctypes.get_errno(), f"mmap of the signal log: {os.strerror(ctypes.get_errno())}")
        self.address = address
        buffer = (ctypes.c_char * self.length).from_address(address)
        self.rows = np.frombuffer(buffer, dtype=np.float64, count=count * len(COLUMNS),  # type: ignore[call-overload]
                                  offset=start - aligned).reshape(count, len(COLUMNS))
        self.base, self.count, self.filled = base, count, 0

    def fill(self, rows: int) -> None:
        """The next ``rows`` rows made unwritten (NaN, ``cycle = -1``)."""
        a, b = self.filled, min(self.count, self.filled + rows)
        self.rows[a:b] = np.nan
        self.rows[a:b, 0] = -1.0
        self.filled = b

    def flush(self) -> None:
        _libc.msync(ctypes.c_void_p(self.address), ctypes.c_size_t(self.length), MS_SYNC)

    def close(self) -> None:
        """Unmapped: its pages stay in the page cache, dirty, for the kernel to write back (no msync: that
        waits on the disk)."""
        del self.rows
        _libc.munmap(ctypes.c_void_p(self.address), ctypes.c_size_t(self.length))


class FileRows:
    """A file log's rows as the loop writes them, ``rows[k] = row`` in order: the window being written,
    and the next one, made ready ``FILL_ROWS`` rows a cycle, so that moving on is a switch."""

    def __init__(self, path: Path, n: int, offset: int):
        self.path, self.n, self.offset = path, n, offset
        self.shape = (n, len(COLUMNS))
        self.fd = os.open(path, os.O_RDWR)
        self.window: _Window | None = self._map(0)
        self.next: _Window | None = None
        if self.window is not None:
            self.window.fill(self.window.count)

    def _map(self, base: int) -> _Window | None:
        return _Window(self.fd, self.offset, base, min(WINDOW_ROWS, self.n - base)) if base < self.n else None

    def __len__(self) -> int:
        return self.n

    def upkeep(self, k: int) -> None:
        """Before row ``k``: the next window mapped from half-way through this one, and filled a little."""
        w = self.window
        if w is None:
            return
        if k >= w.base + w.count:
            self._at(k)
            return
        if k >= w.base + w.count // 2:
            if self.next is None:
                self.next = self._map(w.base + w.count)
            elif self.next.filled < self.next.count:
                self.next.fill(FILL_ROWS)

    def _at(self, k: int) -> _Window:
        w = self.window
        if w is None or not 0 <= k < self.n:
            raise IndexError(f"row {k} of {self.n}")
        if not w.base <= k < w.base + w.count:
            if k < w.base:
                raise IndexError(f"row {k} is behind the mapped rows {w.base}..")
            w.close()
            nxt = self.next if self.next is not None and self.next.base <= k < self.next.base + self.next.count \
                else None
            if nxt is None:  # past the next window too (a long skip): map the one that holds k
                if self.next is not None:
                    self.next.close()
                nxt = self._map(k)
                assert nxt is not None
            nxt.fill(nxt.count)
            self.window, self.next = nxt, None
            w = nxt
        return w

    def __setitem__(self, key, value) -> None:
        k, col = key if isinstance(key, tuple) else (key, slice(None))
        w = self._at(k)
        w.rows[k - w.base, col] = value

    def __getitem__(self, key):
        """A copy: a view would outlive the window's mapping."""
        k, col = key if isinstance(key, tuple) else (key, slice(None))
        w = self._at(k)
        return np.array(w.rows[k - w.base, col])

    def flush(self) -> None:
        for w in (self.window, self.next):
            if w is not None:
                w.flush()

    def close(self) -> None:
        self.flush()
        for w in (self.window, self.next):
            if w is not None:
                w.close()
        self.window = self.next = None
        os.close(self.fd)


class SignalLog:
    def __init__(self, rows: int, path: Path | str | None = None):
        self.path = Path(path) if path is not None else None
        shape = (rows, len(COLUMNS))
        self.storage = "memory"
        self.rows_written = 0
        self.data: Any = None
        if self.path is not None:
            fresh = self.path.with_name(self.path.name + ".new")
            try:
                with open(fresh, "wb") as fh:  # the header, then a hole the size of the rows
                    np.lib.format.write_array_header_2_0(fh, {"descr": "<f8", "fortran_order": False,
                                                              "shape": shape})
                    offset = fh.tell()
                    fh.truncate(offset + rows * 8 * len(COLUMNS))
                self.data = FileRows(fresh, rows, offset)
                self.data.path = self.path  # windows mapped from here on open it under its name
                self.storage = "memory-mapped file, written as the loop runs"
                # under its name only once its first rows say "not written": a reader (the console) never
                # sees the zeros of a new file as rows of cycle 0
                os.replace(fresh, self.path)
            except OSError:  # some filesystems (9p, some network mounts) cannot map files shared
                self.storage = "memory, saved at the end (this filesystem cannot memory-map)"
                self.data = None
        if self.data is None:
            self.data = np.full(shape, np.nan)
            self.data[:, 0] = -1.0
        self.keeper: Any = None  # a keep policy's ``LogKeeper`` run between cycles (a direct run's)
        self._keep_at = KEEP_EVERY_ROWS

    def upkeep(self, k: int) -> None:
        """Between two cycles, before row ``k`` is written: a little of the next window's making
        (``FileRows.upkeep``), so that no cycle does more than a few rows' work for the log."""
        if isinstance(self.data, FileRows):
            self.data.upkeep(k)
        if self.keeper is not None and k >= self._keep_at:
            self.keeper.advance(k)
            self._keep_at = k + KEEP_EVERY_ROWS

    def rows(self) -> np.ndarray:
        """The rows written, to read (the file's, mapped read-only, for ``blocks``)."""
        if isinstance(self.data, FileRows):
            self.flush()
            return np.load(self.data.path, mmap_mode="r")[: self.rows_written]
        return self.data[: self.rows_written]

    def column(self, name: str) -> np.ndarray:
        return self.rows()[:, INDEX[name]]

    def flush(self) -> None:
        """The rows written so far onto the file now (the kernel writes them back anyway, in its time)."""
        if isinstance(self.data, FileRows):
            self.data.flush()

    def close(self) -> None:
        if isinstance(self.data, FileRows):
            self.data.flush()  # the windows stay mapped: a reader of the rows may still write one (a test)
        elif self.path is not None:
            np.save(self.path, self.data)

    def to_csv(self, path: Path | str) -> None:
        """The rows kept (every row, without a keep policy), as text."""
        data = self.rows()
        spans = DroppedSpans.of(self.path)
        with open(path, "w") as fh:
            fh.write(",".join(COLUMNS) + "\n")
            for block in kept_blocks(data, spans, len(data)):
                np.savetxt(fh, block, delimiter=",", fmt="%.10g")

    @staticmethod
    def load(path: Path | str) -> np.ndarray:
        """The rows a (possibly killed) run left in ``signals.npy``: under a keep policy the rows kept,
        each row's ``cycle`` saying which (``kept_rows``)."""
        if dropped_path(Path(path)).exists():
            return kept_rows(Path(path))
        data = np.load(path, mmap_mode="r")
        return np.array(data[: written_rows(data)])
