"""The rig's clock as a value, and its period: ``Pacing`` is parsed once where a user names it, and every
decision that depends on it is a property of it; ``PERIOD_S`` is the paper's sampling period.

Both processes read it: the controller turns a ``Pacing`` into a ``CycleClock`` (``hilservo.rt.clock``),
the emulated drive into a ``DriveClock`` (``firmware_sim.clocks``).
"""

from __future__ import annotations

import enum

PERIOD_S = 0.0004
"""The paper's sampling period Delta T (Section V-A)."""


class Pacing(enum.Enum):
    """How the rig's time relates to the wall clock (the controller's pacing = the emulated drive's clock)."""

    REALTIME = "realtime"  # strict: the table moves in wall time
    PACED = "paced"  # wall-clock deadlines, the table one period per SYNC
    LOCKSTEP = "lockstep"  # one period per SYNC, as fast as the round trip allows

    @classmethod
    def parse(cls, text: str) -> Pacing:
        """The pacing named ``text``; anything else is a ``ValueError`` naming the choices."""
        try:
            return cls(text)
        except ValueError:
            raise ValueError(f"unknown pacing {text!r} (choose {', '.join(p.value for p in cls)})") from None

    @property
    def on_wall_clock(self) -> bool:
        """Scheduled on wall-clock deadlines (and so run with the real-time scheduling settings)."""
        return self is not Pacing.LOCKSTEP

    @property
    def table_in_wall_time(self) -> bool:
        """The table moves with the wall clock (strict real time): its plant time is the drive's wall time."""
        return self is Pacing.REALTIME

    @property
    def pause_handling(self) -> str:
        return PAUSE_HANDLING[self]

    def __str__(self) -> str:
        return self.value


PAUSE_HANDLING = {
    Pacing.PACED: "absorbed: the schedule re-anchored after each, the table advanced one period per SYNC",
    Pacing.REALTIME: "not absorbed (strict real time): the slots were skipped while the table moved in wall time",
    Pacing.LOCKSTEP: "none measured (lockstep: the table advances one period per SYNC)",
}
NO_CLOCK_PAUSE_HANDLING = "none (in-process, no wall clock)"
DIRECT, AUTO = "direct", "auto"  # the two words that stand where a pacing may: no bus at all, or probe first


def pacing_or_none(text: str, none_word: str) -> Pacing | None:
    """``text`` as a pacing, or None where it is ``none_word`` (``direct`` for experiments and tables: no
    clock at all; ``auto`` for the demo: probe the host, then choose)."""
    return None if text == none_word else Pacing.parse(text)


def mode_label(pacing: Pacing | None) -> str:
    """The ``mode`` a summary records: the pacing's name, or ``direct`` for an in-process run."""
    return DIRECT if pacing is None else pacing.value


def pacing_of_label(label: str) -> Pacing | None:
    """A summary's ``mode`` read back: the inverse of ``mode_label``."""
    return pacing_or_none(label, DIRECT)
