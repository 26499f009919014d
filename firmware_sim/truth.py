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
bit.

Under a keep policy that drops rows (``TruthKeep``, from the run's ``KeepRecent``) the writer thread writes
the file in segments of plant time, each a CSV with its header (``hilservo.shared.segments``: the head, the
last minutes, the segments a kept event of the controller's ``events.csv`` or a change of the drive's state
meets), and takes the whole run's figures from every row before any is dropped: ``truth.figures.json``
(rows, the misses of rows ENABLED and not on time, the round trips' quantiles), which the summary reads."""

from __future__ import annotations

import collections
import json
import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilservo.shared import segments
from hilservo.shared.quantiles import Quantiles
from hilservo.shared.segments import SegmentRing

HEADER = ("cycle", "session", "t_s", "x_pos_m", "y_pos_m", "x_count", "y_count", "x_u_v", "y_u_v", "state",
          "rtt_us", "on_time", "sync_counter", "sync_arrival_s")


def delay_in_ns(seconds: float) -> float:
    """``seconds`` in whole nanoseconds, as the drive takes and records a command's round trip."""
    return round(seconds * 1e9) * 1e-9


def recorded_delay(rtt_us: float) -> float:
    """The round trip (s) a truth row's ``rtt_us`` stands for: the very float the drive used."""
    return round(rtt_us * 1e3) * 1e-9


FIGURES_FILE = "truth.figures.json"
COL = {name: i for i, name in enumerate(HEADER)}


@dataclass(frozen=True)
class TruthKeep:
    """What of truth.csv stays: the first ``head_s`` and the last ``last_s`` of plant time, ``around_s``
    either side of each event, in segments of ``segment_s``; rows of ``period_s``."""

    head_s: float
    last_s: float
    around_s: float
    segment_s: float
    period_s: float

    @staticmethod
    def of_description(described: dict, period_s: float) -> TruthKeep | None:
        """From a keep policy's description (``hilservo.analysis.keep``); None for one that keeps all."""
        if described.get("policy") != "recent":
            return None
        return TruthKeep(float(described["head_s"]), float(described["last_s"]), float(described["around_s"]),
                         float(described.get("segment_s", segments.SEGMENT_S)), period_s)


class _KeptTruth:
    """The writer thread's side of a kept truth.csv: the segments, the ring, and the whole run's figures."""

    def __init__(self, path: Path, keep: TruthKeep):
        self.path, self.keep = path, keep
        self.ring = SegmentRing(path, keep.head_s, keep.last_s, round(keep.around_s / keep.period_s))
        self.seg_rows = max(1, round(keep.segment_s / keep.period_s))
        self.rows = self.misses = 0
        self.rtt = Quantiles()
        self.state = ""
        self.first: tuple[float, int] | None = None  # this segment's first row: (t_s, cycle)
        self.last: tuple[float, int] = (0.0, 0)
        self.in_segment = 0

    def take(self, batch: list[str], write: Callable[[str], None], rotate: Callable[[str], None]) -> None:
        trips = []
        at = 0
        for i, line in enumerate(batch):
            f = line.split(",", COL["on_time"] + 1)
            cycle, t = int(f[COL["cycle"]]), float(f[COL["t_s"]])
            if self.first is None:
                self.first = (t, cycle)
            state = f[COL["state"]]
            if state != self.state:
                if self.state:
                    self.ring.marks.append(cycle)  # the drive's own event: its state changed
                self.state = state
            if state == "ENABLED" and f[COL["on_time"]] == "0":
                self.misses += 1
            if f[COL["rtt_us"]]:
                trips.append(float(f[COL["rtt_us"]]))
            self.last = (t, cycle)
            self.rows += 1
            self.in_segment += 1
            if self.in_segment >= self.seg_rows:
                write("".join(batch[at:i + 1]))
                at = i + 1
                seg = self.ring.segment(self.first[0], t, self.first[1], cycle + 1, self.in_segment)
                rotate(seg["file"])
                self.ring.finished(seg, t)
                self.first, self.in_segment = None, 0
        write("".join(batch[at:]))
        if trips:
            self.rtt.add(np.array(trips))

    def close(self) -> None:
        newest = None
        if self.first is not None:
            newest = self.ring.segment(self.first[0], self.last[0], self.first[1], self.last[1] + 1, self.in_segment)
        self.ring.close(newest)
        figures = {"rows": self.rows, "misses": self.misses, "rtt_us": self.rtt.report(),
                   "segments": self.ring.count, "dropped_segments": self.ring.dropped,
                   "rows_dropped": self.ring.rows_dropped}
        tmp = self.path.with_name(FIGURES_FILE + ".tmp")
        tmp.write_text(json.dumps(figures) + "\n")
        tmp.replace(self.path.with_name(FIGURES_FILE))


class TruthWriter:
    FLUSH_EVERY_S = 0.1  # the writer thread's period

    def __init__(self, path: Path | str, state_name: Callable[[int], str], flush_every_s: float = FLUSH_EVERY_S,
                 keep: TruthKeep | None = None):
        self.path = Path(path)
        segments.clear(self.path)  # an earlier run's in this folder: neither its segments nor its figures
        self.path.with_name(FIGURES_FILE).unlink(missing_ok=True)
        self.fh = self._open()
        self._kept = None if keep is None else _KeptTruth(self.path, keep)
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

    def _open(self):
        fh = open(self.path, "w", buffering=1 << 16)
        fh.write(",".join(HEADER) + "\n")
        fh.flush()
        return fh

    def _write(self, text: str) -> None:
        self.fh.write(text)  # the file open now: a rotation opens another

    def _rotate(self, name: str) -> None:
        """The segment in truth.csv is finished: renamed, and truth.csv begun again with its header."""
        self.fh.close()
        os.replace(self.path, self.path.with_name(name))
        self.fh = self._open()

    def _drain(self) -> None:
        lines = self._lines
        batch = []
        while lines:
            batch.append(lines.popleft())
        if batch:
            if self._kept is None:
                self.fh.write("".join(batch))
            else:
                self._kept.take(batch, self._write, self._rotate)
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
        if self._kept is not None:
            self._kept.close()
