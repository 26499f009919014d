"""``hilservo experiment --set N --controller NAME``: one of the paper's experiments."""

from __future__ import annotations

from hilservo.analysis import summary
from hilservo.analysis.timing import exit_code
from hilservo.cli.rig_options import (
    out_dir,
    params_of,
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
from hilservo.shared.pacing import DIRECT


def cmd_experiment(args) -> int:
    from hilservo.paper.tables import run_experiment
    from hilservo.rig.experiment import (
        build_controller,
        builtin_experiment,
        load_experiment,
    )

    exp = load_experiment(args.file) if args.file else builtin_experiment(args.set)
    if args.controller in ("pd", "dob", "arc") and args.controller not in exp.controllers:
        print(f"hilservo experiment: note: the paper ran set {exp.set} with {', '.join(exp.controllers)} only")
    params = params_of(args)
    traj = trajectory_of(args) if args.path else None
    build_controller(exp.controller_config(args.controller, params), traj or exp.trajectory())  # fail early
    out = out_dir(args)
    pacing = clock_or_none(args, DIRECT)
    spec = bus_spec(args) if pacing is not None else None
    print(f"hilservo experiment: {exp.title}, {args.controller}, clock {args.clock}; results in {out}/", flush=True)
    s = run_experiment(exp, args.controller, pacing, out, spec, params, traj, profile=profile_of(args))
    print(summary.format_summary(s))
    print(f"wrote {out}/summary.json, signals.csv" + (", errors.png" if (out / "errors.png").exists() else ""))
    return exit_code(s)


def register(sub) -> None:
    p = sub.add_parser("experiment", help="one of the paper's experiments (Sets 1-8) with one controller")
    add_bus_arguments(p)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--set", type=int, choices=range(1, 9), metavar="N", help="the paper's set, 1-8")
    which.add_argument("--file", help="an experiment TOML (hilservo-experiment/1) of your own")
    p.add_argument("--controller", required=True, metavar="NAME",
                   help="pd, dob, arc, or a plug-in (as for demo)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter for the controller, over the file's [controller.params] (repeatable)")
    add_clock_argument(p, DIRECT, (DIRECT,), "direct (default: in-process, no bus), or firmware-sim over the bus: "
                       + CLOCK_HELP)
    p.add_argument("--path", help="a part program (G-code) or a CSV path instead of the file's trajectory")
    p.add_argument("--out", help="results folder (default runs/<timestamp>)")
    add_profile_arguments(p)
    p.set_defaults(func=cmd_experiment)
