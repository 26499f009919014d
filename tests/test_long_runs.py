"""A run of any length in bounded memory: the path, the laws' references and the signal log are held a
chunk at a time, and the summary is built in one pass over the log's blocks; each exactly as the whole
arrays gave it."""

import math
from pathlib import Path

import numpy as np
import pytest

from hilservo.analysis import summary
from hilservo.analysis.indexes import indexes
from hilservo.controllers.window import Window
from hilservo.loop.signal_log import CHUNK_ROWS, COLUMNS, INDEX, WINDOW_ROWS, SignalLog, blocks, written_rows
from hilservo.motion.trajectory import circle, repeated


def test_a_repeated_path_is_the_tiled_one_sample_for_sample():
    tr = circle()
    r = repeated(tr, 5.0)
    n = tr.cycles
    pos, vel, t = np.tile(tr.pos, 4), np.tile(tr.vel, 4), np.arange(4 * n) * tr.period_s
    assert r.cycles == 4 * n and r.pos.base is not None  # held as one repetition
    assert np.array_equal(np.asarray(r.pos), pos) and np.array_equal(np.asarray(r.vel), vel)
    assert np.array_equal(np.asarray(r.t), t)
    for a, b in ((0, 10), (n - 3, n + 5), (2 * n - 1, 3 * n + 2), (4 * n - 7, 4 * n)):
        assert np.array_equal(r.pos[1][a:b], pos[1][a:b]) and np.array_equal(r.pos[:, a:b], pos[:, a:b])
        assert np.array_equal(r.t[a:b], t[a:b])
    assert r.pos[0][n + 7] == pos[0][n + 7] and r.vel[1][-1] == vel[1][-1] and r.t[-1] == t[-1]
    with pytest.raises(IndexError):
        r.pos[0][4 * n]


def test_a_window_reads_in_order_writes_ahead_and_keeps_a_chunk_behind():
    produced = []

    def produce(a, b):
        produced.append((a, b))
        return np.arange(a, b, dtype=float)

    w = Window(produce, 100, chunk=10)
    assert [w[k] for k in range(35)] == list(range(35))
    assert produced == [(0, 10), (10, 20), (20, 30), (30, 40)]  # contiguous, in order, a chunk at a time
    w[57] = -1.0  # a controlled stop writes ahead: the window extends, nothing before it is dropped
    assert w[34] == 34 and w[57] == -1.0 and w[56] == 56
    assert w[90] == 90
    with pytest.raises(IndexError):
        w[70]  # more than a chunk behind the latest read: gone
    with pytest.raises(IndexError):
        w[100]
    assert len(w) == 100 and w.end - w.base <= 2 * 10 + 1


@pytest.mark.parametrize("chunk", [1, 7, 4096])
def test_the_streamed_zpetc_reference_is_apply_bit_for_bit(chunk):
    from hilservo.controllers.zpetc import design_for_pd

    z = design_for_pd(0.6, 0.2, 0.6 * 200**2, 2 * 0.6 * 200 - 0.2, 0.0004, "backward")
    for column in (repeated(circle(), 3.0).pos[1], np.asarray(circle().pos[0])):
        w = Window(z.stream(column), len(column), chunk)
        assert np.array_equal([w[k] for k in range(len(column))], z.apply(np.asarray(column)))


def test_quantiles_a_block_at_a_time_are_numpys_at_the_reported_resolution():
    rng = np.random.default_rng(7)
    v = np.concatenate([rng.gamma(2.0, 5.0, 100_000), [np.nan, np.inf, 40_000.123]])
    q = summary.Quantiles()
    for part in np.array_split(v, 13):
        q.add(part)
    finite = v[np.isfinite(v)]
    expected = np.percentile(np.round(finite, 2), [50, 99])
    assert q.report() == {"p50": round(float(expected[0]), 2), "p99": round(float(expected[1]), 2),
                          "max": 40000.12}
    assert q.keys.size <= 4_000_100  # bounded by the distinct values at 0.01, not by the count
    assert summary.percentiles([]) == {"p50": None, "p99": None, "max": None}


