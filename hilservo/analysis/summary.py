"""``summary.json``: per-axis indexes, timing and provenance of one run (keys stable from v0.1)."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from pathlib import Path

import numpy as np

from firmware_sim.truth import FIGURES_FILE as TRUTH_FIGURES
from hilservo import __version__
from hilservo.analysis.indexes import from_sums
from hilservo.analysis.provenance import model_fingerprint
from hilservo.loop.signal_log import INDEX, blocks
from hilservo.shared import segments
from hilservo.shared.pacing import NO_CLOCK_PAUSE_HANDLING, Pacing, mode_label
from hilservo.shared.quantiles import Quantiles

SCHEMA = "hilservo-summary/1"  # keys are only added within a schema; a removed or changed key is a new one
SATURATION_V = 9.99
STABLE_E_MAX_UM = 1000.0
STABLE_SATURATED_FRACTION = 0.01
# The growth test (``stability``): the peak |e| in windows of ENVELOPE_WINDOW_S, floored at ENVELOPE_FLOOR_UM
# (the limit cycles of 1 um quantisation and stick-slip live below it), fitted as exp(g t) over the last
# MOTION_SPAN_S of the motion and over the rest after it. g > GROWTH_LIMIT_PER_S, with the envelope at least
# doubled over the span and rising from window to window (GROWTH_STEADY_SHARE of the steps: a transient, such
# as a disturbance switched off, jumps once and then decays), is a growing oscillation: the run diverges,
# whatever its errors so far.
ENVELOPE_WINDOW_S = 0.05
ENVELOPE_FLOOR_UM = 5.0
MOTION_SPAN_S = 0.5
GROWTH_LIMIT_PER_S = 1.0
GROWTH_MIN_RATIO = 2.0
GROWTH_STEADY_SHARE = 0.7


def percentiles(values) -> dict:
    """p50, p99 and max of the finite ``values`` (``Quantiles``)."""
    return Quantiles().add(values).report()


def truth_figures(truth: dict | Path, block_rows: int = 65536) -> tuple[int, dict] | None:
    """The drive's misses (rows ENABLED and not on time) and its round trips' quantiles, from truth's
    columns or, a path, from truth.csv read a block of rows at a time (a run of any length); None for a
    truth without rows."""
    if not isinstance(truth, Path):
        if not truth:
            return None
        misses = int(np.sum((truth["on_time"] == 0) & (truth["state"] == "ENABLED")))
        return misses, percentiles(truth["rtt_us"])
    kept = truth.with_name(TRUTH_FIGURES)  # the drive's, where it kept truth.csv in segments
    if segments.manifest_path(truth).exists() and kept.exists():  # kept in segments: the figures of every row
        figures = json.loads(kept.read_text())
        return (int(figures["misses"]), figures["rtt_us"]) if figures["rows"] else None
    misses, rtt, rows_read = 0, Quantiles(), 0
    for part in segments.files(truth):  # a drive killed before its figures: the rows on disk
        with open(part, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, [])
            on_time, state, trip = (header.index(c) for c in ("on_time", "state", "rtt_us"))
            while True:
                rows = [r for r in itertools.islice(reader, block_rows) if len(r) == len(header)]  # a cut line
                if not rows:
                    break
                rows_read += len(rows)
                misses += sum(1 for r in rows if r[state] == "ENABLED" and float(r[on_time]) == 0.0)
                rtt.add([float(r[trip]) for r in rows if r[trip]])
    return (misses, rtt.report()) if rows_read else None


def read_truth(path: Path | str, session: int | None = None) -> dict[str, np.ndarray]:
    """The drive's truth CSV as columns (``state`` stays text); only ``session`` if given. A truth kept in
    segments (``hilservo.shared.segments``) is read from every segment on disk, in order."""
    rows = []
    for part in segments.files(Path(path)):
        with open(part, newline="") as fh:
            text = fh.read()
        if text and not text.endswith("\n"):  # a drive killed while writing leaves its last line cut short
            text = text[: text.rfind("\n") + 1]
        rows += list(csv.DictReader(io.StringIO(text)))
    if session is not None:
        rows = [r for r in rows if r["session"] == str(session)]
    out: dict[str, np.ndarray] = {}
    if not rows:
        return out
    for key in rows[0]:
        if key == "state":
            out[key] = np.array([r[key] for r in rows])
        else:
            out[key] = np.array([float(r[key]) if r[key] != "" else math.nan for r in rows])
    return out


class AxisFigures:
    """One axis's Section V-B indexes (``indexes``) and its saturated share, from the signal log a block
    at a time: errors where the encoder was read, commands held (zero-order) through cycles without a
    command, as the drive held them."""

    def __init__(self, axis: str):
        self.e_col, self.u_col = INDEX[f"e_{axis}_m"], INDEX[f"u_{axis}_v"]
        self.e_n = self.u_n = self.finite_u = self.saturated = 0
        self.e_max = self.e_sq = self.u_sq = self.du_sq = 0.0
        self.u_last = 0.0  # the command in effect before the next block (0 before the first)

    def add(self, block: np.ndarray, ok: np.ndarray) -> None:
        e = block[ok, self.e_col]
        if e.size:
            self.e_n += e.size
            self.e_max = max(self.e_max, float(np.max(np.abs(e))))
            self.e_sq += float(np.dot(e, e))
        raw = block[:, self.u_col]
        finite = np.isfinite(raw)
        self.finite_u += int(finite.sum())
        self.saturated += int(np.sum(np.abs(raw[finite]) >= SATURATION_V))
        held = np.where(finite, np.arange(raw.size), -1)  # forward fill: the latest finite command
        np.maximum.accumulate(held, out=held)
        u = np.where(held >= 0, raw[np.maximum(held, 0)], self.u_last)
        du = np.diff(u, prepend=self.u_last) if self.u_n else np.diff(u)
        self.u_n += u.size
        self.u_sq += float(np.dot(u, u))
        self.du_sq += float(np.dot(du, du))
        self.u_last = float(u[-1]) if u.size else self.u_last

    def report(self) -> dict:
        if not self.e_n:
            return {"e_max_um": None, "l2_e_um": None, "l2_u_v": None, "c_u": None}
        figures = from_sums(self.e_n, self.e_max, self.e_sq, self.u_n, self.u_sq, self.du_sq)
        return {k: round(v, 4) for k, v in figures.items()}


class LogFigures:
    """What ``build`` takes from the signal log, a block at a time (``add``, in order; ``of`` a whole log
    in one pass of ``blocks``): the axes' figures, the timing columns' quantiles, and where the motion
    ended (for ``stability``). A keep policy's keeper (``hilservo.loop.keep``) feeds it every row before
    it may drop any."""

    def __init__(self) -> None:
        self.axes = {a: AxisFigures(a) for a in ("x", "y")}
        self.timing = {c: Quantiles() for c in ("period_error_us", "enc_wait_us", "compute_us")}
        self.cycles = self.with_encoder = 0
        self.last_move = -1  # the last row whose desired position differs from the next one's
        self._previous: np.ndarray | None = None

    @classmethod
    def of(cls, data: np.ndarray, written_only: bool = False) -> LogFigures:
        """The figures of the rows of ``data``. ``written_only``: of the rows on disk of a log that a keep
        policy punched (its keeper died before it gave the figures it took of every row): a dropped row
        (zeros, its ``cycle`` not its index) is skipped rather than read as a cycle of zeros."""
        figures = cls()
        first = 0
        for block in blocks(data):
            written = block[:, INDEX["cycle"]] == np.arange(first, first + len(block)) if written_only else None
            if written is None or written.all():
                figures.add(block)
            else:
                edges = np.flatnonzero(np.diff(np.concatenate(([False], written, [False])).astype(np.int8)))
                for a, b in zip(edges[::2], edges[1::2]):
                    figures.skip_to(first + int(a))
                    figures.add(block[a:b])
            first += len(block)
        figures.skip_to(first)
        return figures

    def skip_to(self, row: int) -> None:
        """Rows up to ``row`` (not included) counted as cycles the figures did not see (dropped ones)."""
        if row > self.cycles:
            self.cycles, self._previous = row, None

    def add(self, block: np.ndarray) -> None:
        """The next rows of the log, after those added before."""
        ok = block[:, INDEX["enc_ok"]] == 1.0
        self.with_encoder += int(ok.sum())
        for fig in self.axes.values():
            fig.add(block, ok)
        for name, q in self.timing.items():
            q.add(block[:, INDEX[name]])
        yd = block[:, [INDEX["yd_x_m"], INDEX["yd_y_m"]]]
        previous = self._previous
        if previous is not None:
            yd = np.vstack([previous, yd])
        moves = np.flatnonzero(np.any(np.diff(yd, axis=0) != 0, axis=1))
        if moves.size:
            self.last_move = self.cycles - (1 if previous is not None else 0) + int(moves[-1])
        if len(block):
            self._previous = yd[-1:].copy()
        self.cycles += len(block)


def axis_indexes(data: np.ndarray) -> dict:
    """Indexes per axis from the signal log rows (``AxisFigures``)."""
    figures = LogFigures.of(data)
    return {a: f.report() for a, f in figures.axes.items()}


def envelope_growth(t: np.ndarray, e_um: np.ndarray, start: float, end: float) -> tuple[float, float, float, float]:
    """(growth per second, first and last window's envelope in um, share of rising steps) of |e| between
    ``start`` and ``end``: the least-squares slope of log(peak |e| per window), every peak floored at
    ``ENVELOPE_FLOOR_UM``; the share counts the steps between windows not both at the floor."""
    edges = np.arange(start, end - 0.5 * ENVELOPE_WINDOW_S, ENVELOPE_WINDOW_S)
    centres, logs = [], []
    for a in edges:
        inside = (t >= a) & (t < a + ENVELOPE_WINDOW_S)
        if np.any(inside):
            centres.append(a + 0.5 * ENVELOPE_WINDOW_S)
            logs.append(math.log(max(float(np.max(np.abs(e_um[inside]))), ENVELOPE_FLOOR_UM)))
    if len(centres) < 3:
        return 0.0, math.nan, math.nan, 0.0
    slope = float(np.polyfit(centres, logs, 1)[0])
    floor = math.log(ENVELOPE_FLOOR_UM)
    steps = [b - a for a, b in itertools.pairwise(logs) if max(a, b) > floor]
    rising = sum(1 for d in steps if d > 0) / len(steps) if steps else 0.0
    return slope, math.exp(logs[0]), math.exp(logs[-1]), rising


def stability(axes: dict, data: np.ndarray, completed: bool, reason: str = "",
              figures: LogFigures | None = None) -> dict:
    """The run's verdict, and which test decided it: ``unstable`` (it did not complete, |e| reached 1 mm,
    or a command sat at the +-10 V limit for over 1 % of the cycles), ``diverging`` (the error envelope
    grows, over the last part of the motion or over the rest: see ``envelope_growth``), else ``stable``.
    ``figures``: ``LogFigures.of(data)``, where the caller has them; only the rows from ``MOTION_SPAN_S``
    before the motion's end are read again."""
    out = {"verdict": "stable", "reason": "", "growth_per_s": None}
    if not completed:
        return {**out, "verdict": "unstable", "reason": f"did not complete: {reason}" if reason else "did not complete"}
    figures = LogFigures.of(data) if figures is None else figures
    for axis in ("x", "y"):
        e_max = axes[axis]["e_max_um"]
        if e_max is None or not e_max < STABLE_E_MAX_UM:
            return {**out, "verdict": "unstable", "reason": f"{axis}: |e| reached {STABLE_E_MAX_UM:g} um"}
        f = figures.axes[axis]
        share = f.saturated / f.finite_u if f.finite_u else math.nan
        if share > STABLE_SATURATED_FRACTION:
            return {**out, "verdict": "unstable", "reason": f"{axis}: command saturated in {share:.1%} of the cycles"}
    last_move = figures.last_move
    if figures.with_encoder == 0 or last_move < 0:
        return {**out, "reason": "no motion to judge"}
    if not np.any(data[last_move + 1]):  # all zeros: a keep policy dropped it (a rest longer than it kept after)
        return {**out, "reason": "the motion's end was not kept (keep policy): no envelope to judge"}
    motion_end = float(data[last_move + 1, INDEX["t_s"]])
    lo, hi, col = 0, last_move + 1, INDEX["t_s"]  # the first row of the last MOTION_SPAN_S, by bisection
    while lo < hi:
        mid = (lo + hi) // 2
        if data[mid, col] < motion_end - MOTION_SPAN_S:
            lo = mid + 1
        else:
            hi = mid
    tail = data[max(0, lo - 1):]
    ok = tail[:, INDEX["enc_ok"]] == 1.0
    t = tail[ok, INDEX["t_s"]]  # none where no count came in the tail: nothing there to judge
    worst, judged = -math.inf, []
    for axis in ("x", "y"):
        e_um = tail[ok, INDEX[f"e_{axis}_m"]] * 1e6
        for span, a, b in (("the last part of the motion", max(motion_end - MOTION_SPAN_S, 0.0), motion_end),
                           ("the rest", motion_end, (float(t[-1]) if t.size else motion_end) + 1e-9)):
            g, first, last, rising = envelope_growth(t, e_um, a, b)
            worst = max(worst, g)
            judged.append(f"{axis} {span} {g:+.2f}/s")
            if g > GROWTH_LIMIT_PER_S and last >= GROWTH_MIN_RATIO * first and rising >= GROWTH_STEADY_SHARE:
                return {"verdict": "diverging", "growth_per_s": round(g, 3),
                        "reason": f"{axis}: the error envelope grows {g:.2f}/s over {span} "
                                  f"({first:.1f} -> {last:.1f} um in {b - a:.2f} s)"}
    return {**out, "growth_per_s": round(worst, 3), "reason": "no growing error envelope (" + ", ".join(judged) + ")"}


