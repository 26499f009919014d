"""The bus as the console hears it: a listener that never sends, in a thread of the console's process.

Per frame it counts bits for the load (can-utils canbusload's worst case, ``hilservo.shared.busload``) and
decodes only what says how the drive is: the DBC's DRIVE_STATE and EMERGENCY, or a CiA 402 node's
statuswords (TPDO2) and EMCY. Whatever else is on the bus is counted and left alone; nothing a frame holds
can stop the thread. A listener that falls a second behind the bus skips its queue and goes on from the
present (``RESYNC_BEHIND_S``): the page shows the drive as it is, never a backlog's history.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

from hilservo.shared.busload import worst_case_bits
from hilservo.shared.cia402 import objects as o
from hilservo.shared.profiles import DBC, Cia402Profile, DbcProfile, Profile
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import BusSpec, kernel_drops, open_bus, set_receive_buffer

LOAD_WINDOW_S = 1.0
RECEIVE_BUFFER_BYTES = 16 << 20  # about 40 000 frames queued, 5 s of the rig's bus: a console that lags catches up
# a frame taken this long after it was on the bus: what is queued behind it is history, and a buffer that
# fills drops the newest frames (the drive's last word when a run ends), so the monitor reopens its bus and
# goes on from the present. Well inside the 5 s the buffer holds.
RESYNC_BEHIND_S = 1.0
THREAD_NAME = b"console-bus"  # as top -H and /proc/PID/task/TID/comm show the listener
_LIBC_NAME = ctypes.util.find_library("c")
_LIBC = ctypes.CDLL(_LIBC_NAME, use_errno=True) if _LIBC_NAME else None
PR_SET_NAME = 15


@dataclass
class DriveView:
    """The drive's last word on the bus."""

    state: str = "UNKNOWN"
    fault: str = ""
    deadline_misses: int | None = None
    emergencies: int = 0
    last_emergency: str = ""
    heard_s: float | None = None  # monotonic time of the last frame from the drive
    axes: dict[int, str] = field(default_factory=dict)  # CiA 402: node -> state of its statusword(s)
    nmt: dict[int, str] = field(default_factory=dict)  # CiA 402: node -> NMT state of its heartbeat


