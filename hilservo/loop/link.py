"""The seam between the cycle loop and the drive: ``Link``, which every way of reaching a drive implements
(in-process, the DBC's frames, CiA 402), as every python-can interface implements ``BusABC``.

The loop calls ``start()`` (bring the drive to enabled), then per cycle ``sync(counter, timeout_s)`` (send
SYNC, return the cycle's encoder counts or None) and ``command(counter, ux, uy)`` (send the command, return
the volts the drive will apply), ``send_state_command(code)`` for a state command (``hilservo.shared.codes``),
``silent_for()`` to judge a silent drive, and ``stop()``; ``counters`` and ``drive_report()`` go into the
run's summary. A link raises ``DriveFault`` when the drive reports a fault and ``LinkError`` when the bus
fails under it; both end the run with the message as its reason. A frame with one of the link's own IDs
that it did not send (``hilservo.shared.ownframes``) raises ``ForeignFrames``, unless the bus is shared on
purpose (``foreign_policy``).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

import can

from hilservo.shared import ownframes
from hilservo.shared.codes import DAC_LIMIT_V
from hilservo.shared.ownframes import ForeignPolicy, OwnFrameGuard
from hilservo.shared.waiting import PAUSE_S


class DriveFault(Exception):
    """The drive reported FAULT (or stopped answering) during a run."""


class LinkError(Exception):
    """The bus failed under the link (interface down, socket error); the message is one line."""


class ForeignFrames(LinkError):
    """Another node sent a frame with one of this controller's own IDs."""

    def __init__(self, name: str, fid: int, data: bytes | bytearray):
        self.name, self.fid, self.data = name, fid, bytes(data)
        super().__init__(self.at_cycle(None))

    def at_cycle(self, k: int | None) -> str:
        where = "" if k is None else f" at cycle {k}"
        return (f"foreign {self.name} on the bus{where}: another node is sending this rig's IDs "
                f"(0x{self.fid:03X} #{self.data.hex()}; --shared-bus to carry on)")


class Link(ABC):
    """How the controller reaches the drive each cycle."""

    counters: dict[str, int]
    guard: OwnFrameGuard | None = None  # the bus beneath the link: its own IDs, echoes and foreign frames
    foreign_policy: ForeignPolicy = ForeignPolicy()
    suspect: list[dict]  # the drive's frames not believed (the first few): why, and the bytes

    def foreign(self, msg: can.Message, name: str, stop_request: bool = False) -> None:
        """A frame with one of this link's own IDs reached it: the guard beneath dropped the echoes, so another
        node sent it. A stop request (an e-stop from another terminal) is obeyed by the drive and counted;
        anything else ends the run unless the bus is shared on purpose."""
        if stop_request:
            self.counters["stop_requests_from_others"] = self.counters.get("stop_requests_from_others", 0) + 1
            return
        self.counters["foreign_frames"] = self.counters.get("foreign_frames", 0) + 1
        if self.foreign_policy.stop:
            raise ForeignFrames(name, msg.arbitration_id, msg.data)

    def mark_suspect(self, why: str, msg: can.Message) -> None:
        """A frame with the drive's ID that contradicts the drive's own sequence: counted and kept, not believed."""
        self.counters["suspect_drive_frames"] = self.counters.get("suspect_drive_frames", 0) + 1
        if len(self.suspect) < 10:
            self.suspect.append({"why": why, "id": f"0x{msg.arbitration_id:03X}", "data": bytes(msg.data).hex()})

    def bus_report(self) -> dict:
        """The guard's record (foreign frames with their times and bytes, echoes dropped) and the suspect frames."""
        report = self.guard.report() if self.guard is not None else {}
        report["policy"] = "stop" if self.foreign_policy.stop else "shared bus: warn"
        report["suspect_drive_frames"] = list(self.suspect)
        return report

    @abstractmethod
    def start(self, timeout_s: float = 10.0) -> None:
        """Bring the drive to enabled within ``timeout_s`` (raise ``DriveFault`` when it cannot be)."""

    @abstractmethod
    def sync(self, counter: int, timeout_s: float | None = None) -> tuple[int, int] | None:
        """Send SYNC ``counter``; the cycle's (x, y) encoder counts, or None if they did not come in time."""

    @abstractmethod
    def command(self, counter: int, ux: float, uy: float) -> tuple[float, float]:
        """Send cycle ``counter``'s command in volts; return the volts the drive will apply."""

    @abstractmethod
    def send_state_command(self, command: int) -> None:
        """A state command (``hilservo.shared.codes.CMD_*``), as the profile expresses it."""

    @abstractmethod
    def stop(self) -> None:
        """Bring the drive to rest and disabled; never raises for a drive that is already gone."""

    @abstractmethod
    def silent_for(self) -> float:
        """Seconds since the last frame of any kind from the drive."""

    @abstractmethod
    def drive_report(self) -> dict:
        """What the link knows of the drive, for the summary."""


