"""``hilservo tune --set N --controller arc|dob|pd``: the paper's gain tuning as a search."""

from __future__ import annotations

import json


def cmd_tune(args) -> int:
    from hilservo.sweep.tune import format_tune, tune

    if args.machine:
        from hilservo.cli.rig_options import machine_config
        from hilservo.ident.design import describe
        from hilservo.rig.experiment import ControllerConfig

        d = describe(machine_config(args.machine, ControllerConfig(name=args.controller)))
        print(json.dumps(d, indent=2) if args.json else
              f"{args.controller} designed from {args.machine}: " + ", ".join(f"{k} {v}" for k, v in d.items())
              + f"\nrun it: hilservo run --controller {args.controller} --machine {args.machine}")
        return 0
    r = tune(args.set, args.controller, args.max_chatter, args.step)
    print(json.dumps(r, indent=2) if args.json else format_tune(r))
    return 0


def register(sub) -> None:
    p = sub.add_parser("tune", help="the paper's tuning as a search: the largest K (arc) or wn (pd), the smallest "
                                    "tau (dob), that stays stable within a chatter limit")
    p.add_argument("--set", type=int, default=2, choices=range(1, 9), metavar="N", help="the paper's set (default 2)")
    p.add_argument("--controller", required=True, choices=("arc", "dob", "pd"))
    p.add_argument("--max-chatter", type=float, default=None, metavar="C",
                   help="the c_u limit on both axes (default: the paper's c_u of the set and controller + 30 %%)")
    p.add_argument("--step", type=float, default=2 ** 0.5, help="factor per step (default sqrt 2)")
    p.add_argument("--machine", metavar="TOML",
                   help="no search: the law designed from an identified machine (hilservo identify), as Section V "
                        "designs it from J_id and B_id (hilservo/ident/design.py)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_tune)
