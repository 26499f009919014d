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
import resource

MCL_CURRENT, MCL_FUTURE = 1, 2
SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}.get(os.uname().machine)
SHORT_SLICE_US = 100  # the least slice a SCHED_OTHER task may ask for (Linux clamps to 0.1-100 ms)
CONTROLLER_PRIORITY = 80  # the controller's loop: SCHED_FIFO 80
DRIVE_PRIORITY = 0  # the emulated drive's: SCHED_OTHER at nice -20, with the short slice (it may poll a CPU)
_saved: list[dict] = []  # what enter() changed, for leave()
_blas_limits: list = []  # the BLAS thread limits enter() set, for leave()


class _SchedAttr(ctypes.Structure):
    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32), ("sched_flags", ctypes.c_uint64),
                ("sched_nice", ctypes.c_int32), ("sched_priority", ctypes.c_uint32),
                ("sched_runtime", ctypes.c_uint64), ("sched_deadline", ctypes.c_uint64),
                ("sched_period", ctypes.c_uint64), ("sched_util_min", ctypes.c_uint32),
                ("sched_util_max", ctypes.c_uint32)]


def threads() -> list[int]:
    """The thread IDs of this process (Linux: /proc/self/task), or [0] (the calling thread) elsewhere."""
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except (OSError, ValueError):
        return [0]


def request_slice(slice_us: float, nice: int = -20, tid: int = 0) -> bool:
    """SCHED_OTHER at ``nice`` with a requested slice of ``slice_us`` (``sched_setattr``'s ``sched_runtime``),
    for thread ``tid`` (0: the calling thread); ``slice_us`` 0 gives the kernel's default slice back.

    Under EEVDF (Linux 6.6 on) a woken task preempts the running one only if its virtual deadline is
    earlier, and a task's deadline is its slice ahead: at the default slice a busy program on the same CPU
    runs on for up to a slice (about 1.4 ms here) before a woken drive gets the CPU, even at nice -20. A
    short slice (Linux 6.12 on) makes the woken task preempt at once. It stays SCHED_OTHER, so it can never
    starve the kernel or the other program. False where the kernel or the platform does not take it."""
    if SYS_SCHED_SETATTR is None:
        return False
    attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=os.SCHED_OTHER, sched_nice=nice,
                      sched_runtime=int(slice_us * 1000))
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.syscall(SYS_SCHED_SETATTR, tid, ctypes.byref(attr), 0) == 0
    except (OSError, AttributeError):
        return False


def enter(priority: int = CONTROLLER_PRIORITY, cpu: int | None = None, lock_memory: bool = True,
          slice_us: float | None = None) -> dict:
    """``priority`` > 0: SCHED_FIFO at that priority. 0: SCHED_OTHER at nice -20, for a loop that polls a
    whole CPU (SCHED_FIFO would be throttled to 95 % of each second: a 50 ms stall every second); with
    ``slice_us``, that slice requested as well (``request_slice``).

    Linux schedules threads, and policy, nice, slice and affinity are each a thread's own: every thread of
    the process gets them (``threads``), not only the caller. A helper thread left at nice 0 (the drive's
    truth writer, a library's worker) holds the GIL the loop needs while a busy program on the same CPU
    runs instead of it: the loop then waits behind that program, whatever its own priority (measured:
    stalls of the emulated drive up to 0.9 s with a busy loop on its CPU). Threads started later inherit
    the settings from the thread that starts them."""
    report: dict = {"blas_threads": _one_blas_thread()}
    _saved.append(_current())
    tids = threads()
    report["threads"] = len(tids)
    try:
        for tid in tids:
            if priority > 0:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            else:
                os.setpriority(os.PRIO_PROCESS, tid, -20)
        report["sched"] = f"SCHED_FIFO {priority}" if priority > 0 else "SCHED_OTHER nice -20"
    except (AttributeError, PermissionError, OSError) as exc:
        report["sched"] = f"default ({type(exc).__name__})"
    if priority <= 0 and slice_us is not None:
        applied = [request_slice(slice_us, tid=tid) for tid in tids]  # every thread, no short circuit
        ok = all(applied)
        report["slice_us"] = slice_us if ok else None
        if ok:
            report["sched"] += f", slice {slice_us:g} us"
    if cpu is not None:
        try:
            available = os.sched_getaffinity(0)
            if cpu in available and len(available) > 1:
                for tid in tids:
                    os.sched_setaffinity(tid, {cpu})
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


