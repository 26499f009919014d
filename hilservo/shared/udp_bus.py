"""``hilservo_udp``: python-can's ``udp_multicast`` on the wire, SocketCAN's semantics in the process.

python-can's ``udp_multicast`` hands every bus object its own frames back (multicast loops back to the
sending socket too). A SocketCAN socket does not (``CAN_RAW_RECV_OWN_MSGS`` is off), and CAN tools are
written for that: the ``canopen`` library's ``BaseNode402``, for one, reads its own RPDO back as the drive's
and never reaches OPERATION ENABLED. This bus sends from a socket of its own, on an ephemeral port, so that
a datagram's source port tells its own frames from every other sender's, exactly, with nothing added to the
datagram: a ``udp_multicast`` bus and a ``hilservo_udp`` bus on one group and port hear each other.

- frames a bus object sends never come back to it; every other bus object on the machine receives them;
- ``receive_own_messages=True`` gives them back, marked ``is_rx = False``, as SocketCAN does;
- classic and FD frames (``fd=False``: classic only, as ``udp_multicast``), filters as python-can has them;
  a frame SocketCAN would refuse (over 8 data bytes classic or 64 FD, an ID beyond 11 or 29 bits) is refused;
- only interface-local IPv6 groups (``ff01::/16``: scope 1), which the kernel never lets leave the machine;
- a receive buffer of 8 MiB (``receive_buffer_bytes``), so that a tool that falls behind for a while loses
  nothing.

Registered as python-can's interface ``hilservo_udp`` (the ``can.interface`` entry point), so
``can.Bus(interface="hilservo_udp", channel="ff01::4853:5256", port=43131)``, ``can.ini`` and
``CAN_INTERFACE`` name it as any other.
"""

from __future__ import annotations

import errno
import ipaddress
import socket
import struct
import time
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from hilservo.shared.transport import set_receive_buffer

DEFAULT_GROUP = "ff01::4853:5256"
DEFAULT_PORT = 43131
# 40 times the kernel's usual default (208 KiB): a logger or viewer that falls behind the rig's 7500 frames a
# second for a while catches up instead of losing frames (python-can's tools set no buffer of their own)
RECEIVE_BUFFER_BYTES = 8 << 20


def interface_local(group: str) -> bool:
    """True for an IPv6 multicast group of interface-local scope (ff01::/16, ff11::/16, ...)."""
    try:
        addr = ipaddress.ip_address(group)
    except ValueError:
        return False
    return addr.version == 6 and addr.is_multicast and (addr.packed[1] & 0x0F) == 1


class HilservoUdpBus(UdpMulticastBus):
    """A CAN bus between the processes of this machine over an interface-local IPv6 multicast group, that
    does not echo a bus object's own frames (module docstring)."""

    def __init__(self, channel: str = DEFAULT_GROUP, port: int = DEFAULT_PORT, hop_limit: int = 1,
                 receive_own_messages: bool = False, fd: bool = True, receive_buffer_bytes: int = RECEIVE_BUFFER_BYTES,
                 **kwargs: Any) -> None:
        """``receive_buffer_bytes``: how far a reader may fall behind before the kernel drops frames (asked
        for with SO_RCVBUFFORCE where the process may, else up to the kernel's rmem_max)."""
        if not interface_local(str(channel)):
            raise can.CanInitializationError(
                f"hilservo_udp: channel {channel!r} is not an interface-local IPv6 multicast group (ff01::/16); "
                f"a group of wider scope would put the bus on the network. Use e.g. {DEFAULT_GROUP}")
        if not 0 < int(port) < 65536:
            raise can.CanInitializationError(f"hilservo_udp: port {port} is not in 1-65535")
        try:
            super().__init__(channel, int(port), hop_limit, False, fd, **kwargs)
        except can.CanInitializationError as exc:
            self._is_shutdown = True  # nothing was opened: no "not properly shut down" warning later
            cause = exc.__cause__
            if isinstance(cause, OSError) and cause.errno == errno.EADDRINUSE:
                raise can.CanInitializationError(
                    f"hilservo_udp: port {port} is held by a program that does not share it (not a CAN bus on "
                    f"this group); choose another port") from cause
            raise can.CanInitializationError(f"hilservo_udp: {exc}" + (f" ({cause})" if cause else "")) from exc
        self.receive_own_messages = receive_own_messages
        self._destination = (str(channel), int(port))
        self._sender = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        try:
            self._sender.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, struct.pack("@i", hop_limit))
            self._sender.bind(("::", 0))  # an ephemeral port no other socket on the machine holds
        except OSError as exc:
            self._sender.close()
            super().shutdown()
            raise can.CanInitializationError(f"hilservo_udp: cannot open the sending socket: {exc}") from exc
        self._own_port = self._sender.getsockname()[1]
        set_receive_buffer(self, int(receive_buffer_bytes))
        self._send_timeout: float | None = None
        self.channel_info = f"hilservo_udp {channel} port {port}"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:  # past the deadline, one more look without waiting: a frame queued behind our own is taken
            result = self._multicast.recv(remaining)
            if not result:
                return None, False
            data, sender, stamp = result
            own = sender[1] == self._own_port
            if not own or self.receive_own_messages:
                try:
                    msg = unpack_message(data, replace={"timestamp": stamp}, check=True)
                except Exception as exc:  # not a frame: the one-line error python-can gives
                    raise can.CanOperationError(f"could not unpack received message: {exc}") from exc
                if not msg.is_fd or self._can_protocol is can.CanProtocol.CAN_FD:  # FD on a classic bus: dropped
                    msg.is_rx = not own
                    return msg, False
            if end is not None:
                remaining = max(0.0, end - time.monotonic())

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and self._can_protocol is not can.CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        limit = 64 if msg.is_fd else 8
        if len(msg.data) > limit or not 0 <= msg.arbitration_id < (1 << 29 if msg.is_extended_id else 1 << 11):
            # what SocketCAN refuses (EINVAL), refused here too: no receiver could take it for a frame
            what = f"{len(msg.data)} data bytes" if len(msg.data) > limit else f"ID 0x{msg.arbitration_id:X}"
            raise can.CanOperationError(f"hilservo_udp: a {'CAN FD' if msg.is_fd else 'classic CAN'} frame cannot "
                                        f"carry {what}")
        if timeout != self._send_timeout:
            self._send_timeout = timeout
            self._sender.settimeout(timeout)
        data = pack_message(msg)
        try:
            if self._sender.sendto(data, self._destination) < len(data):
                raise can.CanTimeoutError()
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as exc:
            raise can.CanOperationError(f"failed to send via socket: {exc}") from exc

    def shutdown(self) -> None:
        super().shutdown()
        self._sender.close()

    @staticmethod
    def _detect_available_configs() -> list:
        return [{"interface": "hilservo_udp", "channel": DEFAULT_GROUP, "port": DEFAULT_PORT}]
