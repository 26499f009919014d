"""The soak's short version (the hour is ``tools/soak``; its figures are in docs/faults.md):
``hilservo run --seconds 10`` paced against a separately started firmware-sim, with the recorder: 7
circles, judged from both processes' records."""

import pytest

from hilservo.verify.soak import soak

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

MIB = 1024  # KiB
SECONDS = 10.0


@pytest.mark.slow
def test_seven_circles_leave_memory_descriptors_frames_and_files_whole(local_bus, tmp_path):
    r = soak(local_bus, tmp_path, SECONDS, sample_s=1.0)
    assert r["drive_exit_code"] == 0 and r["records"]["problems"] == [], (r["stop_reason"], r["records"])
    if not r["completed"]:
        # stopped by what this host's timing did and both records show: the table coasted (the drive applied
        # none of the commands it got in the last hold + 1 cycles: they came after their cycles' end) until
        # the tracking error passed 1 mm; every check below still holds for the cycles that ran
        assert "following error" in r["stop_reason"] and r["coasting_cycles_at_the_end"] >= 4, r["stop_reason"]
    # 3: the host's timing failed the run's (its verdict says so); the checks below hold either way
    failed = r["controller_timing_verdict"] == "failed"
    assert r["controller_exit_code"] == (1 if not r["completed"] else 3 if failed else 0), r["controller_exit_code"]
    assert not r["tracebacks"]
    n = r["cycles"]
    if r["completed"]:
        assert n == r["circles"] * 3744 and n * 0.0004 >= SECONDS  # whole circles of the paper's 3744 cycles
    # every frame is in bus.log: a SYNC and its ENCODER a cycle (a late one too), a DAC_COMMAND per command;
    # a recorder starved past its receive buffer (a loaded host) says how many the kernel dropped
    f, log = r["frames"], r["bus_log"]
    assert log["frames"] == f["total"], log
    assert r["commands_sent"] >= n - r["controller"]["deadline_misses"], r["commands_sent"]
    # and a DRIVE_STATE heartbeat every 100 ms of the drive's time, which is the rig's time or more (10 s spare)
    missing = [n - f["sync"], n - f["encoder"], r["commands_sent"] - f["dac_command"]]
    heartbeats_short = max(0, round((n * 0.0004 - 10) * 10) - f["drive_state"])
    if log["whole"]:
        assert missing == [0, 0, 0] and heartbeats_short == 0, (f, r["commands_sent"])
    else:
        assert min(missing) >= 0 and 0 < sum(missing) + heartbeats_short <= log["kernel_drops"], \
            (f, log, r["commands_sent"])
    # the files are whole: a row a cycle on both sides, numbered without a gap
    assert r["signals_rows"] == n
    assert r["truth"] == {"rows": n, "broken_rows": 0, "numbering_gaps": 0} and r["drive"]["cycles"] == n
    # the counters add up: the drive's cycles and misses are the controller's
    assert r["counters_add_up"] and r["drive"]["deadline_misses"] == r["controller"]["deadline_misses"], r["drive"]
    assert r["drive"]["foreign_frames"] == r["controller"]["foreign_frames"] == 0
    # flat: no process grows (after its first tenth), no descriptor leaks
    for name in ("controller", "drive", "recorder"):
        assert r["memory_kib"][name]["growth"] < 4 * MIB, (name, r["memory_kib"][name],
                                                           [(x["t_s"], x["rows"], x[name][0]) for x in r["samples"]])
        assert r["fds"][name]["growth"] == 0, (name, r["fds"][name])
    # judged from both processes' records: each side's replay gives what it logged over all 7 circles, and
    # every command the drive applied was the controller's; the deterministic twin's last circle tracks as its
    # first (its circles differ by the encoder's quantisation only: 6.74-6.93 um on x over 30)
    assert r["records"]["problems"] == [], r["records"]
    assert r["records"]["controller"]["commands"] == r["commands_sent"]  # every command it sent, replayed
    for a, b in zip(r["twin_e_max_um_first_circle"], r["twin_e_max_um_last_circle"]):
        assert abs(b - a) <= 0.25, (r["twin_e_max_um_first_circle"], r["twin_e_max_um_last_circle"])
    assert (tmp_path / "soak.png").stat().st_size > 10_000


def test_memory_is_judged_only_while_the_loop_runs():
    """A sample taken once the loop ended (the analysis allocates) or before it began is not judged."""
    from hilservo.verify.soak import _cycling, _flat

    rows = [0, 0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 100, 100]
    rss = [4, 300, 300, 300, 300, 300, 300, 300, 300, 300, 300, 300, 4770, 5000]  # the last: analysis
    samples = [{"rows": r, "controller": (m, 9)} for r, m in zip(rows, rss)]
    judged = _cycling(samples)
    assert [s["rows"] for s in judged] == [10, 20, 30, 40, 50, 60, 70, 80, 90]
    assert _flat([s["controller"][0] for s in judged])["growth"] == 0
    samples[6]["controller"] = (300 + 5000, 9)  # a leak while it runs is seen
    assert _flat([s["controller"][0] for s in _cycling(samples)])["growth"] == 5000


def test_the_twins_circles_from_its_passes_are_those_of_its_rows(tmp_path):
    """An hour's soak takes its twin's circles from the direct run's per-pass indexes (a keep policy):
    the same e_M per circle as the twin's rows give."""
    from hilservo.loop.signal_log import INDEX
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct_signals
    from hilservo.verify.soak import _e_max_um, _twin_passes

    traj = repeated(paper_circle(), 6.0)
    _, rows = run_direct_signals(ControllerConfig(), traj=traj)
    n = traj.pass_cycles
    errors = rows[:, [INDEX["e_x_m"], INDEX["e_y_m"]]]
    expected = [_e_max_um(errors[j * n:(j + 1) * n]) for j in range(traj.cycles // n)]
    assert _twin_passes(traj, tmp_path / "twin") == expected and len(expected) == 5


def test_the_trailing_misses_are_counted_a_line_at_a_time(tmp_path):
    from hilservo.verify.soak import _trailing_misses

    path = tmp_path / "truth.csv"
    states = ["ENABLED,1", "ENABLED,0", "ENABLED,1", "ENABLED,0", "ENABLED,0", "FAULT,0"]
    path.write_text("cycle,state,on_time\n" + "".join(f"{i},{s}\n" for i, s in enumerate(states)))
    assert _trailing_misses(path) == 2
