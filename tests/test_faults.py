"""The fault matrix with the real processes on the node-local bus: a fault, the reaction, what is left.

Reaction times are recorded, not held to timing limits here (this VM's scheduling decides them);
``tools/fault-matrix`` measures their spread for the README's table.
"""

import time

import numpy as np
import pytest

from firmware_sim.truth import TruthWriter
from hilservo.shared import codes
from hilservo.shared.pacing import Pacing
from hilservo.verify import faults

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

MODES = [Pacing.PACED, Pacing.REALTIME]  # paced: the fault logic decides; realtime: strict wall clock, wide margins


@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_controller_killed_mid_motion_trips_the_drive_watchdog(local_bus, tmp_path, mode):
    r = faults.controller_killed(local_bus, tmp_path, mode)
    # the master went silent while the table moved: by the kill, or (strict) by a pause of the host before it
    # that the drive's wall-clock watchdog rightly took for a lost master; the drive cannot tell, nor must it
    assert r["killed_mid_motion"] or r["fault_before_kill"], r
    assert r["fault_reason"] == "WATCHDOG", r
    # paced: the drive's own running time without SYNC, so its pauses are already left out; strict: wall
    # time since the last command, which the drive's pauses (measured) may lengthen
    slack_ms = 5.0 + (r["drive_pause_total_ms"] if mode is Pacing.REALTIME else 0.0)
    assert r["limit_ms"] - 1e-3 <= r["reaction_ms"] <= r["limit_ms"] + slack_ms, r
    assert r["bus_reaction_ms"] is not None and r["state_frame_after_ms"] is not None  # EMCY and FAULT state
    assert r["truth_last_state"] == "FAULT" and r["truth_last_u_v"] == (0.0, 0.0)  # outputs zeroed
    assert r["drive_exit_code"] == 0
    # the SIGKILLed controller's memory-mapped log: every cycle it sent a SYNC for (all but the last 100 ms)
    assert r["killed_signal_rows"] >= r["syncs_on_bus"] - 250 and r["syncs_on_bus"] > 250


@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_emulator_killed_mid_run_stops_the_controller_with_its_results(local_bus, tmp_path, mode):
    r = faults.emulator_killed(local_bus, tmp_path, mode)
    # the drive went silent mid-run: by the kill, or by a stall of its CPU before it (CI: 250 ms, this test's
    # process with it), which the controller rightly took for a lost drive first; it cannot tell, nor must it.
    # Either way every figure below is measured from the drive's last frame on the bus.
    assert r["killed_mid_run"] or r["drive_silent_before_kill_ms"] >= r["drive_timeout_ms"], r
    assert r["exit_code"] == 1 and r["stderr_lines"] == 0
    assert "drive lost: no frame from it for" in r["message"]
    assert {"summary.json", "signals.npy", "signals.csv", "bus.log"} <= set(r["files"])
    assert r["rows_saved"] >= r["syncs_on_bus"] > 250  # a row for every cycle it ran, up to the kill
    assert r["reaction_ms"] >= r["drive_timeout_ms"]
    # no SYNC long after the drive died: strict, one a period until the timeout (which the controller's
    # pauses may lengthen); paced, the controller waits for the drive instead of sending more
    bound = r["drive_timeout_ms"] + r["controller_pause_total_ms"] + 5
    assert r["bus_sync_after_drive_ms"] <= bound, r
    # the SIGKILLed drive's truth.csv (its writer thread flushes every 100 ms): all but the last 100 ms, and
    # what the writer had not yet had its turn for: the GIL's switch interval (5 ms), and any stall of the
    # drive's process, which the bus shows as a gap in its replies (CI lost 398 rows, 159 ms, on a day of
    # 53 ms stalls)
    assert r["truth_lost_ms"] is not None and r["killed_truth_rows"] > 0, r  # its last row's reply is on the bus
    assert r["truth_lost_ms"] <= TruthWriter.FLUSH_EVERY_S * 1e3 + 10 + r["drive_stalled_in_lost_ms"], r


@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_estop_from_another_process_disables_the_drive_at_once(local_bus, tmp_path, mode):
    r = faults.estop_during_motion(local_bus, tmp_path, mode)
    assert r["moving"], r
    assert r["estop_confirmed"]
    assert r["fault_reason"] == "ESTOP", r
    assert r["commands_applied_after"] == 0  # no command moved the table after the e-stop
    assert r["controller_exit_code"] == 1 and "drive emergency: ESTOP" in r["controller_message"]


