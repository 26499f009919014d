"""A run judged from both processes' records, not from its own verdict.

Each process is deterministic given what reached it; only the bus's timing is not. So a run on any clock is
judged by replaying each side from its own record and composing the two:

- ``controller``: the law, fed the counts the controller logged (and nothing in the cycles it logged as
  missed), gives every command it logged, bit for bit (``replay_controller``);
- ``counts``: the counts the controller used at each cycle are the ones the drive latched at that cycle's
  SYNC (truth.csv), relative to the run's first;
- ``commands``: the drive applied no command but the controller's for that very SYNC, and held otherwise
  (``hilservo.verify.faults.applied_commands_check``);
- ``drive``: the drive's model, given the SYNCs and commands on its record at their times (plant time, the
  applied command's round trip), latches the counts it logged (``replay_drive``): exactly in lockstep, and
  paced too (its round trips are on record to the nanosecond the drive used); in strict real time the
  figure is kept but not judged (the drive's wall-clock plant time is on record only through the SYNC's
  arrival);
- ``twin``: the first cycle whose command differs from the deterministic twin's (``hilservo direct``) and
  the first recorded event that can explain it (a cycle without its counts or without its command);
  ``twin_with_the_runs_misses``: how that twin tracks when it meets the run's misses (``misses``), the
  tracking the recorded misses explain; paced, that twin meets the round trips too and must give the run's
  commands exactly (``twin_with_the_runs_record``).

``problems`` lists what broke; an empty list is a run every deviation of which from its twin falls on a
recorded miss. Voltage commands (the DBC profile, CiA 402 CST) only: a CSP run's targets go through the
drive's own loops.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_sim.clocks import slot_time
from firmware_sim.drive import Drive
from firmware_sim.scenario import Scenario, default_scenario
from firmware_sim.truth import recorded_delay
from hilservo.analysis.summary import read_truth
from hilservo.loop.cycle import FOLLOWING_ERROR_M, run_cycles
from hilservo.loop.link import Link
from hilservo.loop.signal_log import INDEX, SignalLog, dropped_path
from hilservo.motion.trajectory import Trajectory
from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle
from hilservo.rig.runs import run_direct_signals
from hilservo.shared.codes import CMD_ENABLE, ENABLED
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.shared.profiles import DBC, Profile
from hilservo.shared.protocol import default_protocol
from hilservo.verify.faults import applied_commands_check, controller_cycles

U = [INDEX["u_x_v"], INDEX["u_y_v"]]


class ReplayLink(Link):
    """The counts a run's controller logged, handed back cycle by cycle (None where it logged a miss); each
    command quantised as the profile's link quantises it, and kept."""

    def __init__(self, signals: np.ndarray, profile: Profile = DBC):
        self.ok = signals[:, INDEX["enc_ok"]] == 1.0
        self.counts = signals[:, [INDEX["x_count"], INDEX["y_count"]]]
        self.quantise = profile.quantiser()
        self.p = default_protocol()
        self.buf = bytearray(self.p.dac.length)
        self.k = 0
        self.counters: dict[str, int] = {}

    def start(self, timeout_s: float = 10.0) -> None:
        pass

    def silent_for(self) -> float:
        return 0.0

    def sync(self, counter: int, timeout_s: float | None = None):
        k, self.k = self.k, self.k + 1
        if k >= len(self.ok) or not self.ok[k]:
            return None
        return int(self.counts[k, 0]), int(self.counts[k, 1])

    def command(self, counter: int, ux: float, uy: float):
        if self.quantise is not None:
            return self.quantise(ux, uy)
        _, qx, qy = self.p.dac.decode(self.p.dac.encode_into(self.buf, counter, ux, uy))
        return qx, qy

    def send_state_command(self, command: int) -> None:
        pass

    def stop(self) -> None:
        pass

    def drive_report(self) -> dict:
        return {}


def replay_controller(signals: np.ndarray, cfg: ControllerConfig, traj: Trajectory,
                      profile: Profile = DBC, stop_at: int | None = None,
                      following_error_m: float = FOLLOWING_ERROR_M) -> dict:
    """The law again on the logged counts (and its controlled stop at ``stop_at``, where the run had one):
    the cycles whose command differs from the logged one."""
    ctl = build_controller(cfg, traj)
    log = SignalLog(traj.cycles, None)
    link = ReplayLink(signals, profile)
    run_cycles(ctl, traj, link, log, ctrl_c=False, drive_timeout_s=math.inf, stop_at=stop_at,
               following_error_m=following_error_m)
    n = len(signals)
    ok = link.ok & (log.data[:n, INDEX["enc_ok"]] == 1.0)
    differs = ok & np.any(log.data[:n][:, U] != signals[:, U], axis=1)
    return {"commands": int(np.sum(ok)), "differ": int(np.sum(differs)),
            "first": int(np.flatnonzero(differs)[0]) if differs.any() else None,
            "missed_alike": bool(np.array_equal(link.ok, log.data[:n, INDEX["enc_ok"]] == 1.0))}


