"""A frame's kernel receive stamp on the node's clock (``firmware_sim.stamps``): a pause of the host between
the clock readings never moves an arrival (it once made a stalled strict drive take the master's next SYNC
for a second master's, FOREIGN_FRAME, in CI)."""

import math

import pytest

from firmware_sim.stamps import TIGHT_S, StampClock

OFFSET = 1000.0  # perf = wall + OFFSET


class Clocks:
    """Two clocks OFFSET apart that advance 1 us a reading, and by ``pause`` once, at reading ``pause_at``."""

    def __init__(self, pause_at: int = -1, pause: float = 0.0):
        self.t, self.reads, self.pause_at, self.pause = 50.0, 0, pause_at, pause

    def _tick(self) -> float:
        self.reads += 1
        self.t += 1e-6 + (self.pause if self.reads == self.pause_at else 0.0)
        return self.t

    def wall(self) -> float:
        return self._tick()

    def perf(self) -> float:
        return self._tick() + OFFSET


@pytest.mark.parametrize("pause_at", [4, 5, 6], ids=["before-perf", "before-second-wall", "after"])
def test_a_pause_between_the_readings_does_not_move_an_arrival(pause_at):
    clocks = Clocks(pause_at=pause_at, pause=0.001)  # 1 ms of steal time in the second sample's bracket
    stamps = StampClock(clocks.perf, clocks.wall)
    first = stamps.arrival(50.0)
    assert first == pytest.approx(50.0 + OFFSET, abs=TIGHT_S)
    assert stamps.arrival(50.0) == pytest.approx(first, abs=TIGHT_S)  # the paused bracket was not believed


def test_reading_the_clocks_once_each_would_have_moved_it_by_the_pause():
    """What the node did before: the frame's age by the wall clock, subtracted from the node's clock read
    before it; a pause between the two readings moved the arrival earlier by the whole pause."""
    clocks = Clocks(pause_at=2, pause=0.001)
    now = clocks.perf()
    age = clocks.wall() - 50.0
    assert (now - age) - (50.0 + OFFSET) == pytest.approx(-0.001, abs=1e-5)


def test_a_step_of_the_wall_clock_is_followed_at_the_next_tight_bracket():
    clocks = Clocks()
    stamps = StampClock(clocks.perf, clocks.wall)
    before = stamps.offset
    stamps.wall = lambda: clocks.wall() + 2.0  # NTP stepped the wall clock 2 s ahead
    stamps.sample()
    assert stamps.offset == pytest.approx(before - 2.0, abs=TIGHT_S)



@pytest.mark.parametrize("step", [2.0, -0.001, 0.001], ids=["2 s ahead", "1 ms back", "1 ms ahead"])
def test_a_frame_stamped_before_a_step_of_the_wall_clock_is_not_moved_by_it(step):
    """A SYNC waiting in the socket while the wall clock stepped: mapped on the offset it was stamped under,
    not a step away (ahead, it looked sent too soon: a second master's, FOREIGN_FRAME), or not at all where
    the stamp could be either side of the step (NaN: the node uses its own receive time, judges nothing)."""
    clocks = Clocks()
    stamps = StampClock(clocks.perf, clocks.wall)
    queued = clocks.wall() - 0.01  # stamped 10 ms before the step
    stamps.sample()
    wall = clocks.wall
    stamps.wall = lambda: wall() + step
    assert stamps.arrival(queued) == pytest.approx(queued + OFFSET, abs=TIGHT_S)
    later = stamps.wall() + 0.01  # a frame stamped 10 ms after the step
    assert stamps.arrival(later) == pytest.approx(later - step + OFFSET, abs=TIGHT_S)
    assert stamps.arrival(queued) == pytest.approx(queued + OFFSET, abs=TIGHT_S)  # still, for the backlog
    near = stamps.wall()  # stamped within a step's size of it: either side fits
    assert math.isnan(stamps.arrival(near - 0.5 * abs(step) if step > 0 else near))
