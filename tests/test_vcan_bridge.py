"""A rig outside the kernel that has vcan0, bridged onto vcan0 by tools hilservo did not write: the rig's UDP
group -> ``hilservo.bus.socketcand`` (TCP on 127.0.0.1) -> python-can's socketcand client in ``python -m
can.bridge`` -> vcan0, where can-utils' ``candump -l`` logs it. Where this machine has no vcan0, that far side
runs in tools/vcan-vm's guest, on qemu's user network (this machine's 127.0.0.1 is 10.0.2.2 there); where it
has one, here. The run's own bus.log and candump's log hold each ID's frames alike.

The two sides agree by three frames no rig sends: the far side sends 0x7FE (bridged, both ways) until the
test's 0x7FC says it was heard; after the run the test sends 0x7FF, which candump in the far side waits for
(the TCP stream and the bridge keep the bus's order, so every frame of the run came before it).

Where ``HILSERVO_FAR_SIDE`` names a directory (tools/run-tests sets it), the far side runs in the guest that
runs the vcan0 suite, beside it from the guest's start: one boot of the VM, not two. The test leaves its
script there as ``far_side.sh``; the guest runs it and leaves its exit code in ``far_side.rc``
(``tools/run-tests``)."""

import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest
from test_python_can_tools import _frames, _socketcand
from test_vcan import SHORT_CIRCLE  # 445 cycles: the guest emulates its CPU

from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import demo
from hilservo.shared.pacing import Pacing
from hilservo.shared.transport import interface_is_up

REPO = Path(__file__).resolve().parents[1]
VM = REPO / "tools" / "vcan-vm"
HERE = interface_is_up("vcan0")
UP, GO, END = 0x7FE, 0x7FC, 0x7FF
FAR_WAIT_S = 900.0  # the guest's boot and python-can's import there, on a host whose other core may be busy
MAILBOX = os.environ.get("HILSERVO_FAR_SIDE")  # the shared guest's mailbox, where tools/run-tests gives one

VM_READY = shutil.which("qemu-system-x86_64") is not None and (
    Path(os.environ.get("HILSERVO_VM_CACHE", Path.home() / ".cache/hilservo-vcan-vm")) / "venv/bin/vng").exists()

pytestmark = [pytest.mark.vcan, pytest.mark.slow,
              pytest.mark.skipif(not (HERE or VM_READY),
                                 reason="needs vcan0 up here, or tools/vcan-vm prepared (tools/vcan-vm --prepare)")]


def far_side(host: str, port: int) -> str:
    """The far side's shell script: candump logging vcan0, the bridge, the handshake, then both stopped."""
    bridge = [sys.executable, "-m", "can.bridge", "--bus1-interface", "socketcand", "--bus1-channel", "rig",
              "--bus1-bus-kwargs", f"host={host}", f"port={port}", "--bus2-interface", "socketcan",
              "--bus2-channel", "vcan0"]
    return "\n".join([
        "candump -l vcan0 & dump=$!",
        f"PYTHONFAULTHANDLER=1 {shlex.join(bridge)} > bridge.out 2> bridge.err & bridge=$!",
        f"candump -n 1 vcan0,{GO:03X}:7FF > /dev/null & go=$!",
        f"while kill -0 $go 2> /dev/null; do cansend vcan0 {UP:03X}#01; sleep 1",
        "    kill -0 $bridge 2> /dev/null || { echo far side: the bridge ended:; tail -3 bridge.err;"
        "    kill $dump $go; exit 1; }",
        "done",
        f"candump -n 1 vcan0,{END:03X}:7FF > /dev/null",
        # a job that sh puts in the background ignores SIGINT, and Python keeps it so: the bridge gets SIGTERM
        "sleep 1; kill -INT $dump; kill -TERM $bridge; wait $dump; wait $bridge; echo far side: done",
    ]) + "\n"


