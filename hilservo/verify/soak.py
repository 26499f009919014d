"""The soak: ``hilservo run --seconds N`` (paced, with its bus recorder) against a separately started
firmware-sim, for as long as an hour; what must stay flat and whole (``tools/soak``, docs/faults.md).

While it runs, every ``sample_s`` it reads each process's anonymous resident memory (``RssAnon``: the
memory-mapped signals.npy and the files' page cache are not the process's own) and its open file
descriptors from /proc; memory and descriptors are judged over the samples taken while the loop ran: the
controller's signals.npy grew both before and after them.
At the end it checks that

- bus.log holds every frame: as many SYNCs as the controller's cycles, an ENCODER for each answered one and
  a DAC_COMMAND for each command sent (the controller's own counts), or, if the recorder fell further behind
  than its receive buffer holds, the frames missing are no more than the kernel says it dropped;
- truth.csv has one whole row a drive cycle, numbered without a gap, and signals.npy one a controller cycle;
- both processes' records replay to what they logged, every command the drive applied the controller's
  (``hilservo.verify.records``): a drift of either side, or of the bus between them, is a problem there;
- the run's deterministic twin (the same circles direct) tracks its last circle as its first;
- the counters add up: the drive's cycles are the controller's, and its deadline misses the controller's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from firmware_sim.scenario import default_scenario
from hilservo.console.live import RunFolder
from hilservo.loop.signal_log import INDEX, blocks
from hilservo.motion.trajectory import repeated
from hilservo.rig.experiment import ControllerConfig, paper_circle
from hilservo.rig.processes import cpu_plan, drive_report, start_drive
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import BusSpec
from hilservo.verify import records


def proc_sample(pid: int) -> tuple[int, int]:
    """(RssAnon in KiB, open file descriptors) of process ``pid``; (-1, -1) once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            rss = next(int(line.split()[1]) for line in fh if line.startswith("RssAnon:"))
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration):
        return -1, -1


def _child(pid: int, module: str) -> int:
    """The PID of ``pid``'s child process that runs ``module``, or -1 while there is none."""
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as fh:
                for child in fh.read().split():
                    with open(f"/proc/{child}/cmdline", "rb") as cmd:
                        if module.encode() in cmd.read():
                            return int(child)
    except OSError:
        pass
    return -1


def count_frames(log: Path) -> dict[int, int]:
    """Frames per ID in a candump-format log, streamed (an hour is tens of millions of lines)."""
    counts: dict[int, int] = {}
    with open(log) as fh:
        for line in fh:
            fields = line.split(" ", 3)
            if len(fields) >= 3:
                fid = int(fields[2].split("#", 1)[0], 16)
                counts[fid] = counts.get(fid, 0) + 1
    return counts


def truth_rows(path: Path) -> dict:
    """Rows of truth.csv, whether every row is whole and the cycles are numbered without a gap."""
    rows, gaps, broken, columns = 0, 0, 0, 0
    with open(path) as fh:
        columns = len(fh.readline().split(","))
        previous = -1
        for line in fh:
            fields = line.rstrip("\n").split(",")
            if len(fields) != columns:
                broken += 1
                continue
            cycle = int(fields[0])
            gaps += cycle != previous + 1
            previous = cycle
            rows += 1
    return {"rows": rows, "broken_rows": broken, "numbering_gaps": gaps}




