"""Peak memory of a run's processes against its length (``tools/memory-by-length``, docs/long_runs.md).

A command is run; every ``sample_s`` each process of its tree is read from ``/proc``: its peak resident
set (``VmHWM``, the kernel's own high-water mark, file-backed pages of the signal log included) and its
anonymous and file-backed resident memory now. A process is named by its role (controller, drive,
recorder) from its command line, so that each role's peak is compared across lengths.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

ROLES = (("firmware_sim", "drive"), ("firmware-sim", "drive"), ("can.logger", "recorder"),
         ("recorder", "recorder"), ("hilservo", "controller"))


def _status(pid: int) -> dict[str, int]:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmHWM", "RssAnon", "RssFile"):
                out[key] = int(value.split()[0])  # KiB
    except OSError:
        pass
    return out


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            tree.setdefault(ppid, []).append(int(entry))
    return tree


def role_of(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "?"
    return next((role for key, role in ROLES if key in cmd), cmd.split(" ")[0].rsplit("/", 1)[-1] or "?")


def peak_memory(cmd: list[str], sample_s: float = 0.5, cwd: Path | None = None) -> dict:
    """Run ``cmd`` to its end; per role, the largest ``VmHWM`` seen (MiB), and the anonymous and file
    resident memory at that sample; with the exit code and the wall time."""
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peaks: dict[str, dict] = {}
    while proc.poll() is None:
        tree, todo, seen = _children(), [proc.pid], []
        while todo:
            pid = todo.pop()
            seen.append(pid)
            todo.extend(tree.get(pid, []))
        for pid in seen:
            st = _status(pid)
            if "VmHWM" not in st:
                continue
            role = role_of(pid)
            if st["VmHWM"] > peaks.get(role, {}).get("peak_mib", 0) * 1024:
                peaks[role] = {"peak_mib": round(st["VmHWM"] / 1024, 1), "anon_mib": round(st["RssAnon"] / 1024, 1),
                               "file_mib": round(st["RssFile"] / 1024, 1)}
        time.sleep(sample_s)
    _, err = proc.communicate()
    return {"exit_code": proc.returncode, "wall_s": round(time.monotonic() - t0, 1), "roles": peaks,
            "stderr": err.strip().splitlines()[-3:]}
