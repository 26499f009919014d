"""The drive model: quantisation, cycle rules, state machine, watchdog, events."""

import dataclasses
import math

import pytest

from firmware_sim import drive as D
from firmware_sim.scenario import Event, default_scenario
from hilservo.shared import codes

T = 0.0004


def make(**changes):
    sc = dataclasses.replace(default_scenario(), **changes)
    rows = []
    d = D.Drive(sc, lambda *row: rows.append(row))
    return d, rows


def enabled(**changes):
    d, rows = make(**changes)
    d.on_command(codes.CMD_ENABLE, 0.0)
    return d, rows


def test_encoder_counts_are_floor_of_position():
    d, _ = enabled()
    d.axes[0].x = 12.9999e-6
    d.axes[1].x = -0.5e-6
    assert d.on_sync(0, 0.0) == (12, -1)


def test_command_applies_only_for_the_latest_sync():
    d, _ = enabled()
    d.on_sync(5, 0.0)
    assert d.on_dac(4, 1.0, 1.0, 1e-4, 1e-4) == D.STALE  # older counter
    assert d.on_dac(5, 1.0, -1.0, 1e-4, 1e-4) == D.APPLIED
    assert d.on_dac(5, 1.0, -1.0, 1e-4, 1e-4) == D.STALE  # duplicate for the same cycle
    d.on_sync(6, T)
    assert d.u == [1.0, -1.0]
    assert d.on_dac(5, 1.0, -1.0, T + 1e-4, 1e-4) == D.STALE  # a late copy: after the next SYNC
    assert d.counters["stale_commands"] == 3 and d.counters["contested_after_sync"] == 0


def test_a_command_for_the_closed_cycle_unlike_the_one_it_applied_is_a_second_master():
    """The controller sends its SYNC only after its command: a different command for the cycle the latest SYNC
    closed means that SYNC, or one of the two commands, was another node's. The output reverts to what held
    before that cycle, and the cycle now open takes no command."""
    d, _ = enabled()
    d.on_sync(4, 0.0)
    d.on_dac(4, 0.5, 0.5, 1e-4, 1e-4)
    d.on_sync(5, T)
    assert d.on_dac(5, 5.0, 5.0, T + 1e-4, 1e-4) == D.APPLIED  # a stranger's, first in its cycle
    d.on_sync(6, T + 1.5e-4)  # ... and its SYNC, before the controller's command for 5
    assert d.u == [5.0, 5.0]
    assert d.on_dac(5, 1.0, -1.0, T + 2e-4, 2e-4) == D.CONTESTED  # the controller's
    assert d.u == [0.5, 0.5] and d.counters["contested_after_sync"] == 1
    assert d.on_dac(6, 1.0, -1.0, T + 3e-4, 1e-4) == D.STALE  # the cycle the stranger opened takes none
    d.on_sync(7, 2 * T)
    assert d.on_dac(7, 1.0, -1.0, 2 * T + 1e-4, 1e-4) == D.APPLIED  # the next one is the controller's again


def test_two_different_commands_for_one_sync_are_contested_and_neither_acts():
    """Another node commanding too (a spoof that guessed the counter): whichever came first, the cycle's
    command is withdrawn before it acts, the previous output holds, and any later copy is stale."""
    d, _ = enabled()
    d.on_sync(5, 0.0)
    assert d.on_dac(5, 1.0, -1.0, 1e-4, 1e-4) == D.APPLIED
    d.on_sync(6, T)
    assert d.on_dac(6, 5.0, 5.0, T + 1e-4, 1e-4) == D.APPLIED  # the spoof, first
    assert d.on_dac(6, 2.0, -2.0, T + 2e-4, 1e-4) == D.CONTESTED  # the controller's
    assert d.on_dac(6, 2.0, -2.0, T + 3e-4, 1e-4) == D.STALE
    d.on_sync(7, 2 * T)
    assert d.u == [1.0, -1.0] and d.counters["contested_commands"] == 1  # neither: cycle 5's output held
    assert d.counters["deadline_misses"] == 1  # cycle 6 had no command it could trust


def test_disabled_drive_ignores_commands_and_stays_put():
    d, _ = make()
    d.on_sync(0, 0.0)
    assert d.on_dac(0, 5.0, 5.0, 1e-4, 1e-4) == D.NOT_ENABLED
    d.on_sync(1, 0.1)
    assert d.axes[0].x == 0.0 and d.u == [0.0, 0.0]


