"""Child processes a test waits for, with Python's faulthandler on (``ENV``): one still running at its timeout
is sent SIGABRT first, so the failure shows where each of its threads stood, not only that it ran too long."""

from __future__ import annotations

import os
import signal
import subprocess

ENV = {**os.environ, "PYTHONFAULTHANDLER": "1"}


def communicate(proc: subprocess.Popen, timeout: float, what: str) -> tuple[str, str]:
    """``proc.communicate(timeout=...)``; past it, SIGABRT (then SIGKILL) and an AssertionError naming
    ``what`` with the child's stacks."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        raise AssertionError(f"{what}: still running after {timeout:g} s; where it stood:\n{err[-6000:]}") from None


def run(cmd: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)``, its timeout as above."""
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}  # the test's environment now, not at import
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kwargs) as proc:
        out, err = communicate(proc, timeout, " ".join(cmd[:4]) + " ...")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
