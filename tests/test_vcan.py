"""On a real SocketCAN vcan0 (this host's, or inside tools/vcan-vm): two processes, candump, cantools.

Run with ``pytest -m vcan``; skipped where vcan0 is not up. In the virtual machine Python runs ~45x
slower, so these tests run in lockstep and assert function, never timing.
"""

import argparse
import contextlib
import io
import shutil
import subprocess
import sys
import threading
import time

import cantools
import numpy as np
import pytest

from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.motion.trajectory import circle
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.processes import start_drive
from hilservo.rig.runs import RunOptions, demo, run_direct, run_on_bus
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.shared.protocol import DBC_PATH, default_protocol
from hilservo.shared.transport import BusSpec, interface_is_up

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not interface_is_up("vcan0"), reason="needs vcan0 up (tools/setup-vcan or "
                                                                      "tools/vcan-vm)")]
VCAN = BusSpec("socketcan", "vcan0", {}, "test")


def patient_scenario(directory) -> str:
    """The paper's table with a lockstep watchdog of 60 s of wall time, not 1 s: the VM's one emulated CPU
    serves the controller, the drive and candump, and a stall of the host stops the guest whole, so a second
    without a SYNC is no sign of a dead master there. These tests assert function, never timing."""
    from firmware_sim.scenario import builtin_scenario_path

    text = builtin_scenario_path().read_text()
    assert text.count("[drive]\n") == 1
    path = directory / "paper_xy_patient.toml"
    path.write_text(text.replace("[drive]\n", "[drive]\nlockstep_watchdog_s = 60.0\n"))
    return str(path)


def parse_candump(path):
    """(frame id, data) of every frame in a ``candump -L`` log."""
    frames = []
    for line in open(path):
        fields = line.split()
        if len(fields) >= 3 and "#" in fields[2]:
            fid, data = fields[2].split("#")
            frames.append((int(fid, 16), bytes.fromhex(data)))
    return frames


def cantools_decode(log, dbc) -> list[str]:
    """The lines of ``cantools decode --single-line DBC < LOG``: cantools' own decode subcommand, its parser
    and its function, run here. The CLI (``python -m cantools``) first loads every subcommand, the plot one
    with matplotlib, which costs the VM about 45 s a call; tests/test_runners.py runs the CLI itself."""
    from cantools.subparsers import decode

    parser = argparse.ArgumentParser(prog="cantools")
    decode.add_subparser(parser.add_subparsers())
    args = parser.parse_args(["decode", "--single-line", str(dbc)])
    out = io.StringIO()
    with open(log) as fh, contextlib.redirect_stdout(out):
        stdin, sys.stdin = sys.stdin, fh
        try:
            args.func(args)
        finally:
            sys.stdin = stdin
    return out.getvalue().splitlines()


# A whole circle, 2 mm in radius with short ramps (445 cycles, 0.18 s): the VM runs Python ~45x slower, and
# each cycle of the paper's circle (3744) cost it about 20 ms.
SHORT_CIRCLE = circle(PERIOD_S, 0.002, ramp_s=0.05, dwell_s=0.02)


@pytest.fixture(scope="module")
def circle_on_vcan0(tmp_path_factory):
    out = tmp_path_factory.mktemp("vcan")
    candump, dump_dir = _candump(out)
    try:
        s = demo(VCAN, ControllerConfig(), out / "run", Pacing.LOCKSTEP, traj=SHORT_CIRCLE,
                 options=RunOptions(scenario=patient_scenario(out)))
    finally:
        _stop(None, candump)
    (log,) = dump_dir.glob("candump-*.log")
    return s, out, log


def test_the_whole_circle_runs_over_vcan0(circle_on_vcan0):
    s, out, _ = circle_on_vcan0
    assert s["completed"] and s["stable"], s["stop_reason"]
    assert s["transport"]["interface"] == "socketcan" and s["transport"]["channel"] == "vcan0"
    assert s["timing"]["deadline_misses"] == 0


def test_candump_log_decodes_with_no_unknown_frames(circle_on_vcan0):
    _, _, log = circle_on_vcan0
    lines = cantools_decode(log, DBC_PATH)
    assert len(lines) > 3 * SHORT_CIRCLE.cycles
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
    direct = run_direct(ControllerConfig(), traj=SHORT_CIRCLE, out=tmp_path)
    assert s["axes"] == direct["axes"]
    a, b = SignalLog.load(out / "run" / "signals.npy"), SignalLog.load(tmp_path / "signals.npy")
    for name in ("x_count", "y_count", "u_x_v", "u_y_v"):
        np.testing.assert_array_equal(a[:, INDEX[name]], b[:, INDEX[name]])


