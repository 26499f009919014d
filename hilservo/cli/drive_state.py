"""``hilservo estop | reset | disable``: a state command to the drive from any terminal, confirmed by it."""

from __future__ import annotations

from hilservo.bus.protocol import default_protocol
from hilservo.cli.args import (
    add_bus_arguments,
    add_profile_arguments,
    bus_spec,
    profile_of,
)


def cmd_state_command(args) -> int:
    from hilservo.bus.transport import open_bus
    from hilservo.loop.links import (
        DISABLE,
        ESTOP,
        FAULT_RESET,
        STATE_DISABLED,
        STATE_FAULT,
        BusLink,
    )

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


def register(sub) -> None:
    for name, text in (("estop", "emergency stop: the drive disables at once"),
                       ("reset", "fault reset: FAULT -> DISABLED"), ("disable", "disable the drive")):
        p = sub.add_parser(name, help=text)
        add_bus_arguments(p)
        add_profile_arguments(p)
        p.set_defaults(func=cmd_state_command, command=name)
