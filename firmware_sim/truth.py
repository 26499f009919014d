"""The drive's ground-truth CSV: one row per control period, written as it runs.

The drive's loop only formats a row and queues it; a writer thread does the file I/O, flushing every
100 ms and at once after a fault (so a fault's row is on disk while the drive idles in FAULT). The loop
thus never waits on the disk: a write held up by the kernel's writeback once stalled the drive 262 ms.
A killed drive loses the last 100 ms, and what the writer had not yet had its turn for (the GIL, the CPU).

``t_s`` is the sampling instant of the row's SYNC (plant time), ``sync_arrival_s`` when that SYNC arrived
(wall time since the first SYNC arrived): the two differ by the bus latency in real time, and by every
pause the rig waited out in the paced clock. ``rtt_us``, SYNC received -> command received, is kept in whole
nanoseconds (``delay_in_ns``), the resolution of the clock that measured it, so that the row says exactly
when the command acted: a twin meeting the row's delay (``recorded_delay``) meets the drive's instant bit for
bit."""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from pathlib import Path

HEADER = ("cycle", "session", "t_s", "x_pos_m", "y_pos_m", "x_count", "y_count", "x_u_v", "y_u_v", "state",
          "rtt_us", "on_time", "sync_counter", "sync_arrival_s")


def delay_in_ns(seconds: float) -> float:
    """``seconds`` in whole nanoseconds, as the drive takes and records a command's round trip."""
    return round(seconds * 1e9) * 1e-9


def recorded_delay(rtt_us: float) -> float:
    """The round trip (s) a truth row's ``rtt_us`` stands for: the very float the drive used."""
    return round(rtt_us * 1e3) * 1e-9


class TruthWriter:
    FLUSH_EVERY_S = 0.1  # the writer thread's period

    def __init__(self, path: Path | str, state_name: Callable[[int], str], flush_every_s: float = FLUSH_EVERY_S):
        self.fh = open(path, "w", buffering=1 << 16)
        self.fh.write(",".join(HEADER) + "\n")
        self.fh.flush()
        self.state_name = state_name
        self.flush_every = flush_every_s
        self._deferred: list[tuple] = []
        self._lines: collections.deque[str] = collections.deque()  # formatted, for the writer thread
        self._wake = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._write_loop, name="truth-writer", daemon=True)
        self._thread.start()

    def defer(self, *row) -> None:
        """Keep a row to write later (``write_deferred``), off the SYNC-to-ENCODER path."""
        self._deferred.append(row)

    def write_deferred(self) -> None:
        for row in self._deferred:
            self.row(*row)
        self._deferred.clear()

    def row(self, cycle, session, t, x, y, cx, cy, ux, uy, state, rtt_us, on_time, sync_counter,
            arrival=math.nan) -> None:
        rtt = "" if math.isnan(rtt_us) else f"{rtt_us:.3f}"
        arr = "" if math.isnan(arrival) else f"{arrival:.7f}"
        self._lines.append(f"{cycle},{session},{t:.7f},{x:.10e},{y:.10e},{cx},{cy},{ux:.8g},{uy:.8g},"
                           f"{self.state_name(state)},{rtt},{on_time},{sync_counter},{arr}\n")

    def idle(self) -> None:
        """While the node waits: rows kept back (a fault closes its cycle outside a reply) go to the queue."""
        if self._deferred:
            self.write_deferred()

    def flush_now(self) -> None:
        """Queue what is kept back and have the writer put it on disk now (a fault)."""
        self.write_deferred()
        self._wake.set()

    def _drain(self) -> None:
        lines = self._lines
        batch = []
        while lines:
            batch.append(lines.popleft())
        if batch:
            self.fh.write("".join(batch))
            self.fh.flush()

    def _write_loop(self) -> None:
        while not self._closing:
            self._wake.wait(self.flush_every)
            self._wake.clear()
            self._drain()

    def close(self) -> None:
        self.write_deferred()
        self._closing = True
        self._wake.set()
        self._thread.join()
        self._drain()
        if not self.fh.closed:
            self.fh.close()
