"""A node's own IDs: its echoes are dropped, a frame with one of them that it did not send is foreign, on both
sides and in both profiles; what the controller reports as the drive's is what it believes the drive sent."""

import hashlib
import os
import random

import can
import hypothesis
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_sim.cia402_node import Cia402Node
from firmware_sim.drive import ENABLED, FAULT, Drive
from firmware_sim.node import DriveNode
from firmware_sim.scenario import default_scenario
from hilservo.bus.faultbus import FaultInjectingBus
from hilservo.loop.dbc_link import DbcLink
from hilservo.loop.link import DriveFault, ForeignFrames
from hilservo.shared import codes
from hilservo.shared.cia402 import objects as o
from hilservo.shared.ownframes import ForeignPolicy, OwnFrameGuard, guard
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol

P = default_protocol()


def msg(fid, data, **kw):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, **kw)


class LoopBus:
    """A bus that loops every sent frame back (as udp_multicast does), with frames from others queued too."""

    def __init__(self):
        self.queue: list[can.Message] = []
        self.sent: list[can.Message] = []

    def send(self, m, timeout=None):
        self.sent.append(m)
        self.queue.append(msg(m.arbitration_id, bytes(m.data)))

    def recv(self, timeout=None):
        return self.queue.pop(0) if self.queue else None

    def inject(self, m):
        self.queue.append(m)


def test_the_guard_drops_its_echoes_and_passes_up_the_foreign_frame_with_its_id():
    bus = LoopBus()
    g = OwnFrameGuard(bus, {0x201}, {0x201: "DAC_COMMAND"}, echoes=True)
    sent = msg(0x201, b"\x01\x02")
    g.send(sent)
    sent.data[0] = 9  # the sender reuses its message: the guard kept a copy
    g.send(sent)
    bus.inject(msg(0x201, b"\x05\x05"))  # someone else, with our ID
    bus.inject(msg(0x181, b"\x00"))  # the drive's frame
    got = [g.recv(0.0) for _ in range(3)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got[:2]] == [(0x201, b"\x05\x05"), (0x181, b"\x00")]
    assert got[2] is None
    assert g.echoes_dropped == 2 and g.foreign == 1
    assert g.report()["foreign_first"][0]["name"] == "DAC_COMMAND" and g.report()["foreign_first"][0]["data"] == "0505"


def test_a_backlog_answered_before_its_echoes_come_back_is_not_foreign():
    """After a pause the drive finds 400 SYNCs queued (0.16 s at 0.4 ms) and answers each before it reads
    the first echo: they queue behind the backlog. A ring of 32 took the 33rd echo for a stranger's frame
    (a CiA 402 device in strict real time faulted 0x8150 on 41 of its own TPDOs)."""
    bus = LoopBus()
    g = OwnFrameGuard(bus, {0x181}, echoes=True)
    for k in range(400):
        g.send(msg(0x181, k.to_bytes(4, "little")))
    assert g.recv(0.0) is None and g.foreign == 0 and g.echoes_dropped == 400


def test_a_copy_of_our_own_frame_is_one_frame_too_many():
    """Another node replaying our exact frame: one echo is ours, the second is foreign."""
    bus = LoopBus()
    g = OwnFrameGuard(bus, {0x080}, echoes=True)
    g.send(msg(0x080, b"\x07"))
    bus.inject(msg(0x080, b"\x07"))
    assert g.recv(0.0) is not None and g.recv(0.0) is None and g.foreign == 1


def test_fault_injection_sits_above_the_guard():
    """A frame the injector duplicates is two frames on the bus: both echoes are ours."""
    bus = LoopBus()
    injected = FaultInjectingBus(bus, dup=1.0)
    wrapped, g = guard(injected, {0x201})
    assert wrapped is injected and injected.bus is g and g.echoes is False  # LoopBus is not udp_multicast
    g.echoes = True
    wrapped.send(msg(0x201, b"\x01"))
    assert len(bus.sent) == 2 and g.recv(0.0) is None and g.foreign == 0 and g.echoes_dropped == 2


