"""The three runners against each other: direct, in-process virtual bus, two processes over a bus."""

import csv
import json
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import demo, run_direct, run_virtual
from hilservo.shared.pacing import Pacing, pacing_of_label
from hilservo.shared.protocol import DBC_PATH, default_protocol
from hilservo.verify import records

COMPARED = ("x_count", "y_count", "u_x_v", "u_y_v", "r_x_m", "r_y_m", "v_x_m_s", "v_y_m_s")


def same_signals(a, b):
    for name in COMPARED:
        np.testing.assert_array_equal(a[:, INDEX[name]], b[:, INDEX[name]], err_msg=name)


@pytest.fixture(scope="module")
def direct_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("direct")
    s = run_direct(ControllerConfig(), out=out)
    return s, SignalLog.load(out / "signals.npy")


def test_virtual_bus_is_bit_identical_to_direct(direct_run, tmp_path):
    s = run_virtual(ControllerConfig(), out=tmp_path)
    assert s["completed"]
    same_signals(direct_run[1], SignalLog.load(tmp_path / "signals.npy"))
    assert s["axes"] == direct_run[0]["axes"]


@pytest.mark.slow
def test_two_processes_in_lockstep_over_the_node_local_bus(direct_run, local_bus, tmp_path):
    """firmware-sim and a bus recorder as processes, the controller here; then the candump log."""
    s = demo(local_bus, ControllerConfig(), tmp_path, Pacing.LOCKSTEP)
    assert s["completed"] and s["stable"]
    # PD + ZPETC on the paper's circle within the bound of test_direct
    assert s["axes"]["x"]["e_max_um"] < 15.0 and s["axes"]["y"]["e_max_um"] < 15.0
    # the bus carried exactly what the controller computed: identical to the in-process run
    same_signals(direct_run[1], SignalLog.load(tmp_path / "signals.npy"))
    assert s["timing"]["deadline_misses"] == 0
    n = s["timing"]["cycles"]
    # truth: one row per period, header as documented
    with open(tmp_path / "truth.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == n
    assert {"t_s", "x_pos_m", "y_pos_m", "x_u_v", "y_u_v", "state"} <= rows[0].keys()
    assert {r["state"] for r in rows} == {"ENABLED"}
    # candump log: every frame decodes with the DBC, per-ID counts match the cycles, counters consecutive
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             stdin=open(tmp_path / "bus.log"), capture_output=True, text=True, check=True)
    lines = decoded.stdout.splitlines()
    assert not [ln for ln in lines if "Unknown frame id" in ln]
    names = Counter(ln.split(" :: ")[1].split("(")[0] for ln in lines)
    assert names["SYNC"] == names["ENCODER"] == names["DAC_COMMAND"] == n
    p = default_protocol()
    counters = []
    for ln in open(tmp_path / "bus.log"):
        frame = ln.split()[2]
        fid, data = frame.split("#")
        if int(fid, 16) == p.sync.frame_id:
            counters.append(p.sync.decode(bytes.fromhex(data))[0])
    assert counters == [k % 256 for k in range(n)]
    # python-can's player replays the log (here onto a virtual bus)
    replay = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", "replay",
                             str(tmp_path / "bus.log")], capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stderr
    import can
    assert sum(1 for _ in can.LogReader(tmp_path / "bus.log")) == len(lines)


@pytest.mark.slow
def test_a_demo_stopped_early_is_judged_against_a_twin_stopped_at_the_same_cycle(local_bus, tmp_path):
    """Ctrl-C 2000 cycles into a 60 s lockstep demo: its twin is the same stop direct, not the whole path (a
    300 s demo stopped at 8 s took 15.8 s to exit for that, and was judged degraded against the circle's e_M)."""
    import signal
    import time

    import children

    from hilservo.console.live import RunFolder

    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "hilservo", "demo", "--clock", "lockstep", "--seconds", "60",
                             "--out", str(out), *local_bus.cli_args()], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=children.ENV)
    folder, deadline = RunFolder(out), time.monotonic() + 300
    while folder.rows() < 2000 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)  # the loop runs (a fence on its rows, not a sleep): Ctrl-C lands mid-path
    proc.send_signal(signal.SIGINT)
    stdout, stderr = children.communicate(proc, 300, "the stopped demo")
    s = json.loads((out / "summary.json").read_text())
    assert "controlled stop" in s["stop_reason"] and s["stop_cycle"] >= 2000, (s["stop_reason"], stderr)
    assert s["timing"]["cycles"] < 60 / 0.0004 // 10
    # lockstep is its twin bit for bit, the stop included: every ratio exactly 1
    assert set(s["twin"]["e_max_ratio"].values()) == set(s["twin"]["l2_e_ratio"].values()) == {1.0}, s["twin"]
    assert s["twin"]["axes"]["y"]["e_max_um"] == s["axes"]["y"]["e_max_um"]
    assert s["timing_verdict"]["verdict"] == "held" and proc.returncode == 1, stdout


@pytest.mark.figures
@pytest.mark.slow
@pytest.mark.host
def test_demo_in_real_time_from_the_command_line(local_bus, tmp_path):
    """THE main job, as a user runs it (``--mode auto``: it probes the host and runs paced where the host
    pauses); timing is recorded but not asserted (benchmarks do that). No retry: a pause of this host is
    absorbed by the paced clock, not by a second attempt."""
    cmd = [sys.executable, "-m", "hilservo", "demo", "--out", str(tmp_path), "--interface", "udp_multicast",
           "--channel", local_bus.channel, "--port", str(local_bus.options["port"])]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] and s["stable"], out.stderr + out.stdout
    # both processes' records: each side's replay gives its logged values, no command outside the rules
    judged = records.judge_demo(tmp_path, ControllerConfig(), pacing_of_label(s["mode"]))
    assert judged, (judged.problems, judged.figures)
    # 0, or 3 where this host made the run's timing fail: then the headline says so first
    assert out.returncode == (3 if s["timing_verdict"]["verdict"] == "failed" else 0), out.stderr + out.stdout
    if out.returncode == 3:
        assert "TIMING FAILED: " in out.stdout
    for key in ("mode", "controller"):
        assert key in s
    assert s["transport"]["interface"] == "udp_multicast" and s["transport"]["channel"].startswith("ff01:")
    for axis in ("x", "y"):
        assert set(s["axes"][axis]) == {"e_max_um", "l2_e_um", "l2_u_v", "c_u"}
    t = s["timing"]
    assert t["cycles"] == 3744 and isinstance(t["deadline_misses"], int)
    for key in ("rtt_us", "period_error_us"):
        assert set(t[key]) == {"p50", "p99", "max"} and t[key]["p50"] is not None
    for name in ("signals.csv", "truth.csv", "bus.log", "errors.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert "round trip" in out.stdout
    # the probe's verdict line, its figures, and what the run absorbed
    host = s["host"]
    assert host["verdict"] in out.stdout and host["chosen_mode"] == s["mode"] in ("paced", "realtime")
    assert {"p50", "p99", "p99.9", "max"} == set(host["late_us"])
    for key in ("late_over_period", "late_over_10ms", "stalls_on_both_cpus_share"):
        assert key in host
    assert isinstance(t["host_pauses"], int) and t["host_pause_max_ms"] >= 0.0 and t["host_pause_total_ms"] >= 0.0
    assert 0.0 < t["realtime_factor"] <= 1.01
