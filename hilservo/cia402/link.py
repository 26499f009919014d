"""The controller as CANopen NMT master and SYNC producer for a CiA 402 drive in cyclic synchronous torque.

A ``hilservo.loop.link.Link`` as the DBC profile's ``DbcLink`` is, so the cycle loop and the controllers do
not change. The split the feasibility study found best:

- acyclic, with the ``canopen`` library: NMT (reset communication, boot-up, operational), SDO checks and
  settings (0x1000, 0x6502, 0x1006, 0x1019, 0x6060), the PDO layout written by SDO in pre-operational
  (``pdo.save()``), EMCY; the library's notifier runs only while configuring;
- cyclic, ours: the SYNC with its counter, TPDO1 and RPDO1 through ``struct`` codecs built from the saved
  maps (``hilservo.cia402.codec``).

The DBC profile's cycle counter has no place in a CiA 402 PDO. What CANopen offers instead is used: the
SYNC counter (0x1019 = 240, one more byte per cycle) lets the drive count the slots of a paced clock and
refuse a stale SYNC, and a TPDO1 received before the SYNC it would answer was sent (kernel receive
timestamp) is a stale reply and is refused here.
"""

from __future__ import annotations

import threading
import time

import can
import canopen

from hilservo.bus.codes import CMD_DISABLE, CMD_ESTOP, CMD_FAULT_RESET, CMD_FOLLOWING_ERROR, DAC_LIMIT_V
from hilservo.cia402 import codec
from hilservo.cia402 import objects as o
from hilservo.cia402.eds import eds_path
from hilservo.loop.link import DriveFault, Link, LinkError, receive_reply

STALE_SLACK_S = 20e-6
MAX_UNANSWERED = 4  # a drive that misses more SYNCs than this in a row has lost them, not delayed them
WALK_STEP_TIMEOUT_S = 2.0
SDO_TIMEOUT_S = 1.0  # the library's 0.3 s is short for a paused host or an emulated CPU (the vcan VM)


