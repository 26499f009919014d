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

import numpy as np
from scipy import signal as scipy_signal

from hilservo.controllers.base import XYController
from hilservo.links import FOLLOWING_ERROR, DriveFault, LinkError
from hilservo.signal_log import SignalLog
from hilservo.trajectory import Trajectory

DRIVE_TIMEOUT_S = 0.02  # no frame at all from the drive for this long: lost (see the drive's watchdog)
STOP_S = 0.05  # Ctrl-C: the desired motion ramps to rest in this long
STOP_SETTLE_CYCLES = 125  # ... and the loop holds the rest position this long (50 ms) before it disables
FOLLOWING_ERROR_M = 1e-3  # LinuxCNC's idea: beyond this tracking error something is wrong; fault the drive


@dataclass
class RunResult:
    cycles: int
    completed: bool
    reason: str = ""
    link_counters: dict = field(default_factory=dict)
    drive: dict = field(default_factory=dict)


def plan_controlled_stop(controller: XYController, traj: Trajectory, desired: tuple[list, list], k: int,
                         stop_s: float, settle_cycles: int) -> int:
    """Replace the run from cycle ``k`` by a stop: each axis's desired velocity ramps from its value at
    ``k`` to zero as (1 + cos(pi t / stop_s)) / 2 (no jerk step at the end), then the position is held for
    ``settle_cycles``. The laws' ZPETC references follow: the filter is linear, so the new reference is the
    old one plus the ZPETC of the change, which is zero before ``k`` (computed over the stop's window
    only, so planning takes well under a period). Returns the cycle at which the run ends."""
    period = traj.period_s
    n = len(desired[0])
    end = min(n, k + max(1, int(round(stop_s / period))) + settle_cycles)
    for i, law in enumerate(controller.laws):
        z = law.zpetc
        window = min(n, end + z.preview + 1)
        p0, v0 = desired[i][k], float(traj.vel[i][k])
        change = np.zeros(window - k)
        for j in range(k, window):
            t = min((j - k) * period, stop_s)
            new = p0 + v0 / 2 * (t + stop_s / math.pi * math.sin(math.pi * t / stop_s))
            change[j - k] = new - desired[i][j]
            desired[i][j] = new
            vel = v0 * (1 + math.cos(math.pi * t / stop_s)) / 2
            if law.friction_ff[j]:
                law.friction_ff[j] = abs(law.friction_ff[j]) * (1.0 if vel > 0 else -1.0 if vel < 0 else 0.0)
        shifted = scipy_signal.lfilter(z.fir, z.ba, change)  # (h * change)[j - k]; r[j] takes it at j + preview
        for j in range(k, min(end, window - z.preview)):
            law.r[j] += float(shifted[j - k + z.preview])
    return end


