"""The run's bus log under a keep policy that drops rows (``hilservo.analysis.keep.KeepRecent``): python-can's
rotating logger in segments of bus time, its rotation keeping the head, a ring of the latest and every
segment around an event (``hilservo.shared.segments``), and deleting the rest.

As python-can's ``SizedRotatingLogger`` does, the newest segment is always ``bus.log``; a finished one is
renamed ``bus-NNNNNN.log`` and listed in ``bus.segments.csv``. A segment spans ``segment_s`` of the frames'
own time; its cycles are the SYNCs counted before its first frame and after its last (a SYNC starts each
cycle). ``segments`` gives a run's files in order, each whole.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import can
from can.io.logger import BaseRotatingLogger

from hilservo.shared import segments as seg

SEGMENT_S = seg.SEGMENT_S  # bus time per segment
MANIFEST = "bus.segments.csv"


def segments(run: Path) -> list[Path]:
    """A run's bus log in order: its finished segments still on disk, then ``bus.log`` (the newest, or the
    whole log of a run that kept every frame)."""
    return [p for p in seg.files(run / "bus.log") if p.exists()]


def log_files(log: Path) -> list[Path]:
    """The files that hold ``log``'s frames, in order: a kept run's segments, else ``log`` itself."""
    return seg.files(log)


def read_manifest(run: Path) -> list[dict[str, str]]:
    return seg.read_manifest(run / "bus.log")


class KeptBusLog(BaseRotatingLogger):
    """``bus.log`` in segments kept as ``KeepRecent``'s ``head_s``, ``last_s`` and ``around_s`` say (module
    docstring); ``on_message_received`` per frame, ``stop`` at the end. ``sync_id``: the frame that starts a
    cycle, whose count places a segment in the run's cycles (of ``period_s``)."""

    _supported_formats: ClassVar[set[str]] = {".log"}

    def __init__(self, base_filename: Path, head_s: float, last_s: float, around_s: float, period_s: float,
                 sync_id: int, segment_s: float = SEGMENT_S, **writer_kwargs) -> None:
        super().__init__(**writer_kwargs)
        if not (segment_s > 0 and period_s > 0):
            raise ValueError(f"kept bus log: segment {segment_s} s, period {period_s} s: need both > 0")
        self.base_filename = str(base_filename)
        self.ring = seg.SegmentRing(Path(base_filename), head_s, last_s, round(around_s / period_s))
        self.segment_s, self.sync_id = segment_s, sync_id
        self._writer = self._get_new_writer(self.base_filename)
        self._seg_t: float | None = None  # this segment's first frame
        self._last_t = 0.0
        self._syncs = 0  # SYNCs so far: the cycles begun
        self._seg_sync = 0
        self._seg_frames = 0
        self.frames_on_disk = 0

    @property
    def writer(self):
        return self._writer

    @property
    def file(self):
        """The open segment's file (the recorder flushes it every 100 ms)."""
        return self._writer.file

    def should_rollover(self, msg: can.Message) -> bool:
        return self._seg_t is not None and msg.timestamp - self._seg_t >= self.segment_s

    def on_message_received(self, msg: can.Message) -> None:
        if self.should_rollover(msg):
            self.do_rollover()
            self.rollover_count += 1
        if self._seg_t is None:
            self._seg_t = msg.timestamp
        self._writer.on_message_received(msg)
        self._last_t = msg.timestamp
        self._seg_frames += 1
        self.frames_on_disk += 1
        if msg.arbitration_id == self.sync_id and not msg.is_extended_id:
            self._syncs += 1

    def _record(self) -> dict:
        assert self._seg_t is not None
        return self.ring.segment(self._seg_t, self._last_t, self._seg_sync, self._syncs, self._seg_frames)

    def do_rollover(self) -> None:
        """The segment in ``bus.log`` is finished: renamed to its index, listed, and the ring moved on."""
        self._writer.stop()
        record = self._record()
        self.rotate(self.base_filename, str(Path(self.base_filename).with_name(record["file"])))
        self._seg_t, self._seg_sync, self._seg_frames = None, self._syncs, 0
        self._writer = self._get_new_writer(self.base_filename)
        dropped = self.ring.rows_dropped
        self.ring.finished(record, self._last_t)
        self.frames_on_disk -= self.ring.rows_dropped - dropped

    def stop(self) -> None:
        """The last segment stays ``bus.log``; the ring's segments stay (the run's last ``last_s``)."""
        self._writer.stop()
        self.ring.close(self._record() if self._seg_t is not None else None)

    def report(self) -> dict:
        return {"policy": "recent", "segment_s": self.segment_s, "segments": self.ring.count,
                "dropped_segments": self.ring.dropped, "frames_on_disk": self.frames_on_disk}