def without_watchdog(scenario: Scenario) -> Scenario:
    """``scenario`` whose drive never trips its watchdog: for a model that follows a run's record, which says
    whether the drive's did."""
    return dataclasses.replace(scenario, watchdog_periods=sys.maxsize)


def replay_drive(signals: np.ndarray, truth: dict, rows: np.ndarray, cycles: np.ndarray, scenario: Scenario,
                 pacing: Pacing) -> dict:
    """The drive's model given the SYNCs on its record at their plant times and the controller's commands it
    applied, at the SYNC's time plus the delay on record: how far its counts are from the logged ones.
    The drive's state is the record's: the model has no watchdog of its own, since a run of SYNCs the drive
    served late (its own CPU stalled) is not held against the controller and the record cannot tell them
    apart; ``model_left_enabled_at`` is the row where the model faulted all the same (a travel limit)."""
    drive = Drive(without_watchdog(scenario))
    drive.on_command(CMD_ENABLE, 0.0)
    t_s, rtt, arrival = truth["t_s"], truth["rtt_us"], truth["sync_arrival_s"]
    worst, first, left = 0, None, None
    period = scenario.period_s
    for n, i in enumerate(rows):
        # the very instants the drive used: the grid k * period (``slot_time``), or its wall clock in real time
        t_sync = float(t_s[i]) if pacing.table_in_wall_time else slot_time(float(t_s[i]), 0, period)
        counts = drive.on_sync(int(truth["sync_counter"][i]), t_sync)
        if left is None and drive.state != ENABLED:
            left = n
        off = max(abs(counts[0] - int(truth["x_count"][i])), abs(counts[1] - int(truth["y_count"][i])))
        if off > worst:
            worst = off
        if off and first is None:
            first = n
        k = cycles[n]
        if truth["on_time"][i] == 1 and k >= 0:
            if not pacing.on_wall_clock or math.isnan(rtt[i]):
                delay, t_apply = scenario.lockstep_command_delay_s, t_sync + scenario.lockstep_command_delay_s
            elif pacing.table_in_wall_time:  # the drive's plant time is its wall clock: received then
                delay = recorded_delay(rtt[i])
                t_apply = arrival[i] + delay
            else:  # paced: the plant's SYNC time plus the round trip
                delay = recorded_delay(rtt[i])
                t_apply = t_sync + delay
            ux, uy = signals[k, U]  # logged as the link returned them: the volts the drive was sent
            drive.on_dac(int(truth["sync_counter"][i]), float(ux), float(uy), float(t_apply), delay)
    return {"rows": len(rows), "worst_count_offset": worst, "first_row_off": first, "model_left_enabled_at": left}


def relative_counts_check(signals: np.ndarray, truth: dict, rows: np.ndarray, cycles: np.ndarray) -> int:
    """The controller's cycles whose counts are not what the drive latched at their SYNC (relative to the
    controller's first)."""
    have = cycles >= 0
    k = cycles[have]
    ok = signals[k, INDEX["enc_ok"]] == 1.0
    if not ok.any():
        return 0
    first = int(np.flatnonzero(signals[:, INDEX["enc_ok"]] == 1.0)[0])
    first_row = np.flatnonzero(cycles == first)
    if not len(first_row):
        return int(np.sum(ok))
    origin = truth["x_count"][rows[first_row[0]]], truth["y_count"][rows[first_row[0]]]
    r = rows[have][ok]
    dx = signals[k[ok], INDEX["x_count"]] - (truth["x_count"][r] - origin[0])
    dy = signals[k[ok], INDEX["y_count"]] - (truth["y_count"][r] - origin[1])
    return int(np.sum((dx != 0) | (dy != 0)))


def reply_delays(bus_log: Path) -> np.ndarray:
    """The recorder's view of the drive: for each SYNC on the bus, in order (the drive's truth ``cycle``), how
    long after it the ENCODER frame with its counter came (kernel receive stamps; inf: none before the
    counter's next SYNC)."""
    import can

    p = default_protocol()
    out: list[float] = []
    pending: dict[int, tuple[int, float]] = {}
    for m in can.LogReader(str(bus_log)):
        if m.arbitration_id == p.sync.frame_id and len(m.data) >= 1:
            pending[m.data[0]] = (len(out), m.timestamp)
            out.append(math.inf)
        elif m.arbitration_id == p.encoder.frame_id and len(m.data) >= 1 and m.data[0] in pending:
            i, t = pending.pop(m.data[0])
            out[i] = m.timestamp - t
    return np.asarray(out)


