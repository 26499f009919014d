"""Runs as a user starts them: direct (in-process), the controller alone on a bus, and the full demo.

Every run writes its folder as it goes: ``signals.npy`` (memory-mapped, incremental), then
``signals.csv``, ``summary.json`` and ``errors.png``; the demo adds the drive's ``truth.csv`` and the
recorder's candump-format ``bus.log``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import os
import tempfile
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.drive import Drive
from firmware_sim.scenario import Scenario, default_scenario, load_scenario
from hilservo.analysis import plots, summary, timing
from hilservo.analysis.keep import KEEP_ALL, Keep, KeepAll, LogKeeper
from hilservo.loop.cycle import (
    DRIVE_TIMEOUT_S,
    FOLLOWING_ERROR_M,
    PACED_DRIVE_TIMEOUT_S,
    run_cycles,
)
from hilservo.loop.dbc_link import DbcLink
from hilservo.loop.direct_link import DirectLink
from hilservo.loop.live_tuning import LiveTuning, Replay
from hilservo.loop.signal_log import COLUMNS, DroppedSpans, SignalLog, kept_blocks
from hilservo.motion.trajectory import Trajectory
from hilservo.rig.experiment import ControllerConfig, build_controller, load_experiment, paper_circle
from hilservo.rig.processes import (
    ChildError,
    cpu_plan,
    drive_report,
    start_drive,
    start_keeper,
    start_recorder,
    stop_keeper,
    stop_recorder,
)
from hilservo.rt.clock import cycle_clock
from hilservo.shared import scheduling
from hilservo.shared.commands import Commands
from hilservo.shared.ownframes import ForeignPolicy
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.shared.profiles import DBC, Profile
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import BusSpec, open_bus

ENC_TIMEOUT_REALTIME_S = 0.0003
ENC_TIMEOUT_LOCKSTEP_S = 2.0
PROBE_S = 0.5  # the demo's host probe before it chooses a mode


@dataclass(frozen=True)
class RunOptions:
    """How a run on the bus is made, beside its law, clock, path and folder: what ``hilservo demo`` and
    ``hilservo run`` take from their command lines. The emulator's part (``scenario``, ``experiment``,
    ``drive_spin_us``, ``drive_args``) is read by ``demo`` alone, which starts one."""

    profile: Profile = DBC
    shared_bus: bool = False  # a foreign frame with the controller's IDs is logged, not the end of the run
    idle_poll: bool = False  # keep the controller's CPU from halting (scheduling.IdlePoller)
    drive_timeout_s: float | None = None  # None: default_drive_timeout(pacing)
    following_error_m: float = FOLLOWING_ERROR_M
    start_timeout_s: float = 10.0  # for the drive to come up enabled
    inject: dict | None = None  # the controller's sent frames through a FaultInjectingBus with these settings
    host: dict | None = None  # a host probe's report, kept under ``host`` in the summary
    logs: tuple[Path, ...] = ()  # bus.log written again to each, in the format of its suffix
    scenario: str | None = None  # demo: the emulator's scenario file (default: the paper's X-Y table)
    experiment: Path | None = None  # demo: the drive runs that experiment file's scenario and events
    drive_spin_us: float | None = None  # demo: firmware-sim --spin-us
    drive_args: tuple[str, ...] = ()  # demo: more firmware-sim arguments
    keep: Keep = KEEP_ALL  # what of the per-cycle rows stays on disk (hilservo.analysis.keep)


def default_drive_timeout(pacing: Pacing) -> float:
    """No frame from the drive for this long ends the run: 20 ms in real time; in the paced clock a silent
    drive costs only waiting (the table does not move), so 1 s of this process's running time (a drive
    process alone can stall for hundreds of milliseconds, its write of truth.csv held up by the kernel's
    writeback; docs/realtime.md)."""
    return PACED_DRIVE_TIMEOUT_S if pacing is Pacing.PACED else DRIVE_TIMEOUT_S


def choose_mode(probe_s: float = PROBE_S, scenario: str | Path | None = None) -> tuple[Pacing, dict]:
    """The demo's ``auto``: a short host probe (``hilservo latency``), the drive's CPU at the drive's
    scheduling and the controller's at the controller's; strict real time only where both hold the period
    and the ``scenario``'s plant, if an FMU, costs at most its share of it (``firmware_sim.plant_cost``),
    else paced. Returns the clock and the probe's report (with its verdict line)."""
    from firmware_sim import plant_cost
    from hilservo.rt import hostprobe

    drive_cpu, ctl_cpu = cpu_plan()
    if drive_cpu is None or ctl_cpu is None:
        host = hostprobe.measure(probe_s)
    else:  # each CPU at the scheduling the rig gives it there: another program on the drive's CPU shows
        host = hostprobe.measure(probe_s, [drive_cpu, ctl_cpu], priorities=[scheduling.DRIVE_PRIORITY,
                                                                             scheduling.CONTROLLER_PRIORITY])
    quiet = (host.get("others_busy_cpus") or 0.0) < hostprobe.OTHERS_BUSY_CPUS
    plant_ok = True
    if scenario is not None and load_scenario(scenario).plant is not None:
        cost = host["plant_step_us"] = plant_cost.measure_apart(scenario)
        plant_ok = plant_cost.within_budget(cost)
        if not plant_ok:
            host["verdict"] += ("; the plant FMU could not be timed (" + cost["error"] + ")" if "error" in cost else
                                f"; the plant FMU costs {cost['p99_us']:.0f} us p99 of the "
                                f"{cost['period_us']:.0f} us period (more than "
                                f"{100 * plant_cost.BUDGET_SHARE:.0f} %)")
    pacing = Pacing.REALTIME if host["holds_period"] and quiet and plant_ok else Pacing.PACED
    host["chosen_mode"] = pacing.value
    host["verdict"] += ": running " + ("in strict real time" if pacing is Pacing.REALTIME else "paced")
    return pacing, host


