"""``hilservo direct``: controller and drive model in one process, no bus: the deterministic reference."""

from __future__ import annotations

from pathlib import Path

from hilservo.analysis import summary
from hilservo.cli.rig_options import (
    add_controller_arguments,
    add_keep_argument,
    add_period_argument,
    controller_config,
    disk_plan,
    keep_of,
    trajectory_of,
)


def cmd_direct(args) -> int:
    from firmware_sim.scenario import load_scenario
    from hilservo.rig.runs import run_direct

    sc = load_scenario(args.scenario) if args.scenario else None
    out = Path(args.out) if args.out else None
    traj = trajectory_of(args)
    if out is not None:
        print(f"hilservo direct: results in {out}/; "
              f"{disk_plan(args, traj, out, ('signals.npy', 'signals.csv'))}", flush=True)
    keep = keep_of(args)
    s = run_direct(controller_config(args), sc, traj, out=out, keep=keep)
    print(summary.format_summary(s))
    return 0 if s["completed"] else 1


def register(sub) -> None:
    p = sub.add_parser("direct", help="controller and drive model in one process, no bus (lockstep)")
    add_controller_arguments(p)
    add_period_argument(p)
    add_keep_argument(p)
    p.add_argument("--out", help="results folder (default: print only)")
    p.add_argument("--scenario", help="emulator scenario TOML")
    p.add_argument("--path", help="a part program (G-code) or a CSV path instead of the circle")
    p.add_argument("--seconds", type=float, default=None,
                   help="repeat the circle (or --path, if it ends where it starts) back to back, whole passes, "
                        "for at least this long (default: once; the circle is 1.5 s)")
    p.set_defaults(func=cmd_direct)
