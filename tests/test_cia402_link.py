"""The CiA 402 master's reply matching without a cycle counter: a drive's late reply to an older SYNC is never
taken for the current one (it was a 47 um error spike at 7 m/min, paced), and a lost SYNC costs one wait."""

import struct
import time

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from hilservo.cia402.link import Cia402Link
from hilservo.shared.cia402 import codec


class FakeBus:
    """Frames the test queues, delivered after each SYNC the link sends (stamped after the send)."""

    channel_info = "fake"

    def __init__(self):
        self.after_sync = []  # per SYNC: the TPDO1 positions the drive sends in reply (a list, maybe empty)
        self.queue = []
        self.sent = []

    def send(self, msg):
        self.sent.append(bytes(msg.data))
        if msg.arbitration_id == 0x080:
            now = time.time() + 1e-4
            for x, y in (self.after_sync.pop(0) if self.after_sync else []):
                self.queue.append(can.Message(arbitration_id=0x181, data=struct.pack("<ii", x, y), timestamp=now,
                                              is_extended_id=False))

    def recv(self, timeout=None):
        return self.queue.pop(0) if self.queue else None


def link_on(bus):
    link = Cia402Link(bus, 1, enc_timeout_s=0.002)
    link.nodes[0].build((0x181, 0x281, 0x201, 0x301),  # the layout the link writes (without the SDO)
                        [[codec.entry(0x6064, 32), codec.entry(0x6864, 32)],
                         [codec.entry(0x6041, 16), codec.entry(0x6841, 16)],
                         [codec.entry(0x6071, 16), codec.entry(0x6871, 16)],
                         [codec.entry(0x6040, 16), codec.entry(0x6840, 16)]], lambda i, s: True)
    link._index()
    return link


def test_a_late_reply_to_an_older_sync_is_set_aside():
    bus = FakeBus()
    link = link_on(bus)
    bus.after_sync = [[(1, 1)], [], [(2, 2), (3, 3)], [(4, 4)]]  # SYNC 2 unanswered in time; both come after SYNC 3
    assert link.sync(0) == (1, 1)
    assert link.sync(1) is None  # the drive stalled: a miss
    assert link.sync(2) == (3, 3)  # not (2, 2): that was SYNC 2's reply
    assert link.sync(3) == (4, 4)
    assert link.counters["stale_encoder"] == 1 and link.counters["encoder_timeouts"] == 1
    assert [d[0] for d in bus.sent] == [1, 2, 3, 4]  # the SYNC counter follows the loop's cycles


def test_a_lost_sync_costs_one_wait_not_the_alignment():
    bus = FakeBus()
    link = link_on(bus)
    bus.after_sync = [[(1, 1)], [], [(3, 3)], [(4, 4)]]  # SYNC 2 lost: no reply ever
    link.sync(0)
    assert link.sync(1) is None
    assert link.sync(2) == (3, 3)  # set aside, no second reply within the wait: it was this SYNC's
    assert link.sync(3) == (4, 4)
    assert link.counters["stale_encoder"] == 0


def test_skipped_slots_advance_the_sync_counter():
    bus = FakeBus()
    link = link_on(bus)
    bus.after_sync = [[(1, 1)], [(2, 2)], [(3, 3)]]
    link.sync(250)
    link.sync(251)
    link.sync(5)  # strict real time skipped 10 slots (251 -> 5 modulo 256)
    assert [d[0] for d in bus.sent] == [1, 2, 12]


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(st.sampled_from([0x000, 0x080, 0x181, 0x281, 0x201, 0x301, 0x601, 0x581, 0x081,
                                                  0x701, 0x123]), st.binary(max_size=8)), max_size=16),
       shared=st.booleans())
def test_nothing_on_the_bus_makes_the_cia402_link_raise_but_a_fault_it_reports(frames, shared):
    """Random frames on the rig's IDs (its own among them) between the cycles: the link answers each cycle
    with counts or None, or ends the run with DriveFault or ForeignFrames (which names the frame)."""
    from hilservo.loop.link import DriveFault, ForeignFrames
    from hilservo.shared.ownframes import ForeignPolicy

    bus = FakeBus()
    link = link_on(bus)
    link.cycling = True
    link.foreign_policy = ForeignPolicy.shared(shared)
    bus.after_sync = [[(k, -k)] for k in range(4)]
    try:
        for k in range(4):
            bus.queue += [can.Message(arbitration_id=fid, data=data, is_extended_id=False)
                          for fid, data in frames[k * 4:(k + 1) * 4]]
            reply = link.sync(k)
            assert reply is None or len(reply) == 2
            link.command(k, 0.5, -0.5)
    except ForeignFrames as exc:
        assert not shared and exc.at_cycle(k).startswith("foreign ")
    except DriveFault:
        pass