def default_out_dir() -> Path:
    return Path("runs") / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def _finish(out: Path, s: dict, log: SignalLog, title: str) -> dict:
    """signals.csv, summary.json and errors.png (not where ``HILSERVO_NO_FIGURES`` is set: tools/vcan-vm,
    whose emulated CPU takes about a minute to import matplotlib and draw)."""
    data = log.rows()
    s["signal_log"] = log.storage
    log.to_csv(out / "signals.csv")
    summary.write(s, out / "summary.json")
    if data.shape[0] and not os.environ.get("HILSERVO_NO_FIGURES"):
        spans = DroppedSpans.of(out / "signals.npy")
        plots.tracking_errors(data, out / "errors.png", title,
                              None if spans is None else kept_blocks(data, spans, len(data)))
    return s


def _keeper(keep: Keep, log: SignalLog, traj: Trajectory) -> LogKeeper | None:
    """The keeper of a policy that drops rows, given the log's rows between cycles (a direct run's)."""
    if isinstance(keep, KeepAll) or log.path is None:
        return None
    log.keeper = LogKeeper(log.path, keep, traj.period_s, traj.pass_cycles)
    return log.keeper


def controller_description(cfg: ControllerConfig, ctl) -> dict:
    d = cfg.describe()
    d["law"] = ctl.name
    z = ctl.laws[0].zpetc
    if z is None:  # a plug-in: its own feedforward, no ZPETC of ours
        d["plugin"] = True
        return d
    d["zpetc_preview_samples"] = int(z.preview)
    d["nominal_closed_loop_stable"] = bool(all(np.all(np.abs(np.roots(law.zpetc.closed_den)) < 1)
                                               for law in ctl.laws))
    return d


