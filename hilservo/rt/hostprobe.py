"""``hilservo latency``: how late this host wakes the rig's 0.4 ms loop, as cyclictest measures it.

One probe process per CPU, each pinned there with the controller's own settings (SCHED_FIFO 80,
mlockall, garbage collector off) and the controller's own wait (``waiting.wait_until``: sleep, then spin),
to absolute deadlines ``t0 + k T`` on the shared monotonic clock. A probe records how late it woke for
every deadline; a stall is a run of wake-ups later than ``STALL_S``, and the report says which share of
the stalls on one CPU overlap a stall on the other (a pause of the whole virtual machine, which no
scheduling inside it can avoid).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hilservo.shared import scheduling, waiting
from hilservo.shared.pacing import PERIOD_S

STALL_S = 0.002
# The host holds the period when no wake-up is more than a quarter period late: the rest of the period is
# the round trip's (SYNC -> ENCODER -> compute -> DAC_COMMAND, p99 about 300 us on the node-local bus).
HOLDS_MAX_LATE_S = PERIOD_S / 4
# The host holds strict real time only where other programs keep less than this of a CPU busy: a busy
# program on the drive's CPU (measured: a Python busy loop) made strict runs 2-5x worse than their twin,
# while the probe's own wake-ups, preempting it, still held
OTHERS_BUSY_CPUS = 0.3


def probe_cpu(seconds: float, start_at: float, out: Path, cpu: int | None, period_s: float = PERIOD_S,
              priority: int | None = None) -> None:
    """The probe loop, in this process: lateness of every wake-up, saved to ``out`` (.npy, seconds).
    ``priority``: as ``scheduling.enter`` takes it (80: the controller's SCHED_FIFO; 0: the emulated
    drive's SCHED_OTHER at nice -20 with its short slice)."""
    priority = scheduling.CONTROLLER_PRIORITY if priority is None else priority
    drive_like = priority == scheduling.DRIVE_PRIORITY
    scheduling.enter(priority, cpu, slice_us=scheduling.SHORT_SLICE_US if drive_like else None)
    n = max(1, int(round(seconds / period_s)))
    late = np.empty(n)
    wait = waiting.wait_until
    try:
        for k in range(n):
            deadline = start_at + k * period_s
            late[k] = wait(deadline) - deadline
    finally:
        scheduling.leave()
    np.save(out, late)


def stalls(late: np.ndarray, start_at: float, period_s: float, threshold_s: float = STALL_S) -> list[tuple]:
    """Merged intervals ``(begin, end)`` (monotonic seconds) in which this probe was stalled: every
    deadline missed by more than ``threshold_s``, from the deadline to the wake-up."""
    idx = np.flatnonzero(late > threshold_s)
    intervals: list[list[float]] = []
    for k in idx:
        begin = start_at + k * period_s
        end = begin + late[k]
        if intervals and begin <= intervals[-1][1]:
            intervals[-1][1] = max(intervals[-1][1], end)
        else:
            intervals.append([begin, end])
    return [tuple(i) for i in intervals]


def overlap_share(a: list[tuple], b: list[tuple]) -> float | None:
    """The share of the stalls of both lists that overlap a stall of the other list."""
    def hits(xs, ys):
        return sum(1 for x0, x1 in xs if any(y0 < x1 and x0 < y1 for y0, y1 in ys))

    total = len(a) + len(b)
    return None if total == 0 else round((hits(a, b) + hits(b, a)) / total, 4)


def summarise(lates: list[np.ndarray], period_s: float = PERIOD_S, start_at: float = 0.0) -> dict:
    """The report of ``hilservo latency`` (and the demo's ``host``) from the probes' lateness arrays."""
    all_late = np.concatenate(lates)
    us = all_late * 1e6
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    per_cpu = [stalls(x, start_at, period_s) for x in lates]
    report = {
        "period_us": round(period_s * 1e6, 1),
        "cpus": len(lates),
        "periods": int(all_late.size),
        "late_us": {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "p99.9": round(float(p999), 1),
                    "max": round(float(us.max()), 1)},
        "late_over_period": int(np.sum(all_late > period_s)),
        "late_over_10ms": int(np.sum(all_late > 0.010)),
        "late_over_period_share": round(float(np.mean(all_late > period_s)), 5),
        "late_over_half_period_share": round(float(np.mean(all_late > period_s / 2)), 5),
        "stalls_over_2ms": sum(len(s) for s in per_cpu),
        "stalls_on_both_cpus_share": overlap_share(per_cpu[0], per_cpu[1]) if len(per_cpu) == 2 else None,
    }
    report["holds_period"] = bool(all_late.max() <= HOLDS_MAX_LATE_S * period_s / PERIOD_S)
    return report


def verdict(report: dict) -> str:
    late = report["late_us"]
    others = report.get("others_busy_cpus")
    if others is not None and others >= OTHERS_BUSY_CPUS:
        return (f"other programs keep {others:g} CPU(s) of this host busy (max {late['max']:.0f} us late): "
                "strict real time would share the rig's CPUs with them")
    if report["holds_period"]:
        return f"this host holds {report['period_us'] / 1e3:g} ms (max {late['max']:.0f} us late)"
    if late["max"] < report["period_us"]:  # late, but never by a whole period
        return (f"this host wakes up to {late['max']:.0f} us late (p99 {late['p99']:.0f} us), more than the "
                f"{report['period_us'] / 4:.0f} us the round trip leaves of a period")
    return f"this host pauses (p99 {late['p99'] / 1e3:.1f} ms, max {late['max'] / 1e3:.1f} ms late)"


def cpu_busy_seconds() -> float | None:
    """CPU seconds spent busy by every CPU so far (/proc/stat: user, nice, system, irq, softirq)."""
    t = scheduling.cpu_seconds()
    return None if t is None else t["user"] + t["nice"] + t["system"] + t["irq"] + t["softirq"]


def children_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def measure(seconds: float = 10.0, cpus: list[int] | None = None, period_s: float = PERIOD_S,
            priorities: list[int] | None = None) -> dict:
    """Run one probe per CPU at once (children, so that each has its own interpreter and CPU), each at the
    controller's scheduling unless ``priorities`` gives one per CPU."""
    if cpus is None:
        try:
            cpus = sorted(os.sched_getaffinity(0))[:2]
        except AttributeError:
            cpus = [None]  # type: ignore[list-item]  # no affinity on this OS: one probe, unpinned
    start_at = time.perf_counter() + 0.3 + 0.1 * len(cpus)  # every child has started by then
    busy0, own0, wall0 = cpu_busy_seconds(), children_cpu_seconds(), time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="hilservo-latency-") as tmp:
        outs = [Path(tmp) / f"cpu{i}.npy" for i in range(len(cpus))]
        prios = priorities or [scheduling.CONTROLLER_PRIORITY] * len(cpus)
        procs = [subprocess.Popen([sys.executable, "-m", "hilservo.rt.hostprobe", str(seconds), repr(start_at),
                                   str(out), "-1" if cpu is None else str(cpu), repr(period_s), str(prio)])
                 for cpu, out, prio in zip(cpus, outs, prios)]
        codes = [p.wait() for p in procs]
        busy1, own1, wall1 = cpu_busy_seconds(), children_cpu_seconds(), time.perf_counter()
        if any(codes):
            raise RuntimeError(f"latency probe failed (exit codes {codes})")
        lates = [np.load(out) for out in outs]
    report = summarise(lates, period_s, start_at)
    report["seconds"] = seconds
    report["cpu_ids"] = cpus
    # CPUs' worth of work done meanwhile by other programs: every CPU's busy time less the probes' own
    report["others_busy_cpus"] = (None if busy0 is None or busy1 is None else
                                  round(max(0.0, (busy1 - busy0) - (own1 - own0)) / (wall1 - wall0), 2))
    report["priorities"] = priorities or [scheduling.CONTROLLER_PRIORITY] * len(cpus)
    report["late_max_us_per_cpu"] = [round(float(x.max()) * 1e6, 1) for x in lates]
    report["verdict"] = verdict(report)
    return report