class Cia402Link(Link):
    tpdo1: codec.PdoCodec  # the cyclic codecs of the layout this link wrote (_layout)
    tpdo2: codec.PdoCodec
    rpdo1: codec.PdoCodec
    rpdo2: codec.PdoCodec

    def __init__(self, bus: can.BusABC, node_id: int = o.DEFAULT_NODE_ID, enc_timeout_s: float = 0.0003,
                 spin: bool = False, volts_at_rated: float = o.DEFAULT_VOLTS_AT_RATED, eds: str | None = None):
        self.bus, self.node_id = bus, node_id
        self.enc_timeout, self.spin = enc_timeout_s, spin
        self.volts_at_rated = volts_at_rated
        self.network = canopen.Network(bus)  # no connect(): this link owns the bus and its reads
        self.node = canopen.RemoteNode(node_id, str(eds or eds_path()))
        self.network.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
        self.sync_msg = can.Message(arbitration_id=o.SYNC_ID, is_extended_id=False, data=bytearray(1))
        self.k = 0
        self.statuswords = [0, 0]
        self.emergency: int | None = None
        self.nmt_state: str | None = None
        self.counters = {"unknown_ids": 0, "wrong_lengths": 0, "bad_payloads": 0, "clamped_commands": 0,
                         "stale_encoder": 0, "encoder_timeouts": 0, "echoes": 0}
        self.last_drive_frame = time.perf_counter()
        self.cycling = False  # between the walk up and stop(): an axis leaving Operation enabled ends the run
        self._sent_at = 0.0
        self._last_counter: int | None = None
        self._unanswered = 0  # SYNCs sent whose TPDO1 has not come (capped)
        self._candidate: tuple[int, int] | None = None  # a TPDO1 set aside: perhaps an older SYNC's late reply
        self._take = self._positions  # bound once: the cycle allocates no method object

    def silent_for(self) -> float:
        return time.perf_counter() - self.last_drive_frame

    # -- configuration (the canopen library, its notifier running) ---------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        notifier = can.Notifier(self.bus, self.network.listeners, 0.05)
        try:
            self._configure(timeout_s)
            self._walk((o.CW_SHUTDOWN, o.READY_TO_SWITCH_ON), (o.CW_SWITCH_ON, o.SWITCHED_ON),
                       (o.CW_ENABLE_OPERATION, o.OPERATION_ENABLED))
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveFault(f"CiA 402 node {self.node_id}: SDO failed: {exc}") from None
        finally:
            notifier.stop()
        while self.bus.recv(0.0) is not None:
            pass
        self.last_drive_frame = time.perf_counter()
        self.cycling = True

    def _configure(self, timeout_s: float) -> None:
        node, n = self.node, self.node_id
        booted = threading.Event()
        self.network.subscribe(o.HEARTBEAT + n, lambda cob, data, ts: booted.set() if data[:1] == b"\0" else None)
        self.network.subscribe(o.EMCY_BASE + n, self._on_emcy_config)
        node.nmt.send_command(o.NMT_RESET_COMMUNICATION)
        if not booted.wait(timeout_s):
            raise DriveFault(f"no CiA 402 device answered NMT reset communication as node {n} within {timeout_s:g} s "
                             f"(is firmware-sim --profile cia402 --node-id {n}, or the drive, on this bus?)")
        device_type = node.sdo[0x1000].raw
        if device_type & 0xFFFF != 402:
            raise DriveFault(f"node {n}: device type 0x{device_type:08X} is not a CiA 402 drive (0x1000)")
        for axis in (0, 1):
            modes = node.sdo[o.axis_index(o.SUPPORTED_DRIVE_MODES, axis)].raw
            if not modes & o.SUPPORTED_MODES:
                raise DriveFault(f"node {n} axis {axis + 1}: no cyclic synchronous torque in 0x6502 (0x{modes:08X})")
        node.sdo[0x1006].raw = o.CYCLE_PERIOD_US
        node.sdo[0x1019].raw = o.SYNC_OVERFLOW
        for axis in (0, 1):
            node.sdo[o.axis_index(o.MODES, axis)].raw = o.MODE_CST
        self._layout()
        node.nmt.state = "OPERATIONAL"
        self.nmt_state = "OPERATIONAL"

    def _layout(self) -> None:
        """Write the PDO layout that fits the bus (README) by SDO, and build the cyclic codecs from it."""
        node, a2 = self.node, o.AXIS_OFFSET
        node.tpdo.read(from_od=False)
        node.rpdo.read(from_od=False)
        plan = ((node.tpdo[1], (o.POSITION_ACTUAL, o.POSITION_ACTUAL + a2), 1, 0, 0),
                (node.tpdo[2], (o.STATUSWORD, o.STATUSWORD + a2), 255, 10, 100),
                (node.rpdo[1], (o.TARGET_TORQUE, o.TARGET_TORQUE + a2), 255, 0, 0),
                (node.rpdo[2], (o.CONTROLWORD, o.CONTROLWORD + a2), 255, 0, 0))
        for pdo, indices, trans, inhibit, event_ms in plan:
            pdo.clear()
            for index in indices:
                pdo.add_variable(index)
            pdo.trans_type = trans
            if inhibit:
                pdo.inhibit_time = inhibit
            if event_ms:
                pdo.event_timer = event_ms
            pdo.enabled = True
        node.tpdo.save()
        node.rpdo.save()
        signed = codec.signed_in(node.object_dictionary)
        built = []
        for pdo, *_ in plan:
            entries = [codec.entry(v.index, len(v.od), v.subindex) for v in pdo.map]
            built.append(codec.build(pdo.cob_id, entries, signed))
        self.tpdo1, self.tpdo2, self.rpdo1, self.rpdo2 = built
        self.rpdo1_msg = can.Message(arbitration_id=self.rpdo1.cob_id, is_extended_id=False,
                                     data=bytearray(self.rpdo1.length))
        self.rpdo2_msg = can.Message(arbitration_id=self.rpdo2.cob_id, is_extended_id=False,
                                     data=bytearray(self.rpdo2.length))
        self._torques_swapped = self.rpdo1.index_of(o.TARGET_TORQUE) == 1
        self._pack_torques = self.rpdo1.codec.pack_into
        self._x_at = self.tpdo1.index_of(o.POSITION_ACTUAL)
        self._y_at = self.tpdo1.index_of(o.POSITION_ACTUAL + o.AXIS_OFFSET)
        self.own_ids = {o.SYNC_ID, o.NMT, self.rpdo1.cob_id, self.rpdo2.cob_id, o.SDO_RX + self.node_id}
        self.known = {self.tpdo1.cob_id: self.tpdo1.length, self.tpdo2.cob_id: self.tpdo2.length,
                      o.EMCY_BASE + self.node_id: 8, o.HEARTBEAT + self.node_id: 1, o.SDO_TX + self.node_id: 8}

    def _on_emcy_config(self, cob, data, ts) -> None:
        if len(data) == 8 and int.from_bytes(data[:2], "little"):
            self.emergency = int.from_bytes(data[:2], "little")

    def _walk(self, *steps) -> None:
        """The 402 walk: each controlword until both statuswords (TPDO2) show its state."""
        for word, want in steps:
            if not self._wait_state(word, want, WALK_STEP_TIMEOUT_S):
                if self.emergency:
                    raise DriveFault(self._emcy_text(self.emergency))
                raise DriveFault(f"node {self.node_id}: axes in {self._states()} after controlword 0x{word:02X}, "
                                 f"not {want}")

    def _states(self) -> str:
        return " / ".join(o.state_of(sw) for sw in self.statuswords)

    def _wait_state(self, word: int, want: str, timeout_s: float, listen=None) -> bool:
        """Send both controlwords ``word`` (again every 100 ms) until both axes are in ``want``."""
        end, resend = time.perf_counter() + timeout_s, 0.0
        while time.perf_counter() < end:
            now = time.perf_counter()
            if now >= resend:
                self._send_controlwords(word)
                resend = now + 0.1
            if listen is None:  # the notifier runs: read the library's copy of TPDO2
                time.sleep(0.005)
                sw: tuple = (self.node.tpdo[2].map[0].raw, self.node.tpdo[2].map[1].raw)
            else:
                listen(0.005)
                sw = tuple(self.statuswords)
            self.statuswords = list(sw)
            if all(o.state_of(s) == want for s in sw):
                return True
            if want != o.FAULT and any(o.state_of(s) == o.FAULT for s in sw) and word != o.CW_FAULT_RESET:
                return False
        return False

    def _send_controlwords(self, word: int) -> None:
        values = [0] * len(self.rpdo2.objects)
        for axis in (0, 1):
            values[self.rpdo2.index_of(o.axis_index(o.CONTROLWORD, axis))] = word
        self.rpdo2.codec.pack_into(self.rpdo2_msg.data, 0, *values)
        self.bus.send(self.rpdo2_msg)

    def _emcy_text(self, code: int) -> str:
        return f"drive emergency 0x{code:04X}: {o.ERROR_TEXT.get(code, 'see the drive manual')}"

    # -- the cycle (ours: struct codecs, no library) ---------------------------------------------------
    def _other(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        want = self.known.get(fid)
        if want is not None:
            self.last_drive_frame = time.perf_counter()
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.counters["unknown_ids"] += 1
        elif fid in self.own_ids:
            self.counters["echoes"] += 1
        elif want is None:
            self.counters["unknown_ids"] += 1
        elif msg.dlc != want:
            self.counters["wrong_lengths"] += 1
        elif fid == self.tpdo2.cob_id:
            values = self.tpdo2.codec.unpack_from(msg.data)
            self.statuswords = [values[self.tpdo2.index_of(o.axis_index(o.STATUSWORD, a))] for a in (0, 1)]
            if any(sw & o.SW_FAULT for sw in self.statuswords):
                raise DriveFault(f"drive fault: axes {self._states()}"
                                 + (f"; {self._emcy_text(self.emergency)}" if self.emergency else ""))
            if self.cycling and any(o.state_of(sw) != o.OPERATION_ENABLED for sw in self.statuswords):
                raise DriveFault(f"drive left Operation enabled: axes {self._states()}")
        elif fid == o.EMCY_BASE + self.node_id:
            code = int.from_bytes(msg.data[:2], "little")
            if code:
                self.emergency = code
                raise DriveFault(self._emcy_text(code))
        elif fid == self.tpdo1.cob_id:  # a reply that came after its cycle gave up waiting
            self.counters["stale_encoder"] += 1
            self._unanswered = max(self._unanswered - 1, 0)

    def sync(self, counter: int, timeout_s: float | None = None):
        try:
            return self._sync(counter, self.enc_timeout if timeout_s is None else timeout_s)
        except (can.CanError, OSError) as exc:
            raise LinkError(f"bus error on {self.bus.channel_info}: {exc}") from None

    def _sync(self, counter: int, timeout_s: float):
        if self._last_counter is not None:  # the loop's slots (strict real time skips the ones it missed)
            self.k += (counter - self._last_counter) % 256 or 1
        self._last_counter = counter
        self.sync_msg.data[0] = self.k % o.SYNC_OVERFLOW + 1
        self._sent_at = time.time()
        self.bus.send(self.sync_msg)
        self._unanswered = min(self._unanswered + 1, MAX_UNANSWERED)
        self._candidate = None
        reply = receive_reply(self.bus.recv, timeout_s, self.spin, self._take)
        if reply is None and self._candidate is not None:  # no second reply came: the one we had was ours
            reply, self._unanswered = self._candidate, 0
        if reply is None:
            self.counters["encoder_timeouts"] += 1
        return reply

    def _positions(self, msg: can.Message):
        """Both positions if ``msg`` is the TPDO1 answering this SYNC; any other frame is handled and None.

        A TPDO1 has no cycle counter. The drive answers every SYNC with one TPDO1, in order, so the link
        counts the SYNCs still unanswered. After a drive stalled past a timeout, the late reply to the
        older SYNC comes first: it is set aside, and the next TPDO1 is this SYNC's. If no second one comes
        (the older SYNC was lost), the one set aside was this SYNC's after all. A TPDO1 received before
        this SYNC went out (kernel timestamp) is an old reply in any case."""
        tpdo = self.tpdo1
        if msg.arbitration_id == tpdo.cob_id and msg.dlc == tpdo.length and not msg.is_extended_id:
            self.last_drive_frame = time.perf_counter()
            if msg.timestamp and msg.timestamp < self._sent_at - STALE_SLACK_S:
                self.counters["stale_encoder"] += 1  # received before this SYNC went out: an old reply
                self._unanswered = max(self._unanswered - 1, 1)
                return None
            values = tpdo.codec.unpack_from(msg.data)
            if self._candidate is not None:
                self.counters["stale_encoder"] += 1  # the one set aside answered an older SYNC
            if self._unanswered > 1:
                self._unanswered -= 1
                self._candidate = (values[self._x_at], values[self._y_at])
                return None
            self._unanswered = 0
            return values[self._x_at], values[self._y_at]
        self._other(msg)
        return None

    def command(self, counter: int, ux: float, uy: float):
        """Target torques in per mille of rated (1 per mille = 10 mV at the default scale); the returned
        values are the volts the drive applies."""
        if not (-DAC_LIMIT_V <= ux <= DAC_LIMIT_V and -DAC_LIMIT_V <= uy <= DAC_LIMIT_V):
            self.counters["clamped_commands"] += 1
        tx = o.volts_to_per_mille(ux, self.volts_at_rated)
        ty = o.volts_to_per_mille(uy, self.volts_at_rated)
        if self._torques_swapped:  # the layout this link wrote: both torques, nothing else
            self._pack_torques(self.rpdo1_msg.data, 0, ty, tx)
        else:
            self._pack_torques(self.rpdo1_msg.data, 0, tx, ty)
        try:
            self.bus.send(self.rpdo1_msg)
        except (can.CanError, OSError) as exc:
            raise LinkError(f"bus error on {self.bus.channel_info}: {exc}") from None
        return o.per_mille_to_volts(tx, self.volts_at_rated), o.per_mille_to_volts(ty, self.volts_at_rated)

    # -- session ---------------------------------------------------------------------------------------
    def send_command(self, command: int) -> None:
        """The DBC profile's commands as controlwords: e-stop and a following error are a quick stop."""
        word = {CMD_ESTOP: o.CW_QUICK_STOP, CMD_FOLLOWING_ERROR: o.CW_QUICK_STOP, CMD_DISABLE: o.CW_DISABLE_VOLTAGE,
                CMD_FAULT_RESET: o.CW_FAULT_RESET}.get(command)
        if word is not None:
            self._send_controlwords(word)

    def _listen(self, timeout_s: float) -> None:
        msg = self.bus.recv(timeout_s)
        if msg is not None:
            try:
                self._other(msg)
            except DriveFault:
                pass

    def stop(self) -> None:
        """Walk both axes down (disable operation, shutdown, disable voltage), then NMT pre-operational."""
        self.cycling = False
        try:
            for word, want in ((o.CW_DISABLE_OPERATION, o.SWITCHED_ON), (o.CW_SHUTDOWN, o.READY_TO_SWITCH_ON),
                               (o.CW_DISABLE_VOLTAGE, o.SWITCH_ON_DISABLED)):
                if any(o.state_of(sw) == o.FAULT for sw in self.statuswords):
                    break
                self._wait_state(word, want, 0.5, listen=self._listen)
            self.node.nmt.send_command(o.NMT_PRE_OPERATIONAL)
            self.nmt_state = "PRE-OPERATIONAL"
        except (can.CanError, OSError):
            pass

    def drive_report(self) -> dict:
        return {"profile": "cia402", "node_id": self.node_id, "nmt": self.nmt_state,
                "axes": [o.state_of(sw) for sw in self.statuswords],
                "statuswords": [f"0x{sw:04X}" for sw in self.statuswords],
                "emergency": None if not self.emergency else f"0x{self.emergency:04X}",
                "heartbeat_rtt_max_us": None}
