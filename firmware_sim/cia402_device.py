"""One CANopen CiA 402 node of the emulated drive: its object dictionary, NMT state, SDO server, PDOs as the
master maps them, EMCY, heartbeat producer and consumer, and one 402 state machine per axis it owns.

A node owns both axes (the dual-axis node, axis 2's objects at +0x800) or one (``--nodes 1,2``). The
table's physics is shared: the hosting ``firmware_sim.cia402_node.Cia402Node`` runs the ``Drive`` and
hands each node the SYNCs it accepts and the frames sent to it.

What the node checks and how it answers (CiA 301 / CiA 402):

- a SYNC whose length does not follow 0x1019 (0: no counter, else one byte) is not served: EMCY 0x8240,
  counted;
- a PDO mapping entry of an object that does not exist, is not mappable or has another size is refused
  at the SDO write (abort 0x06040041, 0x06040043), and so is a mapping over 8 bytes (0x06040042) and an
  entry written while the mapping is on, its sub-index 0 not 0 (0x06010000);
  PDO parameters only in pre-operational (0x08000022);
- a mode other than CSP (8), CSV (9) and CST (10) is refused (0x06090030);
- a consumed heartbeat (0x1016) that stops while an axis is enabled faults the node's axes (EMCY 0x8130);
- a cyclic target (mapped in an RPDO) missing for the drive's watchdog periods faults its axis (0x8250).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import canopen
from canopen.sdo import SdoAbortedError

from firmware_sim.axis402 import Axis402
from firmware_sim.servo_loop import ServoGains, ServoLoop
from hilservo.shared.cia402 import codec
from hilservo.shared.cia402 import objects as o
from hilservo.shared.cia402.eds import eds_path

if TYPE_CHECKING:
    from firmware_sim.cia402_node import Cia402Node


def watchdog_detail(axis: int, span_s: float, gap_s: float) -> bytes:
    """A target watchdog's EMCY manufacturer bytes: the axis, then two u16 in ms (at most 65535): from the
    first SYNC without a target to the one that faulted it, and the longest time between two of them. A
    master whose RPDOs stopped shows a span of the watchdog's periods and a gap of one; a master whose whole
    process stalled shows the stall as the gap and the rest of the span well short of the periods, its SYNC
    thread sending what it owed at once (python-can's cyclic tasks do) before its RPDO thread did."""
    return bytes([axis]) + struct.pack("<HH", *(min(max(round(v * 1e3), 0), 0xFFFF) for v in (span_s, gap_s)))


ABORT_STATE = 0x08000022  # data cannot be transferred or stored because of the present device state
ABORT_RANGE = 0x06090030  # value range of parameter exceeded
ABORT_NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
ABORT_TOO_LONG = 0x06040042  # the objects to be mapped would exceed the PDO length
ABORT_INCOMPATIBLE = 0x06040043  # general parameter incompatibility
ABORT_UNSUPPORTED = 0x06010000  # unsupported access to an object: a mapping entry while the mapping is on
PDO_DISABLED = 1 << 31  # COB-ID bit 31: the PDO does not exist
RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
TARGET_OF_MODE = {o.MODE_CSP: o.TARGET_POSITION, o.MODE_CSV: o.TARGET_VELOCITY, o.MODE_CST: o.TARGET_TORQUE}


@dataclass
class AxisChannel:
    """One axis of a node: its state machine, mode, targets and the drive's own loops."""

    axis: int  # the table's axis (0 x, 1 y)
    offset: int  # its objects' offset in this node's dictionary (0 or 0x800)
    loop: ServoLoop
    sm: Axis402 = field(default_factory=Axis402)
    mode: int = 0
    targets: dict = field(default_factory=lambda: {o.TARGET_TORQUE: 0, o.TARGET_POSITION: 0, o.TARGET_VELOCITY: 0})
    fresh: bool = False  # its cyclic target came since the last SYNC
    missed: int = 0  # SYNCs in a row without it
    missed_since: float = 0.0  # when the first of them came (the wall clock)
    missed_last: float = 0.0  # when the latest came
    missed_gap: float = 0.0  # the longest time between two of them
    contributed: bool = False  # its command for the open cycle is in
    u: float = 0.0  # ... and the volts
    following_error: int = 0
    cyclic: bool = False  # the target of its mode is mapped in an RPDO (else: SDO, held)

    @property
    def powered(self) -> bool:
        return self.sm.state == o.OPERATION_ENABLED


class TxPdo:
    """A TPDO as mapped: synchronous (every n-th SYNC) or on change with inhibit time and event timer."""

    def __init__(self, pdo: codec.PdoCodec, trans: int, inhibit_s: float, event_s: float, getters: list):
        self.pdo, self.trans, self.inhibit_s, self.event_s, self.getters = pdo, trans, inhibit_s, event_s, getters
        self.msg = can.Message(arbitration_id=pdo.cob_id, is_extended_id=False, data=bytearray(pdo.length))
        self.syncs = 0
        self.sent: tuple | None = None
        self.due = 0.0  # not before (inhibit)
        self.last = 0.0

    @property
    def synchronous(self) -> bool:
        return self.trans <= 240

    def values(self) -> tuple:
        return tuple(g() for g in self.getters)


class Cia402Device:
    def __init__(self, host: Cia402Node, node_id: int, axes: list[int]):
        self.host, self.node_id = host, node_id
        self.dual = len(axes) == 2
        d = host.drive
        self.od = canopen.LocalNode(node_id, str(eds_path(len(axes))))
        host.network.add_node(self.od)
        host.network.unsubscribe(0, self.od.nmt.on_command)  # NMT and heartbeat are this node's own
        self.od._write_callbacks.remove(self.od.nmt.on_write)
        self.od.add_read_callback(self._read)
        self.od.add_write_callback(self._write)
        self.channels = [AxisChannel(axis, o.AXIS_OFFSET * k if self.dual else 0,
                                     ServoLoop(ServoGains(), d.resolution[axis], d.period))
                         for k, axis in enumerate(axes)]
        self.error_code = 0
        self.active_errors: set[int] = set()  # error events in 0x1001 until cleared (each with its reset EMCY)
        self.error_history: list[int] = []  # 0x1003: every EMCY's code, newest first
        self.nmt = o.BOOTUP
        self.rx: dict[int, tuple[int, codec.PdoCodec, list]] = {}  # COB-ID -> (length, codec, setters)
        self.tx: list[TxPdo] = []
        self.sync_length = 0
        self.sync_overflow = 0
        self.sync_refused = False  # the latest SYNC had the wrong length (one EMCY a run of them)
        self.consumers: dict[int, float] = {}  # node ID -> heartbeat time (s)
        self.heard: dict[int, float] = {}  # node ID -> last heartbeat (wall)
        self.next_heartbeat = 0.0
        self.emcy_msg = can.Message(arbitration_id=o.EMCY_BASE + node_id, is_extended_id=False, data=bytearray(8))
        self.hb_msg = can.Message(arbitration_id=o.HEARTBEAT + node_id, is_extended_id=False, data=bytearray(1))
        self._scenario_gains()
        self.counters = {"nmt_commands": 0, "sdo_requests": 0, "pdos_outside_operational": 0, "bad_mappings": 0,
                         "sync_length_errors": 0, "heartbeat_losses": 0, "bad_modes": 0, "target_timeouts": 0,
                         "following_errors": 0}
        self.reset_communication()

    # -- identity -----------------------------------------------------------------------------------
    @property
    def tx_ids(self) -> set[int]:
        ids = {o.EMCY_BASE + self.node_id, o.HEARTBEAT + self.node_id, o.SDO_TX + self.node_id}
        return ids | {t.pdo.cob_id for t in self.tx}

    def report(self) -> dict:
        return {"node_id": self.node_id, "nmt": self.nmt, "axes": [ch.sm.state for ch in self.channels],
                "modes": [ch.mode for ch in self.channels], "error_code": f"0x{self.error_code:04X}",
                "counters": {k: v for k, v in self.counters.items() if v}}

    def _raw(self, index: int, sub: int | None = None) -> int:
        obj: Any = self.od.sdo[index]
        return (obj if sub is None else obj[sub]).raw

    # -- NMT -----------------------------------------------------------------------------------------
    def reset_communication(self, node: bool = False) -> None:
        """Reset (node: every object to its EDS default; communication: 0x1000-0x1FFF), then boot-up and
        pre-operational."""
        if node:
            self.od.data_store.clear()
            self._scenario_gains()
        else:
            for index in list(self.od.data_store):
                if 0x1000 <= index < 0x2000:
                    del self.od.data_store[index]
        self.leave_operational()
        self.nmt = o.BOOTUP
        self._read_consumers()
        self.rx, self.tx = {}, []
        self.send_heartbeat()
        self.nmt = o.PRE_OPERATIONAL
        self.next_heartbeat = self.host.now() + self._raw(0x1017) * 1e-3

    def on_nmt(self, cs: int) -> None:
        self.counters["nmt_commands"] += 1
        if cs == o.NMT_START:
            try:
                self._read_mapping()
            except (codec.MappingError, SdoAbortedError, KeyError) as exc:  # a mapping it cannot run: stay
                self.counters["bad_mappings"] += 1
                self.raise_error(o.MAPPING_ERROR, str(exc).encode()[:5])
                return
            self.clear_error(o.MAPPING_ERROR)
            self.nmt = o.OPERATIONAL
        elif cs == o.NMT_STOP:
            self.leave_operational()
            self.nmt = o.STOPPED
        elif cs == o.NMT_PRE_OPERATIONAL:
            self.leave_operational()
            self.nmt = o.PRE_OPERATIONAL
        elif cs in (o.NMT_RESET_NODE, o.NMT_RESET_COMMUNICATION):
            self.reset_communication(node=cs == o.NMT_RESET_NODE)
            return
        else:
            return
        self.send_heartbeat()

    def leave_operational(self) -> None:
        """Leaving operational with an axis enabled: quick stop (the abort connection option), outputs zero."""
        changed = False
        for ch in self.channels:
            if ch.powered:
                ch.sm.on_controlword(o.CW_QUICK_STOP)
                ch.sm.quick_stop_done()
                changed = True
        if changed:
            self.host.power_changed(self.host.now())

    # -- PDO mapping ---------------------------------------------------------------------------------
    def _entries(self, mapping: int) -> list[int]:
        return [self._raw(mapping, i) for i in range(1, self._raw(mapping, 0) + 1)]

    def _read_mapping(self) -> None:
        """The PDOs as the master left them, read at every NMT start; a disabled one (bit 31) is skipped."""
        signed = codec.signed_in(self.od.object_dictionary)
        rx: dict[int, tuple[int, codec.PdoCodec, list]] = {}
        tx: list[TxPdo] = []
        for n in range(2):
            cob = self._raw(RPDO_COMM + n, 1)
            if not cob & PDO_DISABLED:
                pdo = codec.build(cob & 0x7FF, self._entries(RPDO_MAP + n), signed)
                rx[pdo.cob_id] = (pdo.length, pdo, [self._setter(i, s) for i, s in pdo.objects])
            cob = self._raw(TPDO_COMM + n, 1)
            if not cob & PDO_DISABLED:
                pdo = codec.build(cob & 0x7FF, self._entries(TPDO_MAP + n), signed)
                tx.append(TxPdo(pdo, self._raw(TPDO_COMM + n, 2), self._raw(TPDO_COMM + n, 3) * 1e-4,
                                self._raw(TPDO_COMM + n, 5) * 1e-3, [self._getter(i, s) for i, s in pdo.objects]))
        self.rx, self.tx = rx, tx
        self.sync_overflow = self._raw(0x1019)
        self.sync_length = 1 if self.sync_overflow else 0
        for ch in self.channels:
            self._mark_cyclic(ch)
            self._load_gains(ch)

    def _mark_cyclic(self, ch: AxisChannel) -> None:
        """Whether the target of the axis's mode is mapped in an RPDO (watched), or set by SDO (held)."""
        target = (TARGET_OF_MODE.get(ch.mode, -1) + ch.offset, 0)
        ch.cyclic = any(target in pdo.objects for _, pdo, _ in self.rx.values())

    def _channel(self, index: int) -> AxisChannel | None:
        """The axis whose profile object (0x6000-0x6FFF, or the gains 0x2100 / 0x2900) ``index`` is."""
        if 0x6000 <= index < 0x7000:
            k = (index - 0x6000) // o.AXIS_OFFSET
        elif index in (o.SERVO_GAINS, o.SERVO_GAINS + o.AXIS_OFFSET):
            k = (index - o.SERVO_GAINS) // o.AXIS_OFFSET
        else:
            return None
        return self.channels[k] if k < len(self.channels) else None

    def _getter(self, index: int, sub: int):
        """What a TPDO sends for the object: a live value, else the dictionary's."""
        ch = self._channel(index)
        if ch is not None:
            live = self._live(ch, index - ch.offset)
            if live is not None:
                return live
        if index == o.ERROR_CODE or index == o.ERROR_CODE + o.AXIS_OFFSET:
            return lambda: self.error_code
        return lambda: self._raw(index, sub if sub else None)

    def _live(self, ch: AxisChannel, base: int):
        d = self.host.drive
        live = {o.STATUSWORD: lambda: ch.sm.statusword, o.CONTROLWORD: lambda: ch.sm.controlword,
                o.POSITION_ACTUAL: lambda: d._latched[ch.axis], o.MODES_DISPLAY: lambda: ch.mode,
                o.VELOCITY_ACTUAL: lambda: round(ch.loop.velocity / ch.loop.resolution),
                o.TORQUE_ACTUAL: lambda: o.volts_to_per_mille(d.u[ch.axis], self.host.volts_at_rated),
                o.FOLLOWING_ERROR_ACTUAL: lambda: ch.following_error, o.ERROR_CODE: lambda: self.error_code,
                o.MODES: lambda: ch.mode}
        target = ch.targets
        for t in target:
            live[t] = (lambda key: lambda: target[key])(t)
        return live.get(base)

    def _setter(self, index: int, sub: int):
        """What an RPDO does with the object's value."""
        ch = self._channel(index)
        base = index - ch.offset if ch is not None else index
        if ch is not None and base == o.CONTROLWORD:
            return lambda value: self.controlword(ch, value)
        if ch is not None and base == o.MODES:
            return lambda value: self.set_mode(ch, value)
        if ch is not None and base in ch.targets:
            def set_target(value: int) -> None:
                ch.targets[base] = value
                if TARGET_OF_MODE.get(ch.mode) == base:
                    ch.fresh, ch.missed = True, 0
                    if base == o.TARGET_TORQUE:
                        self.host.contribute(ch, self.torque_volts(value))
            return set_target
        obj: Any = self.od.object_dictionary[index]
        var = obj if sub == 0 and not hasattr(obj, "subindices") else obj[sub]
        return lambda value: self.od.data_store.setdefault(index, {}).__setitem__(sub, var.encode_raw(value))

    def torque_volts(self, per_mille: int) -> float:
        return o.per_mille_to_volts(max(-o.RATED_TORQUE_PER_MILLE, min(o.RATED_TORQUE_PER_MILLE, per_mille)),
                                    self.host.volts_at_rated)

    def _check_entry(self, index: int, value: int) -> int:
        """The bits a mapping entry maps, or the SDO abort for an entry this node cannot serve."""
        obj_index, sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        try:
            obj: Any = self.od.object_dictionary[obj_index]
            if hasattr(obj, "subindices"):
                obj = obj[sub]
            elif sub:
                raise KeyError(sub)
        except KeyError:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
        rpdo = index < TPDO_MAP
        if not obj.pdo_mappable or (rpdo and not obj.writable) or (not rpdo and not obj.readable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if bits != len(obj):
            raise SdoAbortedError(ABORT_INCOMPATIBLE)
        return bits

    def _check_pdo_write(self, index: int, sub: int, data: bytes) -> None:
        if self.nmt == o.OPERATIONAL:
            raise SdoAbortedError(ABORT_STATE)  # PDO layout: pre-operational only, as CiA 301 requires
        if not (RPDO_MAP <= index < RPDO_MAP + 0x200 or TPDO_MAP <= index < TPDO_MAP + 0x200):
            if sub == 2 and TPDO_COMM <= index < TPDO_COMM + 0x200 and 240 < data[0] < 254:
                raise SdoAbortedError(ABORT_RANGE)  # reserved transmission types
            return
        (value,) = struct.unpack("<B" if sub == 0 else "<I", data)
        if sub == 0:
            if value > 8:
                raise SdoAbortedError(ABORT_RANGE)
            total = sum(self._check_entry(index, self._raw(index, i)) for i in range(1, value + 1))
            if total > 64:
                raise SdoAbortedError(ABORT_TOO_LONG)
        else:  # CiA 301's procedure: sub-index 0 to 0 (mapping off), then the entries, then the count
            if self._raw(index, 0):
                raise SdoAbortedError(ABORT_UNSUPPORTED)
            if value:
                self._check_entry(index, value)

    # -- SDO -----------------------------------------------------------------------------------------
    def _read(self, index: int, subindex: int, od):
        """Live values for SDO reads."""
        if index == 0x1001:
            return self.error_register()
        if index == 0x1003:
            history = self.error_history
            return len(history) if subindex == 0 else history[subindex - 1] if subindex <= len(history) else 0
        ch = self._channel(index)
        if ch is None or index - ch.offset == o.SERVO_GAINS:
            return None
        live = self._live(ch, index - ch.offset)
        return None if live is None else live()

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        if 0x1400 <= index <= 0x1BFF or index == 0x1019:
            self._check_pdo_write(index, subindex, data)
        elif index == 0x1003:  # CiA 301: only 0 may be written to sub-index 0, and it clears the history
            if data[0]:
                raise SdoAbortedError(ABORT_RANGE)
            self.error_history.clear()
        elif index == 0x1006:
            (us,) = struct.unpack("<I", data)
            if us and not self.host.set_period(us * 1e-6):
                raise SdoAbortedError(ABORT_STATE if self.host.enabled else ABORT_RANGE)
        elif index == 0x1017:
            (ms,) = struct.unpack("<H", data)
            self.next_heartbeat = self.host.now() + ms * 1e-3 if ms else float("inf")
        elif index == 0x1016:
            self.od.data_store.setdefault(index, {})[subindex] = bytes(data)
            self._read_consumers()
        elif index == o.TORQUE_SCALE_INDEX:
            (mv,) = struct.unpack("<H", data)
            if not mv:
                raise SdoAbortedError(ABORT_RANGE)
            self.host.volts_at_rated = mv * 1e-3
        ch = self._channel(index)
        if ch is None:
            return
        base = index - ch.offset
        if base == o.MODES:
            (mode,) = struct.unpack("<b", data)
            if mode not in (0, *o.MODES_SUPPORTED):
                raise SdoAbortedError(ABORT_RANGE)
            self.set_mode(ch, mode)
        elif base == o.CONTROLWORD:
            (word,) = struct.unpack("<H", data)
            self.controlword(ch, word)
        elif base in ch.targets:
            (value,) = struct.unpack("<h" if base == o.TARGET_TORQUE else "<i", data)
            ch.targets[base] = value
        elif base == o.SERVO_GAINS:
            self.od.data_store.setdefault(index, {})[subindex] = bytes(data)
            self._load_gains(ch)

    def _read_consumers(self) -> None:
        self.consumers = {}
        for sub in range(1, o.HEARTBEAT_CONSUMERS + 1):
            value = self._raw(0x1016, sub)
            node, ms = (value >> 16) & 0x7F, value & 0xFFFF
            if node and ms:
                self.consumers[node] = ms * 1e-3
        self.heard = {n: t for n, t in self.heard.items() if n in self.consumers}

    def _scenario_gains(self) -> None:
        """0x2100 (+0x800) as the scenario gives the drive's loops (its defaults until a master writes it)."""
        values = ServoGains(*self.host.drive.sc.servo_gains).to_object()
        for k in range(len(self.channels)):
            index = o.SERVO_GAINS + o.AXIS_OFFSET * k
            record: Any = self.od.object_dictionary[index]
            self.od.data_store[index] = {sub: record[sub].encode_raw(v) for sub, v in enumerate(values, 1)}

    def _load_gains(self, ch: AxisChannel) -> None:
        index = o.SERVO_GAINS + ch.offset
        ch.loop.gains = ServoGains.from_object(*(self._raw(index, s) for s in range(1, 5)))

    # -- the 402 state machine and modes ------------------------------------------------------------
    def set_mode(self, ch: AxisChannel, mode: int) -> None:
        if mode not in (0, *o.MODES_SUPPORTED):
            self.counters["bad_modes"] += 1  # from a PDO: not refusable, so ignored and counted
            return
        if mode != ch.mode:
            ch.mode = mode
            ch.loop.reset(self.host.drive._latched[ch.axis])  # bumpless: from where the axis stands
            ch.targets[o.TARGET_POSITION] = self.host.drive._latched[ch.axis]
            ch.targets[o.TARGET_VELOCITY] = ch.targets[o.TARGET_TORQUE] = 0
            self._mark_cyclic(ch)
            ch.fresh, ch.missed = False, 0

    def controlword(self, ch: AxisChannel, word: int) -> None:
        was = ch.sm.state
        ch.sm.on_controlword(word)
        if was == o.FAULT and ch.sm.state == o.SWITCH_ON_DISABLED:
            self.host.fault_reset()
            if not any(c.sm.state == o.FAULT for c in self.channels):
                self.error_code = 0
                self.emergency(0x0000)  # CiA 301: an EMCY with code 0 says the error is reset
        if ch.sm.state == o.OPERATION_ENABLED and was != o.OPERATION_ENABLED:
            ch.loop.reset(self.host.drive._latched[ch.axis])
            ch.targets[o.TARGET_POSITION] = self.host.drive._latched[ch.axis]
            ch.fresh, ch.missed = False, 0
        if ch.sm.state != was:
            self.host.power_changed(self.host.now())

    def fault(self, code: int, extra: bytes = b"", channels: list[AxisChannel] | None = None) -> None:
        """Fault this node's axes (or ``channels``): outputs zero, EMCY, 0x603F."""
        targets = self.channels if channels is None else channels
        if all(ch.sm.state == o.FAULT for ch in targets):
            return
        for ch in targets:
            ch.sm.fault()
        self.error_code = code
        self.emergency(code, extra)
        self.host.power_changed(self.host.now())

    # -- the cycle -----------------------------------------------------------------------------------
    def accepts_sync(self, data) -> bool:
        if self.nmt != o.OPERATIONAL:
            return False
        if len(data) != self.sync_length:
            self.counters["sync_length_errors"] += 1
            if not self.sync_refused:
                self.sync_refused = True
                self.raise_error(o.SYNC_LENGTH_ERROR, bytes([len(data), self.sync_length]))
            return False
        if self.sync_refused:
            self.sync_refused = False
            self.clear_error(o.SYNC_LENGTH_ERROR)
        return True

    def on_sync(self, commands: list) -> None:
        """The drive latched this SYNC's counts: the targets' watchdog, the drive's loops (their commands
        appended to ``commands``), the synchronous TPDOs."""
        d, limit = self.host.drive, self.host.drive.sc.watchdog_periods
        for ch in self.channels:
            ch.contributed = False
            if not ch.powered:
                continue
            count = d._latched[ch.axis]
            if ch.cyclic and ch.mode:
                ch.missed = 0 if ch.fresh else ch.missed + 1
                ch.fresh = False
                wall = self.host.sync_wall
                if ch.missed == 1:
                    ch.missed_since, ch.missed_gap = wall, 0.0
                elif ch.missed > 1:
                    ch.missed_gap = max(ch.missed_gap, wall - ch.missed_last)
                ch.missed_last = wall
                if ch.missed >= limit:
                    self.counters["target_timeouts"] += 1
                    self.fault(o.ERROR_CODES["WATCHDOG"],
                               watchdog_detail(ch.axis, wall - ch.missed_since, ch.missed_gap), [ch])
                    continue
            if ch.mode == o.MODE_CSP:
                target = ch.targets[o.TARGET_POSITION]
                ch.following_error = target - count
                window = self._raw(o.FOLLOWING_ERROR_WINDOW + ch.offset)
                if window != 0xFFFFFFFF and abs(ch.following_error) > window:
                    self.counters["following_errors"] += 1
                    self.fault(o.ERROR_CODES["FOLLOWING_ERROR"], bytes([ch.axis]), [ch])
                    continue
                commands.append((ch, ch.loop.position_step(count, target)))
            elif ch.mode == o.MODE_CSV:
                commands.append((ch, ch.loop.velocity_step(count, ch.targets[o.TARGET_VELOCITY])))
            else:
                ch.loop._measure(count)
                if ch.mode == 0 or not ch.cyclic:  # no mode: no output; CST by SDO: the last torque holds
                    commands.append((ch, self.torque_volts(ch.targets[o.TARGET_TORQUE]) if ch.mode else 0.0))
        for t in self.tx:
            if t.trans == 0 or (t.synchronous and t.trans):
                t.syncs += 1
                if t.trans == 0 or t.syncs >= t.trans:
                    t.syncs = 0
                    self._send_pdo(t, self.host.now(), force=t.trans != 0)

    def on_rpdo(self, cob_id: int, data, wall: float) -> bool:
        """An RPDO of this node; False if ``cob_id`` is none of its (enabled) RPDOs."""
        entry = self.rx.get(cob_id)
        if entry is None:
            return False
        length, pdo, setters = entry
        if len(data) < length:  # CiA 301: a PDO shorter than its mapping is not processed
            self.host.counters["wrong_lengths"] += 1
            return True
        for setter, value in zip(setters, pdo.codec.unpack_from(bytes(data[:length]))):
            setter(value)
        self.tpdo_events(wall)
        return True

    def _send_pdo(self, t: TxPdo, wall: float, force: bool) -> None:
        values = t.values()
        if force or values != t.sent:
            t.pdo.codec.pack_into(t.msg.data, 0, *values)
            self.host.send(t.msg)
            t.sent, t.last, t.due = values, wall, wall + t.inhibit_s
            self._quick_stops_shown()

    def _quick_stops_shown(self) -> None:
        for ch in self.channels:
            if ch.sm.state == o.QUICK_STOP_ACTIVE:
                ch.sm.quick_stop_done()  # quick stop option 2: shown once, then Switch on disabled
                self.host.power_changed(self.host.now())

    def tpdo_events(self, wall: float) -> float:
        """Event-driven TPDOs: on change (not within the inhibit time) and every event timer; the next due."""
        if self.nmt != o.OPERATIONAL:
            return float("inf")
        due = float("inf")
        for t in self.tx:
            if t.synchronous:
                continue
            changed = t.values() != t.sent
            if (changed and wall >= t.due) or (t.event_s > 0 and wall >= t.last + t.event_s):
                self._send_pdo(t, wall, force=True)
                changed = False
            if changed:
                due = min(due, t.due)
            if t.event_s > 0:
                due = min(due, t.last + t.event_s)
        if any(ch.sm.state == o.QUICK_STOP_ACTIVE for ch in self.channels) and \
                not any(not t.synchronous for t in self.tx):
            for ch in self.channels:  # no TPDO shows the statusword: the quick stop is over at once
                ch.sm.quick_stop_done()
            self.host.power_changed(wall)
        return due

    # -- heartbeat and EMCY --------------------------------------------------------------------------
    def on_heartbeat(self, node: int, wall: float) -> None:
        if node in self.consumers:
            self.heard[node] = wall
            if all(n in self.heard for n in self.consumers):  # every producer heard again
                self.clear_error(o.HEARTBEAT_ERROR)

    def housekeeping(self, wall: float) -> float:
        """Heartbeat out, consumed heartbeats checked, event TPDOs; the wall time something is due next."""
        if wall >= self.next_heartbeat:
            self.send_heartbeat()
            ms = self._raw(0x1017)
            self.next_heartbeat = wall + ms * 1e-3 if ms else float("inf")
        due = self.next_heartbeat
        for node, last in list(self.heard.items()):
            limit = last + self.consumers[node]
            if wall > limit:
                del self.heard[node]  # one event per loss; monitoring starts again at the next heartbeat
                self.counters["heartbeat_losses"] += 1
                if any(ch.powered for ch in self.channels):
                    self.fault(o.HEARTBEAT_ERROR, bytes([node]))
                else:
                    self.raise_error(o.HEARTBEAT_ERROR, bytes([node]))
            else:
                due = min(due, limit)
        return min(due, self.tpdo_events(wall))

    def send_heartbeat(self) -> None:
        self.hb_msg.data[0] = self.nmt
        self.host.send(self.hb_msg)

    def error_register(self) -> int:
        """0x1001 from the errors active now: the fault's code, and each error event not yet cleared."""
        reg = 0
        for code in (self.error_code, *self.active_errors):
            if code:
                reg |= o.ERROR_REGISTER_GENERIC | (o.ERROR_REGISTER_COMMUNICATION if code & 0xF000 == 0x8000 else 0)
        return reg

    def raise_error(self, code: int, extra: bytes = b"") -> None:
        """An error that is not a fault (the axes run on): active, in 0x1001, until ``clear_error``."""
        self.active_errors.add(code)
        self.emergency(code, extra)

    def clear_error(self, code: int) -> None:
        """The error is gone: the error-reset EMCY (code 0) with the register that is left, as CiA 301 has it."""
        if code in self.active_errors:
            self.active_errors.discard(code)
            self.emergency(0x0000)

    def emergency(self, code: int, extra: bytes = b"") -> None:
        """An EMCY: its error register is 0x1001's at that moment, so the two always agree."""
        self.emcy_msg.data[:] = struct.pack("<HB5s", code, self.error_register(), extra[:5].ljust(5, b"\0"))
        if code:
            self.error_history.insert(0, code)
            del self.error_history[o.ERROR_HISTORY:]
        self.host.send(self.emcy_msg)

