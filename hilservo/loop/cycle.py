"""The controller's cycle loop: wait for the slot, SYNC, step the controller, command, log.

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

from hilservo.bus.codes import CMD_FOLLOWING_ERROR
from hilservo.controllers.base import XYController
from hilservo.loop.link import DriveFault, ForeignFrames, Link, LinkError
from hilservo.loop.live_tuning import LiveTuning
from hilservo.loop.signal_log import SignalLog
from hilservo.motion.trajectory import Trajectory
from hilservo.rt.clock import CycleClock, LockstepClock
from hilservo.rt.pacing import realtime_factor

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


def run_cycles(controller: XYController, traj: Trajectory, link: Link, log: SignalLog,
               clock: CycleClock | None = None, start_delay_s: float = 0.005,
               drive_timeout_s: float = DRIVE_TIMEOUT_S, following_error_m: float = FOLLOWING_ERROR_M,
               ctrl_c: bool = True, start_timeout_s: float = 10.0, tuner: LiveTuning | None = None) -> RunResult:
    """Run every cycle of ``traj`` on ``clock`` (default: lockstep); stop early, cleanly, on a drive fault,
    a silent drive, a following error, a failing law or Ctrl-C.

    A cycle whose ENCODER frame does not come in time sends no command (the drive holds the last one). The
    drive counts as lost only when nothing at all came from it for ``drive_timeout_s``: a drive that
    answers late is slow, not gone. A tracking error beyond ``following_error_m`` on either axis faults the
    drive (CONTROL_COMMAND FOLLOWING_ERROR: outputs zeroed at once). A law that raises, or gives NaN or
    inf, sends nothing; the reason names the law and the cycle, and the link's stop disables the drive.
    Slots the clock skips (strict real time after a pause) are logged without a measurement and counted as
    ``overruns``. Ctrl-C is a controlled stop (``XYController.plan_stop``: to rest in ``STOP_S``, held for
    ``STOP_SETTLE_CYCLES``); a second Ctrl-C stops at once. ``tuner``: ARC's K and Gamma changed between
    two cycles when asked (``hilservo.loop.live_tuning``), each change kept with its cycle.
    """
    n = traj.cycles
    period = traj.period_s
    clock = clock if clock is not None else LockstepClock(period)
    yd_x, yd_y = traj.pos[0].tolist(), traj.pos[1].tolist()
    law_x, law_y = controller.laws
    rx, ry = law_x.r, law_y.r
    res_x, res_y = controller.resolution
    data = log.data
    nan = math.nan
    perf = clock.time.now

    def missed(j: int, period_error_us: float) -> None:
        """The row of a cycle without a measurement or without a command."""
        data[j] = (j, j * period, yd_x[j], yd_y[j], rx[j], ry[j], nan, nan, nan, nan, nan, nan, nan, nan,
                   period_error_us, nan, nan, 0.0, nan, nan, nan, nan)

    origin = None
    overruns = 0
    reason = ""
    k = 0
    stop_end: int | None = None
    t_stop = 0.0
    with CtrlC(ctrl_c) as interrupt:
        link.start(start_timeout_s)
        clock.start(start_delay_s)
        try:
            while k < n:
                if tuner is not None and tuner.seq[0] != tuner.seen:  # a cycle boundary: the laws are idle
                    tuner.apply(k)
                if interrupt.count:  # Ctrl-C: bring the table to rest, then end the run
                    if stop_end is None:
                        stop_end, t_stop = controller.plan_stop(k, (yd_x, yd_y), STOP_S, STOP_SETTLE_CYCLES), k * period
                    if k >= stop_end or interrupt.count > 1:
                        reason = (f"interrupted (Ctrl-C): controlled stop from t = {t_stop:.3f} s in "
                                  f"{STOP_S * 1e3:g} ms" if interrupt.count == 1 else
                                  "interrupted twice (Ctrl-C): stopped at once")
                        break
                skipped = clock.skipped(k, n - k)
                if skipped:  # strict real time after a pause: these slots have passed
                    for j in range(k, k + skipped):
                        missed(j, nan)
                    overruns += skipped
                    k += skipped
                    log.rows_written = k
                    continue
                t_sync = clock.wait(k)
                counts = link.sync(k & 0xFF, clock.reply_timeout())
                t_enc = perf()
                clock.replied(k, counts is not None, t_enc)
                if counts is not None:
                    cx, cy = counts
                    if origin is None:
                        origin = counts
                        controller.reset((0, 0))
                    cx -= origin[0]
                    cy -= origin[1]
                    ex, ey = yd_x[k] - cx * res_x, yd_y[k] - cy * res_y
                    if -following_error_m <= ex <= following_error_m and -following_error_m <= ey <= following_error_m:
                        try:
                            ux, uy = controller.step(k, cx, cy)
                        except Exception as exc:  # a user's law that raises: stop safely, say where
                            reason = (f"controller {controller.name} raised {type(exc).__name__}: {exc} at cycle "
                                      f"{k}: nothing sent; the drive was disabled")
                        else:
                            if -1e300 < ux < 1e300 and -1e300 < uy < 1e300:  # NaN fails both comparisons
                                ux, uy = link.command(k & 0xFF, ux, uy)
                                t_dac = perf()
                                data[k] = (k, k * period, yd_x[k], yd_y[k], rx[k], ry[k], cx, cy, controller.v[0],
                                           controller.v[1], ux, uy, ex, ey, clock.error_us,
                                           (t_enc - t_sync) * 1e6, (t_dac - t_enc) * 1e6, 1.0, law_x.d_hat,
                                           law_y.d_hat, law_x.j_hat, law_y.j_hat)
                                k += 1
                                log.rows_written = k
                                continue
                            reason = (f"controller {controller.name} produced a non-finite command (x {ux!r}, "
                                      f"y {uy!r}) at cycle {k}: not sent; the drive was disabled")
                    else:
                        link.send_command(CMD_FOLLOWING_ERROR)
                        axis, e = ("x", ex) if abs(ex) > following_error_m else ("y", ey)
                        reason = (f"following error {e * 1e3:+.3f} mm on {axis} at cycle {k} (limit "
                                  f"{following_error_m * 1e3:g} mm): drive faulted")
                else:
                    silent = link.silent_for()
                    if silent > drive_timeout_s:
                        reason = f"drive lost: no frame from it for {silent * 1e3:.1f} ms"
                missed(k, clock.error_us)  # the one way a cycle ends without a command
                k += 1
                log.rows_written = k
                if reason:
                    break
        except ForeignFrames as exc:
            reason = exc.at_cycle(k)
        except (DriveFault, LinkError) as exc:
            reason = str(exc)
        finally:
            wall_s = clock.wall_s()
            try:
                link.stop()
            except Exception as exc:  # the bus may be gone; the log must still be saved
                reason = reason or f"stop failed: {exc}"
            log.close()
    counters = dict(link.counters)
    counters["overruns"] = overruns
    completed = not reason and log.rows_written == n
    return RunResult(log.rows_written, completed, reason, link_counters=counters, drive=link.drive_report(),
                     pauses=clock.report(), realtime_factor=realtime_factor(log.rows_written * period, wall_s),
                     tuning=list(tuner.events) if tuner is not None else [])
