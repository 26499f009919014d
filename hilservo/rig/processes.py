"""Child processes of a run: the emulated drive and the bus recorder, started and stopped cleanly.

A child dies with its parent, also when the parent is SIGKILLed: it asks the kernel for SIGHUP at its
parent's death (``PR_SET_PDEATHSIG``), and firmware-sim answers that signal as a drive answers a lost
master (outputs zeroed, FAULT, the truth row written, exit); the recorder flushes its log and exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hilservo.shared.pacing import Pacing
from hilservo.shared.transport import BusSpec

if TYPE_CHECKING:
    from hilservo.analysis.summary import LogFigures

PR_SET_PDEATHSIG = 1
_LIBC: ctypes.CDLL | None
try:
    _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
except OSError:  # not Linux: no parent-death signal; stop() still ends the children
    _LIBC = None


def _die_with(parent: int, cpu: int | None):
    """The child's first act (between fork and exec): SIGHUP when ``parent`` dies, pinned to ``cpu``."""
    def setup() -> None:
        if _LIBC is not None and hasattr(_LIBC, "prctl"):
            _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGHUP)
            if os.getppid() != parent:  # the parent died before the request took effect
                os.kill(os.getpid(), signal.SIGHUP)
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
    return setup


class ChildError(Exception):
    """A child process did not start or stopped with an error; the message is one line."""


class Child:
    """A Python module run as a child process that prints one line containing ``ready`` when listening.

    ``wait=False``: return once it is started; ``wait_ready()`` then waits for that line, so that another
    process starts meanwhile (each takes a second or two to import what it runs)."""

    def __init__(self, name: str, module: str, args: list[str], ready_timeout_s: float = 120.0,
                 cpu: int | None = None, wait: bool = True):
        self.name = name
        self.ready_timeout_s = ready_timeout_s
        self.ready_line: str | None = None
        self.proc = subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1,
                                     preexec_fn=_die_with(os.getpid(), cpu))  # noqa: PLW1509 (prctl, affinity)
        if wait:
            self.wait_ready()

    def wait_ready(self, beside: subprocess.Popen | None = None) -> None:
        """Until it printed its ``ready`` line (at once if it did); ChildError if it exits or times out first.
        ``beside``: a process started meanwhile, killed too if this one never gets ready."""
        try:
            self._wait_ready()
        except BaseException:
            if beside is not None:
                beside.kill()
                beside.wait()
            raise

    def _wait_ready(self) -> None:
        if self.ready_line is not None:
            return
        end = time.monotonic() + self.ready_timeout_s
        stdout, stderr = self.proc.stdout, self.proc.stderr
        assert stdout is not None and stderr is not None  # both are pipes (__init__)
        while time.monotonic() < end:
            ready, _, _ = select.select([stdout], [], [], 0.1)
            if ready:
                line = stdout.readline()
                if "ready" in line:
                    self.ready_line = line.strip()
                    return
            if self.proc.poll() is not None:
                err = stderr.read().strip().splitlines()
                raise ChildError(f"{self.name} exited with code {self.proc.returncode}: "
                                 f"{err[-1] if err else 'no message'}")
        self.proc.kill()
        raise ChildError(f"{self.name} did not get ready within {self.ready_timeout_s:g} s")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> tuple[int, str, str]:
        """SIGTERM, wait, collect output; SIGKILL if it does not stop."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return self.proc.returncode, out, err


def start_drive(spec: BusSpec, scenario: str | None, clock: Pacing, truth: Path | None,
                cpu: int | None = None, extra: list[str] | None = None, wait: bool = True) -> Child:
    args = spec.cli_args() + ["--clock", clock.value]
    if scenario:
        args += ["--scenario", scenario]
    if truth is not None:
        args += ["--truth", str(truth)]
    args += ["--cpu", str(-1 if cpu is None else cpu)]
    return Child("firmware-sim", "firmware_sim", args + (extra or []), wait=wait)


def start_recorder(spec: BusSpec, out: Path, keep=None, period_s: float | None = None) -> Child:
    """The recorder is pinned nowhere: it runs in whatever time the loops leave on either CPU. On the
    controller's CPU alone (where a polling SCHED_FIFO controller leaves it a sixth of the CPU) it fell
    behind the paced bus and lost frames; beside the drive it takes none of the drive's time, which runs
    with the short slice and so preempts it at once (``scheduling.request_slice``). ``keep``: the run's
    keep policy, which the log follows too (``hilservo.bus.kept_log``), with the run's ``period_s``."""
    args = spec.cli_args() + ["--out", str(out)]
    if keep is not None and keep.describe()["policy"] != "all":
        from hilservo.shared.protocol import default_protocol

        args += ["--keep", json.dumps(keep.describe()), "--sync-id", hex(default_protocol().sync.frame_id)]
        args += [] if period_s is None else ["--period-s", repr(period_s)]
    return Child("bus recorder", "hilservo.bus.recorder", args)


def start_keeper(npy: Path, keep, period_s: float, pass_cycles: int) -> Child | None:
    """A keep policy's keeper (``hilservo.analysis.keep``) beside a bus run, pinned nowhere like the
    recorder; None for a policy that keeps every row."""
    from hilservo.analysis.keep import KeepAll

    if isinstance(keep, KeepAll):
        return None
    return Child("log keeper", "hilservo.analysis.keep",
                 ["--npy", str(npy), "--policy", json.dumps(keep.describe()), "--period-s", repr(period_s),
                  "--pass-cycles", str(pass_cycles), "--result", str(_keeper_result(npy))])


def _keeper_result(npy: Path) -> Path:
    return npy.with_name(".keeper.pickle")


def stop_keeper(keeper: Child, npy: Path) -> tuple[dict, LogFigures]:
    """Stop the keeper once the loop wrote its last row; (its report, the run's ``LogFigures``)."""
    import pickle

    code, _, err = keeper.stop(timeout_s=120.0)
    path = _keeper_result(npy)
    if code != 0 or not path.exists():
        lines = err.strip().splitlines()
        raise ChildError(f"log keeper exited with code {code}: {lines[-1] if lines else 'no message'}")
    with open(path, "rb") as fh:
        result = pickle.load(fh)
    path.unlink()
    return result["report"], result["figures"]


def stop_recorder(recorder: Child) -> dict:
    """Stop the recorder; its report: ``frames`` written to bus.log and the ``kernel_drops`` of its socket
    (None where the kernel does not say), and ``whole`` (no drops known), or {} if it printed none."""
    _, stdout, _ = recorder.stop()
    for line in reversed(stdout.splitlines()):
        if line.startswith("hilservo-recorder: stopped "):
            try:
                report = json.loads(line.split("stopped ", 1)[1])
            except json.JSONDecodeError:
                break
            # every frame of the run on disk: none dropped by the kernel, no segment by a keep policy
            report["whole"] = not report.get("kernel_drops") and not report.get("kept", {}).get("dropped_segments")
            return report
    return {}


def drive_report(stdout: str) -> dict:
    """The JSON report firmware-sim prints when it stops."""
    for line in reversed(stdout.splitlines()):
        if line.startswith("firmware-sim: stopped "):
            try:
                return json.loads(line.split("stopped ", 1)[1])
            except json.JSONDecodeError:
                break
    return {}


def cpu_plan() -> tuple[int | None, int | None]:
    """(drive CPU, controller CPU): separate CPUs when there are two or more, else no pinning."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return None, None
    return (cpus[0], cpus[-1]) if len(cpus) >= 2 else (None, None)
