"""The controller's cycle loop: each cycle read (wait for the slot, SYNC, the counts), update (the law), write
(the command), log (its row).

It composes a controller (``hilservo.controllers``), a link to the drive (``hilservo.loop.link.Link``), a
clock policy (``hilservo.rt.clock``: when SYNC k goes out, what a late wake-up means) and the signal log.
Every cycle that ends without a command (no ENCODER frame in time, a following error, a law that raised
or gave a non-finite command) leaves a row without a measurement; the ones that end the run say why.
"""

from __future__ import annotations

import math
import signal
import threading
from dataclasses import dataclass, field
from typing import Any

from hilservo.controllers.base import XYController
from hilservo.controllers.window import Window
from hilservo.loop.link import DriveFault, ForeignFrames, Link, LinkError
from hilservo.loop.live_tuning import LiveTuning
from hilservo.loop.signal_log import SignalLog, cycle_row, missed_row
from hilservo.motion.trajectory import Trajectory
from hilservo.rt.clock import CycleClock, LockstepClock
from hilservo.shared.codes import CMD_FOLLOWING_ERROR
from hilservo.shared.waiting import realtime_factor

DRIVE_TIMEOUT_S = 0.02  # no frame at all from the drive for this long: lost (see the drive's watchdog)
STOP_S = 0.05  # Ctrl-C: the desired motion ramps to rest in this long
STOP_SETTLE_CYCLES = 125  # ... and the loop holds the rest position this long (50 ms) before it disables
FOLLOWING_ERROR_M = 1e-3  # LinuxCNC's idea: beyond this tracking error something is wrong; fault the drive
PACED_DRIVE_TIMEOUT_S = 1.0  # paced: a drive silent this long (of this process's running time) is lost


@dataclass
class RunResult:
    cycles: int
    completed: bool
    reason: str = ""
    link_counters: dict = field(default_factory=dict)
    drive: dict = field(default_factory=dict)
    pauses: dict = field(default_factory=dict)  # PauseMeter.report(): host_pauses, host_pause_max_ms, ..._total_ms
    realtime_factor: float | None = None  # plant seconds per wall second over the cycling
    tuning: list = field(default_factory=list)  # live gain changes (LiveTuning.events), each with its cycle
    stop_cycle: int | None = None  # the cycle a controlled stop (Ctrl-C, or ``stop_at``) was planned from


