"""The seam between the cycle loop and the drive: ``Link``, which every way of reaching a drive implements
(in-process, the DBC's frames, CiA 402), as every python-can interface implements ``BusABC``.

The loop calls ``start()`` (bring the drive to enabled), then per cycle ``sync(counter, timeout_s)`` (send
SYNC, return the cycle's encoder counts or None) and ``command(counter, ux, uy)`` (send the command, return
the volts the drive will apply), ``send_command(code)`` for a state command (``hilservo.bus.codes``),
``silent_for()`` to judge a silent drive, and ``stop()``; ``counters`` and ``drive_report()`` go into the
run's summary. A link raises ``DriveFault`` when the drive reports a fault and ``LinkError`` when the bus
fails under it; both end the run with the message as its reason.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

from hilservo.rt.pacing import PAUSE_S


class DriveFault(Exception):
    """The drive reported FAULT (or stopped answering) during a run."""


class LinkError(Exception):
    """The bus failed under the link (interface down, socket error); the message is one line."""


class Link(ABC):
    """How the controller reaches the drive each cycle."""

    counters: dict[str, int]

    @abstractmethod
    def start(self) -> None:
        """Bring the drive to enabled (raise ``DriveFault`` when it cannot be)."""

    @abstractmethod
    def sync(self, counter: int, timeout_s: float | None = None) -> tuple[int, int] | None:
        """Send SYNC ``counter``; the cycle's (x, y) encoder counts, or None if they did not come in time."""

    @abstractmethod
    def command(self, counter: int, ux: float, uy: float) -> tuple[float, float]:
        """Send cycle ``counter``'s command in volts; return the volts the drive will apply."""

    @abstractmethod
    def send_command(self, command: int) -> None:
        """A state command (``hilservo.bus.codes.CMD_*``), as the profile expresses it."""

    @abstractmethod
    def stop(self) -> None:
        """Bring the drive to rest and disabled; never raises for a drive that is already gone."""

    @abstractmethod
    def silent_for(self) -> float:
        """Seconds since the last frame of any kind from the drive."""

    @abstractmethod
    def drive_report(self) -> dict:
        """What the link knows of the drive, for the summary."""


def receive_reply(recv, timeout_s: float, spin: bool, take):
    """Receive frames until ``take(msg)`` returns a value (returned), for up to ``timeout_s``; None after.
    Polling (``spin``), the wait counts this process's running time: a pause of the process between two
    polls extends it. Either way a frame that arrived by the end is still taken."""
    perf = time.perf_counter
    last = perf()
    end = last + timeout_s
    while True:
        now = perf()
        if spin and now - last > PAUSE_S:  # between two polls: this process did not run meanwhile
            end += now - last
        remaining = end - now
        last = now
        msg = recv(0.0 if spin or remaining <= 0.0 else remaining)
        if msg is None:
            if remaining > 0.0:
                continue
            return None
        value = take(msg)
        if value is not None:
            return value
