"""A long direct run under a keep policy, watched (``tools/day``, docs/long_runs.md): memory and disk
against time, the files whole, and the first pass of the path against the last.

``hilservo direct --seconds S --keep POLICY`` runs as a child; every ``sample_s`` its peak and current
resident memory (``VmHWM``, ``RssAnon``, ``RssFile``), the rows written (as the console reads them) and
the disk its folder takes (allocated blocks: the dropped rows are holes) are sampled. At the end the
files are checked whole: every kept row of ``signals.npy`` is the cycle its index says, ``signals.csv``
has one line a kept row, ``passes.csv`` one a pass; and the first and last passes, both kept at full rate,
are compared.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hilservo.analysis.keep import read_passes
from hilservo.console.live import RunFolder
from hilservo.loop.signal_log import INDEX, DroppedSpans, kept_blocks
from hilservo.verify.memory import _status


def disk_bytes(folder: Path) -> int:
    """What the files of ``folder`` take on disk (allocated blocks)."""
    return sum(p.stat().st_blocks * 512 for p in folder.iterdir() if p.is_file())


def watch(out: Path, seconds: float, keep: str, sample_s: float = 10.0, extra: list[str] | None = None) -> dict:
    """Run and watch (module docstring); the record, also written to ``out/day.json`` and drawn in
    ``out/day.png``."""
    out.mkdir(parents=True, exist_ok=True)
    run = out / "run"
    cmd = [sys.executable, "-m", "hilservo", "direct", "--seconds", f"{seconds:g}", "--keep", keep,
           "--out", str(run), *(extra or [])]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    folder = RunFolder(run)
    samples: list[dict] = []
    while proc.poll() is None:
        st = _status(proc.pid)
        if st:
            samples.append({"t_s": round(time.monotonic() - t0, 1), "rows": folder.rows(),
                            "hwm_mib": round(st.get("VmHWM", 0) / 1024, 1),
                            "anon_mib": round(st.get("RssAnon", 0) / 1024, 1),
                            "file_mib": round(st.get("RssFile", 0) / 1024, 1),
                            "disk_mb": round(disk_bytes(run) / 1e6, 1) if run.exists() else 0.0})
        try:
            proc.wait(sample_s)
        except subprocess.TimeoutExpired:
            pass
    _, stderr = proc.communicate()
    record = {"command": " ".join(cmd[1:]), "exit_code": proc.returncode, "wall_s": round(time.monotonic() - t0, 1),
              "stderr": stderr.strip().splitlines()[-3:], "samples": samples}
    if proc.returncode == 0:
        record.update(_judge(run))
    (out / "day.json").write_text(json.dumps(record, indent=1))
    if proc.returncode == 0:
        _figure(record, run, out / "day.png")
    return record


def _judge(run: Path) -> dict:
    s = json.loads((run / "summary.json").read_text())
    data = np.load(run / "signals.npy", mmap_mode="r")
    spans = DroppedSpans(run / "signals.npy")
    kept = 0
    for block in kept_blocks(data, spans, len(data)):
        kept += len(block)
    written = spans.end(data)
    csv_lines = sum(1 for _ in open(run / "signals.csv")) - 1
    passes = read_passes(run / "passes.csv")
    cycles = s["timing"]["cycles"]
    n = int(passes[1]["first_cycle"]) if len(passes) > 1 else cycles
    whole = (written == cycles and kept == s["keep"]["rows_kept"] == csv_lines
             and len(passes) == -(-cycles // n) and all(int(p["pass"]) == i for i, p in enumerate(passes)))
    first, last = passes[0], passes[-1] if int(passes[-1]["cycles"]) == n else passes[-2]
    keys = ("e_max_x_um", "l2_e_x_um", "e_max_y_um", "l2_e_y_um", "c_u_x", "c_u_y")
    _, errors = _first_and_last(data, n, int(last["pass"]))
    apart = max((float(np.max(np.abs(e1 - e0))) for e0, e1 in errors.values() if e0.size), default=0.0)
    return {"completed": s["completed"], "stability": s["stability"]["verdict"], "cycles": cycles,
            "plant_s": round(cycles * s["period_s"], 1), "axes": s["axes"], "keep": s["keep"],
            "files_whole": bool(whole), "rows_written": written, "rows_kept": kept, "signals_csv_rows": csv_lines,
            "passes": len(passes), "first_pass": {k: float(first[k]) for k in keys},
            "last_whole_pass": {"pass": int(last["pass"]), **{k: float(last[k]) for k in keys}},
            "first_last_max_difference_um": round(apart, 4),
            "disk_mb": round(disk_bytes(run) / 1e6, 1),
            "disk_by_file_mb": {p.name: round(p.stat().st_blocks * 512 / 1e6, 2) for p in sorted(run.iterdir())}}


def _first_and_last(data: np.ndarray, n: int, last: int) -> tuple[np.ndarray, dict]:
    """Time into the pass and, per axis, the errors (um) of pass 0 and pass ``last`` where both read counts."""
    first, final = (np.array(data[p * n:(p + 1) * n]) for p in (0, last))
    ok = (first[:, INDEX["enc_ok"]] == 1.0) & (final[:, INDEX["enc_ok"]] == 1.0)
    return first[ok, INDEX["t_s"]], {a: (first[ok, INDEX[f"e_{a}_m"]] * 1e6, final[ok, INDEX[f"e_{a}_m"]] * 1e6)
                                     for a in "xy"}


def _figure(record: dict, run: Path, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ((ax_m, ax_d), (ax_p, ax_e)) = plt.subplots(2, 2, figsize=(11, 7))
    smp = record["samples"]
    plant_h = [x["rows"] * 0.0004 / 3600 for x in smp]
    for key, label in (("hwm_mib", "peak (VmHWM)"), ("anon_mib", "anonymous"), ("file_mib", "file-backed")):
        ax_m.plot(plant_h, [x[key] for x in smp], label=label)
    ax_m.set_ylabel("MiB")
    ax_m.set_title("the run's memory")
    ax_m.legend()
    ax_d.plot(plant_h, [x["disk_mb"] for x in smp])
    ax_d.set_ylabel("MB on disk")
    ax_d.set_title("its folder on disk")
    passes = read_passes(run / "passes.csv")
    t_h = [float(p["t_s"]) / 3600 for p in passes]
    for a in "xy":
        ax_p.plot(t_h, [float(p[f"e_max_{a}_um"]) for p in passes], lw=0.8, label=f"e_M {a}")
        ax_p.plot(t_h, [float(p[f"l2_e_{a}_um"]) for p in passes], lw=0.8, label=f"L2[e] {a}")
    ax_p.set_ylabel("um")
    ax_p.set_title(f"every pass's indexes ({len(passes)} passes)")
    ax_p.legend(ncol=2, fontsize=8)
    for ax in (ax_m, ax_d, ax_p):
        ax.set_xlabel("plant time (h)")
        ax.grid(True, alpha=0.3)
    data = np.load(run / "signals.npy", mmap_mode="r")
    n = int(passes[1]["first_cycle"]) if len(passes) > 1 else len(data)
    last = record["last_whole_pass"]["pass"]
    t, errors = _first_and_last(data, n, last)
    for a, colour in (("x", "tab:blue"), ("y", "tab:orange")):
        e0, e1 = errors[a]
        ax_e.plot(t, e0, color=colour, lw=0.7, label=f"{a}, pass 0")
        ax_e.plot(t, e1, ":", color="k", lw=0.7, label=f"{a}, pass {last}")
    worst = record["first_last_max_difference_um"]
    ax_e.set_xlabel("time into the pass (s)")
    ax_e.set_ylabel("tracking error (um)")
    ax_e.set_title(f"pass 0 and pass {last}, every cycle ({worst:.3g} um apart at most)")
    ax_e.legend(fontsize=8)
    ax_e.grid(True, alpha=0.3)
    fig.suptitle(f"{record['plant_s'] / 3600:.3g} h of plant time in {record['wall_s'] / 60:.0f} min, "
                 f"keep: {record['keep']['policy']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
