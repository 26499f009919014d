"""``hilservo bench``: the real-time cycle, direct mode, sweeps or the CiA 402 codecs, measured side by side."""

from __future__ import annotations

import json

from hilservo.shared.options import (
    UsageError,
    add_bus_arguments,
    bus_spec,
)
from hilservo.shared.profiles import PROFILES, Cia402Profile, Profile


def cmd_bench(args) -> int:
    if args.sweep:
        from hilservo.verify.bench_sweep import bench_sweep, format_bench_sweep

        if not 6 <= args.runs <= 100_000:
            raise UsageError(f"--runs {args.runs}: must be in [6, 100000]")
        result = bench_sweep(args.runs)
        print(json.dumps(result, indent=2) if args.json else format_bench_sweep(result))
        return 0
    if isinstance(Profile.parse(args.profile), Cia402Profile):
        from hilservo.verify.bench_cia402 import bench_codec, format_bench_codec

        result = bench_codec()
        print(json.dumps(result, indent=2) if args.json else format_bench_codec(result))
        return 0
    if args.plant:
        from hilservo.verify.bench_plant import bench_plant, format_bench_plant

        result = bench_plant()
        print(json.dumps(result, indent=2) if args.json else format_bench_plant(result))
        return 0
    if args.direct:
        from hilservo.verify.bench_direct import bench_direct, format_bench_direct

        result = bench_direct()
        print(json.dumps(result, indent=2) if args.json else format_bench_direct(result))
        return 0
    from hilservo.verify.bench_cycle import bench, format_bench

    if not 0.5 <= args.seconds <= 600:
        raise UsageError(f"--seconds {args.seconds:g}: must be in [0.5, 600]")
    spec = bus_spec(args)
    result = bench(spec, args.seconds, args.idle_poll)
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0


def register(sub) -> None:
    p = sub.add_parser("bench", help="real-time cycle vs a naive python-can+cantools loop, same run")
    add_bus_arguments(p)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--idle-poll", action="store_true", help="see demo --idle-poll")
    p.add_argument("--direct", action="store_true",
                   help="instead: the speed of direct mode (compiled vs plain-Python plant) and of both tables")
    p.add_argument("--plant", action="store_true",
                   help="instead: the plant's cost per period, built-in against the table exported as an FMU and "
                        "a third-party FMU (set, doStep, get), side by side")
    p.add_argument("--sweep", action="store_true",
                   help="instead: sweep throughput, runs per minute with 1 and 2 workers in one run")
    p.add_argument("--runs", type=int, default=150, help="--sweep: runs per sweep (default 150)")
    p.add_argument("--profile", choices=tuple(PROFILES), default="dbc",
                   help="cia402: the cyclic PDOs' cost per cycle, the canopen library's path against ours")
    p.set_defaults(func=cmd_bench)
