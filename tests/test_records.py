"""The judge of a run from both processes' records (``hilservo.verify.records``): a clean lockstep run passes
exactly, and each kind of defect in either record fails it with its own problem."""

import random
import shutil

import numpy as np
import pytest

from hilservo.loop.signal_log import INDEX
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import demo
from hilservo.shared.pacing import Pacing
from hilservo.shared.transport import LOCAL_GROUP, BusSpec
from hilservo.verify import records


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    from conftest import worker_ports  # a port of this pytest-xdist worker's own

    ports = worker_ports()
    spec = BusSpec("hilservo_udp", LOCAL_GROUP, {"port": random.randint(ports.start, ports.stop - 1)}, "test")
    out = tmp_path_factory.mktemp("lockstep")
    s = demo(spec, ControllerConfig(), out, Pacing.LOCKSTEP)
    assert s["completed"]
    return out


def tampered(run, tmp_path, signals=None, truth=None):
    out = tmp_path / "tampered"
    shutil.copytree(run, out)
    if signals is not None:
        data = np.load(out / "signals.npy")
        signals(data)
        np.save(out / "signals.npy", data)
    if truth is not None:
        lines = (out / "truth.csv").read_text().splitlines(keepends=True)
        truth(lines)
        (out / "truth.csv").write_text("".join(lines))
    return records.judge_demo(out, ControllerConfig(), Pacing.LOCKSTEP)


def test_a_clean_lockstep_run_replays_exactly_on_both_sides(lockstep_run):
    judged = records.judge_demo(lockstep_run, ControllerConfig(), Pacing.LOCKSTEP)
    assert judged, judged.problems
    f = judged.figures
    assert f["controller"]["differ"] == 0 and f["controller"]["commands"] == f["cycles"] == 3744
    assert f["drive"]["worst_count_offset"] == 0 and f["counts_differ"] == 0
    assert f["twin"] == {"first_deviation": None, "first_event": None, "held": 0, "without_counts": 0}


def test_a_logged_command_the_law_would_not_give_fails(lockstep_run, tmp_path):
    def edit(data):
        data[1000, INDEX["u_x_v"]] += 0.01

    judged = tampered(lockstep_run, tmp_path, signals=edit)
    assert any("the law on the logged counts" in p and "first at cycle 1000" in p for p in judged.problems)
    assert any("outside the rules" in p for p in judged.problems)  # the drive applied another command


def test_counts_the_drive_did_not_latch_fail(lockstep_run, tmp_path):
    def edit(lines):  # the drive's record of cycle 2000 (line 0 is the header)
        cells = lines[2001].split(",")
        cells[5] = str(int(cells[5]) + 3)
        lines[2001] = ",".join(cells)

    judged = tampered(lockstep_run, tmp_path, truth=edit)
    assert any("did not latch" in p for p in judged.problems), judged.problems
    assert any("counts off its logged counts" in p for p in judged.problems), judged.problems


def test_a_command_applied_late_or_not_at_all_without_a_miss_fails(lockstep_run, tmp_path):
    def edit(lines):  # the drive says it held cycle 1500's command: then its table is not where it logged
        cells = lines[1501].split(",")
        cells[11] = "0"
        lines[1501] = ",".join(cells)

    judged = tampered(lockstep_run, tmp_path, truth=edit)
    assert any("counts off its logged counts" in p or "outside the rules" in p for p in judged.problems)


def test_the_misses_a_twin_needs_are_read_from_both_records(lockstep_run, tmp_path):
    """``run_misses``: a cycle the controller logged without counts is ``lost``; one the drive says it held
    (a command that came after its cycle's end) is ``held``; a clean run has neither."""
    assert records.run_misses(lockstep_run, lockstep_run / "truth.csv") == ([], [])
    out = tmp_path / "edited"
    shutil.copytree(lockstep_run, out)
    data = np.load(out / "signals.npy")
    data[700, INDEX["enc_ok"]] = 0.0
    np.save(out / "signals.npy", data)
    lines = (out / "truth.csv").read_text().splitlines(keepends=True)
    for row in (701, 1501):  # cycle 700 sent no command (no counts), cycle 1500's came late
        cells = lines[row].split(",")
        cells[11] = "0"
        lines[row] = ",".join(cells)
    (out / "truth.csv").write_text("".join(lines))
    assert records.run_misses(out, out / "truth.csv") == ([700], [1500])


def test_the_drives_model_is_replayed_without_a_watchdog_its_record_does_not_show(tmp_path):
    """A stall of the drive's own CPU: it serves 60 SYNCs late, the controller had no counts for them and sent
    no command, and the drive's watchdog does not hold that against the controller (``served_late``), nor
    does its record show a fault. The replay, which cannot tell a late-served SYNC from the truth file,
    follows the record's state: the model's counts are the logged ones, not a faulted table's coasting."""
    from firmware_sim.drive import Drive
    from firmware_sim.scenario import default_scenario
    from firmware_sim.truth import TruthWriter
    from hilservo.analysis.summary import read_truth
    from hilservo.shared.codes import CMD_ENABLE
    from hilservo.shared.protocol import default_protocol

    sc = default_scenario()
    stall = range(1000, 1060)
    assert len(stall) > sc.watchdog_periods
    writer = TruthWriter(tmp_path / "truth.csv", default_protocol().state_name)
    drive = Drive(sc, row_sink=writer.row)
    drive.on_command(CMD_ENABLE, 0.0)
    n = 2000
    signals = np.full((n, len(INDEX)), np.nan)
    for k in range(n):
        t = k * sc.period_s
        drive.on_sync(k % 256, t, served_late=k in stall)
        if k not in stall:
            u = (2.0 * np.sin(k / 300), 1.5 * np.cos(k / 200))
            signals[k, records.U] = u
            drive.on_dac(k % 256, u[0], u[1], t + sc.lockstep_command_delay_s, sc.lockstep_command_delay_s)
    drive.finish(n * sc.period_s)
    writer.close()
    truth = read_truth(tmp_path / "truth.csv", session=1)
    rows = np.flatnonzero(truth["state"] == "ENABLED")
    assert len(rows) == n  # the drive itself stayed enabled through the stall
    r = records.replay_drive(signals, truth, rows, np.arange(n), sc, Pacing.LOCKSTEP)
    assert r["worst_count_offset"] == 0 and r["first_row_off"] is None and r["model_left_enabled_at"] is None, r