def build(pacing: Pacing | None, controller: dict, transport: dict, data: np.ndarray, result,
          truth: dict | Path | None = None, realtime_report: dict | None = None,
          drive_report: dict | None = None, figures: LogFigures | None = None) -> dict:
    """summary.json's record of a run (docs/run-files.md). ``figures``: the whole run's, where a keep
    policy's keeper took them before dropping rows (``data`` then holds the rows kept, at their cycles)."""
    figures = LogFigures.of(data) if figures is None else figures
    axes = {a: f.report() for a, f in figures.axes.items()}
    timing = {
        "cycles": figures.cycles,
        "cycles_with_encoder": figures.with_encoder,
        **{name: q.report() for name, q in figures.timing.items()},
        "overruns": int(result.link_counters.get("overruns", 0)),
        "host_pauses": 0, "host_pause_max_ms": 0.0, "host_pause_total_ms": 0.0,
        **(result.pauses or {}),
        "realtime_factor": result.realtime_factor,
        "pauses": NO_CLOCK_PAUSE_HANDLING if pacing is None else pacing.pause_handling,
    }
    from_truth = truth_figures(truth) if truth is not None else None
    if from_truth is not None:
        drive_misses, timing["rtt_us"] = from_truth
        timing["rtt_source"] = "drive: SYNC received to DAC_COMMAND received, every cycle (truth.csv)"
    else:
        drive_misses = int((result.drive or {}).get("deadline_misses_mod_65536", 0))
        hb = (result.drive or {}).get("heartbeat_rtt_max_us")
        timing["rtt_us"] = {"p50": None, "p99": None, "max": hb}
        timing["rtt_source"] = "drive heartbeats: window maxima only (no truth file)"
    if pacing is None or pacing is Pacing.LOCKSTEP:
        timing["rtt_source"] += "; lockstep: the plant sees the fixed command delay, not this"
    timing["deadline_misses"] = drive_misses + timing["overruns"]
    verdict = stability(axes, data, result.completed, result.reason, figures)
    return {
        "schema": SCHEMA,
        "hilservo": {"version": __version__, "model": model_fingerprint()},
        "mode": mode_label(pacing),
        "controller": controller,
        "transport": transport,
        "stable": verdict["verdict"] == "stable",
        "stability": verdict,
        "completed": result.completed,
        "stop_reason": result.reason,
        "stop_cycle": getattr(result, "stop_cycle", None),
        "axes": axes,
        "timing": timing,
        "counters": result.link_counters,
        "tuning_events": getattr(result, "tuning", []),
        "drive": drive_report if drive_report is not None else result.drive,
        "realtime": realtime_report or {},
    }


