"""The controller's cycle loop, composing a controller, a link to the drive, pacing and the signal log.

Pacing ``realtime``: SYNC k goes out at the absolute deadline t0 + k T on the monotonic clock (sleep until
``spin_s`` before it, then spin). Pacing ``lockstep``: the next SYNC goes out as soon as the previous
command is sent (the drive then advances exactly one period per SYNC). ``direct`` is lockstep with the
drive in-process.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, field

from hilservo.controllers.base import XYController
from hilservo.links import DriveFault
from hilservo.signal_log import SignalLog
from hilservo.trajectory import Trajectory

MAX_CONSECUTIVE_ENCODER_TIMEOUTS = 3


class RunAborted(Exception):
    """The loop stopped before the end of the trajectory; the log holds every completed cycle."""


@dataclass
class RunResult:
    cycles: int
    completed: bool
    reason: str = ""
    realtime: dict = field(default_factory=dict)
    link_counters: dict = field(default_factory=dict)
    drive: dict = field(default_factory=dict)


def run_cycles(controller: XYController, traj: Trajectory, link, log: SignalLog, pacing: str = "lockstep",
               spin_s: float = 0.00015, start_delay_s: float = 0.005) -> RunResult:
    """Run every cycle of ``traj``; on a drive fault, lost encoder frames or Ctrl-C, stop early, cleanly."""
    n = traj.cycles
    period = traj.period_s
    yd_x, yd_y = traj.pos[0].tolist(), traj.pos[1].tolist()
    rx, ry = controller.laws[0].r, controller.laws[1].r
    res_x, res_y = controller.resolution
    data = log.data
    realtime = pacing == "realtime"
    perf, sleep = time.perf_counter, time.sleep
    interrupted = []
    previous_handler = signal.signal(signal.SIGINT, lambda *_: interrupted.append(1))
    link.start()
    origin = None
    lost = 0
    reason = ""
    k = 0
    t0 = perf() + start_delay_s
    try:
        for k in range(n):
            if interrupted:
                reason = "interrupted (Ctrl-C)"
                break
            if realtime:
                deadline = t0 + k * period
                remaining = deadline - perf()
                if remaining > spin_s:
                    sleep(remaining - spin_s)
                while perf() < deadline:
                    pass
                t_sync = perf()
                period_error_us = (t_sync - deadline) * 1e6
            else:
                t_sync = perf()
                period_error_us = math.nan
            counts = link.sync(k & 0xFF)
            t_enc = perf()
            if counts is None:
                lost += 1
                data[k] = (k, k * period, yd_x[k], yd_y[k], rx[k], ry[k], math.nan, math.nan, math.nan,
                           math.nan, math.nan, math.nan, math.nan, math.nan, period_error_us, math.nan,
                           math.nan, 0.0)
                log.rows_written = k + 1
                if lost >= MAX_CONSECUTIVE_ENCODER_TIMEOUTS:
                    reason = f"drive lost: no ENCODER frame for {lost} consecutive cycles"
                    break
                continue
            lost = 0
            cx, cy = counts
            if origin is None:
                origin = counts
                controller.reset((0, 0))
            cx -= origin[0]
            cy -= origin[1]
            ux, uy = controller.step(k, cx, cy)
            ux, uy = link.command(k & 0xFF, ux, uy)
            t_dac = perf()
            data[k] = (k, k * period, yd_x[k], yd_y[k], rx[k], ry[k], cx, cy, controller.v[0],
                       controller.v[1], ux, uy, yd_x[k] - cx * res_x, yd_y[k] - cy * res_y, period_error_us,
                       (t_enc - t_sync) * 1e6, (t_dac - t_enc) * 1e6, 1.0)
            log.rows_written = k + 1
        else:
            k = n
    except DriveFault as exc:
        reason = str(exc)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        try:
            link.stop()
        except Exception as exc:  # the bus may be gone; the log must still be saved
            reason = reason or f"stop failed: {exc}"
        log.close()
    completed = not reason and log.rows_written == n
    return RunResult(log.rows_written, completed, reason, link_counters=dict(link.counters),
                     drive=link.drive_report())
