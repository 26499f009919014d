"""``hilservo_udp`` (hilservo.shared.udp_bus): python-can's udp_multicast on the wire, SocketCAN's semantics in the
process: a bus object never hears its own frames unless it asks, every other one does, udp_multicast buses
on the same group and port included, and python-can finds it by name as any interface."""

import json
import os
import random
import shlex
import subprocess
import sys

import can
import pytest

from hilservo.shared.transport import LOCAL_GROUP
from hilservo.shared.udp_bus import HilservoUdpBus

FENCE_ID = 0x7FF
WAIT_S = 5.0  # for the fence frame, however slow the host


@pytest.fixture
def port():
    from conftest import worker_ports  # a port of this pytest-xdist worker's own

    ports = worker_ports()
    return random.randint(ports.start, ports.stop - 1)


def frame(fid, data=b"\x01", **kw):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, **kw)


def drain(bus, port):
    """What ``bus`` received up to a fence frame sent now from another bus object, and in the 0.1 s after it
    (two senders' frames may interleave differently at two receivers, by microseconds)."""
    token = os.urandom(8)
    fence = HilservoUdpBus(LOCAL_GROUP, port)
    try:
        fence.send(frame(FENCE_ID, token))
    finally:
        fence.shutdown()
    out = []
    while (msg := bus.recv(WAIT_S)) is not None and bytes(msg.data) != token:
        if msg.arbitration_id != FENCE_ID:  # an earlier drain's fence, heard by every bus
            out.append(msg)
    assert msg is not None, "the fence frame never came"
    while (msg := bus.recv(0.1)) is not None:
        if msg.arbitration_id != FENCE_ID:
            out.append(msg)
    return out


def test_a_bus_never_hears_itself_and_every_other_bus_hears_it(port):
    a, b = (can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port) for _ in range(2))
    plain = can.Bus(interface="udp_multicast", channel=LOCAL_GROUP, port=port)
    try:
        assert isinstance(a, HilservoUdpBus)  # python-can found it by its entry point
        a.send(frame(0x181, b"\x0a"))
        plain.send(frame(0x201, b"\x0b"))
        b.send(frame(0x701, b"\x05"))
        got = {name: [(m.arbitration_id, bytes(m.data), m.is_rx) for m in drain(bus, port)]
               for name, bus in (("a", a), ("b", b), ("plain", plain))}
        assert got["a"] == [(0x201, b"\x0b", True), (0x701, b"\x05", True)]
        assert got["b"] == [(0x181, b"\x0a", True), (0x201, b"\x0b", True)]
        # udp_multicast, unchanged, hears both and (as it always does) its own frame back
        assert got["plain"] == [(0x181, b"\x0a", True), (0x201, b"\x0b", True), (0x701, b"\x05", True)]
    finally:
        for bus in (a, b, plain):
            bus.shutdown()


def test_receive_own_messages_gives_them_back_marked_as_sent(port):
    own = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port, receive_own_messages=True)
    other = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    try:
        own.send(frame(0x100))
        other.send(frame(0x200))
        assert [(m.arbitration_id, m.is_rx) for m in drain(own, port)] == [(0x100, False), (0x200, True)]
        assert [(m.arbitration_id, m.is_rx) for m in drain(other, port)] == [(0x100, True)]
    finally:
        own.shutdown()
        other.shutdown()


def test_fd_frames_filters_and_the_protocol_as_python_can_defines_them(port):
    fd = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    classic = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port, fd=False,
                      can_filters=[{"can_id": 0x180, "can_mask": 0x780}, {"can_id": FENCE_ID, "can_mask": 0x7FF}])
    try:
        assert fd.protocol is can.CanProtocol.CAN_FD and classic.protocol is can.CanProtocol.CAN_20
        with pytest.raises(can.CanOperationError, match="CAN FD disabled"):
            classic.send(frame(0x181, bytes(12), is_fd=True))
        fd.send(frame(0x181, bytes(range(12)), is_fd=True, bitrate_switch=True))  # not for a classic bus
        fd.send(frame(0x281))  # filtered out
        fd.send(frame(0x182, b"\x07"))
        assert [(m.arbitration_id, bytes(m.data)) for m in drain(classic, port)] == [(0x182, b"\x07")]
        classic.send(frame(0x183))
        got = drain(fd, port)
        assert [(m.arbitration_id, m.is_fd) for m in got] == [(0x183, False)]
    finally:
        fd.shutdown()
        classic.shutdown()


def test_a_fd_frame_reaches_an_fd_bus_whole(port):
    a, b = (can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port) for _ in range(2))
    try:
        a.send(frame(0x123, bytes(range(64)), is_fd=True, bitrate_switch=True))
        (m,) = drain(b, port)
        assert m.is_fd and m.bitrate_switch and bytes(m.data) == bytes(range(64)) and m.dlc == 64
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("msg, what", [
    (frame(0x123, bytes(9)), "classic CAN frame cannot carry 9 data bytes"),
    (frame(0x123, bytes(65), is_fd=True), "CAN FD frame cannot carry 65 data bytes"),
    (frame(0x800), "cannot carry ID 0x800"),
    (can.Message(arbitration_id=1 << 29, data=b"\x01"), "cannot carry ID 0x20000000")])
