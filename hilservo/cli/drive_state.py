"""``hilservo estop | reset | disable``: a state command to the drive from any terminal, confirmed by it."""

from __future__ import annotations

from hilservo.shared.options import (
    add_bus_arguments,
    add_profile_arguments,
    bus_spec,
    profile_of,
)


def cmd_state_command(args) -> int:
    from hilservo.shared.transport import open_bus

    profile = profile_of(args)
    bus = open_bus(bus_spec(args))
    try:
        ok = profile.state_command(bus, args.command)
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
