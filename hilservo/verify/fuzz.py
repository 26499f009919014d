"""A third process on the rig's bus: random, mutated and spoofed frames thrown at a running drive and a running
controller (``tools/fuzz-bus``, the foreign-frame rows of docs/faults.md).

``frames(kind, rng, profile)`` makes them:

- ``random``: any 11-bit ID (a third of them the rig's own), any length, any bytes;
- ``spoof-dac``: well-formed commands of +5 V on both axes (DBC: DAC_COMMAND with guessed counters; CiA 402:
  RPDO1 target torques of 500 per mille);
- ``spoof-heard`` (DBC): a spoofer that listens: each DAC_COMMAND of +5 V carries the counter of the SYNC it
  heard just before, so it lands in the open cycle, as one of a second master would;
- ``mutate``: the profile's own frames, well formed, then one thing wrong (a bit flipped, a byte cut or
  added, the ID off by one);
- ``cia402``: what a CANopen master may send a device: SDO requests of every command specifier, among them
  writes to the PDO mappings and communication parameters, the controlword and the mode; NMT commands.

``round_(...)`` runs one: firmware-sim and a recorder as children, ``hilservo run`` (paced) as a third
child, and, once the table moves, this process throwing frames at ``rate_hz`` until the run ends. Its
record says what was thrown, whether both processes lived (no traceback; firmware-sim answers its stop),
how the run ended, and, in the DBC profile, whether any command outside the protocol's rules was applied
(truth.csv against the controller's own log, cycle by cycle, ``faults.applied_commands_check``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import threading
import time
from pathlib import Path

import can

from hilservo.shared.cia402 import objects as o
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.profiles import DBC, Cia402Profile, DbcProfile, Profile
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import BusSpec, open_bus

KINDS = ("random", "spoof-dac", "spoof-heard", "mutate", "cia402")
SDO_INDEXES = (0x1006, 0x1016, 0x1017, 0x1019, 0x1400, 0x1401, 0x1600, 0x1601, 0x1800, 0x1801, 0x1A00, 0x1A01,
               0x6040, 0x6060, 0x6071, 0x607A, 0x60FF, 0x6065, 0x2100, 0x1000, 0x1018, 0x9999)


class DbcFrames:
    """The DBC profile's frames, for the kinds that speak a profile."""

    drive_args: tuple[str, ...] = ()

    def __init__(self, profile: Profile):
        self.p = default_protocol()

    def ids(self) -> list[int]:
        return [m.frame_id for m in self.p.messages.values()]

    def spoof(self, rng: random.Random, counter: int | None = None) -> can.Message:
        """+5 V on both axes, for SYNC ``counter`` (None: a guess)."""
        counter = rng.randrange(256) if counter is None else counter
        return can.Message(arbitration_id=self.p.dac.frame_id, is_extended_id=False,
                           data=self.p.dac.encode(counter, 5.0, 5.0))

    def well_formed(self, rng: random.Random) -> can.Message:
        m = rng.choice(list(self.p.messages.values()))
        data = bytearray(rng.randbytes(m.length))
        if m is self.p.sync:
            data = bytearray(self.p.sync.encode(rng.randrange(256)))
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data)


class Cia402Frames:
    """A CiA 402 profile's frames (its nodes), for the kinds that speak a profile."""

    drive_args = ("--period-ms", "1")  # two nodes' frames fit 1 Mbit/s from 0.54 ms

    def __init__(self, profile: Profile):
        self.nodes = profile.nodes or (profile.node_id,)

    def ids(self) -> list[int]:
        ids = [o.NMT, o.SYNC_ID]
        for n in self.nodes:
            ids += [o.EMCY_BASE + n, o.HEARTBEAT + n, o.SDO_RX + n, o.SDO_TX + n]
            ids += [base + n for base in (0x180, 0x280, 0x380, 0x480, 0x200, 0x300, 0x400, 0x500)]
        return ids

    def spoof(self, rng: random.Random) -> can.Message:
        n = rng.choice(self.nodes)
        data = (500).to_bytes(2, "little", signed=True) * (1 if len(self.nodes) > 1 else 2)
        return can.Message(arbitration_id=o.RPDO1 + n, is_extended_id=False, data=data)

    def well_formed(self, rng: random.Random) -> can.Message:
        n = rng.choice(self.nodes)
        fid, length = rng.choice([(o.SYNC_ID, 1), (o.NMT, 2), (o.RPDO1 + n, 4), (o.RPDO2 + n, 4), (o.SDO_RX + n, 8),
                                  (o.HEARTBEAT + n, 1), (o.EMCY_BASE + n, 8), (0x180 + n, 8)])
        return can.Message(arbitration_id=fid, is_extended_id=False, data=rng.randbytes(length))


