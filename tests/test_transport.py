"""Bus selection, the stay-on-this-machine rule, and one-line errors."""

import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hilservo.shared.transport import (
    LOCAL_GROUP,
    BusError,
    BusSpec,
    check_stays_local,
    interface_is_up,
    open_bus,
    resolve,
)


def test_default_is_vcan0_when_up_else_the_interface_local_group():
    spec = resolve()
    if interface_is_up("vcan0"):
        assert (spec.interface, spec.channel) == ("socketcan", "vcan0")
    else:
        assert (spec.interface, spec.channel) == ("hilservo_udp", LOCAL_GROUP)
        assert spec.channel.startswith("ff01:")


def test_python_can_environment_configuration_is_honoured(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench7")
    spec = resolve()
    assert (spec.interface, spec.channel, spec.source) == ("virtual", "bench7", "python-can configuration")
    assert resolve("udp_multicast").interface == "udp_multicast"  # the command line wins


@pytest.mark.parametrize("group", ["239.1.2.3", "ff15::4853:5256", "ff0e::1", "ff02::1",
                                   "ff05::1234", "224.0.0.1", "not-an-address", "::1"])
def test_groups_that_could_leave_the_machine_are_refused(group):
    for interface in ("hilservo_udp", "udp_multicast"):
        with pytest.raises(BusError) as err:
            resolve(interface, group)
        assert "\n" not in str(err.value) and interface in str(err.value)


@pytest.mark.parametrize("group", ["ff01::1", "ff01::4853:5256", "ff11::42"])
def test_interface_local_groups_are_accepted(group):
    check_stays_local(BusSpec("hilservo_udp", group))
    check_stays_local(BusSpec("udp_multicast", group))


def test_an_unknown_interface_is_named_in_one_line_with_those_python_can_knows(monkeypatch):
    with pytest.raises(BusError) as err:
        resolve("nosuch", "x")
    assert str(err.value).startswith("unknown interface 'nosuch' (python-can knows ") and "\n" not in str(err.value)
    assert "hilservo_udp" in str(err.value) and "socketcan" in str(err.value)
    monkeypatch.setenv("CAN_INTERFACE", "nosuch")  # python-can's configuration naming it: its own line
    monkeypatch.setenv("CAN_CHANNEL", "x")
    with pytest.raises(BusError, match=r'^python-can configuration: Unknown interface type "nosuch"$'):
        resolve()


def test_missing_socketcan_interface_is_a_one_line_error():
    with pytest.raises(BusError) as err:
        open_bus(BusSpec("socketcan", "nosuchcan0"))
    assert "nosuchcan0" in str(err.value) and "\n" not in str(err.value)


def _tx_packets() -> int:
    total = 0
    for dev in Path("/sys/class/net").iterdir():
        if dev.name != "lo" and (dev / "statistics/tx_packets").exists():
            total += int((dev / "statistics/tx_packets").read_text())
    return total


def test_udp_traffic_stays_on_this_machine(local_bus):
    """2000 frames on the bus; the network interfaces (all but lo) send far fewer packets than that."""
    a, b = open_bus(local_bus), open_bus(local_bus)
    try:
        before = _tx_packets()
        received = 0
        for i in range(2000):
            a.send(can.Message(arbitration_id=0x80, data=bytes([i % 256]), is_extended_id=False))
            while b.recv(0.0) is not None:
                received += 1
        time.sleep(0.05)
        while b.recv(0.01) is not None:
            received += 1
        sent_out = _tx_packets() - before
    finally:
        a.shutdown()
        b.shutdown()
    assert received >= 1990  # it is a working bus
    assert sent_out < 200  # unrelated background traffic only


def test_cli_reports_a_refused_group_in_one_line():
    out = subprocess.run([sys.executable, "-m", "hilservo", "run", "--interface", "udp_multicast",
                          "--channel", "239.1.2.3"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
