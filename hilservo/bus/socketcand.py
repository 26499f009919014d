"""The rig's bus served over TCP in socketcand's raw mode, so that python-can's ``socketcand`` interface, and
``python -m can.bridge`` with it, reach the bus from where the UDP group does not: a virtual machine on this
host (tools/vcan-vm: the guest bridges it onto its own vcan0, where candump sees the rig).

``python -m hilservo.bus.socketcand --listen-port N [bus arguments]`` listens on 127.0.0.1 only, prints one
line with ``ready`` and serves one client at a time: ``< hi >``, ``< open CHANNEL >`` and ``< rawmode >``
answered ``< ok >``; from then on every frame of the bus goes to the client as ``< frame ID SECONDS DATA >``,
and each ``< send ID LENGTH B0 B1 ... >`` from the client goes onto the bus (socketcand's protocol, the
subset python-can's client speaks). A command it does not know is answered ``< error ... >`` and the
connection carries on.
"""

from __future__ import annotations

import argparse
import selectors
import signal
import socket
import sys
import time

import can

from hilservo.shared.options import add_bus_arguments, bus_spec, run_main
from hilservo.shared.transport import open_bus, set_receive_buffer

RECEIVE_BUFFER_BYTES = 64 << 20  # as the recorder's: a server the host starves, or a slow client, catches up
HANDSHAKE_GAP_S = 0.1  # after the last ``< ok >``: python-can's client reads each answer in a recv of its own


def frame_text(msg: can.Message) -> bytes:
    fid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"< frame {fid} {msg.timestamp:.6f} {bytes(msg.data).hex().upper()} >".encode("ascii")


def parse_send(text: str) -> can.Message:
    """``< send ID LENGTH B0 B1 ... >`` (hex fields) as a frame; ValueError when it is not one."""
    parts = text.strip()[1:-1].split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send: {text!r}")
    length = int(parts[2], 16)
    data = bytes(int(b, 16) for b in parts[3:])
    if len(data) != length or length > 8 or len(parts[1]) not in (3, 8):
        raise ValueError(f"bad send: {text!r}")
    return can.Message(arbitration_id=int(parts[1], 16), is_extended_id=len(parts[1]) == 8, data=data)


def commands(buffer: bytearray) -> list[str]:
    """The whole ``< ... >`` commands at the start of ``buffer``, taken out of it."""
    out = []
    while (end := buffer.find(b">")) >= 0:
        start = buffer.find(b"<")
        text = buffer[start:end + 1].decode("ascii", "replace") if 0 <= start < end else ""
        del buffer[:end + 1]
        if text:
            out.append(text)
    return out


def serve(bus: can.BusABC, server: socket.socket, running: list[bool]) -> dict:
    counts = {"clients": 0, "to_client": 0, "from_client": 0, "bad_commands": 0}
    while running:
        try:
            server.settimeout(0.2)
            client, _ = server.accept()
        except TimeoutError:
            continue
        counts["clients"] += 1
        with client:
            _session(bus, client, running, counts)
    return counts


def _session(bus: can.BusABC, client: socket.socket, running: list[bool], counts: dict) -> None:
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    client.sendall(b"< hi >")
    buffer, raw = bytearray(), False
    sel = selectors.DefaultSelector()
    sel.register(client, selectors.EVENT_READ)
    try:
        while running:
            for _ in sel.select(0.0 if raw else 0.2):
                data = client.recv(65536)
                if not data:
                    return
                buffer += data
            for text in commands(buffer):
                if text.startswith("< open ") or text == "< rawmode >":
                    client.sendall(b"< ok >")
                    raw = raw or text == "< rawmode >"
                    if raw:
                        time.sleep(HANDSHAKE_GAP_S)
                elif text.startswith("< send "):
                    try:
                        bus.send(parse_send(text))
                        counts["from_client"] += 1
                    except ValueError:
                        counts["bad_commands"] += 1
                        client.sendall(b"< error bad send >")
                else:
                    counts["bad_commands"] += 1
                    client.sendall(b"< error unknown command >")
            if raw:
                msg = bus.recv(0.005)
                while msg is not None:
                    client.sendall(frame_text(msg))
                    counts["to_client"] += 1
                    msg = bus.recv(0.0)
    except OSError:  # the client went away
        return
    finally:
        sel.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hilservo-socketcand", description="The rig's bus over TCP, socketcand's way.")
    add_bus_arguments(ap)
    ap.add_argument("--listen-port", type=int, required=True, help="the TCP port on 127.0.0.1 (0: any free one)")
    args = ap.parse_args(argv)
    if not 0 <= args.listen_port <= 65535:
        ap.error(f"--listen-port {args.listen_port}: must be in [0, 65535]")
    return run_main("hilservo-socketcand", lambda: _run(args))


def _run(args) -> int:
    spec = bus_spec(args)
    bus = open_bus(spec)
    set_receive_buffer(bus, RECEIVE_BUFFER_BYTES)
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.clear())
    signal.signal(signal.SIGINT, lambda *_: running.clear())
    with socket.create_server(("127.0.0.1", args.listen_port)) as server:
        port = server.getsockname()[1]
        print(f"hilservo-socketcand: ready on 127.0.0.1:{port} for {spec.describe()}", flush=True)
        try:
            counts = serve(bus, server, running)
        finally:
            bus.shutdown()
    print(f"hilservo-socketcand: stopped {counts}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