def test_on_receipt_switches_at_the_command_time():
    """No friction, no lag: x after one period = response to 0 V for the delay, then u."""
    sc = default_scenario()
    axes = tuple(dataclasses.replace(a, coulomb=0.0, stiction=0.0, amplifier_lag_s=0.0, table_fraction=0.0,
                                      strengthening_v=0.0) for a in sc.axes)
    d, _ = enabled(axes=axes)
    d.on_sync(0, 0.0)
    d.on_dac(0, 1.0, 0.0, 1e-4, 1e-4)
    d.on_sync(1, T)
    a = axes[0].damping / axes[0].inertia
    h = T - 1e-4
    expect = 1.0 / axes[0].damping * (h - (1 - math.exp(-a * h)) / a)
    assert d.axes[0].x == pytest.approx(expect, rel=1e-10)


def test_next_sync_mode_applies_one_period_later():
    d, _ = enabled(apply="next_sync")
    d.on_sync(0, 0.0)
    d.on_dac(0, 2.0, 2.0, 1e-4, 1e-4)
    assert d.u == [0.0, 0.0]
    d.advance_to(T * 0.99)
    assert d.u == [0.0, 0.0]
    d.on_sync(1, T)
    assert d.u == [2.0, 2.0]


def test_missing_commands_are_deadline_misses_then_a_watchdog_fault():
    d, rows = enabled(watchdog_periods=3)
    d.on_sync(0, 0.0)
    d.on_dac(0, 1.0, 1.0, 1e-4, 1e-4)
    for k in range(1, 4):
        d.on_sync(k, k * T)
    assert d.counters["deadline_misses"] == 2 and d.state == codes.ENABLED
    d.on_sync(4, 4 * T)
    assert d.state == codes.FAULT and d.reason == codes.WATCHDOG
    assert d.u == [0.0, 0.0]
    assert [r[11] for r in rows] == [1, 0, 0, 0]  # on_time column of the truth rows


def test_cycles_the_drive_served_late_do_not_count_against_the_controller():
    d, _ = enabled(watchdog_periods=3)
    for k in range(10):
        d.on_sync(k, k * T, served_late=True)
    assert d.state == codes.ENABLED
    assert d.counters["deadline_misses"] == 9 and d.counters["served_late"] == 9


def test_wall_clock_watchdog():
    d, _ = enabled(watchdog_periods=3)
    d.on_sync(0, 0.0)
    d.on_dac(0, 1.0, 1.0, 1e-4, 1e-4)
    d.poll(1e-4 + 3 * T - 1e-6)
    assert d.state == codes.ENABLED
    d.poll(1e-4 + 3 * T + 1e-6)
    assert d.state == codes.FAULT and d.reason == codes.WATCHDOG


def test_state_machine():
    d, _ = make()
    d.on_command(codes.CMD_FAULT_RESET, 0.0)
    assert d.state == codes.DISABLED
    d.on_command(codes.CMD_ENABLE, 0.0)
    assert d.state == codes.ENABLED and d.session == 1
    d.on_command(codes.CMD_ESTOP, 0.0)
    assert (d.state, d.reason) == (codes.FAULT, codes.ESTOP)
    d.on_command(codes.CMD_ENABLE, 0.0)
    assert d.state == codes.FAULT  # a fault needs a reset first
    d.on_command(codes.CMD_FAULT_RESET, 0.0)
    assert (d.state, d.reason) == (codes.DISABLED, codes.NONE)
    d.on_command(codes.CMD_ENABLE, 0.0)
    assert d.session == 2


def test_non_finite_command_faults_instead_of_moving():
    d, _ = enabled()
    d.on_sync(0, 0.0)
    assert d.on_dac(0, math.nan, 0.0, 1e-4, 1e-4) == D.REJECTED
    assert (d.state, d.reason) == (codes.FAULT, codes.BAD_COMMAND)


