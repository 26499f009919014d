import os
import random
import signal

import can  # noqa: F401  (before hilservo: the tests read MF4 here, and python-can finds asammdf only if it loads first)
import pytest

from hilservo.shared.transport import LOCAL_GROUP, BusSpec

# A suite started in the background of a non-interactive shell (`.ci/run &`, a CI runner's job) inherits SIGINT
# ignored, and every program it starts would too: can.logger then never stops on the SIGINT its documentation
# stops it with (found hung, with can.bridge busy beside it, 40 minutes after its test). A terminal's Ctrl-C is
# what the tests stand for: this process takes it again, so its children start with the default action.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

PORTS = range(44000, 49000)  # the tests' UDP ports; each pytest-xdist worker draws from a slice of its own


def worker_ports() -> range:
    """This process's slice of ``PORTS``: all of it alone, a share of it as pytest-xdist worker gwN of M."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if not worker.startswith("gw") or count <= 1:
        return PORTS
    size = len(PORTS) // count
    start = PORTS.start + int(worker[2:]) * size
    return range(start, start + size)


@pytest.fixture
def local_bus() -> BusSpec:
    """The rig's default bus where there is no vcan0, hilservo_udp, on the interface-local group with a port
    of its own, so tests never cross (nor do two pytest-xdist workers' tests: each draws from its own slice)."""
    ports = worker_ports()
    return BusSpec("hilservo_udp", LOCAL_GROUP, {"port": random.randint(ports.start, ports.stop - 1)}, "test")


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