def enabled_node(cls=DriveNode, **kw):
    n = cls(LoopBus(), P, Drive(default_scenario(), counter_modulo=kw.pop("modulo", 256)), Pacing.LOCKSTEP, **kw)
    return n


def test_the_drive_faults_on_a_foreign_frame_with_its_id_and_says_why():
    n = enabled_node()
    n.drive.on_command(codes.CMD_ENABLE, 0.0)
    n.handle(msg(P.encoder.frame_id, P.encoder.encode(0, 1, 2)), 0.001)
    assert n.drive.state == FAULT and n.drive.reason == codes.FOREIGN_FRAME
    assert n.counters["foreign_frames"] == 1
    n.housekeeping(0.002, idle=False)  # the EMERGENCY goes out at once, with the reason
    emcy = [m for m in n.bus.bus.sent if m.arbitration_id == P.emergency.frame_id]
    assert P.emergency.decode(emcy[0].data)[:2] == (codes.FOREIGN_FRAME, FAULT)


def test_on_a_shared_bus_the_drive_counts_the_foreign_frame_and_carries_on():
    n = enabled_node()
    n.foreign_policy = ForeignPolicy.shared(True)
    n.drive.on_command(codes.CMD_ENABLE, 0.0)
    n.handle(msg(P.drive_state.frame_id, b"\x21\x00\x00\x00"), 0.001)
    assert n.drive.state == ENABLED and n.counters["foreign_frames"] == 1


def test_the_drive_never_faults_on_its_own_echo():
    n = enabled_node()
    n.drive.on_command(codes.CMD_ENABLE, 0.0)
    n.guard.echoes = True
    n.heartbeat()  # a DRIVE_STATE out, and back
    m = n.bus.recv(0.0)
    assert m is None and n.guard.echoes_dropped == 1 and n.drive.state == ENABLED


def test_the_cia402_device_whose_id_is_used_faults_with_emcy_0x8150():
    n = Cia402Node(LoopBus(), P, Drive(default_scenario(), counter_modulo=o.SYNC_OVERFLOW), Pacing.LOCKSTEP,
                   nodes=(1, 2))
    n.handle(msg(o.HEARTBEAT + 2, b"\x05"), 0.0)  # node 2's heartbeat, not from node 2
    x, y = n.devices
    assert [ch.sm.state for ch in y.channels] == [o.FAULT] and [ch.sm.state for ch in x.channels] != [o.FAULT]
    emcy = [m for m in n.bus.bus.sent if m.arbitration_id == o.EMCY_BASE + 2]
    assert int.from_bytes(emcy[-1].data[:2], "little") == 0x8150


class Feed:
    """Frames for a link: each recv returns the next (None when empty); sends are kept."""

    def __init__(self, frames):
        self.frames, self.sent = list(frames), []

    def send(self, m, timeout=None):
        self.sent.append(m)

    def recv(self, timeout=None):
        return self.frames.pop(0) if self.frames else None


def link_with(frames, shared=False):
    link = DbcLink(Feed(frames), P, 0.001)
    link.foreign_policy = ForeignPolicy.shared(shared)
    return link


def test_the_controller_ends_the_run_on_a_foreign_dac_command_and_names_it():
    link = link_with([msg(P.dac.frame_id, P.dac.encode(3, 5.0, 5.0))])
    with pytest.raises(ForeignFrames) as exc:
        link.sync(3)
    text = exc.value.at_cycle(1234)
    assert text.startswith("foreign DAC_COMMAND on the bus at cycle 1234: another node is sending this rig's IDs")
    assert link.counters["foreign_frames"] == 1


def test_an_estop_from_another_terminal_is_not_a_masquerade():
    link = link_with([msg(P.control_command.frame_id, P.control_command.encode(codes.CMD_ESTOP))])
    assert link.sync(0) is None  # the drive will answer it with its EMERGENCY; the link counts it
    assert link.counters["stop_requests_from_others"] == 1 and link.counters["foreign_frames"] == 0


