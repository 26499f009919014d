"""The host's own limit, as cyclictest (Debian's ``rt-tests``) measures it, beside ``hilservo latency``'s probe.

cyclictest is the reference every real-time Linux user reads: one SCHED_FIFO thread per CPU, each waking to
absolute deadlines and counting how late it woke. Run with the probe's period, priority and CPUs and its
histogram in microseconds (``--json``), it gives the same figures as the probe's report (``summarise``), so
the two stand side by side: whatever the probe sees beyond cyclictest is Python's, not the host's.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from hilservo.shared import scheduling
from hilservo.shared.pacing import PERIOD_S

HISTOGRAM_US = 100_000  # latencies up to 100 ms are binned by the microsecond; beyond, counted and the max kept


class CyclictestError(RuntimeError):
    """cyclictest is not installed or did not run; the message is one line."""


def path() -> str | None:
    return shutil.which("cyclictest")


def command(seconds: float, cpus: list[int], period_s: float, priority: int, json_path: Path) -> list[str]:
    exe = path()
    if exe is None:
        raise CyclictestError("cyclictest is not installed (Debian: apt install rt-tests)")
    return [exe, "--quiet", "--mlockall", f"--priority={priority}", f"--interval={round(period_s * 1e6)}",
            f"--affinity={','.join(map(str, cpus))}", f"--threads={len(cpus)}", f"--duration={max(1, round(seconds))}",
            f"--histogram={HISTOGRAM_US}", f"--json={json_path}"]


def measure(seconds: float, cpus: list[int], period_s: float = PERIOD_S,
            priority: int = scheduling.CONTROLLER_PRIORITY) -> dict:
    """cyclictest for ``seconds`` (whole seconds, at least 1) on ``cpus``: its results (``read``)."""
    with tempfile.TemporaryDirectory(prefix="hilservo-cyclictest-") as tmp:
        out = Path(tmp) / "cyclictest.json"
        run = subprocess.run(command(seconds, cpus, period_s, priority, out), check=False, capture_output=True,
                             text=True)
        if run.returncode != 0 or not out.exists():
            err = (run.stderr.strip() or run.stdout.strip() or "no message").splitlines()[-1]
            raise CyclictestError(f"cyclictest exited with code {run.returncode}: {err}")
        return read(json.loads(out.read_text()), period_s)


def histogram(thread: dict) -> tuple[np.ndarray, np.ndarray, int, int]:
    """One thread's wake-ups from cyclictest's JSON: latencies (us) and their counts, the count beyond the
    histogram, and the largest latency (us)."""
    bins = sorted((int(k), int(v)) for k, v in thread.get("histogram", {}).items())
    us = np.array([b for b, _ in bins], dtype=float)
    counts = np.array([c for _, c in bins], dtype=np.int64)
    overflows = max(0, int(thread["cycles"]) - int(counts.sum()))
    return us, counts, overflows, int(thread["max"])


def percentile(us: np.ndarray, counts: np.ndarray, overflows: int, top_us: float, q: float) -> float:
    """The ``q``-th percentile of binned latencies; one that falls in the overflow is the largest seen."""
    total = int(counts.sum()) + overflows
    rank = q / 100 * total
    cum = np.cumsum(counts)
    i = int(np.searchsorted(cum, rank, side="left"))
    return float(us[i]) if i < len(us) else float(top_us)


def read(doc: dict, period_s: float = PERIOD_S) -> dict:
    """cyclictest's ``--json`` document as the probe's report has its figures (``hostprobe.summarise``)."""
    ordered = [t for _, t in sorted(doc["thread"].items(), key=lambda kv: int(kv[0]))]
    threads = [histogram(t) for t in ordered]
    us = np.concatenate([t[0] for t in threads]) if threads else np.array([])
    counts = np.concatenate([t[1] for t in threads]) if threads else np.array([], np.int64)
    order = np.argsort(us, kind="stable")
    us, counts = us[order], counts[order]
    overflows = sum(t[2] for t in threads)
    top = max((t[3] for t in threads), default=0)
    total = int(counts.sum()) + overflows
    half, whole = period_s * 1e6 / 2, period_s * 1e6

    def share_over(limit_us: float) -> float:
        n = int(counts[us > limit_us].sum()) + overflows  # every overflow is later than 100 ms
        return round(n / total, 5) if total else 0.0

    return {
        "tool": f"cyclictest {doc.get('rt_test_version:', '?')}",
        "period_us": round(whole, 1), "cpus": len(threads), "periods": total,
        "late_us": {**{k: percentile(us, counts, overflows, top, q) for k, q in (("p50", 50), ("p99", 99),
                                                                                   ("p99.9", 99.9))},
                    "max": float(top)},
        "late_over_half_period_share": share_over(half),
        "late_over_period_share": share_over(whole),
        "cpu_ids": [int(t.get("cpu", -1)) for t in ordered],
    }