def run_cycles(controller: XYController, traj: Trajectory, link, log: SignalLog, pacing: str = "lockstep",
               spin_s: float = 0.00015, start_delay_s: float = 0.005,
               drive_timeout_s: float = DRIVE_TIMEOUT_S, following_error_m: float = FOLLOWING_ERROR_M) -> RunResult:
    """Run every cycle of ``traj``; on a drive fault, a silent drive or Ctrl-C, stop early, cleanly.

    Ctrl-C is a controlled stop: the desired motion ramps to rest in ``STOP_S`` and is held for
    ``STOP_SETTLE_CYCLES``, then the run ends and the drive is disabled; a second Ctrl-C stops at once.

    A cycle whose ENCODER frame does not come in time is skipped (no command; the drive holds the last
    one). The drive counts as lost only when nothing at all came from it for ``drive_timeout_s``: a drive
    that answers late is slow, not gone.

    A tracking error beyond ``following_error_m`` on either axis faults the drive (CONTROL_COMMAND
    FOLLOWING_ERROR: outputs zeroed at once) and stops the run with the reason.

    A non-finite command (NaN or inf from the control law) is never sent: the run stops at that cycle
    with the reason, and the link's stop disables the drive.

    In real time a loop that wakes up more than a period late does not send the SYNCs it missed in a
    burst: it skips those slots (logged with ``enc_ok = 0``, counted as ``overruns``) and carries on at
    the current one, as a time master must.
    """
    n = traj.cycles
    period = traj.period_s
    yd_x, yd_y = traj.pos[0].tolist(), traj.pos[1].tolist()
    law_x, law_y = controller.laws
    rx, ry = law_x.r, law_y.r
    res_x, res_y = controller.resolution
    data = log.data
    nan = math.nan
    realtime = pacing == "realtime"

    def missed(j: int, period_error_us: float) -> None:
        """The row of a cycle without a measurement (skipped slot or ENCODER frame not in time)."""
        data[j] = (j, j * period, yd_x[j], yd_y[j], rx[j], ry[j], nan, nan, nan, nan, nan, nan, nan, nan,
                   period_error_us, nan, nan, 0.0, nan, nan, nan, nan)

    perf, sleep = time.perf_counter, time.sleep
    interrupted = []
    previous_handler = signal.signal(signal.SIGINT, lambda *_: interrupted.append(1))
    link.start()
    origin = None
    overruns = 0
    reason = ""
    k = 0
    t0 = perf() + start_delay_s
    stop_end = None
    try:
        while k < n:
            if interrupted and stop_end is None:  # Ctrl-C: bring the table to rest, then end the run
                stop_end = plan_controlled_stop(controller, traj, (yd_x, yd_y), k, STOP_S, STOP_SETTLE_CYCLES)
                t_stop = k * period
            if stop_end is not None and (k >= stop_end or len(interrupted) > 1):
                reason = (f"interrupted (Ctrl-C): controlled stop from t = {t_stop:.3f} s in {STOP_S * 1e3:g} ms"
                          if len(interrupted) == 1 else "interrupted twice (Ctrl-C): stopped at once")
                break
            if realtime:
                deadline = t0 + k * period
                remaining = deadline - perf()
                if remaining > spin_s:
                    sleep(remaining - spin_s)
                elif remaining < -period:  # woke up too late: skip the slots that have passed
                    late_slots = min(int(-remaining / period), n - k)
                    for j in range(k, k + late_slots):
                        missed(j, nan)
                    overruns += late_slots
                    k += late_slots
                    log.rows_written = k
                    continue
                while perf() < deadline:
                    pass
                t_sync = perf()
                period_error_us = (t_sync - deadline) * 1e6
            else:
                t_sync = perf()
                period_error_us = nan
            counts = link.sync(k & 0xFF)
            t_enc = perf()
            if counts is None:
                missed(k, period_error_us)
                k += 1
                log.rows_written = k
                silent = link.silent_for()
                if silent > drive_timeout_s:
                    reason = f"drive lost: no frame from it for {silent * 1e3:.1f} ms"
                    break
                continue
            cx, cy = counts
            if origin is None:
                origin = counts
                controller.reset((0, 0))
            cx -= origin[0]
            cy -= origin[1]
            ex, ey = yd_x[k] - cx * res_x, yd_y[k] - cy * res_y
            if not (-following_error_m <= ex <= following_error_m and -following_error_m <= ey <= following_error_m):
                link.send_command(FOLLOWING_ERROR)
                missed(k, period_error_us)
                k += 1
                log.rows_written = k
                axis, e = ("x", ex) if abs(ex) > following_error_m else ("y", ey)
                reason = (f"following error {e * 1e3:+.3f} mm on {axis} at cycle {k - 1} (limit "
                          f"{following_error_m * 1e3:g} mm): drive faulted")
                break
            ux, uy = controller.step(k, cx, cy)
            if not (-1e300 < ux < 1e300 and -1e300 < uy < 1e300):  # NaN fails both comparisons
                missed(k, period_error_us)
                k += 1
                log.rows_written = k
                reason = (f"controller produced a non-finite command (x {ux!r}, y {uy!r}) at cycle {k - 1}: "
                          "not sent; the drive was disabled")
                break
            ux, uy = link.command(k & 0xFF, ux, uy)
            t_dac = perf()
            data[k] = (k, k * period, yd_x[k], yd_y[k], rx[k], ry[k], cx, cy, controller.v[0],
                       controller.v[1], ux, uy, ex, ey, period_error_us,
                       (t_enc - t_sync) * 1e6, (t_dac - t_enc) * 1e6, 1.0, law_x.d_hat, law_y.d_hat,
                       law_x.j_hat, law_y.j_hat)
            k += 1
            log.rows_written = k
    except (DriveFault, LinkError) as exc:
        reason = str(exc)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        try:
            link.stop()
        except Exception as exc:  # the bus may be gone; the log must still be saved
            reason = reason or f"stop failed: {exc}"
        log.close()
    counters = dict(link.counters)
    counters["overruns"] = overruns
    completed = not reason and log.rows_written == n
    return RunResult(log.rows_written, completed, reason, link_counters=counters, drive=link.drive_report())