def beside(probe: dict, reference: dict) -> dict:
    """The probe's figures over cyclictest's, measured one after the other in one session: how much of the
    lateness is Python's rather than the host's (1: none)."""
    def ratio(a: float, b: float) -> float | None:
        return round(a / b, 2) if b > 0 else None

    return {"p99_ratio": ratio(probe["late_us"]["p99"], reference["late_us"]["p99"]),
            "p99.9_ratio": ratio(probe["late_us"]["p99.9"], reference["late_us"]["p99.9"]),
            "late_share_ratio": ratio(probe["late_over_half_period_share"],
                                      reference["late_over_half_period_share"])}


def format_reference(r: dict, ratios: dict) -> list[str]:
    late = r["late_us"]
    return [f"{r['tool']}: {r['periods']} wake-ups at {r['period_us']:g} us on CPUs {r['cpu_ids']}, the same "
            f"priority, just after",
            f"late us   p50 {late['p50']:g}  p99 {late['p99']:g}  p99.9 {late['p99.9']:g}  max {late['max']:g}; "
            f"later than half a period {100 * r['late_over_half_period_share']:.2f} %",
            f"probe / cyclictest: p99.9 {ratios['p99.9_ratio']}x, share later than half a period "
            f"{ratios['late_share_ratio']}x (the probe spins its last stretch to each deadline as the controller "
            f"does, cyclictest sleeps: their tails, the host's stalls, compare; their medians do not)"]


def format_report(r: dict) -> str:
    late = r["late_us"]
    both = r["stalls_on_both_cpus_share"]
    reference = (format_reference(r["cyclictest"], r["beside_cyclictest"]) if r.get("cyclictest") else
                 [f"cyclictest: {r['cyclictest_error']}"] if r.get("cyclictest_error") else [])
    return "\n".join([
        f"hilservo latency: {r['periods']} wake-ups at {r['period_us']:g} us on {r['cpus']} CPU(s) "
        f"{r['cpu_ids']}, {r['seconds']:g} s",
        f"late us   p50 {late['p50']}  p99 {late['p99']}  p99.9 {late['p99.9']}  max {late['max']}",
        f"late by more than one period: {r['late_over_period']} ({100 * r['late_over_period_share']:.2f} %); "
        f"by more than 10 ms: {r['late_over_10ms']}; later than half a period "
        f"{100 * r['late_over_half_period_share']:.2f} %",
        f"stalls over 2 ms: {r['stalls_over_2ms']}; on both CPUs at once: "
        + ("-" if both is None else f"{100 * both:.0f} %"),
        r["verdict"],
        *reference,
    ])


def main(argv: list[str]) -> int:
    seconds, start_at, out, cpu, period, priority = argv
    probe_cpu(float(seconds), float(start_at), Path(out), None if cpu == "-1" else int(cpu), float(period),
              int(priority))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
