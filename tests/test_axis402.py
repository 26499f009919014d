"""The CiA 402 power state machine against the profile's transitions."""

from firmware_sim.axis402 import Axis402, command
from hilservo.shared.cia402 import objects as o


def walk(ax, *words):
    return [ax.on_controlword(w) for w in words]


def test_the_walk_to_operation_enabled_and_back():
    ax = Axis402()
    assert ax.state == o.SWITCH_ON_DISABLED
    assert walk(ax, 0x06, 0x07, 0x0F) == [o.READY_TO_SWITCH_ON, o.SWITCHED_ON, o.OPERATION_ENABLED]
    assert o.state_of(ax.statusword) == o.OPERATION_ENABLED and ax.statusword & o.SW_VOLTAGE_ENABLED
    assert walk(ax, 0x07, 0x06, 0x00) == [o.SWITCHED_ON, o.READY_TO_SWITCH_ON, o.SWITCH_ON_DISABLED]


def test_quick_stop_fault_and_reset_on_the_rising_edge():
    ax = Axis402()
    walk(ax, 0x06, 0x0F)
    assert ax.state == o.OPERATION_ENABLED  # 3 + 4 at once
    assert ax.on_controlword(0x02) == o.QUICK_STOP_ACTIVE and not ax.statusword & 0x20
    ax.quick_stop_done()
    assert ax.state == o.SWITCH_ON_DISABLED
    walk(ax, 0x06, 0x07, 0x0F)
    ax.fault()
    assert ax.state == o.FAULT and ax.statusword & o.SW_FAULT
    assert ax.on_controlword(0x0F) == o.FAULT  # nothing leaves Fault but a reset
    assert ax.on_controlword(0x80) == o.SWITCH_ON_DISABLED
    ax.fault()
    assert ax.on_controlword(0x80) == o.FAULT  # bit 7 was already set: no rising edge


def test_commands_decode_as_the_profile_table():
    assert [command(w) for w in (0x06, 0x07, 0x0F, 0x00, 0x02, 0x80, 0x8F)] == [
        "shutdown", "switch_on", "enable_operation", "disable_voltage", "quick_stop", "fault_reset", "fault_reset"]
