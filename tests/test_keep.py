"""A keep policy: the first seconds, the last ones and every event kept at full rate, the rest of the
rows dropped from the file's disk; the summary, the per-pass indexes and the events of the whole run
taken from every row first (``hilservo.analysis.keep``)."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from hilservo.analysis import summary
from hilservo.analysis.keep import DROP_ROWS, KeepAll, KeepRecent, LogKeeper, parse_keep
from hilservo.analysis.summary import AxisFigures, LogFigures
from hilservo.console.live import RunFolder
from hilservo.loop.signal_log import COLUMNS, INDEX, DroppedSpans, SignalLog, kept_blocks
from hilservo.shared.options import UsageError

PERIOD = 0.0004
N = 60_000
BURST_AT, EXCURSION_AT, PASS = 20_000, 35_000, 3744
POLICY = KeepRecent(last_s=4.0, head_s=2.0, around_s=0.4, excursion_um=50.0, burst=5, burst_window_s=0.1)


def test_the_policy_is_parsed_from_its_option_or_refused_in_one_line():
    assert parse_keep("all") == KeepAll()
    assert parse_keep("recent") == KeepRecent()
    assert parse_keep("last=120,head=10,around=2,excursion=30,burst=3") == \
        KeepRecent(last_s=120.0, head_s=10.0, around_s=2.0, excursion_um=30.0, burst=3)
    for bad in ("last=x", "colour=3", "last=-1", "around=700", "", "burst=0"):
        with pytest.raises(UsageError) as err:
            parse_keep(bad)
        assert "\n" not in str(err.value) and "keep" in str(err.value)


def _rows(n=N):
    """A run's rows: small errors, every count read but for a burst of 8 misses and two lone misses (not a
    burst), and one excursion of 80 um."""
    k = np.arange(n)
    data = np.zeros((n, len(COLUMNS)))
    data[:, INDEX["cycle"]] = k
    data[:, INDEX["t_s"]] = k * PERIOD
    data[:, INDEX["enc_ok"]] = 1.0
    for i, a in enumerate("xy"):
        data[:, INDEX[f"e_{a}_m"]] = 5e-6 * np.sin(k * 2e-3 + i)
        data[:, INDEX[f"u_{a}_v"]] = 2.0 * np.cos(k * 1.7e-3 + i)
        data[:, INDEX[f"yd_{a}_m"]] = np.where(k < n - 700, 0.02 * np.sin(k * 1e-3 + i), 0.0)
    data[:, INDEX["period_error_us"]] = 3.0
    for c in (*range(BURST_AT, BURST_AT + 8), 12_000, 12_400):
        data[c, INDEX["enc_ok"]] = 0.0
        data[c, [INDEX["e_x_m"], INDEX["e_y_m"], INDEX["u_x_v"], INDEX["u_y_v"]]] = np.nan
    data[EXCURSION_AT, INDEX["e_x_m"]] = 80e-6
    return data


def _write_and_keep(tmp_path: Path, rows: np.ndarray, policy=POLICY, step=4096):
    """The rows written as a run writes them, the keeper given them every ``step``, as a direct run does."""
    log = SignalLog(len(rows), tmp_path / "signals.npy")
    keeper = LogKeeper(tmp_path / "signals.npy", policy, PERIOD, PASS)
    for k in range(len(rows)):
        log.upkeep(k)
        log.data[k] = rows[k]
        log.rows_written = k + 1
        if (k + 1) % step == 0:
            keeper.advance(k + 1)
    log.close()
    return log, keeper, keeper.finish(len(rows))


def test_the_kept_rows_are_the_head_the_tail_and_each_event_and_nothing_else(tmp_path):
    rows = _rows()
    log, keeper, report = _write_and_keep(tmp_path, rows)
    around, head, last = 1000, 5000, 10_000
    spans = DroppedSpans(tmp_path / "signals.npy")
    data = log.rows()
    assert spans.end(data) == N
    tail_from = spans.spans[-1][1]
    assert N - last - DROP_ROWS <= tail_from <= N - last
    expected = np.zeros(N, bool)
    expected[:head] = True
    expected[BURST_AT - around:BURST_AT + 7 + around + 1] = True
    expected[EXCURSION_AT - around:EXCURSION_AT + around + 1] = True
    expected[tail_from:] = True
    kept = np.concatenate([b[:, 0] for b in kept_blocks(data, spans)]).astype(int)
    assert np.array_equal(kept, np.flatnonzero(expected))
    loaded = SignalLog.load(tmp_path / "signals.npy")  # every kept row as it was written, NaN for NaN
    assert np.array_equal(loaded, rows[expected], equal_nan=True)
    assert report["rows_kept"] == expected.sum() and report["rows_dropped"] == N - expected.sum()
    assert report["events"] == 2 and report["events_kept_at_full_rate"] == 2
    events = (tmp_path / "events.csv").read_text().splitlines()[1:]
    assert [e.split(",")[:2] + e.split(",")[3:] for e in events] == \
        [[str(BURST_AT), str(BURST_AT + 7), "misses", "1"], [str(EXCURSION_AT), str(EXCURSION_AT), "excursion", "1"]]
    # the dropped rows take no disk: what is left is the rows kept, and at most the two pages each kept span
    # shares with the holes beside it
    on_disk = os.stat(tmp_path / "signals.npy").st_blocks * 512
    assert expected.sum() * 8 * len(COLUMNS) <= on_disk <= expected.sum() * 8 * len(COLUMNS) + 4 * 2 * 4096
    log.to_csv(tmp_path / "signals.csv")
    assert len((tmp_path / "signals.csv").read_text().splitlines()) == expected.sum() + 1


def test_the_whole_runs_figures_and_each_passs_indexes_are_those_of_every_row(tmp_path):
    rows = _rows()
    _, keeper, report = _write_and_keep(tmp_path, rows)
    whole = LogFigures.of(rows)
    assert {a: f.report() for a, f in keeper.figures.axes.items()} == {a: f.report() for a, f in whole.axes.items()}
    assert keeper.figures.last_move == whole.last_move and keeper.figures.cycles == N
    assert {k: q.report() for k, q in keeper.figures.timing.items()} == {k: q.report() for k, q in whole.timing.items()}
    lines = (tmp_path / "passes.csv").read_text().splitlines()
    header, passes = lines[0].split(","), [dict(zip(lines[0].split(","), ln.split(","))) for ln in lines[1:]]
    assert len(passes) == -(-N // PASS) == report["passes"]
    for p in passes:
        a = int(p["first_cycle"])
        part = rows[a:a + PASS]
        ok = part[:, INDEX["enc_ok"]] == 1.0
        x = AxisFigures("x")
        x.add(part, ok)
        assert float(p["e_max_x_um"]) == pytest.approx(x.report()["e_max_um"], abs=1e-3), p
        assert int(p["cycles_without_counts"]) == int((~ok).sum())
    assert "c_u_y" in header
    assert max(float(p["e_max_x_um"]) for p in passes) == pytest.approx(80.0)


def test_a_burst_beyond_the_cap_is_listed_but_not_kept(tmp_path):
    import dataclasses

    _, _, report = _write_and_keep(tmp_path, _rows(), dataclasses.replace(POLICY, max_events=1))
    assert report["events"] == 2 and report["events_kept_at_full_rate"] == 1
    assert (tmp_path / "events.csv").read_text().splitlines()[2].endswith(",0")


def test_the_console_reads_a_kept_run_while_it_is_written(tmp_path):
    rows = _rows()
    log = SignalLog(N, tmp_path / "signals.npy")
    keeper = LogKeeper(tmp_path / "signals.npy", POLICY, PERIOD, PASS)
    run = RunFolder(tmp_path)
    for k in range(N):
        log.upkeep(k)
        log.data[k] = rows[k]
        log.rows_written = k + 1
        if (k + 1) % 4096 == 0:
            keeper.advance(k + 1)
        if (k + 1) % 9000 == 0:
            assert run.rows() == k + 1
            tail = run.since(k + 1 - 2500, k + 1, 10)  # what the page plots: the last second
            assert np.array_equal(tail[:, 0], rows[k + 1 - 2500:k + 1:10, INDEX["t_s"]])
            run.count_pauses(k + 1)
    assert DroppedSpans(tmp_path / "signals.npy").update()  # rows were dropped while the console looked
    keeper.finish(N)


@pytest.mark.figures
def test_a_direct_run_under_a_keep_policy_has_the_summary_of_one_that_keeps_everything(tmp_path):
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct

    traj = repeated(paper_circle(), 14.0)
    every = run_direct(ControllerConfig(), traj=traj, out=tmp_path / "all")
    kept = run_direct(ControllerConfig(), traj=traj, out=tmp_path / "kept",
                      keep=KeepRecent(last_s=3.0, head_s=1.0, around_s=0.5))
    for key in ("axes", "stability", "completed"):
        assert kept[key] == every[key], key
    assert kept["timing"]["cycles"] == every["timing"]["cycles"] == traj.cycles
    assert kept["keep"]["rows_dropped"] > 0 and every["keep"] == {"policy": "all"}
    a, b = SignalLog.load(tmp_path / "all" / "signals.npy"), SignalLog.load(tmp_path / "kept" / "signals.npy")
    det = [i for i, c in enumerate(COLUMNS) if c not in ("period_error_us", "enc_wait_us", "compute_us")]
    assert np.array_equal(a[b[:, 0].astype(int)][:, det], b[:, det], equal_nan=True)
    assert json.loads((tmp_path / "kept" / "summary.json").read_text())["keep"]["policy"] == "recent"
    assert (tmp_path / "kept" / "errors.png").stat().st_size > 0


def test_the_keeper_reads_the_gain_changes_the_controller_writes_beside_the_log(tmp_path):
    """A bus run's keeper, in its own process, finds the changes in the run's folder (``tuning.csv``), each
    written before the row of its cycle: an applied one is an event, kept either side; a refused one is not."""
    from hilservo.loop.live_tuning import EVENTS_FILE, EVENTS_HEADER

    rows, at = _rows(), {27_000: "applied", 30_000: "refused"}
    log = SignalLog(N, tmp_path / "signals.npy")
    keeper = LogKeeper(tmp_path / "signals.npy", POLICY, PERIOD, PASS)
    with open(tmp_path / EVENTS_FILE, "w") as fh:
        fh.write(EVENTS_HEADER)
        for k in range(N):
            if k in at:
                fh.write(f"{k},{k * PERIOD:.6f},450.0,5000.0,{at[k]}\n")
                fh.flush()
            log.upkeep(k)
            log.data[k] = rows[k]
            log.rows_written = k + 1
            if (k + 1) % 4096 == 0:
                keeper.advance(k + 1)
    log.close()
    keeper.finish(N)
    events = [line.split(",") for line in (tmp_path / "events.csv").read_text().splitlines()[1:]]
    assert [(e[0], e[3]) for e in events] == [(str(BURST_AT), "misses"), ("27000", "tuning"),
                                              (str(EXCURSION_AT), "excursion")]
    spans = DroppedSpans(tmp_path / "signals.npy")
    kept = np.concatenate([b[:, 0] for b in kept_blocks(log.rows(), spans)]).astype(int)
    assert set(range(26_000, 28_001)) <= set(kept.tolist()) and 25_999 not in kept and 30_000 not in kept


def test_a_live_gain_change_is_an_event_whose_rows_are_kept_around_it(tmp_path):
    """ARC's K changed mid-run (the console's live tuning; here replayed at its cycle, as a bus run's twin
    replays it): under a keep policy the rows either side of it stay at full rate, and events.csv lists it as
    a tuning event; a refused change is no event."""
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct

    k, around = 15_000, 1250  # 6 s in: after the head, before the tail
    tuning = [{"cycle": k, "k_per_j": 450.0, "gamma_per_j": 5000.0, "status": "applied"},
              {"cycle": 25_000, "k_per_j": 900.0, "gamma_per_j": 5000.0, "status": "applied"}]  # out of bounds
    s = run_direct(ControllerConfig(name="arc"), traj=repeated(paper_circle(), 30.0), out=tmp_path, tuning=tuning,
                   keep=KeepRecent(last_s=3.0, head_s=1.0, around_s=0.5))
    assert [(e["cycle"], e["status"][:7]) for e in s["tuning_events"]] == [(k, "applied"), (25_000, "refused")]
    events = [line.split(",") for line in (tmp_path / "events.csv").read_text().splitlines()[1:]]
    assert [(e[0], e[1], e[3], e[4]) for e in events] == [(str(k), str(k), "tuning", "1")]
    spans = DroppedSpans(tmp_path / "signals.npy")
    data = np.load(tmp_path / "signals.npy", mmap_mode="r")
    kept = np.concatenate([b[:, 0] for b in kept_blocks(data, spans, len(data))]).astype(int)
    assert set(range(k - around, k + around + 1)) <= set(kept.tolist())
    assert k - around - 1 not in kept and k + around + 1 not in kept and 25_000 not in kept


def test_an_earlier_runs_gain_changes_in_the_folder_are_no_events_of_this_one(tmp_path):
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct

    (tmp_path / "tuning.csv").write_text("cycle,t_s,k_per_j,gamma_per_j,status\n15000,6.0,450.0,5000.0,applied\n")
    run_direct(ControllerConfig(), traj=repeated(paper_circle(), 30.0), out=tmp_path,
               keep=KeepRecent(last_s=3.0, head_s=1.0, around_s=0.5))
    assert (tmp_path / "events.csv").read_text().splitlines()[1:] == []
    assert not (tmp_path / "tuning.csv").exists()  # PD takes no changes: it writes none


def test_the_disk_plan_counts_the_kept_rows_only(tmp_path):
    from hilservo.rig import disk

    day = round(86400 / PERIOD)
    with pytest.raises(UsageError):  # a day of every row: 38 GB of signals.npy, 48 GB of signals.csv
        disk.plan(tmp_path, day * 1000, PERIOD, ("signals.npy", "signals.csv"))
    line = disk.plan(tmp_path, day, PERIOD, ("signals.npy", "signals.csv"), KeepRecent(), 3744)
    assert "keeping the first 60 s and the last 600 s" in line and "per hour" in line


@pytest.mark.slow
def test_a_bus_runs_keeper_in_a_process_of_its_own_gives_the_figures_of_every_row(local_bus, tmp_path):
    """Over the bus the keeper is a process beside the loop (``python -m hilservo.analysis.keep``); in
    lockstep the run is direct's bit for bit, so its figures must be direct's, its kept rows too."""
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import RunOptions, demo, run_direct
    from hilservo.shared.pacing import Pacing

    traj = repeated(paper_circle(), 12.0)
    every = run_direct(ControllerConfig(), traj=traj, out=tmp_path / "direct")
    policy = KeepRecent(last_s=3.0, head_s=1.0, around_s=0.5, segment_s=0.25)
    s = demo(local_bus, ControllerConfig(), tmp_path / "bus", Pacing.LOCKSTEP, traj, RunOptions(keep=policy))
    assert s["completed"] and s["axes"] == every["axes"] and s["stability"] == every["stability"]
    assert s["keep"]["rows_dropped"] > 0 and s["keep"]["rows"] == traj.cycles
    assert s["twin"]["axes"]["x"] == {k: every["axes"]["x"][k] for k in ("e_max_um", "l2_e_um")}  # kept too
    a, b = SignalLog.load(tmp_path / "direct" / "signals.npy"), SignalLog.load(tmp_path / "bus" / "signals.npy")
    for name in ("x_count", "y_count", "u_x_v", "u_y_v"):
        assert np.array_equal(a[b[:, 0].astype(int), INDEX[name]], b[:, INDEX[name]], equal_nan=True), name
    passes = (tmp_path / "bus" / "passes.csv").read_text().splitlines()
    assert len(passes) - 1 == -(-traj.cycles // traj.pass_cycles)
    assert not (tmp_path / "bus" / ".keeper.pickle").exists()
    # the bus log kept by the same policy, in segments of bus time: a SYNC a cycle, so its SYNCs are the
    # run's cycles, and the export reads the segments kept as one log
    from hilservo.analysis.run_logs import convert_logs
    from hilservo.bus.kept_log import read_manifest

    rows = read_manifest(tmp_path / "bus")
    kept = s["bus_log"]["kept"]
    assert rows[0]["kept"] == "head" and rows[-1]["kept"] == "last" and int(rows[-1]["end_cycle"]) == traj.cycles
    assert s["bus_log"]["whole"] == (kept["dropped_segments"] == 0) and not s["bus_log"]["kernel_drops"]
    assert sum(int(r["rows"]) for r in rows) == s["bus_log"]["frames"]
    assert convert_logs(tmp_path / "bus" / "bus.log", (tmp_path / "bus.asc",)) == {
        str(tmp_path / "bus.asc"): kept["frames_on_disk"]}
    # and the drive's truth.csv, in segments of plant time: its figures are the drive's of every row
    from hilservo.shared import segments

    truth = segments.read_manifest(tmp_path / "bus" / "truth.csv")
    figures = json.loads((tmp_path / "bus" / "truth.figures.json").read_text())
    assert truth[0]["kept"] == "head" and {"dropped", "last"} <= {r["kept"] for r in truth}
    assert figures["rows"] == sum(int(r["rows"]) for r in truth) == traj.cycles and figures["misses"] == 0
    assert s["timing"]["rtt_us"] == figures["rtt_us"] and s["timing"]["deadline_misses"] == 0
    assert segments.read_judged(tmp_path / "bus") == traj.cycles  # the keeper judged every cycle by the end


def _keeper_of_this_process() -> int | None:
    for entry in Path("/proc").iterdir():
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid() and b"hilservo.analysis.keep" in argv:
            return int(entry.name)
    return None


def test_the_figures_of_a_log_with_dropped_rows_are_those_of_the_rows_on_disk():
    """Where the keeper died before it gave its figures of every row, the summary takes them from the rows
    on disk: a punched span (zeros, its ``cycle`` not its index) is skipped, not read as rows of zeros."""
    rows = _rows()
    punched = rows.copy()
    punched[10_000:30_000] = 0.0  # both the burst and nothing else of the run's events
    punched[50_001:50_002] = 0.0
    kept = np.concatenate([rows[:10_000], rows[30_000:50_001], rows[50_002:]])
    kept[:, INDEX["cycle"]] = np.arange(len(kept))
    got, expected = LogFigures.of(punched, written_only=True), LogFigures.of(kept)
    assert {a: f.report() for a, f in got.axes.items()} == {a: f.report() for a, f in expected.axes.items()}
    assert got.with_encoder == expected.with_encoder and got.cycles == N
    assert got.last_move == expected.last_move + 20_001
    assert {n: q.report() for n, q in got.timing.items()} == {n: q.report() for n, q in expected.timing.items()}


def test_a_bus_run_whose_keeper_dies_still_writes_its_summary_and_says_so(local_bus, tmp_path):
    """The keeper SIGKILLed once the loop runs: the run goes on to its end, keeps every row, and writes its
    summary: the keeper's failure in it and first on screen, and the exit status 1; its figures are those
    of the rows on disk, here every row, so in lockstep direct's."""
    import signal
    import time
    from concurrent.futures import ThreadPoolExecutor

    from hilservo.analysis.timing import exit_code
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import RunOptions, demo, run_direct
    from hilservo.shared.pacing import Pacing

    traj = repeated(paper_circle(), 3.0)
    every = run_direct(ControllerConfig(), traj=traj, out=tmp_path / "direct")
    out = tmp_path / "bus"
    policy = KeepRecent(last_s=1.0, head_s=0.5, around_s=0.25)
    with ThreadPoolExecutor(1) as pool:
        run = pool.submit(demo, local_bus, ControllerConfig(), out, Pacing.LOCKSTEP, traj, RunOptions(keep=policy))
        killed, folder = None, RunFolder(out)
        while not run.done() and killed is None:
            time.sleep(0.01)
            if folder.rows() > 100 and (pid := _keeper_of_this_process()):  # the loop runs: the keeper is up
                os.kill(pid, signal.SIGKILL)
                killed = pid
        s = run.result()
    assert killed is not None and s["completed"], s.get("stop_reason")
    assert s["keep"]["failed"].startswith("log keeper exited with code -9"), s["keep"]
    assert exit_code(s) == 1 and summary.format_summary(s).splitlines()[0].startswith("KEEP FAILED: log keeper")
    assert json.loads((out / "summary.json").read_text())["keep"] == s["keep"]
    assert len(SignalLog.load(out / "signals.npy")) == traj.cycles
    assert s["axes"] == every["axes"] and s["stability"] == every["stability"]


