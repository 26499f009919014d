"""The shipped EDS files are the generator's output, and the canopen library reads every object the profile
needs, in the dual-axis node and in the single-axis node."""

import canopen

from hilservo.shared.cia402 import eds
from hilservo.shared.cia402 import objects as o


def test_the_shipped_eds_files_are_generated():
    for axes in (1, 2):
        assert eds.eds_path(axes).read_text() == eds.render(axes), eds.eds_path(axes)


def test_the_eds_has_the_profiles_objects_for_both_axes():
    od = canopen.import_od(str(eds.eds_path()), node_id=5)
    assert od[0x1000].default & 0xFFFF == 402 and od[0x1006].default == 400 and od[0x1019].default == 0
    assert od[0x1014].default == 0x85 and od[0x1800][1].default == 0x185 and od[0x1400][1].default == 0x205
    for axis in (0, 1):
        for index in (o.CONTROLWORD, o.STATUSWORD, o.MODES, o.MODES_DISPLAY, o.POSITION_ACTUAL, o.TARGET_TORQUE,
                      o.MAX_TORQUE, o.RATED_TORQUE, o.TORQUE_ACTUAL, o.ERROR_CODE, o.SUPPORTED_DRIVE_MODES):
            assert o.axis_index(index, axis) in od, hex(o.axis_index(index, axis))
        assert od[o.axis_index(o.SUPPORTED_DRIVE_MODES, axis)].default == (1 << 7) | (1 << 8) | (1 << 9)
    # the default layout: TPDO1 = both positions, RPDO1 = both target torques (README: the PDO layout)
    assert [od[0x1A00][i].default for i in (1, 2)] == [0x60640020, 0x68640020]
    assert [od[0x1600][i].default for i in (1, 2)] == [0x60710010, 0x68710010]
    assert od[0x1801][3].default == 10 and od[0x1801][5].default == 100  # inhibit 1 ms, event timer 100 ms


def test_statusword_patterns_round_trip():
    for state in o.STATUS:
        assert o.state_of(o.statusword(state)) == state
    assert o.volts_to_per_mille(10.0) == 1000 and o.volts_to_per_mille(-12.0) == -1000
    assert o.volts_to_per_mille(0.004) == 0 and o.volts_to_per_mille(0.006) == 1  # 1 per mille = 10 mV


def test_the_single_axis_eds_has_one_axis_and_the_cyclic_modes():
    od = canopen.import_od(str(eds.eds_path(1)), node_id=2)
    assert od[0x1019].default == 0 and od[0x1016][0].default == o.HEARTBEAT_CONSUMERS
    assert not any(0x6800 <= index < 0x7000 for index in od.indices)  # no second axis
    for index in (o.CONTROLWORD, o.STATUSWORD, o.MODES, o.MODES_DISPLAY, o.POSITION_ACTUAL, o.TARGET_TORQUE,
                  o.TARGET_POSITION, o.TARGET_VELOCITY, o.VELOCITY_ACTUAL, o.FOLLOWING_ERROR_ACTUAL,
                  o.FOLLOWING_ERROR_WINDOW):
        assert index in od, hex(index)
    assert [od[0x1A00][0].default, od[0x1A00][1].default] == [1, 0x60640020]
    assert [od[0x1600][0].default, od[0x1600][1].default] == [1, 0x60710010]
    assert od[0x1400][1].default == 0x202 and od[0x1800][1].default == 0x182
