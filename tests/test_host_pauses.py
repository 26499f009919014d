"""Pauses with the real processes: frozen with SIGSTOP for a chosen time, as the host freezes them.

Paced, a pause of both processes (the whole host, as 94-95 % of this VM's stalls are) costs at most a
missed cycle and never moves the table; strict real time is what it says; a controller frozen alone is
its drive's watchdog trip; and the children of a SIGKILLed demo leave with it.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from firmware_sim.scenario import default_scenario
from hilservo.analysis.summary import read_truth
from hilservo.motion.trajectory import repeated
from hilservo.rig.experiment import ControllerConfig, paper_circle
from hilservo.rt.clock import PACED_ENC_WAIT_PERIODS
from hilservo.shared.pacing import Pacing
from hilservo.verify import faults, records

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

T = 0.0004


def freeze(pids, seconds, last_behind_s=0.0):
    """SIGSTOP ``pids`` for ``seconds``; they resume in reverse order, the first of them ``last_behind_s``
    after the others (a process the host gives its CPU back to later)."""
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    for pid in reversed(pids[1:]):
        os.kill(pid, signal.SIGCONT)
    time.sleep(last_behind_s)
    os.kill(pids[0], signal.SIGCONT)


def run_with_pauses(local_bus, out, mode, pauses_s, frozen=("controller", "drive"), seconds=2.5, drive_args=(),
                    last_behind_s=0.0):
    with faults._Rig(local_bus, out, list(drive_args), mode) as rig:
        ctl = rig.controller(["--seconds", str(seconds)])
        pids = {"controller": ctl.pid, "drive": rig.drive.proc.pid}
        for p in pauses_s:
            time.sleep(0.3)
            freeze([pids[name] for name in frozen], p, last_behind_s)
        stdout, _ = ctl.communicate(timeout=120)
    summary = json.loads((out / "controller" / "summary.json").read_text())
    return ctl.returncode, stdout, summary, read_truth(out / "truth.csv"), rig


@pytest.mark.slow
def test_paced_rig_absorbs_pauses_of_the_whole_host(local_bus, tmp_path):
    code, stdout, s, truth, _ = run_with_pauses(local_bus, tmp_path, Pacing.PACED, [0.06, 0.06, 0.06])
    assert s["completed"] and s["stable"], stdout
    # the exit code is the run's timing verdict (3: failed), which this host's own pauses besides these three
    # decide; what the three cost is judged below, from the drive's record, and the run from both records
    assert code == (3 if s["timing_verdict"]["verdict"] == "failed" else 0), stdout
    judged = records.judge(tmp_path / "controller", tmp_path / "truth.csv", ControllerConfig(), default_scenario(),
                           repeated(paper_circle(), 2.5), Pacing.PACED)
    assert judged, (judged.problems, judged.figures)
    t = s["timing"]
    assert t["host_pauses"] >= 3 and t["host_pause_max_ms"] >= 50.0 and t["host_pause_total_ms"] >= 150.0
    assert t["realtime_factor"] < 0.97  # the rig's time waited
    enabled = truth["state"] == "ENABLED"
    # the table advanced exactly one period per SYNC, through every pause: it never moved on alone
    assert np.allclose(np.diff(truth["t_s"][enabled]), T, rtol=0, atol=1e-9)
    gaps = np.flatnonzero(np.diff(truth["sync_arrival_s"][enabled]) > 0.05)
    assert len(gaps) >= 3  # ... while the wall clock jumped by each pause (truth keeps both times)
    on_time, cycles = truth["on_time"][enabled], truth["cycle"][enabled].astype(int)
    replies = records.reply_delays(tmp_path / "bus.log")  # by the recorder, for each SYNC on the bus
    short_wait = PACED_ENC_WAIT_PERIODS * T
    for g in gaps:  # each pause cost at most one missed cycle; any other near it the drive answered too late
        # for (the host, resuming, gave its CPU to another first: the recorder saw the ENCODER come late)
        window = range(max(g - 2, 0), g + 4)
        missed = [i for i in window if on_time[i] == 0]
        unexplained = [i for i in missed[1:] if replies[cycles[i]] < short_wait]
        assert not unexplained, [(i, on_time[i], replies[cycles[i]]) for i in window]
    # and it tracks: within 30 um, or as the twin tracks that meets the same misses (where the host, beside the
    # three pauses, made the drive hold many more commands: each of them on its record)
    met = judged.figures["twin_with_the_runs_misses"]
    for axis in ("x", "y"):
        assert s["axes"][axis]["e_max_um"] < max(30.0, 1.5 * met[axis]["e_max_um"]), (axis, met, judged.figures["twin"])


@pytest.mark.slow
def test_strict_real_time_is_strict_a_pause_of_the_host_trips_the_watchdog(local_bus, tmp_path):
    """The same pause, strict: the table moved in wall time without commands (held 3 periods, then coasting)
    and the drive's 20 ms watchdog faulted it; the controller stops on the EMCY."""
    code, stdout, s, truth, rig = run_with_pauses(local_bus, tmp_path, Pacing.REALTIME, [0.06], seconds=5.0,
                                                  drive_args=["--watchdog-periods", "50"])  # the pause well inside
    report = faults.drive_report(rig.drive_stdout)
    assert code == 1 and not s["completed"], (code, s["stop_reason"], report.get("fault"), report.get("pauses"),
                                              s["timing"], rig.drive_stdout[-2000:])
    assert report["fault"]["reason"] == "WATCHDOG" and report["fault"]["after_last_command_ms"] >= 20.0
    assert truth["state"][-1] == "FAULT" and truth["x_u_v"][-1] == 0.0 and truth["y_u_v"][-1] == 0.0
    assert report["drive"]["coasts"] >= 1  # the output went to zero 1.6 ms after the last command


