"""Shared command-line plumbing: bus arguments and one-line errors instead of tracebacks."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Callable

from hilservo.configcheck import ConfigError
from hilservo.protocol import ProtocolError
from hilservo.transport import BusError, BusSpec, resolve


class UsageError(Exception):
    """A command-line value is not acceptable."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus (default: socketcan vcan0 if up, else udp_multicast on ff01::4853:5256)")
    g.add_argument("--interface", "-i", help="python-can interface (socketcan, udp_multicast, virtual, ...)")
    g.add_argument("--channel", "-c", help="python-can channel (vcan0, can0, an ff01:: group, ...)")
    g.add_argument("--port", type=int, help="UDP port for udp_multicast (default 43131)")


def bus_spec(args: argparse.Namespace) -> BusSpec:
    if args.port is not None and not 1 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be in [1, 65535]")
    return resolve(args.interface, args.channel, args.port)


def run_main(prog: str, body: Callable[[], int], expected: tuple = ()) -> int:
    """Run ``body``; print known errors as one line ``prog: error: ...`` and return 2."""
    known = (BusError, ConfigError, ProtocolError, UsageError) + tuple(expected)
    try:
        return body()
    except known as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head and the like: stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
