"""The fault matrix's CiA 402 rows, with the real processes (firmware-sim --profile cia402, the recorder, and
``hilservo run --profile cia402`` or a master in this process), measured from the bus log and the drive's
own report, as ``hilservo.verify.faults`` does for the DBC profile:

- ``master_killed``: SIGKILL to the controller mid-motion: the drive's watchdog, EMCY 0x8250 and the
  statusword's fault bit;
- ``sync_lost``: the master stays on the bus but its SYNC and RPDOs stop: the same watchdog; then a fault
  reset (controlword bit 7) back to Switch on disabled, and the EMCY "error reset" (code 0);
- ``quick_stop``: ``hilservo estop --profile cia402`` (quick stop controlwords) from a third process while
  the table moves: Quick stop active, outputs zero, the controller stops.
"""

from __future__ import annotations

import signal
import struct
import time
from pathlib import Path

from hilservo.analysis.summary import read_truth
from hilservo.bus.transport import BusSpec, open_bus
from hilservo.cia402 import objects as o
from hilservo.rig.processes import drive_report
from hilservo.rt.clock import Pacing
from hilservo.verify.faults import _first, _headline, _last, _Rig, bus_frames

PROFILE = ["--profile", "cia402"]
N = o.DEFAULT_NODE_ID


def _statuses(m) -> list[str]:
    return [o.state_of(sw) for sw in struct.unpack("<HH", m.data)] if m.dlc == 4 else []


def _code(m) -> int:
    return int.from_bytes(m.data[:2], "little")


def _ms(a, b):
    return None if None in (a, b) else round((b - a) * 1e3, 3)


def master_killed(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, kill_after_s: float = 0.4) -> dict:
    limit_ms = 500.0 if mode is Pacing.PACED else 100.0
    with _Rig(spec, out, PROFILE, mode) as rig:
        ctl = rig.controller(PROFILE)
        time.sleep(kill_after_s)
        killed_mid_run = ctl.poll() is None
        ctl.send_signal(signal.SIGKILL)
        ctl.communicate()
        time.sleep(limit_ms * 1e-3 + 0.3)
    frames = bus_frames(out / "bus.log")
    t_cmd = _last(frames, o.RPDO1 + N)
    t_emcy = _first(frames, o.EMCY_BASE + N, after=t_cmd or 0, where=lambda m: _code(m) != 0)
    t_fault = _first(frames, o.TPDO2 + N, after=t_cmd or 0, where=lambda m: o.FAULT in _statuses(m))
    emcy = [_code(m) for m in frames if m.arbitration_id == o.EMCY_BASE + N and _code(m)]
    report = drive_report(rig.drive_stdout)
    truth = read_truth(out / "truth.csv")
    fault = report.get("fault") or {}
    return {"mode": mode.value, "killed_mid_run": killed_mid_run, "limit_ms": limit_ms,
            "emcy_codes": [f"0x{c:04X}" for c in emcy], "fault_reason": fault.get("reason"),
            "reaction_ms": fault.get("sync_silence_ms") if mode is Pacing.PACED else fault.get("after_last_command_ms"),
            "bus_rpdo_to_emcy_ms": _ms(t_cmd, t_emcy), "bus_rpdo_to_fault_status_ms": _ms(t_cmd, t_fault),
            "device": _device(report),
            "truth_last_u_v": (truth["x_u_v"][-1], truth["y_u_v"][-1]) if truth else None}