def _frame_fault_spec(local_bus):
    import random

    from hilservo.shared.transport import LOCAL_GROUP, BusSpec

    port = local_bus.options["port"]
    return lambda: BusSpec("hilservo_udp", LOCAL_GROUP, {"port": port + random.randint(1, 50)}, "test")


@pytest.mark.slow
@pytest.mark.parametrize("inject,mode", [("drop=0.05,seed=2", Pacing.PACED),
                                         ("late=0.02,dup=0.02,seed=3", Pacing.PACED),
                                         ("late=0.02,dup=0.02,seed=4", Pacing.REALTIME)], ids=str)
def test_lost_late_and_duplicated_frames_never_apply_a_stale_command(local_bus, tmp_path, inject, mode):
    """The controller's frames lost, delayed past the next SYNC or duplicated: the run completes, the
    damage is counted on both sides, and every command the drive applied is the one the controller
    computed for that very SYNC (a late or repeated one is rejected by its counter)."""
    r = faults.frame_faults(_frame_fault_spec(local_bus), tmp_path, inject, seconds=1.5, mode=mode,
                            clean=False)
    bad = r["injected"]
    # it completes, or (strict) a pause of the host past the margins stopped it, as the records show: past the
    # drive's watchdog (100 ms; the controller then stops on the drive's fault) or the controller's 250 ms
    if not bad["completed"]:
        paused = max(bad.get("controller_pause_max_ms") or 0.0, bad.get("drive_pause_max_ms") or 0.0)
        watchdog_ms = faults.STRICT_WATCHDOG_PERIODS * faults.PERIOD_S * 1e3
        margin_ms = 0.9 * watchdog_ms if bad["stop_reason"].startswith("drive emergency: WATCHDOG") else 250.0
        assert mode is Pacing.REALTIME and paused >= margin_ms, (bad["stop_reason"], paused)
    counts = bad["injected"]
    assert counts["dropped"] + counts["late"] + counts["duplicated"] > 50
    assert bad["commands"] == {**bad["commands"], "not_the_controllers": 0, "unmatched": 0,
                               "changed_without_command": 0}
    from hilservo.shared.protocol import default_protocol

    p = default_protocol()
    none = {"dropped": 0, "late": 0, "duplicated": 0}
    dac, sync = (counts["by_id"].get(f"0x{m.frame_id:03x}", none) for m in (p.dac, p.sync))
    # every late and repeated frame was refused, by its counter (stale), or by its time where the SYNC after
    # it was lost (late: after its cycle's end); nothing else was stale (a DAC_COMMAND held back in the last
    # cycle goes out after the DISABLE, or not at all: refused as "not enabled")
    d = bad["drive"]
    by_counter = d["stale_commands"] + d["commands_while_not_enabled"]
    assert by_counter <= dac["late"] + dac["duplicated"]
    assert by_counter + d["late_commands"] >= dac["late"] + dac["duplicated"] - 1
    assert sync["late"] + sync["duplicated"] - 1 <= bad["drive"]["stale_syncs"] <= sync["late"] + sync["duplicated"]


def _scenario_file(tmp_path, events: str = "") -> str:
    from firmware_sim.scenario import builtin_scenario_path

    path = tmp_path / "scenario.toml"
    path.write_text(builtin_scenario_path().read_text() + events)
    return str(path)


def _demo(local_bus, tmp_path, *args, timeout=120):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "hilservo", "demo", "--out", str(tmp_path / "run"),
                           *local_bus.cli_args(), *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_following_error_with_the_processes(local_bus, tmp_path):
    """A 12 V disturbance on X (a jammed axis) in firmware-sim: the controller sees its error pass 1 mm,
    faults the drive with FOLLOWING_ERROR and stops; the drive's report says so."""
    events = '\n[[events]]\nat_s = 0.3\naxis = "x"\nkind = "disturbance"\nforce_v = -12.0\n'
    out = _demo(local_bus, tmp_path, "--mode", "lockstep", "--scenario", _scenario_file(tmp_path, events=events))
    assert out.returncode == 1 and "following error" in out.stdout and "(limit 1 mm): drive faulted" in out.stdout
    import json

    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["drive"]["fault"]["reason"] == "FOLLOWING_ERROR"


