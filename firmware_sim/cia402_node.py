"""The emulated drive as CANopen CiA 402 devices (``firmware-sim --profile cia402 [--node-id N | --nodes 1,2]``).

One dual-axis node (the default; axis 2's objects at +0x800) or one single-axis node per listed ID (x on the
first, y on the second; one ID alone: x alone, y unpowered), each a ``firmware_sim.cia402_device.Cia402Device``
with its own NMT state, SDO server, PDOs, EMCY, heartbeat and 402 state machines. This host runs what they
share: the ``DriveNode`` clocks, watchdogs and hold-then-coast rule of the DBC profile, and one table.

Each axis has its own power stage: it drives while its state machine is in Operation enabled, with the
command of its mode (CST: the target torque; CSP and CSV: the drive's own loops, ``firmware_sim.servo_loop``).
A cycle's command goes to the table when every enabled axis gave one; an axis that gave none by the next
SYNC holds its output (``hold_periods``, then zero), and its node faults it after the watchdog's periods.

Nothing a master sends can end the process: a frame that would raise is counted (``handler_errors``) with
its first error kept for the report.
"""

from __future__ import annotations

import math

import can
import canopen

from firmware_sim.cia402_device import AxisChannel, Cia402Device
from firmware_sim.node import DriveNode
from firmware_sim.truth import delay_in_ns
from hilservo.shared.cia402 import objects as o
from hilservo.shared.codes import CMD_DISABLE, CMD_ENABLE, CMD_FAULT_RESET, DISABLED, ENABLED, FAULT
from hilservo.shared.pacing import Pacing


