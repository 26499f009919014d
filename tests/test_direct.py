"""Direct (in-process) runs of the paper's circle: the loop's behaviour, deterministic and fast."""

import dataclasses

import numpy as np
import pytest

from firmware_sim.scenario import default_scenario
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import run_direct


@pytest.fixture(scope="module")
def set2():
    return run_direct(ControllerConfig())


def test_pd_zpetc_tracks_the_circle(set2):
    assert set2["stable"] and set2["completed"]
    for axis in ("x", "y"):
        a = set2["axes"][axis]
        assert a["e_max_um"] < 15.0  # the paper's PD, Set 2: 9.5 and 18.9 um
        assert a["l2_e_um"] < 10.0  # the paper: 6.0 and 9.1 um
        assert 2.0 < a["l2_u_v"] < 3.0  # the paper: 2.60 and 2.82 V


def test_chatter_index_is_the_backward_difference_pds(set2):
    """Table I, PD: c_u = 0.14 (x) and 0.16-0.17 (y); the backward-difference PD reproduces that."""
    assert set2["axes"]["x"]["c_u"] == pytest.approx(0.14, rel=0.15)
    assert set2["axes"]["y"]["c_u"] == pytest.approx(0.165, rel=0.15)


def test_bilinear_pd_chatters_at_nyquist():
    s = run_direct(ControllerConfig(discretisation="bilinear"))
    assert s["controller"]["nominal_closed_loop_stable"] is False
    assert min(s["axes"][a]["c_u"] for a in ("x", "y")) > 1.0  # u flips sign nearly every sample


def test_friction_compensation_reduces_the_error():
    set1 = run_direct(ControllerConfig(friction_compensation=False))
    set2 = run_direct(ControllerConfig())
    for axis in ("x", "y"):
        assert set2["axes"][axis]["l2_e_um"] < 0.5 * set1["axes"][axis]["l2_e_um"]


def test_gains_far_above_the_papers_go_unstable():
    """The unmodelled dynamics limit the gains, as the paper's tuning describes."""
    assert run_direct(ControllerConfig(wn=400.0))["stable"]
    assert not run_direct(ControllerConfig(wn=1000.0))["stable"]


def test_it_is_the_unmodelled_dynamics_that_set_the_limit():
    """Controls for the test above: wn = 600 rad/s holds without the amplifier lag, not with it; 800 holds
    on a rigid axis, not with the two-mass mode."""
    sc = default_scenario()
    without = lambda **change: dataclasses.replace(
        sc, axes=tuple(dataclasses.replace(a, **change) for a in sc.axes))
    assert run_direct(ControllerConfig(wn=600.0), without(amplifier_lag_s=0.0))["stable"]
    assert not run_direct(ControllerConfig(wn=600.0), sc)["stable"]
    assert run_direct(ControllerConfig(wn=800.0), without(table_fraction=0.0))["stable"]
    assert not run_direct(ControllerConfig(wn=800.0), sc)["stable"]


def test_direct_runs_are_deterministic():
    a = run_direct(ControllerConfig())
    b = run_direct(ControllerConfig())
    assert a["axes"] == b["axes"]


def test_a_non_finite_command_is_never_sent(tmp_path):
    """A control law that returns NaN stops the run at that cycle with the reason; the drive never sees
    the value (no BAD_COMMAND), ends DISABLED, and the log keeps every cycle before it."""
    from firmware_sim.drive import DISABLED, Drive
    from hilservo.loop.cycle import run_cycles
    from hilservo.loop.direct_link import DirectLink
    from hilservo.loop.signal_log import SignalLog
    from hilservo.rig.experiment import build_controller, paper_circle
    from hilservo.shared.protocol import default_protocol

    traj = paper_circle()
    ctl = build_controller(ControllerConfig(name="arc"), traj)
    step = ctl.laws[1].step
    ctl.laws[1].step = lambda k, y, v: float("nan") if k == 700 else step(k, y, v)
    drive = Drive(default_scenario())
    log = SignalLog(traj.cycles)
    result = run_cycles(ctl, traj, DirectLink(drive, default_protocol(), traj.period_s, 1e-4), log)
    assert not result.completed and "non-finite command" in result.reason and "cycle 700" in result.reason
    assert drive.counters["bad_commands"] == 0 and drive.state == DISABLED
    assert result.cycles == 701 and np.all(np.isfinite(log.data[:700, 10:12]))