class CtrlC:
    """Ctrl-C during a run, counted: the first asks for a controlled stop, the second for an immediate one.
    Armed only in a process's main thread and where ``enabled`` (a sweep's pool process passes False: the
    sweep handles Ctrl-C there, and a cut run must not count as finished)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.count = 0
        self._previous: Any = None

    def __enter__(self) -> CtrlC:
        if self.enabled:
            self._previous = signal.signal(signal.SIGINT, self._hit)
        return self

    def _hit(self, *_) -> None:
        self.count += 1

    def __exit__(self, *exc) -> None:
        if self.enabled:
            signal.signal(signal.SIGINT, self._previous)


class CycleLoop:
    """The steps of one cycle, each named: ``read`` (wait for the slot, SYNC, the cycle's counts), ``update``
    (the law's command from them), ``write`` (the command to the drive) and ``log`` (the cycle's row,
    ``cycle_row``). A cycle ends without a command when a step says no: the counts did not come, the
    tracking error is beyond ``following_error_m``, or the law raised or gave NaN or inf; ``log_missed``
    writes its row then. A step that ends the run says why in ``reason``."""

    __slots__ = (
        "clock",
        "controller",
        "cx",
        "cy",
        "data",
        "drive_timeout_s",
        "ex",
        "ey",
        "following_error_m",
        "law_x",
        "law_y",
        "link",
        "log",
        "origin",
        "perf",
        "period",
        "reason",
        "res_x",
        "res_y",
        "rx",
        "ry",
        "t_dac",
        "t_enc",
        "t_sync",
        "ux",
        "uy",
        "yd_x",
        "yd_y",
    )

    def __init__(self, controller: XYController, traj: Trajectory, link: Link, log: SignalLog, clock: CycleClock,
                 drive_timeout_s: float, following_error_m: float):
        self.controller, self.link, self.log, self.clock = controller, link, log, clock
        self.period = traj.period_s
        self.yd_x, self.yd_y = Window.of(traj.pos[0]), Window.of(traj.pos[1])  # a controlled stop rewrites them
        self.law_x, self.law_y = controller.laws
        self.rx, self.ry = self.law_x.r, self.law_y.r
        self.res_x, self.res_y = controller.resolution
        self.drive_timeout_s, self.following_error_m = drive_timeout_s, following_error_m
        self.data = log.data
        self.perf = clock.time.now
        self.origin: tuple[int, int] | None = None
        self.reason = ""
        self.t_sync = self.t_enc = self.t_dac = 0.0
        self.cx = self.cy = 0
        self.ex = self.ey = self.ux = self.uy = 0.0

    def read(self, k: int) -> bool:
        """Wait for slot ``k``, send its SYNC; True with the counts since the run's first (``cx``, ``cy``)
        and the tracking errors (``ex``, ``ey``), False when none came in time (a drive silent for longer
        than ``drive_timeout_s`` ends the run)."""
        clock = self.clock
        self.t_sync = clock.wait(k)
        counts = self.link.sync(k & 0xFF, clock.reply_timeout())
        self.t_enc = self.perf()
        clock.replied(k, counts is not None, self.t_enc)
        if counts is None:
            silent = self.link.silent_for()
            if silent > self.drive_timeout_s:
                self.reason = f"drive lost: no frame from it for {silent * 1e3:.1f} ms"
            return False
        if self.origin is None:
            self.origin = counts
            self.controller.reset((0, 0))
        self.cx, self.cy = counts[0] - self.origin[0], counts[1] - self.origin[1]
        self.ex, self.ey = self.yd_x[k] - self.cx * self.res_x, self.yd_y[k] - self.cy * self.res_y
        return True

    def update(self, k: int) -> bool:
        """The law's command for cycle ``k`` (``ux``, ``uy``); False, with the reason, where none is sent: a
        following error faults the drive (CONTROL_COMMAND FOLLOWING_ERROR: outputs zeroed at once), a law
        that raises or gives a non-finite command sends nothing."""
        limit, ex, ey = self.following_error_m, self.ex, self.ey
        if not (-limit <= ex <= limit and -limit <= ey <= limit):
            self.link.send_state_command(CMD_FOLLOWING_ERROR)
            axis, e = ("x", ex) if abs(ex) > limit else ("y", ey)
            self.reason = (f"following error {e * 1e3:+.3f} mm on {axis} at cycle {k} (limit "
                           f"{limit * 1e3:g} mm): drive faulted")
            return False
        try:
            ux, uy = self.controller.step(k, self.cx, self.cy)
        except Exception as exc:  # a user's law that raises: stop safely, say where
            name = self.controller.name
            self.reason = (f"controller {name} raised {type(exc).__name__}: {exc} at cycle {k}: nothing sent; "
                           f"the drive was disabled")
            return False
        if not (-1e300 < ux < 1e300 and -1e300 < uy < 1e300):  # NaN fails both comparisons
            name = self.controller.name
            self.reason = (f"controller {name} produced a non-finite command (x {ux!r}, y {uy!r}) at cycle {k}: "
                           f"not sent; the drive was disabled")
            return False
        self.ux, self.uy = ux, uy
        return True

    def write(self, k: int) -> None:
        """Send cycle ``k``'s command; ``ux``, ``uy`` become what the drive will apply."""
        self.ux, self.uy = self.link.command(k & 0xFF, self.ux, self.uy)
        self.t_dac = self.perf()

    def log_row(self, k: int) -> None:
        """The row of a cycle that sent its command."""
        c, lx, ly = self.controller, self.law_x, self.law_y
        self.data[k] = cycle_row(k, k * self.period, self.yd_x[k], self.yd_y[k], self.rx[k], self.ry[k], self.cx,
                                 self.cy, c.v[0], c.v[1], self.ux, self.uy, self.ex, self.ey, self.clock.error_us,
                                 (self.t_enc - self.t_sync) * 1e6, (self.t_dac - self.t_enc) * 1e6, 1.0, lx.d_hat,
                                 ly.d_hat, lx.j_hat, ly.j_hat)

    def log_missed(self, k: int, period_error_us: float) -> None:
        """The row of a cycle without a measurement or without a command (the one way a cycle ends so)."""
        self.data[k] = missed_row(k, k * self.period, self.yd_x[k], self.yd_y[k], self.rx[k], self.ry[k],
                                  period_error_us)


def run_cycles(controller: XYController, traj: Trajectory, link: Link, log: SignalLog,
               clock: CycleClock | None = None, start_delay_s: float = 0.005,
               drive_timeout_s: float = DRIVE_TIMEOUT_S, following_error_m: float = FOLLOWING_ERROR_M,
               ctrl_c: bool = True, start_timeout_s: float = 10.0, tuner: LiveTuning | None = None,
               stop_at: int | None = None) -> RunResult:
    """Run every cycle of ``traj`` on ``clock`` (default: lockstep), each read, update, write, log
    (``CycleLoop``); stop early, cleanly, on a drive fault, a silent drive, a following error, a failing law
    or Ctrl-C.

    A cycle whose ENCODER frame does not come in time sends no command (the drive holds the last one). The
    drive counts as lost only when nothing at all came from it for ``drive_timeout_s``: a drive that
    answers late is slow, not gone. Slots the clock skips (strict real time after a pause) are logged
    without a measurement and counted as ``overruns``. Ctrl-C is a controlled stop
    (``XYController.plan_stop``: to rest in ``STOP_S``, held for ``STOP_SETTLE_CYCLES``); a second Ctrl-C
    stops at once; ``stop_at`` plans that stop at a cycle, as a Ctrl-C there would (the replay of a stopped
    run, or a test's). ``tuner``: ARC's K and Gamma changed between two cycles when asked
    (``hilservo.loop.live_tuning``), each change kept with its cycle.
    """
    n = traj.cycles
    period = traj.period_s
    clock = clock if clock is not None else LockstepClock(period)
    cycle = CycleLoop(controller, traj, link, log, clock, drive_timeout_s, following_error_m)
    overruns = 0
    k = 0
    stop_end: int | None = None
    stop_cycle: int | None = None
    t_stop = 0.0
    with CtrlC(ctrl_c) as interrupt:
        link.start(start_timeout_s)
        clock.start(start_delay_s)
        if tuner is not None:
            tuner.cycling(True)
        try:
            while k < n:
                if tuner is not None and tuner.seq[0] != tuner.seen:  # a cycle boundary: the laws are idle
                    tuner.apply(k)
                if interrupt.count or (stop_at is not None and k >= stop_at):  # bring the table to rest, end
                    if stop_end is None:
                        stop_end = controller.plan_stop(k, (cycle.yd_x, cycle.yd_y), STOP_S, STOP_SETTLE_CYCLES)
                        t_stop, stop_cycle = k * period, k
                    if k >= stop_end or interrupt.count > 1:
                        cycle.reason = (f"interrupted (Ctrl-C): controlled stop from t = {t_stop:.3f} s in "
                                        f"{STOP_S * 1e3:g} ms" if interrupt.count <= 1 else
                                        "interrupted twice (Ctrl-C): stopped at once")
                        break
                log.upkeep(k)
                skipped = clock.skipped(k, n - k)
                if skipped:  # strict real time after a pause: these slots have passed
                    for j in range(k, k + skipped):
                        cycle.log_missed(j, math.nan)
                    overruns += skipped
                    k += skipped
                    log.rows_written = k
                    continue
                if cycle.read(k) and cycle.update(k):
                    cycle.write(k)
                    cycle.log_row(k)
                else:
                    cycle.log_missed(k, clock.error_us)
                k += 1
                log.rows_written = k
                if cycle.reason:
                    break
        except ForeignFrames as exc:
            cycle.reason = exc.at_cycle(k)
        except (DriveFault, LinkError) as exc:
            cycle.reason = str(exc)
        finally:
            wall_s = clock.wall_s()
            if tuner is not None:
                tuner.cycling(False)
            try:
                link.stop()
            except Exception as exc:  # the bus may be gone; the log must still be saved
                cycle.reason = cycle.reason or f"stop failed: {exc}"
            log.close()
    counters = dict(link.counters)
    counters["overruns"] = overruns
    reason = cycle.reason
    completed = not reason and log.rows_written == n
    return RunResult(log.rows_written, completed, reason, link_counters=counters, drive=link.drive_report(),
                     pauses=clock.report(), realtime_factor=realtime_factor(log.rows_written * period, wall_s),
                     tuning=list(tuner.events) if tuner is not None else [], stop_cycle=stop_cycle)
