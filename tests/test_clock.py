"""Each clock policy alone, on a fake time source: the controller's (``hilservo.rt.clock``) and the drive's
(``firmware_sim.clocks``). No test here depends on how this host schedules."""

import math

import pytest
from conftest import FakeTime

from firmware_sim import clocks as drive_clocks
from firmware_sim.drive import Drive
from firmware_sim.node import DriveNode
from firmware_sim.scenario import default_scenario
from hilservo.rt.clock import REPLY_MARGIN, CycleClock, LockstepClock, PacedClock, StrictClock, cycle_clock
from hilservo.shared import codes
from hilservo.shared.pacing import AUTO, DIRECT, Pacing, mode_label, pacing_or_none
from hilservo.shared.protocol import default_protocol

T = 0.0004


# -- the value ---------------------------------------------------------------------------------------------

def test_pacing_parses_its_three_names_and_refuses_anything_else():
    assert [Pacing.parse(p) for p in ("realtime", "paced", "lockstep")] == [Pacing.REALTIME, Pacing.PACED,
                                                                          Pacing.LOCKSTEP]
    with pytest.raises(ValueError, match=r"unknown pacing 'pacd' \(choose realtime, paced, lockstep\)"):
        Pacing.parse("pacd")
    assert pacing_or_none(DIRECT, DIRECT) is None and pacing_or_none(AUTO, AUTO) is None
    with pytest.raises(ValueError):
        pacing_or_none(DIRECT, AUTO)  # "direct" is no pacing where a pacing or "auto" is asked for
    assert mode_label(None) == "direct" and mode_label(Pacing.PACED) == "paced"
    assert not Pacing.LOCKSTEP.on_wall_clock and Pacing.PACED.on_wall_clock and Pacing.REALTIME.on_wall_clock
    assert {type(cycle_clock(p, T)) for p in Pacing} == {LockstepClock, StrictClock, PacedClock}


# -- the controller's clocks -------------------------------------------------------------------------------

def test_lockstep_never_waits_never_skips_and_has_no_period_error():
    fake = FakeTime()
    clock = LockstepClock(T, fake)
    clock.start(0.005)
    t = fake.t
    for k in range(10):
        assert clock.skipped(k, 100) == 0
        clock.wait(k)
        assert clock.reply_timeout() is None
    assert fake.slept == [] and math.isnan(clock.error_us) and fake.t - t < 1e-4
    assert isinstance(clock, CycleClock) and clock.pacing is Pacing.LOCKSTEP


def test_strict_clock_keeps_absolute_deadlines_and_skips_the_slots_a_pause_passed():
    fake = FakeTime()
    clock = StrictClock(T, fake, spin_s=0.00015)
    clock.start(0.0)
    t0 = clock.t0
    for k in range(5):
        assert clock.skipped(k, 100) == 0
        woke = clock.wait(k)
        assert t0 + k * T <= woke < t0 + k * T + 1e-5  # on its deadline: slept, then spun
        assert 0.0 <= clock.error_us < 10.0
    fake.t += 0.030  # the host paused 30 ms before slot 5
    skipped = clock.skipped(5, 100)
    assert skipped == int((fake.t - (t0 + 5 * T)) / T) == 74  # the slots that passed (29.6 ms past slot 5)
    assert clock.skipped(5 + skipped, 100) == 0  # the next slot is due within a period
    assert clock.deadline(5 + skipped) == t0 + (5 + skipped) * T  # the schedule was not moved
    assert clock.skipped(0, 3) == 3  # never past the end of the run
    assert clock.report()["host_pauses"] >= 1


def test_paced_clock_re_anchors_after_a_pause_and_skips_nothing():
    fake = FakeTime()
    clock = PacedClock(T, fake)
    clock.start(0.0)
    for k in range(3):
        clock.wait(k)
    fake.t += 0.030
    assert clock.skipped(3, 100) == 0
    assert clock.deadline(3) == pytest.approx(fake.t, abs=1e-5)  # slot 3 is due now
    assert clock.deadline(4) == pytest.approx(clock.deadline(3) + T)
    r = clock.report()
    assert r["host_pauses"] == 1 and r["host_pause_max_ms"] == pytest.approx(30.0 - T * 1e3, abs=0.05)