def test_on_a_shared_bus_the_controller_counts_and_carries_on():
    link = link_with([msg(P.sync.frame_id, b"\x09"), msg(P.encoder.frame_id, P.encoder.encode(0, 4, 5))], shared=True)
    assert link.sync(0) == (4, 5) and link.counters["foreign_frames"] == 1


def state(state, reason, misses):
    return msg(P.drive_state.frame_id, P.drive_state.encode(state, reason, misses, 0))


def test_a_drive_state_that_contradicts_the_drives_sequence_is_suspect_not_the_drives_word():
    link = link_with([state(codes.ENABLED, codes.NONE, 7)])
    link.wait_state(codes.ENABLED, 0.01)  # the drive's heartbeat before the run
    for k in range(3):
        link.sync(k)
    feed = link.bus.bus.frames
    feed += [state(codes.FAULT, 14 % 8, 53113), state(codes.FAULT, codes.WATCHDOG, 8)]
    link.sync(3)  # neither raised: a jump of 53106 misses in 3 cycles, and a FAULT without its EMERGENCY
    assert link.counters["suspect_drive_frames"] == 2
    assert link.drive_report()["state"] == "ENABLED" and link.drive_report()["deadline_misses_mod_65536"] == 7
    assert [s["why"].split()[0] for s in link.bus_report()["suspect_drive_frames"]] == ["deadline", "FAULT"]


def test_stop_ends_at_the_drives_fault_not_after_two_seconds_of_a_disable_that_cannot_take():
    """An e-stopped drive has its outputs off and stays in FAULT whatever DISABLE says: that ends the stop."""
    link = link_with([state(codes.FAULT, codes.ESTOP, 7)])
    link.stop()
    link.stop()  # the drive's FAULT is known now: nothing more to send
    disables = [m for m in link.bus.bus.sent if m.arbitration_id == P.control_command.frame_id]
    assert [P.control_command.decode(m.data)[0] for m in disables] == [codes.CMD_DISABLE]  # else one per 100 ms
    assert link.drive_report()["state"] == "FAULT" and link.drive_report()["fault_reason"] == "ESTOP"


def test_an_emergency_for_a_sync_long_past_is_suspect_the_drives_own_ends_the_run():
    link = link_with([])
    for k in range(100):
        link.sync(k)
    feed = link.bus.bus.frames
    feed.append(msg(P.emergency.frame_id, P.emergency.encode(codes.WATCHDOG, FAULT, 20)))
    link.sync(100)
    assert link.counters["suspect_drive_frames"] == 1
    feed.append(msg(P.emergency.frame_id, P.emergency.encode(codes.FOREIGN_FRAME, FAULT, 99)))
    with pytest.raises(DriveFault, match="drive emergency: FOREIGN_FRAME"):
        link.sync(101)


def cycling_link(cycles: int):
    """A link that heard the drive's ENABLED heartbeat (7 misses) and sent ``cycles`` SYNCs; and its feed."""
    link = link_with([state(codes.ENABLED, codes.NONE, 7)])
    link.wait_state(codes.ENABLED, 0.01)
    for k in range(cycles):
        link.sync(k)
    return link, link.bus.bus.frames


def test_a_drive_that_fell_behind_ends_the_run_its_fault_confirmed_by_its_heartbeat():
    """The fresh-clone red: the drive's process starved while the SYNCs queued, its watchdog tripped, and its
    EMERGENCY named the last SYNC it had taken, 197 back. The controller took it and the FAULT heartbeats for
    suspects and commanded a faulted drive to the end of the run (5803 commands refused as not enabled)."""
    link, feed = cycling_link(100)
    # sent together, as the drive does; its misses grew by the 300 queued SYNCs it served without commands
    feed += [msg(P.emergency.frame_id, P.emergency.encode(codes.WATCHDOG, FAULT, 20)),
             state(codes.FAULT, codes.WATCHDOG, 307)]
    with pytest.raises(DriveFault, match=r"^drive emergency: WATCHDOG \(it named SYNC 20, the drive was behind"):
        link.sync(100)
    assert link.counters["suspect_drive_frames"] == 1 and link.drive_report()["state"] == "FAULT"