def test_disturbance_event_switches_at_its_exact_time():
    sc = default_scenario()
    axes = tuple(dataclasses.replace(a, coulomb=0.0, stiction=0.0, amplifier_lag_s=0.0, table_fraction=0.0,
                                      strengthening_v=0.0) for a in sc.axes)
    d, _ = enabled(axes=axes, events=(Event(0.00025, 0, "disturbance", 1.5),))
    d.on_sync(0, 0.0)
    d.on_sync(1, T)
    a = axes[0].damping / axes[0].inertia
    h = T - 0.00025
    assert d.axes[0].x == pytest.approx(1.5 / axes[0].damping * (h - (1 - math.exp(-a * h)) / a), rel=1e-10)
    assert d.axes[1].x == 0.0


def test_disturbance_window_and_overlapping_forces_add():
    d, _ = enabled(events=(Event(0.0, 0, "disturbance", 1.0, until_s=0.01), Event(0.005, 0, "disturbance", 0.5)))
    d.on_sync(0, 0.0)
    d.advance_to(0.004)
    assert d.force(0, d.t) == 1.0
    d.advance_to(0.006)
    assert d.force(0, d.t) == 1.5
    d.advance_to(0.02)
    assert d.force(0, d.t) == 0.5 and d.force(1, d.t) == 0.0


def _run(events=(), command=0.0, seconds=0.01):
    d, _ = enabled(events=tuple(events), hold_periods=10**6)  # one command held for the whole run
    d.on_sync(0, 0.0)
    d.on_dac(0, command, command, 0.0, 0.0)
    d.advance_to(seconds)
    return d.axes[0].x, d.axes[1].x


def test_an_amplifier_input_signal_passes_the_amplifier_like_a_command():
    """Set 3's signal is added at the amplifier's input (issue 10): with it and no command the table moves
    exactly as under that command (through the same lag), not as under a force after the amplifier."""
    signal = [Event(0.0, axis, "amplifier_input", 3.45) for axis in (0, 1)]
    assert _run(signal) == _run(command=3.45)
    force = [Event(0.0, axis, "disturbance", 3.45) for axis in (0, 1)]
    assert _run(force) != _run(signal)  # the old model: a force that bypasses the amplifier's lag


def test_an_amplifier_input_signal_saturates_with_the_command():
    signal = [Event(0.0, axis, "amplifier_input", 3.45) for axis in (0, 1)]
    assert _run(signal, command=8.0) == _run(command=10.0)  # 8 + 3.45 V is limited to the amplifier's 10 V
    assert _run(signal, command=-8.0) == _run(command=-8.0 + 3.45)


def test_cutting_force_ripple_is_integrated():
    """A pure sinusoidal force on a frictionless, lag-free axis: compare with the analytic response."""
    sc = default_scenario()
    axes = tuple(dataclasses.replace(a, coulomb=0.0, stiction=0.0, amplifier_lag_s=0.0, table_fraction=0.0,
                                      strengthening_v=0.0) for a in sc.axes)
    f, amp = 50.0, 1.0
    d, _ = enabled(axes=axes, events=(Event(0.0, 0, "cutting", 0.0, ripple_v=amp, frequency_hz=f),))
    d.on_sync(0, 0.0)
    d.advance_to(0.1)
    # J x'' + B x' = amp sin(w t), x(0) = x'(0) = 0: the exact solution
    J, B = axes[0].inertia, axes[0].damping
    w, t = 2 * math.pi * f, 0.1
    import numpy as np
    from scipy import signal
    tt = np.linspace(0, t, 20001)
    _, x, _ = signal.lsim(([1.0], [J, B, 0.0]), amp * np.sin(w * tt), tt)
    assert d.axes[0].x == pytest.approx(x[-1], rel=2e-3, abs=1e-9)


def test_load_event_changes_the_inertia():
    d, _ = enabled(events=(Event(0.0, 1, "load", 2.0),))
    d.on_sync(0, 0.0)
    d.on_sync(1, T)
    assert d.axes[1].inertia == 2.0 and d.axes[0].inertia == default_scenario().axes[0].inertia


def test_duplicated_and_reordered_syncs_are_refused_while_enabled():
    d, _ = enabled()
    assert d.accepts_sync(0)
    d.on_sync(0, 0.0)
    assert not d.accepts_sync(0)  # a duplicate
    assert d.accepts_sync(1) and d.accepts_sync(5)  # next, or after skipped slots
    d.on_sync(1, T)
    assert not d.accepts_sync(0)  # older: reordered
    assert d.counters["stale_syncs"] == 2
    d.sync_counter = 255
    assert d.accepts_sync(0)  # the 8-bit wrap
