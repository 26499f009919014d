"""ARC's gains changed while a run goes on, at a cycle boundary, bounded, and written into the run's record.

Only K (eq. 11's robust feedback, -K p) and Gamma (eq. 14's adaptation rate) can change safely mid-run: they
enter the law alone and are read afresh every step. The feedforward (ZPETC, designed from omega_n before
the run) and the DOB's filter are left as they are; their gains change between runs.

The request box is ``tuning.bin`` in the run's folder: 72 bytes that the controller maps and reads once
per cycle (one machine word; no system call, nothing allocated), and that a tuner (``hilservo console``)
writes (``Box``, ``request``)::

    int64   [0] request number (0-255, the tuner's)     [3] the last request taken   [4] at cycle
            [5] its status (1 applied, 2 refused)          [8] the loop: 0 not cycling yet, 1 cycling, 2 ended
    float64 [1] K / J requested  [2] Gamma / J requested  [6] K / J in effect  [7] Gamma / J in effect

The tuner writes the values, then the number; the controller, seeing a new number at the top of a cycle,
checks the values against ``LIMITS`` (again: the box is a file), applies them to both axes or refuses them,
keeps the event, and answers with [3]-[5]. A change is offered only while [8] is 1: before the first cycle
(the drive being enabled) or after the last, nothing would take it.
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import time
from pathlib import Path
from typing import Any

FILE = "tuning.bin"
EVENTS_FILE = "tuning.csv"  # every change taken, a line each as it is taken: a keep policy's events (keep.py)
EVENTS_HEADER = "cycle,t_s,k_per_j,gamma_per_j,status\n"
SIZE = 72
WAITING, CYCLING, ENDED = 0, 1, 2  # word [8]
APPLIED, REFUSED = 1, 2
# K / J_id and Gamma / J_id (the paper's 350 and 5000, Section V-C): bounds a change must stay in. Above
# 500 the loop chatters (direct, paper_xy: c_u 0.33 at 500, 0.49 at 550, 0.66 at 600; docs/console.md)
LIMITS = {"k_per_j": (25.0, 500.0), "gamma_per_j": (0.0, 20000.0)}


class LiveTuning:
    """The controller's side of the box: ``seq[0] != seen`` at the top of a cycle means ``apply(k)``."""

    def __init__(self, path: Path, laws, period_s: float):
        self.path, self.laws, self.period = path, list(laws), period_s
        self._map, self.seq, self.values = _mapped(path, create=True)
        jref = self.laws[0].gain_reference_j
        self.values[1] = self.values[6] = self.laws[0].k / jref
        self.values[2] = self.values[7] = self.laws[0].gamma / jref
        self.seen = 0
        self.events: list[dict] = []
        self.events_path = path.with_name(EVENTS_FILE)
        self.events_fh = open(self.events_path, "w")
        self.events_fh.write(EVENTS_HEADER)
        self.events_fh.flush()

    def cycling(self, on: bool) -> None:
        """The loop's first cycle is next (True), or it has ended (False)."""
        self.seq[8] = CYCLING if on else ENDED

    @staticmethod
    def for_laws(folder: Path, laws, period_s: float) -> LiveTuning | None:
        """A box for these laws if every one of them has ARC's K and Gamma, else None."""
        if not all(hasattr(law, "gain_reference_j") and hasattr(law, "k") and hasattr(law, "gamma")
                   for law in laws):
            return None
        try:
            return LiveTuning(folder / FILE, laws, period_s)
        except OSError:  # a filesystem that cannot map files shared (9p): the run goes on, untunable
            return None

    def apply(self, k: int) -> None:
        seq = self.seq[0]
        self.seen = seq
        k_per_j, gamma_per_j = self.values[1], self.values[2]
        why = refusal(k_per_j, gamma_per_j)
        if why is None:
            for law in self.laws:
                law.k = k_per_j * law.gain_reference_j
                law.gamma = gamma_per_j * law.gain_reference_j
            self.values[6], self.values[7] = k_per_j, gamma_per_j
        t_s = round(k * self.period, 6)
        self.events.append({"cycle": k, "t_s": t_s, "k_per_j": k_per_j, "gamma_per_j": gamma_per_j,
                            "status": "applied" if why is None else f"refused: {why}"})
        self.seq[4], self.seq[5] = k, APPLIED if why is None else REFUSED
        self.seq[3] = seq  # last: the answer is whole once the number is there
        # one write at a change, none in any other cycle; before row k is written, so a keeper reading the
        # rows up to k finds it (a refused change is listed too: the run's record, not a keep event)
        self.events_fh.write(f"{k},{t_s},{k_per_j!r},{gamma_per_j!r},{'applied' if why is None else 'refused'}\n")
        self.events_fh.flush()

    def close(self) -> None:
        self.seq[8] = ENDED
        self.events_fh.close()
        _unmap(self._map, self.seq, self.values)