def test_paced_clock_waits_short_after_a_reply_long_after_a_miss_then_re_anchors():
    fake = FakeTime()
    clock = PacedClock(T, fake, enc_wait_periods=2.5, miss_wait_s=0.02)
    clock.start(0.0)
    assert clock.reply_timeout() == pytest.approx(0.02)  # the first: long, to learn the drive's reply time
    clock.wait(0)
    clock.replied(0, True, fake.now())
    assert clock.reply_timeout() == pytest.approx(2.5 * T)
    clock.replied(1, False, fake.now())  # one miss: a lost frame, still the short wait's schedule
    assert clock.reply_timeout() == pytest.approx(0.02)
    before = clock.deadline(3)
    fake.t += 0.02  # the long wait ran out: a drive stalled alone
    now = fake.now()
    clock.replied(2, False, now)
    assert clock.deadline(3) == now != before  # the schedule carries on from the end of the wait
    clock.wait(3)
    clock.replied(3, True, fake.now())
    assert clock.reply_timeout() == pytest.approx(2.5 * T)
    assert clock.report()["host_pauses"] == 0  # the wait was the rig's, not a pause of the host


def test_paced_clock_waits_for_a_drive_slower_than_the_period_as_long_as_it_takes():
    """A drive whose every reply takes 1.1 ms (an FMU dearer than the 0.4 ms period): after the first,
    each is waited for REPLY_MARGIN times that, so none is a miss; a faster drive brings the wait back down."""
    fake = FakeTime()
    clock = PacedClock(T, fake, enc_wait_periods=2.5, miss_wait_s=0.02)
    clock.start(0.0)
    for k in range(200):
        woke = clock.wait(k)
        timeout = clock.reply_timeout()
        assert timeout > 0.0011 - (fake.now() - woke), k  # the reply comes within the wait: never a miss
        fake.t = woke + 0.0011
        clock.replied(k, True, fake.now())
    assert clock.reply_timeout() == pytest.approx(REPLY_MARGIN * 0.0011, rel=0.01)
    r = clock.report()  # the drive set the pace: none of its replies is a pause of the host
    assert r["host_pauses"] == 0 and r["drive_paced_cycles"] == 200, r
    for k in range(200, 800):  # the drive now answers in 0.1 ms: the wait decays to the short one
        woke = clock.wait(k)
        fake.t = woke + 0.0001
        clock.replied(k, True, fake.now())
    assert clock.reply_timeout() == pytest.approx(2.5 * T)
    woke = clock.wait(800)
    fake.t = woke + 0.030  # a pause of the host while the drive was waited for: still a pause
    clock.replied(800, True, fake.now())
    clock.skipped(801, 100)
    assert clock.report()["host_pauses"] == 1
    fake.t = clock.deadline(801) + 0.030  # a pause before the SYNC went out: a pause too
    woke = clock.wait(801)
    fake.t = woke + 0.0001
    clock.replied(801, True, fake.now())
    clock.skipped(802, 100)
    assert clock.report()["host_pauses"] == 2


# -- the drive's clocks ------------------------------------------------------------------------------------

class NullBus:
    channel_info = "null"

    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return None


def node(pacing: Pacing) -> DriveNode:
    n = DriveNode(NullBus(), default_protocol(), Drive(default_scenario()), pacing)
    n.drive.on_command(codes.CMD_ENABLE, 0.0)
    return n


def test_each_pacing_gets_its_drive_clock():
    assert {type(node(p).clock) for p in Pacing} == {drive_clocks.LockstepClock, drive_clocks.PacedClock,
                                                     drive_clocks.WallClock}
    assert not node(Pacing.LOCKSTEP).clock.polls and node(Pacing.PACED).clock.polls


def test_lockstep_drive_clock_one_period_per_sync_and_the_fixed_command_delay():
    n = node(Pacing.LOCKSTEP)
    for k in range(3):
        n._on_sync(bytes([k]), 5.0 + 0.1 * k)  # wall time means nothing here
    assert n.drive.sync_t == pytest.approx(2 * T)
    assert n.clock.command_time(2, 99.0, 0.003) == pytest.approx(2 * T + n.drive.sc.lockstep_command_delay_s)
    assert n.clock.frame_time(99.0) == n.drive.sync_t


