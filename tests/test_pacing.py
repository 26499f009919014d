"""Pause accounting, the host probe's statistics, the drive's SYNC-locked sampling clock, and the paced
controller loop against an injected clock (no test here depends on how this host schedules)."""

import math

import numpy as np
import pytest

from firmware_sim.syncclock import SyncClock
from hilservo.rt import hostprobe
from hilservo.shared.waiting import PauseMeter, realtime_factor, wait_until

T = 0.0004


def test_pause_meter_counts_only_what_exceeds_the_wait_by_the_threshold():
    m = PauseMeter(0.001)
    assert m.gap(0.0002, 0.0009) == 0.0  # a slow wake-up, not a pause
    assert m.gap(0.0002, 0.0302) == pytest.approx(0.030)
    assert m.gap(0.0, 0.005) == pytest.approx(0.005)
    assert m.report() == {"host_pauses": 2, "host_pause_max_ms": 30.0, "host_pause_total_ms": 35.0}
    assert m.running(10.0) == pytest.approx(10.0 - 0.035)  # the running clock leaves the pauses out


def test_wait_until_sleeps_then_spins_to_the_deadline():
    clock = {"t": 0.0}
    slept = []

    def perf():
        clock["t"] += 1e-6  # each reading takes 1 us
        return clock["t"]

    def sleep(s):
        slept.append(s)
        clock["t"] += s

    woke = wait_until(0.001, 0.00015, perf, sleep)
    assert slept == [pytest.approx(0.001 - 0.00015 - 1e-6)]
    assert 0.001 <= woke < 0.001 + 2e-6


def test_realtime_factor():
    assert realtime_factor(1.5, 1.5) == 1.0
    assert realtime_factor(1.5, 2.0) == 0.75
    assert realtime_factor(1.0, 0.0) is None


def test_stalls_merge_the_late_wake_ups_of_one_pause():
    late = np.zeros(100)
    late[10:20] = np.linspace(0.0040, 0.0004, 10)  # one 4 ms pause: 10 deadlines passed, woken at once
    late[60] = 0.003
    s = hostprobe.stalls(late, 0.0, T)
    assert len(s) == 2
    assert s[0][0] == pytest.approx(10 * T) and s[0][1] == pytest.approx(10 * T + 0.004)


def test_overlap_share_tells_whole_machine_pauses_from_one_cpu_stalls():
    a = [(1.0, 1.02), (2.0, 2.01), (3.0, 3.005)]
    b = [(1.001, 1.019), (2.005, 2.02)]
    assert hostprobe.overlap_share(a, b) == pytest.approx(4 / 5)  # (3.0, 3.005) hit one CPU only
    assert hostprobe.overlap_share([], []) is None


def test_summary_and_verdict_of_a_host_that_pauses_and_of_one_that_holds():
    rng = np.random.default_rng(1)
    calm = [rng.uniform(0, 30e-6, 2500) for _ in range(2)]
    r = hostprobe.summarise(calm)
    assert r["holds_period"] and r["late_over_period"] == 0 and r["stalls_over_2ms"] == 0
    assert hostprobe.verdict(r).startswith("this host holds 0.4 ms")
    paused = [x.copy() for x in calm]
    for x in paused:
        x[1000:1050] = np.linspace(0.020, 0.0004, 50)  # a 20 ms pause of both CPUs at once
    r = hostprobe.summarise(paused)
    assert not r["holds_period"]
    assert r["late_over_10ms"] == 2 * 26 and r["late_over_period"] == 2 * 49
    assert r["stalls_on_both_cpus_share"] == 1.0 and r["late_us"]["max"] == pytest.approx(20000.0)
    assert hostprobe.verdict(r) == "this host pauses (p99 10.0 ms, max 20.0 ms late)"
    late = [x.copy() for x in calm]
    late[0][7] = 250e-6  # late by more than the round trip's budget, never by a period
    r = hostprobe.summarise(late)
    assert not r["holds_period"] and hostprobe.verdict(r).startswith("this host wakes up to 250 us late")


# -- the drive's sampling clock ----------------------------------------------------------------------

def test_sync_clock_samples_on_the_schedule_not_at_arrival():
    rng = np.random.default_rng(3)
    clock = SyncClock(T)
    t0 = 5.0
    samples = []
    for k in range(2000):
        transit = 40e-6 + rng.exponential(20e-6)  # the bus's latency above its floor
        if k % 97 == 50:
            transit += 0.3e-3  # a SYNC sent late by most of a period
        samples.append(clock.sample(k % 256, t0 + k * T + transit))
    steps = np.diff(samples[100:])
    assert np.max(np.abs(steps - T)) < 2e-6  # uniform to 2 us, the late SYNCs included
    assert 40e-6 <= samples[150] - (t0 + 150 * T) < 42e-6  # on the lower envelope of the arrivals


def test_sync_clock_follows_skipped_slots_and_relocks_on_a_new_schedule():
    clock = SyncClock(T)
    for k in range(10):
        clock.sample(k, 1.0 + k * T)
    assert clock.sample(13, 1.0 + 13 * T) == pytest.approx(1.0 + 13 * T)  # three slots skipped
    assert clock.next_sample == pytest.approx(1.0 + 14 * T)
    moved = clock.sample(14, 1.0 + 14 * T + 0.01)  # the master's schedule moved by 10 ms
    assert moved == pytest.approx(1.0 + 14 * T + 0.01) and clock.relocks == 1
    late = clock.sample(15, 1.0 + 15 * T + 0.01 + 90e-6)  # a late arrival does not move the sample
    assert late == pytest.approx(1.0 + 15 * T + 0.01)
    early = clock.sample(16, 1.0 + 16 * T + 0.01 - 20e-6)  # an earlier one lowers the envelope at once
    assert early == pytest.approx(1.0 + 16 * T + 0.01 - 20e-6)
    clock.reset()
    assert math.isinf(clock.next_sample)


def test_leaving_a_real_time_loop_restores_the_process():
    """A process that ran a real-time loop in-process (a test, a notebook) must not stay pinned to one CPU:
    the children it starts next would inherit it, and a polling SCHED_FIFO controller would starve its
    drive there (seen: 950 ms of every second, the kernel's real-time throttle)."""
    import os

    from hilservo.shared import scheduling

    before = (os.sched_getaffinity(0), os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))
    cpu = sorted(before[0])[-1]
    report = scheduling.enter(80, cpu)
    try:
        if len(before[0]) > 1:
            assert report["cpus"] == [cpu]
    finally:
        scheduling.leave()
    assert (os.sched_getaffinity(0), os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)) == before
    scheduling.enter(0, cpu)  # the drive's way: SCHED_OTHER at nice -20
    scheduling.leave()
    assert (os.sched_getaffinity(0), os.getpriority(os.PRIO_PROCESS, 0)) == (before[0], before[2])
