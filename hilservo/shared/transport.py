"""The CAN layer: which bus to use, and opening it with a one-line error when that fails.

Choice, in order: ``--interface/--channel`` on the command line; python-can's own configuration
(``can.ini`` / ``~/.canrc`` / ``CAN_INTERFACE`` and ``CAN_CHANNEL``); otherwise ``socketcan`` on ``vcan0``
when that interface exists and is up; otherwise ``hilservo_udp`` (``hilservo.shared.udp_bus``: python-can's
``udp_multicast`` on the wire, without the echo of a process's own frames, as SocketCAN) on the
interface-local IPv6 group ``ff01::4853:5256`` ("HSRV"), which the kernel never lets leave this machine.
python-can's ``udp_multicast`` itself works on the same group and port, and hears the same frames.

A UDP channel outside the interface-local scope (ff01::/16, ff11::/16, ...: scope nibble 1) is refused:
python-can's default groups (site-local ff15:..., administrative 239.x) would put the bus on the network.
"""

from __future__ import annotations

import ipaddress
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

import can

LOCAL_GROUP = "ff01::4853:5256"
LOCAL_PORT = 43131
UDP_INTERFACES = ("hilservo_udp", "udp_multicast")  # one wire format: both hear each other on a group and port
VCAN = "vcan0"
IFF_UP = 0x1


class BusError(Exception):
    """The bus cannot be chosen, opened or used; the message is one line for the user."""


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str
    options: dict = field(default_factory=dict)
    source: str = ""

    def describe(self) -> str:
        opts = "".join(f" {k}={v}" for k, v in sorted(self.options.items()))
        return f"{self.interface} {self.channel}{opts} ({self.source})"

    def cli_args(self) -> list[str]:
        """Arguments that make a child process (firmware-sim, the recorder) open the same bus."""
        args = ["--interface", self.interface, "--channel", self.channel]
        if "port" in self.options:
            args += ["--port", str(self.options["port"])]
        return args


def interface_is_up(name: str) -> bool:
    """True if the network interface exists, is administratively up and an AF_CAN socket can bind."""
    flags = Path(f"/sys/class/net/{name}/flags")
    try:
        if not int(flags.read_text(), 16) & IFF_UP:
            return False
    except (OSError, ValueError):
        return False
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((name,))
    except OSError:
        return False
    return True


def check_stays_local(spec: BusSpec) -> None:
    if spec.interface not in UDP_INTERFACES:
        return
    try:
        addr = ipaddress.ip_address(spec.channel)
    except ValueError:
        raise BusError(f"{spec.interface} channel {spec.channel!r} is not an IP address; "
                       f"use an interface-local IPv6 group such as {LOCAL_GROUP}") from None
    if addr.version != 6 or not addr.is_multicast or (addr.packed[1] & 0x0F) != 1:
        raise BusError(f"{spec.interface} channel {spec.channel} would leave this machine; "
                       f"only interface-local IPv6 groups (ff01::/16) are allowed, e.g. {LOCAL_GROUP}")


def _configured() -> dict | None:
    """python-can's own configuration (files and environment), or None if it names no interface."""
    try:
        cfg = can.util.load_config()
    except can.CanInterfaceNotImplementedError as exc:
        if '"None"' in str(exc):
            return None
        raise BusError(f"python-can configuration: {exc}") from None
    return cfg if cfg.get("interface") else None


def resolve(interface: str | None = None, channel: str | None = None, port: int | None = None) -> BusSpec:
    """Decide which bus to use (see the module docstring for the order)."""
    options = {}
    if interface:
        source = "command line"
    else:
        cfg = _configured()
        if cfg is not None:
            interface = cfg["interface"]
            channel = channel or cfg.get("channel")
            source = "python-can configuration"
        elif interface_is_up(VCAN):
            interface, channel, source = "socketcan", channel or VCAN, f"auto: {VCAN} is up"
        else:
            interface, source = "hilservo_udp", f"auto: no {VCAN} on this machine"
    if interface in UDP_INTERFACES:
        channel = channel or LOCAL_GROUP
        options["port"] = port or LOCAL_PORT
    elif interface == "socketcan":
        channel = channel or VCAN
    elif interface == "virtual":
        channel = channel or "hilservo"
    if interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise BusError(f"unknown interface {interface!r} (python-can knows {known})")
    if not channel:
        raise BusError(f"interface {interface} needs --channel")
    spec = BusSpec(interface, str(channel), options, source)
    check_stays_local(spec)
    return spec


def open_bus(spec: BusSpec, **extra) -> can.BusABC:
    """Open the bus, or raise ``BusError`` with one line saying why not."""
    check_stays_local(spec)
    kwargs = dict(spec.options)
    if spec.interface in UDP_INTERFACES:
        kwargs.setdefault("fd", False)
    kwargs.update(extra)
    try:
        return can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = ""
        if spec.interface == "socketcan":
            hint = f" (is {spec.channel} there and up? see tools/setup-vcan)"
        raise BusError(f"cannot open {spec.interface} channel {spec.channel}: {exc}{hint}") from None


def set_receive_buffer(bus, size: int) -> int | None:
    """Give the bus's socket a large receive buffer, so that a recorder that falls behind for a while (a
    slow machine, a VM) catches up instead of the kernel dropping frames. Returns the size in effect."""
    try:
        sock = socket.socket(fileno=os.dup(bus.fileno()))
    except (AttributeError, NotImplementedError, OSError, ValueError):
        return None
    with sock:
        for option in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, option, size)
                break
            except OSError:
                continue
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def kernel_drops(bus) -> int | None:
    """Datagrams the kernel dropped on the bus's UDP socket (its receive buffer was full): the ``drops``
    column of /proc/net/udp6 (or udp) on the socket's inode; None for a socket the kernel does not list."""
    try:
        inode = os.fstat(bus.fileno()).st_ino
    except (AttributeError, NotImplementedError, OSError, ValueError):
        return None
    for table in ("/proc/net/udp6", "/proc/net/udp"):
        try:
            with open(table) as fh:
                next(fh)
                for line in fh:
                    fields = line.split()
                    if len(fields) >= 13 and fields[9] == str(inode):
                        return int(fields[-1])
        except (OSError, StopIteration, ValueError):
            continue
    return None
