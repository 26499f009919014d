"""``hilservo table 1|2``: rerun Table I or II and print it beside the paper's."""

from __future__ import annotations

import json
from pathlib import Path

from hilservo.cli.rig_options import (
    out_dir,
)
from hilservo.shared.options import (
    CLOCK_HELP,
    add_bus_arguments,
    add_clock_argument,
    add_profile_arguments,
    bus_spec,
    clock_or_none,
    profile_of,
)
from hilservo.shared.pacing import DIRECT


def cmd_table(args) -> int:
    from hilservo.paper.tables import format_table, run_table, table_json

    out = Path(args.out) if args.out else None
    pacing = clock_or_none(args, DIRECT)
    if out is None and pacing is not None:
        out = out_dir(args)
    spec = bus_spec(args) if pacing is not None else None
    result = run_table(args.number, pacing, out, spec, progress=not args.no_progress, profile=profile_of(args))
    print(format_table(result))
    print(f"{sum(len(r) for r in result['sets'].values())} runs in {result['seconds']:.1f} s"
          + (f"; runs and figures in {out}/" if out else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(table_json(result), indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("table", help="rerun Table I or II of the paper and print it beside the paper's")
    add_bus_arguments(p)
    p.add_argument("number", type=int, choices=(1, 2))
    add_clock_argument(p, DIRECT, (DIRECT,), "direct (default: in-process, no bus), or firmware-sim over the bus: "
                       + CLOCK_HELP)
    p.add_argument("--json", help="write sets.<set>.<controller> -> summary here")
    p.add_argument("--out", help="write every run and the figures here (default for bus modes: runs/<timestamp>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_table)
