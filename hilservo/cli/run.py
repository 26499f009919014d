"""``hilservo run``: the controller alone against a drive already on the bus (the emulator or real drives)."""

from __future__ import annotations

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
    inject_of,
    keep_of,
    logs_of,
    out_dir,
    trajectory_of,
)
from hilservo.shared.options import (
    CLOCK_HELP,
    UsageError,
    add_bus_arguments,
    add_clock_argument,
    add_profile_arguments,
    bus_spec,
    clock_of,
    profile_of,
)
from hilservo.shared.pacing import Pacing


def cmd_run(args) -> int:
    spec, timeout, ferror = bus_spec(args), drive_timeout(args), following_error(args)
    traj, inject, profile, logs = trajectory_of(args), inject_of(args), profile_of(args), logs_of(args)
    if not 0.1 <= args.start_timeout_s <= 600:
        raise UsageError(f"--start-timeout-s {args.start_timeout_s:g}: must be in [0.1, 600]")
    cfg = controller_config(args)  # after the plain values: it builds the law, with the laws' imports
    check_bus_load(profile, args, cfg)
    from hilservo.rig.runs import RunOptions, run_recorded

    out = out_dir(args)
    writes = disk_plan(args, traj, out, ("signals.npy", "signals.csv", "bus.log"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"hilservo run: bus {spec.describe()}; results in {out}/; {writes}", flush=True)
    options = RunOptions(profile, args.shared_bus, args.idle_poll, timeout, ferror, args.start_timeout_s, inject,
                         logs=logs, keep=keep_of(args))
    s = run_recorded(spec, cfg, clock_of(args), out, traj, options)
    print(summary.format_summary(s))
    for path, frames in s.get("logs", {}).items():
        print(f"hilservo run: {path}: {frames} frames")
    print(f"wrote {out}/summary.json, signals.csv, bus.log, errors.png")
    return exit_code(s)


def register(sub) -> None:
    p = sub.add_parser("run", help="the controller alone against a running drive (emulator or real)")
    add_bus_arguments(p)
    add_controller_arguments(p)
    add_period_argument(p)
    add_keep_argument(p)
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    add_clock_argument(p, Pacing.REALTIME.value,
                       help="realtime (default; what real drives need). paced and lockstep need firmware-sim "
                            "with the same --clock. " + CLOCK_HELP)
    p.add_argument("--idle-poll", action="store_true", help="see demo --idle-poll")
    add_log_argument(p)
    add_limit_arguments(p)
    p.add_argument("--path", help="a part program (G-code) or a CSV path (t_s,x_m,y_m) instead of the circle")
    p.add_argument("--seconds", type=float, default=None,
                   help="repeat the circle (or --path, if it ends where it starts) back to back, whole passes, "
                        "for at least this long (default: once; the circle is 1.5 s)")
    p.add_argument("--inject", help="fault injection on the frames this controller sends, e.g. "
                                     "drop=0.01,late=0.01,dup=0.01,seed=1 (probabilities per frame)")
    p.add_argument("--start-timeout-s", type=float, default=10.0,
                   help="how long to wait for the drive to answer ENABLE (default 10; a real drive that boots "
                        "slowly may need more)")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_run)
