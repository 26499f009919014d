"""The bus recorder: a log that lost frames says how many (the kernel's drop count on its socket)."""

import os
import signal
import time

import can

from hilservo.rig.processes import Child, stop_recorder
from hilservo.shared.transport import open_bus
from hilservo.verify.soak import count_frames


def _recorder(spec, log, mib: float) -> Child:
    return Child("bus recorder", "hilservo.bus.recorder",
                 spec.cli_args() + ["--out", str(log), "--receive-buffer-mib", repr(mib)])


def _send(spec, n: int) -> None:
    bus = open_bus(spec)
    try:
        for k in range(n):
            bus.send(can.Message(arbitration_id=0x123, data=k.to_bytes(4, "little"), is_extended_id=False))
    finally:
        bus.shutdown()


def test_a_recorder_that_fell_behind_its_buffer_counts_every_frame_the_kernel_dropped(local_bus, tmp_path):
    rec = _recorder(local_bus, tmp_path / "bus.log", 0.05)  # ~100 KiB: a few hundred datagrams
    os.kill(rec.proc.pid, signal.SIGSTOP)  # a recorder that gets no CPU while the bus runs
    try:
        _send(local_bus, 3000)
        time.sleep(0.2)
    finally:
        os.kill(rec.proc.pid, signal.SIGCONT)
    report = stop_recorder(rec)
    logged = count_frames(tmp_path / "bus.log").get(0x123, 0)
    assert report["frames"] == logged and 0 < logged < 3000, report
    assert report["kernel_drops"] == 3000 - logged and not report["whole"], report


def test_a_recorder_that_kept_up_is_whole(local_bus, tmp_path):
    rec = _recorder(local_bus, tmp_path / "bus.log", 16)
    _send(local_bus, 500)
    time.sleep(0.2)
    report = stop_recorder(rec)
    assert report == {"frames": 500, "kernel_drops": 0, "whole": True}
    assert count_frames(tmp_path / "bus.log") == {0x123: 500}
