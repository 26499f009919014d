"""The test as a CANopen master's cycle: ``Stepper`` sends each node's RPDO1, then the SYNC, and waits for
every node's TPDO1, so no SYNC goes out without its targets however the host schedules threads (the
device's watchdog counts SYNCs without a target), and a lockstep device's every figure is exact."""

import contextlib
import threading
import time

from hilservo.shared.waiting import PauseMeter

REPLY_TIMEOUT_S = 5.0  # a TPDO, of this process's running time (a pause of the host or VM is not counted)
SLICE_S = 0.05
PAUSE_S = 0.01  # a slice this much longer than asked: this process did not run meanwhile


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
        self.seen: dict[int, list[str]] = {}  # each node's EMCYs and heartbeat states, for a failure's message
        for i, node in enumerate(self.nodes):
            node.tpdo[1].add_callback(lambda _map, i=i: self._heard(i))
            for cob in (0x80 + node.id, 0x700 + node.id):
                network.subscribe(cob, self._note)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._failure: BaseException | None = None

    def _note(self, cob: int, data: bytearray, _ts: float) -> None:
        kind = "EMCY" if cob < 0x700 else "heartbeat"
        notes = self.seen.setdefault(cob & 0x7F, [])
        text = f"{kind} {bytes(data).hex()}"
        if not notes or notes[-1] != text:
            notes.append(text)
            del notes[:-6]

    def _wait_heard(self, want: list[int]) -> bool:
        """Every node's TPDO1 count at ``want`` within ``REPLY_TIMEOUT_S`` of this process's running time."""
        pauses = PauseMeter(PAUSE_S)
        start = last = time.perf_counter()
        asked = 0.0
        with self.cond:
            while not all(h >= w for h, w in zip(self.heard, want)):
                now = time.perf_counter()
                pauses.gap(asked, now - last)
                left = REPLY_TIMEOUT_S - (pauses.running(now) - start)
                if left <= 0.0:
                    return False
                last, asked = now, min(SLICE_S, left)
                self.cond.wait(asked)
        return True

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
        assert self._wait_heard(want), (f"no TPDO1 from every node after SYNC {self.k} (heard {self.heard}, "
                                        f"wanted {want}; the nodes' EMCYs and heartbeats: {self.seen})")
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
            # no wall-clock timeout: the thread's step ends within REPLY_TIMEOUT_S of its running time, and a
            # join that gave up across a pause of the machine left it stepping beside the test's own steps
            self._stop.set()
            self._thread.join()
        if self._failure is not None:  # the cycles stopped while the library walked: that is the failure
            raise self._failure

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.step()
        except BaseException as exc:
            self._failure = exc
