"""``hilservo``: the controller side of the rig (the DSP's role) and the user's commands."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from hilservo.bus import busload

from hilservo.analysis import summary
from hilservo.cli.args import UsageError, add_bus_arguments, add_profile_arguments, bus_spec, profile_of, run_main
from hilservo.rig.experiment import ControllerConfig
from hilservo.loop.links import DriveFault
from hilservo.rig.processes import ChildError
from hilservo.bus.protocol import default_protocol

MODES = ("realtime", "paced", "lockstep")
MODE_HELP = ("realtime: strict wall clock, for a real-time host; paced: SYNC on wall-clock deadlines, the table "
             "one period per SYNC, so a pause of the host costs at most a missed cycle; lockstep: one period per "
             "SYNC as fast as the round trip allows")


def _controller_arguments(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("controller (PD + ZPETC of Section V-C-1; DOB and ARC on top of it; or your own)")
    g.add_argument("--controller", default="pd", metavar="NAME",
                   help="pd (default), dob (Section II, tau = 0.006 s), arc (Section III, K = 350 J_id), a name "
                        "registered under the entry-point group hilservo.controllers, package.module:NAME or "
                        "path/to/file.py:NAME (see README, plug-ins)")
    g.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter for the controller (repeatable; numbers are parsed as numbers)")
    g.add_argument("--wn", type=float, default=200.0, help="PD corner frequency, rad/s (default 200)")
    g.add_argument("--pd-discretisation", choices=("backward", "bilinear"), default="backward",
                   help="derivative as backward difference (default) or bilinear (pole at z = -1)")
    g.add_argument("--no-friction-compensation", action="store_true",
                   help="Set 1: no Coulomb friction compensation (default: Set 2, eq. 29)")


def _params(args) -> dict:
    from hilservo.controllers.plugins import parse_param

    return dict(parse_param(p) for p in args.param)


def _controller_config(args) -> ControllerConfig:
    """The controller the arguments name, checked by building it once on the circle: a plug-in that does
    not import, or whose law lacks step(), is one line and exit 2 before any process starts."""
    from hilservo.rig.experiment import build_controller, paper_circle

    if not 1.0 <= args.wn <= 20000.0:
        raise UsageError(f"--wn {args.wn:g}: must be in [1, 20000] rad/s")
    cfg = ControllerConfig(name=args.controller, wn=args.wn, discretisation=args.pd_discretisation,
                           friction_compensation=not args.no_friction_compensation,
                           params=tuple(sorted(_params(args).items())))
    build_controller(cfg, paper_circle())
    return cfg


def _following_error(args) -> float:
    if not 0.001 <= args.following_error_mm <= 1000:
        raise UsageError(f"--following-error-mm {args.following_error_mm:g}: must be in [0.001, 1000]")
    return args.following_error_mm * 1e-3


def _drive_timeout(args) -> float | None:
    if args.drive_timeout_ms is None:
        return None  # the mode's default (session.default_drive_timeout)
    if not 0.4 <= args.drive_timeout_ms <= 10000:
        raise UsageError(f"--drive-timeout-ms {args.drive_timeout_ms:g}: must be in [0.4, 10000]")
    return args.drive_timeout_ms * 1e-3


def _inject(args) -> dict | None:
    from hilservo.bus.faultbus import parse_inject

    if not args.inject:
        return None
    try:
        return parse_inject(args.inject)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _trajectory(args):
    from hilservo.rig.experiment import paper_circle, path_trajectory
    from hilservo.motion.trajectory import repeated

    if getattr(args, "path", None):
        return path_trajectory(Path(args.path))
    if args.seconds is None:
        return None
    if not 0.1 <= args.seconds <= 3600:
        raise UsageError(f"--seconds {args.seconds:g}: must be in [0.1, 3600]")
    return repeated(paper_circle(), args.seconds)


def _out_dir(args) -> Path:
    from hilservo.rig.runs import default_out_dir

    return Path(args.out) if args.out else default_out_dir()


def cmd_demo(args) -> int:
    from hilservo.rig.runs import demo

    spec, cfg, timeout, ferror = bus_spec(args), _controller_config(args), _drive_timeout(args), _following_error(args)
    traj = _trajectory(args)
    out = _out_dir(args)
    print(f"hilservo demo: bus {spec.describe()}; results in {out}/", flush=True)
    t = time.monotonic()
    s = demo(spec, cfg, out, args.mode, args.scenario, args.idle_poll, args.drive_spin_us, traj=traj,
             drive_timeout_s=timeout, following_error_m=ferror,
             announce=lambda line: print(f"hilservo demo: {line}", flush=True), profile=profile_of(args))
    print(summary.format_summary(s))
    print(f"wrote {out}/summary.json, signals.csv, truth.csv, bus.log, errors.png ({time.monotonic() - t:.1f} s)")
    return 0 if s["completed"] else 1


def cmd_run(args) -> int:
    from hilservo.rig.processes import cpu_plan, start_recorder
    from hilservo.rig.runs import run_on_bus

    spec, cfg, timeout, ferror = bus_spec(args), _controller_config(args), _drive_timeout(args), _following_error(args)
    traj, inject = _trajectory(args), _inject(args)
    out = _out_dir(args)
    out.mkdir(parents=True, exist_ok=True)
    print(f"hilservo run: bus {spec.describe()}; results in {out}/", flush=True)
    _, ctl_cpu = cpu_plan()
    recorder = start_recorder(spec, out / "bus.log", ctl_cpu)
    try:
        s = run_on_bus(spec, cfg, args.mode, out, traj, cpu=ctl_cpu, idle_poll=args.idle_poll,
                       drive_timeout_s=timeout, inject=inject, following_error_m=ferror, profile=profile_of(args))
    finally:
        recorder.stop()
    print(summary.format_summary(s))
    print(f"wrote {out}/summary.json, signals.csv, bus.log, errors.png")
    return 0 if s["completed"] else 1


def cmd_direct(args) -> int:
    from hilservo.rig.runs import run_direct
    from firmware_sim.scenario import load_scenario

    sc = load_scenario(args.scenario) if args.scenario else None
    out = Path(args.out) if args.out else None
    s = run_direct(_controller_config(args), sc, _trajectory(args), out=out)
    print(summary.format_summary(s))
    return 0 if s["completed"] else 1


def cmd_latency(args) -> int:
    from hilservo.rt.hostprobe import format_report, measure

    if not 0.1 <= args.seconds <= 3600:
        raise UsageError(f"--seconds {args.seconds:g}: must be in [0.1, 3600]")
    report = measure(args.seconds)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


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


def cmd_bench(args) -> int:
    if args.sweep:
        from hilservo.verify.bench_sweep import bench_sweep, format_bench_sweep

        if not 6 <= args.runs <= 100_000:
            raise UsageError(f"--runs {args.runs}: must be in [6, 100000]")
        result = bench_sweep(args.runs)
        print(json.dumps(result, indent=2) if args.json else format_bench_sweep(result))
        return 0
    if args.profile == "cia402":
        from hilservo.verify.bench_cia402 import bench_codec, format_bench_codec

        result = bench_codec()
        print(json.dumps(result, indent=2) if args.json else format_bench_codec(result))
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


def cmd_state_command(args) -> int:
    from hilservo.loop.links import DISABLE, ESTOP, FAULT_RESET, STATE_DISABLED, STATE_FAULT, BusLink
    from hilservo.bus.transport import open_bus

    codes = {"estop": ESTOP, "reset": FAULT_RESET, "disable": DISABLE}
    profile = profile_of(args)
    bus = open_bus(bus_spec(args))
    if profile.name == "cia402":
        from hilservo.cia402.controlwords import state_command

        try:
            ok = state_command(bus, profile.node_id, args.command)
        finally:
            bus.shutdown()
        print(f"hilservo {args.command}: {'confirmed by the drive' if ok else 'sent; no drive confirmed it'}")
        return 0 if ok else 1
    try:
        link = BusLink(bus, default_protocol(), 0.1)
        want = {"estop": STATE_FAULT, "reset": STATE_DISABLED, "disable": STATE_DISABLED}[args.command]
        ok = link.wait_state(want, 1.0, resend=codes[args.command])
    finally:
        bus.shutdown()
    print(f"hilservo {args.command}: {'confirmed by the drive' if ok else 'sent; no drive confirmed it'}")
    return 0 if ok else 1


def cmd_experiment(args) -> int:
    from hilservo.rig.experiment import builtin_experiment, load_experiment
    from hilservo.paper.tables import run_experiment

    from hilservo.rig.experiment import build_controller

    exp = load_experiment(args.file) if args.file else builtin_experiment(args.set)
    if args.controller in ("pd", "dob", "arc") and args.controller not in exp.controllers:
        print(f"hilservo experiment: note: the paper ran set {exp.set} with {', '.join(exp.controllers)} only")
    params = _params(args)
    traj = _trajectory(args) if args.path else None
    build_controller(exp.controller_config(args.controller, params), traj or exp.trajectory_())  # fail early
    out = _out_dir(args)
    spec = bus_spec(args) if args.mode != "direct" else None
    print(f"hilservo experiment: {exp.title}, {args.controller}, mode {args.mode}; results in {out}/", flush=True)
    s = run_experiment(exp, args.controller, args.mode, out, spec, params, traj, profile=profile_of(args))
    print(summary.format_summary(s))
    print(f"wrote {out}/summary.json, signals.csv, errors.png")
    return 0 if s["completed"] else 1


def cmd_table(args) -> int:
    from hilservo.paper.tables import format_table, run_table, table_json

    out = Path(args.out) if args.out else None
    if out is None and args.mode != "direct":
        out = _out_dir(args)
    spec = bus_spec(args) if args.mode != "direct" else None
    result = run_table(args.number, args.mode, out, spec, progress=not args.no_progress, profile=profile_of(args))
    print(format_table(result))
    print(f"{sum(len(r) for r in result['sets'].values())} runs in {result['seconds']:.1f} s"
          + (f"; runs and figures in {out}/" if out else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(table_json(result), indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


def cmd_claims(args) -> int:
    from hilservo.paper.claims import check, format_claims
    from hilservo.paper.tables import run_table

    tables = {n: run_table(n, progress=not args.no_progress) for n in (1, 2)}
    results = check(tables)
    print(format_claims(results, only_failed=not args.all))
    return 0


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hilservo", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="THE main job: emulator + controller, the paper's circle, in real time "
                                    "(paced where the host pauses)")
    add_bus_arguments(p)
    _controller_arguments(p)
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    p.add_argument("--mode", choices=("auto", *MODES), default="auto",
                   help="auto (default): a 0.5 s host probe, then realtime where the host holds 0.4 ms, else "
                        "paced. " + MODE_HELP)
    p.add_argument("--scenario", help="emulator scenario TOML (default: the paper's X-Y table)")
    p.add_argument("--idle-poll", action="store_true",
                   help="keep the controller's CPU from halting with a SCHED_IDLE poller (see README, timing)")
    p.add_argument("--drive-spin-us", type=float, default=None,
                   help="passed to firmware-sim --spin-us (how the emulated drive waits for frames)")
    p.add_argument("--drive-timeout-ms", type=float, default=None,
                   help="stop when nothing came from the drive for this long (default 20 in real time, 1000 "
                        "paced, of the controller's running time; 1.2 = 3 periods)")
    p.add_argument("--following-error-mm", type=float, default=1.0,
                   help="fault the drive when the tracking error exceeds this (default 1 mm)")
    p.add_argument("--path", help="a part program (G-code) or a CSV path (t_s,x_m,y_m) instead of the circle")
    p.add_argument("--seconds", type=float, default=None, help=argparse.SUPPRESS)
    add_profile_arguments(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="the controller alone against a running drive (emulator or real)")
    add_bus_arguments(p)
    _controller_arguments(p)
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    p.add_argument("--mode", choices=MODES, default="realtime",
                   help="realtime (default; what real drives need). paced and lockstep need firmware-sim "
                        "with the same --clock. " + MODE_HELP)
    p.add_argument("--idle-poll", action="store_true", help="see demo --idle-poll")
    p.add_argument("--drive-timeout-ms", type=float, default=None,
                   help="stop when nothing came from the drive for this long (default 20 in real time, 1000 "
                        "paced, of the controller's running time; 1.2 = 3 periods)")
    p.add_argument("--seconds", type=float, default=None,
                   help="repeat the circle back to back, whole circles, for at least this long (default: "
                        "one circle, 1.5 s)")
    p.add_argument("--inject", help="fault injection on the frames this controller sends, e.g. "
                                     "drop=0.01,late=0.01,dup=0.01,seed=1 (probabilities per frame)")
    p.add_argument("--following-error-mm", type=float, default=1.0,
                   help="fault the drive when the tracking error exceeds this (default 1 mm)")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("direct", help="controller and drive model in one process, no bus (lockstep)")
    _controller_arguments(p)
    p.add_argument("--out", help="results folder (default: print only)")
    p.add_argument("--scenario", help="emulator scenario TOML")
    p.add_argument("--path", help="a part program (G-code) or a CSV path instead of the circle")
    p.add_argument("--seconds", type=float, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_direct)

    p = sub.add_parser("experiment", help="one of the paper's experiments (Sets 1-8) with one controller")
    add_bus_arguments(p)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--set", type=int, choices=range(1, 9), metavar="N", help="the paper's set, 1-8")
    which.add_argument("--file", help="an experiment TOML (hilservo-experiment/1) of your own")
    p.add_argument("--controller", required=True, metavar="NAME",
                   help="pd, dob, arc, or a plug-in (as for demo)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter for the controller, over the file's [controller.params] (repeatable)")
    p.add_argument("--mode", choices=("direct", *MODES), default="direct",
                   help="direct (default: in-process, no bus), or firmware-sim over the bus: " + MODE_HELP)
    p.add_argument("--path", help="a part program (G-code) or a CSV path instead of the file's trajectory")
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("table", help="rerun Table I or II of the paper and print it beside the paper's")
    add_bus_arguments(p)
    p.add_argument("number", type=int, choices=(1, 2))
    p.add_argument("--mode", choices=("direct", *MODES), default="direct")
    p.add_argument("--json", help="write sets.<set>.<controller> -> summary here")
    p.add_argument("--out", help="write every run and the figures here (default for bus modes: runs/<timestamp>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("claims", help="rerun both tables (direct) and check Section V's claims and tolerances")
    p.add_argument("--all", action="store_true", help="list the met claims too")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_claims)

    p = sub.add_parser("latency", help="how late this host wakes the 0.4 ms loop (one probe per CPU, as "
                                       "cyclictest), and whether it holds the period")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to probe (default 10)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_latency)

    p = sub.add_parser("busload", help="worst-case bus load of one cycle, from the DBC")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", choices=("dbc", "cia402"), default="dbc",
                   help="dbc: from the DBC; cia402: the CiA 402 PDO layout (README), and the layouts that do not fit")
    p.set_defaults(func=cmd_busload)

    p = sub.add_parser("bench", help="real-time cycle vs a naive python-can+cantools loop, same run")
    add_bus_arguments(p)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--idle-poll", action="store_true", help="see demo --idle-poll")
    p.add_argument("--direct", action="store_true",
                   help="instead: the speed of direct mode (compiled vs plain-Python plant) and of both tables")
    p.add_argument("--sweep", action="store_true",
                   help="instead: sweep throughput, runs per minute with 1 and 2 workers in one run")
    p.add_argument("--runs", type=int, default=150, help="--sweep: runs per sweep (default 150)")
    p.add_argument("--profile", choices=("dbc", "cia402"), default="dbc",
                   help="cia402: the cyclic PDOs' cost per cycle, the canopen library's path against ours")
    p.set_defaults(func=cmd_bench)

    from hilservo.cli import register_all

    register_all(sub)
    for name, text in (("estop", "emergency stop: the drive disables at once"),
                       ("reset", "fault reset: FAULT -> DISABLED"), ("disable", "disable the drive")):
        p = sub.add_parser(name, help=text)
        add_bus_arguments(p)
        add_profile_arguments(p)
        p.set_defaults(func=cmd_state_command, command=name)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from hilservo.controllers.plugins import PluginError
    from hilservo.sweep.run import SweepError

    return run_main("hilservo", lambda: args.func(args), expected=(DriveFault, ChildError, PluginError, SweepError))


if __name__ == "__main__":
    sys.exit(main())