def test_vcan0_going_down_mid_run_stops_cleanly(tmp_path):
    """Both processes: the controller stops with a one-line bus error and its results; firmware-sim zeroes
    its outputs, faults, writes its truth and exits non-zero with one line on stderr. No hang."""
    drive = start_drive(VCAN, patient_scenario(tmp_path), Pacing.LOCKSTEP, tmp_path / "truth.csv")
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


def _candump(tmp_path):
    if shutil.which("candump") is None:
        pytest.skip("candump (can-utils) not installed")
    dump_dir = tmp_path / "candump"
    dump_dir.mkdir()
    proc = subprocess.Popen(["candump", "-l", "vcan0"], cwd=dump_dir)
    time.sleep(0.5)
    return proc, dump_dir


def _stop(drive, candump) -> str:
    """Stop the drive (its stderr back) and, half a second later, candump."""
    err = drive.stop()[2] if drive is not None else ""
    time.sleep(0.5)
    candump.terminate()
    candump.wait(10)
    return err


def _decoded(dump_dir, dbc):
    (log,) = dump_dir.glob("candump-*.log")
    return log, cantools_decode(log, dbc)


@pytest.fixture(scope="module")
def two_nodes_on_vcan0(tmp_path_factory):
    """One firmware-sim --nodes 1,2 (lockstep) for both masters below: a process start costs the VM tens of
    seconds. Each master resets the nodes' communication first; the drive must end without a traceback."""
    scenario = patient_scenario(tmp_path_factory.mktemp("nodes"))
    drive = start_drive(VCAN, scenario, Pacing.LOCKSTEP, None, None, ["--profile", "cia402", "--nodes", "1,2"])
    yield drive
    err = drive.stopped if hasattr(drive, "stopped") else drive.stop()[2]  # a failed test may have stopped it
    assert "Traceback" not in err, err


def test_two_single_axis_nodes_at_1_ms_over_vcan0(tmp_path, two_nodes_on_vcan0):
    """hilservo's CiA 402 master on SocketCAN, over two single-axis nodes (--nodes 1,2) at 1 ms: every frame
    decoded by the generated two-node DBC (NMT, SYNC with its counter, EMCY, PDOs, SDO, heartbeats), no
    unknown one; the run is its direct twin. The dual-axis node's bus.log is decoded in the fast suite."""
    from hilservo.cia402 import dbcgen
    from hilservo.motion.trajectory import circle
    from hilservo.shared.profiles import Profile

    candump, dump_dir = _candump(tmp_path)
    profile = Profile.parse("cia402", nodes=(1, 2))
    traj = circle(0.001, 0.002, ramp_s=0.05, dwell_s=0.02)  # the master writes 0x1006 = 1000 us
    try:
        s = run_on_bus(VCAN, ControllerConfig(), Pacing.LOCKSTEP, tmp_path / "run", traj, RunOptions(profile))
    finally:
        _stop(None, candump)
    assert s["completed"] and s["stable"], s["stop_reason"]
    assert s["axes"] == run_direct(ControllerConfig(), traj=traj, profile=profile)["axes"], \
        ({k: s["timing"].get(k) for k in ("cycles", "cycles_with_encoder", "deadline_misses")}, s["counters"])
    dbc = tmp_path / "two_nodes_sync_counter.dbc"  # hilservo's master sends the SYNC counter
    assert dbcgen.main(["--nodes", "1,2", "--sync-counter", "--out", str(dbc)]) == 0
    log, lines = _decoded(dump_dir, dbc)
    assert not [ln for ln in lines if "Unknown frame id" in ln or "Wrong data size" in ln]
    for name in ("TPDO1_X(", "TPDO1_Y(", "RPDO1_X(", "RPDO1_Y(", "HEARTBEAT_X(", "HEARTBEAT_Y(", "SYNC("):
        assert any(name in ln for ln in lines), name
    frames = parse_candump(log)
    cycles = s["timing"]["cycles"]
    assert sum(1 for fid, _ in frames if fid == 0x181) == sum(1 for fid, _ in frames if fid == 0x182) >= cycles
    assert sum(1 for fid, _ in frames if fid == 0x080) == cycles  # one SYNC, with its counter, per cycle
    assert all(len(d) == 1 and 1 <= d[0] <= 240 for fid, d in frames if fid == 0x080)
    assert s["cia402"]["axes"] == ["SWITCH_ON_DISABLED"] * 2