def log_circles(npy: Path, cycles: int, n: int) -> tuple[int, int, list[list[float]]]:
    """Of the controller's ``signals.npy`` (every row kept): the commands it sent in its first ``cycles``
    (the cycles with their counts), the rows written, and e_M per axis (um) of each whole circle of ``n``
    cycles, read a block at a time (``signal_log.blocks``): a log of any length in bounded memory."""
    data = np.load(npy, mmap_mode="r")
    whole = cycles // n
    peaks = np.full((whole, 2), np.nan)
    sent = written = first = 0
    for block in blocks(data):
        rows = np.arange(first, first + len(block))
        written += int(np.sum(block[:, INDEX["cycle"]] == rows))
        sent += int(np.sum(block[rows < cycles, INDEX["enc_ok"]] == 1.0))
        errors = np.abs(block[:, [INDEX["e_x_m"], INDEX["e_y_m"]]])
        for j in range(first // n, min(whole, -(-(first + len(block)) // n))):
            part = errors[max(0, j * n - first):(j + 1) * n - first]
            peaks[j] = np.fmax(peaks[j], np.nanmax(part, axis=0, initial=-np.inf))
        first += len(block)
    peaks[np.isneginf(peaks)] = np.nan  # a circle without a count, as nanmax of it gave
    return sent, written, [[round(float(v) * 1e6, 3) for v in peak] for peak in peaks]


def _e_max_um(errors: np.ndarray) -> list[float]:
    """e_M per axis over the cycles that had their encoder counts (a missed one has no error: NaN)."""
    return [round(float(np.nanmax(np.abs(errors[:, a]))) * 1e6, 3) for a in (0, 1)]


RECORDS_JUDGED_UP_TO_S = 600.0  # the records judge holds both records and its twin in memory: 6.7 GB for 17 min


def soak(spec: BusSpec, out: Path, seconds: float, sample_s: float = 5.0, mode: Pacing = Pacing.PACED,
         judge_records: bool | None = None) -> dict:
    """Run the soak (module docstring); its record, also written to ``out/soak.json``. ``judge_records``
    (default: for runs up to ``RECORDS_JUDGED_UP_TO_S``): judge both records (``hilservo.verify.records``);
    without, the twin's circles come from a direct run's per-pass indexes (``--keep recent``)."""
    out.mkdir(parents=True, exist_ok=True)
    drive_cpu, _ = cpu_plan()
    drive = start_drive(spec, None, mode, out / "truth.csv", drive_cpu, [], wait=False)
    t0 = time.monotonic()
    ctl = subprocess.Popen([sys.executable, "-m", "hilservo", "run", "--clock", mode.value, "--seconds", repr(seconds),
                            "--out", str(out / "controller"), *spec.cli_args()],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    drive.wait_ready(beside=ctl)  # the two started side by side: the controller's ENABLE waits for it
    pids = {"controller": ctl.pid, "drive": drive.proc.pid, "recorder": -1}  # the run's own recorder, its child
    signals = RunFolder(out / "controller")  # its rows, read from the pages the controller writes
    samples: list[dict] = []
    try:
        while ctl.poll() is None:
            if pids["recorder"] < 0:
                pids["recorder"] = _child(ctl.pid, "hilservo.bus.recorder")
            samples.append({"t_s": round(time.monotonic() - t0, 1), "rows": signals.rows(),
                            **{name: proc_sample(pid) for name, pid in pids.items()}})
            try:
                ctl.wait(sample_s)
            except subprocess.TimeoutExpired:
                pass
        _, stderr = ctl.communicate()
    finally:
        code, drive_stdout, _ = drive.stop()
    wall_s = time.monotonic() - t0
    s = json.loads((out / "controller" / "summary.json").read_text())
    report = drive_report(drive_stdout)
    cycles = s["timing"]["cycles"]
    p = default_protocol()
    frames = count_frames(out / "controller" / "bus.log")
    n = paper_circle().cycles
    whole = cycles // n
    sent, signals_rows, circles = log_circles(out / "controller" / "signals.npy", cycles, n)
    first, last = circles[0], circles[-1]
    truth = truth_rows(out / "truth.csv")
    traj = repeated(paper_circle(), seconds)
    judged_records: dict
    if seconds <= RECORDS_JUDGED_UP_TO_S if judge_records is None else judge_records:
        judged = records.judge(out / "controller", out / "truth.csv", ControllerConfig(), default_scenario(), traj,
                               mode)
        twin = [_e_max_um(part) for part in _twin_circles(judged.twin_signals, n, whole)]
        judged_records = {"judged": True, "problems": judged.problems, **judged.figures}
    else:
        twin = _twin_passes(traj, out / "twin")
        judged_records = {"judged": False, "problems": [],
                          "why": f"longer than {RECORDS_JUDGED_UP_TO_S:g} s: the records judge holds both records "
                                 "and its twin whole in memory"}
    record = {
        "seconds": seconds, "wall_s": round(wall_s, 1), "mode": mode.value, "completed": s["completed"],
        "stop_reason": s["stop_reason"], "controller_exit_code": ctl.returncode, "drive_exit_code": code,
        "tracebacks": "Traceback" in stderr + drive_stdout,
        "cycles": cycles, "commands_sent": sent, "circles": whole,
        "frames": {"sync": frames.get(p.sync.frame_id, 0), "encoder": frames.get(p.encoder.frame_id, 0),
                   "dac_command": frames.get(p.dac.frame_id, 0), "drive_state": frames.get(p.drive_state.frame_id, 0),
                   "total": sum(frames.values())},
        "bus_log": s.get("bus_log", {}),
        "signals_rows": signals_rows,
        "truth": truth,
        "drive": {"cycles": report.get("cycles"), "deadline_misses": report.get("drive", {}).get("deadline_misses"),
                  "stale_commands": report.get("drive", {}).get("stale_commands"),
                  "foreign_frames": report.get("own_ids", {}).get("foreign_frames")},
        "controller": {"deadline_misses": s["timing"]["deadline_misses"],
                       "encoder_timeouts": s["counters"].get("encoder_timeouts"),
                       "foreign_frames": s.get("own_ids", {}).get("foreign_frames")},
        "e_max_um_first_circle": first, "e_max_um_last_circle": last,
        "records": judged_records,
        "twin_e_max_um_first_circle": twin[0], "twin_e_max_um_last_circle": twin[-1],
        "counters_add_up": bool(report.get("cycles") == cycles
                                and report.get("drive", {}).get("deadline_misses") == s["timing"]["deadline_misses"]),
        "drive_report": report, "controller_timing": s["timing"],
        "controller_timing_verdict": s.get("timing_verdict", {}).get("verdict"),
        "coasting_cycles_at_the_end": _trailing_misses(out / "truth.csv"),
        "samples": samples,
    }
    cycling = _cycling(samples)
    record["memory_kib"] = {name: _flat([smp[name][0] for smp in cycling]) for name in pids}
    record["fds"] = {name: _flat([smp[name][1] for smp in cycling]) for name in pids}
    (out / "soak.json").write_text(json.dumps(record, indent=1))
    _figure(record, out / "soak.png")
    return record


def _trailing_misses(path: Path) -> int:
    """The drive's last enabled cycles without an applied command, in a row (the table held, then coasted),
    read a line at a time."""
    trailing = 0
    with open(path) as fh:
        names = fh.readline().rstrip("\n").split(",")
        state, on_time = names.index("state"), names.index("on_time")
        for line in fh:
            fields = line.rstrip("\n").split(",")
            if len(fields) == len(names) and fields[state] == "ENABLED":
                trailing = 0 if fields[on_time] == "1" else trailing + 1
    return trailing


def _twin_passes(traj, folder: Path) -> list[list[float]]:
    """e_M per axis (um) of every whole circle of the run's twin, direct, from its per-pass indexes: a run
    of any length, in bounded memory and disk (``KeepRecent``)."""
    from hilservo.analysis.keep import KeepRecent, read_passes
    from hilservo.rig.runs import run_direct

    run_direct(ControllerConfig(), default_scenario(), traj, out=folder,
               keep=KeepRecent(last_s=10.0, head_s=10.0, around_s=1.0))
    passes = read_passes(folder / "passes.csv")
    return [[round(float(p[f"e_max_{a}_um"]), 3) for a in "xy"] for p in passes
            if int(p["cycles"]) == traj.pass_cycles]


def _twin_circles(twin: np.ndarray, n: int, whole: int) -> list[np.ndarray]:
    errors = twin[:, [INDEX["e_x_m"], INDEX["e_y_m"]]]
    return [errors[j * n:(j + 1) * n] for j in range(whole)]


def _cycling(samples: list[dict]) -> list[dict]:
    """The samples taken while the loop ran: the controller's rows grew since the one before and grow again by
    the one after. Before, the processes start; after, the controller analyses its run and writes its files,
    which is not a leak (the drive's buffered truth.csv can still grow then)."""
    return [smp for before, smp, after in zip(samples, samples[1:], samples[2:])
            if before["rows"] < smp["rows"] < after["rows"]]


def _flat(values: list[int]) -> dict:
    """A sampled quantity after a warm-up tenth, its last and largest value since, and its growth: the
    largest since the warm-up less the value then (a leak grows it; the process closing at the end does not
    shrink it)."""
    values = [v for v in values if v >= 0]
    if not values:
        return {}
    warm = len(values) // 10
    start, peak = values[warm], max(values[warm:])
    return {"after_warmup": start, "last": values[-1], "max": peak, "growth": peak - start}


def _figure(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [smp["t_s"] / 60 for smp in record["samples"]]
    fig, (ax_m, ax_f) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for name in ("controller", "drive", "recorder"):
        base = record["memory_kib"].get(name, {}).get("after_warmup", 0)
        rss = [(smp[name][0] - base) / 1024 if smp[name][0] >= 0 else float("nan") for smp in record["samples"]]
        ax_m.plot(t, rss, label=f"{name} ({base / 1024:.0f} MiB after warm-up)")
        ax_f.plot(t, [smp[name][1] if smp[name][1] >= 0 else float("nan") for smp in record["samples"]], label=name)
    ax_m.set_ylabel("RssAnon change (MiB)")
    ax_m.set_ylim(-50, 50)
    ax_f.set_ylabel("open fds")
    ax_f.set_xlabel("minutes")
    ax_m.legend(loc="center right")
    ax_m.set_title(f"soak: {record['cycles']} cycles, {record['circles']} circles, e_M first/last "
                   f"{record['e_max_um_first_circle']}/{record['e_max_um_last_circle']} um")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
