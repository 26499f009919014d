"""The drive's clock: at what plant time a frame acts, one policy per ``Pacing``, each tested alone.

- ``WallClock`` (``realtime``, strict): wall time. The encoders are sampled at the instants of a SYNC-locked
  clock (``SyncClock``), not at each SYNC's arrival; a command acts when it is received, and one received
  after its cycle's end (the next sampling instant) is a miss. Idle, the table moves on with the wall clock.
- ``PacedClock``: the table advances exactly one period per SYNC slot (the counter's step), whatever the
  wall clock did meanwhile, and a command acts at its measured latency within the period (SYNC received ->
  DAC_COMMAND received, kernel timestamps, less any delay of this process in serving the SYNC beyond
  ``SERVICE_BUDGET_S``: the emulator's own stall is not the controller's lateness). A command later than
  the period is a miss: the previous one is held. A pause of the whole host so costs at most a missed
  cycle. The SYNC watchdog reads the drive's own running clock (``PauseMeter``): a master silent for
  ``paced_sync_timeout_s`` while this process ran is lost; a pause of this process is not held against it.
- ``LockstepClock``: one period per SYNC, every command at the fixed ``lockstep_command_delay_s``.

Each reads and sets the node's timing state (``sync_wall``, ``t0``, ``pauses``) and calls its ``Drive``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hilservo.shared.codes import WATCHDOG
from hilservo.shared.pacing import Pacing

if TYPE_CHECKING:
    from firmware_sim.node import DriveNode

SERVICE_BUDGET_S = 0.0001  # paced: a SYNC served later than this after its receipt was the emulator's stall


def slot_time(t: float, slots: int, period: float) -> float:
    """The plant time ``slots`` periods after the slot at ``t``, on the grid k * period itself (not a sum of
    periods), as ``hilservo direct`` counts it: a twin meets each SYNC's instant bit for bit."""
    return (round(t / period) + slots) * period


class DriveClock:
    pacing: Pacing
    polls = True  # may poll for frames near the next SYNC (lockstep always blocks)
    # the master's SYNCs come on a wall-clock schedule, so one earlier than it allows is a second master's
    # (``SyncFloor``); in lockstep they come as fast as the round trip allows, and only the order tells
    sync_schedule = True

    def __init__(self, node: DriveNode):
        self.node = node
        self.period = node.period

    def sync_time(self, counter: int, wall: float) -> tuple[float, bool]:
        """The plant time of SYNC ``counter`` received at ``wall``, and whether it was served late."""
        raise NotImplementedError

    def service_excess(self, wall: float) -> float:
        """How much later than a drive would, this node served the SYNC received at ``wall``."""
        return 0.0

    def command_time(self, counter: int, wall: float, rtt: float) -> float | None:
        """The plant time at which a command received at ``wall`` acts; None: refused, too late."""
        raise NotImplementedError

    def answers(self, wall: float, served: float) -> bool:
        """Whether the SYNC received at ``wall``, its positions latched at ``served``, gets its ENCODER reply."""
        return True

    def slots_since(self, wall: float) -> float | None:
        """Periods from the latest SYNC taken to one received at ``wall``, where the wall clock is the
        table's (``Drive.accepts_sync``); None elsewhere."""
        return None

    def frame_time(self, wall: float) -> float:
        """The plant time at which a frame received at ``wall`` acts (CONTROL_COMMAND, a lost master)."""
        return self.node.drive.sync_t

    def watchdog(self, wall: float) -> None:
        """Enabled and idle at ``wall``: fault a master that went silent."""

    def before_sync(self, wall: float) -> None:
        """A SYNC received at ``wall`` (its own receive time), before it is served: a clock on which the
        master's silence until then is already a fault says so here."""

    def idle(self, wall: float) -> None:
        """Nothing came by ``wall``: move the table on where the clock is the wall's."""

    def end_time(self, wall: float) -> float:
        return self.node.drive.t


class LockstepClock(DriveClock):
    pacing = Pacing.LOCKSTEP
    polls = False
    sync_schedule = False

    def sync_time(self, counter: int, wall: float) -> tuple[float, bool]:
        d = self.node.drive
        return (slot_time(d.sync_t, 1, self.period) if d.cycles else 0.0), False

    def command_time(self, counter: int, wall: float, rtt: float) -> float | None:
        d = self.node.drive
        return d.sync_t + d.sc.lockstep_command_delay_s

    def watchdog(self, wall: float) -> None:
        d = self.node.drive
        if wall - self.node.last_sync_wall > d.sc.lockstep_watchdog_s:
            d.fault(WATCHDOG)