@pytest.mark.slow
def test_soft_travel_limit_with_the_processes(local_bus, tmp_path):
    """X may not go below -5 mm: the circle does (to -20 mm), the drive faults with TRAVEL_LIMIT at the
    first SYNC past it and zeroes its outputs."""
    import json

    from hilservo.analysis.summary import read_truth

    scenario = _scenario_file(tmp_path)
    text = open(scenario).read().replace("travel_min_m = -0.25", "travel_min_m = -0.005", 1)
    open(scenario, "w").write(text)
    out = _demo(local_bus, tmp_path, "--mode", "lockstep", "--scenario", scenario)
    assert out.returncode == 1 and "TRAVEL_LIMIT" in out.stdout
    truth = read_truth(tmp_path / "run" / "truth.csv")
    first = list(truth["state"]).index("FAULT")
    assert truth["x_pos_m"][first] < -0.005 <= truth["x_pos_m"][first - 1]  # at the first SYNC past the limit
    assert truth["x_u_v"][first] == 0.0 and truth["y_u_v"][first] == 0.0
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["drive"]["fault"]["reason"] == "TRAVEL_LIMIT"


@pytest.mark.figures
@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_ctrl_c_with_the_processes_is_a_controlled_stop_with_complete_results(local_bus, tmp_path, mode):
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    margins = faults.STRICT_CONTROLLER_ARGS if mode is Pacing.REALTIME else []
    proc = subprocess.Popen([sys.executable, "-m", "hilservo", "run", "--mode", mode.value, "--seconds", "10",
                             "--out", str(tmp_path / "ctl"), *local_bus.cli_args(), *margins],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    from hilservo.rig.processes import start_drive

    drive = start_drive(local_bus, None, mode, tmp_path / "truth.csv", None,
                        faults.STRICT_DRIVE_ARGS if mode is Pacing.REALTIME else [])
    try:
        proc.stdout.readline()
        time.sleep(1.0)
        os.kill(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        _, drive_out, _ = drive.stop()
    from hilservo.rig.processes import drive_report
    assert proc.returncode == 1 and "Traceback" not in stderr
    assert "controlled stop" in stdout
    s = json.loads((tmp_path / "ctl" / "summary.json").read_text())
    assert "controlled stop" in s["stop_reason"]
    for name in ("signals.npy", "signals.csv", "summary.json", "errors.png", "bus.log"):
        assert (tmp_path / "ctl" / name).exists()
    assert drive_report(drive_out)["state"] == "DISABLED"  # disabled by the controller, not faulted
    import dataclasses

    from firmware_sim.scenario import default_scenario
    from hilservo.loop.signal_log import INDEX, SignalLog
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct_signals
    from hilservo.verify import records

    # both records replay to what they logged, the stop included (planned at the cycle on record)
    traj = repeated(paper_circle(), 10.0)
    machine = default_scenario()
    if mode is Pacing.REALTIME:  # the drive ran with the strict margins' watchdog
        machine = dataclasses.replace(machine, watchdog_periods=faults.STRICT_WATCHDOG_PERIODS)
    judged = records.judge(tmp_path / "ctl", tmp_path / "truth.csv", ControllerConfig(), machine, traj, mode)
    assert judged, (judged.problems, judged.figures)
    # at rest by the disable wherever the run's twin is: the same stop direct, the counts lost and the commands
    # held at the cycles this run lost and held them (a stall of the drive's CPU in the ramp leaves a blind
    # stop: test_direct has its exact outcomes); the drive's truth agrees with what the controller measured
    # (the judge's counts). A slot strict real time skipped (the table moved on in wall time, no cycle of the
    # controller's: 258 of them in one CI run) no twin meets; the records judged above explain those
    data = SignalLog.load(tmp_path / "ctl" / "signals.npy")
    lost, held = records.run_misses(tmp_path / "ctl", tmp_path / "truth.csv")
    _, twin = run_direct_signals(ControllerConfig(), traj=traj, ctrl_c=False, stop_at=s["stop_cycle"], lost=lost,
                                 held=held)
    meets = mode is not Pacing.REALTIME or s["timing"]["overruns"] == 0

    def rest_ptp(d):
        last = np.flatnonzero(d[:, INDEX["enc_ok"]] == 1.0)[-40:]  # the last 16 ms measured, before the disable
        return max(np.ptp(d[last, INDEX["x_count"]]), np.ptp(d[last, INDEX["y_count"]]))

    # at full feed the table covers 1.9 mm in 16 ms; at rest it creeps a few um under the servo
    if meets and rest_ptp(twin) < 20:
        assert rest_ptp(data[: s["timing"]["cycles"]]) < 20, (len(lost), len(held), rest_ptp(twin))


@pytest.mark.slow
def test_commands_move_the_table_only_when_enabled(local_bus):
    """DAC_COMMAND frames from anyone while the drive is DISABLED are counted and not applied; after a
    fault ENABLE is refused until FAULT_RESET (tests/test_commands.py has the e-stop half)."""
    import can

    from hilservo.loop.dbc_link import DbcLink
    from hilservo.rig.processes import drive_report, start_drive
    from hilservo.shared.protocol import default_protocol
    from hilservo.shared.transport import open_bus

    p = default_protocol()
    drive = start_drive(local_bus, None, Pacing.REALTIME, None)
    bus = open_bus(local_bus)
    try:
        link = DbcLink(bus, p, 0.1)
        assert link.wait_state(codes.DISABLED, 5.0)
        for k in range(50):
            bus.send(can.Message(arbitration_id=p.sync.frame_id, data=p.sync.encode(k), is_extended_id=False))
            bus.send(can.Message(arbitration_id=p.dac.frame_id, data=p.dac.encode(k, 5.0, -5.0), is_extended_id=False))
            time.sleep(0.0004)
    finally:
        bus.shutdown()
        _, stdout, _ = drive.stop()
    report = drive_report(stdout)
    assert report["drive"]["commands_while_not_enabled"] == 50 and report["state"] == "DISABLED"


@pytest.mark.slow
def test_garbage_frames_on_the_bus_do_not_change_the_control(local_bus, tmp_path):
    """Random frames from a third party during a lockstep run with the processes: unknown IDs, the
    protocol's IDs with wrong lengths, and DRIVE_STATE / EMERGENCY payloads whose values are outside the
    DBC's tables. On a bus shared on purpose (``--shared-bus``: a frame with a node's own ID is counted, not
    the end of the run; by default it is, tests/test_foreign_frames.py) the run is bit-identical to the
    direct one, and both sides counted what they ignored.
    (A well-formed frame on a protocol ID is a real frame: CAN has no sender address.)"""
    import random
    import threading

    import can

    from hilservo.loop.signal_log import SignalLog
    from hilservo.rig.experiment import ControllerConfig
    from hilservo.rig.runs import RunOptions, demo, run_direct
    from hilservo.shared.protocol import default_protocol
    from hilservo.shared.transport import open_bus

    p = default_protocol()
    direct_dir = tmp_path / "direct"
    run_direct(ControllerConfig(), out=direct_dir)
    stop = threading.Event()
    sent = {"n": 0}
    rng = random.Random(5)
    lengths = {m.frame_id: m.length for m in (p.sync, p.encoder, p.dac, p.drive_state, p.emergency,
                                               p.control_command)}

    def frame() -> can.Message:
        kind = rng.randrange(3)
        if kind == 0:  # an ID the protocol does not use
            fid = rng.choice([0x7FF, 0x123, 0x555, 0x300, 0x182, 0x202, 0x011])
            data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 8)))
        elif kind == 1:  # a protocol ID with a wrong length
            fid = rng.choice(sorted(lengths))
            n = rng.choice([k for k in range(9) if k != lengths[fid]])
            data = bytes(rng.randrange(256) for _ in range(n))
        else:  # a drive frame with values outside the DBC's tables
            fid = rng.choice([p.drive_state.frame_id, p.emergency.frame_id])
            data = bytearray(rng.randrange(256) for _ in range(lengths[fid]))
            if fid == p.emergency.frame_id:
                data[0] = rng.randrange(7, 256)  # no such fault reason
            else:
                data[0] = (data[0] & 0xF0) | rng.randrange(3, 16)  # no such state
        return can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False)

    def noise():
        bus = open_bus(local_bus)
        try:
            while not stop.is_set():
                bus.send(frame())
                sent["n"] += 1
                time.sleep(0.002)
        finally:
            bus.shutdown()

    thread = threading.Thread(target=noise, daemon=True)
    thread.start()
    try:
        s = demo(local_bus, ControllerConfig(), tmp_path / "bus", Pacing.LOCKSTEP, options=RunOptions(shared_bus=True))
    finally:
        stop.set()
        thread.join(5)
    assert s["completed"] and sent["n"] > 100
    assert s["counters"]["foreign_frames"] > 0 and s["drive"]["own_ids"]["foreign_frames"] > 0
    a, b = SignalLog.load(direct_dir / "signals.npy"), SignalLog.load(tmp_path / "bus" / "signals.npy")
    cols = [i for i in range(a.shape[1]) if i not in (14, 15, 16)]
    assert np.array_equal(a[:, cols], b[:, cols], equal_nan=True)
    node = s["drive"]["node"]
    assert node["unknown_ids"] > 20 and node["wrong_lengths"] > 20
    ours = s["counters"]
    assert ours["unknown_ids"] > 20 and ours["wrong_lengths"] > 20 and ours["bad_payloads"] > 20
