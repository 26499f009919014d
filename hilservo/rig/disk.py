"""What a run will write, said before it starts; a run the free space cannot hold is refused.

The bytes per cycle of each file are what the writers produce for the paper's circle (docs/long_runs.md):
``signals.npy`` is exact (22 float64 columns), the text files are their mean line lengths, measured.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from hilservo.loop.signal_log import COLUMNS
from hilservo.shared.options import UsageError

BYTES_PER_CYCLE = {
    "signals.npy": 8 * len(COLUMNS),
    "signals.csv": 222,  # %.10g of each column
    "truth.csv": 116,  # the drive's row (firmware_sim.truth)
    "bus.log": 124,  # candump lines of a cycle's SYNC, ENCODER and DAC_COMMAND, a heartbeat every 100 ms
}
MARGIN_BYTES = 64 << 20  # what the summary, the figure and the filesystem itself want beside the files


def _size(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.0f} B"


def plan(out: Path, cycles: int, period_s: float, files: tuple[str, ...]) -> str:
    """The line that says what a run of ``cycles`` writes into ``out`` (and per hour); a ``UsageError``
    in one line, with the numbers, where the free space of ``out``'s filesystem cannot hold it."""
    per_cycle = sum(BYTES_PER_CYCLE[f] for f in files)
    total = per_cycle * cycles
    hourly = per_cycle * 3600.0 / period_s
    where = out
    while not where.exists():  # the folder is made later: ask its nearest existing parent
        where = where.parent
    free = shutil.disk_usage(where).free
    if total + MARGIN_BYTES > free:
        raise UsageError(f"{out}: this run writes about {_size(total)} ({_size(hourly)} per hour of it), and its "
                         f"filesystem has {_size(free)} free: shorten it, or give --out on a larger disk")
    return f"it writes about {_size(total)} ({_size(hourly)} per hour: {', '.join(files)}; {_size(free)} free)"
