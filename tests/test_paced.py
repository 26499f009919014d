"""The paced clock and hold-then-coast, with the time each needs: the drive node fed frames at chosen
times, the controller loop on an injected clock, and the drive model through a gap. Nothing here reads
this host's clock, so no pause of the host can change an outcome."""

import dataclasses
import math
import time

import can
import numpy as np
import pytest
from conftest import FakeTime

from firmware_sim import drive as D
from firmware_sim.node import DriveNode
from firmware_sim.scenario import default_scenario
from hilservo.loop.cycle import run_cycles
from hilservo.loop.direct_link import DirectLink
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle
from hilservo.rt.clock import cycle_clock
from hilservo.shared import codes
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol

T = 0.0004
P = default_protocol()


class SentFrames:
    """A bus that only records what the node sends."""

    def __init__(self):
        self.sent = []
        self.channel_info = "test"

    def send(self, msg, timeout=None):
        self.sent.append((msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout=None):
        return None


def frame(message, *values) -> can.Message:
    return can.Message(arbitration_id=message.frame_id, data=message.encode(*values), is_extended_id=False)


class FedNode(DriveNode):
    """A node whose frames are handled the moment they arrive, at the times the test gives."""

    def handle(self, msg, wall):
        self.now = lambda: wall
        super().handle(msg, wall)


def paced_node(**changes):
    rows = []
    sc = dataclasses.replace(default_scenario(), **changes)
    node = FedNode(SentFrames(), P, D.Drive(sc, lambda *r: rows.append(r)), Pacing.PACED)
    node.handle(frame(P.control_command, codes.CMD_ENABLE), 0.0)
    return node, rows


def test_paced_table_advances_one_period_per_sync_whatever_the_wall_clock_did():
    node, rows = paced_node()
    walls = [1.0, 1.0004, 1.0008, 1.0308, 1.0312, 3.0]  # a 30 ms pause, then a 2 s one
    for k, wall in enumerate(walls):
        node.handle(frame(P.sync, k), wall)
        node.handle(frame(P.dac, k, 1.0, 1.0), wall + 0.0001)
    node.drive.finish(node.drive.sync_t + T)
    t = [r[2] for r in rows]
    assert t == pytest.approx([k * T for k in range(len(walls))], abs=1e-12)
    arrivals = [r[13] for r in rows]
    assert arrivals == pytest.approx([w - 1.0 for w in walls])  # truth keeps both times
    assert node.drive.counters["deadline_misses"] == 0


def test_paced_command_acts_at_its_measured_latency_and_a_late_one_is_a_miss():
    node, rows = paced_node()
    d = node.drive
    node.handle(frame(P.sync, 0), 1.0)
    node.handle(frame(P.dac, 0, 2.0, -2.0), 1.00025)  # 250 us after the SYNC
    assert d._pending == pytest.approx((0.00025, 2.0, -2.0), abs=1e-3)  # (t_apply, the DAC's volts)
    node.handle(frame(P.sync, 1), 1.0004)
    node.handle(frame(P.dac, 1, 5.0, 5.0), 1.0004 + 0.0125)  # the host paused 12.5 ms: later than the period
    assert d.counters["late_commands"] == 1
    node.handle(frame(P.sync, 2), 1.0130)
    assert d.u == pytest.approx([2.0, -2.0], abs=1e-3)  # the previous command held through the missed cycle
    assert d.counters["deadline_misses"] == 1 and rows[1][11] == 0  # truth: cycle 1 not on time


def test_paced_latency_leaves_out_the_emulators_own_delay_in_serving_a_sync():
    """The drive process stalls 5 ms between a SYNC's receipt and its reply (a pause of its CPU alone):
    the controller answers 150 us after the reply, so its command acts 250 us into the period (100 us of
    serving budget plus its 150 us), not 5.15 ms late."""
    node, rows = paced_node()
    d = node.drive
    node.now = lambda: 1.005
    DriveNode.handle(node, frame(P.sync, 0), 1.0)  # received at 1.0, served at 1.005
    node.handle(frame(P.dac, 0, 2.0, -2.0), 1.00515)
    assert d.counters["late_commands"] == 0
    assert d._pending[0] == pytest.approx(0.00025, abs=1e-9)


def test_a_backlog_of_syncs_the_drive_itself_served_late_is_not_held_against_the_controller():
    """The drive's CPU is taken away for 30 ms (a hypervisor's steal) while the controller runs on: its
    SYNCs queue, each times out for want of an ENCODER, and none is commanded. The drive serves the 75 of
    them when it runs again: deadline misses, all of them, but its own lateness, not 75 periods of a silent
    controller; the watchdog (50) stays quiet. The same SYNCs on time and uncommanded fault it (test_drive)."""
    node, _ = paced_node()
    d = node.drive
    node.handle(frame(P.sync, 0), 1.0)
    node.handle(frame(P.dac, 0, 1.0, 1.0), 1.0001)
    node.now = lambda: 1.0305
    for k in range(1, 76):
        DriveNode.handle(node, frame(P.sync, k & 0xFF), 1.0 + k * T)  # received then, served at 1.0305
    node.now = lambda: 1.0308
    DriveNode.handle(node, frame(P.sync, 76), 1.0308)  # on time again, and commanded
    node.handle(frame(P.dac, 76, 1.0, 1.0), 1.0309)
    assert d.state == codes.ENABLED, d.reason
    assert d.counters["deadline_misses"] == 75 and d.counters["served_late"] == 75


def test_paced_sync_watchdog_counts_only_the_time_the_drive_ran():
    node, _ = paced_node(paced_sync_timeout_s=0.1)
    d = node.drive
    node.handle(frame(P.sync, 0), 1.0)
    node.handle(frame(P.dac, 0, 1.0, 1.0), 1.0001)
    node.pauses.gap(0.0002, 0.5)  # the drive itself did not run for 0.5 s
    node.housekeeping(1.45)
    assert d.state == codes.ENABLED  # 0.45 s of wall time, but under 0.1 s of running time without SYNC
    node.housekeeping(1.0 + 0.5 + 0.11)
    assert d.state == codes.FAULT and d.reason == codes.WATCHDOG
    assert node.watchdog_silence_s == pytest.approx(0.11 + 0.0002, abs=1e-6)  # the 0.2 ms wait did run
    assert d.u == [0.0, 0.0]
    emcy = [data for fid, data in node.bus.sent if fid == P.emergency.frame_id]
    assert emcy and P.emergency.decode(emcy[0])[0] == codes.WATCHDOG


def test_a_lost_master_faults_the_drive_at_once():
    node, rows = paced_node()
    node.handle(frame(P.sync, 0), 1.0)
    node.handle(frame(P.dac, 0, -8.7, 3.0), 1.0001)
    node.lose_master()
    node.serve(until=time.perf_counter() + 1.0)  # returns at once: the master is gone
    assert node.drive.state == codes.FAULT and node.drive.reason == codes.WATCHDOG
    assert rows[-1][9] == codes.FAULT and rows[-1][7:9] == (0.0, 0.0)  # truth's last row: FAULT, outputs zero


# -- hold, then coast --------------------------------------------------------------------------------

def test_a_command_is_held_for_hold_periods_then_the_table_coasts():
    """A -8.7 V chatter spike, then the commands stop for 33 ms (a host pause, seen before): the spike is
    held for its period and 3 missed ones, then both outputs are zero; the watchdog faults at 20 ms."""
    d = D.Drive(default_scenario())
    d.on_command(codes.CMD_ENABLE, 0.0)
    d.on_sync(0, 0.0)
    d.on_dac(0, -8.7, 1.0, 1e-4, 1e-4)
    d.advance_to(1e-4 + 4 * T - 1e-9)
    assert d.u == [-8.7, 1.0]
    d.advance_to(1e-4 + 4 * T)
    assert d.u == [0.0, 0.0] and d.counters["coasts"] == 1
    d.poll(0.0331)  # the drive looks only after the gap: its watchdog fired 20 ms after the command
    assert d.state == codes.FAULT and d.reason == codes.WATCHDOG
    assert d.fault_t == pytest.approx(1e-4 + 0.020) and d.fault_after_command_s == pytest.approx(0.020)
    assert d.t == pytest.approx(1e-4 + 0.020)  # the table moved to the fault under hold, then coasting


def test_coasting_is_the_unforced_motion_of_the_axis():
    """After the hold the amplifier input is zero: a rigid, frictionless, lag-free axis moving at v0
    decays as v0 exp(-B t / J), so it coasts v0 J / B (1 - exp(-B t / J)) in t."""
    sc = default_scenario()
    axes = tuple(dataclasses.replace(a, coulomb=0.0, stiction=0.0, amplifier_lag_s=0.0, table_fraction=0.0,
                                      strengthening_v=0.0) for a in sc.axes)
    sc = dataclasses.replace(sc, axes=axes, hold_periods=0)
    d = D.Drive(sc)
    d.on_command(codes.CMD_ENABLE, 0.0)
    ax = d.axes[0]
    ax.v = v0 = 0.1
    for a in d.axes:
        a.v = v0
    d.on_sync(0, 0.0)
    d.on_dac(0, 0.0, 0.0, 0.0, 0.0)
    d.advance_to(0.01)
    j, b = sc.axes[0].inertia, sc.axes[0].damping
    assert ax.x == pytest.approx(v0 * j / b * (1 - math.exp(-b * 0.01 / j)), rel=1e-6)


# -- the controller loop on an injected clock ----------------------------------------------------------

class PausingLink(DirectLink):
    """The in-process drive, with the whole rig stopped for ``pause_s`` before the SYNC of ``at``."""

    def __init__(self, clock, at, pause_s):
        super().__init__(D.Drive(default_scenario()), P, T, default_scenario().lockstep_command_delay_s)
        self.clock, self.at, self.pause_s = clock, at, pause_s

    def sync(self, counter, timeout_s=None):
        self.k += (counter - self.k) % 256  # the drive's time follows the slot (strict mode skips some)
        if self.k == self.at:
            self.clock.t += self.pause_s
        return super().sync(counter, timeout_s)


@pytest.mark.parametrize("pacing", [Pacing.PACED, Pacing.REALTIME])
def test_controller_loop_re_anchors_after_a_pause_when_paced_and_skips_slots_when_strict(pacing):
    fake = FakeTime()
    traj = paper_circle()
    ctl = build_controller(ControllerConfig(), traj)
    log = SignalLog(traj.cycles)
    link = PausingLink(fake, 1000, 0.030)
    # strict: the table coasted through the pause, 3.4 mm off the path: a wide following-error limit
    result = run_cycles(ctl, traj, link, log, cycle_clock(pacing, T, fake), following_error_m=0.05)
    assert result.completed
    assert result.pauses["host_pauses"] == 1 and result.pauses["host_pause_max_ms"] == pytest.approx(30, abs=0.5)
    enc_ok = log.data[:, INDEX["enc_ok"]]
    if pacing is Pacing.PACED:  # every slot served; 30 ms more wall time than plant time
        assert result.link_counters["overruns"] == 0 and np.all(enc_ok == 1.0)
        assert result.realtime_factor == pytest.approx(traj.cycles * T / (traj.cycles * T + 0.030), rel=1e-3)
    else:  # the slots that passed during the pause (29.6 ms of it fell past the deadline) were skipped
        skipped = int(result.pauses["host_pause_max_ms"] * 1e-3 / T)
        assert skipped == 74 and result.link_counters["overruns"] == skipped and np.sum(enc_ok == 0.0) == skipped
        assert result.realtime_factor == pytest.approx(1.0, rel=1e-3)


def test_the_applied_commands_check_tells_a_coast_from_a_wrong_command():
    """tools/fault-matrix's check (faults.applied_commands_check) on made-up records: it must catch a stale
    command and an output that changed without one, and accept the hold's expiry in a long cycle."""
    from hilservo.loop.signal_log import COLUMNS
    from hilservo.verify import faults

    n = 8
    sig = np.zeros((n, len(COLUMNS)))
    sig[:, INDEX["cycle"]] = np.arange(n)
    sig[:, INDEX["enc_ok"]] = 1.0
    sig[:, INDEX["u_x_v"]] = sig[:, INDEX["u_y_v"]] = np.arange(1, n + 1) * 0.5

    def truth(u, on_time, t=None):
        return {"state": np.array(["ENABLED"] * n), "sync_counter": np.arange(n, dtype=float),
                "t_s": np.arange(n) * T if t is None else np.asarray(t), "rtt_us": np.full(n, 100.0),
                "on_time": np.asarray(on_time, dtype=float), "x_u_v": np.asarray(u), "y_u_v": np.asarray(u)}

    good = list(sig[:, INDEX["u_x_v"]])
    clean = faults.applied_commands_check(sig, truth(good, [1] * n))
    assert clean == {"applied": n, "not_the_controllers": 0, "unmatched": 0, "changed_without_command": 0,
                     "coasts": 0, "disowned": 0, "in_missed_cycles": 0}
    stale = good.copy()
    stale[4] = good[3]  # cycle 4 "on time" with cycle 3's command
    assert faults.applied_commands_check(sig, truth(stale, [1] * n))["not_the_controllers"] == 1
    on = [1, 1, 1, 0, 1, 1, 1, 1]
    drift = good.copy()
    drift[3] = 7.0  # a missed cycle whose output changed anyway
    assert faults.applied_commands_check(sig, truth(drift, on))["changed_without_command"] == 1
    held = good.copy()
    held[3] = good[2]
    assert faults.applied_commands_check(sig, truth(held, on))["changed_without_command"] == 0
    times = np.arange(n) * T
    times[4:] += 0.010  # cycle 3 lasted 10 ms: cycle 2's command expired within it
    expired = held.copy()
    expired[3] = 0.0
    r = faults.applied_commands_check(sig, truth(expired, on, times))
    assert r["coasts"] == 1 and r["changed_without_command"] == 0
    taken_back = good.copy()
    taken_back[3] = good[1]  # a shared bus: the drive took cycle 2's command back as another master's
    records = {**truth(taken_back, on), "cycle": np.arange(n, dtype=float)}
    assert faults.applied_commands_check(sig, records)["changed_without_command"] == 1  # unless the drive said so
    r = faults.applied_commands_check(sig, records, disowned=[3])
    assert r["changed_without_command"] == 0 and r["disowned"] == 1
    stranger = sig.copy()
    stranger[5, INDEX["enc_ok"]] = 0.0  # the controller sent nothing in cycle 5 ...
    on_time_5 = truth(good, [1] * n)  # ... and the drive applied a command with cycle 5's counter
    assert faults.applied_commands_check(stranger, on_time_5)["in_missed_cycles"] == 1
    assert faults.applied_commands_check(stranger, on_time_5)["unmatched"] == 0
    alone = sig[sig[:, INDEX["cycle"]] != 5]  # a cycle the controller's log does not have at all
    assert faults.applied_commands_check(alone, on_time_5)["unmatched"] == 1
    taken_back[3] = 9.0  # not an output the controller ever commanded
    assert faults.applied_commands_check(sig, {**records, "x_u_v": np.asarray(taken_back),
                                               "y_u_v": np.asarray(taken_back)},
                                         disowned=[3])["changed_without_command"] == 1
    assert faults.applied_commands_check(sig, truth(expired, on))["changed_without_command"] == 1  # 0.4 ms: no