def test_the_records_judge_refuses_a_run_that_kept_only_some_rows(tmp_path):
    from hilservo.verify import records

    _write_and_keep(tmp_path, _rows())
    with pytest.raises(ValueError, match="keep policy"):
        records.judge_demo(tmp_path, None, None)  # type: ignore[arg-type]


def test_the_mdf4_export_of_a_kept_run_holds_the_rows_kept_on_their_times(tmp_path):
    """asammdf reads the export back: a channel's samples are the kept rows', at their plant times."""
    from asammdf import MDF

    from hilservo.analysis.mdf_export import export_mf4
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct

    run = tmp_path / "run"
    run_direct(ControllerConfig(), traj=repeated(paper_circle(), 12.0), out=run,
               keep=KeepRecent(last_s=3.0, head_s=1.0, around_s=0.5))
    kept = SignalLog.load(run / "signals.npy")
    export_mf4(run, tmp_path / "run.mf4")
    with MDF(str(tmp_path / "run.mf4")) as mdf:
        error = mdf.get("x_error")
    assert len(error.samples) == len(kept) < 12.0 / PERIOD
    assert np.array_equal(error.timestamps, kept[:, INDEX["t_s"]])
    assert np.array_equal(error.samples, kept[:, INDEX["e_x_m"]], equal_nan=True)


def test_stability_says_when_the_motions_end_was_dropped():
    """A path that rests longer than the kept tail after its last move: its end reads as a dropped row's
    zeros, and the verdict says it could not judge the envelope there rather than judge zeros."""
    rows = _rows()
    figures = LogFigures.of(rows)
    rows[figures.last_move + 1] = 0.0  # as a punched row reads
    v = summary.stability({a: f.report() for a, f in figures.axes.items()}, rows, True, figures=figures)
    assert v["verdict"] == "stable" and "not kept" in v["reason"], v


def test_rows_dropped_a_span_at_a_time_leave_no_page_behind(tmp_path, monkeypatch):
    """Many spans, each going on from the one before: the page two spans share is freed too."""
    import hilservo.analysis.keep as keep

    monkeypatch.setattr(keep, "DROP_ROWS", 600)
    _, keeper, report = _write_and_keep(tmp_path, _rows(), step=700)
    assert len(DroppedSpans(tmp_path / "signals.npy").update()) > 40
    on_disk = os.stat(tmp_path / "signals.npy").st_blocks * 512
    assert on_disk <= report["rows_kept"] * 8 * len(COLUMNS) + 4 * 2 * 4096, (on_disk, report)
