"""Another program keeping a CPU busy, as a compiler or a browser tab would: a plain Python busy loop.

``CpuHog(cpu)`` runs one as a child process pinned to ``cpu`` (None: wherever the kernel puts it) at the
default scheduling, for the life of the ``with`` block; it dies with its parent.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

_LOOP = """
import ctypes
try:
    ctypes.CDLL("libc.so.6").prctl(1, 15)  # PR_SET_PDEATHSIG, SIGTERM: die with the parent
except OSError:
    pass
while True:
    pass
"""


class CpuHog:
    def __init__(self, cpu: int | None):
        self.cpu = cpu
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> CpuHog:
        self.proc = subprocess.Popen([sys.executable, "-c", _LOOP])
        if self.cpu is not None:  # pinned before this returns: the loop never runs elsewhere
            os.sched_setaffinity(self.proc.pid, {self.cpu})
        return self

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(5)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid


def parse_hog(text: str) -> int | None:
    """``--hog CPU``: a CPU number, or ``any`` for an unpinned loop."""
    if text == "any":
        return None
    cpu = int(text)
    if cpu not in os.sched_getaffinity(0):
        raise ValueError(f"--hog {text}: this process may use CPUs {sorted(os.sched_getaffinity(0))} only")
    return cpu
