"""The test as a CANopen master's cycle: ``Stepper`` sends each node's RPDO1, then the SYNC, and waits for
every node's TPDO1, so no SYNC goes out without its targets however the host schedules threads (the
device's watchdog counts SYNCs without a target), and a lockstep device's every figure is exact."""

import contextlib
import threading

REPLY_TIMEOUT_S = 5.0  # an SDO answer or a TPDO, however slow the host: past it, a frame was lost


def fence(node) -> None:
    """An SDO upload: the device answers it only after every frame sent to it before, and the library hears
    every frame the device sent before its answer; so once it returns, all of them are handled and heard."""
    node.sdo.upload(0x1000, 0)


class Stepper:
    """The masters' cycles, sent by the test: RPDO1 of every node, the SYNC, then every node's TPDO1 awaited.
    In a thread of its own (``running``) while the library walks the state machine, which waits for TPDOs;
    else one ``step`` at a time. ``before(k)`` sets cycle k's targets."""

    def __init__(self, network, nodes, before=None):
        self.network, self.nodes, self.before = network, list(nodes), before
        self.k = 0
        self.heard = [0] * len(self.nodes)
        self.cond = threading.Condition()
        for i, node in enumerate(self.nodes):
            node.tpdo[1].add_callback(lambda _map, i=i: self._heard(i))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _heard(self, i: int) -> None:
        with self.cond:
            self.heard[i] += 1
            self.cond.notify_all()

    def step(self, rpdo: bool = True) -> None:
        if self.before is not None:
            self.before(self.k)
        with self.cond:
            want = [h + 1 for h in self.heard]
        if rpdo:
            for node in self.nodes:
                node.rpdo[1].transmit()
        self.network.sync.transmit()
        with self.cond:
            ok = self.cond.wait_for(lambda: all(h >= w for h, w in zip(self.heard, want)), REPLY_TIMEOUT_S)
        assert ok, f"no TPDO1 from every node after SYNC {self.k}"
        self.k += 1

    def steps(self, n: int, rpdo: bool = True) -> None:
        for _ in range(n):
            self.step(rpdo)

    @contextlib.contextmanager
    def running(self):
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        try:
            yield self
        finally:
            self._stop.set()
            self._thread.join(REPLY_TIMEOUT_S + 1)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.step()
