"""A run's ``bus.log`` written again through python-can's writers (``hilservo.bus.logfiles``); an MF4 file
also gets the frames decoded by the run's DBC (``hilservo.analysis.mdf_export.add_decoded``).

``python -m hilservo.analysis.run_logs LOG FILE...`` converts in this process and prints ``{FILE: frames}``;
``convert_logs`` runs it so where MF4 is asked for (asammdf importable only there).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hilservo.bus.logfiles import child_main, convert, in_mf4_process


def convert_logs(log: Path, paths: tuple[Path, ...]) -> dict[str, int]:
    """``convert``, in a process of its own where MF4 is among the formats."""
    if not any(p.suffix.lower() == ".mf4" for p in paths):
        return convert(log, paths)
    return in_mf4_process("hilservo.analysis.run_logs", [str(log), *map(str, paths)])


def convert_run_log(log: Path, paths: tuple[Path, ...]) -> dict[str, int]:
    """``convert``; where ``log`` is a run's bus.log, MF4 files get the frames decoded by its DBC too."""
    frames = convert(log, paths)
    summary = log.parent / "summary.json"
    if summary.exists():
        from hilservo.analysis.mdf_export import add_decoded

        for path in paths:
            if path.suffix.lower() == ".mf4":
                add_decoded(path, json.loads(summary.read_text()))
    return frames


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2:
        print("usage: python -m hilservo.analysis.run_logs LOG FILE...", file=sys.stderr)
        return 2
    return child_main("hilservo.analysis.run_logs",
                      lambda: convert_run_log(Path(argv[0]), tuple(Path(a) for a in argv[1:])))


if __name__ == "__main__":
    sys.exit(main())