def write(summary: dict, path: Path | str) -> None:
    Path(path).write_text(json.dumps(summary, indent=2, default=float) + "\n")


def format_summary(s: dict) -> str:
    from hilservo.analysis.timing import headline

    t = s["timing"]
    first = headline(s)
    lines = [first] if first else []
    if (s.get("keep") or {}).get("failed"):
        lines.append(f"KEEP FAILED: {s['keep']['failed']}; the figures are those of the rows on disk (every row "
                     "after the keeper stopped, none of those it had dropped)")
    lines += [f"mode {s['mode']}, controller {s['controller'].get('name')}, bus {s['transport'].get('interface')} "
             f"{s['transport'].get('channel')}: {'stable' if s['stable'] else 'NOT STABLE'}"
             + (f" ({s['stop_reason']})" if s["stop_reason"] else "")
             + (f" (diverging: {s['stability']['reason']})" if s.get("stability", {}).get("verdict") == "diverging"
                else "")]
    lines.append(f"{'axis':<5}{'e_M um':>9}{'L2[e] um':>10}{'L2[u] V':>9}{'c_u':>7}")
    for axis in ("x", "y"):
        a = s["axes"][axis]
        fmt = lambda v, f: "-" if v is None else format(v, f)
        lines.append(f"{axis:<5}{fmt(a['e_max_um'], '9.2f')}{fmt(a['l2_e_um'], '10.2f')}"
                     f"{fmt(a['l2_u_v'], '9.2f')}{fmt(a['c_u'], '7.3f')}")
    pct = lambda d: "  ".join(f"{k} {'-' if v is None else v}" for k, v in d.items())
    twin = s.get("twin") or {}
    if twin.get("available"):
        e, l2, ta = twin["e_max_ratio"], twin["l2_e_ratio"], twin["axes"]
        lines.append(f"twin (direct)  e_M x/y {ta['x']['e_max_um']:.2f}/{ta['y']['e_max_um']:.2f} um: "
                     f"this run {e['x']:g}x/{e['y']:g}x; L2[e] {l2['x']:g}x/{l2['y']:g}x; timing "
                     f"{s['timing_verdict']['verdict']}")
    lines.append(f"cycles {t['cycles']}, deadline misses {t['deadline_misses']}, overruns {t['overruns']}")
    if t.get("realtime_factor") is not None:
        lines.append(f"host pauses {t['host_pauses']} (max {t['host_pause_max_ms']:g} ms, total "
                     f"{t['host_pause_total_ms']:g} ms), realtime factor {t['realtime_factor']:g}")
    lines.append(f"round trip us      {pct(t['rtt_us'])}")
    lines.append(f"period error us    {pct(t['period_error_us'])}")
    lines.append(f"SYNC->ENCODER us   {pct(t['enc_wait_us'])}")
    lines.append(f"compute+send us    {pct(t['compute_us'])}")
    drops = s.get("bus_log", {}).get("kernel_drops")
    if drops:
        lines.append(f"bus.log is not the whole bus: the kernel dropped {drops} frames the recorder fell behind on "
                     f"(its receive buffer was full)")
    return "\n".join(lines)
