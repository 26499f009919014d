"""What a run's numbers depend on: hilservo's version and a fingerprint of the model's code and data.

The fingerprint hashes every source and data file that decides a run's results: the laws, the motion, the
cycle loop, the analysis, the runs and experiment files, the protocol and its codes, the emulated machine
and its scenarios, and the DBC/EDS files. A sweep's resume key uses it, so results of different code are
never mixed, whatever the version string says (a development install keeps one version across edits).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.resources
from pathlib import Path

import firmware_sim
import hilservo

MODEL_PARTS = {  # package -> the parts of it (folders or files) whose bytes decide a run's results
    "hilservo": ("controllers", "motion", "loop", "analysis", "rig/experiment.py", "rig/runs.py", "rig/experiments",
                 "sweep/dotted.py", "sweep/worker.py", "shared/protocol.py", "shared/codes.py",
                 "shared/profiles.py", "shared/pacing.py", "shared/commands.py", "shared/cia402/objects.py",
                 "rt/clock.py", "__init__.py"),
    "firmware_sim": (".",),
}
SUFFIXES = (".py", ".toml", ".dbc", ".eds")


def _files() -> list[tuple[str, Path]]:
    roots = {"hilservo": Path(hilservo.__file__).parent, "firmware_sim": Path(firmware_sim.__file__).parent}
    found = []
    for package, parts in MODEL_PARTS.items():
        for part in parts:
            path = roots[package] / part
            for f in sorted(path.rglob("*")) if path.is_dir() else [path]:
                if f.suffix in SUFFIXES and "__pycache__" not in f.parts:
                    found.append((f"{package}/{f.relative_to(roots[package]).as_posix()}", f))
    dbc = Path(str(importlib.resources.files("hilservo.dbc")))
    found += [(f"dbc/{f.name}", f) for f in sorted(dbc.iterdir()) if f.suffix in SUFFIXES]
    return sorted(set(found))


@functools.cache
def model_fingerprint() -> str:
    """16 hex digits of SHA-256 over the model's files (name and bytes), computed once per process."""
    h = hashlib.sha256()
    for name, path in _files():
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]