def test_two_fault_heartbeats_in_sequence_end_the_run_without_the_emergency():
    link, feed = cycling_link(3)
    feed.append(state(codes.FAULT, codes.WATCHDOG, 8))
    link.sync(3)  # one: held, not believed
    feed.append(state(codes.FAULT, codes.WATCHDOG, 8))
    with pytest.raises(DriveFault, match=r"^drive fault: WATCHDOG \(two FAULT heartbeats"):
        link.sync(4)


def test_a_spoofed_fault_the_drives_own_heartbeat_contradicts_is_forgotten():
    """A one-off FAULT (EMERGENCY or heartbeat) and then the drive's ENABLED heartbeat: the claim is gone, so
    a later lone FAULT heartbeat is again only a suspect."""
    link, feed = cycling_link(100)
    feed += [msg(P.emergency.frame_id, P.emergency.encode(codes.WATCHDOG, FAULT, 20)),
             state(codes.FAULT, codes.ESTOP, 8),  # another reason: confirms nothing
             state(codes.ENABLED, codes.NONE, 8)]  # the drive's own word
    link.sync(100)
    feed.append(state(codes.FAULT, codes.WATCHDOG, 8))
    link.sync(101)
    assert link.counters["suspect_drive_frames"] == 3 and link.drive_report()["state"] == "ENABLED"


def test_after_the_run_the_report_is_the_drives_not_the_last_frame_on_its_id():
    """The issue's misreport: a foreign DRIVE_STATE (reason 14, 53113 misses) read while the controller
    disabled the drive became 'fault_reason: UNKNOWN_14' in the record."""
    link = link_with([state(codes.ENABLED, codes.NONE, 7)])
    link.wait_state(codes.ENABLED, 0.01)
    for k in range(3):
        link.sync(k)
    foreign = msg(P.drive_state.frame_id, bytes([0xE2, 0x79, 0xCF, 0x00]))  # FAULT, reason 14, 53113 misses
    link.bus.bus.frames += [foreign, state(codes.DISABLED, codes.NONE, 53113), state(codes.DISABLED, codes.NONE, 8)]
    assert link.wait_state(codes.DISABLED, 0.5)
    report = link.drive_report()
    assert (report["state"], report["fault_reason"], report["deadline_misses_mod_65536"]) == ("DISABLED", "NONE", 8)
    assert link.counters["bad_payloads"] == 1 and link.counters["suspect_drive_frames"] == 1


# Hypothesis drew this: in cycle 2 another node sent a DAC_COMMAND with the cycle's counter and then a SYNC of
# its own (counter 3), both before the controller's command; the drive applied the spoofed (5.0, 5.0) V.
SECOND_MASTER = [[], [], [(P.dac.frame_id, bytes(5), True), (P.sync.frame_id, b"\x03", True)]]
# ... and the same two after the controller's command, with the stranger's SYNC first
SECOND_MASTER_AFTER = [[], [(P.sync.frame_id, b"\x02", False), (P.dac.frame_id, bytes(5), False)], []]
SAFETY_SEED = 20261218  # the fixed part of every safety property; the random part's seed is in the test's id
# one random seed a run, the same in every pytest-xdist worker (they must collect the same test ids)
RANDOM_SEED = (int(hashlib.sha256(os.environ["PYTEST_XDIST_TESTRUNUID"].encode()).hexdigest()[:8], 16)
               if "PYTEST_XDIST_TESTRUNUID" in os.environ else random.SystemRandom().randrange(2**32))
OTHER_FRAMES = st.lists(st.lists(st.tuples(st.sampled_from([P.dac.frame_id, P.sync.frame_id,
                                                            P.control_command.frame_id, P.encoder.frame_id, 0x123]),
                                           st.binary(min_size=0, max_size=8), st.booleans()), max_size=4),
                        min_size=3, max_size=12)


