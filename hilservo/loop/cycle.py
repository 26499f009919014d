"""The controller's cycle loop, composing a controller, a link to the drive, pacing and the signal log.

Pacing ``realtime`` (strict): SYNC k goes out at the absolute deadline t0 + k T on the monotonic clock
(``pacing.wait_until``: sleep, then spin); a loop that wakes a period late or more skips the slots that
passed, and the table (in wall time) has moved on without commands. Pacing ``paced``: the same deadlines,
but after a pause (a wake-up more than a period late) the schedule is re-anchored at the current slot
instead: nothing is skipped, and the drive in its paced clock advances one period per SYNC, so the pause
costs the rig wall time, not motion. Pacing ``lockstep``: the next SYNC goes out as soon as the previous
command is sent. ``direct`` is lockstep with the drive in-process.

Every run counts the pauses it met (``pauses``: wake-ups more than a period late; absorbed in paced, not
in strict real time) and the wall time it took, for ``timing.host_pause*`` and ``timing.realtime_factor``.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import signal as scipy_signal

from hilservo.controllers.base import XYController
from hilservo.loop.links import FOLLOWING_ERROR, DriveFault, LinkError
from hilservo.rt.pacing import SPIN_S, PauseMeter, realtime_factor, wait_until
from hilservo.loop.signal_log import SignalLog
from hilservo.motion.trajectory import Trajectory

DRIVE_TIMEOUT_S = 0.02  # no frame at all from the drive for this long: lost (see the drive's watchdog)
STOP_S = 0.05  # Ctrl-C: the desired motion ramps to rest in this long
STOP_SETTLE_CYCLES = 125  # ... and the loop holds the rest position this long (50 ms) before it disables
FOLLOWING_ERROR_M = 1e-3  # LinuxCNC's idea: beyond this tracking error something is wrong; fault the drive
PACED_DRIVE_TIMEOUT_S = 1.0  # paced: a drive silent this long (of this process's running time) is lost
PACED_ENC_WAIT = 2.5  # paced: after a cycle with its ENCODER frame, wait this many periods for the next
PACED_MISS_WAIT_S = 0.02  # ... and after a cycle without, this long (a drive stalled alone is waited for)


@dataclass
class RunResult:
    cycles: int
    completed: bool
    reason: str = ""
    link_counters: dict = field(default_factory=dict)
    drive: dict = field(default_factory=dict)
    pauses: dict = field(default_factory=dict)  # PauseMeter.report(): host_pauses, host_pause_max_ms, ..._total_ms
    realtime_factor: float | None = None  # plant seconds per wall second over the cycling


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
        if z is None:  # a plug-in: its desired motion (which it reads) becomes the stop
            _plan_stop_for_plugin(law.ctx, traj, desired[i], k, end, stop_s)
            continue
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


def _plan_stop_for_plugin(ctx, traj: Trajectory, desired: list, k: int, end: int, stop_s: float) -> None:
    """The same cosine-ramped stop, written into a plug-in's desired position, velocity and acceleration."""
    period = traj.period_s
    p0, v0 = desired[k], float(ctx.desired_vel[k])
    for j in range(k, len(desired)):
        t = min((j - k) * period, stop_s)
        pos = p0 + v0 / 2 * (t + stop_s / math.pi * math.sin(math.pi * t / stop_s))
        desired[j] = ctx.desired_pos[j] = pos
        ctx.desired_vel[j] = v0 * (1 + math.cos(math.pi * t / stop_s)) / 2
        ctx.desired_acc[j] = -v0 * math.pi / (2 * stop_s) * math.sin(math.pi * t / stop_s) if t < stop_s else 0.0


CATCH_SIGINT = True  # a sweep's pool process sets it False (hilservo.sweep.run)