def run_direct(cfg: ControllerConfig, scenario: Scenario | None = None, traj: Trajectory | None = None,
               out: Path | None = None, profile: Profile = DBC, tuning: list[dict] | None = None,
               keep: Keep = KEEP_ALL) -> dict:
    """Controller and drive model in one process, lockstep, no bus: the reference for bus runs (with the
    command resolution of ``profile``: a CiA 402 lockstep run is this, bit for bit). ``tuning``: a bus
    run's ``tuning_events``, applied again at their cycles (``live_tuning.Replay``); ``keep``: what of its
    rows stays in ``out`` (``hilservo.analysis.keep``)."""
    return run_direct_signals(cfg, scenario, traj, out, profile=profile, tuning=tuning, rows_wanted=False,
                              keep=keep)[0]


def run_direct_signals(cfg: ControllerConfig, scenario: Scenario | None = None, traj: Trajectory | None = None,
                       out: Path | None = None, timings: dict | None = None,
                       profile: Profile = DBC, ctrl_c: bool = True,
                       tuning: list[dict] | None = None, lost: Collection[int] = (),
                       stop_at: int | None = None, held: Collection[int] = (),
                       delays: Mapping[int, float] | None = None, rows_wanted: bool = True,
                       keep: Keep = KEEP_ALL) -> tuple[dict, np.ndarray]:
    """``run_direct``, returning the signal log's rows too (in memory without ``out``). ``timings`` gets
    the seconds of its parts: ``build_s`` (the laws, ZPETC design), ``cycles_s``, ``summary_s``. ``lost``:
    cycles whose counts never reach the controller (``DirectLink``), a bus run's misses made deterministic;
    ``held``: cycles whose command came too late for the drive (its truth's misses); ``delays``: per cycle,
    when its command acted after its SYNC (its round trip on the drive's record);
    ``stop_at``: a controlled stop planned at that cycle, as a Ctrl-C there (``run_cycles``).
    ``rows_wanted`` false (``run_direct``, a bus run's twin): without ``out`` the log is a file in a
    scratch folder, so that a run of any length holds a chunk of it, and the rows returned are empty."""
    import time

    t0 = time.perf_counter()
    scenario = scenario or default_scenario()
    traj = traj or paper_circle()
    if scenario.period_s != traj.period_s:  # the run's period is its path's: the drive is told it
        scenario = dataclasses.replace(scenario, period_s=traj.period_s)
    ctl = build_controller(cfg, traj)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    scratch = None if out is not None or rows_wanted else tempfile.TemporaryDirectory(prefix="hilservo-direct-")
    log = SignalLog(traj.cycles, out / "signals.npy" if out else
                    Path(scratch.name) / "signals.npy" if scratch is not None else None)
    keeper = _keeper(keep, log, traj)
    drive = Drive(scenario)
    servo = None
    if ctl.commands is Commands.POSITION:  # the drive's own loops (CSP), as the emulated CiA 402 device runs them
        from firmware_sim.servo_loop import ServoGains, ServoLoop

        gains = ServoGains.from_object(*ServoGains(*scenario.servo_gains).to_object())  # as 0x2100 holds them
        servo = [ServoLoop(gains, r, traj.period_s) for r in scenario.encoder_resolution_m]
    link = DirectLink(drive, default_protocol(), traj.period_s, scenario.lockstep_command_delay_s,
                      profile.quantiser(), servo, lost, held, delays)
    t1 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        tuner = None
        if tuning:  # the bus run's live changes, posted again as the cycle before each is answered
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="hilservo-replay-")))
            tuner = LiveTuning.for_laws(folder, ctl.laws, traj.period_s)
            if tuner is not None:
                stack.callback(tuner.close)
                if keeper is not None:  # the changes are keep events here as in the bus run
                    keeper.tuning_path = tuner.events_path
                link.before_sync = stack.enter_context(contextlib.closing(Replay(folder, tuning)))
        result = run_cycles(ctl, traj, link, log, ctrl_c=ctrl_c, tuner=tuner, stop_at=stop_at)
    t2 = time.perf_counter()
    data = log.rows()
    kept = keeper.finish(log.rows_written) if keeper is not None else None
    s = summary.build(None, controller_description(cfg, ctl), {"interface": None, "channel": None},
                      data, result, figures=None if keeper is None else keeper.figures)
    s["keep"] = kept if kept is not None else keep.describe()
    s["scenario"] = scenario.name
    s["period_s"] = traj.period_s
    if timings is not None:
        timings.update(build_s=t1 - t0, cycles_s=t2 - t1, summary_s=time.perf_counter() - t2)
    if scratch is not None:
        del data
        scratch.cleanup()
        return s, np.empty((0, len(COLUMNS)))
    return (_finish(out, s, log, f"direct, {cfg.name}") if out is not None else s), data


