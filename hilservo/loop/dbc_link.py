"""The DBC profile's link: SYNC / ENCODER / DAC_COMMAND over a python-can bus, with the compiled codec of
``dbc/hilservo.dbc`` and reused messages (the cycle allocates no frame).

What it reports as the drive's comes from frames it has reason to believe are the drive's: an EMERGENCY
whose cycle counter is not one of the latest SYNCs', a DRIVE_STATE whose deadline-miss counter runs back or
jumps further than the cycles since the previous one allow, or that claims FAULT without the EMERGENCY a
drive sends first, is suspect (counted and kept with its bytes), not the drive's word.

A FAULT is never dismissed for good: a drive that fell behind (its process starved while the SYNCs queued)
names a SYNC long past in its EMERGENCY, and a lost EMERGENCY leaves only the heartbeat. The drive sends
its EMERGENCY and a FAULT heartbeat together and then repeats the heartbeat, so a suspect EMERGENCY that
an in-sequence FAULT heartbeat of the same reason follows, or two such heartbeats in a row, end the run
as the drive's fault. A one-off spoof does not repeat, and the drive's own next heartbeat clears it."""

from __future__ import annotations

import time

import can

from hilservo.loop.link import BusLink, DriveFault, receive_reply
from hilservo.shared.codes import (
    CMD_DISABLE,
    CMD_ENABLE,
    CMD_ESTOP,
    CMD_FAULT_RESET,
    DISABLED,
    ENABLED,
    FAULT,
)
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.protocol import Protocol

EMCY_COUNTER_WINDOW = 16  # an EMERGENCY names the latest SYNC the drive saw: one of the last few sent
MISSES_SLACK = 16  # a DRIVE_STATE's deadline misses may grow by one a cycle (SYNCs sent or periods elapsed)