FRAMES: dict[type[Profile], type[DbcFrames] | type[Cia402Frames]] = {DbcProfile: DbcFrames,
                                                                     Cia402Profile: Cia402Frames}


def profile_frames(profile: Profile) -> DbcFrames | Cia402Frames:
    return FRAMES[type(profile)](profile)


def rig_ids(profile: Profile) -> list[int]:
    return profile_frames(profile).ids()


def _random(rng: random.Random, ids: list[int]) -> can.Message:
    fid = rng.choice(ids) if rng.random() < 1 / 3 else rng.randrange(0x800)
    return can.Message(arbitration_id=fid, is_extended_id=False, data=rng.randbytes(rng.randrange(9)))


def _mutate(rng: random.Random, own: DbcFrames | Cia402Frames) -> can.Message:
    m = own.well_formed(rng)
    data = bytearray(m.data)
    what = rng.randrange(4)
    if what == 0 and data:
        i = rng.randrange(len(data) * 8)
        data[i // 8] ^= 1 << (i % 8)
    elif what == 1 and data:
        data = data[:-1]
    elif what == 2 and len(data) < 8:
        data.append(rng.randrange(256))
    else:
        m.arbitration_id = (m.arbitration_id + rng.choice((-1, 1))) % 0x800
    m.data, m.dlc = data, len(data)
    return m


def _cia402(rng: random.Random, nodes: tuple[int, ...]) -> can.Message:
    n = rng.choice(nodes)
    if rng.random() < 0.1:  # NMT: any command, to the node or to all
        return can.Message(arbitration_id=o.NMT, is_extended_id=False,
                           data=bytes([rng.choice((1, 2, 0x80, 0x81, 0x82, rng.randrange(256))),
                                       rng.choice((0, n))]))
    index = rng.choice(SDO_INDEXES)
    cs = rng.choice((0x23, 0x27, 0x2B, 0x2F, 0x40, 0x21, 0x00, 0x10, 0x60, 0x80, 0xA0, 0xC0, rng.randrange(256)))
    data = bytes([cs]) + index.to_bytes(2, "little") + bytes([rng.randrange(9)]) + rng.randbytes(4)
    return can.Message(arbitration_id=o.SDO_RX + n, is_extended_id=False, data=data)


def frames(kind: str, rng: random.Random, profile: Profile = DBC, nodes: tuple[int, ...] = (1,)):
    """An endless stream of frames of ``kind`` (module docstring); ``nodes``: those the ``cia402`` kind
    addresses. ``spoof-heard`` answers the bus (``Sprayer``): this stream guesses its counters. A kind or
    profile it cannot make is refused here, at the call, not at the stream's first frame."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r} (choose {', '.join(KINDS)})")
    own = profile_frames(profile)
    if kind == "spoof-heard" and not isinstance(own, DbcFrames):
        raise ValueError("spoof-heard speaks the DBC profile (a CiA 402 RPDO has no counter to hear)")
    return _stream(kind, rng, own, nodes)


def _stream(kind: str, rng: random.Random, own: DbcFrames | Cia402Frames, nodes: tuple[int, ...]):
    ids = own.ids()
    while True:
        if kind == "random":
            yield _random(rng, ids)
        elif kind in ("spoof-dac", "spoof-heard"):
            yield own.spoof(rng)
        elif kind == "mutate":
            yield _mutate(rng, own)
        else:
            yield _cia402(rng, nodes)


class Sprayer(threading.Thread):
    """Throws ``kind`` frames on ``spec`` at ``rate_hz`` until ``stop()``; ``sent`` counts them by ID.
    ``spoof-heard`` answers a fresh SYNC (received within a quarter period) with a spoof for its counter, at
    most ``rate_hz`` times a second; it runs at the lowest real-time priority where it may, as a second
    master on hardware of its own would keep up with the bus (at nice 0 beside a polling drive at nice -20,
    it read a tenth of the frames and answered none in time)."""

    def __init__(self, spec: BusSpec, kind: str, rate_hz: float, seed: int = 1, profile: Profile = DBC,
                 nodes: tuple[int, ...] = (1,)):
        super().__init__(name=f"fuzz-{kind}", daemon=True)
        self.spec, self.rate_hz, self.period = spec, rate_hz, PERIOD_S
        self.listens = kind == "spoof-heard"
        self.rng = random.Random(seed)
        self.own = profile_frames(profile)
        self.stream = frames(kind, self.rng, profile, nodes)
        self.sent = 0
        self.send_errors = 0
        self.by_id: dict[int, int] = {}
        self._halt = threading.Event()

    def _send(self, bus: can.BusABC, m: can.Message) -> None:
        try:
            bus.send(m)
        except (can.CanError, OSError):
            self.send_errors += 1
            return
        self.sent += 1
        self.by_id[m.arbitration_id] = self.by_id.get(m.arbitration_id, 0) + 1

    def _answer_syncs(self, bus: can.BusABC) -> None:
        assert isinstance(self.own, DbcFrames)
        sync_id, fresh, gap = self.own.p.sync.frame_id, self.period / 4, 1.0 / self.rate_hz
        last = -math.inf
        with contextlib.suppress(OSError):  # not root: it answers what it can
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        while not self._halt.is_set():
            m = bus.recv(0.05)
            if m is None or m.arbitration_id != sync_id or len(m.data) < 1:
                continue
            now = time.time()
            if now - m.timestamp <= fresh and now - last >= gap:
                self._send(bus, self.own.spoof(self.rng, m.data[0]))
                last = now

    def run(self) -> None:
        bus = open_bus(self.spec)
        try:
            if self.listens:
                self._answer_syncs(bus)
                return
            period, t = 1.0 / self.rate_hz, time.perf_counter()
            while not self._halt.is_set():
                self._send(bus, next(self.stream))
                t += period
                delay = t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -0.05:  # this process paused: do not burst to catch up
                    t = time.perf_counter()
        finally:
            bus.shutdown()

    def stop(self) -> None:
        self._halt.set()
        self.join(5)


def round_(spec: BusSpec, out: Path, kind: str, profile: Profile = DBC, seconds: float = 2.0,
           rate_hz: float = 2000.0, seed: int = 1, shared_bus: bool = False) -> dict:
    """One fuzz round (module docstring): the drive, the controller for ``seconds`` of circle, and frames of
    ``kind`` from this process throughout the run."""
    from hilservo.loop.signal_log import SignalLog
    from hilservo.rig.processes import drive_report
    from hilservo.verify import faults

    own = profile_frames(profile)
    profile_args = [*profile.drive_args(), *own.drive_args]
    shared = ["--shared-bus"] if shared_bus else []
    with faults._Rig(spec, out, profile_args + shared) as rig:
        ctl = rig.controller(["--seconds", str(seconds), *profile_args, *shared])  # once it cycles
        spray = Sprayer(spec, kind, rate_hz, seed, profile, profile.nodes or (profile.node_id,))
        spray.start()
        try:
            _, stderr = ctl.communicate(timeout=180)
        finally:
            spray.stop()
        drive_alive = rig.drive.alive()
    drive = drive_report(rig.drive_stdout)
    (out / "drive.json").write_text(json.dumps(drive, indent=1))  # beside truth.csv: a round judged again later
    path = out / "controller" / "summary.json"
    s = json.loads(path.read_text()) if path.exists() else {}
    guard = s.get("own_ids", {})
    record = {
        "kind": kind, "profile": profile.name, "seconds": seconds, "rate_hz": rate_hz, "seed": seed,
        "shared_bus": shared_bus, "thrown": spray.sent,
        "thrown_at_rig_ids": sum(v for k, v in spray.by_id.items() if k in own.ids()),
        "controller_exit_code": ctl.returncode, "controller_traceback": "Traceback" in stderr,
        "controller_error": stderr.strip().splitlines()[-1] if stderr.strip() else None,
        "drive_alive_at_the_end": drive_alive, "drive_exit_code": rig.drive_code,
        "drive_traceback": "Traceback" in (rig.drive_stdout or ""),
        "completed": s.get("completed"), "stop_reason": s.get("stop_reason"),
        "cycles": s.get("timing", {}).get("cycles"),
        "controller_misses": s.get("timing", {}).get("deadline_misses"),
        "controller_foreign": guard.get("foreign_frames"),
        "controller_suspect": len(guard.get("suspect_drive_frames", [])),
        "drive_state": drive.get("state"), "drive_fault": (drive.get("fault") or {}).get("reason"),
        "drive_foreign": drive.get("own_ids", {}).get("foreign_frames"),
        "drive_contested": drive.get("drive", {}).get("contested_commands"),
        "drive_handler_errors": drive.get("node", {}).get("handler_errors", 0),
    }
    if (out / "controller" / "signals.npy").exists() and (out / "truth.csv").exists():
        from hilservo.analysis.summary import read_truth

        check = faults.applied_commands_check(SignalLog.load(out / "controller" / "signals.npy"),
                                              read_truth(out / "truth.csv"), period_s=s.get("period_s", PERIOD_S),
                                              modulo=profile.counter_modulo,
                                              disowned=drive.get("disowned_cycles", ()))
        record["commands"] = check
        record["applied_outside_the_rules"] = check["not_the_controllers"] + check["unmatched"] + \
            check["changed_without_command"]
    return record
