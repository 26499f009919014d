"""A bus recorder process: every frame into a candump-format log with python-can's ``CanutilsLogWriter``.

``python -m hilservo.bus.recorder --out bus.log [bus arguments]`` prints ``ready`` once listening, flushes every
100 ms (a killed recorder loses at most that), and stops on SIGTERM/SIGINT once it has written what its
socket still holds (a recorder that fell behind catches up before it exits). Its last line,
``hilservo-recorder: stopped {"frames": N, "kernel_drops": M}``, says how many frames the kernel dropped
because the recorder fell further behind than its receive buffer holds (None where the kernel does not say:
SocketCAN); a log with drops is not the whole bus, and the run says so. The log's channel name is the
SocketCAN interface, or ``udp0`` for the UDP group (candump format has no room for an IPv6 group).

``--keep`` with a policy that drops rows (``hilservo.analysis.keep``'s description, as the run's keeper
takes it) writes the log in segments and keeps the head, the last minutes and the events
(``hilservo.bus.kept_log``); its report then says what stayed (``kept``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

import can

from hilservo.shared import segments
from hilservo.shared.options import add_bus_arguments, bus_spec, run_main
from hilservo.shared.transport import kernel_drops, open_bus, set_receive_buffer


def log_channel_name(interface: str, channel: str) -> str:
    return channel if interface == "socketcan" else "udp0"  # the UDP group (either interface) or another


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hilservo-recorder", description="Record the bus to a candump log.")
    add_bus_arguments(ap)
    ap.add_argument("--out", required=True, help="candump-format log file to write")
    ap.add_argument("--keep", default='{"policy": "all"}',
                    help="the run's keep policy, as JSON (hilservo.analysis.keep's description; default all)")
    ap.add_argument("--period-s", type=float, default=0.0004, help="the run's period (a cycle per SYNC)")
    ap.add_argument("--sync-id", type=lambda t: int(t, 0), default=0x080, help="the SYNC frame's ID")
    ap.add_argument("--receive-buffer-mib", type=float, default=RECEIVE_BUFFER_BYTES / (1 << 20),
                    help="the socket's receive buffer, how far the recorder may fall behind before the kernel "
                         "drops frames (default %(default)g; the kernel doubles it)")
    args = ap.parse_args(argv)
    if not 0.001 <= args.receive_buffer_mib <= 1024:
        ap.error(f"--receive-buffer-mib {args.receive_buffer_mib:g}: must be in [0.001, 1024]")
    try:
        keep = json.loads(args.keep)
        if not isinstance(keep, dict) or keep.get("policy") not in ("all", "recent"):
            raise ValueError("not a keep policy's description")
    except ValueError as exc:
        ap.error(f"--keep {args.keep!r}: {exc}")
    return run_main("hilservo-recorder", lambda: record(args, keep))


RECEIVE_BUFFER_BYTES = 64 << 20
DRAIN_S = 5.0  # at most this long to write the socket's backlog when told to stop


def _writer(args, spec, keep: dict):
    channel = log_channel_name(spec.interface, spec.channel)
    if keep.get("policy") != "recent":
        segments.clear(Path(args.out))  # an earlier kept run's segments in this folder are not this log's
        return can.CanutilsLogWriter(args.out, channel=channel)
    from hilservo.bus.kept_log import SEGMENT_S, KeptBusLog

    return KeptBusLog(Path(args.out), float(keep["head_s"]), float(keep["last_s"]), float(keep["around_s"]),
                      args.period_s, args.sync_id, float(keep.get("segment_s", SEGMENT_S)), channel=channel)


def record(args, keep: dict) -> int:
    spec = bus_spec(args)
    bus = open_bus(spec)
    rcvbuf = set_receive_buffer(bus, int(args.receive_buffer_mib * (1 << 20)))
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.clear())
    signal.signal(signal.SIGINT, lambda *_: running.clear())
    signal.signal(signal.SIGHUP, lambda *_: running.clear())  # the parent died (hilservo.rig.processes)
    writer = _writer(args, spec, keep)
    frames = 0
    print(f"hilservo-recorder: ready on {spec.describe()}, receive buffer {rcvbuf} bytes", flush=True)
    next_flush = time.monotonic() + 0.1
    try:
        while running:
            msg = bus.recv(0.05)
            if msg is not None:
                msg.channel = None  # let the writer name the channel
                writer.on_message_received(msg)
                frames += 1
            now = time.monotonic()
            if now >= next_flush:
                writer.file.flush()
                next_flush = now + 0.1
        drain_until = time.monotonic() + DRAIN_S
        while time.monotonic() < drain_until:  # stopping: the backlog the socket holds goes in too
            msg = bus.recv(0.0)
            if msg is None:
                break
            msg.channel = None
            writer.on_message_received(msg)
            frames += 1
        drops = kernel_drops(bus)
    finally:
        writer.stop()
        bus.shutdown()
    report = {"frames": frames, "kernel_drops": drops}
    if not isinstance(writer, can.CanutilsLogWriter):
        report["kept"] = writer.report()
    print(f"hilservo-recorder: stopped {json.dumps(report)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