def _one_blas_thread() -> int | None:
    """Limit BLAS (OpenBLAS, MKL) to one thread before the loop's priority and CPU are set: a library's
    worker threads may never run beside a SCHED_FIFO loop pinned to one CPU, and the call that waits for
    them never returns (scipy's expm in a ZPETC design did, inside ``hilservo bench``). The runs' linear
    algebra is tiny; one thread costs it nothing. Returns the limit in effect, None without threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    _blas_limits.append(threadpool_limits(1))
    return 1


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
    """Undo the latest ``enter`` for every thread: the garbage collector, the scheduling policy, nice, the
    slice, the CPU affinity and the memory lock."""
    gc.enable()
    gc.unfreeze()
    if _blas_limits:
        _blas_limits.pop().restore_original_limits()
    saved = _saved.pop() if _saved else {}
    for tid in threads():
        try:
            os.sched_setscheduler(tid, saved.get("policy", os.SCHED_OTHER), saved.get("param", os.sched_param(0)))
        except (AttributeError, OSError):
            pass
        if saved.get("policy", os.SCHED_OTHER) == os.SCHED_OTHER and "nice" in saved:
            request_slice(0, saved["nice"], tid)  # the kernel's default slice back
        for restore in (lambda t=tid: os.setpriority(os.PRIO_PROCESS, t, saved["nice"]),
                        lambda t=tid: os.sched_setaffinity(t, saved["affinity"])):
            try:
                restore()
            except (AttributeError, KeyError, OSError):
                pass
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).munlockall()
    except (OSError, AttributeError):
        pass


PROC_STAT_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def cpu_seconds(cpu: int | None = None) -> dict[str, float] | None:
    """Seconds ``cpu`` (None: all CPUs together) has spent in each state of /proc/stat (``PROC_STAT_FIELDS``:
    ``steal`` is the time the hypervisor ran something else while this CPU had work), or None elsewhere."""
    name = "cpu" if cpu is None else f"cpu{cpu}"
    try:
        with open("/proc/stat") as fh:
            for line in fh:
                fields = line.split()
                if fields[0] == name:
                    tick = os.sysconf("SC_CLK_TCK")
                    return {key: int(v) / tick for key, v in zip(PROC_STAT_FIELDS, fields[1:])}
    except (OSError, ValueError):
        pass
    return None


def cpu_steal_seconds(cpu: int | None) -> float | None:
    times = cpu_seconds(cpu)
    return None if times is None else times.get("steal")


class Preemptions:
    """What took this process's CPU away over an interval: other tasks (involuntary context switches) and
    the hypervisor (steal time of its CPU); ``report()`` gives both since construction."""

    def __init__(self, cpu: int | None):
        self.cpu = cpu
        self.steal0 = cpu_steal_seconds(cpu)
        self.switches0 = resource.getrusage(resource.RUSAGE_SELF).ru_nivcsw

    def report(self) -> dict:
        steal = cpu_steal_seconds(self.cpu)
        return {"involuntary_switches": resource.getrusage(resource.RUSAGE_SELF).ru_nivcsw - self.switches0,
                "cpu": self.cpu,
                "steal_ms": None if steal is None or self.steal0 is None else round((steal - self.steal0) * 1e3, 1)}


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
    hypervisor exit: a sleep-then-spin loop overshoots its deadline far less often with a SCHED_IDLE
    poller on its CPU. The pollers run only when nothing else can, and exit with their parent.

    In the full rig, though (a polling drive already keeps the other vCPU busy), both vCPUs busy made the
    host preempt them more often, and deadline misses rose (docs/measurements.md). So it is off by default
    (``--idle-poll`` turns it on).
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
