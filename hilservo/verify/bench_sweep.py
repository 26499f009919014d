"""``hilservo bench --sweep``: sweep throughput with 1 and with 2 (or more) workers, measured in one run.

The same sweep (Set 2, the three controllers, a sample of machines) runs into a fresh folder for each
worker count, the counts interleaved over ``rounds`` so that all see the same machine load; the figures
are medians. Pool start-up (processes forked, kernels loaded) is timed apart from the runs. The per-run
overhead (the experiment's documents, the trajectory, the laws and their ZPETC design, the summary) is
set against the cycle loop from each run's own timings.
"""

from __future__ import annotations

import csv
import statistics
import tempfile
import time
from pathlib import Path

from hilservo.sweep.run import Executor, run_sweep
from hilservo.sweep.spec import parse_spec


def bench_plan(runs: int):
    n = max(1, runs // 3)
    return parse_spec({"schema": "hilservo-sweep/1", "name": "bench", "set": 2, "controllers": ["pd", "dob", "arc"],
                       "sample": {"n": n, "seed": 11, "params": {
                           "J": {"factor": [0.9, 1.1], "paths": ["scenario.axes.both.inertia_v_per_m_s2"]}}}},
                      "<bench>")


def bench_sweep(runs: int = 150, worker_counts: tuple[int, ...] = (1, 2), rounds: int = 3) -> dict:
    plan = bench_plan(runs)
    rates: dict[int, list[float]] = {w: [] for w in worker_counts}
    startup: dict[int, list[float]] = {w: [] for w in worker_counts}
    parts: dict[str, list[float]] = {"setup_s": [], "build_s": [], "cycles_s": [], "summary_s": [], "total_s": []}
    run_time: dict[int, list[float]] = {w: [] for w in worker_counts}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for w in worker_counts:
                t = time.perf_counter()
                ex = Executor(w)
                startup[w].append(time.perf_counter() - t)
                try:
                    out = Path(tmp) / f"r{r}w{w}"
                    record = run_sweep(plan, out, progress=False, executor=ex, announce=lambda _: None)
                finally:
                    ex.close()
                rates[w].append(record["runs_per_minute"])
                with (out / "timing.csv").open() as fh:
                    for row in csv.DictReader(fh):
                        run_time[w].append(float(row["total_s"]))
                        if w == worker_counts[0]:  # the parts of a run alone on its core
                            for k in parts:
                                parts[k].append(float(row[k]))
    med = {w: statistics.median(v) for w, v in rates.items()}
    per_run = {k: round(statistics.median(v) * 1e3, 2) for k, v in parts.items()}
    overhead = per_run["setup_s"] + per_run["build_s"] + per_run["summary_s"]
    one = worker_counts[0]
    return {"runs_per_sweep": len(plan.points), "rounds": rounds,
            "runs_per_minute": {str(w): round(v, 1) for w, v in med.items()},
            "all_rates": {str(w): v for w, v in rates.items()},
            "speedup": {str(w): round(med[w] / med[one], 3) for w in worker_counts},
            "run_ms": {str(w): round(statistics.median(v) * 1e3, 2) for w, v in run_time.items()},
            "pool_startup_s": {str(w): round(statistics.median(v), 3) for w, v in startup.items()},
            "per_run_ms": per_run, "overhead_ms": round(overhead, 2),
            "overhead_share_of_cycles": round(overhead / per_run["cycles_s"], 3)}


def format_bench_sweep(r: dict) -> str:
    lines = [f"sweep throughput: {r['runs_per_sweep']} direct runs of Set 2 per sweep, worker counts interleaved, "
             f"median of {r['rounds']} rounds"]
    for w, rate in r["runs_per_minute"].items():
        lines.append(f"  {w} worker(s): {rate:8.1f} runs/min  ({r['speedup'][w]:.2f}x; pool start-up "
                     f"{r['pool_startup_s'][w]:.2f} s, not counted; a run takes {r['run_ms'][w]:.1f} ms)")
    p = r["per_run_ms"]
    lines.append(f"per run with 1 worker (median ms): documents + trajectory {p['setup_s']:.2f}, "
                 f"laws + ZPETC {p['build_s']:.2f}, "
                 f"cycle loop {p['cycles_s']:.2f}, summary {p['summary_s']:.2f}; overhead "
                 f"{r['overhead_ms']:.2f} ms = {r['overhead_share_of_cycles']:.1%} of the cycle loop")
    return "\n".join(lines)
