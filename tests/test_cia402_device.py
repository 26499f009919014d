"""The emulated CiA 402 device in-process: the scenario gives its drive loops' defaults, and whatever a master
sends (SDO writes to any object, remapping, NMT, SYNCs of any length, RPDOs) never raises, in either layout."""

import dataclasses
import struct

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.cia402_node import Cia402Node
from firmware_sim.drive import Drive
from firmware_sim.scenario import default_scenario
from hilservo.shared.cia402 import objects as o
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol


class NullBus:
    channel_info = "null"

    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append((msg.arbitration_id, bytes(msg.data)))


def device(nodes=None, scenario=None):
    sc = scenario or default_scenario()
    return Cia402Node(NullBus(), default_protocol(), Drive(sc, counter_modulo=o.SYNC_OVERFLOW), Pacing.LOCKSTEP,
                      nodes=nodes)


def frame(fid, data):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_the_scenarios_servo_gains_are_the_drives_defaults_and_survive_a_node_reset():
    sc = dataclasses.replace(default_scenario(), servo_gains=(80.0, 300.0, 0.004, 0.5))
    host = device((1, 2), sc)
    for dev in host.devices:
        assert [dev.od.sdo[o.SERVO_GAINS][s].raw for s in (1, 2, 3, 4)] == [800, 300, 4000, 500]
    host.handle(frame(o.NMT, bytes([o.NMT_RESET_NODE, 0])), 0.0)
    assert host.devices[1].od.sdo[o.SERVO_GAINS][2].raw == 300


INDICES = [0x1006, 0x1016, 0x1017, 0x1019, 0x1400, 0x1401, 0x1600, 0x1601, 0x1800, 0x1801, 0x1A00, 0x1A01,
           0x2000, 0x2100, 0x2900, 0x6040, 0x6060, 0x6065, 0x6071, 0x607A, 0x60FF, 0x6840, 0x6860, 0x1000, 0x5555]
sdo = st.tuples(st.sampled_from([0x2F, 0x2B, 0x27, 0x23, 0x22, 0x40, 0x80, 0x00, 0x60, 0xFF]),
                st.one_of(st.sampled_from(INDICES), st.integers(0, 0xFFFF)), st.integers(0, 9),
                st.one_of(st.binary(min_size=4, max_size=4),
                          st.sampled_from([struct.pack("<I", v) for v in (0, 1, 8, 9, 10, 0x60640020, 0x60410010,
                                                                           0x607A0020, 0x10000020, 0x60640010,
                                                                           0x80000181, 0x7F0064, 0xFFFFFFFF)])))
master_frame = st.one_of(
    st.tuples(st.just("sdo"), st.sampled_from([1, 2, 3]), sdo),
    st.tuples(st.just("nmt"), st.sampled_from([1, 2, 0x80, 0x81, 0x82, 7]), st.sampled_from([0, 1, 2, 9])),
    st.tuples(st.just("sync"), st.binary(max_size=3)),
    st.tuples(st.just("raw"), st.integers(0, 0x7FF), st.binary(max_size=8)),
)


def _send(host, item, t):
    kind = item[0]
    if kind == "sdo":
        _, node, (ccs, index, sub, data) = item
        host.handle(frame(o.SDO_RX + node, struct.pack("<BHB", ccs, index, sub) + data), t)
    elif kind == "nmt":
        host.handle(frame(o.NMT, bytes([item[1], item[2]])), t)
    elif kind == "sync":
        host.handle(frame(o.SYNC_ID, item[1]), t)
    else:
        host.handle(frame(item[1], item[2]), t)


@settings(max_examples=300, deadline=None)
@given(items=st.lists(master_frame, max_size=40), nodes=st.sampled_from([None, (1, 2)]))
def test_nothing_a_master_sends_raises_in_the_device(items, nodes):
    host = device(nodes)
    for k, item in enumerate(items):
        _send(host, item, k * 1e-4)
        host.housekeeping(k * 1e-4, idle=False)
    host.handle(frame(o.NMT, bytes([o.NMT_START, 0])), 1.0)  # and whatever it left, it can still start
    host.handle(frame(o.SYNC_ID, b""), 1.0)
    assert host.counters["handler_errors"] == 0, host.first_error