class MailboxFarSide:
    """The far side as the vcan0 suite's guest runs it (``HILSERVO_FAR_SIDE``): the script is left in the
    mailbox; ``far_side.rc`` says it ended, ``vm_exited`` (from tools/run-tests) that it never will."""

    def __init__(self, mailbox: Path, script: str):
        self.mailbox = mailbox
        mailbox.mkdir(parents=True, exist_ok=True)
        ready = mailbox / "far_side.sh.new"
        ready.write_text(script)
        ready.rename(mailbox / "far_side.sh")  # whole, or not there at all
        self.returncode: int | None = None

    def poll(self) -> int | None:
        rc = self.mailbox / "far_side.rc"
        if rc.exists() and rc.read_text().strip():
            self.returncode = int(rc.read_text())
        elif (self.mailbox / "vm_exited").exists():
            self.returncode = 125  # the guest ended without running the script
        return self.returncode

    def wait(self, timeout: float) -> int | None:
        end = time.monotonic() + timeout
        while self.poll() is None and time.monotonic() < end:
            time.sleep(0.5)
        return self.returncode

    def kill(self) -> None:
        (self.mailbox / "abandoned").touch()  # the guest stops the script


def start_far_side(out: Path, port: int):
    cd, body = f"cd {shlex.quote(str(out))}\n", far_side("127.0.0.1" if HERE else "10.0.2.2", port)
    if MAILBOX and not HERE:
        return MailboxFarSide(Path(MAILBOX), cd + "exec > far_side.log 2>&1\n" + body)
    script = out / "far_side.sh"
    script.write_text(cd + body)
    cmd = ["sh", str(script)] if HERE else [str(VM), "sh", str(script)]
    env = {**os.environ, "HILSERVO_VM_NET": "user", "HILSERVO_VM_TIMEOUT": str(int(FAR_WAIT_S))}
    return subprocess.Popen(cmd, stdout=(out / "far_side.log").open("w"), stderr=subprocess.STDOUT, env=env,
                            cwd=REPO)


def wait_for_the_bridge(bus: can.BusABC, far, out: Path) -> None:
    """0x7FE from the far side means its bridge carries frames both ways; 0x7FC answers it until it is quiet."""
    end = time.monotonic() + FAR_WAIT_S
    while (msg := bus.recv(1.0)) is None or msg.arbitration_id != UP:
        assert far.poll() is None and time.monotonic() < end, (out / "far_side.log").read_text()[-4000:]
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < 5.0:  # the far side's loop sends once a second: 5 s of none
        bus.send(can.Message(arbitration_id=GO, data=b"\x01", is_extended_id=False))
        msg = bus.recv(0.5)
        if msg is not None and msg.arbitration_id == UP:
            quiet_since = time.monotonic()
        assert time.monotonic() < end, "the far side never heard 0x7FC"


def test_candump_on_vcan0_logs_every_frame_of_a_rig_that_runs_outside_its_kernel(local_bus):
    (REPO / ".test-reports").mkdir(exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix="bridge-", dir=REPO / ".test-reports"))  # the guest writes only there
    bus = can.Bus(interface="hilservo_udp", channel=local_bus.channel, port=local_bus.options["port"])
    try:
        with _socketcand(local_bus) as tcp:
            far = start_far_side(out, tcp)
            try:
                wait_for_the_bridge(bus, far, out)
                s = demo(local_bus, ControllerConfig(), out / "run", Pacing.LOCKSTEP, traj=SHORT_CIRCLE)
                end = time.monotonic() + 300.0  # the far side stops within seconds of 0x7FF
                while far.poll() is None and time.monotonic() < end:
                    bus.send(can.Message(arbitration_id=END, data=b"\x01", is_extended_id=False))
                    time.sleep(2.0)
            finally:
                if far.poll() is None:
                    far.kill()
                far.wait(30)
        log = (out / "far_side.log").read_text()
        assert far.returncode == 0 and "far side: done" in log, log[-4000:]
        assert s["completed"] and s["bus_log"]["whole"], s["bus_log"]
        (dump,) = out.glob("candump-*.log")
        bridged = {fid: frames for fid, frames in _frames(dump).items() if fid not in (UP, GO, END)}
        recorded = _frames(out / "run" / "bus.log")
        assert sum(map(len, recorded.values())) > 3 * s["timing"]["cycles"]
        assert bridged == recorded, ({k: len(v) for k, v in bridged.items()}, {k: len(v) for k, v in recorded.items()})
        assert "Traceback" not in (out / "bridge.err").read_text()
    finally:
        bus.shutdown()
    shutil.rmtree(out)