class BusMonitor:
    """Listen on ``spec`` until ``close``; ``snapshot()`` is safe from any thread."""

    def __init__(self, spec: BusSpec, profile: Profile = DBC, bitrate: int = 1_000_000):
        self.spec, self.profile, self.bitrate = spec, profile, bitrate
        self.view = DriveView()
        self.frames = 0
        self.malformed = 0
        self._bits: deque[tuple[float, int]] = deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        p = default_protocol()
        self._p = p
        self._handlers: dict[int, Callable[[bytes, int], None]] = {}
        self.set_profile(profile)
        self.resyncs = 0  # times it skipped the queue to the present
        self._bus = self._open()
        self._offset = float("inf")  # the least (now - frame's stamp) seen: the stamps' clock against ours
        self._drops: tuple[float, int | None] = (0.0, None)
        self._dropped_before = 0  # kernel drops of the sockets that resyncs closed
        self._thread = threading.Thread(target=self._run, name="console-bus", daemon=True)
        self._thread.start()

    def set_profile(self, profile: Profile) -> None:
        """Decode as ``profile`` speaks from now on (the console follows the run it starts)."""
        handlers = self._handlers_of[type(profile)](self, profile)
        with self._lock:
            self.profile, self._handlers = profile, handlers
            self.view = DriveView()

    def _dbc_handlers(self, profile: Profile) -> dict[int, Callable[[bytes, int], None]]:
        p = self._p
        return {p.drive_state.frame_id: self._drive_state, p.emergency.frame_id: self._emergency}

    def _cia402_handlers(self, profile: Profile) -> dict[int, Callable[[bytes, int], None]]:
        handlers: dict[int, Callable[[bytes, int], None]] = {}
        for n in profile.nodes or (profile.node_id,):
            handlers[o.TPDO2 + n] = self._statuswords
            handlers[o.EMCY_BASE + n] = self._emcy
            handlers[o.HEARTBEAT + n] = self._heartbeat
        return handlers

    _handlers_of: ClassVar[dict] = {DbcProfile: _dbc_handlers, Cia402Profile: _cia402_handlers}  # by profile

    def _open(self):
        bus = open_bus(self.spec)
        set_receive_buffer(bus, RECEIVE_BUFFER_BYTES)
        return bus

    def _resync(self) -> None:
        """Drop the queue (history by now) with the socket that holds it and listen again from the present."""
        old = self._bus
        try:
            bus = self._open()
        except Exception:  # the bus cannot be opened again just now: go on with the queue
            return
        dropped = kernel_drops(old)
        with self._lock:
            self._bus, self.resyncs = bus, self.resyncs + 1
            self._dropped_before += dropped or 0
            self._drops = (0.0, None)
        old.shutdown()

    def _run(self) -> None:
        if _LIBC is not None and hasattr(_LIBC, "prctl"):
            _LIBC.prctl(PR_SET_NAME, THREAD_NAME)
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(0.2)
            except Exception:  # a bus that went away: say so in the view, keep the console up
                self.view.state = "NO BUS"
                time.sleep(0.5)
                continue
            if msg is None:
                continue
            now = time.monotonic()
            late = time.time() - msg.timestamp
            self._offset = min(self._offset, late)  # a clock of the interface's own, not ours: its offset
            with self._lock:
                self.frames += 1  # the load by when the frame was on the bus, not when this thread got to it
                self._bits.append((msg.timestamp, worst_case_bits(msg.dlc, msg.is_extended_id)))
                handler = self._handlers.get(msg.arbitration_id)
                if handler is not None and not msg.is_extended_id:
                    try:
                        handler(bytes(msg.data), msg.arbitration_id)
                        self.view.heard_s = now
                    except (ValueError, KeyError, IndexError):
                        self.malformed += 1
            if late - self._offset > RESYNC_BEHIND_S:
                self._resync()

    def _drive_state(self, data: bytes, cob_id: int) -> None:
        if len(data) != self._p.drive_state.length:
            raise ValueError(f"DRIVE_STATE of {len(data)} bytes")
        state, reason, misses, _rtt = self._p.drive_state.decode(data)
        self.view.state = self._p.state_name(int(state))
        self.view.fault = self._reason(int(reason)) if int(reason) else ""
        self.view.deadline_misses = int(misses)

    def _emergency(self, data: bytes, cob_id: int) -> None:
        if len(data) != self._p.emergency.length:
            raise ValueError(f"EMERGENCY of {len(data)} bytes")
        reason, _state, counter = self._p.emergency.decode(data)
        self.view.emergencies += 1
        self.view.last_emergency = f"{self._reason(int(reason))} at SYNC {int(counter)}"

    def _reason(self, code: int) -> str:
        return self._p.reason_name(code)

    def _statuswords(self, data: bytes, cob_id: int) -> None:
        node = cob_id - o.TPDO2
        words = [int.from_bytes(data[i:i + 2], "little") for i in range(0, len(data) - 1, 2)]
        if not words:
            raise ValueError("empty TPDO2")
        states = [o.state_of(w) for w in words]
        self.view.axes[node] = "/".join(states)
        all_states = [s for v in self.view.axes.values() for s in v.split("/")]
        self.view.state = next((s for s in (o.FAULT, o.FAULT_REACTION_ACTIVE, o.QUICK_STOP_ACTIVE)
                                if s in all_states), all_states[0] if len(set(all_states)) == 1 else "MIXED")

    def _heartbeat(self, data: bytes, cob_id: int) -> None:
        """CiA 301 heartbeat: the NMT state, shown until a statusword says more."""
        if not data:
            raise ValueError("empty heartbeat")
        nmt = {0: "BOOTUP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}.get(data[0] & 0x7F)
        if nmt is None:
            raise ValueError(f"heartbeat state {data[0]}")
        self.view.nmt[cob_id - o.HEARTBEAT] = nmt
        if not self.view.axes:
            self.view.state = f"NMT {nmt}"

    def _emcy(self, data: bytes, cob_id: int) -> None:
        if len(data) < 3:
            raise ValueError("short EMCY")
        code, register = int.from_bytes(data[:2], "little"), data[2]
        self.view.emergencies += 1
        self.view.last_emergency = f"node {cob_id - o.EMCY_BASE}: 0x{code:04X} (error register 0x{register:02X})"
        self.view.fault = "" if code == 0 else f"0x{code:04X}"

    def snapshot(self) -> dict:
        now, wall = time.monotonic(), time.time()
        with self._lock:
            if now - self._drops[0] > 1.0:
                dropped = kernel_drops(self._bus)
                self._drops = (now, None if dropped is None else dropped + self._dropped_before)
            # the second before the newest frame heard: the load is right even while this thread lags
            newest = self._bits[-1][0] if self._bits else wall
            while self._bits and self._bits[0][0] < min(newest, wall) - LOAD_WINDOW_S:
                self._bits.popleft()
            bits = sum(b for _, b in self._bits)
            behind = round(max(0.0, wall - newest), 3) if self._bits and wall - newest < LOAD_WINDOW_S * 5 else None
            v = self.view
            heard = None if v.heard_s is None else round(now - v.heard_s, 3)
            return {"state": v.state, "fault": v.fault, "deadline_misses": v.deadline_misses,
                    "emergencies": v.emergencies, "last_emergency": v.last_emergency, "drive_heard_s_ago": heard,
                    "axes": {str(k): s for k, s in v.axes.items()}, "nmt": {str(k): s for k, s in v.nmt.items()},
                    "profile": self.profile.name, "frames": self.frames,
                    "frames_per_s": round(len(self._bits) / LOAD_WINDOW_S), "malformed": self.malformed,
                    "kernel_drops": self._drops[1], "resyncs": self.resyncs, "behind_s": behind,
                    "bitrate": self.bitrate,
                    "bus_load": round(bits / (self.bitrate * LOAD_WINDOW_S), 4)}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._bus.shutdown()
