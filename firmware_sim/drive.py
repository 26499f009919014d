"""The drive: two amplifier+axis channels, encoder quantisation, a state machine and a watchdog.

Pure and transport-free: the node (``firmware_sim.node``) or a direct runner calls ``on_sync``,
``on_dac``, ``on_command`` and ``poll`` with times in seconds since the first SYNC (the scenario's t = 0).

Cycle semantics (the DBC's): at SYNC k both encoders are latched; the DAC_COMMAND with counter k is applied
when received (``apply = "on_receipt"``; in lockstep at SYNC time + ``lockstep_command_delay_s``) or at
SYNC k+1 (``apply = "next_sync"``). A command whose counter is not the latest SYNC's, or a second command
for the same cycle, is never applied. A cycle that closes without its command is a deadline miss.

Hold, then coast: a command is held through at most ``hold_periods`` missed cycles (its expiry is a
switching time of the integration, so a pause of the drive's own process cannot stretch it); then both
outputs are zero and the table coasts, until a new command or the watchdog's fault.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from firmware_sim.plant import AxisPlant
from firmware_sim.scenario import Scenario
from hilservo.shared.codes import (
    BAD_COMMAND,
    CMD_DISABLE,
    CMD_ENABLE,
    CMD_ESTOP,
    CMD_FAULT_RESET,
    CMD_FOLLOWING_ERROR,
    DISABLED,
    ENABLED,
    ESTOP,
    FAULT,
    FOLLOWING_ERROR,
    NONE,
    PLANT_MODEL,
    TRAVEL_LIMIT,
    WATCHDOG,
)

# What on_dac says about a command.
APPLIED, STALE, NOT_ENABLED, REJECTED, CONTESTED = "applied", "stale", "not_enabled", "rejected", "contested"
DISOWNED_KEPT = 10_000  # the cycles a shared bus made the drive revert, kept for the run's record

AMPLIFIER_LIMIT_V = 10.0
SLOT_TOLERANCE = 8  # periods: how far a SYNC's slot may be from the wall clock's count after a long pause

RowSink = Callable[[int, int, float, float, float, int, int, float, float, int, float, int, int, float], None]
"""sink(cycle, session, t_s, x_m, y_m, x_count, y_count, x_u_v, y_u_v, state, rtt_us, on_time, sync_counter,
sync_arrival_s): ``t_s`` is the sampling instant (plant time), ``sync_arrival_s`` when the SYNC arrived
(wall time since the first SYNC arrived; NaN where no bus is involved)."""


class Drive:
    def __init__(self, scenario: Scenario, row_sink: RowSink | None = None, counter_modulo: int = 256):
        self.sc = scenario
        self.fmu = None
        if scenario.plant is None:
            self.axes: list = [AxisPlant(p, x0) for p, x0 in zip(scenario.axes, scenario.initial_position_m)]
        else:
            from firmware_sim.fmu import FmuTable

            self.fmu = FmuTable(scenario.plant, scenario.period_s)
            self.axes = self.fmu.axes  # x, y, then any more the FMU maps (they get no command here)
            self._fmu_in = [0.0] * len(self.axes)
            self._fmu_force = [0.0] * len(self.axes)
        self.plant_error = ""  # why the FMU failed (then the drive faulted with PLANT_MODEL)
        self.resolution = scenario.encoder_resolution_m
        self.period = scenario.period_s
        self.counter_modulo = counter_modulo
        self.row_sink = row_sink
        self.state, self.reason = DISABLED, NONE
        self.t = 0.0
        self.u = [0.0, 0.0]
        self._events = list(scenario.events)  # not started yet, by start time
        self._active: list = []  # force events acting now
        self._max_substep = min((a.max_substep_s for a in scenario.axes), default=scenario.max_substep_s)
        self._pending: tuple[float, float, float] | None = None  # (t_apply, ux, uy)
        self._hold_s = (1 + scenario.hold_periods) * scenario.period_s  # a command's life: its period + hold
        self.hold_until = math.inf  # when the output in effect expires (then: zero, the table coasts)
        self._pending_at_sync: tuple[float, float] | None = None
        self.cycles = 0  # SYNCs received
        self.session = 0  # incremented by every ENABLE
        self._cycle_open = False
        self.sync_counter = -1
        self.sync_t = 0.0
        self._commanded = False
        self._commanded_values = (0.0, 0.0)
        self._contested = False  # two different commands for this SYNC: one is not the controller's
        self._u_at_open = (0.0, 0.0, math.inf)  # the output in effect as the open cycle began, its expiry
        self.disowned_cycles: list[int] = []  # the cycles whose output reverted (truth's ``cycle``), the first few
        self._closed: tuple[int, tuple[float, float] | None, tuple] = (-1, None, self._u_at_open)
        self._refused_late = False
        self._rtt_us = math.nan
        self._latched = (0, 0)
        self._served_late = False
        self._missing_in_row = 0
        self.last_command_t = 0.0
        self.counters = {"deadline_misses": 0, "stale_commands": 0, "contested_commands": 0,
                         "contested_after_sync": 0,
                         "commands_while_not_enabled": 0, "bad_commands": 0, "served_late": 0, "stale_syncs": 0,
                         "late_commands": 0, "coasts": 0}
        self.state_changed = False  # set on every transition; the node clears it after telling the bus
        self.fault_t = math.nan  # when the first fault of this run happened (plant time, s)
        self.fault_after_command_s = math.nan  # ... and how long after the last command

    # -- state machine -------------------------------------------------------------------------------
    def on_command(self, command: int, t: float) -> None:
        if command == CMD_ESTOP:
            self.fault(ESTOP, t)
        elif command == CMD_FOLLOWING_ERROR:
            self.fault(FOLLOWING_ERROR, t)
        elif command == CMD_ENABLE and self.state == DISABLED:
            self.finish(t)
            self.session += 1
            for key in self.counters:
                self.counters[key] = 0
            self._set_state(ENABLED, NONE)
            self.sync_counter = -1  # a new session: its SYNC counter starts afresh
            self._closed = (-1, None, self._u_at_open)
            self.last_command_t = t
            self._missing_in_row = 0
        elif command == CMD_DISABLE and self.state == ENABLED:
            self.finish(t)
            self._zero_outputs()
            self._set_state(DISABLED, NONE)
        elif command == CMD_FAULT_RESET and self.state == FAULT:
            self._set_state(DISABLED, NONE)

    def fault(self, reason: int, t: float | None = None) -> None:
        """Zero both amplifier commands and enter FAULT (a repeated fault keeps the first reason). With the
        time ``t`` of the fault, the table first moves to ``t`` under what it had (a held command, its
        expiry, coasting), and the open cycle closes there, so its truth row shows the zeroed output."""
        if t is not None and self.state == ENABLED:
            self.advance_to(t)
        self._zero_outputs()
        if self.state != FAULT:
            self._set_state(FAULT, reason)
            self.fault_t = self.t if t is None else t
            self.fault_after_command_s = self.fault_t - self.last_command_t
        if t is not None:
            self.finish(t)

    def _set_state(self, state: int, reason: int) -> None:
        self.state, self.reason = state, reason
        self.state_changed = True

    def _zero_outputs(self) -> None:
        self.u[0] = self.u[1] = 0.0
        self._pending = self._pending_at_sync = None
        self.hold_until = math.inf

    @property
    def awaiting_command(self) -> bool:
        """A cycle is open and its DAC_COMMAND has not arrived yet."""
        return self._cycle_open and not self._commanded

    # -- cycle ---------------------------------------------------------------------------------------
    def accepts_sync(self, counter: int, slots_elapsed: float | None = None) -> bool:
        """While enabled, a SYNC must be newer than the latest (counter ahead by 1 to half the modulo): a
        duplicated or reordered (older) SYNC is refused and counted, so it neither re-latches nor opens a
        cycle. Skipped slots (the controller's overruns) are jumps ahead and accepted.

        ``slots_elapsed``: the periods since the latest SYNC by the wall clock (strict real time). A pause
        of more than half the modulo's periods (52 ms) skips so many slots that the counter alone reads
        older; it is the newer one where it agrees with the time passed (within ``SLOT_TOLERANCE``)."""
        if self.state != ENABLED or self.sync_counter < 0:
            return True
        m = self.counter_modulo
        ahead = (counter - self.sync_counter) % m
        if 1 <= ahead <= m // 2:
            return True
        if slots_elapsed is not None and slots_elapsed > m // 2 - SLOT_TOLERANCE:
            off = (ahead - round(slots_elapsed)) % m
            if min(off, m - off) <= SLOT_TOLERANCE:
                return True
        self.counters["stale_syncs"] += 1
        return False

    def repeats_commanded_cycle(self, counter: int) -> bool:
        """SYNC ``counter`` is the open cycle's own, and that cycle has taken its command: the controller sends
        each SYNC once, before its command (a copy of it on the bus comes at once), so this one, or the one
        that opened the cycle, was another node's."""
        return self.state == ENABLED and self._cycle_open and counter == self.sync_counter and self._commanded

    def disown_open_cycle(self, t: float) -> None:
        """The open cycle was opened, or commanded, by another node: from ``t`` the output reverts to what
        held before it, and the cycle takes no command (a bus shared on purpose; otherwise the drive faults)."""
        self.advance_to(max(t, self.t))
        if len(self.disowned_cycles) < DISOWNED_KEPT:
            self.disowned_cycles.append(self.cycles - 1)
        self.u[0], self.u[1], self.hold_until = self._u_at_open
        self._pending = self._pending_at_sync = None
        self._contested, self._commanded = True, False

    def on_sync(self, counter: int, t: float, served_late: bool = False,
                arrival_t: float = math.nan) -> tuple[int, int]:
        """Close the previous cycle, advance the table to ``t``, latch and return both encoder counts.

        ``served_late``: the node handles this SYNC long after it arrived (the drive itself was stalled),
        so its ENCODER reply goes out late and a missing command is not the controller's fault: the cycle
        still counts as a deadline miss, but the watchdog does not hold it against the controller.
        """
        self.finish(t)
        self.advance_to(t)
        if self._pending_at_sync is not None:
            self.u[0], self.u[1] = self._pending_at_sync
            self._pending_at_sync = None
            self.hold_until = t + self._hold_s
        x, y = self.axes[0].x, self.axes[1].x
        counts = (math.floor(x / self.resolution[0] + 1e-9), math.floor(y / self.resolution[1] + 1e-9))
        if self.state == ENABLED:
            (x_lo, x_hi), (y_lo, y_hi) = self.sc.travel_m
            if not (x_lo <= x <= x_hi and y_lo <= y <= y_hi):
                self.fault(TRAVEL_LIMIT)  # soft travel limit: outputs zeroed from this SYNC on
        self._latched = counts
        # the cycle this SYNC closed: its counter, the command it applied (None: none) and what held before it
        self._closed = (self.sync_counter, self._commanded_values if self._commanded else None, self._u_at_open)
        self._u_at_open = (self.u[0], self.u[1], self.hold_until)
        self.sync_counter = counter
        self.sync_t = t
        self._commanded = False
        self._contested = False
        self._refused_late = False
        self._rtt_us = math.nan
        self._served_late = served_late
        if served_late:
            self.last_command_t = max(self.last_command_t, t)
        self._cycle_open = True
        self.cycles += 1
        self._row = (t, x, y, arrival_t)
        return counts

    def on_dac(self, counter: int, ux: float, uy: float, t_apply: float, rtt_s: float) -> str:
        """A DAC_COMMAND for cycle ``counter``; ``t_apply`` is when it takes effect (receipt time in real
        time, SYNC time + command delay in lockstep); ``rtt_s`` is SYNC received -> this received.
        A second, different command for the same SYNC means another node is commanding too: neither acts
        (the one accepted is still pending until the cycle closes), the previous output holds, CONTESTED.
        So does a command for the cycle the latest SYNC closed that is not the one that cycle applied: the
        controller sends its SYNC only after its command, so that SYNC, or one of the two commands, was
        another node's (a second master's SYNC closing a cycle it had commanded itself). The output reverts
        to what held before that cycle, and the cycle now open takes no command."""
        closed_counter, closed_values, before = self._closed
        if (closed_values is not None and counter == closed_counter and counter != self.sync_counter
                and self._cycle_open and (ux, uy) != closed_values):
            self._u_at_open = before
            self.disown_open_cycle(t_apply)
            self._closed = (-1, None, before)
            self.counters["contested_commands"] += 1
            self.counters["contested_after_sync"] += 1
            return CONTESTED
        pending = self._pending is not None or self._pending_at_sync is not None
        if (self._commanded and pending and self._cycle_open and counter == self.sync_counter
                and (ux, uy) != self._commanded_values):
            self._contested, self._commanded = True, False
            self._pending = self._pending_at_sync = None
            self.counters["contested_commands"] += 1
            return CONTESTED
        if (not self._cycle_open or counter != self.sync_counter or self._commanded or self._refused_late
                or self._contested):
            self.counters["stale_commands"] += 1
            return STALE
        if self.state != ENABLED:
            self.counters["commands_while_not_enabled"] += 1
            return NOT_ENABLED
        if not (math.isfinite(ux) and math.isfinite(uy)):
            self.counters["bad_commands"] += 1
            self.fault(BAD_COMMAND)
            return REJECTED
        self._commanded_values = (ux, uy)
        ux = min(max(ux, -AMPLIFIER_LIMIT_V), AMPLIFIER_LIMIT_V)
        uy = min(max(uy, -AMPLIFIER_LIMIT_V), AMPLIFIER_LIMIT_V)
        self._commanded = True
        self._rtt_us = rtt_s * 1e6
        self.last_command_t = t_apply
        self._missing_in_row = 0
        if self.sc.apply == "on_receipt":
            self._pending = (max(t_apply, self.t), ux, uy)
        else:
            self._pending_at_sync = (ux, uy)
        return APPLIED

    def refuse_late(self, counter: int) -> bool:
        """The node's clock says this cycle's command came after the cycle's end: a miss (the previous
        output holds), and any copy of it after this one is stale. False if it is no such command."""
        if self.state != ENABLED or not self.awaiting_command or counter != self.sync_counter or self._refused_late:
            return False
        self._refused_late = True
        self.counters["late_commands"] += 1
        return True

    def poll(self, t: float) -> None:
        """Wall-clock watchdog (real time): no command for ``watchdog_periods`` periods while enabled. It
        fires at that instant, also when the drive's own process looks only later (it was paused)."""
        limit = self.sc.watchdog_periods * self.period
        if self.state == ENABLED and t - self.last_command_t > limit:
            self.fault(WATCHDOG, min(t, self.last_command_t + limit))

    def finish(self, t: float) -> None:
        """Close the open cycle, if any (at the next SYNC, at DISABLE or at stop): it gets its truth row."""
        if self._cycle_open:
            self._cycle_open = False
            self._close_cycle(max(t, self.t))

    def _close_cycle(self, t_next: float) -> None:
        if self._pending is not None and self._pending[0] > t_next:  # accepted on time: it acts by the close
            self._pending = (t_next, self._pending[1], self._pending[2])
        on_time = 1 if self._commanded else 0
        if not self._commanded and self.state == ENABLED:
            self.counters["deadline_misses"] += 1
            if self._served_late:
                self.counters["served_late"] += 1
            else:
                self._missing_in_row += 1
                if self._missing_in_row >= self.sc.watchdog_periods:
                    self.fault(WATCHDOG)
        self.advance_to(t_next)
        if self.row_sink is not None:
            t, x, y, arrival = self._row
            self.row_sink(self.cycles - 1, self.session, t, x, y, self._latched[0], self._latched[1],
                          self.u[0], self.u[1], self.state, self._rtt_us, on_time, self.sync_counter, arrival)

    # -- physics -------------------------------------------------------------------------------------
    def advance_to(self, t_end: float) -> None:
        """Integrate both axes to ``t_end``, switching commands and scenario events at their exact times.

        Constant forces are held exactly between switching times; a cutting force's ripple is sampled at
        the middle of substeps no longer than the plant's ``max_substep_s``.
        """
        while True:
            self._fire_due()
            if self.t >= t_end:
                return
            t_next = t_end
            if self._pending is not None and self._pending[0] < t_next:
                t_next = self._pending[0]
            if self.hold_until < t_next:
                t_next = self.hold_until
            if self._events and self._events[0].at_s < t_next:
                t_next = self._events[0].at_s
            rippled = False
            for ev in self._active:
                if ev.until_s < t_next:
                    t_next = ev.until_s
                rippled = rippled or ev.varying
            if rippled and t_next - self.t > self._max_substep:
                t_next = self.t + self._max_substep
            t_mid = 0.5 * (self.t + t_next)
            dt = t_next - self.t
            fx, fy = self.forces(t_mid)
            ux, uy = self.amplifier_inputs()
            if self.fmu is None:
                self.axes[0].advance(dt, ux, fx)
                self.axes[1].advance(dt, uy, fy)
            else:
                self._fmu_in[0], self._fmu_in[1], self._fmu_force[0], self._fmu_force[1] = ux, uy, fx, fy
                self.fmu.advance(dt, self._fmu_in, self._fmu_force)
                if self.fmu.failed and not self.plant_error:
                    self.plant_error = self.fmu.failed
                    self.t = t_next
                    self.fault(PLANT_MODEL)
                    continue
            self.t = t_next

    def amplifier_inputs(self) -> tuple[float, float]:
        """What the amplifiers are given: the commands, plus any ``amplifier_input`` signal acting now
        (Set 3's "simulated electrical signal"), limited together to the amplifier's +-10 V."""
        ux, uy = self.u
        for ev in self._active:
            if ev.kind == "amplifier_input":
                if ev.axis == 0:
                    ux = min(max(ux + ev.value, -AMPLIFIER_LIMIT_V), AMPLIFIER_LIMIT_V)
                else:
                    uy = min(max(uy + ev.value, -AMPLIFIER_LIMIT_V), AMPLIFIER_LIMIT_V)
        return ux, uy

    def forces(self, t: float) -> tuple[float, float]:
        """The external forces (disturbances, cutting, milling) on X and Y at ``t``, in volts."""
        fx = fy = 0.0
        for ev in self._active:
            if ev.kind == "amplifier_input":
                continue
            if ev.milling is not None:
                nx, ny = ev.milling.on_table(t, self.axes[0].table_v, self.axes[1].table_v)
                kf = self.sc.force_constant_n_per_v
                fx += nx / kf[0]
                fy += ny / kf[1]
            elif ev.axis == 0:
                fx += ev.force(t)
            else:
                fy += ev.force(t)
        return fx, fy

    def force(self, axis: int, t: float) -> float:
        """The external force on ``axis`` (0 X, 1 Y) at ``t``, in volts."""
        return self.forces(t)[axis]

    def _fire_due(self) -> None:
        if self._pending is not None and self._pending[0] <= self.t:
            t_eff, self.u[0], self.u[1] = self._pending
            self._pending = None
            self.hold_until = t_eff + self._hold_s
        elif self.hold_until <= self.t:  # held through hold_periods missed cycles: coast
            self.u[0] = self.u[1] = 0.0
            self.hold_until = math.inf
            self.counters["coasts"] += 1
        if self._active:
            self._active = [ev for ev in self._active if ev.until_s > self.t]
        while self._events and self._events[0].at_s <= self.t:
            ev = self._events.pop(0)
            if ev.kind == "load":
                self.axes[ev.axis].inertia = ev.value
            elif ev.until_s > self.t:
                self._active.append(ev)
