"""python-can's own command-line tools against a running rig, on ``hilservo_udp`` by name, as their
documentation has them: ``python -m can.logger`` hears every frame of a lockstep demo, each ID's in the
order the rig's recorder wrote them; ``python -m can.player``, replaying only the controller's frames of that
log onto a fresh lockstep firmware-sim, drives it through the very same run: its truth.csv row for row; and
``python -m can.bridge`` from python-can's socketcand client (to ``hilservo.bus.socketcand``, the rig's bus
over TCP) onto another bus carries every frame of a demo there."""

import contextlib
import os
import signal
import subprocess
import sys
import time

import can
import children
import numpy as np
import pytest

from hilservo.analysis.summary import read_truth
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.processes import start_drive
from hilservo.rig.runs import demo
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import BusSpec

DETERMINISTIC = ("cycle", "session", "t_s", "x_pos_m", "y_pos_m", "x_count", "y_count", "x_u_v", "y_u_v", "state",
                 "on_time", "sync_counter")  # truth's columns that are not the wall clock's (round trip, arrival)


def _tool(name: str, spec: BusSpec, *args: str) -> list[str]:
    """``python -m can.NAME`` on the rig's bus, then ``args`` (the player's file last: what follows it goes to
    the reader)."""
    return [sys.executable, "-m", f"can.{name}", "-i", "hilservo_udp", "-c", spec.channel,
            f"--bus-kwargs=port={spec.options['port']}", *args]


def _frames(path) -> dict[int, list[bytes]]:
    """Each ID's frames in order. Each sender's frames reach every receiver in order; frames of two senders
    on two CPUs may interleave differently at two receivers (a SYNC and its ENCODER, say)."""
    out: dict[int, list[bytes]] = {}
    for m in can.LogReader(str(path)):
        out.setdefault(m.arbitration_id, []).append(bytes(m.data))
    return out


