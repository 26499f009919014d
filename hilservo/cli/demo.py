"""``hilservo demo``: the main job, emulator and controller on one bus, the paper's circle."""

from __future__ import annotations

import time

from hilservo.analysis import summary
from hilservo.analysis.timing import exit_code
from hilservo.cli.rig_options import (
    add_controller_arguments,
    add_keep_argument,
    add_limit_arguments,
    add_log_argument,
    add_period_argument,
    check_bus_load,
    controller_config,
    disk_plan,
    drive_timeout,
    following_error,
    keep_of,
    logs_of,
    out_dir,
    trajectory_of,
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
from hilservo.shared.pacing import AUTO


def cmd_demo(args) -> int:
    spec, timeout, ferror = bus_spec(args), drive_timeout(args), following_error(args)
    traj, profile, logs = trajectory_of(args), profile_of(args), logs_of(args)
    cfg = controller_config(args)  # after the plain values: it builds the law, with the laws' imports
    check_bus_load(profile, args, cfg)
    from hilservo.rig.runs import RunOptions, demo

    out = out_dir(args)
    writes = disk_plan(args, traj, out, ("signals.npy", "signals.csv", "truth.csv", "bus.log"))
    print(f"hilservo demo: bus {spec.describe()}; results in {out}/; {writes}", flush=True)
    t = time.monotonic()
    options = RunOptions(profile, args.shared_bus, args.idle_poll, timeout, ferror, logs=logs, scenario=args.scenario,
                         drive_spin_us=args.drive_spin_us, keep=keep_of(args))
    s = demo(spec, cfg, out, clock_or_none(args, AUTO), traj, options,
             announce=lambda line: print(f"hilservo demo: {line}", flush=True))
    print(summary.format_summary(s))
    for path, frames in s.get("logs", {}).items():
        print(f"hilservo demo: {path}: {frames} frames")
    figure = ", errors.png" if (out / "errors.png").exists() else ""
    print(f"wrote {out}/summary.json, signals.csv, truth.csv, bus.log{figure} ({time.monotonic() - t:.1f} s)")
    return exit_code(s)


def register(sub) -> None:
    p = sub.add_parser("demo", help="THE main job: emulator + controller, the paper's circle, in real time "
                                    "(paced where the host pauses)")
    add_bus_arguments(p)
    add_controller_arguments(p)
    add_period_argument(p)
    add_keep_argument(p)
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    add_clock_argument(p, AUTO, (AUTO,), "auto (default): a 0.5 s host probe, then realtime where the host holds "
                                         "0.4 ms, else paced. " + CLOCK_HELP)
    p.add_argument("--scenario", help="emulator scenario TOML (default: the paper's X-Y table)")
    add_log_argument(p)
    p.add_argument("--idle-poll", action="store_true",
                   help="keep the controller's CPU from halting with a SCHED_IDLE poller (see README, timing)")
    p.add_argument("--drive-spin-us", type=float, default=None,
                   help="passed to firmware-sim --spin-us (how the emulated drive waits for frames)")
    add_limit_arguments(p)
    p.add_argument("--path", help="a part program (G-code) or a CSV path (t_s,x_m,y_m) instead of the circle")
    p.add_argument("--seconds", type=float, default=None,
                   help="the circle, or --path if it ends where it starts, repeated for this long (default: "
                        "once; the circle is 1.5 s)")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_demo)
