"""``hilservo latency``: how late this host wakes the 0.4 ms loop, and whether it holds the period."""

from __future__ import annotations

import json

from hilservo.shared.options import (
    UsageError,
)


def cmd_latency(args) -> int:
    from hilservo.rt.hostprobe import format_report, measure

    if not 0.1 <= args.seconds <= 3600:
        raise UsageError(f"--seconds {args.seconds:g}: must be in [0.1, 3600]")
    report = measure(args.seconds)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def register(sub) -> None:
    p = sub.add_parser("latency", help="how late this host wakes the 0.4 ms loop (one probe per CPU, as "
                                       "cyclictest), and whether it holds the period")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to probe (default 10)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_latency)
