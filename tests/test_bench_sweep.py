"""hilservo bench --sweep: its figures are computed from the runs it made (speed goals live in the README)."""

from hilservo.verify.bench_sweep import bench_sweep, format_bench_sweep


def test_bench_sweep_reports_both_worker_counts_and_the_per_run_overhead():
    r = bench_sweep(runs=6, rounds=1)
    assert r["runs_per_sweep"] == 6 and set(r["runs_per_minute"]) == {"1", "2"}
    assert r["speedup"]["1"] == 1.0 and r["speedup"]["2"] > 0
    assert all(v > 0 for v in r["runs_per_minute"].values())
    p = r["per_run_ms"]
    assert p["total_s"] >= p["cycles_s"] > 0
    assert r["overhead_ms"] == round(p["setup_s"] + p["build_s"] + p["summary_s"], 2)
    assert "runs/min" in format_bench_sweep(r)
