"""Shared command-line plumbing: bus arguments and one-line errors instead of tracebacks."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

from hilservo.shared.pacing import Pacing, pacing_or_none
from hilservo.shared.process_exit import finish
from hilservo.shared.profiles import PROFILES, Profile
from hilservo.shared.protocol import ProtocolError
from hilservo.shared.schema import ConfigError
from hilservo.shared.transport import BusError, BusSpec, resolve


class UsageError(Exception):
    """A command-line value is not acceptable."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus (default: socketcan vcan0 if up, else hilservo_udp on ff01::4853:5256)")
    g.add_argument("--interface", "-i", help="python-can interface (socketcan, hilservo_udp, udp_multicast, ...)")
    g.add_argument("--channel", "-c", help="python-can channel (vcan0, can0, an ff01:: group, ...)")
    g.add_argument("--port", type=int, help="UDP port for hilservo_udp and udp_multicast (default 43131)")
    g.add_argument("--shared-bus", action="store_true",
                   help="a bus shared on purpose: a frame with one of this node's own IDs that it did not send is "
                        "counted and logged, not the end of the run (default: it ends the run, the drive faults)")


CLOCK_HELP = ("realtime: strict wall clock, for a real-time host; paced: SYNC on wall-clock deadlines, the table "
              "one period per SYNC, so a pause of the host costs at most a missed cycle; lockstep: one period per "
              "SYNC as fast as the round trip allows")


def add_clock_argument(parser: argparse.ArgumentParser, default: str | None, words: tuple[str, ...] = (),
                       help: str = CLOCK_HELP) -> None:
    """``--clock`` (``--mode`` as before, on both processes): a ``Pacing``, or one of ``words`` (``direct``,
    ``auto``) where the command has them; read back with ``clock_of`` or ``clock_or_none``."""
    parser.add_argument("--clock", "--mode", dest="clock", choices=(*words, *(p.value for p in Pacing)),
                        default=default, help=help)


def clock_of(args: argparse.Namespace) -> Pacing:
    """``--clock`` as a ``Pacing``."""
    return Pacing.parse(args.clock)


def clock_or_none(args: argparse.Namespace, none_word: str) -> Pacing | None:
    """``--clock`` as a ``Pacing``, or None where it is ``none_word`` (``direct``, ``auto``)."""
    return pacing_or_none(args.clock, none_word)


def add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("protocol profile (README: CiA 402)")
    g.add_argument("--profile", choices=tuple(PROFILES), default="dbc",
                   help="dbc (default): the frames of dbc/hilservo.dbc; cia402: a CANopen CiA 402 drive in cyclic "
                        "synchronous torque (the emulator with the same profile, or an off-the-shelf servo drive)")
    g.add_argument("--node-id", type=int, default=1, help="cia402: the drive's CANopen node ID (default 1)")
    g.add_argument("--nodes", metavar="X,Y",
                   help="cia402: one single-axis node per axis, x on the first ID, y on the second "
                        "(dbc/hilservo_cia402_axis.eds), instead of the dual-axis node --node-id; firmware-sim "
                        "also takes one ID alone (x; y unpowered)")
    g.add_argument("--torque-scale-v", type=float, default=10.0,
                   help="cia402: amplifier volts at 1000 per mille of rated torque (default 10)")
    g.add_argument("--bitrate", type=int, default=1_000_000,
                   help="the bus's bit rate, for the check that the profile's frames fit the period "
                        "(default 1 Mbit/s; the UDP bus has none, so the check is the real bus's)")


def profile_of(args: argparse.Namespace) -> Profile:
    if not 1 <= args.node_id <= 127:
        raise UsageError(f"--node-id {args.node_id}: must be in [1, 127]")
    if not 0.1 <= args.torque_scale_v <= 65.0:
        raise UsageError(f"--torque-scale-v {args.torque_scale_v:g}: must be in [0.1, 65]")
    try:
        return Profile.parse(args.profile, args.node_id, args.torque_scale_v, nodes_of(args))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def nodes_of(args: argparse.Namespace) -> tuple[int, ...]:
    """``--nodes X,Y`` (or one ID, x alone: firmware-sim's single-axis node): distinct node IDs (for a profile
    with per-axis nodes), or () without it."""
    nodes = _nodes(args.nodes) if getattr(args, "nodes", None) else ()
    if nodes and not PROFILES[args.profile].per_axis_nodes:
        raise UsageError(f"--nodes: the {args.profile} profile has no per-axis nodes")
    return nodes


def _nodes(text: str) -> tuple[int, ...]:
    try:
        nodes = tuple(int(n) for n in text.split(","))
    except ValueError:
        raise UsageError(f"--nodes {text}: node IDs, x then y, as 1,2") from None
    if not 1 <= len(nodes) <= 2 or len(set(nodes)) != len(nodes) or not all(1 <= n <= 127 for n in nodes):
        raise UsageError(f"--nodes {text}: one or two distinct node IDs in [1, 127], x then y, as 1,2")
    return nodes


def bus_spec(args: argparse.Namespace) -> BusSpec:
    if args.port is not None and not 1 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be in [1, 65535]")
    return resolve(args.interface, args.channel, args.port)


def run_main(prog: str, body: Callable[[], int], expected: tuple = ()) -> int:
    """Run ``body``; print known errors as one line ``prog: error: ...`` and return 2. ``expected``: more
    error classes, or ``"module:Class"`` names of classes in modules that ``body`` may never import (a
    class whose module did not load cannot have been raised), so that naming them costs no import. A
    process that loaded a library whose exit code must not run (``process_exit.skip_native_exit``) ends
    here, with the code."""
    return finish(_run(prog, body, expected))


def _known(expected: tuple) -> tuple[type, ...]:
    known: list[type] = [BusError, ConfigError, ProtocolError, UsageError]
    for item in expected:
        if isinstance(item, str):
            module, name = item.split(":")
            loaded = sys.modules.get(module)
            if loaded is not None:
                known.append(getattr(loaded, name))
        else:
            known.append(item)
    return tuple(known)


def _run(prog: str, body: Callable[[], int], expected: tuple) -> int:
    try:
        return body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head and the like: stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as exc:
        if not isinstance(exc, _known(expected)):
            raise
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
