"""What a run will write, said before it starts; a run the free space cannot hold is refused.

The bytes per cycle of each file are what the writers produce for the paper's circle (docs/long_runs.md):
``signals.npy`` is exact (22 float64 columns), the text files are their mean line lengths, measured.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from hilservo.analysis.keep import KEEP_ALL, Keep, KeepAll
from hilservo.loop.signal_log import COLUMNS
from hilservo.shared.options import UsageError

BYTES_PER_CYCLE = {
    "signals.npy": 8 * len(COLUMNS),
    "signals.csv": 222,  # %.10g of each column
    "truth.csv": 116,  # the drive's row (firmware_sim.truth)
    "bus.log": 124,  # candump lines of a cycle's SYNC, ENCODER and DAC_COMMAND, a heartbeat every 100 ms
}
# what a keep policy bounds: the controller's rows (hilservo.analysis.keep), the bus log (hilservo.bus.kept_log)
# and the drive's truth.csv (firmware_sim.truth)
KEPT_FILES = ("signals.npy", "signals.csv", "truth.csv", "bus.log")
SEGMENT_FILES = ("bus.log", "truth.csv")  # kept in whole segments (KeepRecent.segment_s): one more each side
PASS_BYTES = 150  # a row of passes.csv
MARGIN_BYTES = 64 << 20  # what the summary, the figure and the filesystem itself want beside the files


def _size(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.0f} B"


def plan(out: Path, cycles: int, period_s: float, files: tuple[str, ...], keep: Keep = KEEP_ALL,
         pass_cycles: int | None = None) -> str:
    """The line that says what a run of ``cycles`` writes into ``out`` (and per hour, once the policy
    ``keep`` drops rows); a ``UsageError`` in one line, with the numbers, where the free space of
    ``out``'s filesystem cannot hold it. Events a keep policy keeps add to it (``KeepRecent.around_s``)."""
    kept = keep.rows_on_disk(cycles, period_s)
    whole = sum(BYTES_PER_CYCLE[f] for f in files if f not in KEPT_FILES or isinstance(keep, KeepAll))
    bounded = sum(BYTES_PER_CYCLE[f] for f in files if f in KEPT_FILES and not isinstance(keep, KeepAll))
    # a file kept in segments keeps up to a segment more at each end of the head, the last minutes and an event
    segment_bytes = 0.0 if isinstance(keep, KeepAll) else sum(
        BYTES_PER_CYCLE[f] * 2 * keep.segment_s / period_s for f in files if f in SEGMENT_FILES)
    passes = 0.0 if isinstance(keep, KeepAll) else PASS_BYTES / (pass_cycles or cycles)
    total = whole * cycles + bounded * kept + min(segment_bytes * 2, bounded * cycles) + passes * cycles
    hourly = (whole + passes + (bounded if isinstance(keep, KeepAll) else 0)) * 3600.0 / period_s
    where = out
    while not where.exists():  # the folder is made later: ask its nearest existing parent
        where = where.parent
    free = shutil.disk_usage(where).free
    if total + MARGIN_BYTES > free:
        raise UsageError(f"{out}: this run writes about {_size(total)} ({_size(hourly)} per hour of it), and its "
                         f"filesystem has {_size(free)} free: shorten it, or give --out on a larger disk")
    if isinstance(keep, KeepAll):
        return f"it writes about {_size(total)} ({_size(hourly)} per hour: {', '.join(files)}; {_size(free)} free)"
    kept_files = [f for f in files if f in KEPT_FILES]
    per_event = bounded * keep.around_s * 2 / period_s + segment_bytes
    rest = [f for f in files if f not in KEPT_FILES]
    return (f"it writes about {_size(total)} ({', '.join(kept_files)} and passes.csv, keeping the first "
            f"{keep.head_s:g} s and the last {keep.last_s:g} s, {_size(per_event)} more for each event"
            + (f"; {', '.join(rest)} whole" if rest else "")
            + f"; past them {_size(hourly)} per hour; {_size(free)} free)")
