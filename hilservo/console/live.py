"""What the console shows, read without touching the loop: the run folders and their memory-mapped logs.

``RunFolder`` reads a run's ``signals.npy`` as the controller writes it (``hilservo.loop.signal_log``: rows in
place, unwritten rows ``cycle = -1``), through a read-only mapping of the same pages, so the reader costs the
writer nothing but the memory bus. ``RunsWatcher`` finds the run in progress under ``runs/``: the newest
folder whose ``signals.npy`` is still growing and that has no ``summary.json`` yet.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hilservo.loop.signal_log import INDEX, DroppedSpans, written_rows
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.waiting import PAUSE_S

# the columns the page plots, in the order ``RunFolder.since`` returns them
PLOT_COLUMNS = ("t_s", "e_x_m", "e_y_m", "u_x_v", "u_y_v", "yd_x_m", "yd_y_m")
_PLOT = [INDEX[c] for c in PLOT_COLUMNS]
FIGURES = ("errors.png", "bode.png", "soak.png")
LIST_S = 0.25  # the runs folder listed at most this often
STALE_S = 3.0  # a signals.npy not written for this long, without summary.json, was left by a killed run


@dataclass
class RunFolder:
    """One run's folder; ``signals`` mapped read-only once the file exists."""

    path: Path
    _data: np.ndarray | None = None
    _dropped: DroppedSpans | None = None  # a keep policy's spans dropped (``hilservo.analysis.keep``)
    _mapped_size: int = -1
    _pause_rows: int = 0  # rows scanned for pauses so far
    pauses: int = 0
    late_max_ms: float = 0.0
    _summary: dict | None = None
    _summary_stamp: int = -1
    _seen_rows: int | None = None  # rows at the last look that saw them change
    _grew_at: float = 0.0  # monotonic time of that look

    @property
    def name(self) -> str:
        return self.path.name

    def summary(self) -> dict | None:
        """summary.json, read again only when it changed."""
        path = self.path / "summary.json"
        try:
            stamp = path.stat().st_mtime_ns
            if stamp != self._summary_stamp:
                self._summary = json.loads(path.read_text())
                self._summary_stamp = stamp
        except (OSError, ValueError):
            return None
        return self._summary if isinstance(self._summary, dict) else None

    def _signals(self) -> np.ndarray | None:
        npy = self.path / "signals.npy"
        try:
            size = npy.stat().st_size
        except OSError:
            return None
        if self._data is None or size != self._mapped_size:  # new, or rewritten (np.save at the end)
            try:
                self._data = np.load(npy, mmap_mode="r")
            except (OSError, ValueError):  # being created: its header is not written yet
                return None
            self._mapped_size = size
            self._pause_rows, self.pauses, self.late_max_ms = 0, 0, 0.0
        return self._data

    def _spans(self) -> DroppedSpans | None:
        if self._dropped is None:
            self._dropped = DroppedSpans.of(self.path / "signals.npy")
        return self._dropped

    def rows(self) -> int:
        """Rows written so far (``signal_log.written_rows``; under a keep policy from the rows kept last)."""
        data = self._signals()
        if data is None:
            return 0
        spans = self._spans()
        return written_rows(data) if spans is None else spans.end(data)

    def since(self, start: int, end: int, every: int) -> np.ndarray:
        """Rows ``start, start + every, ...`` below ``end`` of the plotted columns (a copy)."""
        data = self._signals()
        if data is None or end <= start:
            return np.empty((0, len(_PLOT)))
        return np.array(data[start:end:every][:, _PLOT])

    def row(self, i: int) -> dict[str, float]:
        data = self._signals()
        assert data is not None
        r = data[i]
        return {name: float(r[j]) for name, j in INDEX.items()}

    def count_pauses(self, end: int) -> None:
        """SYNCs sent more than ``PAUSE_S`` late (the host did not run the loop) over rows not yet scanned."""
        data = self._signals()
        if data is None or end <= self._pause_rows:
            return
        spans = self._spans()
        for a, b in [(0, end)] if spans is None else spans.kept(end):  # the rows kept: the holes say nothing
            a = max(a, self._pause_rows)
            if a >= b:
                continue
            late = np.asarray(data[a:b, INDEX["period_error_us"]])
            late = late[np.isfinite(late)]
            self.pauses += int(np.count_nonzero(late > PAUSE_S * 1e6))
            if late.size:
                self.late_max_ms = max(self.late_max_ms, float(late.max()) / 1e3)
        self._pause_rows = end

    def figures(self) -> list[str]:
        return [f for f in FIGURES if (self.path / f).is_file()]

    def running(self) -> bool:
        """No summary yet, and rows were written in the last ``STALE_S``: seen growing, or (the first look)
        a log made that recently. The file's time alone does not say: the controller writes through a
        mapping whose pages are all dirty from the start, so the kernel updates it only at write-back."""
        if (self.path / "summary.json").exists():
            return False
        now, rows = time.monotonic(), self.rows()
        if self._seen_rows is None:
            try:
                age = time.time() - (self.path / "signals.npy").stat().st_mtime
            except OSError:
                return False
            self._seen_rows, self._grew_at = rows, now - age
        elif rows != self._seen_rows:
            self._seen_rows, self._grew_at = rows, now
        return now - self._grew_at < STALE_S


