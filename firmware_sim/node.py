"""The drive on the bus: frames in, ``Drive`` calls, frames out; heartbeat, watchdog, counters.

What plant time a frame acts at is the node's clock's (``firmware_sim.clocks``, one per ``Pacing``).
Frames with unknown IDs, wrong lengths, extended IDs or RTR/error flags are counted and ignored. The bus
is wrapped in an ``OwnFrameGuard`` (``hilservo.shared.ownframes``): our own frames echoed back (udp_multicast
loops them back) never reach ``handle``; a frame with one of our IDs that we did not send is another node
speaking as this drive, and faults it (FOREIGN_FRAME, with its EMERGENCY) unless the bus is shared on
purpose (``foreign_policy``). Nothing a frame carries can raise out of the loop.
"""

from __future__ import annotations

import errno
import heapq
import math
import time

import can

from firmware_sim.clocks import CLOCKS
from firmware_sim.drive import Drive
from firmware_sim.stamps import TIGHT_S, StampClock
from firmware_sim.syncclock import SyncClock, SyncFloor
from firmware_sim.truth import delay_in_ns
from hilservo.shared import ownframes
from hilservo.shared.codes import ENABLED, FAULT, FOREIGN_FRAME, INTERNAL, WATCHDOG
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import Protocol
from hilservo.shared.waiting import PauseMeter

HEARTBEAT_S = 0.1
STALL_S = 0.0003
BUSY_HOUSEKEEPING_S = 0.01
DRAIN_FRAMES = 1024  # on a stop: at most this many frames already queued are still handled
SEND_ERRORS_TO_GIVE_UP = 20  # sends failing in a row: the bus is gone, not congested
BUS_GONE_ERRNOS = (errno.ENETDOWN, errno.ENODEV, errno.ENXIO)  # at once (a full queue, ENOBUFS, is not)


class StallRecord:
    """The loop's stalls: how many, and the ``keep`` longest (a soak of hours must not grow a list)."""

    def __init__(self, keep: int = 5):
        self.count, self.keep = 0, keep
        self._worst: list[tuple] = []  # a heap of (gap_us, its number, entry): entries never compared

    def add(self, entry: tuple) -> None:
        self.count += 1
        item = (entry[1], self.count, entry)
        if len(self._worst) < self.keep:
            heapq.heappush(self._worst, item)
        elif item[0] > self._worst[0][0]:
            heapq.heapreplace(self._worst, item)

    def worst(self) -> list[tuple]:
        """(t_s, gap_us, frame id or None, recv timeout us), the longest first."""
        return [entry for _, _, entry in sorted(self._worst, key=lambda item: -item[0])]

    def __len__(self) -> int:
        return self.count