def test_a_frame_socketcan_would_refuse_is_refused_in_one_line_and_nothing_is_sent(port, msg, what):
    a, b = (can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port) for _ in range(2))
    try:
        with pytest.raises(can.CanOperationError, match=what) as err:
            a.send(msg)
        assert "\n" not in str(err.value)
        assert drain(b, port) == []
    finally:
        a.shutdown()
        b.shutdown()


def test_a_port_held_by_a_program_that_does_not_share_it_is_one_line_exit_2(port):
    import socket

    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as holder:
        holder.bind(("::", port))  # without SO_REUSEADDR: no bus can join it
        with pytest.raises(can.CanInitializationError) as err:
            can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
        assert f"port {port} is held by a program that does not share it" in str(err.value)
        run = subprocess.run([sys.executable, "-m", "hilservo", "estop", "--port", str(port)],
                             capture_output=True, text=True)
        assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
        assert f"port {port} is held by a program that does not share it" in run.stderr


@pytest.mark.parametrize("channel", ["ff05::4853:5256", "ff0e::1", "224.0.0.1", "ff02::1", "vcan0"])
def test_a_group_that_could_leave_the_machine_is_refused_in_one_line(channel):
    with pytest.raises(can.CanInitializationError) as err:
        can.Bus(interface="hilservo_udp", channel=channel, port=43131)
    assert "interface-local" in str(err.value) and "\n" not in str(err.value)


def test_python_cans_configuration_names_it_so_a_bus_with_no_arguments_joins(port, tmp_path):
    """``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG``: ``can.Bus()`` and canopen's ``Network().connect()``
    with no arguments join the group, as python-can's documentation has them."""
    env = {**os.environ, "CAN_INTERFACE": "hilservo_udp", "CAN_CHANNEL": LOCAL_GROUP,
           "CAN_CONFIG": json.dumps({"port": port})}
    listener = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    try:
        code = ("import can, canopen\n"
                "bus = can.Bus()\n"
                "bus.send(can.Message(arbitration_id=0x321, data=b'\\x01', is_extended_id=False))\n"
                "print(type(bus).__name__, bus.recv(0.05))\n"
                "bus.shutdown()\n"
                "net = canopen.Network()\n"
                "net.connect()\n"
                "net.send_message(0x322, b'\\x02')\n"
                "net.disconnect()\n")
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60,
                             cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        assert res.stdout.strip() == "HilservoUdpBus None"  # its own frame did not come back
        heard = [(m.arbitration_id, bytes(m.data)) for m in drain(listener, port)]
        assert heard == [(0x321, b"\x01"), (0x322, b"\x02")]
    finally:
        listener.shutdown()


def test_hilservo_bus_prints_the_lines_that_make_a_bare_can_bus_join(port, tmp_path):
    """``hilservo bus``: its export line, or its section in ~/.canrc, and ``can.Bus()`` with no arguments is
    on the rig's bus."""
    res = subprocess.run([sys.executable, "-m", "hilservo", "bus", "--port", str(port)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    export = next(line for line in lines if line.startswith("export "))
    section = lines[lines.index("[default]"):]
    (tmp_path / ".canrc").write_text("\n".join(section) + "\n")
    code = ("import can\nbus = can.Bus()\n"
            "bus.send(can.Message(arbitration_id=0x123, data=b'\\x01', is_extended_id=False))\nbus.shutdown()\n")
    listener = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    try:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
        for how, extra in (("shell", ["bash", "-c", f"{export} && {shlex.quote(sys.executable)} -c \"$0\"", code]),
                           ("~/.canrc", [sys.executable, "-c", code])):
            run_env = {**env, "HOME": str(tmp_path / "nowhere")} if how == "shell" else {**env, "HOME": str(tmp_path)}
            done = subprocess.run(extra, env=run_env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
            assert done.returncode == 0, (how, done.stderr)
            assert [m.arbitration_id for m in drain(listener, port)] == [0x123], how
    finally:
        listener.shutdown()


def test_recv_without_waiting_takes_a_frame_queued_behind_the_buses_own(port):
    """``recv(0)`` (a drain loop's) finds another's frame that came after one of the bus's own, which the
    kernel still delivers to its socket: nothing queued is left behind for a later call."""
    own = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    other = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port)
    try:
        own.send(frame(0x100))
        other.send(frame(0x200))
        drain(other, port)  # both frames are in own's socket by now
        msg = own.recv(0.0)
        assert msg is not None and msg.arbitration_id == 0x200
    finally:
        own.shutdown()
        other.shutdown()


def test_a_bus_gets_a_receive_buffer_that_lets_a_tool_fall_behind(port):
    """8 MiB unless asked otherwise (the kernel's default, 208 KiB, holds tens of milliseconds of the rig's bus)."""
    import socket

    for asked in (None, 1 << 20):
        kwargs = {} if asked is None else {"receive_buffer_bytes": asked}
        bus = can.Bus(interface="hilservo_udp", channel=LOCAL_GROUP, port=port, **kwargs)
        try:
            with socket.socket(fileno=os.dup(bus.fileno())) as sock:
                size = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # the kernel doubles what it grants
        finally:
            bus.shutdown()
        assert size >= (4 << 20 if asked is None else 2 << 20), (asked, size)