@pytest.mark.slow
def test_strict_a_drive_resumed_behind_its_controller_faults_and_the_run_ends_on_it(local_bus, tmp_path):
    """The same pause, the drive resumed 20 ms after the controller (50 SYNCs queued for it): its watchdog
    EMERGENCY names the last SYNC it took before the pause, which the controller cannot place among the
    SYNCs it sent just now, yet the drive's FAULT heartbeat with it ends the run; the controller does not
    go on commanding a faulted drive (a fresh clone's CI saw 2315 such commands refused)."""
    code, stdout, s, truth, rig = run_with_pauses(local_bus, tmp_path, Pacing.REALTIME, [0.06], seconds=5.0,
                                                  frozen=("drive", "controller"), last_behind_s=0.02,
                                                  drive_args=["--watchdog-periods", "50"])
    report = faults.drive_report(rig.drive_stdout)
    assert code == 1 and s["stop_reason"].startswith("drive emergency: WATCHDOG"), (s["stop_reason"], s["own_ids"])
    assert report["fault"]["reason"] == "WATCHDOG"
    assert report["drive"]["commands_while_not_enabled"] <= 2, report["drive"]
    assert truth["state"][-1] == "FAULT"


@pytest.mark.slow
def test_paced_controller_frozen_alone_is_a_watchdog_trip_of_its_drive(local_bus, tmp_path):
    """The controller alone stops for 0.8 s while its drive runs: past the drive's 500 ms of running time
    without SYNC, the drive faults on its watchdog (the table, paced, waited meanwhile)."""
    code, stdout, s, truth, rig = run_with_pauses(local_bus, tmp_path, Pacing.PACED, [0.8], frozen=("controller",))
    report = faults.drive_report(rig.drive_stdout)
    assert code == 1 and "WATCHDOG" in s["stop_reason"]
    assert report["fault"]["reason"] == "WATCHDOG"
    assert 500.0 <= report["fault"]["sync_silence_ms"] <= 510.0
    assert truth["state"][-1] == "FAULT" and truth["x_u_v"][-1] == 0.0 and truth["y_u_v"][-1] == 0.0


def children_of(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(c) for c in fh.read().split()]
    except FileNotFoundError:
        return []


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


@pytest.mark.slow
def test_sigkill_of_the_demo_takes_its_children_and_leaves_the_drive_faulted(local_bus, tmp_path):
    out = tmp_path / "demo"
    demo = subprocess.Popen([sys.executable, "-m", "hilservo", "demo", "--mode", "paced", "--out", str(out),
                             *local_bus.cli_args()], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        faults.wait_cycling(out / "truth.csv", rows=600, proc=demo)
        kids = children_of(demo.pid)
        assert len(kids) == 2  # firmware-sim and the recorder
        demo.send_signal(signal.SIGKILL)
        demo.communicate(timeout=10)
        time.sleep(2.0)
        left = [k for k in kids if alive(k)]
    finally:
        for k in children_of(demo.pid):
            os.kill(k, signal.SIGKILL)
    assert left == []
    truth = read_truth(out / "truth.csv")
    assert truth["state"][-1] == "FAULT" and truth["x_u_v"][-1] == 0.0 and truth["y_u_v"][-1] == 0.0
    assert "ENABLED" in set(truth["state"])
    assert (out / "bus.log").stat().st_size > 0  # the recorder flushed its log as it left
