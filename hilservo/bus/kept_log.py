"""The run's bus log under a keep policy that drops rows (``hilservo.analysis.keep.KeepRecent``): python-can's
rotating logger in segments of bus time, whose rotation keeps the head, a ring of the latest and every
segment around an event, and deletes the rest.

The recorder writes candump-format segments of ``segment_s`` of the frames' own time each. As python-can's
``SizedRotatingLogger`` does, the newest is always ``bus.log``; a finished one is renamed ``bus-NNNNNN.log``
(NNNNNN its index from 0) and listed in ``bus.segments.csv`` with its span (first and last frame time, the
SYNCs before its first frame and after its last, so the run's cycles it holds), its frames and whether it
stays. It stays if it began in the run's first ``head_s``, while it is within ``last_s`` of the newest
frame, and for good if a kept event of the keeper's ``events.csv`` (cycles, ``around_s`` either side) meets
its SYNCs; otherwise it is deleted once ``last_s`` has passed it (the keeper has judged those cycles long
before). ``segments`` gives a run's files in order: every frame kept, each segment whole.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path
from typing import ClassVar

import can
from can.io.logger import BaseRotatingLogger

SEGMENT_S = 10.0  # bus time per segment: 3.1 MB of the rig's frames, the most an event keeps either side
MANIFEST = "bus.segments.csv"
MANIFEST_COLUMNS = ("index", "file", "first_t", "last_t", "first_sync", "end_sync", "frames", "kept")
_SEGMENT = re.compile(r"^bus-(\d{6})\.log$")


def segment_name(index: int) -> str:
    return f"bus-{index:06d}.log"


def segments(run: Path) -> list[Path]:
    """A run's bus log in order: its finished segments still on disk, then ``bus.log`` (the newest, or the
    whole log of a run that kept every frame)."""
    found = sorted((int(m.group(1)), p) for p in run.glob("bus-*.log") if (m := _SEGMENT.match(p.name)))
    return [p for _, p in found] + ([run / "bus.log"] if (run / "bus.log").exists() else [])


def log_files(log: Path) -> list[Path]:
    """The files that hold ``log``'s frames, in order: a kept run's segments (a manifest beside its
    ``bus.log``), else ``log`` itself."""
    if log.name == "bus.log" and (log.parent / MANIFEST).exists():
        return segments(log.parent)
    return [log]


def read_manifest(run: Path) -> list[dict[str, str]]:
    path = run / MANIFEST
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


class KeptBusLog(BaseRotatingLogger):
    """``bus.log`` in segments kept as ``KeepRecent``'s ``head_s``, ``last_s`` and ``around_s`` say (module
    docstring); ``on_message_received`` per frame, ``stop`` at the end. ``sync_id``: the frame that starts a
    cycle, whose count places a segment in the run's cycles (of ``period_s``)."""

    _supported_formats: ClassVar[set[str]] = {".log"}

    def __init__(self, base_filename: Path, head_s: float, last_s: float, around_s: float, period_s: float,
                 sync_id: int, segment_s: float = SEGMENT_S, **writer_kwargs) -> None:
        super().__init__(**writer_kwargs)
        if not (segment_s > 0 and last_s > 0 and head_s >= 0 and around_s >= 0 and period_s > 0):
            raise ValueError(f"kept bus log: segment {segment_s}, last {last_s}, head {head_s}, around {around_s}, "
                             f"period {period_s}: need segment, last and period > 0, head and around >= 0")
        self.base_filename = str(base_filename)
        self.folder = Path(base_filename).parent
        self.head_s, self.last_s, self.segment_s = head_s, last_s, segment_s
        self.period_s, self.sync_id = period_s, sync_id
        self.around = round(around_s / period_s)
        self._writer = self._get_new_writer(self.base_filename)
        self._first_t: float | None = None  # the run's first frame
        self._seg_t: float | None = None  # this segment's first frame
        self._last_t = 0.0
        self._syncs = 0  # SYNCs so far: the cycles begun
        self._seg_sync = 0
        self._seg_frames = 0
        self._ring: list[dict] = []  # finished segments within last_s of the newest frame, oldest first
        self.frames_on_disk = 0
        self.dropped = 0
        self._manifest = open(self.folder / MANIFEST, "w", newline="")
        self._manifest.write(",".join(MANIFEST_COLUMNS) + "\n")

    @property
    def writer(self):
        return self._writer

    def should_rollover(self, msg: can.Message) -> bool:
        return self._seg_t is not None and msg.timestamp - self._seg_t >= self.segment_s

    def on_message_received(self, msg: can.Message) -> None:
        if self.should_rollover(msg):
            self.do_rollover()
            self.rollover_count += 1
        if self._first_t is None:
            self._first_t = msg.timestamp
        if self._seg_t is None:
            self._seg_t = msg.timestamp
        self._writer.on_message_received(msg)
        self._last_t = msg.timestamp
        self._seg_frames += 1
        self.frames_on_disk += 1
        if msg.arbitration_id == self.sync_id and not msg.is_extended_id:
            self._syncs += 1

    def do_rollover(self) -> None:
        """The segment in ``bus.log`` is finished: renamed to its index, listed, and the ring moved on."""
        self._writer.stop()
        name = segment_name(self.rollover_count)
        self.rotate(self.base_filename, str(self.folder / name))
        assert self._seg_t is not None and self._first_t is not None
        seg = {"index": self.rollover_count, "file": name, "first_t": self._seg_t, "last_t": self._last_t,
               "first_sync": self._seg_sync, "end_sync": self._syncs, "frames": self._seg_frames}
        if self._seg_t - self._first_t < self.head_s:
            self._list(seg, "head")
        else:
            self._ring.append(seg)
        self._seg_t, self._seg_sync, self._seg_frames = None, self._syncs, 0
        self._writer = self._get_new_writer(self.base_filename)
        self._prune()

    def _prune(self) -> None:
        """Each segment the ring leaves (its last frame more than ``last_s`` before the newest): kept if an
        event meets it, else deleted."""
        events = None
        while self._ring and self._last_t - self._ring[0]["last_t"] > self.last_s:
            seg = self._ring.pop(0)
            if events is None:
                events = self._events()
            a, b = seg["first_sync"], seg["end_sync"]
            if any(first - self.around < b and last + self.around >= a for first, last in events):
                self._list(seg, "event")
            else:
                os.remove(self.folder / seg["file"])
                self.frames_on_disk -= seg["frames"]
                self.dropped += 1
                self._list(seg, "dropped")

    def _events(self) -> list[tuple[int, int]]:
        """The kept events the keeper listed so far: (first cycle, last cycle) each."""
        try:
            with open(self.folder / "events.csv", newline="") as fh:
                return [(int(r["first_cycle"]), int(r["last_cycle"])) for r in csv.DictReader(fh)
                        if r.get("kept") == "1" and r.get("last_cycle")]
        except (OSError, ValueError, KeyError):
            return []

    def _list(self, seg: dict, kept: str) -> None:
        self._manifest.write(",".join(str(seg[c]) if c != "kept" else kept for c in MANIFEST_COLUMNS) + "\n")
        self._manifest.flush()

    @property
    def file(self):
        """The open segment's file (the recorder flushes it every 100 ms)."""
        return self._writer.file

    def stop(self) -> None:
        """The last segment stays ``bus.log``; the ring's segments stay (the run's last ``last_s``)."""
        self._writer.stop()
        for seg in self._ring:
            self._list(seg, "last")
        if self._seg_t is not None:
            self._list({"index": self.rollover_count, "file": "bus.log", "first_t": self._seg_t,
                        "last_t": self._last_t, "first_sync": self._seg_sync, "end_sync": self._syncs,
                        "frames": self._seg_frames}, "last")
        self._manifest.close()

    def report(self) -> dict:
        return {"policy": "recent", "segment_s": self.segment_s, "segments": self.rollover_count + 1,
                "dropped_segments": self.dropped, "frames_on_disk": self.frames_on_disk}
