"""The controller as CANopen NMT master and SYNC producer for CiA 402 drives in cyclic synchronous torque:
one dual-axis node (``--node-id N``) or one single-axis node per axis (``--nodes X,Y``).

A ``hilservo.loop.link.Link`` as the DBC profile's ``DbcLink`` is, so the cycle loop and the controllers do
not change. The split the feasibility study found best:

- acyclic, with the ``canopen`` library: NMT (reset communication, boot-up, operational), SDO checks and
  settings (0x1000, 0x6502, 0x1006, 0x1019, 0x6060), the PDO layout written by SDO in pre-operational
  (``pdo.save()``), EMCY; the library's notifier runs only while configuring;
- cyclic, ours: the SYNC with its counter, each node's TPDO1 and RPDO1 through ``struct`` codecs built from
  the saved maps (``hilservo.shared.cia402.codec``).

The DBC profile's cycle counter has no place in a CiA 402 PDO. What CANopen offers instead is used: the
SYNC counter (0x1019 = 240, one more byte per cycle) lets the drive count the slots of a paced clock and
refuse a stale SYNC, and a TPDO1 received before the SYNC it would answer was sent (kernel receive
timestamp) is a stale reply and is refused here.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can
import canopen

from hilservo.loop.link import BusLink, DriveFault, receive_reply
from hilservo.shared.cia402 import codec
from hilservo.shared.cia402 import objects as o
from hilservo.shared.cia402.eds import eds_path
from hilservo.shared.codes import CMD_DISABLE, CMD_ESTOP, CMD_FAULT_RESET, CMD_FOLLOWING_ERROR
from hilservo.shared.commands import Commands
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.waiting import PauseMeter

STALE_SLACK_S = 20e-6
MAX_UNANSWERED = 4  # a drive that misses more SYNCs than this in a row has lost them, not delayed them
WALK_STEP_TIMEOUT_S = 2.0  # of the time this process ran (a stall of the host is not counted)
WALK_POLL_S = 0.005
WALK_STALL_S = 0.05  # a poll this much longer than it asked for: the host stood still
SDO_TIMEOUT_S = 1.0  # the library's 0.3 s is short for a paused host or an emulated CPU (the vcan VM)


@dataclass
class Node402:
    """One node as this master sees it: the table axes it carries (at offsets 0 and 0x800 in its
    dictionary), its cyclic codecs, statuswords, and its TPDO1s still owed (the reply matching)."""

    node_id: int
    axes: tuple[int, ...]  # the table's axes, in the node's order
    remote: canopen.RemoteNode | None = None
    statuswords: list[int] = field(default_factory=list)
    emergency: int | None = None
    unanswered: int = 0  # SYNCs sent whose TPDO1 has not come (capped)
    candidate: tuple | None = None  # a TPDO1 set aside: perhaps an older SYNC's late reply
    reply: tuple | None = None  # this SYNC's positions, once taken

    def __post_init__(self):
        self.statuswords = [0] * len(self.axes)

    def offsets(self) -> list[int]:
        return [o.AXIS_OFFSET * k for k in range(len(self.axes))]

    def plan(self, mode: int = o.MODE_CST) -> tuple:
        """The layout this master writes: TPDO1 positions on every SYNC, TPDO2 statuswords on change,
        RPDO1 torques, RPDO2 controlwords (the EDS defaults). In CSP, RPDO1 carries target positions and
        TPDO1 the torque actual value beside each position."""
        offs = self.offsets()
        tpdo1 = [i + a for a in offs for i in ((o.POSITION_ACTUAL, o.TORQUE_ACTUAL) if mode == o.MODE_CSP
                                               else (o.POSITION_ACTUAL,))]
        target = o.TARGET_POSITION if mode == o.MODE_CSP else o.TARGET_TORQUE
        return ((tpdo1, 1, 0, 0), ([o.STATUSWORD + a for a in offs], 255, 10, 100),
                ([target + a for a in offs], 255, 0, 0), ([o.CONTROLWORD + a for a in offs], 255, 0, 0))

    def build(self, cob_ids: tuple[int, int, int, int], entries: list[list[int]], signed,
              mode: int = o.MODE_CST) -> None:
        """The cyclic codecs from the saved maps (TPDO1, TPDO2, RPDO1, RPDO2)."""
        self.tpdo1, self.tpdo2, self.rpdo1, self.rpdo2 = (codec.build(c, e, signed)
                                                          for c, e in zip(cob_ids, entries))
        self.rpdo1_msg = can.Message(arbitration_id=self.rpdo1.cob_id, is_extended_id=False,
                                     data=bytearray(self.rpdo1.length))
        self.rpdo2_msg = can.Message(arbitration_id=self.rpdo2.cob_id, is_extended_id=False,
                                     data=bytearray(self.rpdo2.length))
        offs = self.offsets()
        self.pos_at = [self.tpdo1.index_of(o.POSITION_ACTUAL + a) for a in offs]
        self.status_at = [self.tpdo2.index_of(o.STATUSWORD + a) for a in offs]
        self.cw_at = [self.rpdo2.index_of(o.CONTROLWORD + a) for a in offs]
        target = o.TARGET_POSITION if mode == o.MODE_CSP else o.TARGET_TORQUE
        self.target_at = [self.rpdo1.index_of(target + a) for a in offs]  # torques, or in CSP positions
        self.report_at = [self.tpdo1.index_of(o.TORQUE_ACTUAL + a) for a in offs] if mode == o.MODE_CSP else []
        self.targets = [0] * len(self.target_at)
        self.words = [0] * len(self.cw_at)
        self.values: tuple = (0,) * len(self.tpdo1.objects)  # the latest TPDO1

    def take(self, msg: can.Message, sent_at: float, counters: dict) -> None:
        """A TPDO1 of this node after the SYNC sent at ``sent_at``. TPDO1 has no cycle counter: the node
        answers every SYNC with one, in order, so the SYNCs still unanswered are counted. After a stall
        past a timeout, the late reply to the older SYNC comes first: it is set aside, and the next TPDO1
        is this SYNC's; if none comes, the one set aside was this SYNC's after all (``settle``). A TPDO1
        received before this SYNC went out (kernel timestamp) is an old reply in any case."""
        if msg.timestamp and msg.timestamp < sent_at - STALE_SLACK_S:
            counters["stale_encoder"] += 1
            self.unanswered = max(self.unanswered - 1, 1)
            return
        values = self.tpdo1.codec.unpack_from(msg.data)
        if self.candidate is not None:
            counters["stale_encoder"] += 1  # the one set aside answered an older SYNC
        if self.unanswered > 1:
            self.unanswered -= 1
            self.candidate = values
            return
        self.unanswered = 0
        self.reply = self.values = values

    def settle(self) -> None:
        if self.reply is None and self.candidate is not None:  # no second reply came: it was ours
            self.reply, self.unanswered = self.candidate, 0
            self.values = self.reply

    def states(self) -> list[str]:
        return [o.state_of(sw) for sw in self.statuswords]


class Cia402Link(BusLink):
    def __init__(self, bus: can.BusABC, node_id: int = o.DEFAULT_NODE_ID, enc_timeout_s: float = 0.0003,
                 spin: bool = False, volts_at_rated: float = o.DEFAULT_VOLTS_AT_RATED, eds: str | None = None,
                 nodes: tuple[int, ...] = (), period_s: float = PERIOD_S, commands: Commands = Commands.VOLTS):
        """``commands``: volts (cyclic synchronous torque) or positions (cyclic synchronous position: the
        drive's own loop, the commands are target positions in counts from the start)."""
        self.nodes = [Node402(n, (axis,)) for axis, n in enumerate(nodes)] if nodes else [Node402(node_id, (0, 1))]
        super().__init__(bus, {o.SYNC_ID, o.NMT} | {o.SDO_RX + n.node_id for n in self.nodes}, self._names())
        self.mode = o.MODE_CSP if commands is Commands.POSITION else o.MODE_CST
        self.origin: tuple[int, int] | None = None
        self.enc_timeout, self.spin = enc_timeout_s, spin
        self.volts_at_rated = volts_at_rated
        self.period_us = round(period_s * 1e6)
        self.network = canopen.Network(self.bus)  # no connect(): this link owns the bus and its reads
        self.node_id = self.nodes[0].node_id
        for n in self.nodes:
            n.remote = canopen.RemoteNode(n.node_id, str(eds or eds_path(len(n.axes))))
            self.network.add_node(n.remote)
            n.remote.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
        self.sync_msg = can.Message(arbitration_id=o.SYNC_ID, is_extended_id=False, data=bytearray(1))
        self.k = 0
        self.nmt_state: str | None = None
        self.cycling = False  # between the walk up and stop(): an axis leaving Operation enabled ends the run
        self._sent_at = 0.0
        self._last_counter: int | None = None
        self._x: tuple[Node402, int]  # (node, index in its TPDO1) of each table axis (_index)
        self._y: tuple[Node402, int]
        self._take_bound = self._take  # bound once: the cycle allocates no method object

    @property
    def statuswords(self) -> list[int]:
        return [sw for n in self.nodes for sw in n.statuswords]

    @property
    def emergency(self) -> int | None:
        return next((n.emergency for n in self.nodes if n.emergency), None)

    # -- configuration (the canopen library, its notifier running) ---------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        notifier = can.Notifier(self.bus, self.network.listeners, 0.05)
        try:
            for n in self.nodes:
                self._configure(n, timeout_s)
            self._index()
            self._walk((o.CW_SHUTDOWN, o.READY_TO_SWITCH_ON), (o.CW_SWITCH_ON, o.SWITCHED_ON),
                       (o.CW_ENABLE_OPERATION, o.OPERATION_ENABLED))
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveFault(f"CiA 402 node {self._ids()}: SDO failed: {exc}") from None
        finally:
            notifier.stop()
        self.drain()
        self.heard()
        self.cycling = True

    def _ids(self) -> str:
        return ",".join(str(n.node_id) for n in self.nodes)

    def _configure(self, n: Node402, timeout_s: float) -> None:
        node, nid = n.remote, n.node_id
        assert node is not None
        booted = threading.Event()
        self.network.subscribe(o.HEARTBEAT + nid, lambda cob, data, ts: booted.set() if data[:1] == b"\0" else None)
        self.network.subscribe(o.EMCY_BASE + nid, lambda cob, data, ts: self._on_emcy_config(n, data))
        node.nmt.send_command(o.NMT_RESET_COMMUNICATION)
        if not booted.wait(timeout_s):
            how = f"--nodes {self._ids()}" if len(self.nodes) > 1 else f"--node-id {nid}"
            raise DriveFault(f"no CiA 402 device answered NMT reset communication as node {nid} within {timeout_s:g} "
                             f"s (is firmware-sim --profile cia402 {how}, or the drive, on this bus?)")
        device_type = node.sdo[0x1000].raw
        if device_type & 0xFFFF != 402:
            raise DriveFault(f"node {nid}: device type 0x{device_type:08X} is not a CiA 402 drive (0x1000)")
        for k, off in enumerate(n.offsets()):
            modes = node.sdo[o.SUPPORTED_DRIVE_MODES + off].raw
            if not modes & o.MODE_BITS[self.mode]:
                name = "position" if self.mode == o.MODE_CSP else "torque"
                raise DriveFault(f"node {nid} axis {k + 1}: no cyclic synchronous {name} in 0x6502 "
                                 f"(0x{modes:08X})")
        try:
            node.sdo[0x1006].raw = self.period_us
        except canopen.SdoAbortedError as exc:
            raise DriveFault(f"node {nid}: refuses the cycle period {self.period_us} us (0x1006): {exc}") from None
        node.sdo[0x1019].raw = o.SYNC_OVERFLOW
        for off in n.offsets():
            node.sdo[o.MODES + off].raw = self.mode
        self._layout(n)
        node.nmt.state = "OPERATIONAL"
        self.nmt_state = "OPERATIONAL"

    def _layout(self, n: Node402) -> None:
        """Write the PDO layout that fits the bus (docs/cia402.md) by SDO, and build the cyclic codecs."""
        node = n.remote
        assert node is not None
        node.tpdo.read(from_od=False)
        node.rpdo.read(from_od=False)
        pdos = (node.tpdo[1], node.tpdo[2], node.rpdo[1], node.rpdo[2])
        for pdo, (indices, trans, inhibit, event_ms) in zip(pdos, n.plan(self.mode)):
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
        n.build(tuple(p.cob_id for p in pdos),
                [[codec.entry(v.index, len(v.od), v.subindex) for v in p.map] for p in pdos],
                codec.signed_in(node.object_dictionary), self.mode)

    def _index(self) -> None:
        """Where each table axis's position comes from, and the IDs this link sends and expects."""
        for n in self.nodes:
            for axis, at in zip(n.axes, n.pos_at):
                if axis == 0:
                    self._x = (n, at)
                else:
                    self._y = (n, at)
        self.own_ids = {o.SYNC_ID, o.NMT} | {i for n in self.nodes for i in
                                             (n.rpdo1.cob_id, n.rpdo2.cob_id, o.SDO_RX + n.node_id)}
        self.rpdo2 = {n.rpdo2.cob_id: n for n in self.nodes}
        if self.guard is not None:
            self.guard.set_own_ids(self.own_ids)
            self.guard.names.update(self._names())
        self.by_tpdo1 = {n.tpdo1.cob_id: n for n in self.nodes}
        self.known: dict[int, tuple[Node402, int]] = {}
        for n in self.nodes:
            self.known.update({n.tpdo1.cob_id: (n, n.tpdo1.length), n.tpdo2.cob_id: (n, n.tpdo2.length),
                               o.EMCY_BASE + n.node_id: (n, 8), o.HEARTBEAT + n.node_id: (n, 1),
                               o.SDO_TX + n.node_id: (n, 8)})

    def _names(self) -> dict[int, str]:
        names = {o.SYNC_ID: "SYNC", o.NMT: "NMT"}
        for n in self.nodes:
            names[o.SDO_RX + n.node_id] = f"SDO request to node {n.node_id}"
            for k, pdo in ((1, getattr(n, "rpdo1", None)), (2, getattr(n, "rpdo2", None))):
                if pdo is not None:
                    names[pdo.cob_id] = f"RPDO{k} of node {n.node_id}"
        return names

    def _stop_request(self, msg: can.Message) -> bool:
        """Controlwords that only stop (quick stop, disable voltage): an e-stop from another terminal."""
        n = self.rpdo2.get(msg.arbitration_id)
        if n is None or msg.dlc != n.rpdo2.length:
            return False
        words = n.rpdo2.codec.unpack_from(msg.data)
        return all(words[at] in (o.CW_QUICK_STOP, o.CW_DISABLE_VOLTAGE) for at in n.cw_at)

    def _on_emcy_config(self, n: Node402, data) -> None:
        if len(data) == 8 and int.from_bytes(data[:2], "little"):
            n.emergency = int.from_bytes(data[:2], "little")

    def _walk(self, *steps) -> None:
        """The 402 walk: each controlword until every statusword (TPDO2) shows its state."""
        for word, want in steps:
            if not self._wait_state(word, want, WALK_STEP_TIMEOUT_S):
                if self.emergency:
                    raise DriveFault(self._emcy_text(self.emergency))
                raise DriveFault(f"node {self._ids()}: axes in {self._states()} after controlword 0x{word:02X}, "
                                 f"not {want}")

    def _states(self) -> str:
        return " / ".join(o.state_of(sw) for sw in self.statuswords)

    def _wait_state(self, word: int, want: str, timeout_s: float, listen=None) -> bool:
        """Send every controlword ``word`` (again every 100 ms) until every axis is in ``want``, for
        ``timeout_s`` of the time this process ran: a stall of the host (or of the VM the rig runs in) stops
        the node too, and is not the node's silence."""
        stalls = PauseMeter(WALK_STALL_S)
        now = time.perf_counter()
        end, resend = now + timeout_s, 0.0
        while stalls.running(now) < end:
            before, now = now, time.perf_counter()
            stalls.gap(WALK_POLL_S, now - before)
            if now >= resend:
                self._send_controlwords(word)
                resend = now + 0.1
            if listen is None:  # the notifier runs: read the library's copy of TPDO2
                time.sleep(WALK_POLL_S)
                for n in self.nodes:
                    assert n.remote is not None
                    n.statuswords = [n.remote.tpdo[2].map[at].raw for at in n.status_at]
            else:
                listen(WALK_POLL_S)
            sw = self.statuswords
            if all(o.state_of(s) == want for s in sw):
                return True
            if want != o.FAULT and any(o.state_of(s) == o.FAULT for s in sw) and word != o.CW_FAULT_RESET:
                return False
        return False

    def _send_controlwords(self, word: int) -> None:
        for n in self.nodes:
            for at in n.cw_at:
                n.words[at] = word
            n.rpdo2.codec.pack_into(n.rpdo2_msg.data, 0, *n.words)
            self.bus.send(n.rpdo2_msg)

    def _emcy_text(self, code: int) -> str:
        return f"drive emergency 0x{code:04X}: {o.ERROR_TEXT.get(code, 'see the drive manual')}"

    # -- the cycle (ours: struct codecs, no library) ---------------------------------------------------
    def _other(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        entry = self.known.get(fid)
        if entry is not None:
            self.heard()
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.counters["unknown_ids"] += 1
            return
        if fid in self.own_ids:  # the guard beneath dropped this link's echoes: another node sent it
            self.foreign(msg, self.guard.name(fid) if self.guard else f"0x{fid:03X}", self._stop_request(msg))
            return
        if entry is None:
            self.counters["unknown_ids"] += 1
            return
        n, want = entry
        if msg.dlc != want:
            self.counters["wrong_lengths"] += 1
        elif fid == n.tpdo2.cob_id:
            values = n.tpdo2.codec.unpack_from(msg.data)
            n.statuswords = [values[at] for at in n.status_at]
            if any(sw & o.SW_FAULT for sw in n.statuswords):
                raise DriveFault(f"drive fault: axes {self._states()}"
                                 + (f"; {self._emcy_text(self.emergency)}" if self.emergency else ""))
            if self.cycling and any(o.state_of(sw) != o.OPERATION_ENABLED for sw in n.statuswords):
                raise DriveFault(f"drive left Operation enabled: axes {self._states()}")
        elif fid == o.EMCY_BASE + n.node_id:
            code = int.from_bytes(msg.data[:2], "little")
            if code and not msg.data[2] & o.ERROR_REGISTER_GENERIC:  # CiA 301: an error sets bit 0 of 0x1001
                self.mark_suspect(f"EMCY 0x{code:04X} with error register 0x{msg.data[2]:02X} (bit 0 clear)", msg)
            elif code:
                n.emergency = code
                raise DriveFault(self._emcy_text(code) + (f" (node {n.node_id})" if len(self.nodes) > 1 else ""))
        elif fid == n.tpdo1.cob_id:  # a reply that came after its cycle gave up waiting
            self.counters["stale_encoder"] += 1
            n.unanswered = max(n.unanswered - 1, 0)

    def _sync(self, counter: int, timeout_s: float):
        if self._last_counter is not None:  # the loop's slots (strict real time skips the ones it missed)
            self.k += (counter - self._last_counter) % 256 or 1
        self._last_counter = counter
        self.sync_msg.data[0] = self.k % o.SYNC_OVERFLOW + 1
        self._sent_at = time.time()
        self.bus.send(self.sync_msg)
        for n in self.nodes:
            n.unanswered = min(n.unanswered + 1, MAX_UNANSWERED)
            n.candidate = n.reply = None
        reply = receive_reply(self.bus.recv, timeout_s, self.spin, self._take_bound)
        if reply is None:
            for n in self.nodes:
                n.settle()
            reply = self._positions()
        if reply is None:
            self.counters["encoder_timeouts"] += 1
        return reply

    def _positions(self):
        (nx, ax), (ny, ay) = self._x, self._y
        if nx.reply is None or ny.reply is None:
            return None
        if self.origin is None:
            self.origin = nx.reply[ax], ny.reply[ay]
        return nx.reply[ax], ny.reply[ay]

    def _take(self, msg: can.Message):
        """Both positions once every node's TPDO1 answering this SYNC came; any other frame is handled."""
        n = self.by_tpdo1.get(msg.arbitration_id)
        if n is None or msg.dlc != n.tpdo1.length or msg.is_extended_id:
            self._other(msg)
            return None
        self.heard()
        n.take(msg, self._sent_at, self.counters)
        return self._positions()

    def _command(self, counter: int, ux: float, uy: float):
        """Target torques in per mille of rated (1 per mille = 10 mV at the default scale); the returned
        values are the volts the drive applies. In CSP: target positions (counts from the start); the
        returned values are the torques the drive reported in its latest TPDO1."""
        if self.mode == o.MODE_CSP:
            return self._targets(int(ux), int(uy))
        self.count_clamped(ux, uy)
        tx = o.volts_to_per_mille(ux, self.volts_at_rated)
        ty = o.volts_to_per_mille(uy, self.volts_at_rated)
        for n in self.nodes:
            for axis, at in zip(n.axes, n.target_at):
                n.targets[at] = ty if axis else tx
            n.rpdo1.codec.pack_into(n.rpdo1_msg.data, 0, *n.targets)
            self.bus.send(n.rpdo1_msg)
        return o.per_mille_to_volts(tx, self.volts_at_rated), o.per_mille_to_volts(ty, self.volts_at_rated)

    def _targets(self, x: int, y: int):
        origin = self.origin or (0, 0)
        reported = [0.0, 0.0]
        for n in self.nodes:
            for axis, at, rep in zip(n.axes, n.target_at, n.report_at):
                n.targets[at] = origin[axis] + (y if axis else x)
                reported[axis] = o.per_mille_to_volts(n.values[rep], self.volts_at_rated)
            n.rpdo1.codec.pack_into(n.rpdo1_msg.data, 0, *n.targets)
            self.bus.send(n.rpdo1_msg)
        return reported[0], reported[1]

    # -- session ---------------------------------------------------------------------------------------
    def send_state_command(self, command: int) -> None:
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
        """Walk every axis down (disable operation, shutdown, disable voltage), then NMT pre-operational."""
        self.cycling = False
        try:
            for word, want in ((o.CW_DISABLE_OPERATION, o.SWITCHED_ON), (o.CW_SHUTDOWN, o.READY_TO_SWITCH_ON),
                               (o.CW_DISABLE_VOLTAGE, o.SWITCH_ON_DISABLED)):
                if any(o.state_of(sw) == o.FAULT for sw in self.statuswords):
                    break
                self._wait_state(word, want, 0.5, listen=self._listen)
            for n in self.nodes:
                assert n.remote is not None
                n.remote.nmt.send_command(o.NMT_PRE_OPERATIONAL)
            self.nmt_state = "PRE-OPERATIONAL"
        except (can.CanError, OSError):
            pass

    def drive_report(self) -> dict:
        report: dict = {"profile": "cia402", "nmt": self.nmt_state,
                  "axes": [o.state_of(sw) for sw in self.statuswords],
                  "statuswords": [f"0x{sw:04X}" for sw in self.statuswords],
                  "emergency": None if not self.emergency else f"0x{self.emergency:04X}",
                  "heartbeat_rtt_max_us": None}
        if len(self.nodes) > 1:
            report["nodes"] = [n.node_id for n in self.nodes]
        else:
            report["node_id"] = self.node_id
        return report
