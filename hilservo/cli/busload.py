"""``hilservo busload``: the worst-case bus load of one cycle, from the DBC (or the CiA 402 layout)."""

from __future__ import annotations

import json

from hilservo.bus import busload
from hilservo.bus.protocol import default_protocol
from hilservo.cli.args import (
    UsageError,
)


def cmd_busload(args) -> int:
    if not 10_000 <= args.bitrate <= 1_000_000:
        raise UsageError(f"--bitrate {args.bitrate}: classic CAN runs at 10 kbit/s to 1 Mbit/s")
    if args.profile == "cia402":
        from hilservo.cia402 import busload as cia402_busload

        load = cia402_busload.cycle_load(args.bitrate)
        print(json.dumps(load, indent=2) if args.json else cia402_busload.format_load(load))
        return 0 if load["within_budget"] else 1
    load = busload.cycle_load(default_protocol(), args.bitrate)
    print(json.dumps(load, indent=2) if args.json else busload.format_load(load))
    return 0 if load["within_budget"] else 1


def register(sub) -> None:
    p = sub.add_parser("busload", help="worst-case bus load of one cycle, from the DBC")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", choices=("dbc", "cia402"), default="dbc",
                   help="dbc: from the DBC; cia402: the CiA 402 PDO layout (README), and the layouts that do not fit")
    p.set_defaults(func=cmd_busload)