def test_a_paced_drive_on_its_record_is_replayed_bit_for_bit(tmp_path):
    """Paced, the drive's instants are the grid k * period and each command's round trip in whole
    nanoseconds, and truth.csv records exactly those: the model on the record meets the drive's every instant,
    so its positions (not only its counts) are the drive's, float for float; a round trip a nanosecond off is
    seen in them."""
    from firmware_sim.clocks import slot_time
    from firmware_sim.drive import Drive
    from firmware_sim.scenario import default_scenario
    from firmware_sim.truth import TruthWriter, delay_in_ns, recorded_delay
    from hilservo.analysis.summary import read_truth
    from hilservo.shared.codes import CMD_ENABLE
    from hilservo.shared.protocol import default_protocol

    sc = default_scenario()
    rng = np.random.default_rng(28)
    writer = TruthWriter(tmp_path / "truth.csv", default_protocol().state_name)
    at_the_drive: list[float] = []
    drive = Drive(sc, row_sink=lambda *row: (at_the_drive.append(row[3]), writer.row(*row)))
    drive.on_command(CMD_ENABLE, 0.0)
    n, t = 3000, 0.0
    signals = np.full((n, len(INDEX)), np.nan)
    for k in range(n):
        t = slot_time(t, 1, sc.period_s) if k else 0.0  # as the paced clock sums no periods
        assert t == k * sc.period_s
        drive.on_sync(k % 256, t)
        u = (2.0 * np.sin(k / 300) + rng.normal(0, 0.3), 1.5 * np.cos(k / 200))
        signals[k, records.U] = u
        rtt = delay_in_ns(rng.uniform(80e-6, 390e-6))
        assert recorded_delay(float(f"{rtt * 1e6:.3f}")) == rtt  # the writer's format keeps it whole
        drive.on_dac(k % 256, u[0], u[1], t + rtt, rtt)
    drive.finish(n * sc.period_s)
    writer.close()
    truth = read_truth(tmp_path / "truth.csv", session=1)
    rows = np.arange(n)
    assert records.replay_drive(signals, truth, rows, rows, sc, Pacing.PACED)["worst_count_offset"] == 0
    positions = []
    for shift in (0.0, 1e-9):
        model = Drive(sc, row_sink=lambda *row: positions.append(row[3]))
        model.on_command(CMD_ENABLE, 0.0)
        for k, delay in records.command_delays(truth, rows, rows).items():
            tk = slot_time(truth["t_s"][k], 0, sc.period_s)
            model.on_sync(k % 256, tk)
            delay += shift if k == 1500 else 0.0
            model.on_dac(k % 256, *signals[k, records.U], tk + delay, delay)
        model.finish(n * sc.period_s)
    exact, shifted = positions[:n], positions[n:]
    assert exact == at_the_drive[:n]
    assert shifted != at_the_drive[:n]  # a nanosecond moves the table: exact is exact


def test_each_drive_row_finds_its_cycle_across_a_skip_past_half_the_counter():
    """Strict real time, a 54 ms pause: the controller logged 136 skipped slots, and the drive's next row is
    the SYNC of the slot after them. Searching half the counter's range on found nothing, and every row after
    it went unmatched; the table's time since the previous row says how far on to look."""
    from hilservo.verify.faults import controller_cycles

    T = 0.0004
    slots = np.arange(400)
    signals = np.full((len(slots), len(INDEX)), np.nan)
    signals[:, INDEX["cycle"]] = slots
    sent = np.r_[0:100, 236:400]  # the cycles that sent their SYNC (100-235 skipped)
    truth = {"sync_counter": sent % 256, "t_s": sent * T}
    rows = np.arange(len(sent))
    assert list(controller_cycles(signals, truth, rows, period_s=T)) == list(sent)
    assert list(controller_cycles(signals, truth, rows, period_s=1.0))[100] == -1  # the old reach: lost


def test_each_drive_row_finds_its_cycle_when_the_pause_ends_with_a_late_sync_then_the_jump():
    """The controller paused 82 ms just before its SYNC of cycle 100: on resuming it sends that SYNC, 82 ms
    late, then skips 206 slots. The drive's rows: 99, 100 (82 ms after 99), 307 (0.4 ms after 100). The
    time since the row before says one slot; the time since 99 says 207 (a CI run judged all of its 5307
    later commands "not the controller's" by the first)."""
    from hilservo.verify.faults import controller_cycles

    T = 0.0004
    signals = np.full((500, len(INDEX)), np.nan)
    signals[:, INDEX["cycle"]] = np.arange(500)
    sent = np.r_[0:101, 307:500]
    t = sent * T
    t[100] = 99 * T + 0.082  # 100 goes out late
    t[101:] = t[100] + (sent[101:] - 306) * T  # and 307 on the slot after it
    truth = {"sync_counter": sent % 256, "t_s": t}
    assert list(controller_cycles(signals, truth, np.arange(len(sent)), period_s=T)) == list(sent)