def longest_silence_ms(truth: dict, rows: np.ndarray) -> float:
    """The longest stretch of the drive's plant time between two commands it applied (its watchdog's view)."""
    applied = truth["t_s"][rows[truth["on_time"][rows] == 1]] if len(rows) else np.array([])
    return float(np.max(np.diff(applied), initial=0.0) * 1e3) if len(applied) > 1 else 0.0


@dataclass
class Judged:
    problems: list[str]
    figures: dict
    twin_signals: np.ndarray  # the deterministic twin's signal log

    def __bool__(self) -> bool:
        return not self.problems


def misses(signals: np.ndarray, truth: dict, rows: np.ndarray, cycles: np.ndarray) -> tuple[list[int], list[int]]:
    """The controller's cycles without their counts (``lost``), and those whose command the drive did not
    apply in time (``held``: truth's ``on_time`` 0 where the controller had sent one): what a deterministic
    twin needs to meet what the run met (``DirectLink(lost=, held=)``)."""
    lost = np.flatnonzero(signals[:, INDEX["enc_ok"]] != 1.0).tolist()
    late = cycles[(truth["on_time"][rows] != 1) & (cycles >= 0)] if len(rows) else np.array([], int)
    return lost, sorted({int(c) for c in late} - set(lost))


def command_delays(truth: dict, rows: np.ndarray, cycles: np.ndarray) -> dict[int, float]:
    """Per controller cycle whose command the drive applied in time, when it acted after its SYNC (s): the
    round trip on the drive's record, which a twin on the drive's plant time meets (``DirectLink(delays=)``)."""
    if not len(rows):
        return {}
    rtt = truth["rtt_us"][rows]
    use = (truth["on_time"][rows] == 1) & (cycles >= 0) & ~np.isnan(rtt)
    return {int(k): recorded_delay(float(d)) for k, d in zip(cycles[use], rtt[use])}


def _beside(signals: np.ndarray, truth_csv: Path, profile: Profile,
            period_s: float = PERIOD_S) -> tuple[dict, np.ndarray, np.ndarray]:
    """The drive's record of the run whose controller logged ``signals``: its truth, its enabled rows and
    the controller's cycle at each (``controller_cycles``)."""
    truth = read_truth(truth_csv, session=1)
    rows = np.flatnonzero(truth["state"] == "ENABLED") if truth else np.array([], int)
    return truth, rows, controller_cycles(signals, truth, rows, profile.counter_modulo, period_s=period_s)


def _run_period(run: Path) -> float:
    summary = run / "summary.json"
    return json.loads(summary.read_text()).get("period_s", PERIOD_S) if summary.exists() else PERIOD_S


def run_misses(run: Path, truth_csv: Path, profile: Profile = DBC) -> tuple[list[int], list[int]]:
    """``misses`` of the run in ``run`` (its signals.npy) and the drive's ``truth_csv``."""
    signals = np.load(run / "signals.npy")
    return misses(signals, *_beside(signals, truth_csv, profile, _run_period(run)))


def run_record(run: Path, truth_csv: Path, profile: Profile = DBC) -> tuple[list[int], list[int], dict[int, float]]:
    """What a twin needs to be the run in ``run``: its ``misses`` and its ``command_delays``."""
    signals = np.load(run / "signals.npy")
    truth, rows, cycles = _beside(signals, truth_csv, profile, _run_period(run))
    return (*misses(signals, truth, rows, cycles), command_delays(truth, rows, cycles))


