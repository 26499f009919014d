"""A finished ``bus.log`` written again in the formats measurement tools read, through python-can's own
writers (``can.Logger`` picks one by suffix): .blf and .asc for Vector's tools, .mf4 (ASAM MDF4) through
asammdf, .trc (PCAN), .csv.

python-can imports asammdf, and with it pandas (about 0.6 s), at ``import can`` wherever asammdf is
installed. The rig starts many processes that never write MF4, so ``hilservo``'s own ``__init__`` hides
asammdf from them; what needs it runs in a process of its own started with ``HILSERVO_MF4=1``
(``in_mf4_process``).

A run's bus.log, with MF4 decoded by the run's DBC, is converted by ``hilservo.analysis.run_logs``.
"""

from __future__ import annotations

import importlib.machinery
import json
import os
import subprocess
import sys
from pathlib import Path

LOG_SUFFIXES = {".blf": "Vector BLF", ".asc": "Vector ASC", ".mf4": "ASAM MDF4 (asammdf)", ".trc": "PCAN trace",
                ".csv": "python-can CSV", ".log": "candump"}
MF4_ENV = "HILSERVO_MF4"


class LogFileError(Exception):
    """A log or export could not be written; the message is one line."""


def asammdf_installed() -> bool:
    """asammdf is on the path (whether or not this process hides it)."""
    return importlib.machinery.PathFinder.find_spec("asammdf") is not None


def convert(log: Path, paths: tuple[Path, ...]) -> dict[str, int]:
    """Write ``log``'s frames to each of ``paths`` in the format of its suffix; the frames written to each.
    A kept run's ``bus.log`` is read with its segments (``kept_log.log_files``)."""
    import can

    from hilservo.bus.kept_log import log_files

    writers = [can.Logger(str(path)) for path in paths]
    frames = 0
    try:
        for msg in (m for part in log_files(log) for m in can.LogReader(str(part))):
            for w in writers:
                w.on_message_received(msg)
            frames += 1
    finally:
        for w in writers:
            w.stop()
    return {str(path): frames for path in paths}


def in_mf4_process(module: str, args: list[str]) -> dict:
    """Run ``python -m module args`` with asammdf importable; its last stdout line is its JSON result, its
    stderr's last line the reason it failed."""
    env = {**os.environ, MF4_ENV: "1"}
    res = subprocess.run([sys.executable, "-m", module, *args], check=False, capture_output=True, text=True,
                         env=env)
    if res.returncode != 0:
        lines = res.stderr.strip().splitlines() or [f"exit code {res.returncode}"]
        raise LogFileError(lines[-1])
    return json.loads(res.stdout.strip().splitlines()[-1])


def child_main(prog: str, work) -> int:
    """The end of an ``in_mf4_process`` child: ``work()``'s result as one JSON line, or why not as one line
    on stderr and exit code 1."""
    try:
        print(json.dumps(work()))
    except (LogFileError, OSError, ValueError, ImportError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    return 0
