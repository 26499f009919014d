"""The terminal viewers others wrote, on the rig's bus by name, each on a pseudo-terminal whose screen the
test reads through pyte's terminal emulator: ``cantools monitor`` with the rig's DBC shows the frames
decoded, ``python -m can.viewer`` shows them raw. Frames are sent until the screen shows them: a viewer's
start-up time is not what is tested."""

import contextlib
import fcntl
import os
import pty
import select
import signal
import struct
import sys
import termios
import time
from pathlib import Path

import can
import cantools
import pyte

from hilservo.shared.transport import LOCAL_GROUP

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "hilservo.dbc"
ROWS, COLUMNS = 45, 160


@contextlib.contextmanager
def terminal(command: list[str]):
    """``command`` on a pseudo-terminal of COLUMNS x ROWS; yields a function that returns its screen's text."""
    pid, fd = pty.fork()
    if pid == 0:  # the child: the terminal's size first, then the viewer
        fcntl.ioctl(0, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLUMNS, 0, 0))
        os.execve(command[0], command, {**os.environ, "TERM": "xterm"})
    screen = pyte.Screen(COLUMNS, ROWS)
    stream = pyte.ByteStream(screen)

    def text() -> str:
        while select.select([fd], [], [], 0.05)[0]:
            try:
                stream.feed(os.read(fd, 1 << 16))
            except OSError:  # the viewer has exited
                break
        return "\n".join(screen.display)

    try:
        yield text
    finally:
        os.kill(pid, signal.SIGTERM)
        os.waitpid(pid, 0)
        os.close(fd)


def _until_shown(screen, send, words, timeout_s=120.0) -> str:
    end = time.monotonic() + timeout_s
    text = ""
    while time.monotonic() < end:
        send()
        text = screen()
        if all(w in text for w in words):
            return text
        time.sleep(0.2)
    raise AssertionError(f"not shown: {[w for w in words if w not in text]}\n{text}")


def _bus_args(port: int) -> list[str]:
    return ["-i", "hilservo_udp", "-c", LOCAL_GROUP, f"--bus-kwargs=port={port}"]


def test_cantools_monitor_shows_the_rigs_frames_decoded_by_its_dbc(local_bus):
    db = cantools.database.load_file(str(DBC))
    port = local_bus.options["port"]
    enc = db.get_message_by_name("ENCODER")
    frame = can.Message(arbitration_id=enc.frame_id, is_extended_id=False,
                        data=enc.encode({"cycle_counter": 42, "x_position": 12345, "y_position": -678}))
    bus = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    try:
        with terminal([sys.executable, "-m", "cantools", "monitor", *_bus_args(port), str(DBC)]) as screen:
            text = _until_shown(screen, lambda: bus.send(frame), ["ENCODER(", "x_position: 12345 count",
                                                                   "y_position: -678 count"])
    finally:
        bus.shutdown()
    assert "Received:" in text and "Errors: 0" in text, text
    if os.environ.get("HILSERVO_SCREENSHOTS"):  # the screen, for docs/protocol.md
        lines = [line.rstrip() for line in text.splitlines() if line.strip()]
        Path(os.environ["HILSERVO_SCREENSHOTS"], "cantools-monitor.txt").write_text("\n".join(lines) + "\n")


def test_python_can_viewer_shows_the_rigs_frames(local_bus):
    port = local_bus.options["port"]
    bus = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    frame = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes([0x2A, 0x39, 0x30, 0, 0x4A, 0xFD, 0xFF]))
    try:
        with terminal([sys.executable, "-m", "can.viewer", *_bus_args(port)]) as screen:
            _until_shown(screen, lambda: bus.send(frame), ["0x181", "2A 39 30 00 4A FD FF"])
    finally:
        bus.shutdown()