def on_a_fake_clock(n, shared: bool):
    """``n`` (a drive node) on a clock the test sets, its bus shared on purpose or not; returns ``at(m, t)``,
    which hands it frame ``m`` received at ``t``, the node's clock then reading ``t``."""
    now = [0.0]
    n.now = lambda: now[0]
    n.foreign_policy = ForeignPolicy.shared(shared)

    def at(m, t):
        now[0] = t
        n.handle(m, t)

    return at


def enabled_dbc_node(pacing: Pacing, shared: bool):
    """A DBC drive node on a fake clock (``on_a_fake_clock``), enabled at t = 0; (node, at)."""
    n = DriveNode(LoopBus(), P, Drive(default_scenario()), pacing)
    at = on_a_fake_clock(n, shared)
    at(msg(P.control_command.frame_id, P.control_command.encode(codes.CMD_ENABLE)), 0.0)
    return n, at


def only_the_controllers_commands_act(cycles, shared: bool, pacing: Pacing) -> None:
    """Each cycle: the controller's SYNC and command, and before or after it frames from another node
    (well-formed spoofs with the cycle's own counter among them). When the controller's next SYNC closes a
    cycle, what acted through it was the controller's command for it, the one before (held: a contested
    cycle), or zero (a fault)."""
    n, handle = enabled_dbc_node(pacing, shared)

    def at(m, t):
        handle(m, t)
        if pacing is not Pacing.REALTIME:  # the table moves one period per SYNC: never past the next one's
            assert n.drive.t <= n.drive.sync_t + n.drive.period + 1e-12, (pacing, n.drive.t, n.drive.sync_t)

    outputs, sent = [(0.0, 0.0)], (0.0, 0.0)
    for k in range(len(cycles) + 1):
        t = 0.0004 * (k + 1)
        at(msg(P.sync.frame_id, P.sync.encode(k % 256)), t)  # closes cycle k - 1
        u = tuple(round(v, 3) for v in n.drive.u)
        assert u in (sent, outputs[-1], (0.0, 0.0)), (pacing, k - 1, u, sent, outputs[-1])
        outputs.append(u)
        if k == len(cycles):
            break
        mine = (round(0.1 * (k + 1), 3), -round(0.1 * (k + 1), 3))
        for fid, data, first in cycles[k]:
            if first:
                at(msg(fid, P.dac.encode(k, 5.0, 5.0) if fid == P.dac.frame_id and len(data) > 4 else data), t)
        at(msg(P.dac.frame_id, P.dac.encode(k, *mine)), t + 1e-4)
        for fid, data, first in cycles[k]:
            if not first:
                at(msg(fid, P.dac.encode(k + 1, 5.0, 5.0) if fid == P.dac.frame_id and len(data) > 4 else data),
                   t + 2e-4)
        sent = tuple(round(v, 3) for v in P.dac.decode(P.dac.encode(k, *mine))[1:])


@pytest.mark.parametrize("pacing", list(Pacing), ids=str)
@pytest.mark.parametrize("shared", [False, True], ids=["stop", "shared-bus"])
@pytest.mark.parametrize("cycles", [SECOND_MASTER, SECOND_MASTER_AFTER], ids=["before", "after"])
def test_a_second_masters_sync_and_command_never_act(cycles, shared, pacing):
    """The counterexamples, in every clock: a stranger's command followed by a SYNC of its own."""
    only_the_controllers_commands_act(cycles, shared, pacing)


