import os
import random
import signal
import time

import can  # noqa: F401  (before hilservo: the tests read MF4 here, and python-can finds asammdf only if it loads first)
import pytest

from hilservo.shared.transport import LOCAL_GROUP, BusSpec

# A suite started in the background of a non-interactive shell (`.ci/run &`, a CI runner's job) inherits SIGINT
# ignored, and every program it starts would too: can.logger then never stops on the SIGINT its documentation
# stops it with (found hung, with can.bridge busy beside it, 40 minutes after its test). A terminal's Ctrl-C is
# what the tests stand for: this process takes it again, so its children start with the default action.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# The tests' UDP ports; each pytest-xdist worker draws from a slice of its own. Below the kernel's ephemeral
# ports (ip_local_port_range, 32768-60999 by default): any program's socket may take one of those for itself.
PORTS = range(24000, 29000)


def session_ports() -> range:
    """``PORTS``, or ``HILSERVO_TEST_PORTS`` (``START-STOP``): what tools/run-tests gives a pytest run that
    runs beside another on this machine (the bridge suite beside the host suite), so their buses never meet."""
    text = os.environ.get("HILSERVO_TEST_PORTS", "")
    if not text:
        return PORTS
    start, _, stop = text.partition("-")
    return range(int(start), int(stop))


def worker_ports() -> range:
    """This session's ports (``session_ports``): all of them alone, a share as pytest-xdist worker gwN of M."""
    ports = session_ports()
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if not worker.startswith("gw") or count <= 1:
        return ports
    size = len(ports) // count
    start = ports.start + int(worker[2:]) * size
    return range(start, start + size)


def pytest_collection_finish(session):
    """``HILSERVO_TESTS_WAIT_FOR`` (a path): the tests start once it exists. tools/run-tests starts the vcan0
    suite's VM beside the fast suite, so that the guest's boot and collection (minutes of an emulated CPU)
    are done by the time that suite ends, and the tests themselves run only beside the host suite."""
    go = os.environ.get("HILSERVO_TESTS_WAIT_FOR")
    while go and not os.path.exists(go):
        time.sleep(1.0)


def pytest_collection_modifyitems(items):
    """On pytest-xdist's workers, the tests marked slow first (a stable sort): they are handed out in this order,
    and a minute-long test drawn last kept one worker busy alone at the end of the fast suite. A run without
    workers keeps the files' order, where each module's fixtures are built once."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)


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


@pytest.fixture(autouse=True)
def _figures_where_asserted(request, monkeypatch):
    """A run's errors.png (and identification's bode.png) only in the tests marked ``figures``, which assert
    them: drawing one costs a run about a second of its process's time, and the other runs never look."""
    if request.node.get_closest_marker("figures") is None:
        monkeypatch.setenv("HILSERVO_NO_FIGURES", "1")
    else:
        monkeypatch.delenv("HILSERVO_NO_FIGURES", raising=False)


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


class HostStalls:
    """A thread that wakes every 50 ms and notes each wake that came over 0.5 s late: the whole host (or this
    process) stood still. A failed test's report says which of them fell within it, so a red run tells a
    defect from a host that stopped; nothing passes or skips because of it."""

    LATE_S = 0.5

    def __init__(self):
        import threading
        import time

        self.clock = time.monotonic
        self.seen: list[tuple[float, float]] = []  # (when it ended, how long the thread slept past its wake)
        threading.Thread(target=self._watch, args=(time.sleep,), name="host-stalls", daemon=True).start()

    def _watch(self, sleep) -> None:
        last = self.clock()
        while True:
            sleep(0.05)
            now = self.clock()
            if now - last - 0.05 > self.LATE_S:
                self.seen.append((now, now - last - 0.05))
            last = now

    def within(self, start: float, end: float) -> list[float]:
        return [late for when, late in self.seen if start <= when <= end + self.LATE_S]


_STALLS = HostStalls()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    start = _STALLS.clock()
    yield
    item._host_stalls = _STALLS.within(start, _STALLS.clock())  # type: ignore[attr-defined]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    stalls = getattr(item, "_host_stalls", [])
    if report.when == "call" and report.failed and stalls:
        report.sections.append(("host stalls", f"the host stood still {len(stalls)} times during this test: "
                                + ", ".join(f"{s:.1f} s" for s in sorted(stalls, reverse=True)[:10])))
