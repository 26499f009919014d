"""The timing verdict beside ``stable`` (``hilservo.analysis.timing``), on made-up summaries: no test here
depends on how this host schedules."""

import pytest

from hilservo.analysis import timing
from hilservo.analysis.summary import format_summary


def summary(mode="paced", e=(6.8, 9.3), l2=(4.8, 6.8), misses=10, cycles=3744, twin=(6.8, 9.3, 4.8, 6.8),
            drive=None, pauses=0):
    s = {"mode": mode, "completed": True, "stable": True, "stop_reason": "",
         "controller": {"name": "pd"}, "transport": {"interface": "udp_multicast", "channel": "ff01::1"},
         "axes": {a: {"e_max_um": e[i], "l2_e_um": l2[i], "l2_u_v": 2.5, "c_u": 0.14} for i, a in enumerate("xy")},
         "timing": {"cycles": cycles, "deadline_misses": misses, "overruns": 0, "host_pauses": pauses,
                    "host_pause_max_ms": 3.0 if pauses else 0.0, "host_pause_total_ms": 0.0,
                    "realtime_factor": 0.99, "rtt_us": {}, "period_error_us": {}, "enc_wait_us": {},
                    "compute_us": {}},
         "drive": drive or {}}
    t = None if twin is None else {"mode": "direct", "axes": {
        "x": {"e_max_um": twin[0], "l2_e_um": twin[2]}, "y": {"e_max_um": twin[1], "l2_e_um": twin[3]}}}
    s["twin"] = timing.twin_record(s, t, "no emulator")
    s["timing_verdict"] = timing.verdict(s)
    return s


def test_a_run_like_its_twin_held_its_timing():
    s = summary()
    assert s["twin"]["e_max_ratio"] == {"x": 1.0, "y": 1.0} and s["timing_verdict"]["verdict"] == "held"
    assert timing.headline(s) is None and timing.exit_code(s) == 0
    assert "twin (direct)" in format_summary(s) and "timing held" in format_summary(s)


def test_a_run_25_times_worse_than_its_twin_failed_and_says_why_first():
    s = summary(e=(174.0, 255.0), l2=(60.0, 80.0), misses=51,
                drive={"loop_stalls": 153, "worst_stalls": [{"gap_us": 2900}, {"gap_us": 1200}]})
    v = s["timing_verdict"]
    assert v["verdict"] == "failed" and v["worst_twin_ratio"] == pytest.approx(27.4, abs=0.1)
    assert "y 255.00 um is 27.4x its deterministic twin's 9.30 um" in v["why"][0]
    assert any("held up 153 times (longest 2.9 ms): another process used the drive's CPU" in a for a in v["advice"])
    first = format_summary(s).splitlines()[0]
    assert first.startswith("TIMING FAILED: ") and "stable" in format_summary(s).splitlines()[1]
    assert timing.exit_code(s) == timing.EXIT_TIMING_FAILED == 3


def test_between_held_and_failed_is_degraded_and_still_exits_0():
    s = summary(e=(11.0, 9.3))  # 1.6x on x
    assert s["timing_verdict"]["verdict"] == "degraded" and timing.exit_code(s) == 0
    assert format_summary(s).startswith("TIMING DEGRADED: e_M x 11.00 um is 1.6x")


def test_misses_alone_decide_without_a_twin_and_strict_real_time_is_told_to_pace():
    s = summary(mode="realtime", twin=None, misses=300)  # 8 % of the cycles
    assert s["twin"] == {"available": False, "why": "no emulator"}
    v = s["timing_verdict"]
    assert v["verdict"] == "failed" and v["worst_twin_ratio"] is None
    assert "300 of 3744 cycles missed their command (8.0 %)" in v["why"]
    assert "strict real time did not hold here: rerun with --mode paced" in v["advice"]
    assert summary(mode="realtime", twin=None, misses=20)["timing_verdict"]["verdict"] == "held"
    auto = summary(mode="realtime", twin=None, misses=300)
    auto["host"] = {"chosen_mode": "realtime"}
    assert "auto chose strict real time from its probe, but it did not hold during the run" in \
        timing.advice(auto)[-1]


def test_a_run_without_a_wall_clock_cannot_fail_its_timing_and_a_stopped_run_exits_1():
    assert summary(mode="lockstep", e=(50.0, 50.0), misses=3000)["timing_verdict"]["verdict"] == "held"
    s = summary()
    s["completed"] = False
    assert timing.exit_code(s) == timing.EXIT_STOPPED == 1


def test_host_pauses_are_named_in_the_advice():
    s = summary(e=(30.0, 30.0), pauses=12)
    assert "this host paused the controller 12 times (longest 3 ms)" in s["timing_verdict"]["advice"]