def run_entry(run: RunFolder) -> dict:
    """A run as ``GET /api/runs`` lists it: name, status, figures and the summary's headline figures."""
    s = run.summary()
    entry: dict = {"name": run.name, "status": "running" if run.running() else ("finished" if s else "incomplete"),
                   "figures": run.figures()}
    if s:
        entry.update(headline(s))
    return entry


def headline(s: dict) -> dict:
    """The figures a person compares two runs by (summary.json's keys, docs/run-files.md)."""
    t, axes, ctl = s.get("timing", {}), s.get("axes", {}), s.get("controller", {})
    return {
        "mode": s.get("mode"), "controller": ctl.get("law") or ctl.get("name"), "params": ctl.get("params", {}),
        "tuning": s.get("tuning"), "completed": s.get("completed"), "stop_reason": s.get("stop_reason", ""),
        "stable": s.get("stability", {}).get("verdict"), "profile": s.get("transport", {}).get("profile", {}),
        "e_M_um": [axes.get(a, {}).get("e_max_um") for a in "xy"],
        "l2_e_um": [axes.get(a, {}).get("l2_e_um") for a in "xy"],
        "c_u": [axes.get(a, {}).get("c_u") for a in "xy"], "cycles": t.get("cycles"),
        "deadline_misses": t.get("deadline_misses"), "host_pauses": t.get("host_pauses"),
        "realtime_factor": t.get("realtime_factor"), "round_trip_us": t.get("rtt_us"),
        "compute_us": t.get("compute_us"), "timing_verdict": s.get("timing_verdict"),
        "tuning_events": s.get("tuning_events", []),
    }


@dataclass
class RunsWatcher:
    """The folders under ``root``; ``current()`` the run in progress, else the newest with a log."""

    root: Path
    _runs: dict[str, RunFolder] = field(default_factory=dict)

    _listed: tuple[float, list[RunFolder]] = (0.0, [])

    def folders(self) -> list[RunFolder]:
        """The run folders, oldest first; the folder is listed again at most every ``LIST_S``."""
        now = time.monotonic()
        if now - self._listed[0] < LIST_S:
            return self._listed[1]
        self._listed = (now, self._list())
        return self._listed[1]

    def _list(self) -> list[RunFolder]:
        try:
            paths = [p for p in self.root.iterdir() if p.is_dir() and (p / "signals.npy").exists()]
        except OSError:
            return []
        for p in paths:
            if p.name not in self._runs:
                self._runs[p.name] = RunFolder(p)
        names = {p.name for p in paths}
        for gone in set(self._runs) - names:
            del self._runs[gone]
        return sorted(self._runs.values(), key=lambda r: _mtime(r.path / "signals.npy"))

    def get(self, name: str) -> RunFolder | None:
        self.folders()
        return self._runs.get(name)

    def current(self) -> RunFolder | None:
        folders = self.folders()
        for run in reversed(folders):
            if run.running():
                return run
        return folders[-1] if folders else None


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


@dataclass
class RateMeter:
    """Plant time against wall time between two readings of one run: the realtime factor."""

    _last: tuple[str, float, float] | None = None
    factor: float | None = None

    def update(self, run: str, t_s: float, now: float) -> float | None:
        if self._last is not None and self._last[0] == run and now - self._last[2] >= 0.5:
            dt_plant, dt_wall = t_s - self._last[1], now - self._last[2]
            self.factor = round(dt_plant / dt_wall, 3) if dt_plant > 0 else 0.0
            self._last = (run, t_s, now)
        elif self._last is None or self._last[0] != run:
            self._last, self.factor = (run, t_s, now), None
        return self.factor


def decimation(cycles_per_s: float, points_per_s: float = 250.0) -> int:
    """Every how many cycles one point is plotted (the page keeps 10 s: 2 500 points a trace)."""
    return max(1, round(cycles_per_s / points_per_s))


DEFAULT_EVERY = decimation(1 / PERIOD_S)
