"""Real-time settings for a cycle loop: SCHED_FIFO, CPU affinity, mlockall and a quiet garbage collector.

Each is tried and falls back gracefully (non-root, containers, other OSes); ``enter`` reports what took
effect, and that report goes into ``summary.json``. ``leave`` restores what ``enter`` changed, the CPU
affinity included: a process that ran one real-time loop (a test, a notebook) must not stay pinned, or
the children it starts next inherit one CPU and their loops share it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

MCL_CURRENT, MCL_FUTURE = 1, 2
_saved: list[dict] = []  # what enter() changed, for leave()


def enter(priority: int = 80, cpu: int | None = None, lock_memory: bool = True) -> dict:
    """``priority`` > 0: SCHED_FIFO at that priority. 0: SCHED_OTHER at nice -20, for a loop that polls a
    whole CPU (SCHED_FIFO would be throttled to 95 % of each second: a 50 ms stall every second)."""
    report: dict = {}
    _saved.append(_current())
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report["sched"] = f"SCHED_FIFO {priority}"
        except (AttributeError, PermissionError, OSError) as exc:
            report["sched"] = f"default ({type(exc).__name__})"
    else:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -20)
            report["sched"] = "SCHED_OTHER nice -20"
        except (AttributeError, PermissionError, OSError) as exc:
            report["sched"] = f"default ({type(exc).__name__})"
    if cpu is not None:
        try:
            available = os.sched_getaffinity(0)
            if cpu in available and len(available) > 1:
                os.sched_setaffinity(0, {cpu})
            report["cpus"] = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            report["cpus"] = None
    if lock_memory:
        report["mlockall"] = _mlockall()
    gc.collect()
    gc.freeze()
    gc.disable()
    report["gc"] = "frozen and disabled during the loop"
    return report


def _current() -> dict:
    state = {}
    for key, get in (("affinity", lambda: os.sched_getaffinity(0)),
                     ("nice", lambda: os.getpriority(os.PRIO_PROCESS, 0)),
                     ("policy", lambda: os.sched_getscheduler(0)), ("param", lambda: os.sched_getparam(0))):
        try:
            state[key] = get()
        except (AttributeError, OSError):
            pass
    return state


def leave() -> None:
    """Undo the latest ``enter``: the garbage collector, the scheduling policy, nice, the CPU affinity and
    the memory lock."""
    gc.enable()
    gc.unfreeze()
    saved = _saved.pop() if _saved else {}
    try:
        os.sched_setscheduler(0, saved.get("policy", os.SCHED_OTHER), saved.get("param", os.sched_param(0)))
    except (AttributeError, OSError):
        pass
    for restore in (lambda: os.setpriority(os.PRIO_PROCESS, 0, saved["nice"]),
                    lambda: os.sched_setaffinity(0, saved["affinity"])):
        try:
            restore()
        except (AttributeError, KeyError, OSError):
            pass
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).munlockall()
    except (OSError, AttributeError):
        pass


def _mlockall() -> bool:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0
    except (OSError, AttributeError):
        return False


_POLLER_CODE = """
import os, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
try:
    os.sched_setaffinity(0, {cpu})
except OSError:
    pass
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
n = 0
while True:
    n += 1
    if n == 200000:
        n = 0
        if os.getppid() != parent:
            break
"""


class IdlePoller:
    """Keep the CPUs busy at SCHED_IDLE while a real-time run is on: the user-space form of the kernel's
    ``idle=poll``.

    On a virtual machine an idle vCPU halts, and waking it (a timer expiring, a frame arriving) costs a
    hypervisor exit: measured here, a 0.4 ms sleep-then-spin loop at SCHED_FIFO overshot its deadline by
    more than 300 us 60 times in 10 s (worst 9 ms) with idle CPUs, and never (worst 121 us) with a
    SCHED_IDLE poller on its CPU. The pollers run only when nothing else can, and exit with their parent.

    In the full rig, though (a polling drive already keeps the other vCPU busy), both vCPUs busy made the
    host preempt them for ~8.6 ms slices more often: deadline misses rose from 0.05 % to 0.7 % in the same
    bench. So it is off by default (``--idle-poll`` turns it on).
    """

    def __init__(self, enabled: bool = True, cpus: list[int] | None = None):
        self.enabled = enabled and hasattr(os, "SCHED_IDLE")
        self.cpus = cpus
        self.procs: list = []

    def __enter__(self) -> IdlePoller:
        if self.enabled:
            import subprocess
            import sys

            for cpu in self.cpus if self.cpus is not None else sorted(os.sched_getaffinity(0)):
                self.procs.append(subprocess.Popen([sys.executable, "-c", _POLLER_CODE, str(cpu), str(os.getpid())]))
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            p.wait()
        self.procs.clear()
