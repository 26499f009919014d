"""``hilservo latency``: how late this host wakes the 0.4 ms loop, and whether it holds the period."""

from __future__ import annotations

import argparse
import json

from hilservo.shared.options import (
    UsageError,
)


def cmd_latency(args) -> int:
    from hilservo.rt import cyclictest
    from hilservo.rt.hostprobe import beside, format_report, measure

    if not 0.1 <= args.seconds <= 3600:
        raise UsageError(f"--seconds {args.seconds:g}: must be in [0.1, 3600]")
    if args.cyclictest and cyclictest.path() is None:
        raise UsageError("--cyclictest: cyclictest is not installed (Debian: apt install rt-tests)")
    report = measure(args.seconds)
    if args.cyclictest or (args.cyclictest is None and cyclictest.path() is not None):
        try:  # the host's own limit, measured just after with the probe's period, priority and CPUs
            report["cyclictest"] = cyclictest.measure(args.seconds, [c for c in report["cpu_ids"] if c is not None]
                                                      or [0], report["period_us"] * 1e-6)
            report["beside_cyclictest"] = beside(report, report["cyclictest"])
        except cyclictest.CyclictestError as exc:
            report["cyclictest_error"] = str(exc)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def register(sub) -> None:
    p = sub.add_parser("latency", help="how late this host wakes the 0.4 ms loop (one probe per CPU, as "
                                       "cyclictest), and whether it holds the period")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to probe (default 10)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--cyclictest", action=argparse.BooleanOptionalAction, default=None,
                   help="run cyclictest (rt-tests) just after the probe, the same way, and print both (default: "
                        "where it is installed)")
    p.set_defaults(func=cmd_latency)