@pytest.mark.parametrize("pacing", list(Pacing), ids=str)
@pytest.mark.parametrize("seed", [SAFETY_SEED, RANDOM_SEED], ids=lambda s: f"seed={s}")
def test_no_command_but_the_controllers_ever_acts_whatever_else_is_on_the_bus(seed, pacing):
    @settings(max_examples=200, deadline=None, database=None)
    @hypothesis.seed(seed)
    @given(cycles=OTHER_FRAMES, shared=st.booleans())
    @example(cycles=SECOND_MASTER, shared=False)
    @example(cycles=SECOND_MASTER_AFTER, shared=True)
    def draw(cycles, shared):
        only_the_controllers_commands_act(cycles, shared, pacing)

    draw()


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=12), shared=st.booleans())
def test_nothing_on_the_bus_makes_the_controllers_link_raise_but_a_fault_it_reports(frames, shared):
    link = link_with([msg(fid, data) for fid, data in frames], shared=shared)
    try:
        for k in range(3):
            link.sync(k)
    except (DriveFault, ForeignFrames):
        pass  # the run ends with that reason


def test_an_emergency_after_a_skip_of_slots_names_a_sync_that_was_sent():
    """Strict real time after a pause: the loop skips slots, the counter jumps; the drive's EMERGENCY (its
    watchdog, at the last SYNC it saw) is still the drive's word."""
    link = link_with([])
    for k in range(10):
        link.sync(k)
    link.bus.bus.frames.append(msg(P.emergency.frame_id, P.emergency.encode(codes.WATCHDOG, FAULT, 9)))
    with pytest.raises(DriveFault, match="drive emergency: WATCHDOG"):
        link.sync(110)  # 100 slots skipped


@pytest.mark.parametrize("pacing", [Pacing.PACED, Pacing.LOCKSTEP], ids=str)
def test_a_strangers_command_for_the_closed_cycle_long_after_it_takes_it_back_within_the_open_cycle(pacing):
    """Found by the shared-bus fuzz round (the rig paused 2 ms, then a spoof for the cycle the latest SYNC had
    closed came): the drive took that cycle's command back at the spoof's round trip, 2.5 ms of plant time on,
    so the table ran past the next SYNC's instant and the held output expired (zero) in a cycle one period
    long. A frame acts within the open cycle: the output reverts by the next SYNC, to what held before."""
    n, at = enabled_dbc_node(pacing, True)
    for k in range(4):
        t = 0.0004 * (k + 1)
        at(msg(P.sync.frame_id, P.sync.encode(k)), t)
        at(msg(P.dac.frame_id, P.dac.encode(k, 0.1 * (k + 1), -0.1 * (k + 1))), t + 1e-4)
    at(msg(P.dac.frame_id, P.dac.encode(2, 5.0, 5.0)), 0.0016 + 2.5e-3)  # cycle 2's counter, 2.5 ms later
    d = n.drive
    assert d.counters["contested_after_sync"] == 1 and d.disowned_cycles == [3]
    assert d.t <= d.sync_t + d.period + 1e-12  # the table stays within the open cycle
    at(msg(P.sync.frame_id, P.sync.encode(4)), 0.0016 + 2.6e-3)  # the master's next SYNC closes it
    held = tuple(round(v, 3) for v in P.dac.decode(P.dac.encode(1, 0.2, -0.2))[1:])
    assert tuple(round(v, 3) for v in d.u) == held  # cycle 1's: what held before cycle 2's command


@pytest.mark.parametrize("pacing", [Pacing.PACED, Pacing.REALTIME], ids=str)
@pytest.mark.parametrize("shared", [False, True], ids=["stop", "shared-bus"])
def test_a_sync_sooner_than_the_masters_schedule_allows_is_a_second_masters(pacing, shared):
    """On a wall clock, once the drive knows the master's schedule: a SYNC half a period or more before its
    slot could come is another node's. It is not served; the drive faults (FOREIGN_FRAME), or on a bus shared
    on purpose counts it and carries on with the master's SYNCs."""
    n, at = enabled_dbc_node(pacing, shared)
    for k in range(80):
        t = 0.0004 * (k + 1) + 3e-5
        at(msg(P.sync.frame_id, P.sync.encode(k % 256)), t)
        at(msg(P.dac.frame_id, P.dac.encode(k % 256, 0.1, 0.1)), t + 1e-4)
    assert n.counters["second_master_syncs"] == 0 and n.drive.state == ENABLED
    n.handle(msg(P.sync.frame_id, P.sync.encode(80)), t + 1.5e-4)  # right after the master's SYNC 79
    assert n.counters["second_master_syncs"] == 1
    assert n.drive.state == (ENABLED if shared else FAULT)
    if not shared:
        assert n.drive.reason == codes.FOREIGN_FRAME
    else:
        n.handle(msg(P.sync.frame_id, P.sync.encode(80)), t + 0.0004)  # the master's own, on time: served
        assert n.drive.sync_counter == 80 and n.counters["second_master_syncs"] == 1


