import os
import random

import can  # noqa: F401  (before hilservo: the tests read MF4 here, and python-can finds asammdf only if it loads first)
import pytest

from hilservo.shared.transport import LOCAL_GROUP, BusSpec


@pytest.fixture
def local_bus() -> BusSpec:
    """A udp_multicast bus on the interface-local group with a port of its own, so tests never cross."""
    return BusSpec("udp_multicast", LOCAL_GROUP, {"port": random.randint(44000, 48999)}, "test")


@pytest.fixture(autouse=True)
def _no_python_can_config(monkeypatch):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setenv("HOME", os.environ.get("HOME", "/root"))


class FakeTime:
    """A time source for the clocks (``now``, ``sleep``): every reading costs 2 us, a sleep advances it."""

    def __init__(self, t: float = 100.0, tick_s: float = 2e-6):
        self.t, self.tick = t, tick_s
        self.slept: list[float] = []

    def now(self) -> float:
        self.t += self.tick
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += max(s, 0.0)
