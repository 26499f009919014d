"""``firmware-sim``: the emulated drive-and-table process."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
from pathlib import Path

from firmware_sim.drive import Drive
from firmware_sim.scenario import (
    builtin_scenario_path,
    experiment_scenario,
    load_scenario,
)
from firmware_sim.truth import TruthKeep, TruthWriter
from hilservo.shared import scheduling
from hilservo.shared.codes import FAULT
from hilservo.shared.options import (
    UsageError,
    add_bus_arguments,
    add_clock_argument,
    add_profile_arguments,
    bus_spec,
    clock_of,
    profile_of,
    run_main,
)
from hilservo.shared.ownframes import ForeignPolicy
from hilservo.shared.protocol import default_protocol
from hilservo.shared.schema import load_toml
from hilservo.shared.transport import BusError, open_bus, set_receive_buffer

# A stalled drive process (the host's doing) catches up on the frames queued meanwhile instead of the kernel
# dropping them: 40 times the kernel's default of 208 KiB, which a master that does not wait for the drive
# (python-can's player, on a loaded CI host) overran
RECEIVE_BUFFER_BYTES = 8 << 20


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="firmware-sim", description="Emulated two-axis drive and X-Y table on CAN.")
    add_bus_arguments(ap)
    ap.add_argument("--scenario", default=str(builtin_scenario_path()),
                    help="scenario TOML (default: the paper's X-Y table, %(default)s)")
    ap.add_argument("--experiment", help="an experiment TOML (hilservo-experiment/1): its scenario plus its "
                                         "[[events]]; the controller's parts of the file are not read here")
    add_clock_argument(ap, None, help="override the scenario's drive.clock: realtime (wall time), paced (one "
                                      "period per SYNC, commands at their measured latency) or lockstep (one "
                                      "period per SYNC, fixed delay)")
    ap.add_argument("--period-ms", type=float, default=None,
                    help="override the scenario's drive.period_s (the control period; a CiA 402 master may "
                         "also write it, 0x1006)")
    ap.add_argument("--apply", choices=("on_receipt", "next_sync"), help="override the scenario's drive.apply")
    ap.add_argument("--watchdog-periods", type=int, default=None,
                    help="override the scenario's drive.watchdog_periods (fault after this many periods "
                         "without a command; 3 = 1.2 ms)")
    ap.add_argument("--hold-periods", type=int, default=None,
                    help="override the scenario's drive.hold_periods (missed commands the last one is held "
                         "for before the outputs go to zero; default 3)")
    ap.add_argument("--sync-timeout-ms", type=float, default=None,
                    help="paced clock: fault when the drive ran this long without a SYNC (override the "
                         "scenario's drive.paced_sync_timeout_s; default 500 ms)")
    add_profile_arguments(ap)  # the same options, help and checks as hilservo's
    ap.add_argument("--truth", help="write the ground-truth CSV here (one row per period)")
    ap.add_argument("--truth-keep", default=None, metavar="JSON",
                    help="the run's keep policy (hilservo.analysis.keep's description): under one that drops "
                         "rows, the truth CSV is kept in segments and its figures in truth.figures.json")
    ap.add_argument("--duration-s", type=float, default=None, help="exit after this many seconds")
    ap.add_argument("--rt-priority", type=int, default=scheduling.DRIVE_PRIORITY,
                    help="SCHED_FIFO priority; 0 (default): SCHED_OTHER at nice -20, which may poll a whole "
                         "CPU without being throttled")
    ap.add_argument("--slice-us", type=float, default=scheduling.SHORT_SLICE_US,
                    help="with --rt-priority 0: the scheduler slice to request (default %(default)g us, the least "
                         "Linux grants), so that a busy program on the same CPU yields to the drive as soon as a "
                         "frame wakes it; 0: the kernel's default slice")
    ap.add_argument("--cpu", type=int, default=0, help="pin to this CPU (-1: no pinning)")
    ap.add_argument("--spin-us", type=float, default=150.0,
                    help="real time, while enabled: block until this long before the next expected SYNC, "
                         "then poll (default 150); -1: poll all the time (lowest round trip, but on a shared "
                         "VM it keeps both vCPUs busy and the host's preemptions jitter the SYNC timing: "
                         "see README); 0: always block")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return run_main("firmware-sim", lambda: _serve(args))


def _truth_keep(args, period_s: float) -> TruthKeep | None:
    if args.truth_keep is None:
        return None
    try:
        described = json.loads(args.truth_keep)
        if not isinstance(described, dict):
            raise ValueError("not an object")
        return TruthKeep.of_description(described, period_s)
    except (ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"--truth-keep {args.truth_keep!r}: not a keep policy's description ({exc})") from None


def _serve(args) -> int:
    if args.duration_s is not None and args.duration_s <= 0:
        raise UsageError(f"--duration-s {args.duration_s}: must be positive")
    if args.experiment:
        path = Path(args.experiment)
        sc = experiment_scenario(load_toml(path), str(path), path.parent)
    else:
        sc = load_scenario(args.scenario)
    clock = clock_of(args) if args.clock else sc.clock
    if args.apply:
        sc = dataclasses.replace(sc, apply=args.apply)
    if args.period_ms is not None:
        if not 0.05 <= args.period_ms <= 100:
            raise UsageError(f"--period-ms {args.period_ms:g}: must be in [0.05, 100]")
        sc = dataclasses.replace(sc, period_s=args.period_ms * 1e-3)
    if args.watchdog_periods is not None:
        if not 1 <= args.watchdog_periods <= 10000:
            raise UsageError(f"--watchdog-periods {args.watchdog_periods}: must be in [1, 10000]")
        sc = dataclasses.replace(sc, watchdog_periods=args.watchdog_periods)
    if args.hold_periods is not None:
        if not 0 <= args.hold_periods <= 10000:
            raise UsageError(f"--hold-periods {args.hold_periods}: must be in [0, 10000]")
        sc = dataclasses.replace(sc, hold_periods=args.hold_periods)
    if args.sync_timeout_ms is not None:
        if not 1 <= args.sync_timeout_ms <= 3_600_000:
            raise UsageError(f"--sync-timeout-ms {args.sync_timeout_ms:g}: must be in [1, 3600000]")
        sc = dataclasses.replace(sc, paced_sync_timeout_s=args.sync_timeout_ms * 1e-3)
    profile = profile_of(args)
    protocol = default_protocol()
    truth_keep = _truth_keep(args, sc.period_s)  # every option checked before the bus is opened
    spec = bus_spec(args)
    bus = open_bus(spec)
    set_receive_buffer(bus, RECEIVE_BUFFER_BYTES)
    truth = TruthWriter(args.truth, protocol.state_name, keep=truth_keep) if args.truth else None
    drive = Drive(sc, truth.defer if truth else None, profile.node_type().sync_modulo(protocol))
    node = profile.node(bus, protocol, drive, clock)
    node.foreign_policy = ForeignPolicy.shared(args.shared_bus)
    if truth:
        node.after_reply = truth.write_deferred
        node.on_idle = truth.idle
        node.on_state_change = lambda: truth.flush_now() if drive.state == FAULT else None
    signal.signal(signal.SIGTERM, lambda *_: node.stop())
    signal.signal(signal.SIGINT, lambda *_: node.stop())
    # a child of hilservo demo/run gets SIGHUP when its parent dies (PR_SET_PDEATHSIG, hilservo.rig.processes)
    signal.signal(signal.SIGHUP, lambda *_: node.lose_master())
    if args.slice_us and not 100 <= args.slice_us <= 100_000:
        raise UsageError(f"--slice-us {args.slice_us:g}: must be 0 or in [100, 100000]")
    rt = scheduling.enter(args.rt_priority, None if args.cpu < 0 else args.cpu,
                          slice_us=(args.slice_us or None) if args.rt_priority == scheduling.DRIVE_PRIORITY else None)
    print(f"firmware-sim: ready on {spec.describe()}, scenario {sc.name}, clock {clock}, apply {sc.apply}, "
          f"profile {profile.label}", flush=True)
    until = time.perf_counter() + args.duration_s if args.duration_s else float("inf")
    preemptions = scheduling.Preemptions(None if args.cpu < 0 else args.cpu)
    try:
        node.serve(until, math.inf if args.spin_us < 0 else args.spin_us * 1e-6)
    finally:
        if truth:
            truth.close()
        bus.shutdown()
        scheduling.leave()
        if drive.fmu is not None:
            drive.fmu.close()
    report = {"cycles": drive.cycles, "state": protocol.state_name(drive.state),
              "fault_reason": protocol.reason_name(drive.reason), "drive": drive.counters,
              "disowned_cycles": drive.disowned_cycles,
              "node": node.counters, "realtime": rt,
              "fault": None if math.isnan(drive.fault_t) else
              {"reason": protocol.reason_name(drive.reason), "t_s": round(drive.fault_t, 6),
               "after_last_command_ms": round(drive.fault_after_command_s * 1e3, 3),
               "plant_error": drive.plant_error or None,
               "sync_silence_ms": None if math.isnan(node.watchdog_silence_s) else
               round(node.watchdog_silence_s * 1e3, 3)},
              "master_lost": node.master_lost,
              "own_ids": node.guard.report(),
              "loop_stalls": len(node.stalls),
              "plant_step": {"over_half_period": node.plant_over_budget,
                             "longest_us": round(node.plant_longest_s * 1e6, 1)},
              "pauses": node.pauses.report("host_pause"),
              "sync_relocks": node.sync_clock.relocks,
              "preempted": preemptions.report(),  # who took the CPU: other tasks, or the hypervisor
              "worst_stalls": [{"t_s": t, "gap_us": gap, "after_frame": None if fid is None else hex(fid),
                                "recv_timeout_us": tmo}
                               for t, gap, fid, tmo in node.stalls.worst()]}
    report.update(node.profile_report())
    if node.bus_error:
        report["bus_error"] = node.bus_error
    print("firmware-sim: stopped " + json.dumps(report), flush=True)
    if node.bus_error:  # one line on stderr, outputs already zeroed, truth written
        raise BusError(node.bus_error)
    return 0


if __name__ == "__main__":
    sys.exit(main())