def run_on_bus(spec: BusSpec, cfg: ControllerConfig, pacing: Pacing, out: Path, traj: Trajectory | None = None,
               options: RunOptions = RunOptions(), *, truth: Path | None = None, cpu: int | None = None,
               drive_stopper=None, twin=None) -> dict:
    """The controller alone against whatever drive answers on the bus (emulator or real drives), on the clock
    ``pacing`` (a real drive runs in wall time: ``Pacing.REALTIME``), made as ``options`` say. What a demo
    composes around it: ``truth`` (the emulator's truth.csv, read into the summary), ``cpu`` (the
    controller's), ``drive_stopper()`` (stops the emulator, returns its report) and
    ``twin(tuning_events, stop_at)`` (the run's deterministic twin: the same experiment direct, with the same
    live gain changes at the same cycles, stopped where the run stopped, ``hilservo.analysis.timing``);
    without a twin (real drives) the record says so."""
    o = options
    profile = o.profile
    drive_timeout_s = default_drive_timeout(pacing) if o.drive_timeout_s is None else o.drive_timeout_s
    traj = traj or paper_circle()
    ctl = build_controller(cfg, traj)
    out.mkdir(parents=True, exist_ok=True)
    log = SignalLog(traj.cycles, out / "signals.npy")
    bus: Any = open_bus(spec)
    if o.inject:
        from hilservo.bus.faultbus import FaultInjectingBus

        bus = FaultInjectingBus(bus, **o.inject)  # python-can's interface, each sent frame through the faults
    rt_report = {}
    keeper = None
    try:
        keeper = start_keeper(out / "signals.npy", o.keep, traj.period_s, traj.pass_cycles)  # before real time
        wall = pacing.on_wall_clock  # scheduled on the wall clock, with the real-time settings
        link = profile.link(bus, ENC_TIMEOUT_REALTIME_S if wall else ENC_TIMEOUT_LOCKSTEP_S, wall, traj.period_s,
                            ctl.commands)
        link.foreign_policy = ForeignPolicy.shared(o.shared_bus)
        clock = cycle_clock(pacing, traj.period_s)
        tuner = LiveTuning.for_laws(out, ctl.laws, traj.period_s)  # before real time: it maps a file
        with scheduling.IdlePoller(wall and o.idle_poll, None if cpu is None else [cpu]) as poller:
            if wall:
                rt_report = scheduling.enter(scheduling.CONTROLLER_PRIORITY, cpu)
                rt_report["idle_poller"] = bool(poller.procs)
            try:
                result = run_cycles(ctl, traj, link, log, clock, drive_timeout_s=drive_timeout_s,
                                    following_error_m=o.following_error_m, start_timeout_s=o.start_timeout_s,
                                    tuner=tuner)
            finally:
                if wall:
                    scheduling.leave()
                if tuner is not None:
                    tuner.close()
    except BaseException:
        if keeper is not None:
            keeper.stop()
        raise
    finally:
        bus.shutdown()
    kept, figures = o.keep.describe(), None
    if keeper is not None:
        try:
            kept, figures = stop_keeper(keeper, out / "signals.npy")
        except ChildError as exc:  # the run's record is still written: its figures those of the rows on disk
            kept["failed"] = str(exc)
            figures = summary.LogFigures.of(log.rows(), written_only=True)
    drive = drive_stopper() if drive_stopper is not None else None
    truth_rows = truth if truth is not None and truth.exists() and truth.stat().st_size else None  # read as it goes
    transport = {"interface": spec.interface, "channel": spec.channel, **spec.options, "source": spec.source,
                 "profile": profile.describe()}
    s = summary.build(pacing, controller_description(cfg, ctl), transport, log.rows(), result,
                      truth_rows, rt_report, drive, figures)
    s["period_s"] = traj.period_s
    s["keep"] = kept
    s["limits"] = {"following_error_m": o.following_error_m, "drive_timeout_s": drive_timeout_s}
    if profile.master_view:
        s[profile.name] = result.drive
    s["own_ids"] = link.bus_report()
    if o.inject:
        s["injected"] = {"settings": o.inject, **bus.counters, "by_id": bus.by_id}
    if o.host is not None:
        s["host"] = o.host
    # a run that ended early has a twin that ends there too (a controlled stop from the same cycle), not one
    # of the whole path: that cost the whole path's time, and judged the stop's error against the circle's
    twin_stop = None if result.completed else result.stop_cycle if result.stop_cycle is not None else result.cycles
    s["twin"] = timing.twin_record(s, twin(result.tuning, twin_stop) if twin is not None else None,
                                   "no emulator of this run's own: the drive's physics is not known here")
    s["timing_verdict"] = timing.verdict(s)
    return _finish(out, s, log, f"{pacing} over {spec.interface}, {cfg.name}")