class DriveNode:
    def __init__(self, bus: can.BusABC, protocol: Protocol, drive: Drive, pacing: Pacing):
        self.p, self.drive = protocol, drive
        self.own_ids = {protocol.encoder.frame_id, protocol.drive_state.frame_id, protocol.emergency.frame_id}
        self.sync_id = protocol.sync.frame_id
        names = {m.frame_id: m.name for m in protocol.messages.values()}
        self.bus, self.guard = ownframes.guard(bus, self.own_ids, names)
        self.foreign_policy = ownframes.ForeignPolicy()
        self.period = drive.period
        self.pacing = pacing
        self.clock = CLOCKS[pacing](self)
        self.sync_clock = SyncClock(drive.period, drive.counter_modulo)
        self.sync_floor = SyncFloor(drive.period, drive.counter_modulo)  # a second master's SYNC comes too soon
        self.pauses = PauseMeter()  # intervals in which this process did not run
        self.running_at_sync = 0.0  # the running clock at the latest SYNC (paced watchdog)
        self.service_excess = 0.0  # paced: how much later than SERVICE_BUDGET_S the latest SYNC was served
        self.now = time.perf_counter  # the clock of the receive times handed to handle()
        self.arrival_exact = True  # the frame being handled carries its receive time (else: when it was read)
        self.master_lost = False  # set by the parent-death signal: the controller process is gone
        self.watchdog_silence_s = math.nan  # paced: the running time without SYNC when the watchdog tripped
        self.enc_msg = can.Message(arbitration_id=protocol.encoder.frame_id, is_extended_id=False,
                                   data=bytearray(protocol.encoder.length))
        self.state_msg = can.Message(arbitration_id=protocol.drive_state.frame_id, is_extended_id=False,
                                     data=bytearray(protocol.drive_state.length))
        self.emcy_msg = can.Message(arbitration_id=protocol.emergency.frame_id, is_extended_id=False,
                                    data=bytearray(protocol.emergency.length))
        self.handlers = {
            protocol.sync.frame_id: (protocol.sync.length, self._on_sync),
            protocol.dac.frame_id: (protocol.dac.length, self._on_dac),
            protocol.control_command.frame_id: (protocol.control_command.length, self._on_command),
        }
        self.bus_error: str | None = None
        self._send_errors_in_row = 0
        self.counters = {"frames": 0, "unknown_ids": 0, "wrong_lengths": 0, "foreign_frames": 0, "send_errors": 0,
                         "second_master_syncs": 0, "replies_withheld": 0}
        self.t0: float | None = None  # wall time of the first SYNC (its sample): the scenario's t = 0
        self.t0_arrival: float | None = None  # wall time at which the first SYNC arrived
        self.sync_wall = 0.0
        self.last_sync_wall = 0.0
        self.rtt_window_max = math.nan
        self.next_heartbeat = 0.0
        self.running = True
        self.after_reply = None  # called after each ENCODER reply (the truth writer's deferred rows)
        self.on_idle = None  # called from housekeeping (the truth writer's periodic flush)
        self.on_state_change = None  # called after a transition went out (firmware-sim: a fault's truth flush)
        self.wake_at = math.inf  # a profile's housekeeping due before the next heartbeat (CiA 402: a statusword)
        # (t_s, gap_us, frame id or None if idle, recv timeout us): iterations that came later than the wait
        # they asked for (the recv timeout) by more than STALL_S, gap_us being that excess
        self.stalls = StallRecord()
        self.plant_over_budget = 0  # SYNCs whose plant step took more than half the period
        self.plant_longest_s = 0.0

    @staticmethod
    def sync_modulo(protocol: Protocol) -> int:
        """The modulo of the SYNC counter this node's drive counts slots by."""
        return protocol.counter_modulo

    def profile_report(self) -> dict:
        """The profile's own part of firmware-sim's final report."""
        return {}

    # -- time ----------------------------------------------------------------------------------------
    def plant_time(self, wall: float) -> float:
        return 0.0 if self.t0 is None else wall - self.t0

    def frame_time(self, wall: float) -> float:
        """The plant time at which a frame received at ``wall`` acts (CONTROL_COMMAND, a lost master)."""
        return self.clock.frame_time(wall)

    def sync_silence(self, wall: float) -> float:
        """Seconds of this process's running time since the latest SYNC (or command)."""
        return self.pauses.running(wall) - self.running_at_sync

    def lose_master(self) -> None:
        """The controller process is gone (its parent-death signal): fault at once if enabled, then stop."""
        self.master_lost = True

    # -- handlers ------------------------------------------------------------------------------------
    # -- the profile's frames (the DBC's here; firmware_sim.cia402_node overrides these) ----------------
    def _sync_counter(self, data) -> int | None:
        return self.p.sync.decode(data)[0]

    def _reply_positions(self, counter: int, cx: int, cy: int) -> None:
        self.p.encoder.encode_into(self.enc_msg.data, counter, cx, cy)
        self._send(self.enc_msg)

    def _command_values(self, data) -> tuple[int, float, float]:
        return self.p.dac.decode(data)

    def _send_emergency(self) -> None:
        d = self.drive
        self.p.emergency.encode_into(self.emcy_msg.data, d.reason, d.state, max(d.sync_counter, 0))
        self._send(self.emcy_msg)

    def _on_sync(self, data, wall: float) -> None:
        counter = self._sync_counter(data)
        if counter is None:
            return
        d = self.drive
        if d.state == ENABLED:  # whatever this SYNC says, it came at a time the drive can judge its master by
            self.clock.before_sync(wall)
            if d.state != ENABLED:  # the master was lost before this SYNC came
                return
        if not d.accepts_sync(counter, self.clock.slots_since(wall)):
            if d.repeats_commanded_cycle(counter):
                self.second_master(wall, disown=True)
            return
        if self.clock.sync_schedule and d.state == ENABLED:  # judged only on a frame's own receive time
            if self.arrival_exact and self.sync_floor.too_soon(counter, wall):
                self.second_master(wall)
                return
            self.sync_floor.add(counter, wall)
        if self.t0_arrival is None:
            self.t0_arrival = wall
        t, served_late = self.clock.sync_time(counter, wall)
        began = self.now()
        cx, cy = d.on_sync(counter, t, served_late, wall - self.t0_arrival)
        served = self.now()
        spent = served - began  # the plant's step to this SYNC: an FMU's may cost more than the period
        if spent > self.period / 2:
            self.plant_over_budget += 1
        if spent > self.plant_longest_s:
            self.plant_longest_s = spent
        if self.clock.answers(wall, served):
            self._reply_positions(counter, cx, cy)
        else:
            self.counters["replies_withheld"] += 1
        self.sync_wall = self.last_sync_wall = wall
        # paced: the part of this node's own delay in serving the SYNC that no drive would have; a command
        # is not held late for it (the controller's latency starts when the drive answered, less the budget)
        self.service_excess = self.clock.service_excess(wall)
        self.running_at_sync = self.pauses.running(wall)
        if self.after_reply is not None:
            self.after_reply()

    def _on_dac(self, data, wall: float) -> None:
        counter, ux, uy = self._command_values(data)
        d = self.drive
        rtt = delay_in_ns(wall - self.sync_wall - self.service_excess)  # as truth.csv records it
        t_apply = self.clock.command_time(counter, wall, rtt)
        if t_apply is None:  # after its cycle: a miss, the previous command holds
            return
        result = d.on_dac(counter, ux, uy, t_apply, rtt)
        if result == "applied" and not rtt <= self.rtt_window_max:
            self.rtt_window_max = rtt
        elif result == "contested" and self.foreign_policy.stop:  # another node commands this drive too
            d.fault(FOREIGN_FRAME, self.frame_time(wall))

    def _on_command(self, data, wall: float) -> None:
        (command,) = self.p.control_command.decode(data)
        was_enabled = self.drive.state == ENABLED
        self.drive.on_command(command, self.frame_time(wall))
        if self.drive.state == ENABLED and not was_enabled:
            self.sync_clock.reset()  # a new session: the master's SYNC schedule starts afresh
            self.sync_floor.reset()
        self.last_sync_wall = wall
        self.running_at_sync = self.pauses.running(wall)

    # -- loop ----------------------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
            self._send_errors_in_row = 0
        except (can.CanError, OSError) as exc:
            self.counters["send_errors"] += 1
            self._send_errors_in_row += 1
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            if code in BUS_GONE_ERRNOS or self._send_errors_in_row >= SEND_ERRORS_TO_GIVE_UP:
                self._lose_bus(exc)

    def _lose_bus(self, exc: Exception) -> None:
        """The bus is gone (interface down, device removed): zero the outputs, fault, stop serving."""
        if self.bus_error is None:
            self.bus_error = f"bus error on {getattr(self.bus, 'channel_info', '?')}: {exc}"
            self.drive.fault(INTERNAL)
        self.running = False

    def heartbeat(self) -> None:
        d = self.drive
        rtt = 1020.0 if math.isnan(self.rtt_window_max) else min(self.rtt_window_max * 1e6, 1020.0)
        self.p.drive_state.encode_into(self.state_msg.data, d.state, d.reason,
                                       d.counters["deadline_misses"] & 0xFFFF, rtt)
        self._send(self.state_msg)
        self.rtt_window_max = math.nan

    def housekeeping(self, wall: float, idle: bool = True) -> None:
        """Heartbeat, state-change frames, the truth flush and (only when no frame is queued: a backlog
        means the controller is alive and this node was slow) the watchdogs."""
        if self.on_idle is not None:
            self.on_idle()
        d = self.drive
        if d.state == ENABLED and idle:
            self.clock.watchdog(wall)
        if d.state_changed:
            d.state_changed = False
            if d.state == FAULT:
                self._send_emergency()
            self.heartbeat()
            self.next_heartbeat = wall + HEARTBEAT_S
            if self.on_state_change is not None:  # the truth row of a fault reaches the file now
                self.on_state_change()
        elif wall >= self.next_heartbeat:
            self.heartbeat()
            self.next_heartbeat = wall + HEARTBEAT_S

    def foreign(self, msg: can.Message, wall: float) -> None:
        """A frame with one of this drive's IDs that it did not send (the guard dropped its echoes)."""
        self.counters["foreign_frames"] += 1
        if self.foreign_policy.stop:
            self.fault_foreign(msg.arbitration_id, wall)

    def second_master(self, wall: float, disown: bool = False) -> None:
        """A SYNC that the master would not send (sooner than its schedule allows, or again after its cycle's
        command): another node is a master too. Counted and not served; the drive faults as for a foreign
        frame, or on a bus shared on purpose (``disown``: the open cycle was the other master's) the output
        reverts to what held before the open cycle."""
        self.counters["second_master_syncs"] += 1
        if self.foreign_policy.stop:
            self.fault_foreign(self.sync_id, wall, every_axis=True)
        elif disown:
            self.drive.disown_open_cycle(self.frame_time(wall))

    def fault_foreign(self, fid: int, wall: float, every_axis: bool = False) -> None:
        """Fault for a foreign frame with ID ``fid`` (``every_axis``: not one axis's ID, the whole drive's)."""
        d = self.drive
        d.fault(FOREIGN_FRAME, self.frame_time(wall) if d.state == ENABLED else None)

    def handle(self, msg: can.Message, wall: float) -> None:
        self.counters["frames"] += 1
        if self.guard.is_foreign(msg):
            self.foreign(msg, wall)
            return
        entry = self.handlers.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.counters["unknown_ids"] += 1
            return
        length, handler = entry
        if msg.dlc != length or len(msg.data) != length:
            self.counters["wrong_lengths"] += 1
            return
        handler(msg.data, wall)

    def serve(self, until: float = math.inf, spin_s: float = 0.00015) -> None:
        """Serve the bus until ``stop()`` (or a signal handler clears ``running``) or wall time ``until``.

        In real time, while enabled, the node blocks until ``spin_s`` before the next expected SYNC and
        polls from then on (``spin_s = inf``: polls all the time; 0: always blocks): on a virtual machine
        a blocked process takes tens of microseconds, sometimes milliseconds, to wake, and polling takes
        that out of the round trip.
        """
        recv, perf = self.bus.recv, time.perf_counter
        stamps = StampClock(perf)
        poll_s = self.period / 2
        spin = spin_s > 0 and self.clock.polls
        last = handled = busy_housekeeping = perf()
        stalls = self.stalls
        pauses = self.pauses
        last_id, last_timeout = None, 0.0  # what the previous iteration did, for the stall report
        while self.running:
            wall = perf()
            d = self.drive
            if d.state == ENABLED:
                pauses.gap(0.0, wall - handled)  # handling the previous frame (the wait is judged below)
                late = wall - last - last_timeout
                if late > STALL_S:
                    stalls.add((round(wall - (self.t0 or wall), 4), round(late * 1e6), last_id,
                                   round(last_timeout * 1e6)))
            last = wall
            if self.master_lost:
                if d.state == ENABLED:
                    d.fault(WATCHDOG, self.frame_time(wall))
                self.housekeeping(wall, idle=False)
                break
            if wall >= until:
                break
            if d.state == ENABLED:
                timeout = poll_s
                if spin:
                    wake = self.sync_wall + self.period - spin_s
                    timeout = 0.0 if wall >= wake or d.awaiting_command else min(wake - wall, poll_s)
            else:
                timeout = min(HEARTBEAT_S, max(min(self.next_heartbeat, self.wake_at) - wall, 0))
            try:
                msg = recv(timeout)
            except (can.CanError, OSError) as exc:
                self._lose_bus(exc)
                break
            now = handled = perf()
            if d.state == ENABLED:  # a pause inside the wait counts before the watchdog reads the clock
                pauses.gap(timeout, now - wall)
            if msg is not None:
                # When the frame reached this node: its receive timestamp on this clock (``StampClock``), else
                # now (a frame without a believable stamp)
                arrival = stamps.arrival(msg.timestamp)
                self.arrival_exact = -TIGHT_S <= now - arrival < 0.5
                self.handle(msg, min(arrival, now) if self.arrival_exact else now)
                last_id, last_timeout = msg.arbitration_id, timeout
                if d.state_changed:  # a fault or a transition goes out at once (EMCY, DRIVE_STATE)
                    self.housekeeping(now, idle=False)
                elif now >= busy_housekeeping:  # a busy bus must not starve heartbeats and flushes
                    busy_housekeeping = now + BUSY_HOUSEKEEPING_S
                    self.housekeeping(now, idle=False)
                continue  # drain queued frames before judging the watchdog
            self.clock.idle(wall)
            self.housekeeping(now)
            last_id, last_timeout = None, timeout
        if not self.running and not self.bus_error:  # asked to stop: take what had reached it first
            self._drain(recv, perf)
        self.drive.finish(self.clock.end_time(perf()))

    def _drain(self, recv, perf) -> None:
        """The frames already in the socket when a stop was asked for, handled (the master's last word, a
        DISABLE or an NMT command sent just before its process stopped this one, is not lost)."""
        for _ in range(DRAIN_FRAMES):
            try:
                msg = recv(0.0)
            except (can.CanError, OSError):
                return
            if msg is None:
                return
            self.handle(msg, perf())
            if self.drive.state_changed:
                self.housekeeping(perf(), idle=False)

    def stop(self) -> None:
        self.running = False