def sync_lost(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, cycles: int = 500) -> dict:
    """A master in this process: up, ``cycles`` cycles, then silent while the bus stays open; then reset."""
    from hilservo.cia402.link import Cia402Link
    from hilservo.loop.link import DriveFault

    with _Rig(spec, out, PROFILE, mode) as rig:
        bus = open_bus(spec)
        try:
            link = Cia402Link(bus, N, enc_timeout_s=0.05)
            link.start()
            for _ in range(cycles):
                t = time.perf_counter()
                if link.sync(0) is not None:
                    link.command(0, 0.0, 0.0)
                while time.perf_counter() - t < 0.0004:
                    pass
            emcy, fault_status, end = None, None, time.time() + 3.0
            while time.time() < end and (emcy is None or fault_status is None):
                m = bus.recv(0.05)
                if m is None:
                    continue
                if m.arbitration_id == o.EMCY_BASE + N and _code(m):
                    emcy = _code(m)
                elif m.arbitration_id == o.TPDO2 + N and o.FAULT in _statuses(m):
                    fault_status = _statuses(m)
            from hilservo.cia402.controlwords import state_command

            reset_at = time.time()
            reset_ok = state_command(bus, N, "reset", 2.0)
            reset_ms = round((time.time() - reset_at) * 1e3, 3)
            try:
                link.stop()
            except DriveFault:
                pass
        finally:
            bus.shutdown()
    frames = bus_frames(out / "bus.log")
    t_sync = _last(frames, o.SYNC_ID)
    t_emcy = _first(frames, o.EMCY_BASE + N, after=t_sync or 0, where=lambda m: _code(m) != 0)
    t_reset = _first(frames, o.RPDO2 + N, after=t_emcy or 0, where=lambda m: m.data[:1] == b"\x80")
    t_sod = _first(frames, o.TPDO2 + N, after=t_reset or 0,
                   where=lambda m: _statuses(m) == [o.SWITCH_ON_DISABLED] * 2)
    t_emcy0 = _first(frames, o.EMCY_BASE + N, after=t_reset or 0, where=lambda m: _code(m) == 0)
    report = drive_report(rig.drive_stdout)
    fault = report.get("fault") or {}
    return {"mode": mode.value, "cycles_before": cycles, "emcy_code": None if emcy is None else f"0x{emcy:04X}",
            "fault_status": fault_status,
            "reaction_ms": fault.get("sync_silence_ms") if mode is Pacing.PACED else fault.get("after_last_command_ms"),
            "bus_sync_to_emcy_ms": _ms(t_sync, t_emcy),
            "reset_confirmed": reset_ok, "reset_ms": reset_ms,
            "bus_reset_to_switch_on_disabled_ms": _ms(t_reset, t_sod),
            "emcy_error_reset_seen": t_emcy0 is not None, "device": _device(report)}


def quick_stop(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, after_s: float = 0.4) -> dict:
    from hilservo.cia402.controlwords import state_command

    with _Rig(spec, out, PROFILE, mode) as rig:
        ctl = rig.controller([*PROFILE, "--seconds", "10"])
        time.sleep(after_s)
        bus = open_bus(spec)
        try:
            confirmed = state_command(bus, N, "estop", 2.0)
        finally:
            bus.shutdown()
        stdout, _ = ctl.communicate(timeout=60)
    frames = bus_frames(out / "bus.log")
    t_cmd = _first(frames, o.RPDO2 + N, where=lambda m: m.data[:2] == b"\x02\x00")
    t_qs = _first(frames, o.TPDO2 + N, after=t_cmd or 0, where=lambda m: o.QUICK_STOP_ACTIVE in _statuses(m))
    t_sod = _first(frames, o.TPDO2 + N, after=t_cmd or 0,
                   where=lambda m: _statuses(m) == [o.SWITCH_ON_DISABLED] * 2)
    truth = read_truth(out / "truth.csv")
    applied_after = None
    if truth:
        states = list(truth["state"])
        stop_row = next((i for i, s in enumerate(states) if i and states[i - 1] == "ENABLED" and s != "ENABLED"), None)
        applied_after = int(sum(truth["on_time"][stop_row + 1:])) if stop_row is not None else None
    report = drive_report(rig.drive_stdout)
    return {"mode": mode.value, "confirmed": confirmed, "bus_quick_stop_to_status_ms": _ms(t_cmd, t_qs),
            "bus_quick_stop_to_switch_on_disabled_ms": _ms(t_cmd, t_sod),
            "commands_applied_after": applied_after, "controller_exit_code": ctl.returncode,
            "controller_message": _headline(stdout), "device": _device(report),
            "truth_last_u_v": (truth["x_u_v"][-1], truth["y_u_v"][-1]) if truth else None}


def _device(report: dict) -> dict | None:
    """firmware-sim's view of its (first) CiA 402 node."""
    nodes = report.get("cia402") or [None]
    return nodes[0]