def _log(n, seed=3):
    rng = np.random.default_rng(seed)
    data = np.full((n, len(COLUMNS)), np.nan)
    data[:, INDEX["cycle"]] = np.arange(n)
    data[:, INDEX["t_s"]] = np.arange(n) * 0.0004
    data[:, INDEX["enc_ok"]] = (rng.random(n) > 0.02).astype(float)
    for a in "xy":
        data[:, INDEX[f"e_{a}_m"]] = rng.normal(0, 5e-6, n)
        u = rng.normal(0, 2.0, n)
        u[rng.random(n) < 0.03] = np.nan  # cycles without a command, across block boundaries too
        data[:, INDEX[f"u_{a}_v"]] = u
        data[:, INDEX[f"yd_{a}_m"]] = np.where(np.arange(n) < n - 500, np.sin(np.arange(n) * 1e-3), 0.0)
    data[:3, INDEX["u_x_v"]] = np.nan  # no command yet: held at 0
    return data


def _old_indexes(data):
    ok = data[:, INDEX["enc_ok"]] == 1.0
    out = {}
    for axis in "xy":
        u = data[:, INDEX[f"u_{axis}_v"]].copy()
        for i in range(u.size):
            if not math.isfinite(u[i]):
                u[i] = u[i - 1] if i else 0.0
        out[axis] = indexes(data[ok, INDEX[f"e_{axis}_m"]], u)
    return out


def test_the_indexes_from_blocks_are_those_of_the_whole_log(monkeypatch):
    import hilservo.analysis.summary as s

    data = _log(50_000)
    monkeypatch.setattr(s, "blocks", lambda d: blocks(d, rows=997))  # many block boundaries
    got, old = s.axis_indexes(data), _old_indexes(data)
    for axis in "xy":
        for key, value in old[axis].items():
            assert got[axis][key] == pytest.approx(value, rel=1e-9, abs=1e-4), (axis, key)
    figures = s.LogFigures.of(data)
    assert figures.last_move == 50_000 - 500 - 1 and figures.cycles == 50_000
    assert figures.with_encoder == int(np.sum(data[:, INDEX["enc_ok"]] == 1.0))


def test_stability_with_no_count_near_the_motions_end_judges_only_what_came():
    """A run whose counts stopped more than MOTION_SPAN_S before its motion ended (a drive that went
    silent, or the twin of such a run): nothing is left there to judge, and the verdict says so (CI: an
    IndexError in a strict demo's records judge)."""
    data = _log(20_000)
    data[12_000:, INDEX["enc_ok"]] = 0.0
    v = summary.stability(summary.axis_indexes(data), data, True)
    assert v["verdict"] == "stable" and v["growth_per_s"] == 0.0, v


def _rss_of(path: Path) -> int:
    """The resident bytes of this process's mappings of ``path`` (``/proc/self/smaps``)."""
    total, inside = 0, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        fields = line.split()
        if fields and "-" in fields[0] and len(fields) >= 5:  # a mapping's header line
            inside = len(fields) >= 6 and fields[5] == str(path)
        elif inside and fields[0] == "Rss:":
            total += int(fields[1]) * 1024
    return total


def _write_log(path, n, every=512):
    """Write ``n`` rows as the cycle loop does (``upkeep`` before each); the largest resident size seen."""
    log = SignalLog(n, path)
    worst = 0
    for k in range(n):
        log.upkeep(k)
        log.data[k] = (k,) * len(COLUMNS)
        worst = max(worst, _rss_of(path)) if k % every == 0 else worst
    log.rows_written = n
    return log, worst


WINDOW_BYTES = WINDOW_ROWS * len(COLUMNS) * 8


