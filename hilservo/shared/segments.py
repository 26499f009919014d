"""A file written in segments under a keep policy that drops rows: which finished segments stay, and the
list that says so (both processes' records: the recorder's ``bus.log``, the drive's ``truth.csv``).

A file ``NAME.EXT`` is written as segments: the newest is always ``NAME.EXT`` (as python-can's rotating
loggers do), each finished one is renamed ``NAME-NNNNNN.EXT`` (NNNNNN its index from 0) and listed in
``NAME.segments.csv`` with its span on the ring's clock (``first_t``, ``last_t``: seconds), the run's cycles
it holds (``first_cycle`` up to ``end_cycle``, exclusive), its rows and what became of it (``kept``):

- ``head``: it began in the first ``head_s``;
- ``last``: it was within ``last_s`` of the newest row when the file ended (the newest segment too);
- ``event``: a kept event met it (the keeper's ``events.csv`` beside the file, ``around`` cycles either
  side), or a cycle the writer itself marked (``marks``: a drive's change of state). The ring leaves a
  segment ``last_s`` after it ended, and decides once the keeper says (``events.judged``: every event
  that begins before that cycle is listed) that no event can still meet it; a segment nobody judges stays;
- ``dropped``: none of these; the file is deleted once the ring has passed it.

Each segment kept is whole. ``files`` gives a file's segments on disk in order.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

SEGMENT_S = 10.0  # a segment's span by default: 3.1 MB of the rig's bus, the most an event keeps either side
JUDGED_FILE = "events.judged"  # the keeper's: every event beginning before this cycle is in events.csv
MANIFEST_COLUMNS = ("index", "file", "first_t", "last_t", "first_cycle", "end_cycle", "rows", "kept")


def manifest_path(path: Path) -> Path:
    return path.with_name(f"{path.stem}.segments.csv")


def segment_path(path: Path, index: int) -> Path:
    return path.with_name(f"{path.stem}-{index:06d}{path.suffix}")


def files(path: Path) -> list[Path]:
    """The files that hold ``path``'s rows, in order: its finished segments on disk, then ``path`` (the
    newest); just ``path`` where it was written whole (no list beside it)."""
    if not manifest_path(path).exists():
        return [path]
    pattern = re.compile(rf"^{re.escape(path.stem)}-(\d{{6}}){re.escape(path.suffix)}$")
    found = sorted((int(m.group(1)), p) for p in path.parent.glob(f"{path.stem}-*{path.suffix}")
                   if (m := pattern.match(p.name)))
    return [p for _, p in found] + ([path] if path.exists() else [])


def clear(path: Path) -> None:
    """Remove an earlier run's segments of ``path`` and their list (a run written into the same folder
    would read them as its own)."""
    manifest_path(path).unlink(missing_ok=True)
    pattern = re.compile(rf"^{re.escape(path.stem)}-\d{{6}}{re.escape(path.suffix)}$")
    for old in path.parent.glob(f"{path.stem}-*{path.suffix}"):
        if pattern.match(old.name):
            old.unlink(missing_ok=True)


def read_manifest(path: Path) -> list[dict[str, str]]:
    """``path``'s list of segments (``MANIFEST_COLUMNS``, as text); empty where it was written whole."""
    try:
        with open(manifest_path(path), newline="") as fh:
            return list(csv.DictReader(fh))
    except FileNotFoundError:
        return []


def read_events(folder: Path) -> list[tuple[int, int]]:
    """The kept events the keeper listed in ``folder/events.csv`` so far: (first cycle, last cycle) each."""
    try:
        with open(folder / "events.csv", newline="") as fh:
            return [(int(r["first_cycle"]), int(r["last_cycle"])) for r in csv.DictReader(fh)
                    if r.get("kept") == "1" and r.get("last_cycle")]
    except (OSError, ValueError, KeyError):
        return []


def read_judged(folder: Path) -> int | None:
    """The cycle before which the keeper has listed every event, or None (no keeper yet, or none)."""
    try:
        return int((folder / JUDGED_FILE).read_text())
    except (OSError, ValueError):
        return None


class SegmentRing:
    """The finished segments of ``path`` (module docstring): ``finished`` as each is renamed, ``close`` with
    the newest at the end."""

    def __init__(self, path: Path, head_s: float, last_s: float, around_cycles: int):
        if not (last_s > 0 and head_s >= 0 and around_cycles >= 0):
            raise ValueError(f"segments of {path.name}: need last > 0 s, head >= 0 s, around >= 0 cycles, "
                             f"not {last_s}, {head_s}, {around_cycles}")
        self.path, self.head_s, self.last_s, self.around = path, head_s, last_s, around_cycles
        clear(path)
        self.first_t: float | None = None
        self.ring: list[dict] = []  # finished, within last_s of the newest row, oldest first
        self.marks: list[int] = []  # cycles the writer marked as events of its own
        self.count = 0
        self.dropped = 0
        self.rows_dropped = 0
        self._list = open(manifest_path(path), "w", newline="")
        self._list.write(",".join(MANIFEST_COLUMNS) + "\n")
        self._list.flush()

    def segment(self, first_t: float, last_t: float, first_cycle: int, end_cycle: int, rows: int) -> dict:
        """A finished segment's record, its index the next (``finished`` or ``close`` takes it)."""
        if self.first_t is None:
            self.first_t = first_t
        seg = {"index": self.count, "file": segment_path(self.path, self.count).name, "first_t": first_t,
               "last_t": last_t, "first_cycle": first_cycle, "end_cycle": end_cycle, "rows": rows}
        self.count += 1
        return seg

    def finished(self, seg: dict, newest_t: float) -> None:
        """``seg`` is on disk under its name; then every segment the ring leaves by ``newest_t``."""
        assert self.first_t is not None
        if seg["first_t"] - self.first_t < self.head_s:
            self._write(seg, "head")
        else:
            self.ring.append(seg)
        events, judged = None, read_judged(self.path.parent)
        while self.ring and newest_t - self.ring[0]["last_t"] > self.last_s:
            a, b = self.ring[0]["first_cycle"], self.ring[0]["end_cycle"]
            if judged is None or judged < b + self.around:  # an event may still be listed that meets it
                break
            old = self.ring.pop(0)
            events = read_events(self.path.parent) + [(c, c) for c in self.marks] if events is None else events
            if any(first - self.around < b and last + self.around >= a for first, last in events):
                self._write(old, "event")
            else:
                os.remove(self.path.with_name(old["file"]))
                self.dropped += 1
                self.rows_dropped += old["rows"]
                self._write(old, "dropped")
        if self.marks:  # a mark before every segment still to be judged can pin none of them
            oldest = self.ring[0]["first_cycle"] if self.ring else seg["end_cycle"]
            self.marks = [c for c in self.marks if c + self.around >= oldest]

    def close(self, newest: dict | None) -> None:
        """The file ended: the ring's segments and ``newest`` (still under the file's own name) stay."""
        for seg in self.ring:
            self._write(seg, "last")
        self.ring = []
        if newest is not None:
            self._write({**newest, "file": self.path.name}, "last")
        self._list.close()

    def _write(self, seg: dict, kept: str) -> None:
        self._list.write(",".join(kept if c == "kept" else str(seg[c]) for c in MANIFEST_COLUMNS) + "\n")
        self._list.flush()
