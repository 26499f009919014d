"""``hilservo bus``: the rig's bus, and the lines that make any python-can or canopen program join it with no
arguments (``can.Bus()``, ``canopen.Network().connect()``, ``python -m can.logger``): python-can's
environment configuration for a shell, and the same as a section of ``~/.canrc`` (or ``~/can.conf``;
``can.ini`` on Windows)."""

from __future__ import annotations

import json
import shlex

from hilservo.shared.options import add_bus_arguments, bus_spec


def config_lines(interface: str, channel: str, options: dict) -> list[str]:
    """The shell lines and the configuration-file section for this bus (python-can's names)."""
    env = [f"CAN_INTERFACE={interface}", f"CAN_CHANNEL={channel}"]
    if options:
        env.append(f"CAN_CONFIG={shlex.quote(json.dumps(options, sort_keys=True))}")
    return ["# a shell (python-can's environment configuration):", "export " + " ".join(env), "",
            "# or a section of ~/.canrc (or ~/can.conf; can.ini on Windows):", "[default]", f"interface = {interface}",
            f"channel = {channel}", *(f"{k} = {v}" for k, v in sorted(options.items()))]


def cmd_bus(args) -> int:
    spec = bus_spec(args)
    print(f"# the rig's bus: {spec.describe()}")
    print("\n".join(config_lines(spec.interface, spec.channel, spec.options)))
    return 0


def register(sub) -> None:
    p = sub.add_parser("bus", help="the rig's bus, and the lines that make any python-can program join it")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_bus)