class Cia402Node(DriveNode):
    def __init__(self, bus: can.BusABC, protocol, drive, clock: Pacing, node_id: int = o.DEFAULT_NODE_ID,
                 volts_at_rated: float = o.DEFAULT_VOLTS_AT_RATED, nodes: tuple[int, ...] | None = None):
        super().__init__(bus, protocol, drive, clock)
        if drive.counter_modulo != o.SYNC_OVERFLOW:
            raise ValueError(f"the drive's counter must run modulo {o.SYNC_OVERFLOW} (0x1019)")
        self.volts_at_rated = volts_at_rated
        self.network = canopen.Network(self.bus)  # no notifier: handle() hands it the SDO frames
        self.counters.update({"handler_errors": 0, "pdos_outside_operational": 0})
        self.first_error: str | None = None
        self.handlers = {}
        self.own_ids = set()
        self.sync_id = o.SYNC_ID
        if nodes:
            if not 1 <= len(nodes) <= 2 or len(set(nodes)) != len(nodes) or not all(1 <= n <= 127 for n in nodes):
                raise ValueError(f"--nodes {','.join(map(str, nodes))}: one or two distinct node IDs in 1-127, one "
                                 "a table axis (x first, then y); an axis without a node stays unpowered")
            self.devices = [Cia402Device(self, n, [axis]) for axis, n in enumerate(nodes)]
        else:
            self.devices = [Cia402Device(self, node_id, [0, 1])]
        self.by_id = {dev.node_id: dev for dev in self.devices}
        self._accepting: list[Cia402Device] = []
        self._faulting = False
        self.frame_wall = 0.0  # when the frame being handled was received
        self._at_sync: list[tuple[AxisChannel, float]] = []  # commands of this SYNC from the drive's loops
        self._refresh_ids()

    @property
    def channels(self) -> list[AxisChannel]:
        return [ch for dev in self.devices for ch in dev.channels]

    @property
    def enabled(self) -> bool:
        return self.drive.state == ENABLED

    @staticmethod
    def sync_modulo(protocol) -> int:
        return o.SYNC_OVERFLOW

    def profile_report(self) -> dict:
        report: dict = {"cia402": [dev.report() for dev in self.devices]}
        if self.first_error:
            report["first_handler_error"] = self.first_error
        return report

    def send(self, msg: can.Message) -> None:
        self._send(msg)

    def _refresh_ids(self) -> None:
        self.own_ids = set().union(*(dev.tx_ids for dev in self.devices))
        self.guard.set_own_ids(self.own_ids)

    def fault_foreign(self, fid: int, wall: float, every_axis: bool = False) -> None:
        """The device whose ID another node used faults its axes: EMCY 0x8150 (CiA 301: CAN-ID collision);
        ``every_axis`` (a second master's SYNC): every device does."""
        for dev in self.devices:
            if every_axis or fid in dev.tx_ids:
                dev.fault(o.ERROR_CODES["FOREIGN_FRAME"], fid.to_bytes(2, "little"))

    # -- the period (0x1006) ---------------------------------------------------------------------------
    def set_period(self, period_s: float) -> bool:
        """The cycle period as the master writes it; refused while an axis is enabled or outside the
        scenario's range."""
        if self.enabled or not 5e-5 <= period_s <= 0.1:
            return False
        d = self.drive
        d.period = self.period = self.clock.period = period_s
        d._hold_s = (1 + d.sc.hold_periods) * period_s
        self.sync_clock.period = period_s
        for ch in self.channels:
            ch.loop.period = period_s
        return True

    # -- frames --------------------------------------------------------------------------------------
    def handle(self, msg: can.Message, wall: float) -> None:
        self.counters["frames"] += 1
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.counters["unknown_ids"] += 1
            return
        if self.guard.is_foreign(msg):
            self.foreign(msg, wall)
            return
        self.frame_wall = wall
        try:
            self._dispatch(fid, msg.data, wall)
        except Exception as exc:  # a frame must never end the process
            self.counters["handler_errors"] += 1
            if self.first_error is None:
                self.first_error = f"0x{fid:03X} {bytes(msg.data).hex()}: {type(exc).__name__}: {exc}"

    def _dispatch(self, fid: int, data, wall: float) -> None:
        if fid == o.NMT:
            if len(data) != 2:
                self.counters["wrong_lengths"] += 1
                return
            for dev in self.devices:
                if data[1] in (0, dev.node_id):
                    dev.on_nmt(data[0])
            self._refresh_ids()
        elif fid == o.SYNC_ID:
            self._accepting = [dev for dev in self.devices if dev.accepts_sync(data)]
            if self._accepting:
                self._on_sync(data, wall)
            elif not any(dev.nmt == o.OPERATIONAL for dev in self.devices):
                self.counters["pdos_outside_operational"] += 1
        elif o.SDO_RX < fid <= o.SDO_RX + 0x7F and fid - o.SDO_RX in self.by_id:
            dev = self.by_id[fid - o.SDO_RX]
            if dev.nmt == o.STOPPED:
                return
            dev.counters["sdo_requests"] += 1
            if len(data) != 8:
                self.counters["wrong_lengths"] += 1
                return
            try:
                self.network.notify(fid, bytearray(data), wall)
            except Exception:  # the library's server failed on it (e.g. a segment without a transfer):
                self._sdo_abort(dev, data)  # answer as a server must, with the general abort
            self._refresh_ids()
        elif o.HEARTBEAT < fid <= o.HEARTBEAT + 0x7F:
            for dev in self.devices:
                dev.on_heartbeat(fid - o.HEARTBEAT, wall)
        else:
            for dev in self.devices:
                if dev.nmt == o.OPERATIONAL and dev.on_rpdo(fid, data, wall):
                    return
            if any(fid in dev.rx for dev in self.devices):
                self.counters["pdos_outside_operational"] += 1
            else:
                self.counters["unknown_ids"] += 1

    def _sdo_abort(self, dev: Cia402Device, request) -> None:
        self.counters["sdo_aborts_of_ours"] = self.counters.get("sdo_aborts_of_ours", 0) + 1
        abort = can.Message(arbitration_id=o.SDO_TX + dev.node_id, is_extended_id=False,
                            data=bytes([0x80]) + bytes(request[1:4]) + (0x08000000).to_bytes(4, "little"))
        self._send(abort)

    # -- the cycle: SYNC -> drive -> nodes; commands from the axes -> drive ----------------------------
    def _sync_counter(self, data):
        dev = self._accepting[0]
        if len(data) == 1 and dev.sync_overflow == o.SYNC_OVERFLOW:
            c = data[0]
            if not 1 <= c <= o.SYNC_OVERFLOW:
                self.counters["bad_sync_counters"] = self.counters.get("bad_sync_counters", 0) + 1
                return None
            return c - 1
        return (max(self.drive.sync_counter, 0) + 1) % o.SYNC_OVERFLOW  # no counter: the next slot

    def _on_sync(self, data, wall: float) -> None:
        self._commit_partial(wall)
        self._at_sync.clear()
        super()._on_sync(data, wall)
        for ch, volts in self._at_sync:  # the drive's own loops: their commands act from this SYNC
            self.contribute(ch, volts, at_sync=True)

    def _reply_positions(self, counter: int, cx: int, cy: int) -> None:
        for dev in self._accepting:
            dev.on_sync(self._at_sync)

    def _commit_partial(self, wall: float) -> None:
        """At the next SYNC, a cycle some enabled axes commanded and some not: the silent ones hold."""
        d = self.drive
        powered = [ch for ch in self.channels if ch.powered]
        if d.awaiting_command and any(ch.contributed for ch in powered):
            self._commit(wall)

    def contribute(self, ch: AxisChannel, volts: float, at_sync: bool = False) -> None:
        """``at_sync``: from the drive's loops at this SYNC; else from an RPDO received at ``frame_wall``."""
        d = self.drive
        if not ch.powered or not d.awaiting_command or ch.contributed:
            if not ch.powered:
                self.counters["torques_not_enabled"] = self.counters.get("torques_not_enabled", 0) + 1
            return
        ch.contributed, ch.u = True, volts
        if all(c.contributed for c in self.channels if c.powered):
            self._commit(self.sync_wall if at_sync else self.frame_wall)

    def _commit(self, wall: float) -> None:
        d = self.drive
        u = [0.0, 0.0]
        for ch in self.channels:
            if ch.powered:
                u[ch.axis] = ch.u if ch.contributed else (d.u[ch.axis] if ch.missed <= d.sc.hold_periods else 0.0)
        rtt = delay_in_ns(max(wall - self.sync_wall - self.service_excess, 0.0))  # as truth.csv records it
        t_apply = self.clock.command_time(d.sync_counter, wall, rtt)
        if t_apply is None:
            return
        if d.on_dac(d.sync_counter, u[0], u[1], t_apply, rtt) == "applied" and not rtt <= self.rtt_window_max:
            self.rtt_window_max = rtt

    # -- power stages --------------------------------------------------------------------------------
    def power_changed(self, wall: float) -> None:
        """The table is enabled while any axis is in Operation enabled."""
        d = self.drive
        if self._faulting:
            return
        any_powered = any(ch.powered for ch in self.channels)
        t = self.frame_time(wall)
        if d.state == FAULT and any_powered:  # an axis walked up while the table was faulted by another
            d.on_command(CMD_FAULT_RESET, t)
        if d.state == DISABLED and any_powered:
            d.on_command(CMD_ENABLE, t)
            self.sync_clock.reset()
            self.sync_floor.reset()
            self.last_sync_wall = wall
            self.running_at_sync = self.pauses.running(wall)
        elif d.state == ENABLED and not any_powered:
            d.on_command(CMD_DISABLE, t)

    def fault_reset(self) -> None:
        if self.drive.state == FAULT:
            self.drive.on_command(CMD_FAULT_RESET, self.frame_time(self.now()))

    def _send_emergency(self) -> None:
        """The table faulted (watchdog, travel, a bad command, ...): every enabled axis faults, with EMCY."""
        d = self.drive
        code = o.ERROR_CODES.get(self.p.reason_name(d.reason), 0x1000)
        self._faulting = True  # every axis first, then the power stages once
        try:
            for dev in self.devices:
                live = [ch for ch in dev.channels if ch.sm.state not in (o.SWITCH_ON_DISABLED, o.FAULT)]
                if live:  # manufacturer bytes: the DBC profile's fault reason and the last SYNC counter (1..240)
                    dev.fault(code, bytes([d.reason, max(d.sync_counter, 0) + 1]), live)
        finally:
            self._faulting = False

    # -- housekeeping --------------------------------------------------------------------------------
    def heartbeat(self) -> None:
        """The DBC profile's DRIVE_STATE has no place here: each node sends its own NMT heartbeat."""
        self.rtt_window_max = math.nan

    def housekeeping(self, wall: float, idle: bool = True) -> None:
        super().housekeeping(wall, idle)
        self.wake_at = min(dev.housekeeping(wall) for dev in self.devices)
        self.next_heartbeat = self.wake_at