def demo(spec: BusSpec, cfg: ControllerConfig, out: Path, pacing: Pacing | None = None,
         traj: Trajectory | None = None, options: RunOptions = RunOptions(), announce=None) -> dict:
    """Start firmware-sim and a bus recorder as child processes, run the circle (or ``traj``), stop all,
    merge. ``pacing`` None (``auto``): probe the host first (``choose_mode``) and ``announce`` its verdict
    line. ``options.logs``: bus.log written again to each once the recorder stopped (``with_bus_log``)."""
    scenario, experiment, profile = options.scenario, options.experiment, options.profile
    if scenario is not None:
        load_scenario(scenario)  # validate here, for a one-line error before anything starts
    if pacing is None:
        pacing, host = choose_mode(scenario=scenario)
        options = dataclasses.replace(options, host=host)
        if announce is not None:
            announce(host["verdict"])
    out.mkdir(parents=True, exist_ok=True)
    drive_cpu, ctl_cpu = cpu_plan()
    recorder = start_recorder(spec, out / "bus.log", options.keep,
                               traj.period_s if traj is not None else PERIOD_S)
    drive = None
    try:
        extra = [] if options.drive_spin_us is None else ["--spin-us", str(options.drive_spin_us)]
        if experiment is not None:
            extra += ["--experiment", str(experiment)]
        extra += profile.drive_args() + list(options.drive_args) + (["--shared-bus"] if options.shared_bus else [])
        if not isinstance(options.keep, KeepAll):  # the drive's truth.csv kept as the run's rows are
            extra += ["--truth-keep", json.dumps(options.keep.describe())]
        if traj is not None and traj.period_s != default_scenario().period_s:
            extra += ["--period-ms", repr(traj.period_s * 1e3)]
        drive = start_drive(spec, scenario, pacing, out / "truth.csv", drive_cpu, extra)

        def direct_twin(tuning: list[dict], stop_at: int | None) -> dict:
            machine = (load_experiment(experiment).scenario() if experiment is not None else
                       load_scenario(scenario) if scenario is not None else default_scenario())
            return run_direct_signals(cfg, machine, traj, profile=profile, tuning=tuning, keep=options.keep,
                                      stop_at=stop_at, rows_wanted=False)[0]

        def stop_drive() -> dict:
            code, stdout, _ = drive.stop()
            report = drive_report(stdout)
            report["exit_code"] = code
            return report

        s = run_on_bus(spec, cfg, pacing, out, traj, options, truth=out / "truth.csv", cpu=ctl_cpu,
                       drive_stopper=stop_drive, twin=direct_twin)
    finally:
        if drive is not None and drive.alive():
            drive.stop()
        bus_log = stop_recorder(recorder)
    return with_bus_log(s, bus_log, out, options.logs)