def test_paced_drive_clock_counts_slots_and_applies_a_command_at_its_latency_or_refuses_it():
    n = node(Pacing.PACED)
    n._on_sync(bytes([0]), 1.0)
    n._on_sync(bytes([3]), 1.5)  # three slots later by the counter, whatever the wall clock did
    assert n.drive.sync_t == pytest.approx(3 * T)
    assert n.clock.command_time(3, 1.5001, 0.0001) == pytest.approx(3 * T + 0.0001)
    assert n.clock.command_time(3, 1.5005, T * 1.1) is None  # later than its period: a miss
    assert n.clock.frame_time(1.5 + 0.0002) == pytest.approx(3 * T + 0.0002)
    assert n.clock.frame_time(1.5 + 1.0) == pytest.approx(4 * T)  # at most a period after the SYNC


def test_paced_drive_watchdog_reads_the_running_clock():
    n = node(Pacing.PACED)
    n._on_sync(bytes([0]), 1.0)
    limit = n.drive.sc.paced_sync_timeout_s
    n.pauses.gap(0.0, 10.0)  # this process did not run for 10 s: not the master's silence
    n.clock.watchdog(1.0 + 10.0 + limit / 2)
    assert n.drive.state == codes.ENABLED
    n.clock.watchdog(1.0 + 10.0 + limit * 1.5)
    assert (n.drive.state, n.drive.reason) == (codes.FAULT, codes.WATCHDOG)
    assert n.watchdog_silence_s == pytest.approx(limit * 1.5, rel=0.01)


def test_wall_drive_clock_samples_on_the_sync_schedule_and_refuses_a_command_after_its_cycle():
    n = node(Pacing.REALTIME)
    n.now = lambda: 1.0  # served at once
    n._on_sync(bytes([0]), 1.0)
    n.now = lambda: 1.0 + T
    n._on_sync(bytes([1]), 1.0 + T + 0.00005)  # arrived 50 us late: sampled on the schedule, not on arrival
    assert n.drive.sync_t == pytest.approx(T)
    assert n.clock.command_time(1, 1.0 + 1.5 * T, 0.0001) == pytest.approx(1.5 * T)
    assert n.clock.command_time(1, 1.0 + 2.5 * T, 0.0001) is None  # after the next sampling instant
    assert n.clock.frame_time(1.0 + 0.01) == pytest.approx(0.01)


T = 0.0004


def test_the_sync_floor_takes_every_sync_a_master_sends_late_lost_skipped_or_re_anchored():
    """The master never sends a SYNC before its deadline, and its schedule only moves later: a late SYNC and
    the on-time one right after it, lost SYNCs, skipped slots and a schedule re-anchored after a pause are
    all the master's, across the 8-bit counter's wrap."""
    from firmware_sim.syncclock import SyncFloor

    floor = SyncFloor(T)
    arrivals = [(0, 0.0), (1, T + 3e-5), (2, 2.9 * T), (3, 3 * T + 1e-5), (5, 5 * T), (9, 9.2 * T),
                (10, 15 * T), (11, 16 * T)]  # late, then on time; a lost one; skipped slots; re-anchored
    arrivals += [(n % 256, (n + 5) * T + 2e-5) for n in range(12, 600)]  # the counter wraps twice
    for counter, arrival in arrivals:
        assert not floor.too_soon(counter, arrival), (counter, arrival)
        floor.add(counter, arrival)


def test_the_sync_floor_refuses_a_sync_that_comes_before_its_slot_could():
    from firmware_sim.syncclock import SyncFloor

    floor = SyncFloor(T)
    for n in range(SyncFloor.SETTLE_SYNCS - 1):
        floor.add(n, n * T + 0.3 * T)  # the first SYNCs all late
    assert not floor.too_soon(63, 62 * T + 0.31 * T)  # not judged yet: the floor is not known
    floor.add(63, 63 * T + 5e-5)  # on time
    floor.add(64, 64 * T + 5e-5)
    assert floor.too_soon(65, 64 * T + 6e-5)  # right after the latest: a second master's
    assert floor.too_soon(67, 65 * T)  # two slots ahead, a period later
    assert not floor.too_soon(65, 64.9 * T)  # a little early against the fastest transit: jitter, not a master
    assert floor.too_soon(65, 64.4 * T)
    floor.reset()
    assert not floor.too_soon(3, 0.0)  # a new session knows no schedule yet


