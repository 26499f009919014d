"""On a real SocketCAN vcan0 (this host's, or inside tools/vcan-vm): two processes, candump, cantools.

Run with ``pytest -m vcan``; skipped where vcan0 is not up. In the virtual machine Python runs ~45x
slower, so these tests run in lockstep and assert function, never timing.
"""

import shutil
import subprocess
import sys
import threading
import time

import cantools
import numpy as np
import pytest

from hilservo.bus.protocol import DBC_PATH, default_protocol
from hilservo.bus.transport import BusSpec, interface_is_up
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.processes import start_drive
from hilservo.rig.runs import demo, run_direct, run_on_bus
from hilservo.rt.clock import Pacing

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not interface_is_up("vcan0"), reason="needs vcan0 up (tools/setup-vcan or "
                                                                      "tools/vcan-vm)")]
VCAN = BusSpec("socketcan", "vcan0", {}, "test")


def parse_candump(path):
    """(frame id, data) of every frame in a ``candump -L`` log."""
    frames = []
    for line in open(path):
        fields = line.split()
        if len(fields) >= 3 and "#" in fields[2]:
            fid, data = fields[2].split("#")
            frames.append((int(fid, 16), bytes.fromhex(data)))
    return frames


@pytest.fixture(scope="module")
def circle_on_vcan0(tmp_path_factory):
    if shutil.which("candump") is None:
        pytest.skip("candump (can-utils) not installed")
    out = tmp_path_factory.mktemp("vcan")
    dump_dir = out / "candump"
    dump_dir.mkdir()
    candump = subprocess.Popen(["candump", "-l", "vcan0"], cwd=dump_dir)  # writes candump-<date>.log
    time.sleep(0.5)
    try:
        s = demo(VCAN, ControllerConfig(), out / "run", Pacing.LOCKSTEP)
    finally:
        time.sleep(0.5)
        candump.terminate()
        candump.wait(10)
    (log,) = dump_dir.glob("candump-*.log")
    return s, out, log


def test_the_whole_circle_runs_over_vcan0(circle_on_vcan0):
    s, out, _ = circle_on_vcan0
    assert s["completed"] and s["stable"], s["stop_reason"]
    assert s["transport"]["interface"] == "socketcan" and s["transport"]["channel"] == "vcan0"
    assert s["timing"]["deadline_misses"] == 0


def test_candump_log_decodes_with_no_unknown_frames(circle_on_vcan0):
    _, _, log = circle_on_vcan0
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                         stdin=open(log), capture_output=True, text=True, check=True)
    lines = out.stdout.splitlines()
    assert len(lines) > 3 * 3700
    assert not [ln for ln in lines if "Unknown frame id" in ln]


def test_frame_counts_and_counters(circle_on_vcan0):
    s, _, log = circle_on_vcan0
    p = default_protocol()
    frames = parse_candump(log)
    n = s["timing"]["cycles"]
    by_id = {}
    for fid, data in frames:
        by_id.setdefault(fid, []).append(data)
    for msg in (p.sync, p.encoder, p.dac):
        assert len(by_id[msg.frame_id]) == n, msg.name
        assert [msg.decode(d)[0] for d in by_id[msg.frame_id]] == [k % 256 for k in range(n)], msg.name


def test_decoded_frames_equal_the_controllers_log(circle_on_vcan0):
    _, out, log = circle_on_vcan0
    db = cantools.database.load_file(str(DBC_PATH))
    data = SignalLog.load(out / "run" / "signals.npy")
    p = default_protocol()
    enc = [db.decode_message(fid, d) for fid, d in parse_candump(log) if fid == p.encoder.frame_id]
    dac = [db.decode_message(fid, d) for fid, d in parse_candump(log) if fid == p.dac.frame_id]
    np.testing.assert_array_equal([e["x_position"] for e in enc], data[:, INDEX["x_count"]])
    np.testing.assert_array_equal([e["y_position"] for e in enc], data[:, INDEX["y_count"]])
    np.testing.assert_array_equal([d["x_voltage"] for d in dac], data[:, INDEX["u_x_v"]])
    np.testing.assert_array_equal([d["y_voltage"] for d in dac], data[:, INDEX["u_y_v"]])


def test_the_runs_own_bus_log_matches_candumps(circle_on_vcan0):
    """python-can's recorder saw exactly the frames candump saw, and can-utils' log2long reads its file.

    Frame by frame per ID, in order; across IDs the interleaving may differ: vcan has no arbitration, so
    two frames sent at once by different processes reach different listeners in either order.
    """
    _, out, log = circle_on_vcan0
    ours = parse_candump(out / "run" / "bus.log")
    theirs = parse_candump(log)
    assert len(ours) == len(theirs)
    for fid in {f for f, _ in theirs}:
        assert [d for f, d in ours if f == fid] == [d for f, d in theirs if f == fid], hex(fid)
    if shutil.which("log2long"):
        long = subprocess.run(["log2long"], stdin=open(out / "run" / "bus.log"), capture_output=True,
                              text=True, check=True).stdout.splitlines()
        assert len(long) == len(ours) and "vcan0" in long[0]


