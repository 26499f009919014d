"""``hilservo bench``: the real-time cycle against a naive loop, side by side, in one run on one drive.

Three sessions run the same controller (PD + ZPETC on repeated circles) against the same ``firmware-sim``
process in real time, one after the other, in this one process:

- ``hilservo``: SCHED_FIFO, pinned, memory locked, GC frozen, idle poller on its CPU; absolute deadlines
  (sleep, then spin), ENCODER polled without blocking, the compiled DBC codec, reused ``can.Message``s;
- ``naive``: what a first python-can + cantools loop looks like: default scheduling, ``time.sleep`` to the
  deadline, blocking ``bus.recv``, ``cantools`` decode of every frame and encode of every command, a new
  ``can.Message`` per frame;
- ``naive_rt``: the naive loop under hilservo's process settings, which separates what the settings buy
  from what the cycle path buys.

The round trip is the drive's (SYNC received to DAC_COMMAND received, from its truth log).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np

from hilservo.analysis.summary import percentiles, read_truth
from hilservo.loop.cycle import RunResult, run_cycles
from hilservo.loop.dbc_link import DbcLink
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.motion.trajectory import Trajectory, repeated
from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle
from hilservo.rig.processes import cpu_plan, drive_report, start_drive
from hilservo.rig.runs import ENC_TIMEOUT_REALTIME_S
from hilservo.rt.clock import StrictClock
from hilservo.shared import scheduling
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import DBC_PATH, default_protocol
from hilservo.shared.transport import BusSpec, open_bus


def naive_loop(bus: can.BusABC, controller, traj: Trajectory, log: SignalLog) -> RunResult:
    """What a first python-can + cantools servo loop looks like (see the module docstring)."""
    db: Any = cantools.database.load_file(str(DBC_PATH))  # a CAN database, used as a first loop uses it
    sync, enc, dac, cmd = (db.get_message_by_name(n) for n in ("SYNC", "ENCODER", "DAC_COMMAND", "CONTROL_COMMAND"))
    state = db.get_message_by_name("DRIVE_STATE")
    vmin, vmax = dac.get_signal_by_name("x_voltage").minimum, dac.get_signal_by_name("x_voltage").maximum

    def send(message, values):
        bus.send(can.Message(arbitration_id=message.frame_id, data=message.encode(values), is_extended_id=False))

    end = time.monotonic() + 10
    while time.monotonic() < end:  # enable
        send(cmd, {"command": "ENABLE"})
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == state.frame_id and state.decode(msg.data)["state"] == "ENABLED":
            break
    period = traj.period_s
    misses = 0
    t0 = time.monotonic() + 0.005
    origin = None
    for k in range(traj.cycles):
        deadline = t0 + k * period
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t_sync = time.monotonic()
        send(sync, {"cycle_counter": k % 256})
        counts = None
        while True:
            msg = bus.recv(max(0.0, t_sync + ENC_TIMEOUT_REALTIME_S - time.monotonic()))
            if msg is None:
                break
            try:
                decoded: Any = db.decode_message(msg.arbitration_id, msg.data)
            except (KeyError, ValueError, cantools.database.DecodeError):
                continue
            if msg.arbitration_id == enc.frame_id and decoded["cycle_counter"] == k % 256:
                counts = (decoded["x_position"], decoded["y_position"])
                break
        t_enc = time.monotonic()
        if counts is None:
            misses += 1
            log.data[k, INDEX["cycle"]] = k
            log.data[k, INDEX["enc_ok"]] = 0.0
            log.rows_written = k + 1
            continue
        if origin is None:
            origin = counts
            controller.reset((0, 0))
        ux, uy = controller.step(k, counts[0] - origin[0], counts[1] - origin[1])
        send(dac, {"cycle_counter": k % 256, "x_voltage": min(max(ux, vmin), vmax),
                   "y_voltage": min(max(uy, vmin), vmax)})
        t_dac = time.monotonic()
        row = log.data[k]
        row[INDEX["cycle"]] = k
        row[INDEX["period_error_us"]] = (t_sync - deadline) * 1e6
        row[INDEX["enc_wait_us"]] = (t_enc - t_sync) * 1e6
        row[INDEX["compute_us"]] = (t_dac - t_enc) * 1e6
        row[INDEX["enc_ok"]] = 1.0
        log.rows_written = k + 1
    send(cmd, {"command": "DISABLE"})
    time.sleep(0.05)
    return RunResult(log.rows_written, True, link_counters={"encoder_timeouts": misses})


def _session_stats(truth: dict, log: SignalLog, result: RunResult) -> dict:
    enabled = truth["state"] == "ENABLED" if truth else np.array([])
    misses = int(np.sum((truth["on_time"] == 0) & enabled)) if truth else None
    cycles = int(truth["cycle"].size) if truth else 0
    return {
        "cycles": log.rows_written,
        "drive_cycles": cycles,
        "deadline_misses": misses,
        "deadline_miss_fraction": (misses / cycles) if misses is not None and cycles else None,
        "rtt_us": percentiles(truth["rtt_us"]) if truth else None,
        "period_error_us": percentiles(log.column("period_error_us")),
        "enc_wait_us": percentiles(log.column("enc_wait_us")),
        "compute_us": percentiles(log.column("compute_us")),
        "completed": result.completed,
        "stop_reason": result.reason,
    }


SESSIONS = ("hilservo", "naive_rt", "naive")


def bench(spec: BusSpec, seconds: float = 10.0, idle_poll: bool = False) -> dict:
    traj = repeated(paper_circle(), seconds)
    drive_cpu, ctl_cpu = cpu_plan()
    all_cpus = os.sched_getaffinity(0)
    logs = {name: SignalLog(traj.cycles) for name in SESSIONS}
    results: dict[str, RunResult] = {}
    with tempfile.TemporaryDirectory(prefix="hilservo-bench-") as tmp:
        truth_path = Path(tmp) / "truth.csv"
        drive = start_drive(spec, None, Pacing.REALTIME, truth_path, drive_cpu)
        # built before the loop enters real time: the ZPETC's design (scipy's expm) waits on BLAS threads,
        # which cannot run beside a SCHED_FIFO loop on its one CPU
        controllers = {name: build_controller(ControllerConfig(), traj) for name in SESSIONS}
        bus = None
        try:
            bus = open_bus(spec)
            with scheduling.IdlePoller(idle_poll, None if ctl_cpu is None else [ctl_cpu]) as poller:
                rt = scheduling.enter(scheduling.CONTROLLER_PRIORITY, ctl_cpu)
                rt["idle_poller"] = bool(poller.procs)
                try:
                    link = DbcLink(bus, default_protocol(), ENC_TIMEOUT_REALTIME_S, spin=True)
                    results["hilservo"] = run_cycles(controllers["hilservo"], traj, link, logs["hilservo"],
                                                     StrictClock(traj.period_s))
                    results["naive_rt"] = naive_loop(bus, controllers["naive_rt"], traj, logs["naive_rt"])
                finally:
                    scheduling.leave()
            os.sched_setaffinity(0, all_cpus)
            results["naive"] = naive_loop(bus, controllers["naive"], traj, logs["naive"])
        finally:
            if bus is not None:
                bus.shutdown()
            code, stdout, _ = drive.stop()
        report = drive_report(stdout)
        truth = {name: read_truth(truth_path, session=i + 1) for i, name in enumerate(SESSIONS)}
    result: dict = {
        "seconds": seconds,
        "transport": {"interface": spec.interface, "channel": spec.channel, **spec.options},
        "realtime": rt,
        **{name: _session_stats(truth[name], logs[name], results[name]) for name in SESSIONS},
        "drive": {"loop_stalls": report.get("loop_stalls"), "worst_stalls": report.get("worst_stalls"),
                  "exit_code": code},
    }
    for other in ("naive", "naive_rt"):
        a, b = result["hilservo"]["rtt_us"], result[other]["rtt_us"]
        ok = a and b and a["p50"] and b["p50"]
        result[f"rtt_p50_ratio_vs_{other}"] = round(a["p50"] / b["p50"], 3) if ok else None
    return result


def format_bench(r: dict) -> str:
    rows = [f"bench: {r['seconds']:g} s per loop on {r['transport']['interface']} {r['transport']['channel']}; "
            f"hilservo and naive_rt: {r['realtime'].get('sched')}, cpus {r['realtime'].get('cpus')}, "
            f"idle poller {r['realtime'].get('idle_poller')}; naive: default scheduling"]
    rows.append(f"{'':26}" + "".join(f"{name:>12}" for name in SESSIONS))

    def line(label, key, sub):
        cells = []
        for name in SESSIONS:
            v = r[name][key]
            cells.append("-" if v is None or v.get(sub) is None else f"{v[sub]:.1f}")
        rows.append(f"{label:26}" + "".join(f"{c:>12}" for c in cells))

    for sub in ("p50", "p99", "max"):
        line(f"round trip us {sub}", "rtt_us", sub)
    for sub in ("p50", "p99", "max"):
        line(f"period error us {sub}", "period_error_us", sub)
    line("SYNC->ENCODER us p50", "enc_wait_us", "p50")
    line("compute+send us p50", "compute_us", "p50")
    cells = []
    for name in SESSIONS:
        s = r[name]
        frac = s["deadline_miss_fraction"]
        cells.append("-" if frac is None else f"{100 * frac:.2f}%")
    rows.append(f"{'deadline misses':26}" + "".join(f"{c:>12}" for c in cells))
    rows.append(f"{'cycles (drive)':26}" + "".join(f"{r[n]['drive_cycles']:>12}" for n in SESSIONS))
    rows.append(f"round trip p50 ratio: hilservo/naive {r['rtt_p50_ratio_vs_naive']}, "
                f"hilservo/naive_rt {r['rtt_p50_ratio_vs_naive_rt']}")
    return "\n".join(rows)