def test_strict_drive_trips_its_watchdog_on_a_sync_that_comes_after_the_masters_silence():
    """The whole host paused 60 ms and the master's first SYNC after it reached the drive before the drive was
    idle again: the drive faults on its watchdog at the silence's limit, and does not serve that SYNC. A SYNC
    that came on time but was handled late (the drive alone stalled) trips nothing."""
    def node():
        n = DriveNode(SentFrames(), default_protocol(), Drive(default_scenario()), Pacing.REALTIME)
        n.now = lambda: n.clock_now
        n.clock_now = 0.0
        n.handle(msg_of(n.p.control_command.frame_id, n.p.control_command.encode(codes.CMD_ENABLE)), 0.0)
        for k in range(5):
            n.clock_now = t = T * (k + 1)
            n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(k)), t)
            n.handle(msg_of(n.p.dac.frame_id, n.p.dac.encode(k, 0.5, 0.5)), t + 1e-4)
        return n, t

    n, t = node()
    limit = n.drive.sc.watchdog_periods * T
    n.clock_now = t + 0.060
    n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(154)), t + 0.060)  # the master's, 150 slots on
    assert n.drive.state == codes.FAULT and n.drive.reason == codes.WATCHDOG
    assert n.drive.fault_t == pytest.approx(n.drive.last_command_t + limit)
    assert n.drive.sync_counter == 4  # not served
    n, t = node()
    n.clock_now = t + 0.060  # handled 60 ms late, received on time
    n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(5)), t + T)
    assert n.drive.state == codes.ENABLED and n.drive.sync_counter == 5


def strict_node_cycling(cycles=5, watchdog_periods=250):
    import dataclasses

    scenario = dataclasses.replace(default_scenario(), watchdog_periods=watchdog_periods)  # the strict tests' 100 ms
    n = DriveNode(SentFrames(), default_protocol(), Drive(scenario), Pacing.REALTIME)
    n.now = lambda: n.clock_now
    n.clock_now = 0.0
    n.handle(msg_of(n.p.control_command.frame_id, n.p.control_command.encode(codes.CMD_ENABLE)), 0.0)
    for k in range(cycles):
        n.clock_now = t = T * (k + 1)
        n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(k)), t)
        n.handle(msg_of(n.p.dac.frame_id, n.p.dac.encode(k, 0.5, 0.5)), t + 1e-4)
    return n, t


@pytest.mark.parametrize("late_s", [0.0, 0.05])
def test_strict_drive_takes_the_sync_after_a_skip_past_half_the_counter_by_the_wall_clock(late_s):
    """A 54 ms pause of the master: it skipped 136 slots, so its next SYNC's counter reads 120 behind the
    latest. The drive refused that and every SYNC after it until the counter came round (48 ms more),
    and its watchdog faulted a master that was sending all along. By the wall clock it is 136 slots on:
    taken. ``late_s``: the SYNC before the pause was itself held up by it and came just before."""
    n, t = strict_node_cycling()
    if late_s:
        n.clock_now = t + T + late_s
        n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(5)), t + T + late_s)
        t += T
    n.clock_now = t + 136 * T
    n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode((4 + (1 if late_s else 0) + 136) % 256)), t + 136 * T)
    assert n.drive.state == codes.ENABLED and n.drive.sync_counter == (140 + (1 if late_s else 0)) % 256
    assert n.drive.counters["stale_syncs"] == 0
    before = n.drive.sync_counter
    n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode((before - 1) % 256)), t + 136.5 * T)  # reordered
    assert n.drive.sync_counter == before and n.drive.counters["stale_syncs"] == 1