def _queued(pid: int) -> int:
    """Bytes waiting in the UDP sockets of process ``pid`` (/proc/net/udp6's rx_queue of each)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        link = os.readlink(f"/proc/{pid}/fd/{fd}")
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    total = 0
    with open("/proc/net/udp6") as fh:
        next(fh)
        for line in fh:
            fields = line.split()
            if fields[9] in inodes:
                total += int(fields[4].split(":")[1], 16)
    return total


# A tool at nice 0 beside another test's rig (a drive polling at nice -20, a controller at SCHED_FIFO) may get
# a hundredth of a CPU for a while: these waits are for a tool that hangs, not for one that is slow.
TOOL_WAIT_S = 600.0
TOOL_ENV = children.ENV  # SIGABRT prints where a hung tool is


def _stop_once_read(proc: subprocess.Popen) -> None:
    """SIGINT (the logger's own stop) once its socket holds nothing more to read: it has heard the lot."""
    end = time.monotonic() + TOOL_WAIT_S
    while _queued(proc.pid) and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(0.2)  # the last frame read, through the writer
    proc.send_signal(signal.SIGINT)


def _ended(proc: subprocess.Popen) -> str:
    """The tool's stderr once it has exited; a tool still running after ``TOOL_WAIT_S`` fails with its stacks."""
    return children.communicate(proc, TOOL_WAIT_S, f"{proc.args[2]}, stopped with SIGINT")[1]


@pytest.mark.slow
def test_can_logger_hears_every_frame_and_can_player_replays_the_run_onto_a_fresh_drive(local_bus, tmp_path):
    logger = subprocess.Popen(_tool("logger", local_bus, "-f", str(tmp_path / "logger.log")),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=TOOL_ENV)
    try:
        line = logger.stdout.readline()  # "Connected to HilservoUdpBus: ..." once it listens
        assert "Connected to HilservoUdpBus" in line, line + logger.stderr.read()
        s = demo(local_bus, ControllerConfig(), tmp_path / "run", Pacing.LOCKSTEP)
    finally:
        _stop_once_read(logger)
        _ended(logger)
    assert s["completed"] and s["bus_log"]["whole"], s["bus_log"]
    heard, recorded = _frames(tmp_path / "logger.log"), _frames(tmp_path / "run" / "bus.log")
    count = {fid: len(frames) for fid, frames in heard.items()}
    assert sum(count.values()) == s["bus_log"]["frames"] and heard == recorded, count

    p = default_protocol()
    controller_ids = {p.sync.frame_id, p.dac.frame_id, p.control_command.frame_id}
    with can.CanutilsLogWriter(str(tmp_path / "controller.log"), channel="udp0") as out:
        for msg in can.LogReader(str(tmp_path / "logger.log")):
            if msg.arbitration_id in controller_ids:
                msg.channel = None
                out.on_message_received(msg)
    replay = BusSpec("hilservo_udp", local_bus.channel, {"port": local_bus.options["port"] + 1}, "test")
    drive = start_drive(replay, None, Pacing.LOCKSTEP, tmp_path / "replayed.csv")
    try:
        player = subprocess.run(_tool("player", replay, str(tmp_path / "controller.log")), capture_output=True,
                                text=True, timeout=300)
        assert player.returncode == 0, player.stderr
    finally:
        code, _, derr = drive.stop()
    assert code == 0 and "Traceback" not in derr, derr
    a, b = read_truth(tmp_path / "run" / "truth.csv"), read_truth(tmp_path / "replayed.csv")
    assert len(a["cycle"]) == len(b["cycle"]) and np.sum(a["state"] == "ENABLED") == 3744
    for col in DETERMINISTIC:
        assert np.array_equal(a[col], b[col]), col


@contextlib.contextmanager
def _socketcand(spec: BusSpec):
    """``hilservo.bus.socketcand`` on ``spec``'s bus; yields its TCP port on 127.0.0.1."""
    proc = subprocess.Popen([sys.executable, "-m", "hilservo.bus.socketcand", "--listen-port", "0",
                             *spec.cli_args()], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "ready on 127.0.0.1:" in line, line + proc.stderr.read()
        yield int(line.split("127.0.0.1:")[1].split()[0])
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=TOOL_WAIT_S)
        assert "Traceback" not in err, err


@pytest.mark.slow
def test_can_bridge_from_socketcand_carries_every_frame_of_a_demo_onto_another_bus(local_bus, tmp_path):
    """The rig's bus -> hilservo.bus.socketcand -> ``python -m can.bridge`` (python-can's socketcand client to
    hilservo_udp on another port) -> ``can.logger`` there: each ID's frames as the rig's recorder wrote them.
    tools/vcan-vm's guest bridges the same way onto its vcan0."""
    other = BusSpec("hilservo_udp", local_bus.channel, {"port": local_bus.options["port"] + 1}, "test")
    with _socketcand(local_bus) as tcp:
        bridge = subprocess.Popen([sys.executable, "-m", "can.bridge", "--bus1-interface", "socketcand",
                                   "--bus1-channel", "udp0", "--bus1-bus-kwargs", "host=127.0.0.1", f"port={tcp}",
                                   "--bus2-interface", "hilservo_udp", "--bus2-channel", other.channel,
                                   f"--bus2-bus-kwargs=port={other.options['port']}"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=TOOL_ENV)
        logger = subprocess.Popen(_tool("logger", other, "-f", str(tmp_path / "bridged.log")),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=TOOL_ENV)
        try:
            assert "Connected to HilservoUdpBus" in logger.stdout.readline(), logger.stderr.read()
            _until_bridged(local_bus, other, bridge)
            s = demo(local_bus, ControllerConfig(), tmp_path / "run", Pacing.LOCKSTEP)
            _until_bridged(local_bus, other, bridge)  # a probe after the run's last frame: all of them are over
            _stop_once_read(logger)
            _ended(logger)
        finally:
            for proc in (bridge, logger):
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
                    _ended(proc)
    assert s["completed"] and s["bus_log"]["whole"], s["bus_log"]
    bridged = _frames(tmp_path / "bridged.log")
    bridged.pop(0x7FF, None)  # the probes of _until_bridged
    assert bridged == _frames(tmp_path / "run" / "bus.log"), {k: len(v) for k, v in bridged.items()}


def _until_bridged(spec: BusSpec, other: BusSpec, bridge: subprocess.Popen) -> None:
    """A probe frame sent on the rig's bus until it comes out on the other: the bridge is connected."""
    rig = can.Bus(interface="hilservo_udp", channel=spec.channel, port=spec.options["port"])
    out = can.Bus(interface="hilservo_udp", channel=other.channel, port=other.options["port"])
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end:
            assert bridge.poll() is None, bridge.stderr.read()
            rig.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
            msg = out.recv(0.5)
            if msg is not None and msg.arbitration_id == 0x7FF:
                return
        raise AssertionError("the bridge never carried a frame")
    finally:
        rig.shutdown()
        out.shutdown()