def judge(run: Path, truth_csv: Path, cfg: ControllerConfig, scenario: Scenario, traj: Trajectory,
          pacing: Pacing, profile: Profile = DBC, disowned: tuple[int, ...] = ()) -> Judged:
    """``run``: the controller's folder (signals.npy, summary.json); ``truth_csv``: the drive's record of the
    same run."""
    if dropped_path(run / "signals.npy").exists():
        raise ValueError(f"{run}: a run under a keep policy kept only some of its rows; judging its records "
                         "replays every row (run it with --keep all)")
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    stop_at = summary.get("stop_cycle")
    following_error_m = summary.get("limits", {}).get("following_error_m", FOLLOWING_ERROR_M)
    signals = np.load(run / "signals.npy")
    signals = signals[: int(np.max(np.flatnonzero(~np.isnan(signals[:, INDEX["cycle"]])), initial=-1)) + 1]
    truth, rows, cycles = _beside(signals, truth_csv, profile, traj.period_s)
    modulo = profile.counter_modulo
    figures: dict = {"cycles": len(signals), "drive_rows": len(rows)}
    figures["controller"] = replay_controller(signals, cfg, traj, profile, stop_at, following_error_m)
    figures["counts_differ"] = relative_counts_check(signals, truth, rows, cycles)
    figures["commands"] = applied_commands_check(signals, truth, scenario.hold_periods, traj.period_s, modulo,
                                                 disowned, cycles)
    figures["drive"] = replay_drive(signals, truth, rows, cycles, scenario, pacing)
    twin_summary, twin = run_direct_signals(cfg, scenario, traj, profile=profile, ctrl_c=False, stop_at=stop_at)
    n = min(len(twin), len(signals))
    differs = np.flatnonzero(np.any(twin[:n][:, U] != signals[:n][:, U], axis=1)
                             & (signals[:n, INDEX["enc_ok"]] == 1.0))
    lost, held = misses(signals, truth, rows, cycles)
    events = lost + held
    # the twin that meets the run's misses has no watchdog of its own: the record says whether the drive's
    # tripped (a run of SYNCs it served late is not held against the controller; ``replay_drive``); paced, it
    # meets the round trips on the drive's record too, and is then the run itself, command for command
    exact = pacing.on_wall_clock and not pacing.table_in_wall_time
    delays = command_delays(truth, rows, cycles) if exact else None
    met, met_signals = (twin_summary, twin) if not (events or delays) else run_direct_signals(
        cfg, without_watchdog(scenario), traj, profile=profile, ctrl_c=False, stop_at=stop_at, lost=lost,
        held=held, delays=delays)
    figures["twin_with_the_runs_misses"] = {a: {k: met["axes"][a][k] for k in ("e_max_um", "l2_e_um")}
                                            for a in ("x", "y")}
    m = min(len(met_signals), len(signals))
    unlike = np.flatnonzero(np.any(met_signals[:m][:, U] != signals[:m][:, U], axis=1)
                            & (signals[:m, INDEX["enc_ok"]] == 1.0))
    figures["twin_with_the_runs_record"] = {"round_trips": exact, "commands_differ": len(unlike),
                                            "first": int(unlike[0]) if len(unlike) else None}
    figures["twin"] = {"first_deviation": int(differs[0]) if len(differs) else None,
                       "first_event": min(events) if events else None, "held": len(held),
                       "without_counts": len(lost)}
    problems = []
    c = figures["controller"]
    if c["differ"] or not c["missed_alike"]:
        problems.append(f"the law on the logged counts gives other commands than logged: {c['differ']} of "
                        f"{c['commands']} (first at cycle {c['first']})")
    if figures["counts_differ"]:
        problems.append(f"{figures['counts_differ']} cycles used counts the drive did not latch")
    a = figures["commands"]
    broken = {k: a[k] for k in ("not_the_controllers", "unmatched", "changed_without_command") if a[k]}
    if broken:
        problems.append(f"the drive applied commands outside the rules: {broken}")
    if not pacing.table_in_wall_time and figures["drive"]["worst_count_offset"]:
        problems.append(f"the drive's model on its own record is {figures['drive']['worst_count_offset']} "
                        f"counts off its logged counts (first at row {figures['drive']['first_row_off']})")
    r = figures["twin_with_the_runs_record"]
    if exact and r["commands_differ"]:
        problems.append(f"the twin that meets the run's record (its misses and round trips) gives other commands: "
                        f"{r['commands_differ']} cycles (first at cycle {r['first']})")
    if figures["drive"]["model_left_enabled_at"] is not None:
        problems.append(f"the drive's model faulted at row {figures['drive']['model_left_enabled_at']} where "
                        f"its record stays enabled")
    figures["longest_silence_ms"] = longest_silence_ms(truth, rows)
    tw = figures["twin"]
    if tw["first_deviation"] is not None and not pacing.on_wall_clock and (
            tw["first_event"] is None or tw["first_deviation"] < tw["first_event"]):
        problems.append(f"the run leaves its twin at cycle {tw['first_deviation']} with no miss before it")
    return Judged(problems, figures, twin)


def judge_demo(out: Path, cfg: ControllerConfig, pacing: Pacing, profile: Profile = DBC,
               scenario: Scenario | None = None, traj: Trajectory | None = None) -> Judged:
    """``judge`` of a ``hilservo demo`` folder (signals.npy and truth.csv side by side), on the paper's
    circle and default machine unless told."""
    return judge(out, out / "truth.csv", cfg, scenario or default_scenario(), traj or paper_circle(), pacing,
                 profile)
