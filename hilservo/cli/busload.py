"""``hilservo busload``: the worst-case bus load of one cycle, from the DBC (or the CiA 402 layout)."""

from __future__ import annotations

import json

from hilservo.cli.rig_options import add_period_argument, period_of
from hilservo.shared.options import UsageError, nodes_of
from hilservo.shared.profiles import PROFILES, Profile


def cmd_busload(args) -> int:
    if not 10_000 <= args.bitrate <= 1_000_000:
        raise UsageError(f"--bitrate {args.bitrate}: classic CAN runs at 10 kbit/s to 1 Mbit/s")
    nodes = nodes_of(args)
    load, text = Profile.parse(args.profile, nodes=nodes).cycle_load(args.bitrate, period_of(args))
    print(json.dumps(load, indent=2) if args.json else text)
    return 0 if load["within_budget"] else 1


def register(sub) -> None:
    p = sub.add_parser("busload", help="worst-case bus load of one cycle, from the DBC")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", choices=tuple(PROFILES), default="dbc",
                   help="dbc: from the DBC; cia402: the CiA 402 PDO layout (README), and the layouts that do not fit")
    p.add_argument("--nodes", metavar="X,Y", help="cia402: one single-axis node per axis (the layout of --nodes)")
    add_period_argument(p)
    p.set_defaults(func=cmd_busload)
