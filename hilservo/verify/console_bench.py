"""What the console costs the loop: the same paced demo without it, with the console process alone, and with
the console and a page open on it in headless Chromium, in rounds whose order rotates so that a drift of the
host spreads over all three.

Per run: the demo's own figures (deadline misses, host pauses, round trip and compute p50/p99, period
error p99, e_M, the timing verdict), the console's and the browser's CPU while the demo ran, and the page's
own counts (events taken, plots drawn per second). ``tools/console-bench`` prints the table and writes
``console-bench.json`` and ``console-bench.png``.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from hilservo.shared.scheduling import cpu_seconds
from hilservo.shared.transport import BusSpec
from hilservo.verify.browser import ConsoleProcess, chromium, tree_cpu_s

CONDITIONS = ("without", "console", "console+page")
METRICS = (("deadline_misses", "deadline misses"), ("host_pauses", "host pauses"),
           ("rtt_p50_us", "round trip p50 (us)"), ("rtt_p99_us", "round trip p99 (us)"),
           ("compute_p50_us", "compute p50 (us)"), ("compute_p99_us", "compute p99 (us)"),
           ("period_error_p99_us", "period error p99 (us)"), ("e_M_x_um", "e_M x (um)"),
           ("e_M_y_um", "e_M y (um)"), ("console_cpu", "console CPU (% of a core)"),
           ("browser_cpu", "browser CPU (% of a core)"), ("steal", "steal (% of the machine)"),
           ("bus_view_late_p50_s", "bus view late p50 (s)"), ("bus_view_late_max_s", "bus view late max (s)"),
           ("page_events_per_s", "page updates/s"),
           ("page_draws_per_s", "page redraws/s"))


def demo_figures(run: Path) -> dict:
    s = json.loads((run / "summary.json").read_text())
    t = s["timing"]
    return {"deadline_misses": t["deadline_misses"], "host_pauses": t["host_pauses"],
            "rtt_p50_us": t["rtt_us"]["p50"], "rtt_p99_us": t["rtt_us"]["p99"],
            "compute_p50_us": t["compute_us"]["p50"], "compute_p99_us": t["compute_us"]["p99"],
            "period_error_p99_us": t["period_error_us"]["p99"], "e_M_x_um": s["axes"]["x"]["e_max_um"],
            "e_M_y_um": s["axes"]["y"]["e_max_um"], "timing_verdict": s["timing_verdict"]["verdict"],
            "stable": s["stability"]["verdict"], "completed": s["completed"]}


def _poll_lag(console: ConsoleProcess, lags: list[float], done: threading.Event) -> None:
    """How late the console hears the bus (``bus.behind_s`` of ``/api/live``), four times a second, while
    the cycles run (the drive's state on the page is as late as this)."""
    req = urllib.request.Request(console.base + "/api/live", headers={"Authorization": f"Bearer {console.token}"})
    while not done.wait(0.25):
        try:
            with urllib.request.urlopen(req, timeout=5) as r:
                live = json.load(r)
        except OSError:
            continue
        if live.get("run_status") == "running" and live["bus"].get("frames_per_s", 0) > 1000:
            lags.append(live["bus"].get("behind_s") or 0.0)


def _steal_share(before: dict | None, after: dict | None) -> float | None:
    """The share of the machine's CPU time (all CPUs, all states) that the hypervisor kept, in %."""
    if before is None or after is None:
        return None
    total = sum(after.values()) - sum(before.values())
    return round(100 * (after["steal"] - before["steal"]) / total, 2) if total > 0 else None


def one_run(spec: BusSpec, root: Path, name: str, condition: str, seconds: float, page_hz: float = 20.0,
            console_nice: int | None = None) -> dict:
    runs = root / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    extra = ["--nice", str(console_nice)] if console_nice is not None else []
    console = ConsoleProcess(spec, runs, cwd=root, extra=extra) if condition != "without" else None
    driver = None
    try:
        if condition == "console+page":
            assert console is not None
            driver = chromium(1400, 1000)
            driver.get(f"{console.url}&hz={page_hz:g}")
            time.sleep(1.0)
        argv = [sys.executable, "-m", "hilservo", "demo", "--clock", "paced", "--seconds", repr(seconds),
                "--out", str(runs / name), *spec.cli_args()]
        cpu0 = console.cpu_s() if console else 0.0
        browser_pid = driver.service.process.pid if driver is not None else None
        b0 = tree_cpu_s(browser_pid) if browser_pid else 0.0
        # the span of new rows starts with this demo's (on loading, the page got the last run's tail)
        page0 = (driver.execute_script("consoleStats.live_first_ms = null; return {...consoleStats}")
                 if driver is not None else None)
        steal0 = cpu_seconds()
        lags: list[float] = []
        done = threading.Event()
        poller = threading.Thread(target=_poll_lag, args=(console, lags, done), daemon=True) if console else None
        if poller is not None:
            poller.start()
        t0 = time.monotonic()
        res = subprocess.run(argv, check=False, capture_output=True, text=True, cwd=root)
        dt = time.monotonic() - t0
        done.set()
        steal1 = cpu_seconds()
        if res.returncode not in (0, 1, 3):  # 3: completed, its timing failed: a result like the others
            raise RuntimeError(f"demo exited {res.returncode}: {res.stderr.strip()[-300:]}")
        out = {"condition": condition, "run": name, "wall_s": round(dt, 2), **demo_figures(runs / name)}
        late = sorted(lags)
        out["bus_view_late_p50_s"] = late[len(late) // 2] if late else None
        out["bus_view_late_max_s"] = late[-1] if late else None
        out["steal"] = _steal_share(steal0, steal1)
        out["console_cpu"] = round(100 * (console.cpu_s() - cpu0) / dt, 1) if console else None
        out["browser_cpu"] = round(100 * (tree_cpu_s(browser_pid) - b0) / dt, 1) if browser_pid else None
        if driver is not None and page0 is not None:
            page1 = driver.execute_script("return {...consoleStats}")
            out["page_events_per_s"] = round((page1["events"] - page0["events"]) / dt, 1)
            live_s = ((page1["live_last_ms"] or 0.0) - (page1["live_first_ms"] or 0.0)) / 1000.0
            # redraws while the run's rows came in: before its first row and after its last none are due
            out["page_draws_per_s"] = round((page1["draws"] - page0["draws"]) / live_s, 1) if live_s > 0 else None
        else:
            out["page_events_per_s"] = out["page_draws_per_s"] = None
        return out
    finally:
        if driver is not None:
            driver.quit()
        if console is not None:
            console.stop()


def bench(spec: BusSpec, root: Path, rounds: int = 5, seconds: float = 10.0, page_hz: float = 20.0,
          progress=print, console_nice: int | None = None) -> dict:
    results = []
    for i in range(rounds):
        order = CONDITIONS[i % 3:] + CONDITIONS[:i % 3]
        for condition in order:
            r = one_run(spec, root, f"{i:02d}-{condition.replace('+', '-')}", condition, seconds, page_hz,
                        console_nice)
            results.append(r)
            (root / "console-bench.partial.json").write_text(json.dumps(results, indent=1) + "\n")
            progress(f"round {i + 1}/{rounds} {condition:13s} misses {r['deadline_misses']:4d}  rtt p99 "
                     f"{r['rtt_p99_us']:7.1f} us  compute p99 {r['compute_p99_us']:7.1f} us  timing "
                     f"{r['timing_verdict']}")
    medians = {c: {k: _median([r[k] for r in results if r["condition"] == c]) for k, _ in METRICS}
               for c in CONDITIONS}
    verdicts = {c: [r["timing_verdict"] for r in results if r["condition"] == c] for c in CONDITIONS}
    return {"rounds": rounds, "seconds": seconds, "page_hz": page_hz, "console_nice": console_nice,
            "results": results, "medians": medians, "verdicts": verdicts}


def _median(values):
    values = [v for v in values if v is not None]
    return round(statistics.median(values), 2) if values else None


def table(r: dict) -> str:
    lines = [f"{'median of ' + str(r['rounds']) + ' paced demos of ' + format(r['seconds'], 'g') + ' s':34s}"
             + "".join(f"{c:>14s}" for c in CONDITIONS)]
    for key, label in METRICS:
        cells = [r["medians"][c][key] for c in CONDITIONS]
        lines.append(f"{label:34s}" + "".join(f"{'-' if v is None else format(v, 'g'):>14s}" for v in cells))
    lines.append(f"{'timing held':34s}" + "".join(
        f"{sum(v == 'held' for v in r['verdicts'][c])}/{len(r['verdicts'][c])}".rjust(14) for c in CONDITIONS))
    return "\n".join(lines)


def figure(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("deadline_misses", "deadline misses"), ("rtt_p99_us", "round trip p99 (µs)"),
            ("compute_p99_us", "compute p99 (µs)"), ("e_M_x_um", "e_M x (µm)")]
    fig, axes = plt.subplots(1, len(keys), figsize=(13, 3.4))
    for ax, (key, label) in zip(axes, keys):
        data = [[x[key] for x in r["results"] if x["condition"] == c] for c in CONDITIONS]
        ax.boxplot(data, tick_labels=list(CONDITIONS), showfliers=True)
        for i, values in enumerate(data, start=1):
            ax.plot([i] * len(values), values, "o", ms=3, alpha=.6)
        if key in ("deadline_misses", "e_M_x_um"):  # a host pause spoils one run by orders of magnitude
            ax.set_yscale("log")
        ax.set_title(label, fontsize=10)
        ax.tick_params(axis="x", labelsize=8)
    fig.suptitle(f"a paced demo of {r['seconds']:g} s, {r['rounds']} rounds each: without the console, with the "
                 "console process, with the console and a page open (headless Chromium)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