def test_results_equal_direct_mode(circle_on_vcan0, tmp_path):
    s, out, _ = circle_on_vcan0
    direct = run_direct(ControllerConfig(), out=tmp_path)
    assert s["axes"] == direct["axes"]
    a, b = SignalLog.load(out / "run" / "signals.npy"), SignalLog.load(tmp_path / "signals.npy")
    for name in ("x_count", "y_count", "u_x_v", "u_y_v"):
        np.testing.assert_array_equal(a[:, INDEX[name]], b[:, INDEX[name]])


def test_vcan0_going_down_mid_run_stops_cleanly(tmp_path):
    """Both processes: the controller stops with a one-line bus error and its results; firmware-sim zeroes
    its outputs, faults, writes its truth and exits non-zero with one line on stderr. No hang."""
    drive = start_drive(VCAN, None, Pacing.LOCKSTEP, tmp_path / "truth.csv")
    started = time.monotonic()
    timer = threading.Timer(4.0, lambda: subprocess.run(["ip", "link", "set", "down", "vcan0"], check=True))
    try:
        timer.start()
        s = run_on_bus(VCAN, ControllerConfig(), Pacing.LOCKSTEP, tmp_path)
        try:
            drive_code = drive.proc.wait(timeout=30)  # on its own: its bus is gone
        except subprocess.TimeoutExpired:
            drive_code = None
    finally:
        timer.cancel()
        subprocess.run(["ip", "link", "set", "up", "vcan0"], check=True)
        code, stdout, stderr = drive.stop()
    assert not s["completed"]
    assert "bus error" in s["stop_reason"] and "\n" not in s["stop_reason"]
    assert 0 < s["timing"]["cycles"] < 3744  # it ran, then stopped: no hang
    assert time.monotonic() - started < 300
    assert (tmp_path / "summary.json").exists() and (tmp_path / "signals.csv").exists()
    assert drive_code == 2, (drive_code, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("firmware-sim: error: bus error") and "Traceback" not in stderr
    assert '"fault_reason": "INTERNAL"' in stdout
    assert (tmp_path / "truth.csv").stat().st_size > 1000


def test_a_cia402_run_over_vcan0_decodes_with_the_generated_dbc(tmp_path):
    """The CiA 402 profile end to end on SocketCAN: firmware-sim --profile cia402 and the NMT master,
    candump -l of every frame, decoded by dbc/hilservo_cia402.dbc with no unknown frame."""
    from hilservo import PERIOD_S
    from hilservo.bus.profiles import Profile
    from hilservo.cia402 import dbcgen
    from hilservo.cia402.eds import eds_path
    from hilservo.motion.trajectory import circle

    if shutil.which("candump") is None:
        pytest.skip("candump (can-utils) not installed")
    dump_dir = tmp_path / "candump"
    dump_dir.mkdir()
    candump = subprocess.Popen(["candump", "-l", "vcan0"], cwd=dump_dir)
    time.sleep(0.5)
    profile = Profile.parse("cia402")
    drive = None
    try:  # a 2 mm circle with short ramps (445 cycles, 0.18 s), and no recorder (candump records): the VM
        # runs Python ~45x slower, and each process start costs it tens of seconds
        drive = start_drive(VCAN, None, Pacing.LOCKSTEP, None, None, profile.drive_args())
        s = run_on_bus(VCAN, ControllerConfig(), Pacing.LOCKSTEP, tmp_path / "run",
                       circle(PERIOD_S, 0.002, ramp_s=0.05, dwell_s=0.02), profile=profile)
    finally:
        if drive is not None:
            drive.stop()
        time.sleep(0.5)
        candump.terminate()
        candump.wait(10)
    assert s["completed"] and s["stable"], s["stop_reason"]
    assert s["cia402"]["axes"] == ["SWITCH_ON_DISABLED"] * 2
    (log,) = dump_dir.glob("candump-*.log")
    dbc = eds_path().with_name(dbcgen.DBC_NAME)
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc)],
                         stdin=open(log), capture_output=True, text=True, check=True)
    lines = out.stdout.splitlines()
    cycles = s["timing"]["cycles"]
    assert len(lines) >= 3 * cycles and not [ln for ln in lines if "Unknown frame id" in ln]
    for name in ("NMT(", "SYNC(", "TPDO1(", "RPDO1(", "TPDO2(", "RPDO2(", "SDO_REQUEST(", "SDO_RESPONSE(",
                 "HEARTBEAT("):
        assert any(name in ln for ln in lines), name
    frames = parse_candump(log)
    assert sum(1 for fid, _ in frames if fid == 0x080) == cycles  # one SYNC, with its counter, per cycle
    assert all(len(d) == 1 and 1 <= d[0] <= 240 for fid, d in frames if fid == 0x080)
