"""The emulated drive as a CANopen CiA 402 device (``firmware-sim --profile cia402 [--node-id N]``).

One dual-axis device (axis 2's objects at +0x800) in cyclic synchronous torque. The ``DriveNode`` clocks,
watchdogs and hold-then-coast rule are the DBC profile's; only the frames differ:

- NMT (0x000): boot-up after start and after each reset, pre-operational, operational, stopped. PDOs
  only while operational; SDO in pre-operational and operational.
- SDO server (0x600 + N / 0x580 + N): the ``canopen`` library's, on an object dictionary read from the
  EDS. The master may remap the PDOs in pre-operational; the mapping is read again at every NMT start.
- SYNC (0x080) with its counter (0x1019 = 240): every operational SYNC samples both encoders and sends
  TPDO1; RPDO1 (target torques) acts on receipt, as the DBC profile's DAC_COMMAND.
- The CiA 402 state machine per axis, driven by the controlwords (RPDO2 or SDO 0x6040 / 0x6840). The
  table's power stage is one for both axes: it is enabled while both are in Operation enabled.
- A fault (watchdog: SYNC or target torque lost, following error, travel, ...) sends EMCY with the CiA
  301/402 error code, sets 0x603F, 0x1001 and the statusword's fault bit; FAULT_RESET by bit 7.
- Heartbeat (0x700 + N) every 0x1017 ms; TPDO2 (statuswords) on change, inhibit and event timer from 0x1801.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import can
import canopen
from canopen.sdo import SdoAbortedError

from firmware_sim.axis402 import Axis402
from firmware_sim.node import DriveNode
from hilservo.bus.codes import (
    CMD_DISABLE,
    CMD_ENABLE,
    CMD_FAULT_RESET,
    DISABLED,
    ENABLED,
    FAULT,
)
from hilservo.cia402 import codec
from hilservo.cia402 import objects as o
from hilservo.cia402.eds import eds_path
from hilservo.rt.clock import Pacing

ABORT_STATE = 0x08000022  # "data cannot be transferred or stored because of the present device state"
ABORT_RANGE = 0x06090030  # "value range of parameter exceeded"


class Cia402Node(DriveNode):
    tpdo1: codec.PdoCodec  # the PDOs as the master mapped them (_read_mapping)
    tpdo2: codec.PdoCodec
    rpdo1: codec.PdoCodec
    rpdo2: codec.PdoCodec

    def __init__(self, bus: can.BusABC, protocol, drive, clock: Pacing, node_id: int = o.DEFAULT_NODE_ID,
                 eds: str | None = None, volts_at_rated: float = o.DEFAULT_VOLTS_AT_RATED):
        super().__init__(bus, protocol, drive, clock)
        if drive.counter_modulo != o.SYNC_OVERFLOW:
            raise ValueError(f"the drive's counter must run modulo {o.SYNC_OVERFLOW} (0x1019)")
        self.node_id = node_id
        self.volts_at_rated = volts_at_rated
        self.network = canopen.Network(bus)  # no notifier: serve() hands it the SDO frames
        self.od = canopen.LocalNode(node_id, str(eds or eds_path()))
        self.network.add_node(self.od)
        self.network.unsubscribe(0, self.od.nmt.on_command)  # NMT and heartbeat are this node's own
        self.od._write_callbacks.remove(self.od.nmt.on_write)
        self.od.add_read_callback(self._read)
        self.od.add_write_callback(self._write)
        self.axes = [Axis402(), Axis402()]
        self.error_code = 0
        self.mode = [0, 0]
        self.nmt = o.BOOTUP
        self.sent_status: tuple | None = None
        self.status_due = 0.0
        self.status_inhibit_s, self.status_event_s = 0.001, 0.1
        self.heartbeat_s = o.HEARTBEAT_MS * 1e-3
        self._mapped = False  # the PDOs below exist once the mapping was read (NMT start)
        self.sync_len = 1
        self.emcy_frame = can.Message(arbitration_id=o.EMCY_BASE + node_id, is_extended_id=False, data=bytearray(8))
        self.hb_frame = can.Message(arbitration_id=o.HEARTBEAT + node_id, is_extended_id=False, data=bytearray(1))
        self.counters.update({"nmt_commands": 0, "sdo_requests": 0, "pdos_outside_operational": 0})
        self.reset_communication()

    @staticmethod
    def sync_modulo(protocol) -> int:
        return o.SYNC_OVERFLOW

    def profile_report(self) -> dict:
        return {"cia402": {"node_id": self.node_id, "nmt": self.nmt,
                           "axes": [o.state_of(ax.statusword) for ax in self.axes],
                           "error_code": f"0x{self.error_code:04X}"}}

    # -- NMT -----------------------------------------------------------------------------------------
    def reset_communication(self, node: bool = False) -> None:
        """Reset (node: every object to its EDS default; communication: the PDO and NMT objects), then
        boot-up and pre-operational."""
        if node:
            self.od.data_store.clear()
        else:
            for index in list(self.od.data_store):
                if 0x1000 <= index < 0x2000:
                    del self.od.data_store[index]
        self._leave_operational()
        self.nmt = o.BOOTUP
        self.heartbeat_s = self._raw(0x1017) * 1e-3
        self.hb_frame.data[0] = o.BOOTUP
        self._send(self.hb_frame)
        self.nmt = o.PRE_OPERATIONAL
        self._route()

    def _route(self) -> None:
        """The frames this node takes in its NMT state (PDOs only while operational)."""
        self.handlers = {o.NMT: (2, self._on_nmt)}
        if self.nmt != o.STOPPED:
            self.handlers[o.SDO_RX + self.node_id] = (8, self._on_sdo)
        if self.nmt == o.OPERATIONAL:
            self.handlers[o.SYNC_ID] = (self.sync_len, self._on_sync)
            self.handlers[self.rpdo1.cob_id] = (self.rpdo1.length, self._on_dac)
            self.handlers[self.rpdo2.cob_id] = (self.rpdo2.length, self._on_controlwords)
        self.own_ids = {o.EMCY_BASE + self.node_id, o.HEARTBEAT + self.node_id, o.SDO_TX + self.node_id,
                        o.TPDO1 + self.node_id, o.TPDO2 + self.node_id}
        if self._mapped:
            self.own_ids |= {self.tpdo1.cob_id, self.tpdo2.cob_id}

    def _on_nmt(self, data, wall: float) -> None:
        cs, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        self.counters["nmt_commands"] += 1
        if cs == o.NMT_START:
            try:
                self._read_mapping()
            except (codec.MappingError, SdoAbortedError) as exc:  # a mapping the device cannot run: stay
                self.counters["bad_mappings"] = self.counters.get("bad_mappings", 0) + 1
                self._emergency(0x8200, f"{exc}".encode()[:5])
                return
            self.nmt = o.OPERATIONAL
        elif cs == o.NMT_STOP:
            self._leave_operational()
            self.nmt = o.STOPPED
        elif cs == o.NMT_PRE_OPERATIONAL:
            self._leave_operational()
            self.nmt = o.PRE_OPERATIONAL
        elif cs in (o.NMT_RESET_NODE, o.NMT_RESET_COMMUNICATION):
            self.reset_communication(node=cs == o.NMT_RESET_NODE)
            return
        self._route()
        self.heartbeat()

    def _leave_operational(self) -> None:
        """Leaving operational with the axes enabled: quick stop (abort connection option), outputs zero."""
        if self.drive.state == ENABLED:
            self.drive.on_command(CMD_DISABLE, self.frame_time(self.now()))
            for ax in self.axes:
                ax.on_controlword(o.CW_QUICK_STOP)
                ax.quick_stop_done()

    def _raw(self, index: int, sub: int | None = None) -> int:
        obj: Any = self.od.sdo[index]
        return (obj if sub is None else obj[sub]).raw

    def _mapping(self, comm: int, mapping: int) -> codec.PdoCodec:
        cob = self._raw(comm, 1) & 0x7FF
        entries = [self._raw(mapping, i) for i in range(1, self._raw(mapping, 0) + 1)]
        return codec.build(cob, entries, codec.signed_in(self.od.object_dictionary))

    def _read_mapping(self) -> None:
        self.rpdo1, self.rpdo2 = self._mapping(0x1400, 0x1600), self._mapping(0x1401, 0x1601)
        self.tpdo1, self.tpdo2 = self._mapping(0x1800, 0x1A00), self._mapping(0x1801, 0x1A01)
        self._mapped = True
        self.status_inhibit_s = self._raw(0x1801, 3) * 1e-4
        self.status_event_s = self._raw(0x1801, 5) * 1e-3
        self.sync_len = 1 if self._raw(0x1019) else 0
        self.tpdo1_msg = can.Message(arbitration_id=self.tpdo1.cob_id, is_extended_id=False,
                                     data=bytearray(self.tpdo1.length))
        self.tpdo2_msg = can.Message(arbitration_id=self.tpdo2.cob_id, is_extended_id=False,
                                     data=bytearray(self.tpdo2.length))
        for name, pdo in (("TPDO1", self.tpdo1), ("RPDO1", self.rpdo1)):
            if pdo.length == 0:
                raise codec.MappingError(f"{name} maps nothing")
        x, y = (o.POSITION_ACTUAL, 0), (o.POSITION_ACTUAL + o.AXIS_OFFSET, 0)
        layouts: dict[tuple, str] = {(x, y): "xy", (y, x): "yx"}
        self._tpdo1_positions = layouts.get(self.tpdo1.objects)
        self._torque_at = [self.rpdo1.objects.index((o.axis_index(o.TARGET_TORQUE, a), 0)) for a in (0, 1)]
        self._cw_at = [self.rpdo2.objects.index((o.axis_index(o.CONTROLWORD, a), 0)) for a in (0, 1)]

    # -- SDO -----------------------------------------------------------------------------------------
    def _on_sdo(self, data, wall: float) -> None:
        self.counters["sdo_requests"] += 1
        self.network.notify(o.SDO_RX + self.node_id, bytearray(data), wall)

    def _read(self, index: int, subindex: int, od):
        """Live values for SDO reads."""
        for a in (0, 1):
            off = o.AXIS_OFFSET * a
            if index == o.STATUSWORD + off:
                return self.axes[a].statusword
            if index == o.POSITION_ACTUAL + off:
                return self.drive._latched[a]
            if index == o.MODES_DISPLAY + off:
                return self.mode[a]
            if index == o.TORQUE_ACTUAL + off:
                return o.volts_to_per_mille(self.drive.u[a], self.volts_at_rated)
            if index == o.ERROR_CODE + off:
                return self.error_code
            if index == o.CONTROLWORD + off:
                return self.axes[a].controlword
        if index == 0x1001:
            return o.ERROR_REGISTER_GENERIC | o.ERROR_REGISTER_COMMUNICATION if self.error_code else 0
        return None

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        if (0x1400 <= index <= 0x1BFF or index == 0x1019) and self.nmt == o.OPERATIONAL:
            raise SdoAbortedError(ABORT_STATE)  # PDO layout: pre-operational only, as CiA 301 requires
        for a in (0, 1):
            off = o.AXIS_OFFSET * a
            if index == o.MODES + off:
                (mode,) = struct.unpack("<b", data)
                if mode not in (0, o.MODE_CST):
                    raise SdoAbortedError(ABORT_RANGE)
                self.mode[a] = mode
            elif index == o.CONTROLWORD + off:
                (word,) = struct.unpack("<H", data)
                words = [ax.controlword for ax in self.axes]
                words[a] = word
                self._apply_controlwords(words, self.now())
        if index == o.TORQUE_SCALE_INDEX:
            (mv,) = struct.unpack("<H", data)
            self.volts_at_rated = mv * 1e-3
        elif index == 0x1017:
            (ms,) = struct.unpack("<H", data)
            self.heartbeat_s = ms * 1e-3

    # -- the profile's cyclic frames (DriveNode hooks) ------------------------------------------------
    def _sync_counter(self, data):
        if not data:  # no counter (0x1019 = 0): the next one
            return (max(self.drive.sync_counter, 0) + 1) % o.SYNC_OVERFLOW
        c = data[0]
        if not 1 <= c <= o.SYNC_OVERFLOW:
            self.counters["bad_sync_counters"] = self.counters.get("bad_sync_counters", 0) + 1
            return None
        return c - 1

    def _reply_positions(self, counter: int, cx: int, cy: int) -> None:
        if self._tpdo1_positions == "xy":  # the layout that fits the bus: no per-object lookups
            self.tpdo1.codec.pack_into(self.tpdo1_msg.data, 0, cx, cy)
        elif self._tpdo1_positions == "yx":
            self.tpdo1.codec.pack_into(self.tpdo1_msg.data, 0, cy, cx)
        else:  # whatever else the master mapped
            self.tpdo1.codec.pack_into(self.tpdo1_msg.data, 0,
                                       *[self._tpdo_value(index, cx, cy) for index, _ in self.tpdo1.objects])
        self._send(self.tpdo1_msg)

    def _tpdo_value(self, index: int, cx: int, cy: int) -> int:
        if index == o.POSITION_ACTUAL:
            return cx
        if index == o.POSITION_ACTUAL + o.AXIS_OFFSET:
            return cy
        value = self._read(index, 0, None)
        return 0 if value is None else value

    def _command_values(self, data):
        values = self.rpdo1.codec.unpack_from(data)
        d = self.drive
        return (d.sync_counter, o.per_mille_to_volts(values[self._torque_at[0]], self.volts_at_rated),
                o.per_mille_to_volts(values[self._torque_at[1]], self.volts_at_rated))

    def _on_dac(self, data, wall: float) -> None:
        if self.drive.state != ENABLED or any(m != o.MODE_CST for m in self.mode):
            self.counters["torques_not_enabled"] = self.counters.get("torques_not_enabled", 0) + 1
            return
        super()._on_dac(data, wall)

    def _on_controlwords(self, data, wall: float) -> None:
        values = self.rpdo2.codec.unpack_from(data)
        self._apply_controlwords([values[self._cw_at[0]], values[self._cw_at[1]]], wall)

    def _apply_controlwords(self, words, wall: float) -> None:
        """Both axes' state machines, then the power stage: enabled while both are in Operation enabled."""
        for ax, w in zip(self.axes, words):
            ax.on_controlword(w)
        states = [ax.state for ax in self.axes]
        d = self.drive
        t = self.frame_time(wall)
        if d.state == FAULT and all(s == o.SWITCH_ON_DISABLED for s in states):
            d.on_command(CMD_FAULT_RESET, t)
            self.error_code = 0
            self._emergency(0x0000)  # CiA 301: an EMCY with code 0 says the error is reset
        if d.state == DISABLED and all(s == o.OPERATION_ENABLED for s in states):
            if any(m != o.MODE_CST for m in self.mode):
                for ax in self.axes:  # CST is the one mode: refuse to enable without it
                    ax.on_controlword(o.CW_SWITCH_ON)
                return
            d.on_command(CMD_ENABLE, t)
            self.sync_clock.reset()
            self.last_sync_wall = wall
            self.running_at_sync = self.pauses.running(wall)
        elif d.state == ENABLED and not all(s == o.OPERATION_ENABLED for s in states):
            d.on_command(CMD_DISABLE, t)

    # -- housekeeping: heartbeat, EMCY, statuswords -------------------------------------------------
    def heartbeat(self) -> None:
        self.hb_frame.data[0] = self.nmt
        self._send(self.hb_frame)
        self.rtt_window_max = float("nan")

    def _emergency(self, code: int, extra: bytes = b"") -> None:
        reg = o.ERROR_REGISTER_GENERIC | (o.ERROR_REGISTER_COMMUNICATION if code & 0xF000 == 0x8000 else 0)
        self.emcy_frame.data[:] = struct.pack("<HB5s", code, reg, extra.ljust(5, b"\0"))
        self._send(self.emcy_frame)

    def _send_emergency(self) -> None:
        d = self.drive
        reason = self.p.reason_name(d.reason)
        self.error_code = o.ERROR_CODES.get(reason, 0x1000)
        for ax in self.axes:
            ax.fault()
        # manufacturer bytes: the DBC profile's fault reason and the last SYNC counter (1..240)
        self._emergency(self.error_code, bytes([d.reason, max(d.sync_counter, 0) + 1]))

    def housekeeping(self, wall: float, idle: bool = True) -> None:
        hb_due = self.next_heartbeat
        super().housekeeping(wall, idle)
        if self.next_heartbeat != hb_due:  # the DBC rate (100 ms) stands for 0x1017's; keep 0x1017's
            self.next_heartbeat = (wall + self.heartbeat_s) if self.heartbeat_s > 0 else float("inf")
        for ax in self.axes:
            if ax.state == o.QUICK_STOP_ACTIVE and self.sent_status is not None and \
                    o.state_of(self.sent_status[0]) == o.QUICK_STOP_ACTIVE:
                ax.quick_stop_done()
        self._statuswords(wall)

    def _statuswords(self, wall: float) -> None:
        """TPDO2 on change (not within the inhibit time of the last) and at least every event timer."""
        if self.nmt != o.OPERATIONAL or not self._mapped:
            return
        status = tuple(self._tpdo_value(index, 0, 0) for index, _ in self.tpdo2.objects)
        self.wake_at = self.status_due if status != self.sent_status or any(
            ax.state == o.QUICK_STOP_ACTIVE for ax in self.axes) else math.inf
        last_sent = self.status_due - self.status_inhibit_s
        if (status != self.sent_status and wall >= self.status_due) or \
                (self.status_event_s > 0 and wall >= last_sent + self.status_event_s):
            self.tpdo2.codec.pack_into(self.tpdo2_msg.data, 0, *status)
            self._send(self.tpdo2_msg)
            self.sent_status = status
            self.status_due = wall + self.status_inhibit_s

    def handle(self, msg: can.Message, wall: float) -> None:
        if self.nmt != o.OPERATIONAL and msg.arbitration_id in (o.SYNC_ID, o.RPDO1 + self.node_id,
                                                                o.RPDO2 + self.node_id):
            self.counters["pdos_outside_operational"] += 1
            self.counters["frames"] += 1
            return
        super().handle(msg, wall)
        if self._mapped and msg.arbitration_id == self.rpdo2.cob_id:
            self._statuswords(wall)  # a transition shows at once (within the inhibit time)