class PacedClock(DriveClock):
    pacing = Pacing.PACED

    def sync_time(self, counter: int, wall: float) -> tuple[float, bool]:
        """The next period of the table; served late (as in real time: the drive handles it more than half
        a period after it arrived) when the drive's own CPU was away, so that a backlog of SYNCs that the
        controller could not answer is not taken for a silent controller by the watchdog."""
        d = self.node.drive
        slots = (counter - d.sync_counter) % d.counter_modulo if d.sync_counter >= 0 else 1
        return ((slot_time(d.sync_t, max(slots, 1), self.period) if d.cycles else 0.0),
                self.node.now() - wall > self.period / 2)

    def service_excess(self, wall: float) -> float:
        return max(0.0, self.node.now() - wall - SERVICE_BUDGET_S)

    def command_time(self, counter: int, wall: float, rtt: float) -> float | None:
        d = self.node.drive
        if rtt >= self.period and d.refuse_late(counter):  # later than its period: a miss, the previous holds
            return None
        # within the open cycle: the table moves one period per SYNC, so nothing acts past the next SYNC's
        # instant (a stranger's frame for another cycle, long after, takes effect by its end)
        return d.sync_t + min(rtt, self.period)

    def frame_time(self, wall: float) -> float:
        d = self.node.drive
        if d.cycles:
            return d.sync_t + min(max(wall - self.node.sync_wall, 0.0), self.period)
        return d.sync_t

    def watchdog(self, wall: float) -> None:
        node, d = self.node, self.node.drive
        silence = node.sync_silence(wall)
        if silence > d.sc.paced_sync_timeout_s:
            node.watchdog_silence_s = silence
            d.fault(WATCHDOG, d.sync_t)


class WallClock(DriveClock):
    pacing = Pacing.REALTIME

    def sync_time(self, counter: int, wall: float) -> tuple[float, bool]:
        node = self.node
        instant = node.sync_clock.sample(counter, wall)
        if node.t0 is None:
            node.t0 = instant
        return instant - node.t0, node.now() - wall > self.period / 2

    def command_time(self, counter: int, wall: float, rtt: float) -> float | None:
        node = self.node
        if wall > node.sync_clock.next_sample and node.drive.refuse_late(counter):  # after its cycle's end
            return None
        return node.plant_time(wall)

    def answers(self, wall: float, served: float) -> bool:
        """Not a SYNC served half the counter's range of periods or more after it came (this process stalled
        with SYNCs queued): by then the controller's counter, moved on in wall time, may read this one's
        again (modulo 256), and it would take positions from the past for its cycle's. A reply only a few
        periods late carries a counter the controller has passed, and it drops it; withholding every reply
        served a period late silenced a drive that fell a period behind for good (a fresh clone's CI: no
        ENCODER for 250 ms, "drive lost")."""
        return served - wall < self.node.drive.counter_modulo // 2 * self.period

    def slots_since(self, wall: float) -> float | None:
        """From the latest SYNC's slot on the schedule it came on, not from when it came: a SYNC held up by
        the pause itself came late, just before the first one after the skip."""
        last = self.node.sync_clock.scheduled
        return (wall - last) / self.period if last is not None and self.node.arrival_exact else None

    def frame_time(self, wall: float) -> float:
        return self.node.plant_time(wall)

    def watchdog(self, wall: float) -> None:
        node = self.node
        if node.t0 is not None:
            node.drive.poll(wall - node.t0)

    def before_sync(self, wall: float) -> None:
        """Strict: the table moved in wall time, so a master silent past the watchdog until this SYNC came was
        lost then, even where this process looks only now (the whole host paused, and the master's first SYNC
        after it came before this node was idle again). A SYNC that came on time and was served late (this
        node alone stalled) does not trip it."""
        if self.node.arrival_exact:
            self.watchdog(wall)

    def idle(self, wall: float) -> None:
        node = self.node
        if node.t0 is not None:  # keep the table moving with the wall clock, up to the next sampling instant
            node.drive.advance_to(min(wall, node.sync_clock.next_sample) - node.t0)

    def end_time(self, wall: float) -> float:
        return self.node.plant_time(wall)


CLOCKS: dict[Pacing, type[DriveClock]] = {Pacing.LOCKSTEP: LockstepClock, Pacing.PACED: PacedClock,
                                          Pacing.REALTIME: WallClock}
