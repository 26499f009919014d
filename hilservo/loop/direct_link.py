"""The drive model called in-process at lockstep times k*T: the link of ``hilservo direct`` and of every
sweep. The DAC values pass through the compiled DBC codec (or another profile's resolution), so direct and
bus runs apply bit-identical commands."""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping

from hilservo.loop.link import DriveFault, Link
from hilservo.shared.codes import CMD_DISABLE, CMD_ENABLE, DAC_LIMIT_V, FAULT
from hilservo.shared.protocol import Protocol


class DirectLink(Link):
    """The drive model called in-process at lockstep times k*T (no bus, no wall clock)."""

    def __init__(self, drive, protocol: Protocol, period_s: float, command_delay_s: float, quantise=None,
                 servo_loops=None, lost: Collection[int] = (), held: Collection[int] = (),
                 delays: Mapping[int, float] | None = None):
        """``quantise(ux, uy) -> (ux, uy)``: another profile's command resolution (CiA 402: 1 per mille of
        rated torque) instead of the DBC's 16-bit DAC. ``servo_loops``: the drive's own position loops
        (CiA 402 CSP, ``firmware_sim.servo_loop``): the commands are then target positions (counts from the
        start) for the next SYNC, and what comes back is the torque the drive reported at this one, as the
        device's TPDO1 does. ``lost``: the cycles whose counts never reach the controller (the drive
        latched them; the controller sends nothing and the drive holds), as a bus run records its misses.
        ``held``: the cycles whose command reaches the drive after its cycle's end (the drive holds the one
        before), as the drive's truth.csv records them (``on_time`` 0). ``delays``: per cycle, when its command
        acts after its SYNC (s), where not ``command_delay_s``: a bus run's round trips on the drive's record."""
        self.drive, self.p = drive, protocol
        self.quantise = quantise
        self.servo = servo_loops
        self.targets: list[int] | None = None
        self.origin = (0, 0)
        self.reported = (0.0, 0.0)
        self.period, self.delay = period_s, command_delay_s
        self.buf = bytearray(protocol.dac.length)
        self.k = 0
        self.lost = frozenset(lost)
        self.held = frozenset(held)
        self.delays = dict(delays or {})
        self.counters = {}
        self.before_sync: Callable[[int], None] | None = None  # called with the cycle before its SYNC (a replay)

    def start(self, timeout_s: float = 10.0) -> None:
        self.drive.on_command(CMD_ENABLE, 0.0)

    def silent_for(self) -> float:
        return 0.0

    def sync(self, counter: int, timeout_s: float | None = None):
        if self.before_sync is not None:  # a replay of what happened on the bus at this cycle (live tuning)
            self.before_sync(self.k)
        self.t = self.k * self.period
        self.k += 1
        if self.drive.state == FAULT:
            why = f" ({self.drive.plant_error})" if self.drive.plant_error else ""
            raise DriveFault(f"drive fault: {self.p.reason_name(self.drive.reason)}{why}")
        counts = self.drive.on_sync(counter, self.t)
        if self.servo is not None:
            self._servo_cycle(counter, counts)
        return None if self.k - 1 in self.lost else counts

    def _servo_cycle(self, counter: int, counts: tuple[int, int]) -> None:
        """The drive's loops at this SYNC, on the targets of the last cycle (the device's order: the torque
        it reports is the one in effect before this SYNC's command)."""
        ux, uy = self.drive.u
        self.reported = self.quantise(ux, uy) if self.quantise is not None else (ux, uy)
        if self.targets is None:
            self.origin = counts
            self.targets = list(counts)
            for loop, c in zip(self.servo, counts):
                loop.reset(c)
        u = [loop.position_step(c, t) for loop, c, t in zip(self.servo, counts, self.targets)]
        self.drive.on_dac(counter, u[0], u[1], self.t + self.delay, self.delay)

    def command(self, counter: int, ux: float, uy: float):
        if self.servo is not None:  # target positions (counts from the start) for the next SYNC
            assert self.targets is not None
            self.targets[0], self.targets[1] = self.origin[0] + int(ux), self.origin[1] + int(uy)
            return self.reported
        if not (-DAC_LIMIT_V <= ux <= DAC_LIMIT_V and -DAC_LIMIT_V <= uy <= DAC_LIMIT_V):
            self.counters["clamped_commands"] = self.counters.get("clamped_commands", 0) + 1
        if self.quantise is not None:
            qx, qy = self.quantise(ux, uy)
        else:
            _, qx, qy = self.p.dac.decode(self.p.dac.encode_into(self.buf, counter, ux, uy))
        if self.k - 1 not in self.held:
            delay = self.delays.get(self.k - 1, self.delay)
            self.drive.on_dac(counter, qx, qy, self.t + delay, delay)
        return qx, qy

    def send_state_command(self, command: int) -> None:
        self.drive.on_command(command, self.t)

    def stop(self) -> None:
        self.drive.finish(self.k * self.period)
        self.drive.on_command(CMD_DISABLE, self.k * self.period)

    def drive_report(self) -> dict:
        return dict(self.drive.counters)
