"""A child process run as ``subprocess.run(..., capture_output=True, text=True, timeout=...)`` does, but one
that outlives its timeout is sent SIGABRT first, with Python's faulthandler on, so the failure shows where each
of its threads stood, not only that it ran too long."""

from __future__ import annotations

import os
import signal
import subprocess


def run(cmd: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    env = {**(kwargs.pop("env", None) or os.environ), "PYTHONFAULTHANDLER": "1"}
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                          **kwargs) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            try:
                out, err = proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
            raise AssertionError(f"{' '.join(cmd[:4])} ...: still running after {timeout:g} s; where it stood:\n"
                                 f"{err[-6000:]}") from None
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
