"""What a law's commands are, and so what the cycle's command frame carries."""

from __future__ import annotations

import enum


class Commands(enum.Enum):
    """The kind of a law's command: amplifier volts (the paper's DAC; CiA 402 cyclic synchronous torque), or
    target positions for a drive's own loop (CiA 402 cyclic synchronous position)."""

    VOLTS = "volts"
    POSITION = "position"

    @classmethod
    def of(cls, value: Commands | str) -> Commands:
        """``value`` as a kind: a law may declare ``commands = "position"`` as a plain string (a plug-in)."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"unknown command kind {value!r} (choose {', '.join(c.value for c in cls)})") from None

    def __str__(self) -> str:
        return self.value
