"""The CiA 402 master's reply matching without a cycle counter: a drive's late reply to an older SYNC is never
taken for the current one (it was a 47 um error spike at 7 m/min, paced), and a lost SYNC costs one wait."""

import struct
import time

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from hilservo.cia402.link import Cia402Link
from hilservo.shared.cia402 import codec
from hilservo.shared.cia402 import objects as o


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


class _Walk:
    """What ``Cia402Link._wait_state`` reads of its link: axes that reach the state asked for once the
    clock says so; a clock of the test's own that one poll moves by a stall of the host."""

    def __init__(self, answer_after_s, stall_s, dead=False):
        self.t, self.answer_after, self.stall, self.dead = 100.0, answer_after_s, stall_s, dead
        self.polls, self.ran = 0, 0.0
        self.statuswords = [o.statusword(o.SWITCHED_ON)] * 2
        self.sent = []

    def clock(self):
        return self.t

    def listen(self, dt):
        self.polls += 1
        self.t += dt
        self.ran += dt
        if self.polls == 10:
            self.t += self.stall  # the whole host (or the VM) stood still: the node with it
        if not self.dead and self.ran >= self.answer_after:
            self.statuswords = [o.statusword(o.OPERATION_ENABLED)] * 2

    def _send_controlwords(self, word):
        self.sent.append(word)


def test_a_walk_step_counts_the_time_the_host_ran_not_a_stall_of_it(monkeypatch):
    """A 3 s stall of the host inside a 2 s walk step (vcan0's VM saw 1.4 + 0.5 s in one) is no timeout: the
    node stood still with it. A node that never answers still times out after 2 s of running time."""
    import hilservo.cia402.link as link_module

    walk = _Walk(answer_after_s=0.5, stall_s=3.0)
    monkeypatch.setattr(link_module.time, "perf_counter", walk.clock)
    assert Cia402Link._wait_state(walk, o.CW_ENABLE_OPERATION, o.OPERATION_ENABLED, 2.0, listen=walk.listen)
    dead = _Walk(answer_after_s=0.0, stall_s=3.0, dead=True)
    monkeypatch.setattr(link_module.time, "perf_counter", dead.clock)
    assert not Cia402Link._wait_state(dead, o.CW_ENABLE_OPERATION, o.OPERATION_ENABLED, 2.0, listen=dead.listen)
    assert 1.99 <= dead.ran <= 2.02 and 4.99 <= dead.t - 100.0 <= 5.02