def test_strict_drive_withholds_the_reply_to_a_sync_it_serves_half_the_counters_range_late():
    """The drive's process stalled with SYNCs queued: one it serves 128 periods or more after it came gets
    no ENCODER (the controller's counter may read the same again by then); each still latches and opens
    its cycle. One served a few periods late is answered: the controller has passed its counter and drops
    it, and a drive that fell behind for good still answers."""
    n, t = strict_node_cycling()
    sent = len(n.bus.sent)
    n.clock_now = t + 3 * T  # served two periods after it came: answered
    n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(5)), t + T)
    assert [m.arbitration_id for m in n.bus.sent[sent:]] == [n.p.encoder.frame_id]
    assert n.counters["replies_withheld"] == 0 and n.drive.sync_counter == 5
    n.clock_now = t + 140 * T  # served 138 periods after it came: withheld
    n.handle(msg_of(n.p.sync.frame_id, n.p.sync.encode(6)), t + 2 * T)
    assert len(n.bus.sent) == sent + 1 and n.counters["replies_withheld"] == 1 and n.drive.sync_counter == 6


def msg_of(fid, data):
    import can

    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


class SentFrames:
    """A bus that keeps what is sent and has nothing to receive."""

    channel_info = "test"

    def __init__(self):
        self.sent = []

    def send(self, m, timeout=None):
        self.sent.append(m)


class QueuedBus(NullBus):
    """Frames already in the socket, handed out one by one."""

    def __init__(self, frames):
        self.frames = list(frames)

    def recv(self, timeout=None):
        return self.frames.pop(0) if self.frames else None


def test_a_drive_asked_to_stop_takes_the_frames_that_reached_it_first():
    """The master's last word (here a DISABLE) sent just before its process stopped the drive's: handled,
    not lost with the process."""
    p = default_protocol()
    n = DriveNode(QueuedBus([msg_of(p.control_command.frame_id, p.control_command.encode(codes.CMD_ENABLE)),
                             msg_of(p.control_command.frame_id, p.control_command.encode(codes.CMD_DISABLE))]),
                  p, Drive(default_scenario()), Pacing.PACED)
    n.stop()
    n.serve()
    assert n.counters["frames"] == 2 and n.drive.state == codes.DISABLED


class _FrozenHost:
    """A fake ``recv`` and ``perf``: each recv sleeps what it was asked (or returns the reply once this
    process has been awake ``reply_after_s``), and the ``freeze_at``-th call stands still ``freeze_s`` more,
    as a whole VM does on a host that pauses it."""

    def __init__(self, reply_after_s, freeze_at, freeze_s):
        self.t, self.awake, self.calls = 0.0, 0.0, 0
        self.reply_after, self.freeze_at, self.freeze_s = reply_after_s, freeze_at, freeze_s

    def perf(self):
        return self.t

    def recv(self, timeout):
        self.calls += 1
        if self.calls == self.freeze_at:
            self.t += self.freeze_s
        if self.awake + timeout >= self.reply_after:
            self.t += self.reply_after - self.awake
            self.awake = self.reply_after
            return "ENCODER"
        self.t += timeout
        self.awake += timeout
        return None


@pytest.mark.parametrize("spin", [False, True], ids=["blocking", "polling"])
def test_a_reply_wait_does_not_count_the_time_the_host_stood_still(spin):
    """Lockstep's 2 s wait for the ENCODER, blocking or polling, across a 10.9 s freeze of the VM (one CI
    run's guest): the reply 1.5 s of running time after the SYNC is taken; with no reply, the wait ends
    after 2 s of running time, the freeze on top."""
    from hilservo.loop.link import receive_reply

    take = lambda msg: msg
    host = _FrozenHost(reply_after_s=1.5, freeze_at=3, freeze_s=10.9)
    if spin:  # a poll returns at once: the fake's sleep stands for the time between two polls
        recv = lambda timeout: host.recv(0.0005)
    else:
        recv = host.recv
    assert receive_reply(recv, 2.0, spin, take, perf=host.perf) == "ENCODER"
    assert host.t == pytest.approx(1.5 + 10.9, abs=0.002)
    silent = _FrozenHost(reply_after_s=math.inf, freeze_at=3, freeze_s=10.9)
    recv = (lambda timeout: silent.recv(0.0005)) if spin else silent.recv
    assert receive_reply(recv, 2.0, spin, take, perf=silent.perf) is None
    assert silent.awake == pytest.approx(2.0, abs=0.002) and silent.t == pytest.approx(12.9, abs=0.002)
