"""The drive's truth.csv under a keep policy (``firmware_sim.truth``, ``hilservo.shared.segments``): segments
of plant time, each a CSV whole; the head, the last seconds, the events' and the drive's own state
changes' segments stay; the whole run's figures come from every row, before any is dropped."""

import json
import subprocess
import sys

import numpy as np

from firmware_sim.truth import FIGURES_FILE, TruthKeep, TruthWriter
from hilservo.analysis.summary import read_truth, truth_figures
from hilservo.shared import segments
from hilservo.shared.codes import ENABLED, FAULT
from hilservo.shared.protocol import default_protocol
from hilservo.shared.segments import JUDGED_FILE

PERIOD = 0.001


def _write(path, keep, n=10_000, fault_at=7_600):
    """``n`` rows of a 1 ms drive: ENABLED, every 97th late, round trips 100 + k % 50 us; FAULT from
    ``fault_at`` on (a change of state is the drive's own event)."""
    writer = TruthWriter(path, default_protocol().state_name, keep=keep)
    for k in range(n):
        state = FAULT if k >= fault_at else ENABLED
        writer.row(k, 1, k * PERIOD, 1e-6 * k, 0.0, k, 0, 0.5, 0.0, state, 100.0 + k % 50, int(k % 97 != 0),
                   k & 0xFF, k * PERIOD)
        if k % 500 == 0:
            writer.write_deferred()
            writer._drain()  # as the writer thread does every 100 ms
    writer.close()


def test_the_kept_truth_is_whole_where_it_stays_and_its_figures_are_every_rows(tmp_path):
    keep = TruthKeep(head_s=1.0, last_s=2.0, around_s=0.1, segment_s=0.5, period_s=PERIOD)
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "events.csv").write_text("first_cycle,last_cycle,t_s,kinds,kept\n5000,5010,5.0,burst,1\n")
    (tmp_path / "kept" / JUDGED_FILE).write_text("1000000\n")  # the keeper has judged every cycle
    _write(tmp_path / "kept" / "truth.csv", keep)
    _write(tmp_path / "truth.csv", None)  # the same rows, every one kept
    rows = segments.read_manifest(tmp_path / "kept" / "truth.csv")
    kinds = [r["kept"] for r in rows]
    assert [int(r["index"]) for r in rows] == list(range(20)) and all(int(r["rows"]) == 500 for r in rows)
    assert kinds[:2] == ["head"] * 2 and kinds[9:11] == ["event"] * 2  # the controller's event at 5000-5010
    assert kinds[14:] == ["dropped", "event"] + ["last"] * 4  # the drive's FAULT at 7600 (around: 100 rows)
    assert set(kinds[2:9] + kinds[11:15]) == {"dropped"}
    whole, kept = read_truth(tmp_path / "truth.csv"), read_truth(tmp_path / "kept" / "truth.csv")
    spans = [np.arange(int(r["first_cycle"]), int(r["end_cycle"])) for r in rows if r["kept"] != "dropped"]
    assert np.array_equal(kept["cycle"], np.concatenate(spans))
    for name in ("t_s", "x_pos_m", "rtt_us", "on_time"):
        assert np.array_equal(kept[name], whole[name][kept["cycle"].astype(int)]), name
    figures = json.loads((tmp_path / "kept" / FIGURES_FILE).read_text())
    assert figures["rows"] == 10_000 and figures["dropped_segments"] == 11 and figures["rows_dropped"] == 5500
    assert truth_figures(tmp_path / "kept" / "truth.csv") == truth_figures(tmp_path / "truth.csv")
    assert figures["misses"] == sum(1 for k in range(7600) if k % 97 == 0)


def test_a_drive_killed_before_its_figures_leaves_the_figures_of_its_rows_on_disk(tmp_path):
    keep = TruthKeep(head_s=0.5, last_s=1.0, around_s=0.0, segment_s=0.5, period_s=PERIOD)
    (tmp_path / JUDGED_FILE).write_text("1000000\n")
    _write(tmp_path / "truth.csv", keep, n=4000, fault_at=10**9)
    (tmp_path / FIGURES_FILE).unlink()
    misses, rtt = truth_figures(tmp_path / "truth.csv")
    on_disk = read_truth(tmp_path / "truth.csv")
    assert misses == int(np.sum(on_disk["on_time"] == 0)) and rtt["max"] == max(on_disk["rtt_us"])
    assert len(on_disk["cycle"]) < 4000


def test_firmware_sim_takes_the_runs_keep_policy_and_refuses_a_bad_one_in_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "firmware_sim", "--truth", str(tmp_path / "t.csv"),
                          "--truth-keep", "[1]", "--duration-s", "1"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "--truth-keep" in res.stderr
    assert TruthKeep.of_description({"policy": "all"}, PERIOD) is None
    keep = TruthKeep.of_description({"policy": "recent", "head_s": 1, "last_s": 2, "around_s": 0.5}, PERIOD)
    assert keep == TruthKeep(1.0, 2.0, 0.5, 10.0, PERIOD)


def test_a_run_into_a_folder_with_an_earlier_kept_run_reads_none_of_its_segments(tmp_path):
    """An earlier run's segments and figures in the same folder are removed when the next run's writer
    starts, kept or not: else its rows would read as the new run's."""
    (tmp_path / JUDGED_FILE).write_text("1000000\n")
    _write(tmp_path / "truth.csv", TruthKeep(head_s=0.5, last_s=1.0, around_s=0.0, segment_s=0.5, period_s=PERIOD),
           n=4000, fault_at=10**9)
    assert len(segments.files(tmp_path / "truth.csv")) > 2
    _write(tmp_path / "truth.csv", None, n=300, fault_at=10**9)
    assert segments.files(tmp_path / "truth.csv") == [tmp_path / "truth.csv"]
    assert not (tmp_path / FIGURES_FILE).exists() and len(read_truth(tmp_path / "truth.csv")["cycle"]) == 300