def test_the_signal_log_maps_one_window_of_a_long_run_and_reads_back_whole(tmp_path):
    n = 40 * WINDOW_ROWS + 123
    path = tmp_path / "signals.npy"
    log = SignalLog(n, path)
    assert written_rows(np.load(path, mmap_mode="r")) == 0  # a reader sees no row of cycle 0 in a new file
    del log
    log, worst = _write_log(path, n)
    assert worst <= 2 * WINDOW_BYTES + 8192, worst  # this window and the next, not the 40 written
    assert written_rows(np.load(path, mmap_mode="r")) == n
    log.close()
    back = SignalLog.load(path)
    assert back.shape == (n, len(COLUMNS)) and np.array_equal(back[:, 0], np.arange(n))
    rows = log.rows()
    for _ in blocks(rows):  # a pass hands its pages back
        pass
    assert _rss_of(path) <= CHUNK_ROWS * len(COLUMNS) * 8 + 8192


def test_under_mlockall_the_log_maps_one_window_and_a_pass_hands_its_pages_back(tmp_path):
    """Real time locks and faults in every page mapped (mlockall): the whole file mapped once was the
    whole run in memory, and a locked page cannot be dropped (madvise failed with EINVAL in the first
    paced run past 13 s). One window is mapped; a pass after the run unlocks its pages first."""
    import subprocess
    import sys

    script = f"""
import ctypes, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
libc = ctypes.CDLL(None, use_errno=True)
if libc.mlockall(3) != 0:
    print("no mlockall", "-"); raise SystemExit(0)
from test_long_runs import _write_log, _rss_of
from hilservo.loop.signal_log import blocks, WINDOW_ROWS
from pathlib import Path
path = Path({str(tmp_path / "signals.npy")!r})
log, worst = _write_log(path, 30 * WINDOW_ROWS)
for block in blocks(log.rows()):
    pass
print(worst, _rss_of(path))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    worst, after = out.stdout.split()
    if worst != "no":
        assert int(worst) <= 2 * WINDOW_BYTES + 8192 and int(after) <= CHUNK_ROWS * len(COLUMNS) * 8 + 8192, out.stdout


def test_a_log_left_mid_run_reads_back_its_written_rows_only(tmp_path):
    """A killed run: rows ahead in the window being written say "not written" (cycle -1), and the file
    beyond it is a hole of zeros, which no reader takes for rows of cycle 0."""
    path = tmp_path / "signals.npy"
    log = SignalLog(5 * WINDOW_ROWS, path)
    w = WINDOW_ROWS + WINDOW_ROWS // 2
    for k in range(w):
        log.upkeep(k)
        log.data[k] = (k,) * len(COLUMNS)
    log.flush()
    raw = np.load(path, mmap_mode="r")
    assert raw[w, 0] == -1 and raw[2 * WINDOW_ROWS + 5, 0] == 0  # ahead: unwritten; beyond: the hole
    assert written_rows(raw) == w and len(SignalLog.load(path)) == w


def test_a_run_says_what_it_writes_and_one_the_disk_cannot_hold_is_refused(tmp_path, monkeypatch):
    import collections

    from hilservo.rig import disk
    from hilservo.shared.options import UsageError

    day = int(86400 / 0.0004)
    line = disk.plan(tmp_path / "new" / "run", 3744, 0.0004, ("signals.npy", "signals.csv"))
    assert line.startswith("it writes about 1.49 MB (3.58 GB per hour: signals.npy, signals.csv;")
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(disk.shutil, "disk_usage", lambda path: usage(100e9, 23e9, 77e9))
    with pytest.raises(UsageError) as refused:
        disk.plan(tmp_path, day, 0.0004, ("signals.npy", "signals.csv", "truth.csv", "bus.log"))
    assert str(refused.value) == (f"{tmp_path}: this run writes about 138 GB (5.74 GB per hour of it), and its "
                                  "filesystem has 77 GB free: shorten it, or give --out on a larger disk")
