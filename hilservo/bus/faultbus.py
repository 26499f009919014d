"""A fault-injecting wrapper around a python-can bus: lost, late, duplicated and reordered frames.

It wraps the *sending* side of one node (``hilservo run --inject``, ``firmware-sim --inject``): each frame
sent is, with its own probability and a seeded generator (runs are repeatable),

- ``drop``: not sent at all;
- ``late``: held back and sent after the next frame this node sends (for the controller: the DAC_COMMAND
  of cycle k goes out after SYNC k+1, past its deadline; a late SYNC arrives after its own DAC_COMMAND);
- ``dup``: sent twice.

Everything else (receiving, filters, shutdown) passes through. ``counters`` says what was done.
"""

from __future__ import annotations

import random

import can

KINDS = ("drop", "late", "dup")


def parse_inject(text: str) -> dict:
    """``"drop=0.01,late=0.005,seed=3"`` -> probabilities and a seed; one-line ValueError on bad input."""
    out = dict.fromkeys(KINDS, 0.0)
    out["seed"] = 1
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, _, value = part.partition("=")
        if key not in out:
            raise ValueError(f"--inject {text}: unknown fault {key!r} (allowed: {', '.join(KINDS)}, seed)")
        try:
            number = int(value) if key == "seed" else float(value)
        except ValueError:
            raise ValueError(f"--inject {text}: {key} needs a number, got {value!r}") from None
        if key != "seed" and not 0.0 <= number <= 1.0:
            raise ValueError(f"--inject {text}: {key} = {number:g} must be a probability in [0, 1]")
        out[key] = number
    if sum(out[k] for k in KINDS) > 1.0:
        raise ValueError(f"--inject {text}: the probabilities add up to more than 1")
    return out


class FaultInjectingBus:
    injects_faults = True  # an OwnFrameGuard goes beneath it (hilservo.shared.ownframes.guard)

    def __init__(self, bus: can.BusABC, drop: float = 0.0, late: float = 0.0, dup: float = 0.0, seed: int = 1):
        self.bus = bus
        self.rng = random.Random(seed)
        edges, total = [], 0.0
        for kind, p in (("drop", drop), ("late", late), ("dup", dup)):
            total += p
            edges.append((total, kind))
        self.edges = edges
        self.held: can.Message | None = None  # a late frame waiting for the next send
        self.counters = {"sent": 0, "dropped": 0, "late": 0, "duplicated": 0}
        self.by_id: dict[str, dict[str, int]] = {}  # "0x201" -> {"dropped": n, "late": n, "duplicated": n}

    def _copy(self, msg: can.Message) -> can.Message:
        return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=msg.is_extended_id,
                           dlc=msg.dlc)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        x = self.rng.random()
        kind = next((k for edge, k in self.edges if x < edge), None)
        held, self.held = self.held, None
        if kind == "drop":
            self._count("dropped", msg)
        elif kind == "late" and held is None:
            self.held = self._copy(msg)  # messages are reused by the sender: keep a copy
            self._count("late", msg)
        else:
            self.bus.send(msg, timeout)
            self.counters["sent"] += 1
            if kind == "dup":
                self.bus.send(msg, timeout)
                self._count("duplicated", msg)
        if held is not None:
            self.bus.send(held, timeout)
            self.counters["sent"] += 1

    def _count(self, what: str, msg: can.Message) -> None:
        self.counters[what] += 1
        per = self.by_id.setdefault(f"0x{msg.arbitration_id:03x}", {"dropped": 0, "late": 0, "duplicated": 0})
        per[what] += 1

    def __getattr__(self, name):
        return getattr(self.bus, name)
