"""The drive's ground-truth CSV: one row per control period, written as it runs (flushed every 100 ms, and
at once after a state change, so that a fault's row is on disk while the drive idles in FAULT).

``t_s`` is the sampling instant of the row's SYNC (plant time), ``sync_arrival_s`` when that SYNC arrived
(wall time since the first SYNC arrived): the two differ by the bus latency in real time, and by every
pause the rig waited out in the paced clock."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

HEADER = ("cycle", "session", "t_s", "x_pos_m", "y_pos_m", "x_count", "y_count", "x_u_v", "y_u_v", "state",
          "rtt_us", "on_time", "sync_counter", "sync_arrival_s")


class TruthWriter:
    def __init__(self, path: Path | str, state_name: Callable[[int], str], flush_every_s: float = 0.1):
        self.fh = open(path, "w", buffering=1 << 16)
        self.fh.write(",".join(HEADER) + "\n")
        self.state_name = state_name
        self.flush_every = flush_every_s
        self.next_flush = time.monotonic() + flush_every_s
        self._deferred: list[tuple] = []

    def defer(self, *row) -> None:
        """Keep a row to write later (``write_deferred``), off the SYNC-to-ENCODER path."""
        self._deferred.append(row)

    def write_deferred(self) -> None:
        for row in self._deferred:
            self.row(*row)
        self._deferred.clear()

    def row(self, cycle, session, t, x, y, cx, cy, ux, uy, state, rtt_us, on_time, sync_counter,
            arrival=math.nan) -> None:
        rtt = "" if math.isnan(rtt_us) else f"{rtt_us:.1f}"
        arr = "" if math.isnan(arrival) else f"{arrival:.7f}"
        self.fh.write(f"{cycle},{session},{t:.7f},{x:.10e},{y:.10e},{cx},{cy},{ux:.8g},{uy:.8g},"
                      f"{self.state_name(state)},{rtt},{on_time},{sync_counter},{arr}\n")
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Flush if the last flush is ``flush_every_s`` old (called per row and when the node is idle)."""
        now = time.monotonic()
        if now >= self.next_flush:
            self.fh.flush()
            self.next_flush = now + self.flush_every

    def idle(self) -> None:
        """While the node waits: rows kept back (a fault closes its cycle outside a reply), then a flush."""
        if self._deferred:
            self.write_deferred()
        self.maybe_flush()

    def flush_now(self) -> None:
        self.write_deferred()
        self.fh.flush()
        self.next_flush = time.monotonic() + self.flush_every

    def close(self) -> None:
        self.write_deferred()
        if not self.fh.closed:
            self.fh.close()