class DbcLink(BusLink):
    """SYNC / ENCODER / DAC_COMMAND over a python-can bus with the compiled codec and reused messages."""

    def __init__(self, bus: can.BusABC, protocol: Protocol, enc_timeout_s: float, spin: bool = False,
                 period_s: float = PERIOD_S):
        """``spin``: poll for the ENCODER frame without blocking. On a virtual machine a blocked process
        takes tens of microseconds to wake up; polling takes that out of the round trip."""
        self.p = protocol
        super().__init__(bus, {protocol.sync.frame_id, protocol.dac.frame_id, protocol.control_command.frame_id},
                         {m.frame_id: m.name for m in protocol.messages.values()})
        self.period_s = period_s
        self.enc_timeout = enc_timeout_s
        self.spin = spin
        self.sync_msg = can.Message(arbitration_id=protocol.sync.frame_id, is_extended_id=False,
                                    data=bytearray(protocol.sync.length))
        self.dac_msg = can.Message(arbitration_id=protocol.dac.frame_id, is_extended_id=False,
                                   data=bytearray(protocol.dac.length))
        self.enc_id, self.enc_len = protocol.encoder.frame_id, protocol.encoder.length
        self.state_id = protocol.drive_state.frame_id
        self.emcy_id = protocol.emergency.frame_id
        self.control_id = protocol.control_command.frame_id
        self.stop_commands = {bytes(protocol.control_command.encode(c)) for c in (CMD_ESTOP, CMD_DISABLE)}
        self.known_lengths = {m.frame_id: m.length for m in protocol.messages.values()}
        self.valid_states = set(protocol.states.values())
        self.valid_reasons = set(protocol.fault_reasons.values())
        self.drive_state: tuple | None = None  # (state, reason, deadline_misses, rtt_max_us): the last heartbeat
        self.emergency: tuple | None = None
        self.syncs = 0  # SYNCs sent
        self._recent = [-1] * EMCY_COUNTER_WINDOW  # the counters of the latest SYNCs sent (a skip jumps them)
        self._believed_at = (0, 0.0)  # SYNCs sent and the time at the latest believed DRIVE_STATE
        self.heartbeat_rtt_max_us = 0.0
        self._claimed: tuple | None = None  # a suspect EMERGENCY, until the drive's heartbeat confirms or clears it
        self._held_fault: int | None = None  # the reason of an in-sequence FAULT heartbeat not yet confirmed
        self._counter = 0
        self._take = self._encoder  # bound once: the cycle allocates no method object

    # -- frames --------------------------------------------------------------------------------------
    def _other(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        want = self.known_lengths.get(fid)
        if want is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.counters["unknown_ids"] += 1
        elif fid in self.own_ids:  # the guard beneath dropped this link's echoes: another node sent it
            self.foreign(msg, self.p.by_id[fid].name, fid == self.control_id and bytes(msg.data) in self.stop_commands)
        elif msg.dlc != want:
            self.counters["wrong_lengths"] += 1
        elif fid == self.state_id:
            self._on_drive_state(msg)
        elif fid == self.emcy_id:
            emcy = self.p.emergency.decode(msg.data)
            if emcy[0] not in self.valid_reasons or emcy[0] == 0 or emcy[1] != FAULT:
                self.counters["bad_payloads"] += 1
                return
            if self.syncs and emcy[2] not in self._recent:
                self.mark_suspect(f"EMERGENCY names SYNC {emcy[2]}, none of the last {EMCY_COUNTER_WINDOW} sent "
                                  f"(the latest {self._counter})", msg)
                self._claimed = emcy
                return
            self.heard()
            self.emergency = emcy
            raise DriveFault(f"drive emergency: {self.p.reason_name(self.emergency[0])}")
        else:
            self.heard()
            self.counters["stale_encoder"] += 1

    def _on_drive_state(self, msg: can.Message) -> None:
        state = self._believed(msg, cycling=True)
        if state is None:
            return
        if state[0] == FAULT:
            reason = self.p.reason_name(state[1])
            if self._claimed is not None and self._claimed[0] == state[1]:
                self.emergency = self._claimed
                raise DriveFault(f"drive emergency: {reason} (it named SYNC {self._claimed[2]}, the drive was "
                                 f"behind; its FAULT heartbeat confirms it)")
            if self._held_fault == state[1]:
                raise DriveFault(f"drive fault: {reason} (two FAULT heartbeats; its EMERGENCY was not heard)")
            raise DriveFault(f"drive fault: {reason}")
        rtt = state[3]
        if rtt < 1020 and rtt > self.heartbeat_rtt_max_us:
            self.heartbeat_rtt_max_us = rtt

    def _believed(self, msg: can.Message, cycling: bool) -> tuple | None:
        """The DRIVE_STATE's (state, reason, deadline misses, rtt) if it is the drive's word, else None (a
        bad payload, or suspect: its misses run back or jump further than the cycles since the previous
        one allow; while cycling, a FAULT without the EMERGENCY a drive sends first)."""
        state = self.p.drive_state.decode(msg.data)
        if state[0] not in self.valid_states or state[1] not in self.valid_reasons:
            self.counters["bad_payloads"] += 1  # values outside the DBC's tables: not a drive's frame
            return None
        now = time.perf_counter()
        if self.drive_state is not None and self.syncs:
            syncs, t = self._believed_at
            allowed = max(self.syncs - syncs, (now - t) / self.period_s) + MISSES_SLACK
            grew = (state[2] - self.drive_state[2]) % 65536
            why = None
            if grew > allowed:
                why = f"deadline misses {self.drive_state[2]} -> {state[2]} in {self.syncs - syncs} cycles"
            if cycling and state[0] == FAULT:
                # confirmed, it is the drive's, whatever its misses: a drive behind on its SYNCs missed them all;
                # else suspect (a drive sends its EMERGENCY first, and that ended the run)
                confirmed = self._confirms(state[1])
                self._held_fault = state[1]
                why = None if confirmed else why or "FAULT without the drive's EMERGENCY"
            if why is not None:
                self.mark_suspect(why, msg)
                return None
        if state[0] != FAULT:  # the drive's word that it is not faulted: what claimed so was not the drive
            self._claimed = self._held_fault = None
        self.last_drive_frame = now
        self._believed_at = (self.syncs, now)
        self.drive_state = state
        return state

    def _confirms(self, reason: int) -> bool:
        """An in-sequence FAULT heartbeat confirms a suspect EMERGENCY, or the previous such heartbeat, of
        the same reason."""
        return (self._claimed is not None and self._claimed[0] == reason) or self._held_fault == reason

    def _sync(self, counter: int, timeout_s: float):
        self.sync_msg.data[0] = counter
        self._counter = counter
        self._recent[self.syncs % EMCY_COUNTER_WINDOW] = counter  # counters 0-255: no allocation
        self.syncs += 1
        self.bus.send(self.sync_msg)
        reply = receive_reply(self.bus.recv, timeout_s, self.spin, self._take)
        if reply is None:
            self.counters["encoder_timeouts"] += 1
        return reply

    def _encoder(self, msg: can.Message):
        """The positions if ``msg`` is this cycle's ENCODER frame; any other frame is handled and None."""
        if msg.arbitration_id == self.enc_id and msg.dlc == self.enc_len and not msg.is_extended_id:
            self.heard()
            c, x, y = self.p.encoder.decode(msg.data)
            if c == self._counter:
                return x, y
            self.counters["stale_encoder"] += 1
        else:
            self._other(msg)
        return None

    def _command(self, counter: int, ux: float, uy: float):
        """DAC_COMMAND ``counter``; values beyond the DAC's +-10 V are clamped by the codec and counted; the
        returned values are what the drive receives."""
        self.count_clamped(ux, uy)
        data = self.p.dac.encode_into(self.dac_msg.data, counter, ux, uy)
        self.bus.send(self.dac_msg)
        _, qx, qy = self.p.dac.decode(data)
        return qx, qy

    # -- session -------------------------------------------------------------------------------------
    def send_state_command(self, command: int) -> None:
        msg = can.Message(arbitration_id=self.p.control_command.frame_id, is_extended_id=False,
                          data=self.p.control_command.encode(command))
        self.bus.send(msg)

    def wait_state(self, want: int, timeout_s: float, resend: int | None = None, settled: tuple[int, ...] = ()) -> bool:
        """Wait for a heartbeat in state ``want`` (or one of ``settled``), re-sending ``resend`` every 100 ms."""
        end = time.perf_counter() + timeout_s
        next_send = 0.0
        while time.perf_counter() < end:
            now = time.perf_counter()
            if resend is not None and now >= next_send:
                self.send_state_command(resend)
                next_send = now + 0.1
            msg = self.bus.recv(0.02)
            if msg is None or msg.arbitration_id != self.state_id or msg.dlc != self.p.drive_state.length:
                continue
            state = self._believed(msg, cycling=False)
            if state is None:
                continue
            if state[0] == want or state[0] in settled:
                return True
            if state[0] == FAULT and want == ENABLED:
                raise DriveFault(f"drive is in FAULT ({self.p.reason_name(state[1])}); "
                                 f"clear it with 'hilservo reset'")
        return False

    def start(self, timeout_s: float = 10.0) -> None:
        if not self.wait_state(ENABLED, timeout_s, resend=CMD_ENABLE):
            raise DriveFault(f"no drive answered ENABLE within {timeout_s:g} s "
                             f"(is firmware-sim running on this bus?)")
        self.drain()
        self.heard()

    def stop(self) -> None:
        """DISABLE until the drive says DISABLED; a drive in FAULT has its outputs off already (an e-stop,
        a limit): that ends the wait too, rather than the 2 s in which DISABLE could never take."""
        if self.drive_state is not None and self.drive_state[0] == FAULT:
            return
        try:
            self.wait_state(DISABLED, 2.0, resend=CMD_DISABLE, settled=(FAULT,))
        except DriveFault:
            pass

    def drive_report(self) -> dict:
        report = {}
        if self.drive_state is not None:
            report = {"state": self.p.state_name(self.drive_state[0]),
                      "fault_reason": self.p.reason_name(self.drive_state[1]),
                      "deadline_misses_mod_65536": self.drive_state[2]}
        report["heartbeat_rtt_max_us"] = self.heartbeat_rtt_max_us
        return report


def terminal_command(bus: can.BusABC, profile, which: str) -> bool:
    """``Profile.state_command`` of the DBC profile: CONTROL_COMMAND ``which`` until a heartbeat confirms it."""
    command, want = {"estop": (CMD_ESTOP, FAULT), "reset": (CMD_FAULT_RESET, DISABLED),
                     "disable": (CMD_DISABLE, DISABLED)}[which]
    return profile.link(bus, 0.1, False).wait_state(want, 1.0, resend=command)