def _sdo_write(n, node: int, index: int, value: int, size: int, t: float) -> None:
    """An expedited SDO download, as a master sends it (CiA 301: 0x2F one byte, 0x2B two)."""
    cmd = {1: 0x2F, 2: 0x2B}[size]
    data = bytes([cmd, index & 0xFF, index >> 8, 0]) + value.to_bytes(size, "little", signed=True).ljust(4, b"\0")
    n.handle(msg(o.SDO_RX + node, data), t)


@pytest.mark.parametrize("pacing", [Pacing.PACED, Pacing.REALTIME], ids=str)
@pytest.mark.parametrize("shared", [False, True], ids=["stop", "shared-bus"])
def test_a_second_masters_sync_at_the_cia402_device_faults_every_axis_with_emcy_0x8150(pacing, shared):
    """The CiA 402 profile's side of the second-master rule, at the device: its SYNC carries no counter
    (0x1019 = 0, CiA 301's default), so the schedule is the tell. Both axes in CST, 80 cycles of SYNC and
    target torques; a SYNC more than half a period before its slot is not served: every axis faults with EMCY
    0x8150, or, on a bus shared on purpose, it is counted and the master's next SYNC is served as usual."""
    n = Cia402Node(LoopBus(), P, Drive(default_scenario(), counter_modulo=o.SYNC_OVERFLOW), pacing, node_id=1)
    at = on_a_fake_clock(n, shared)
    at(msg(o.NMT, bytes([0x01, 0])), 0.0)  # start: operational
    for index in (0x6060, 0x6860):
        _sdo_write(n, 1, index, 10, 1, 0.0)  # CST
    for word in (0x06, 0x07, 0x0F):
        for index in (0x6040, 0x6840):
            _sdo_write(n, 1, index, word, 2, 0.0)
    assert n.drive.state == ENABLED
    torques = (100).to_bytes(2, "little", signed=True) + (-100).to_bytes(2, "little", signed=True)
    t = 0.0
    for k in range(80):
        t = 0.0004 * (k + 1) + 3e-5
        at(msg(o.SYNC_ID, b""), t)
        at(msg(o.RPDO1 + 1, torques), t + 1e-4)
    assert n.counters["second_master_syncs"] == 0 and n.drive.state == ENABLED
    n.bus.bus.sent.clear()
    at(msg(o.SYNC_ID, b""), t + 1.5e-4)  # right after the master's SYNC 79 and its targets
    assert n.counters["second_master_syncs"] == 1
    emcy = [int.from_bytes(m.data[:2], "little") for m in n.bus.bus.sent if m.arbitration_id == o.EMCY_BASE + 1]
    if not shared:
        assert emcy == [0x8150]  # one EMCY for the node, both its axes faulted, the table's outputs off
        assert all(ch.sm.state == o.FAULT for dev in n.devices for ch in dev.channels)
        assert n.drive.state != ENABLED and n.drive.u == [0.0, 0.0]
    else:
        assert n.drive.state == ENABLED and emcy == []
        counter = n.drive.sync_counter
        at(msg(o.SYNC_ID, b""), t + 4e-4)  # the master's own, on time: served
        assert n.drive.sync_counter == (counter + 1) % o.SYNC_OVERFLOW and n.counters["second_master_syncs"] == 1
