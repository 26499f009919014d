"""The fault matrix's CiA 402 rows, with the real processes (firmware-sim --profile cia402, the recorder, and
``hilservo run --profile cia402`` or a master in this process), measured from the bus log and the drive's
own report, as ``hilservo.verify.faults`` does for the DBC profile:

- ``master_killed``: SIGKILL to the controller mid-motion: the drive's watchdog, EMCY 0x8250 and the
  statusword's fault bit;
- ``sync_lost``: the master stays on the bus but its SYNC and RPDOs stop: the same watchdog; then a fault
  reset (controlword bit 7) back to Switch on disabled, and the EMCY "error reset" (code 0);
- ``quick_stop``: ``hilservo estop --profile cia402`` (quick stop controlwords) from a third process while
  the table moves: Quick stop active, outputs zero, the controller stops;
- ``heartbeat_lost``: a ``canopen`` master whose SYNC and RPDOs go on but whose heartbeat (consumed by
  the drive, 0x1016) stops: EMCY 0x8130 and the fault bit after the consumer time;
- ``wrong_sync``: SYNCs with a counter while 0x1019 = 0 (its default): no TPDO, one EMCY 0x8240 for the
  run of them (each counted); the right SYNC brings the TPDOs back.
"""

from __future__ import annotations

import signal
import struct
import threading
import time
from pathlib import Path

from hilservo.analysis.summary import read_truth
from hilservo.rig.processes import drive_report
from hilservo.shared.cia402 import objects as o
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.shared.transport import BusSpec, open_bus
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
        rig.ready()
        bus = open_bus(spec)
        try:
            link = Cia402Link(bus, N, enc_timeout_s=0.05)
            link.start()
            for _ in range(cycles):
                t = time.perf_counter()
                if link.sync(0) is not None:
                    link.command(0, 0.0, 0.0)
                while time.perf_counter() - t < PERIOD_S:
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


MASTER_ID = 0x7F
CONSUMER_MS = 100


def _canopen_master(spec: BusSpec):
    """A ``canopen`` master of the dual-axis node: the EDS's default PDOs, 0x1019 left at 0."""
    import canopen

    from hilservo.shared.cia402.eds import eds_path

    network = canopen.Network()
    network.connect(interface=spec.interface, channel=spec.channel, **spec.options)
    node = network.add_node(N, str(eds_path()))
    node.sdo.RESPONSE_TIMEOUT = 2.0
    node.sdo[0x1006].raw = 1000  # its SYNC comes every 1 ms
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    return network, node


def _walk_up(node) -> None:
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for mode in (o.MODES, o.MODES + o.AXIS_OFFSET):
        node.sdo[mode].raw = o.MODE_CST
    for word in (o.CW_SHUTDOWN, o.CW_SWITCH_ON, o.CW_ENABLE_OPERATION):
        for cw in (o.CONTROLWORD, o.CONTROLWORD + o.AXIS_OFFSET):
            node.sdo[cw].raw = word


def heartbeat_lost(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, run_s: float = 0.5) -> dict:
    with _Rig(spec, out, PROFILE, mode) as rig:
        rig.ready()
        network, node = _canopen_master(spec)
        try:
            node.sdo[0x1016][1].raw = (MASTER_ID << 16) | CONSUMER_MS
            beat = network.send_periodic(o.HEARTBEAT + MASTER_ID, [o.OPERATIONAL], 0.02)
            time.sleep(0.1)
            _walk_up(node)
            cycling = threading.Event()
            cycling.set()

            def cycle() -> None:  # the master's cycle: an empty SYNC (0x1019 = 0), then zero torques
                while cycling.is_set():
                    network.sync.transmit()
                    network.send_message(o.RPDO1 + N, bytes(4))
                    time.sleep(0.001)

            cycler = threading.Thread(target=cycle, daemon=True)
            cycler.start()
            time.sleep(run_s)
            enabled = [o.state_of(node.sdo[sw].raw) for sw in (o.STATUSWORD, o.STATUSWORD + o.AXIS_OFFSET)]
            beat.stop()
            emcy = node.emcy.wait(o.HEARTBEAT_ERROR, timeout=2.0)
            status = [o.state_of(node.sdo[sw].raw) for sw in (o.STATUSWORD, o.STATUSWORD + o.AXIS_OFFSET)]
            error_code = node.sdo[o.ERROR_CODE].raw
            cycling.clear()
            cycler.join(2)
        finally:
            network.disconnect()
    frames = bus_frames(out / "bus.log")
    t_beat = _last(frames, o.HEARTBEAT + MASTER_ID)
    t_emcy = _first(frames, o.EMCY_BASE + N, after=t_beat or 0, where=lambda m: _code(m) == o.HEARTBEAT_ERROR)
    return {"mode": mode.value, "consumer_ms": CONSUMER_MS, "enabled_before": enabled,
            "emcy_code": None if emcy is None else f"0x{emcy.code:04X}", "status_after": status,
            "error_code": f"0x{error_code:04X}", "bus_last_heartbeat_to_emcy_ms": _ms(t_beat, t_emcy),
            "syncs_after_the_last_heartbeat": sum(1 for m in frames if m.arbitration_id == o.SYNC_ID
                                                  and t_beat is not None and m.timestamp > t_beat),
            "device": _device(drive_report(rig.drive_stdout))}


def wrong_sync(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, wrong: int = 200) -> dict:
    with _Rig(spec, out, PROFILE, mode) as rig:
        rig.ready()
        network, node = _canopen_master(spec)
        try:
            node.nmt.state = "OPERATIONAL"
            time.sleep(0.05)
            for k in range(wrong):  # a counter in every SYNC, while the device expects none
                network.sync.transmit(k % 240 + 1)
                time.sleep(0.001)
            time.sleep(0.1)
            for _ in range(20):
                network.sync.transmit()
                time.sleep(0.001)
            time.sleep(0.1)
        finally:
            network.disconnect()
    frames = bus_frames(out / "bus.log")
    first_wrong = _first(frames, o.SYNC_ID, where=lambda m: m.dlc == 1)
    first_right = _first(frames, o.SYNC_ID, where=lambda m: m.dlc == 0)
    emcys = [m.timestamp for m in frames if m.arbitration_id == o.EMCY_BASE + N and _code(m) == o.SYNC_LENGTH_ERROR]
    tpdo1 = [m.timestamp for m in frames if m.arbitration_id == o.TPDO1 + N]
    report = drive_report(rig.drive_stdout)
    device = _device(report) or {}
    return {"mode": mode.value, "wrong_syncs": wrong, "emcy_8240": len(emcys),
            "bus_first_wrong_sync_to_emcy_ms": _ms(first_wrong, emcys[0] if emcys else None),
            "tpdo1_before_the_right_sync": sum(1 for t in tpdo1 if first_right is None or t < first_right),
            "tpdo1_after_it": sum(1 for t in tpdo1 if first_right is not None and t >= first_right),
            "counted": (device.get("counters") or {}).get("sync_length_errors"), "device": device}


def _device(report: dict) -> dict | None:
    """firmware-sim's view of its (first) CiA 402 node."""
    nodes = report.get("cia402") or [None]
    return nodes[0]
