"""How a process that loaded a library whose exit code must not run ends (standard library only, so the plant
may say so without importing the bus)."""

from __future__ import annotations

import atexit
import os
import sys

_NATIVE_EXIT_UNSAFE: set[str] = set()  # what was loaded: one entry per library, however many instances


def skip_native_exit(reason: str) -> None:
    """This process loaded a library whose exit code corrupts the heap (a PythonFMU's: its C++ statics are
    destroyed after the interpreter they point into); ``finish`` ends it without that code."""
    _NATIVE_EXIT_UNSAFE.add(reason)


def finish(code: int) -> int:
    """``code`` back to the caller, or, after ``skip_native_exit``: Python's exit functions, the streams
    flushed, then ``os._exit(code)``, so no C library's exit code runs (glibc aborted such a process after
    its work now and then: "corrupted double-linked list")."""
    if not _NATIVE_EXIT_UNSAFE:
        return code
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