def test_ctrl_c_is_a_controlled_stop():
    """SIGINT mid-circle: the desired motion ramps to rest in 50 ms, the loop holds the position, then the
    run ends with the drive disabled; the table is at rest and the error stayed small throughout."""
    import os
    import signal as sig

    from firmware_sim.drive import DISABLED, Drive
    from hilservo.loop.cycle import STOP_S, STOP_SETTLE_CYCLES, run_cycles
    from hilservo.loop.direct_link import DirectLink
    from hilservo.loop.signal_log import INDEX, SignalLog
    from hilservo.rig.experiment import build_controller, paper_circle
    from hilservo.shared.protocol import default_protocol

    traj = paper_circle()
    ctl = build_controller(ControllerConfig(name="arc"), traj)
    step = ctl.laws[0].step

    def law(k, y, v):
        if k == 1000:  # mid-circle, at full feed
            os.kill(os.getpid(), sig.SIGINT)
        return step(k, y, v)

    ctl.laws[0].step = law
    drive = Drive(default_scenario())
    log = SignalLog(traj.cycles)
    result = run_cycles(ctl, traj, DirectLink(drive, default_protocol(), traj.period_s, 1e-4), log)
    assert "controlled stop" in result.reason and not result.completed
    assert result.cycles == 1001 + int(STOP_S / traj.period_s) + STOP_SETTLE_CYCLES
    assert drive.state == DISABLED
    # at rest when disabled: what is left is the +-1 count hunting of a servo at standstill (feed: 117 mm/s)
    assert abs(drive.axes[0].v) < 3e-3 and abs(drive.axes[1].v) < 3e-3
    data = log.data[: result.cycles]
    assert np.nanmax(np.abs(data[:, INDEX["e_x_m"]])) < 20e-6 and np.nanmax(np.abs(data[:, INDEX["e_y_m"]])) < 20e-6


def _stop_with_lost_counts(lost: range) -> tuple[dict, np.ndarray]:
    """The paper's PD on 10 s of circles, a controlled stop planned at cycle 2500 (full feed), the counts of
    ``lost`` never reaching the controller (the drive's CPU stalled: it latched them and held, then coasted)."""
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import paper_circle
    from hilservo.rig.runs import run_direct_signals

    return run_direct_signals(ControllerConfig(), traj=repeated(paper_circle(), 10.0), ctrl_c=False, stop_at=2500,
                              lost=lost)


def _rest_ptp_counts(data: np.ndarray) -> tuple[float, float]:
    from hilservo.loop.signal_log import INDEX

    last = np.flatnonzero(data[:, INDEX["enc_ok"]] == 1.0)[-40:]  # the last 16 ms the controller measured
    return float(np.ptp(data[last, INDEX["x_count"]])), float(np.ptp(data[last, INDEX["y_count"]]))


@pytest.mark.parametrize("lost, outcome", [
    (range(0), ("stop", (0.0, 7.0))),  # at rest: the servo's hunting at standstill
    (range(2510, 2556), ("stop", (20.0, 37.0))),  # CI's stall (46 cycles) in the ramp: a blind stop, not at rest
    (range(2600, 2646), ("stop", (0.0, 1.0))),  # the same stall in the settling: at rest again by the disable
    (range(2500, 2750), ("WATCHDOG", None)),  # 100 ms without a command: the drive's watchdog (20 ms) faults
], ids=["none", "in-the-ramp", "in-the-settling", "past-the-watchdog"])
def test_a_controlled_stop_with_the_drive_stalled_ends_as_its_record_says(lost, outcome):
    """Ctrl-C's stop when the drive's CPU stalls in it, deterministic (what the strict Ctrl-C test with the
    processes judges its run by, with the cycles that run lost): exact outcomes."""
    s, data = _stop_with_lost_counts(lost)
    assert s["stop_cycle"] == 2500 and not s["completed"]
    kind, ptp = outcome
    if kind == "stop":
        assert "controlled stop from t = 1.000 s" in s["stop_reason"] and len(data) == 2500 + 125 + 125
        assert _rest_ptp_counts(data) == ptp
    else:
        assert s["stop_reason"] == "drive fault: WATCHDOG"


def test_following_error_faults_the_drive():
    """A 12 V disturbance on X saturates the amplifier; the error passes 1 mm and the drive faults with
    FOLLOWING_ERROR at that cycle."""
    from firmware_sim.scenario import Event

    sc = dataclasses.replace(default_scenario(), events=(Event(0.3, 0, "disturbance", -12.0),))
    s = run_direct(ControllerConfig(), sc)
    assert "following error" in s["stop_reason"] and "on x" in s["stop_reason"] and "(limit 1 mm)" in s["stop_reason"]
    assert s["stable"] is False


def test_soft_travel_limit_faults_the_drive():
    sc = dataclasses.replace(default_scenario(), travel_m=((-0.005, 0.25), (-0.25, 0.25)))
    s = run_direct(ControllerConfig(), sc)
    assert s["stop_reason"] == "drive fault: TRAVEL_LIMIT"


def test_held_cycles_apply_no_command_and_the_drive_holds_the_one_before():
    """``held``: a command that came after its cycle's end, as the drive's truth records it (on_time 0): the
    controller computed and logged it, the drive applied none and held the previous output."""
    from hilservo.loop.signal_log import INDEX
    from hilservo.rig.runs import run_direct_signals

    plain = run_direct_signals(ControllerConfig())[1]
    s, held = run_direct_signals(ControllerConfig(), held=range(1000, 1003))
    assert s["completed"]
    cols = [INDEX["x_count"], INDEX["y_count"], INDEX["u_x_v"], INDEX["u_y_v"]]
    assert np.array_equal(plain[:1001, cols], held[:1001, cols])  # the counts of 1000 were latched before
    # the table, without its commands in 1000-1002, went elsewhere: the counts from 1001 on differ
    assert not np.array_equal(plain[1001:1010, cols[:2]], held[1001:1010, cols[:2]])
    assert np.all(held[:, INDEX["enc_ok"]] == 1.0)  # no measurement was lost: only the commands