def test_canopen_basenode402_masters_on_vcan0(tmp_path, two_nodes_on_vcan0):
    """The canopen library's BaseNode402, one per node, in CST on vcan0 (SocketCAN: a master does not hear
    its own frames, so no echo to drop), on the EDS's default PDOs (TPDO1 position, TPDO2 statusword,
    RPDO1 target torque, RPDO2 controlword; remapping is tested on the UDP bus): the library's state walk
    and mode setter, an empty SYNC, torque on x moves x in CST, then y to a target in CSP, and the shipped
    two-node DBC decodes every frame. The device runs in lockstep at its default watchdog and the test
    steps the cycles (``canopen_stepper.Stepper``: the RPDOs, then the SYNC, then every TPDO1), so the VM's
    emulated CPU sets the pace and no SYNC goes without its targets."""
    import canopen
    from canopen_stepper import Stepper, fence

    from hilservo.cia402 import dbcgen
    from hilservo.shared.cia402.eds import eds_path

    candump, dump_dir = _candump(tmp_path)
    network = canopen.Network()
    network.connect(interface="socketcan", channel="vcan0")
    try:
        nodes = []
        for nid in (1, 2):
            node = canopen.BaseNode402(nid, str(eds_path(1)))
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = 5.0
            for name in ("TIMEOUT_SWITCH_OP_MODE", "TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE",
                         "TIMEOUT_CHECK_TPDO"):
                setattr(node, name, 10.0)  # the VM emulates its CPU
            booted = threading.Event()
            node.nmt.add_heartbeat_callback(lambda state, booted=booted: booted.set() if state == 0 else None)
            node.nmt.send_command(0x82)  # reset communication: the PDOs as the EDS has them
            assert booted.wait(30), f"node {nid}: no boot-up"
            node.sdo[0x1006].raw = 1000
            node.tpdo.read(from_od=True)  # the reset left the EDS's default PDOs: no need to upload them
            node.rpdo.read(from_od=True)
            node.setup_402_state_machine(read_pdos=False)
            nodes.append(node)
        stepper = Stepper(network, nodes)
        for node in nodes:
            node.nmt.state = "OPERATIONAL"
            node.rpdo[1]["Target torque"].raw = 0
            fence(node)  # operational now
        with stepper.running():  # the library's walk waits for TPDOs: the cycles go on meanwhile
            for node in nodes:
                node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
                node.state = "OPERATION ENABLED"
                assert node.state == "OPERATION ENABLED"
        x, y = nodes
        stepper.steps(100)  # at rest first: the test before left the table as its own stop left it
        x0, y0 = x.tpdo[1]["Position actual value"].raw, y.tpdo[1]["Position actual value"].raw
        x.rpdo[1]["Target torque"].raw = 300
        stepper.steps(100)  # 0.1 s of the table's time: 6685 counts in the same steps on the UDP bus
        moved = x.tpdo[1]["Position actual value"].raw - x0
        assert moved >= 5000, (moved, [(n.id, n.state, [hex(e.code) for e in n.emcy.log]) for n in nodes])
        assert abs(y.tpdo[1]["Position actual value"].raw - y0) < 50
        x.rpdo[1]["Target torque"].raw = 0
        # CSP on the fly, the target written by SDO (not mapped: it holds); the drive's loop takes y there
        with stepper.running():
            y.op_mode = "CYCLIC SYNCHRONOUS POSITION"
        target = y.tpdo[1]["Position actual value"].raw + 1000
        y.sdo[0x607A].raw = target
        stepper.steps(500)  # 0.5 s: after 200 it was still 35 counts short, closing at 3-4 a cycle
        assert abs(y.tpdo[1]["Position actual value"].raw - target) <= 2
        assert [hex(e.code) for n in nodes for e in n.emcy.log] == []
        with stepper.running():
            for node in nodes:
                node.state = "SWITCH ON DISABLED"
    except AssertionError as exc:  # what vcan0 carried last says which side went quiet
        _stop(None, candump)
        (log,) = dump_dir.glob("candump-*.log")
        tail = "\n".join(log.read_text().splitlines()[-40:])
        _, out, err = two_nodes_on_vcan0.stop()  # the device's report: its counters, a handler's first error
        two_nodes_on_vcan0.stopped = err
        raise AssertionError(f"{exc}\nthe last frames on vcan0 (candump -l):\n{tail}\n"
                             f"the device's report:\n{out[-3000:]}\n{err[-2000:]}") from None
    finally:
        network.disconnect()
        _stop(None, candump)
    _, lines = _decoded(dump_dir, eds_path().with_name(dbcgen.AXES_DBC_NAME))  # as shipped: the empty SYNC
    assert not [ln for ln in lines if "Unknown frame id" in ln or "Wrong data size" in ln]
    assert any("SYNC(" in ln for ln in lines) and any("TPDO1_X(" in ln for ln in lines)