def run_recorded(spec: BusSpec, cfg: ControllerConfig, pacing: Pacing, out: Path, traj: Trajectory | None = None,
                 options: RunOptions = RunOptions()) -> dict:
    """``run_on_bus`` on the controller's CPU with a bus recorder beside it writing ``out/bus.log``; the
    recorder's report goes into the summary (``with_bus_log``). What ``hilservo run`` and ``identify`` do."""
    out.mkdir(parents=True, exist_ok=True)
    _, ctl_cpu = cpu_plan()
    recorder = start_recorder(spec, out / "bus.log", options.keep,
                               traj.period_s if traj is not None else PERIOD_S)
    try:
        s = run_on_bus(spec, cfg, pacing, out, traj, options, cpu=ctl_cpu)
    finally:
        bus_log = stop_recorder(recorder)
    return with_bus_log(s, bus_log, out, options.logs)


def with_bus_log(s: dict, bus_log: dict, out: Path, logs: tuple[Path, ...] = ()) -> dict:
    """The recorder's report (``stop_recorder``) into the summary, also the one in ``out/summary.json``,
    which the run wrote before the recorder stopped; with ``logs``, bus.log written again to each
    (python-can's writer for its suffix) and the frames each holds as ``logs``."""
    s["bus_log"] = bus_log
    if logs:
        from hilservo.analysis.run_logs import convert_logs

        s["logs"] = convert_logs(out / "bus.log", logs)
    if (out / "summary.json").exists():
        summary.write(s, out / "summary.json")
    return s


def run_virtual(cfg: ControllerConfig, scenario: Scenario | None = None, traj: Trajectory | None = None,
                out: Path | None = None, channel: str | None = None) -> dict:
    """Controller and drive node in one process, over python-can's ``virtual`` bus (the drive in a thread),
    in lockstep: the whole CAN path, frames and codec included, without processes or a kernel."""
    import threading
    import uuid

    from firmware_sim.node import DriveNode

    scenario = scenario or default_scenario()
    traj = traj or paper_circle()
    channel = channel or f"hilservo-{uuid.uuid4().hex[:8]}"
    spec = BusSpec("virtual", channel, {}, "in-process")
    protocol = default_protocol()
    drive_bus = open_bus(spec)
    node = DriveNode(drive_bus, protocol, Drive(scenario), Pacing.LOCKSTEP)
    thread = threading.Thread(target=node.serve, name="drive", daemon=True)
    thread.start()
    ctl = build_controller(cfg, traj)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    log = SignalLog(traj.cycles, out / "signals.npy" if out else None)
    bus = open_bus(spec)
    try:
        result = run_cycles(ctl, traj, DbcLink(bus, protocol, ENC_TIMEOUT_LOCKSTEP_S), log)
    finally:
        node.stop()
        thread.join(5)
        bus.shutdown()
        drive_bus.shutdown()
    s = summary.build(Pacing.LOCKSTEP, controller_description(cfg, ctl), {"interface": "virtual", "channel": channel},
                      log.rows(), result, drive_report={"node": node.counters,
                                                                         "drive": node.drive.counters})
    s["scenario"] = scenario.name
    return _finish(out, s, log, f"virtual bus, {cfg.name}") if out is not None else s
