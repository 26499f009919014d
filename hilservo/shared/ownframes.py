"""Frames with a node's own transmit IDs that it did not send: another node is on the bus as this one.

CAN has no sender address, so a node knows a masquerade only by its own IDs (automotive intrusion
detection does the same): every ID this node transmits is its own, and a frame with one that it did not
send is foreign. ``OwnFrameGuard`` wraps the bus innermost (beneath fault injection, so it knows what really
went out): on a bus that loops a node's frames back to it (python-can's ``udp_multicast``), it remembers
each frame it sent and drops the echo that matches, oldest first, so the node above never sees its own
frames (as on SocketCAN); any other frame with an own ID is passed up and recorded (``foreign``, ``events``).
What to do about it is the node's policy (``ForeignPolicy``): end the run safely, or count and carry on for
a bus shared on purpose. Remote requests (RTR) carry no data and are never foreign.

The per-frame cost is a dict and a set lookup; the echo memory of an ID is allocated with its first frame.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import can

# own frames awaiting their echo, per ID: after a pause a node answers the backlog of SYNCs in its socket
# before it reads the first echo, which queued behind them (1024: a pause of 0.4 s at 0.4 ms); matching
# takes the oldest first, so the depth costs nothing a frame
DEPTH = 1024
EVENTS_KEPT = 20


@dataclass(frozen=True)
class ForeignPolicy:
    """What a node does when it sees a foreign frame with one of its own IDs: ``stop`` (the default: the run
    ends, the drive faults, with a reason that says so) or not (a bus shared on purpose: counted, logged)."""

    stop: bool = True

    @classmethod
    def shared(cls, shared_bus: bool) -> ForeignPolicy:
        return cls(stop=not shared_bus)


def bus_echoes(bus) -> bool:
    """Whether ``bus`` hands a node its own frames back: python-can's udp_multicast always does; SocketCAN
    and the virtual bus only with ``receive_own_messages``."""
    inner = getattr(bus, "bus", bus)  # a wrapper's bus (fault injection)
    if type(inner).__name__ == "UdpMulticastBus":
        return True
    return bool(getattr(inner, "receive_own_messages", False))


class _Ring:
    """Frames of one ID sent and not yet echoed: a fixed ring of byte buffers."""

    __slots__ = ("count", "data", "head")

    def __init__(self) -> None:
        self.data = [bytearray(8) for _ in range(DEPTH)]  # assigned in place: the same length reallocates nothing
        self.head = 0  # the oldest
        self.count = 0

    def push(self, payload) -> None:
        if self.count == DEPTH:  # an echo never came (lost): forget the oldest
            self.head = (self.head + 1) % DEPTH
            self.count -= 1
        self.data[(self.head + self.count) % DEPTH][:] = payload
        self.count += 1

    def take(self, payload) -> bool:
        """Remove the oldest pending frame equal to ``payload`` (and the older ones, whose echoes were lost)."""
        for j in range(self.count):
            i = (self.head + j) % DEPTH
            if self.data[i] == payload:
                self.head = (i + 1) % DEPTH
                self.count -= j + 1
                return True
        return False


class OwnFrameGuard:
    """A python-can bus that drops this node's own echoes and records foreign frames with its IDs."""

    def __init__(self, bus: can.BusABC, own_ids: Iterable[int], names: dict[int, str] | None = None,
                 echoes: bool | None = None):
        self.bus = bus
        self.echoes = bus_echoes(bus) if echoes is None else echoes
        self.names = dict(names or {})
        self._rings: dict[int, _Ring] = {}
        self.own_ids: frozenset[int] = frozenset()
        self.set_own_ids(own_ids)
        self.foreign = 0
        self.echoes_dropped = 0
        self.by_id: dict[int, int] = {}
        self.events: list[dict] = []  # the first EVENTS_KEPT foreign frames: time, ID, bytes
        self.t0 = time.perf_counter()

    def set_own_ids(self, ids: Iterable[int]) -> None:
        """The IDs this node transmits (a CANopen node's change when its PDOs are remapped)."""
        self.own_ids = frozenset(ids)

    def name(self, fid: int) -> str:
        return self.names.get(fid, f"0x{fid:03X}")

    # -- the bus ------------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if timeout is None:
            self.bus.send(msg)
        else:
            self.bus.send(msg, timeout)
        if self.echoes and not msg.is_extended_id:
            ring = self._rings.get(msg.arbitration_id)
            if ring is None:  # the first frame with this ID (a node sends a few IDs: no allocation after)
                ring = self._rings[msg.arbitration_id] = _Ring()
            ring.push(msg.data)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame that is not this node's echo (within ``timeout``, as python-can's recv)."""
        end = None if not timeout else time.perf_counter() + timeout  # polling (0): no clock to read
        while True:
            msg = self.bus.recv(timeout)
            if msg is None or not self.is_echo(msg):
                return msg
            if end is not None:
                timeout = max(end - time.perf_counter(), 0.0)

    def is_echo(self, msg: can.Message) -> bool:
        """True for the echo of a frame this node sent; a foreign frame with one of its IDs is recorded;
        False for both and for any other frame."""
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        ring = self._rings.get(fid)
        if ring is not None and ring.count and ring.take(msg.data):
            self.echoes_dropped += 1
            return True
        if fid not in self.own_ids:
            return False
        self.foreign += 1
        self.by_id[fid] = self.by_id.get(fid, 0) + 1
        if len(self.events) < EVENTS_KEPT:
            self.events.append({"t_s": round(time.perf_counter() - self.t0, 6), "id": f"0x{fid:03X}",
                                "name": self.name(fid), "data": bytes(msg.data).hex()})
        return False

    def is_foreign(self, msg: can.Message) -> bool:
        """Whether ``msg`` (passed up by ``recv``) has one of this node's IDs: it was not an echo, so it is."""
        return msg.arbitration_id in self.own_ids and not (msg.is_extended_id or msg.is_remote_frame
                                                          or msg.is_error_frame)

    def report(self) -> dict:
        return {"foreign_frames": self.foreign, "echoes_dropped": self.echoes_dropped, "bus_echoes": self.echoes,
                "foreign_by_id": {self.name(k): v for k, v in sorted(self.by_id.items())},
                "foreign_first": self.events}

    def shutdown(self) -> None:
        self.bus.shutdown()

    def __getattr__(self, name):
        return getattr(self.bus, name)


def guard(bus, own_ids: Iterable[int], names: dict[int, str] | None = None) -> tuple:
    """``(bus, guard)``: ``bus`` with an ``OwnFrameGuard`` for ``own_ids`` beneath any fault injection (which
    must sit above it: a frame it duplicates is two frames on the bus, both echoed); a guard already there
    takes the IDs."""
    if isinstance(bus, OwnFrameGuard):
        bus.set_own_ids(set(bus.own_ids) | set(own_ids))
        bus.names.update(names or {})
        return bus, bus
    if getattr(type(bus), "injects_faults", False):  # hilservo.bus.faultbus
        bus.bus, g = guard(bus.bus, own_ids, names)
        return bus, g
    g = OwnFrameGuard(bus, own_ids, names)
    return g, g