def _mapped(path: Path, create: bool = False) -> tuple[mmap.mmap, memoryview[int], memoryview[float]]:
    """The box at ``path`` mapped shared (``create``: a new one, zeroed), as its int64 and float64 views."""
    fd = os.open(path, os.O_RDWR | (os.O_CREAT | os.O_TRUNC if create else 0), 0o600)
    try:
        if create:
            os.ftruncate(fd, SIZE)
        box = mmap.mmap(fd, SIZE)
    finally:
        os.close(fd)
    return box, memoryview(box).cast("q"), memoryview(box).cast("d")


def _unmap(box: mmap.mmap, *views: memoryview[Any]) -> None:
    for view in views:
        view.release()
    box.close()


def refusal(k_per_j: float, gamma_per_j: float) -> str | None:
    """Why these values may not be applied, or None."""
    for name, value in (("k_per_j", k_per_j), ("gamma_per_j", gamma_per_j)):
        lo, hi = LIMITS[name]
        if not math.isfinite(value) or not lo <= value <= hi:
            return f"{name} = {value:g} outside [{lo:g}, {hi:g}]"
    return None


def in_effect(folder: Path) -> dict | None:
    """The gains in effect in the run in ``folder`` (its box, read as a file), or None without one."""
    try:
        raw = (folder / FILE).read_bytes()
    except OSError:
        return None
    if len(raw) != SIZE:
        return None
    q, d = struct.unpack("<9q", raw), struct.unpack("<9d", raw)
    answered = q[5] in (APPLIED, REFUSED)  # a request has been taken (its number alone wraps to 0)
    return {"k_per_j": d[6], "gamma_per_j": d[7], "last_request": q[3], "last_cycle": q[4] if answered else None,
            "cycling": q[8] == CYCLING, "limits": LIMITS}


class TuningUnavailable(Exception):
    """No run takes live changes here; the message says why, in one line."""


class Box:
    """The tuner's side of a run's box: ``post`` a change, ``answer`` to it."""

    def __init__(self, folder: Path):
        try:
            self._map, self.seq, self.values = _mapped(folder / FILE)
        except (OSError, ValueError):  # no box, or not a whole one
            raise TuningUnavailable(f"run {folder.name} takes no live changes (its law has no K and Gamma, or "
                                    "it is not on the bus)") from None

    def post(self, k_per_j: float, gamma_per_j: float) -> int:
        """Write the values, then a new request number (returned)."""
        number = (max(self.seq[0], self.seq[3]) + 1) % 256
        self.values[1], self.values[2] = k_per_j, gamma_per_j
        self.seq[0] = number  # last: the values are there once the number is
        return number

    def answer(self, number: int) -> dict | None:
        if self.seq[3] != number:
            return None
        return {"cycle": self.seq[4], "status": "applied" if self.seq[5] == APPLIED else "refused",
                "k_per_j": self.values[6], "gamma_per_j": self.values[7]}

    def close(self) -> None:
        _unmap(self._map, self.seq, self.values)


def request(folder: Path, k_per_j: float, gamma_per_j: float, timeout_s: float = 2.0) -> dict:
    """Ask the run in ``folder`` for new gains and wait for its answer (cycle, status, the gains in effect)."""
    box = Box(folder)
    try:
        number = box.post(k_per_j, gamma_per_j)
        end = time.monotonic() + timeout_s
        while (answer := box.answer(number)) is None:
            if time.monotonic() > end:
                raise TuningUnavailable(f"run {folder.name} did not take the change within {timeout_s:g} s "
                                        "(it has ended, or it is paused)")
            time.sleep(0.002)
        return answer
    finally:
        box.close()


class Replay:
    """A run's ``tuning_events`` again in its direct twin (``DirectLink.before_sync``): each applied change
    is posted while the cycle before it is answered, so that the twin takes it at the same cycle."""

    def __init__(self, folder: Path, events: list[dict]):
        self.box = Box(folder)
        self.at = {int(e["cycle"]) - 1: (e["k_per_j"], e["gamma_per_j"]) for e in events
                   if e.get("status") == "applied"}
        if -1 in self.at:  # a change at cycle 0: there before the first look
            self.box.post(*self.at.pop(-1))

    def __call__(self, k: int) -> None:
        values = self.at.get(k)
        if values is not None:
            self.box.post(*values)

    def close(self) -> None:
        self.box.close()
