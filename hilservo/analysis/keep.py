"""A run's keep policy: what of its per-cycle rows stays on disk, and the keeper that applies it.

``KeepAll`` keeps every cycle (the default). ``KeepRecent`` keeps at full rate the first ``head_s`` of
the run, its last ``last_s`` and ``around_s`` either side of every event; of the whole run it keeps the
Section V-B indexes of every pass of the path (``passes.csv``), every event (``events.csv``) and the
summary's figures, all taken from every row before any is dropped. An event is a burst of cycles without
encoder counts (``burst`` within ``burst_window_s``: a drive fault or a silent drive, lost frames, a host
pause), an excursion (|e| of either axis above ``excursion_um``), or a live change of ARC's gains
(``tuning.csv``, which ``live_tuning`` writes a line to as each is applied).

Dropped rows are punched out of ``signals.npy`` (``fallocate(PUNCH_HOLE)``): the file keeps its layout
(row k is cycle k), a dropped row takes no disk and reads as zeros, whose ``cycle`` 0 is not its index,
so every reader takes it for a row never written. ``signals.dropped`` lists the dropped spans, a
``first end`` line each, written before the span is punched: ``signal_log.DroppedSpans`` reads it, so that
a reader finds the rows kept and the end of those written without touching the holes. halscope keeps a ring of
the last samples; this keeps that ring in place, and MDF4's idea of data in chunks that can go.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilservo.analysis.summary import AxisFigures, LogFigures
from hilservo.loop.live_tuning import EVENTS_FILE as TUNING_EVENTS
from hilservo.loop.signal_log import CHUNK_ROWS, COLUMNS, INDEX, blocks, dropped_path, written_rows
from hilservo.shared.options import UsageError
from hilservo.shared.segments import JUDGED_FILE, SEGMENT_S

DROP_ROWS = 16384  # the keeper drops rows this many at a time at least (6.6 s at 0.4 ms; 2.9 MB)
FALLOC_FL_KEEP_SIZE, FALLOC_FL_PUNCH_HOLE = 0x01, 0x02
ROW_BYTES = 8 * len(COLUMNS)
PAGE = os.sysconf("SC_PAGE_SIZE")

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_libc.fallocate.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.c_long, ctypes.c_long)


@dataclass(frozen=True)
class KeepAll:
    """Every cycle of the run on disk."""

    def describe(self) -> dict:
        return {"policy": "all"}

    def rows_on_disk(self, cycles: int, period_s: float) -> int:
        return cycles


@dataclass(frozen=True)
class KeepRecent:
    """The first ``head_s``, the last ``last_s`` and ``around_s`` either side of each event, at full rate
    (module docstring); at most ``max_events`` event spans kept at full rate, any later one listed only."""

    last_s: float = 600.0
    head_s: float = 60.0
    around_s: float = 5.0
    excursion_um: float = 50.0
    burst: int = 5
    burst_window_s: float = 0.1
    max_events: int = 1000
    segment_s: float = SEGMENT_S  # bus.log's and truth.csv's segments (hilservo.shared.segments)

    def __post_init__(self) -> None:
        if not (self.last_s > 0 and self.head_s >= 0 and 0 <= self.around_s <= self.last_s):
            raise UsageError(f"keep: need last > 0, head >= 0 and 0 <= around <= last (seconds), "
                             f"not last={self.last_s:g}, head={self.head_s:g}, around={self.around_s:g}")
        if not (self.excursion_um > 0 and self.burst >= 1 and self.burst_window_s > 0 and self.max_events >= 0
                and self.segment_s > 0):
            raise UsageError("keep: need excursion > 0 um, burst >= 1 cycles, burst_window > 0 s, max_events >= 0, "
                             "segment > 0 s")

    def describe(self) -> dict:
        return {"policy": "recent", "last_s": self.last_s, "head_s": self.head_s, "around_s": self.around_s,
                "excursion_um": self.excursion_um, "burst": self.burst, "burst_window_s": self.burst_window_s,
                "max_events": self.max_events, "segment_s": self.segment_s}

    def rows_on_disk(self, cycles: int, period_s: float) -> int:
        """The rows kept of a run of ``cycles`` without an event (each kept event adds at most
        ``2 * around_s`` of rows)."""
        return min(cycles, round((self.head_s + self.last_s) / period_s) + DROP_ROWS)


Keep = KeepAll | KeepRecent
KEEP_ALL = KeepAll()  # the default policy
_FIELDS = {"last": "last_s", "head": "head_s", "around": "around_s", "excursion": "excursion_um",
           "burst": "burst", "burst_window": "burst_window_s", "max_events": "max_events", "segment": "segment_s"}


def parse_keep(text: str) -> Keep:
    """``all``, or ``recent`` / ``last=S[,head=S][,around=S][,excursion=UM][,burst=N][,burst_window=S]
    [,max_events=N][,segment=S]`` (seconds, um, cycles) as the policy object; a ``UsageError`` in one line
    otherwise."""
    text = text.strip()
    if text == "all":
        return KeepAll()
    values: dict[str, float | int] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        if part == "recent":
            continue
        name, sep, value = part.partition("=")
        if not sep or name not in _FIELDS:
            raise UsageError(f"--keep {text!r}: expected 'all', or 'recent' or name=value pairs of "
                             f"{', '.join(_FIELDS)} (e.g. last=600,head=60,around=5)")
        try:
            values[_FIELDS[name]] = int(value) if name in ("burst", "max_events") else float(value)
        except ValueError:
            raise UsageError(f"--keep: {name}={value!r} is not a number") from None
    if not values and text not in ("recent",):
        raise UsageError(f"--keep {text!r}: expected 'all' or 'recent' or name=value pairs")
    return KeepRecent(**values)  # type: ignore[arg-type]


PASS_COLUMNS = ("pass", "first_cycle", "t_s", "cycles", "cycles_without_counts",
                "e_max_x_um", "l2_e_x_um", "l2_u_x_v", "c_u_x", "e_max_y_um", "l2_e_y_um", "l2_u_y_v", "c_u_y",
                "period_error_max_us")


def read_passes(path: Path) -> list[dict[str, str]]:
    """The rows of a ``passes.csv`` (``PassIndexes``), each a dict of ``PASS_COLUMNS`` to its text."""
    lines = Path(path).read_text().splitlines()
    names = lines[0].split(",")
    return [dict(zip(names, line.split(","))) for line in lines[1:]]


class PassIndexes:
    """Section V-B's indexes (``AxisFigures``) of each pass of the path, ``pass_cycles`` rows each, a row
    of ``passes.csv`` as each pass ends (the last, if cut short, at ``close``)."""

    def __init__(self, path: Path, pass_cycles: int):
        self.fh = open(path, "w")
        self.fh.write(",".join(PASS_COLUMNS) + "\n")
        self.n, self.number, self.first = pass_cycles, 0, 0
        self._new()

    def _new(self) -> None:
        self.axes = {a: AxisFigures(a) for a in "xy"}
        self.rows = self.without = 0
        self.t_s = float("nan")
        self.late = float("-inf")

    def add(self, block: np.ndarray, first: int) -> None:
        """Rows ``first``.. of the log, after those added before."""
        while len(block):
            take = min(len(block), self.first + self.n - first)
            part, block, first = block[:take], block[take:], first + take
            if not self.rows:
                self.t_s = float(part[0, INDEX["t_s"]])
            ok = part[:, INDEX["enc_ok"]] == 1.0
            for fig in self.axes.values():
                fig.add(part, ok)
            late = part[:, INDEX["period_error_us"]]
            late = late[np.isfinite(late)]
            if late.size:
                self.late = max(self.late, float(late.max()))
            self.rows += take
            self.without += int(take - ok.sum())
            if self.rows == self.n:
                self._write()

    def _write(self) -> None:
        x, y = self.axes["x"].report(), self.axes["y"].report()
        figures = [x[k] for k in ("e_max_um", "l2_e_um", "l2_u_v", "c_u")] + \
                  [y[k] for k in ("e_max_um", "l2_e_um", "l2_u_v", "c_u")]
        cells = [self.number, self.first, f"{self.t_s:.6f}", self.rows, self.without,
                 *("" if v is None else f"{v:g}" for v in figures),
                 f"{self.late:.1f}" if self.late > float("-inf") else ""]
        self.fh.write(",".join(map(str, cells)) + "\n")
        self.number += 1
        self.first += self.rows
        self._new()

    def close(self) -> None:
        if self.rows:
            self._write()
        self.fh.close()


class LogKeeper:
    """Applies ``policy`` to the log ``npy`` while it is written: every row is read once, in order
    (``advance``, up to the rows written), into the run's figures, its passes' indexes and its events,
    then dropped unless the policy keeps it. It reads through its own mapping of the file, so it runs
    beside the loop (a direct run calls it between cycles) or in a process of its own (a bus run's)."""

    def __init__(self, npy: Path, policy: KeepRecent, period_s: float, pass_cycles: int):
        self.npy, self.policy, self.period_s = Path(npy), policy, period_s
        self.data = np.load(self.npy, mmap_mode="r")
        self.offset = self.data.offset
        self.fd = os.open(self.npy, os.O_RDWR)
        rows = lambda s: max(0, round(s / period_s))
        self.last_rows, self.around_rows = rows(policy.last_s), rows(policy.around_s)
        self.window_rows = max(1, rows(policy.burst_window_s))
        # rows 0 and 1 are always kept: row 0's zeros would read as cycle 0, and the two give the period
        self.drop_from = max(2, rows(policy.head_s))
        self.figures = LogFigures()
        folder = self.npy.parent
        self.passes = PassIndexes(folder / "passes.csv", pass_cycles)
        self.events_fh = open(folder / "events.csv", "w")
        self.judged_path = folder / JUDGED_FILE
        self.judged_path.unlink(missing_ok=True)  # an earlier run's
        self.events_fh.write("first_cycle,last_cycle,t_s,kinds,kept\n")
        self.dropped_fh = open(dropped_path(self.npy), "w")
        self.done = 0
        self.protect: deque[tuple[int, int]] = deque()  # spans kept around events, not yet passed by drop_from
        self.event: list | None = None  # the event span still growing: [first, last, kinds]
        self.events = self.events_kept = 0
        self.rows_dropped = 0
        self._last_span = (-1, -1)  # the rows dropped last
        self._misses = np.empty(0, dtype=np.int64)  # the latest burst - 1 cycles without counts
        self.tuning_path = folder / TUNING_EVENTS  # the gains changed during the run (live_tuning), if any
        # written after the keeper starts (a bus run's waits for its ready line): one here now is an earlier
        # run's, as stale as the events.csv and passes.csv opened afresh above
        self.tuning_path.unlink(missing_ok=True)
        self._tuning_read = 0  # bytes of it read
        self._tuning: list[int] = []  # their cycles, read and not yet reached
        self._check_punch()

    def _check_punch(self) -> None:
        """A keep policy needs a filesystem that punches holes (ext4, xfs, btrfs, tmpfs): said now, not
        when the first rows are due to go."""
        end = self.offset + len(self.data) * ROW_BYTES
        if _libc.fallocate(self.fd, FALLOC_FL_PUNCH_HOLE | FALLOC_FL_KEEP_SIZE, end - 1, 1) != 0:
            err = ctypes.get_errno()
            raise UsageError(f"{self.npy}: --keep recent needs a filesystem that punches holes in files "
                             f"(ext4, xfs, btrfs, tmpfs): {os.strerror(err)}")

    def advance(self, head: int) -> None:
        """Rows up to ``head`` (not included: the rows written) read; what the policy lets go dropped."""
        if head > self.done:
            self._read_tuning()
            for i, block in enumerate(blocks(self.data[self.done:head])):
                first = self.done + i * CHUNK_ROWS
                self.figures.add(block)
                self.passes.add(block, first)
                self._events(block, first)
            self.done = head
        limit = head - self.last_rows
        if limit - self.drop_from >= DROP_ROWS:
            self._drop_to(limit)

    def _events(self, block: np.ndarray, first: int) -> None:
        ok = block[:, INDEX["enc_ok"]] == 1.0
        p = self.policy
        misses = np.concatenate([self._misses, first + np.flatnonzero(~ok)])
        hits = np.empty(0, dtype=np.int64)
        if len(misses) >= p.burst:  # a burst: ``burst`` misses within the window, from its first to its last
            starts, ends = misses[: len(misses) - p.burst + 1], misses[p.burst - 1:]
            burst = (ends - starts < self.window_rows) & (ends >= first)
            hits = np.concatenate([starts[burst], ends[burst]])
            hits.sort()
        self._misses = misses[len(misses) - (p.burst - 1):] if p.burst > 1 else misses[:0]
        e = np.abs(block[:, [INDEX["e_x_m"], INDEX["e_y_m"]]]).max(axis=1)
        over = first + np.flatnonzero(ok & (e > p.excursion_um * 1e-6))
        end, n = first + len(block), 0
        while n < len(self._tuning) and self._tuning[n] < end:
            n += 1
        tuned = np.maximum(np.array(self._tuning[:n], dtype=np.int64), first)  # never before this block
        del self._tuning[:n]
        if hits.size or over.size or tuned.size:
            cycles = np.concatenate([hits, over, tuned])
            kinds = np.concatenate([np.zeros(hits.size, dtype=np.int8), np.ones(over.size, dtype=np.int8),
                                    np.full(tuned.size, 2, dtype=np.int8)])
            order = np.argsort(cycles, kind="stable")
            self._spans(cycles[order], kinds[order])

    KINDS = ("misses", "excursion", "tuning")

    def _read_tuning(self) -> None:
        """The gain changes applied since the last look (``live_tuning`` writes each before the row of its
        cycle), in cycle order; a line still being written waits for the next look."""
        try:
            with open(self.tuning_path, "rb") as fh:
                fh.seek(self._tuning_read)
                new = fh.read()
        except OSError:  # no tunable law, or not yet
            return
        whole = new[: new.rfind(b"\n") + 1]
        self._tuning_read += len(whole)
        for line in whole.decode().splitlines():
            fields = line.split(",")
            if len(fields) == 5 and fields[0].isdigit() and fields[4] == "applied":
                self._tuning.append(int(fields[0]))
        self._tuning.sort()

    def _spans(self, cycles: np.ndarray, kinds: np.ndarray) -> None:
        """Event cycles (sorted, after every earlier one) into event spans: one span while they come within
        ``2 * around_s`` of each other."""
        gaps = np.flatnonzero(np.diff(cycles) > 2 * self.around_rows)
        starts = np.concatenate([[0], gaps + 1])
        ends = np.concatenate([gaps, [cycles.size - 1]])
        for i, j in zip(starts, ends):
            s, e = int(cycles[i]), int(cycles[j])
            names = {self.KINDS[k] for k in np.unique(kinds[i:j + 1])}
            ev = self.event
            if ev is not None and s - ev[1] <= 2 * self.around_rows:
                ev[1] = max(ev[1], e)
                ev[2] |= names
            else:
                self._close_event()
                self.event = [s, e, names]

    def _close_event(self) -> None:
        ev = self.event
        if ev is None:
            return
        self.event = None
        self.events += 1
        kept = self.events_kept < self.policy.max_events
        if kept:
            self.events_kept += 1
            self.protect.append((max(0, ev[0] - self.around_rows), ev[1] + self.around_rows + 1))
        self.events_fh.write(f"{ev[0]},{ev[1]},{ev[0] * self.period_s:.6f},{'+'.join(sorted(ev[2]))},"
                             f"{int(kept)}\n")
        self.events_fh.flush()  # the bus log's and the drive's segments read it while the run goes on

    def _drop_to(self, limit: int) -> None:
        """Every row from ``drop_from`` below ``limit`` dropped, but those around an event. An event span
        still growing is closed first when it ends before ``limit``: no later cycle can join it."""
        ev = self.event
        if ev is not None and ev[1] + 2 * self.around_rows < self.done:
            self._close_event()
        ev = self.event
        if ev is not None:  # still growing: keep from its start on
            limit = min(limit, max(0, ev[0] - self.around_rows))
        a = self.drop_from
        while a < limit:
            if self.protect and self.protect[0][1] <= a:
                self.protect.popleft()
                continue
            if self.protect and self.protect[0][0] <= a:
                a = self.protect[0][1]
                continue
            b = min(limit, self.protect[0][0]) if self.protect else limit
            self._punch(a, b)
            a = b
        self.drop_from = max(self.drop_from, a)
        self._judged(self.event[0] if self.event is not None else self.done)

    def _judged(self, cycle: int) -> None:
        """Every event that begins before ``cycle`` is in events.csv (``hilservo.shared.segments`` waits for
        it before it drops a segment)."""
        tmp = self.judged_path.with_name(self.judged_path.name + ".tmp")
        tmp.write_text(f"{cycle}\n")
        tmp.replace(self.judged_path)

    def _punch(self, a: int, b: int) -> None:
        """Rows ``a``..``b`` dropped. A span that goes on from the one before starts its hole at the page
        they share, from the earlier one's start at most: a page half in each span is zeroed by each punch
        but freed by neither (a page a span: 13 MB in 6 hours)."""
        self.dropped_fh.write(f"{a} {b}\n")
        self.dropped_fh.flush()
        start, end = self.offset + a * ROW_BYTES, self.offset + b * ROW_BYTES
        if self._last_span[1] == a:
            start = max(start // PAGE * PAGE, self.offset + self._last_span[0] * ROW_BYTES)
        if _libc.fallocate(self.fd, FALLOC_FL_PUNCH_HOLE | FALLOC_FL_KEEP_SIZE, start, end - start) != 0:
            raise OSError(ctypes.get_errno(), f"punching rows {a}..{b} out of {self.npy}")
        self._last_span = (a, b)
        self.rows_dropped += b - a

    def finish(self, head: int) -> dict:
        """The last rows read (none dropped: the end of a run is its last ``last_s``), the files closed;
        what was kept."""
        self.advance(head)
        self._close_event()
        self._judged(head)
        self.passes.close()
        self.events_fh.close()
        self.dropped_fh.close()
        os.close(self.fd)
        on_disk = os.stat(self.npy).st_blocks * 512
        return {**self.policy.describe(), "rows": head, "rows_kept": head - self.rows_dropped,
                "rows_dropped": self.rows_dropped, "signals_npy_bytes_on_disk": on_disk,
                "passes": self.passes.number, "events": self.events, "events_kept_at_full_rate": self.events_kept}


POLL_S = 0.25  # a keeper in its own process looks for new rows this often


def policy_of(described: dict) -> KeepRecent:
    """The policy ``KeepRecent.describe`` wrote."""
    return KeepRecent(**{k: v for k, v in described.items() if k != "policy"})


def main(argv: list[str] | None = None) -> int:
    """``python -m hilservo.analysis.keep``: a bus run's keeper, in a process of its own, so that the loop in
    real time never waits on it (and its mapping of the whole file is not locked by the loop's
    ``mlockall``). It reads the rows written every ``POLL_S`` but the last, which may still be being
    written; at SIGTERM (the run ended) or SIGHUP (the controller died) it reads the rest, closes its
    files and leaves its report and figures (pickled) in ``--result``."""
    import argparse
    import json
    import pickle
    import signal
    import sys
    import time

    ap = argparse.ArgumentParser(prog="python -m hilservo.analysis.keep")
    ap.add_argument("--npy", required=True)
    ap.add_argument("--policy", required=True, help="KeepRecent.describe() as JSON")
    ap.add_argument("--period-s", type=float, required=True)
    ap.add_argument("--pass-cycles", type=int, required=True)
    ap.add_argument("--result", required=True)
    args = ap.parse_args(argv)
    stopping: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda signum, _frame: stopping.append(signum))
    try:
        keeper = LogKeeper(Path(args.npy), policy_of(json.loads(args.policy)), args.period_s, args.pass_cycles)
    except (UsageError, OSError, ValueError) as exc:
        print(f"hilservo-keeper: {exc}", file=sys.stderr)
        return 2
    print("hilservo-keeper: ready", flush=True)
    while not stopping:
        time.sleep(POLL_S)
        keeper.advance(max(keeper.done, written_rows(keeper.data, keeper.done) - 1))
    report = keeper.finish(written_rows(keeper.data, keeper.done))
    with open(args.result, "wb") as fh:
        pickle.dump({"report": report, "figures": keeper.figures}, fh)
    print("hilservo-keeper: stopped " + json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