class BusLink(Link):
    """A link over a python-can bus (``DbcLink``, ``Cia402Link``): what every such link does is written here
    once, as python-can's ``BusABC`` writes ``recv`` and lets each interface fill ``_recv_internal``. The
    guard beneath (``OwnFrameGuard``), the counters, the silence of the drive and the wrapping of bus errors
    into ``LinkError``; each link fills the hooks ``_sync`` and ``_command``."""

    COUNTERS = ("unknown_ids", "wrong_lengths", "bad_payloads", "clamped_commands", "stale_encoder",
                "encoder_timeouts", "foreign_frames", "stop_requests_from_others", "suspect_drive_frames")

    def __init__(self, bus: can.BusABC, own_ids: set[int], names: dict[int, str]):
        self.own_ids = set(own_ids)
        self.bus, self.guard = ownframes.guard(bus, self.own_ids, names)
        self.counters = dict.fromkeys(self.COUNTERS, 0)
        self.suspect = []
        self.last_drive_frame = time.perf_counter()

    def silent_for(self) -> float:
        """Seconds since the last frame of any kind from the drive."""
        return time.perf_counter() - self.last_drive_frame

    def heard(self) -> None:
        """A frame from the drive came now."""
        self.last_drive_frame = time.perf_counter()

    def sync(self, counter: int, timeout_s: float | None = None):
        """Send SYNC ``counter`` and wait for this cycle's positions up to ``timeout_s`` (default: the link's).
        Polling (``spin``), the wait counts this process's running time: a pause of the process between two
        polls extends it. Either way a frame that arrived by the end is still taken."""
        try:
            return self._sync(counter, self.enc_timeout if timeout_s is None else timeout_s)
        except (can.CanError, OSError) as exc:
            raise self._bus_error(exc) from None

    def command(self, counter: int, ux: float, uy: float) -> tuple[float, float]:
        try:
            return self._command(counter, ux, uy)
        except (can.CanError, OSError) as exc:
            raise self._bus_error(exc) from None

    def count_clamped(self, ux: float, uy: float) -> None:
        """Commands beyond the DAC's +-10 V are clamped on the way out, and counted (``clamped_commands``)."""
        if not (-DAC_LIMIT_V <= ux <= DAC_LIMIT_V and -DAC_LIMIT_V <= uy <= DAC_LIMIT_V):
            self.counters["clamped_commands"] += 1

    def _bus_error(self, exc: Exception) -> LinkError:
        return LinkError(f"bus error on {self.bus.channel_info}: {exc}")

    def drain(self) -> None:
        """Drop whatever the bus holds (the frames of the configuration, before the first cycle)."""
        while self.bus.recv(0.0) is not None:
            pass

    enc_timeout: float

    @abstractmethod
    def _sync(self, counter: int, timeout_s: float) -> tuple[int, int] | None:
        """Send SYNC ``counter``; this cycle's (x, y) counts within ``timeout_s``, or None."""

    @abstractmethod
    def _command(self, counter: int, ux: float, uy: float) -> tuple[float, float]:
        """Send cycle ``counter``'s command; what the drive will apply."""


REPLY_SLICE_S = 0.05  # a blocking wait's longest single sleep: a pause within it is seen and not counted


def receive_reply(recv, timeout_s: float, spin: bool, take, perf=time.perf_counter):
    """Receive frames until ``take(msg)`` returns a value (returned), for up to ``timeout_s``; None after.
    The wait counts this process's running time: a pause of the process (the host or a VM standing still)
    extends it, seen polling (``spin``) as a gap between two polls, blocking as a ``recv`` that returned
    over ``PAUSE_S`` later than it was asked to, in slices of ``REPLY_SLICE_S``. Either way a frame that
    arrived by the end is still taken."""
    last = perf()
    end = last + timeout_s
    asked = 0.0
    while True:
        now = perf()
        if now - last > asked + PAUSE_S:  # since the last poll or sleep: this process did not run meanwhile
            end += now - last - asked
        remaining = end - now
        last = now
        asked = 0.0 if spin or remaining <= 0.0 else min(remaining, REPLY_SLICE_S)
        msg = recv(asked)
        if msg is None:
            if remaining > 0.0:
                continue
            return None
        value = take(msg)
        if value is not None:
            return value