def run_cycles(controller: XYController, traj: Trajectory, link, log: SignalLog, pacing: str = "lockstep",
               spin_s: float = SPIN_S, start_delay_s: float = 0.005,
               drive_timeout_s: float = DRIVE_TIMEOUT_S, following_error_m: float = FOLLOWING_ERROR_M) -> RunResult:
    """Run every cycle of ``traj``; on a drive fault, a silent drive or Ctrl-C, stop early, cleanly.

    Ctrl-C is a controlled stop: the desired motion ramps to rest in ``STOP_S`` and is held for
    ``STOP_SETTLE_CYCLES``, then the run ends and the drive is disabled; a second Ctrl-C stops at once.

    A cycle whose ENCODER frame does not come in time is skipped (no command; the drive holds the last
    one). The drive counts as lost only when nothing at all came from it for ``drive_timeout_s``: a drive
    that answers late is slow, not gone.

    A tracking error beyond ``following_error_m`` on either axis faults the drive (CONTROL_COMMAND
    FOLLOWING_ERROR: outputs zeroed at once) and stops the run with the reason.

    A non-finite command (NaN or inf from the control law), or a law that raises, sends nothing: the run
    stops at that cycle with the reason (naming the law and the cycle), and the link's stop disables the
    drive.

    In strict real time a loop that wakes up more than a period late does not send the SYNCs it missed
    in a burst: it skips those slots (logged with ``enc_ok = 0``, counted as ``overruns``) and carries on
    at the current one, as a time master must. Paced, it re-anchors its schedule there instead; it waits
    ``PACED_ENC_WAIT`` periods for an ENCODER frame after a good cycle (a lost frame costs one cycle and a
    millisecond; a drive that answers late is answered, and its command still counts),
    and after a miss up to ``PACED_MISS_WAIT_S`` (a drive stalled alone is waited for, not flooded with
    SYNCs that would each cost it a period), then re-anchors; that wait is not a host pause.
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
    paced = pacing == "paced"
    scheduled = realtime or paced
    pauses = PauseMeter(period)
    short_wait, enc_ok = PACED_ENC_WAIT * period, True

    def missed(j: int, period_error_us: float) -> None:
        """The row of a cycle without a measurement (skipped slot or ENCODER frame not in time)."""
        data[j] = (j, j * period, yd_x[j], yd_y[j], rx[j], ry[j], nan, nan, nan, nan, nan, nan, nan, nan,
                   period_error_us, nan, nan, 0.0, nan, nan, nan, nan)

    perf, sleep = time.perf_counter, time.sleep
    interrupted = []
    # Ctrl-C ends the run cleanly, except in a thread (a Dask worker) or a sweep's pool process (the sweep
    # handles Ctrl-C there, and a cut run must not count as finished)
    catch = CATCH_SIGINT and threading.current_thread() is threading.main_thread()
    previous_handler = signal.signal(signal.SIGINT, lambda *_: interrupted.append(1)) if catch else None
    link.start()
    origin = None
    overruns = 0
    reason = ""
    k = 0
    anchor = t0 = perf() + start_delay_s
    k_anchor = 0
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
            if scheduled:
                deadline = anchor + (k - k_anchor) * period
                late = perf() - deadline
                if pauses.gap(0.0, late):  # a period late or more: the host paused this loop
                    if paced:  # the rig's time waits: carry on from this slot, one period a SYNC
                        anchor, k_anchor, deadline = deadline + late, k, deadline + late
                    else:  # strict: skip the slots that have passed
                        late_slots = min(int(late / period), n - k)
                        for j in range(k, k + late_slots):
                            missed(j, nan)
                        overruns += late_slots
                        k += late_slots
                        log.rows_written = k
                        continue
                t_sync = wait_until(deadline, spin_s, perf, sleep)
                period_error_us = (t_sync - deadline) * 1e6
            else:
                t_sync = perf()
                period_error_us = nan
            waited_long = paced and not enc_ok
            counts = link.sync(k & 0xFF, (PACED_MISS_WAIT_S if waited_long else short_wait) if paced else None)
            t_enc = perf()
            enc_ok = counts is not None
            if counts is None:
                if waited_long:  # the schedule carries on from here; the wait was ours, not the host's
                    anchor, k_anchor = t_enc, k + 1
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
            try:
                ux, uy = controller.step(k, cx, cy)
            except Exception as exc:  # a user's law that raises: stop safely, say where
                missed(k, period_error_us)
                k += 1
                log.rows_written = k
                reason = (f"controller {controller.name} raised {type(exc).__name__}: {exc} at cycle {k - 1}: "
                          "nothing sent; the drive was disabled")
                break
            if not (-1e300 < ux < 1e300 and -1e300 < uy < 1e300):  # NaN fails both comparisons
                missed(k, period_error_us)
                k += 1
                log.rows_written = k
                reason = (f"controller {controller.name} produced a non-finite command (x {ux!r}, y {uy!r}) at "
                          f"cycle {k - 1}: not sent; the drive was disabled")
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
        wall_s = perf() - t0
        if catch:
            signal.signal(signal.SIGINT, previous_handler)
        try:
            link.stop()
        except Exception as exc:  # the bus may be gone; the log must still be saved
            reason = reason or f"stop failed: {exc}"
        log.close()
    counters = dict(link.counters)
    counters["overruns"] = overruns
    completed = not reason and log.rows_written == n
    return RunResult(log.rows_written, completed, reason, link_counters=counters, drive=link.drive_report(),
                     pauses=pauses.report("host_pause"),
                     realtime_factor=realtime_factor(log.rows_written * period, wall_s))
