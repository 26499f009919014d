"""The fault matrix (issue 5): each fault run with the real processes on a bus, and its measured reaction.

Every function starts firmware-sim and a bus recorder as child processes and the controller as a third
(``hilservo run``), injects the fault, stops everything and returns what happened, read from the
processes' own records (the drive's stop report and truth.csv, the controller's summary.json, the
recorder's candump log), so the reaction times are measured, not inferred:

- ``controller_killed``: SIGKILL to the controller mid-motion; the drive's watchdog.
- ``emulator_killed``: SIGKILL to firmware-sim mid-run; the controller's drive-lost detection.
- ``estop_during_motion``: an ESTOP command from a third process mid-motion.
- ``frame_faults``: the controller's frames lost, late or duplicated.

``mode`` is the rig's clock: ``paced`` (default: a pause of the host is absorbed, so the fault's own logic
is what decides) or ``realtime`` (strict wall clock). Strict runs use ``STRICT_DRIVE_ARGS`` and
``STRICT_CONTROLLER_ARGS``: limits above the pauses of this project's hosts (24-42 ms at most seen), so that
only the injected fault trips them; each result carries the pauses both processes observed
(``*_pause_*_ms``), and the reaction is judged against the limit plus those pauses.
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import can

from hilservo.analysis.summary import read_truth
from hilservo.rig.processes import cpu_plan, drive_report, start_drive, start_recorder
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import BusSpec

STRICT_WATCHDOG_PERIODS = 250  # 100 ms
STRICT_DRIVE_ARGS = ["--watchdog-periods", str(STRICT_WATCHDOG_PERIODS)]
STRICT_CONTROLLER_ARGS = ["--drive-timeout-ms", "250", "--following-error-mm", "50"]


def _controller(spec: BusSpec, out: Path, extra: list[str], mode: Pacing = Pacing.PACED) -> subprocess.Popen:
    margins = STRICT_CONTROLLER_ARGS if mode is Pacing.REALTIME else []
    args = [sys.executable, "-m", "hilservo", "run", "--clock", mode.value, "--out", str(out), *spec.cli_args(),
            *margins, *extra]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc


def _headline(stdout: str) -> str:
    """The run's headline (``mode ...: stable`` or ``NOT STABLE (reason)``), after any TIMING line."""
    lines = stdout.strip().splitlines()
    return next((line for line in lines if line.startswith("mode ")), lines[0] if lines else "")


def _wait_started(proc: subprocess.Popen) -> None:
    """Until the controller has announced its run (then it enables the drive and starts cycling)."""
    assert proc.stdout is not None and proc.stderr is not None  # both are pipes (_controller)
    line = proc.stdout.readline()
    if "results in" not in line:
        raise RuntimeError(f"controller did not start: {line.strip() or proc.stderr.read().strip()}")


class _Rig:
    """firmware-sim (clock ``mode``, truth.csv) and a bus recorder as children in ``out``; ``controller``
    starts ``hilservo run`` in the same mode as a third process. After the ``with`` block, ``drive_code``
    and ``drive_stdout`` hold what firmware-sim said when it stopped (or had said when it was killed).

    The drive is started, not waited for: ``controller`` starts its process first and then waits for the
    drive (the two start side by side); a master in this process calls ``ready()`` before it speaks."""

    def __init__(self, spec: BusSpec, out: Path, drive_args: list[str], mode: Pacing = Pacing.PACED):
        margins = STRICT_DRIVE_ARGS if mode is Pacing.REALTIME else []
        self.spec, self.out, self.drive_args, self.mode = spec, out, margins + drive_args, mode
        self.truth = out / "truth.csv"

    def __enter__(self) -> _Rig:
        self.out.mkdir(parents=True, exist_ok=True)
        drive_cpu, self.ctl_cpu = cpu_plan()
        self.recorder = start_recorder(self.spec, self.out / "bus.log")
        try:
            self.drive = start_drive(self.spec, None, self.mode, self.truth, drive_cpu, self.drive_args, wait=False)
        except BaseException:
            self.recorder.stop()
            raise
        return self

    def ready(self, beside: subprocess.Popen | None = None) -> None:
        """Until the drive is listening (``beside``: killed if it never is)."""
        self.drive.wait_ready(beside)

    def controller(self, extra: list[str], wait: bool = True) -> subprocess.Popen:
        """``hilservo run`` in the rig's mode, started beside the drive's start (its ENABLE waits up to 10 s for
        the drive); with ``wait``, return once the drive's truth shows it cycling."""
        proc = _controller(self.spec, self.out / "controller", extra, self.mode)
        self.ready(beside=proc)
        if wait:
            _wait_started(proc)
            wait_cycling(self.truth)
        return proc

    def __exit__(self, *exc) -> None:
        try:
            self.drive_code, self.drive_stdout, _ = self.drive.stop()
        finally:
            self.recorder.stop()


def wait_cycling(truth: Path, rows: int = 100, timeout_s: float = 120.0,
                 proc: subprocess.Popen | None = None) -> None:
    """Until the drive's truth file shows ``rows`` cycles: the run is under way. A cold machine may take
    seconds to start the controller; ``timeout_s`` is the rig's own allowance for its drive to get ready.
    ``proc``: the process that runs it (a demo): if it ends first, say how, rather than wait on."""
    end = time.monotonic() + timeout_s
    seen = 0
    while time.monotonic() < end:
        try:
            with open(truth) as fh:
                seen = sum(1 for _ in fh) - 1
                if seen >= rows:
                    return
        except FileNotFoundError:
            pass
        if proc is not None and proc.poll() is not None:
            err = proc.stderr.read().strip().splitlines() if proc.stderr else []
            out = proc.stdout.read().strip().splitlines() if proc.stdout else []
            raise RuntimeError(f"the run ended with code {proc.returncode} after {max(seen, 0)} cycles: "
                               f"{(err or out or ['no message'])[-1]}")
        time.sleep(0.02)
    raise RuntimeError(f"the run did not start within {timeout_s:g} s ({max(seen, 0)} cycles on record)")


def bus_frames(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path)))


def _last(frames, frame_id, before=math.inf):
    ts = [m.timestamp for m in frames if m.arbitration_id == frame_id and m.timestamp < before]
    return ts[-1] if ts else None


def _first(frames, frame_id, after=-math.inf, where=lambda m: True):
    for m in frames:
        if m.arbitration_id == frame_id and m.timestamp > after and where(m):
            return m.timestamp
    return None


def _pauses(report: dict, prefix: str) -> dict:
    """The pauses a process observed (a PauseMeter report), renamed with ``prefix``."""
    return {f"{prefix}_pauses": report.get("host_pauses"), f"{prefix}_pause_max_ms": report.get("host_pause_max_ms"),
            f"{prefix}_pause_total_ms": report.get("host_pause_total_ms")}


def _foreign(report: dict) -> dict:
    """What a FOREIGN_FRAME fault would rest on, for a failure's message: the frames with the drive's IDs it
    did not send, and the SYNCs it took for a second master's."""
    node = report.get("node") or {}
    return {"second_master_syncs": node.get("second_master_syncs"), "own_ids": report.get("own_ids")}


def controller_killed(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, kill_after_s: float = 0.4,
                      sync_timeout_ms: float = 500.0) -> dict:
    """SIGKILL the controller while the table moves; the drive must fault on its watchdog: paced, after
    ``sync_timeout_ms`` of its own running time without SYNC; strict, ``STRICT_WATCHDOG_PERIODS`` after
    the last command (wall time)."""
    p = default_protocol()
    drive_args = ["--sync-timeout-ms", str(sync_timeout_ms)] if mode is Pacing.PACED else []
    limit_ms = sync_timeout_ms if mode is Pacing.PACED else STRICT_WATCHDOG_PERIODS * 0.4
    with _Rig(spec, out, drive_args, mode) as rig:
        ctl = rig.controller([])
        time.sleep(kill_after_s)
        killed = ctl.poll() is None
        t_kill = time.time()
        ctl.send_signal(signal.SIGKILL)
        ctl.communicate()
        time.sleep(limit_ms * 1e-3 + 0.2)
    code, report = rig.drive_code, drive_report(rig.drive_stdout)
    frames = bus_frames(out / "bus.log")
    t_dac = _last(frames, p.dac.frame_id)
    t_emcy = _first(frames, p.emergency.frame_id, after=t_dac or 0)
    t_first_emcy = _first(frames, p.emergency.frame_id)
    t_state = _first(frames, p.drive_state.frame_id, after=t_dac or 0,
                     where=lambda m: p.drive_state.decode(m.data)[0] == 2)
    truth = read_truth(out / "truth.csv")
    last = {k: v[-1] for k, v in truth.items()} if truth else {}
    fault = report.get("fault") or {}
    from hilservo.loop.signal_log import SignalLog

    rows = SignalLog.load(out / "controller" / "signals.npy").shape[0]  # what the killed process left
    syncs = sum(1 for m in frames if m.arbitration_id == p.sync.frame_id)
    return {
        "killed_signal_rows": rows, "syncs_on_bus": syncs,
        "killed_mid_motion": killed,
        # the drive's watchdog fired before the kill: a pause of the host silenced the master first
        "fault_before_kill": t_first_emcy is not None and t_first_emcy < t_kill,
        "mode": mode.value,
        "fault_reason": fault.get("reason"),
        # paced: the drive's running time without SYNC; strict: last command -> fault (wall time)
        "reaction_ms": fault.get("sync_silence_ms") if mode is Pacing.PACED else fault.get("after_last_command_ms"),
        "limit_ms": limit_ms,
        **_pauses(report.get("pauses", {}), "drive"),
        "bus_reaction_ms": None if None in (t_dac, t_emcy) else round((t_emcy - t_dac) * 1e3, 3),
        "state_frame_after_ms": None if None in (t_dac, t_state) else round((t_state - t_dac) * 1e3, 3),
        "truth_last_state": last.get("state"),
        "truth_last_u_v": (last.get("x_u_v"), last.get("y_u_v")),
        "drive_exit_code": code,
        "foreign": _foreign(report),
    }


def emulator_killed(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, drive_timeout_ms: float | None = None,
                    kill_after_s: float = 0.4) -> dict:
    """SIGKILL firmware-sim mid-run; the controller must stop, save its results and exit non-zero
    (after ``drive_timeout_ms`` without a frame: paced 1000, of its own running time; strict 250)."""
    if drive_timeout_ms is None:
        drive_timeout_ms = 1000.0 if mode is Pacing.PACED else 250.0
    p = default_protocol()
    with _Rig(spec, out, [], mode) as rig:
        ctl = rig.controller(["--drive-timeout-ms", str(drive_timeout_ms)])
        time.sleep(kill_after_s)
        still_running = ctl.poll() is None
        rig.drive.proc.send_signal(signal.SIGKILL)
        t_kill = time.time()
        stdout, stderr = ctl.communicate(timeout=60)
    summary_path = out / "controller" / "summary.json"
    s = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    frames = bus_frames(out / "bus.log")
    last_drive = _last(frames, p.encoder.frame_id)  # the drive's last reply
    last_sync = _last(frames, p.sync.frame_id)
    reason = s.get("stop_reason", "")
    truth = read_truth(out / "truth.csv")
    truth_rows = len(truth.get("cycle", []))  # what the killed drive left on disk
    encoders = sum(1 for m in frames if m.arbitration_id == p.encoder.frame_id)
    # the kill, not an earlier scheduling stall, ended the run: the controller was still cycling at the kill
    by_the_kill = last_sync is not None and last_sync >= t_kill - 0.005
    silent_ms = float(reason.split("for ")[1].split(" ms")[0]) if "no frame from it for" in reason else None
    return {
        "killed_mid_run": still_running and by_the_kill,
        # the drive's last reply this long before the kill (a stall of its CPU, not the kill, silenced it)
        "drive_silent_before_kill_ms": None if last_drive is None else round((t_kill - last_drive) * 1e3, 1),
        "killed_truth_rows": truth_rows, "encoders_on_bus": encoders,
        **truth_lost(frames, truth),
        "exit_code": ctl.returncode,
        "message": _headline(stdout) or stderr.strip(),
        "stderr_lines": len(stderr.strip().splitlines()),
        "stop_reason": reason,
        "reaction_ms": silent_ms,  # controller's clock: last frame from the drive -> stop
        "bus_sync_after_drive_ms": None if None in (last_drive, last_sync)
        else round((last_sync - last_drive) * 1e3, 3),  # SYNCs still sent after the drive's last reply
        "rows_saved": s.get("timing", {}).get("cycles"),
        "syncs_on_bus": sum(1 for m in frames if m.arbitration_id == p.sync.frame_id),
        "files": sorted(f.name for f in (out / "controller").iterdir()),
        "kill_to_exit_s": round(time.time() - t_kill, 2),
        "drive_timeout_ms": drive_timeout_ms,
        "mode": mode.value,
        **_pauses(s.get("timing", {}), "controller"),
    }


def truth_lost(frames, truth: dict, period_s: float = PERIOD_S) -> dict:
    """What a killed drive's truth.csv lacks, judged on the bus: from the ENCODER frame of its last row (by
    the counter it echoes) to the drive's last frame, ``truth_lost_ms``; and how much of that the drive was
    stalled (its replies' gaps past two periods, summed), ``drive_stalled_in_lost_ms``: its writer thread
    stalls with it, so the loss is at most the writer's flush period plus that."""
    p = default_protocol()
    replies = [(m.timestamp, p.encoder.decode(m.data)[0]) for m in frames if m.arbitration_id == p.encoder.frame_id]
    counters = list(truth.get("sync_counter", []))[-8:]  # the last rows' (a row's reply may have been withheld)
    at = None
    for c in reversed(counters):
        at = next((q for q in range(len(replies) - 1, max(-1, len(replies) - 257), -1) if replies[q][1] == c), None)
        if at is not None:
            break
    if at is None:
        return {"truth_lost_ms": None, "drive_stalled_in_lost_ms": None}
    times = [t for t, _ in replies[at:]]
    stalled = sum(max(0.0, b - a - 2 * period_s) for a, b in itertools.pairwise(times))
    return {"truth_lost_ms": round((times[-1] - times[0]) * 1e3, 1),
            "drive_stalled_in_lost_ms": round(stalled * 1e3, 1)}


def send_estop(spec: BusSpec) -> bool:
    """ESTOP on the bus from this process, as ``hilservo estop`` sends it; True once the drive says FAULT."""
    from hilservo.loop.dbc_link import DbcLink
    from hilservo.shared.codes import CMD_ESTOP, FAULT
    from hilservo.shared.transport import open_bus

    bus = open_bus(spec)
    try:
        return DbcLink(bus, default_protocol(), 0.1).wait_state(FAULT, 2.0, resend=CMD_ESTOP)
    finally:
        bus.shutdown()


def estop_during_motion(spec: BusSpec, out: Path, mode: Pacing = Pacing.PACED, after_s: float = 0.4) -> dict:
    """An ESTOP from a third process (this one: the bus open before, so the command goes out at a chosen
    moment, ``after_s`` into the circle's motion) while the table moves; the drive must disable at once.
    (``hilservo estop`` is the same frame from the command line: tests/test_commands.py.)"""
    p = default_protocol()
    with _Rig(spec, out, [], mode) as rig:
        ctl = rig.controller(["--seconds", "10"])
        time.sleep(after_s)
        confirmed = send_estop(spec)
        stdout, _ = ctl.communicate(timeout=60)
    frames = bus_frames(out / "bus.log")
    t_cmd = _first(frames, p.control_command.frame_id, where=lambda m: p.control_command.decode(m.data)[0] == 4)
    t_emcy = _first(frames, p.emergency.frame_id, after=t_cmd or 0)
    truth = read_truth(out / "truth.csv")
    report = drive_report(rig.drive_stdout)
    applied_after: int | None = 0
    if t_cmd is not None:  # DAC commands the drive took after the e-stop: truth rows with a command on time
        fault_rows = [i for i, st in enumerate(truth.get("state", [])) if st == "FAULT"]
        applied_after = int(sum(truth["on_time"][fault_rows[0] + 1:])) if fault_rows else None
    states = list(truth.get("state", []))
    moving = False
    if "FAULT" in states:  # the table moved over the last 10 cycles before the e-stop
        i = states.index("FAULT")
        span = slice(max(0, i - 10), i + 1)
        moving = any(float(truth[k][span].max() - truth[k][span].min()) > 2e-6 for k in ("x_pos_m", "y_pos_m"))
    return {
        "moving": moving,
        "mode": mode.value,
        "estop_confirmed": confirmed,
        "fault_reason": (report.get("fault") or {}).get("reason"),
        "bus_reaction_ms": None if None in (t_cmd, t_emcy) else round((t_emcy - t_cmd) * 1e3, 3),
        "commands_applied_after": applied_after,
        "controller_exit_code": ctl.returncode,
        "controller_message": _headline(stdout),
        "foreign": _foreign(report),
    }


def _run_with_drive(spec: BusSpec, out: Path, controller_args: list[str],
                    mode: Pacing = Pacing.PACED) -> tuple[dict, dict, dict]:
    """Drive, recorder and ``hilservo run`` to the end; (controller summary, drive report, truth)."""
    with _Rig(spec, out, [], mode) as rig:
        rig.controller(controller_args, wait=False).communicate(timeout=120)
    s = json.loads((out / "controller" / "summary.json").read_text())
    return s, drive_report(rig.drive_stdout), read_truth(out / "truth.csv")


ANCHORS = 16  # how many of the latest matched rows ``controller_cycles`` measures the time from


def controller_cycles(signals, truth: dict, rows, modulo: int = 256, ahead: int | None = None,
                      period_s: float = PERIOD_S):
    """For each truth row (index in ``rows``), the row of the controller's log whose SYNC it is, -1 for none:
    the next logged cycle with that counter, at most ``ahead`` cycles on (half the counter's range: further
    is not a SYNC the drive would take as newer), or as far as the table's time says passed since one of
    the last ``ANCHORS`` rows matched (a long pause of strict real time: the drive takes such a SYNC by the
    wall clock), short of the counter's range. Several anchors, as a pause often ends with the SYNC that
    was due before it, sent late, and the jump right after it: the time since that row says nothing, the
    time since the one before it says all. Every cycle the controller logged sent its SYNC, with or
    without a command after it; a cycle the clock skipped is logged as missed and sent none."""
    import numpy as np

    from hilservo.loop.signal_log import INDEX

    ahead = modulo // 2 if ahead is None else ahead
    counters = signals[:, INDEX["cycle"]].astype(int) % modulo
    t = truth["t_s"]
    out = np.full(len(rows), -1)
    k = 0
    anchors: deque = deque(maxlen=ANCHORS)  # (log row, table time) of the latest rows matched
    for n, i in enumerate(rows):
        c = int(truth["sync_counter"][i])
        due = max((j + round((t[i] - tm) / period_s) + 8 for j, tm in anchors), default=0)  # the furthest
        end = min(max(k + ahead, due), k + modulo - 1, len(signals) - 1)
        j = next((j for j in range(k, end + 1) if counters[j] == c), None)
        if j is not None:
            out[n], k = j, j + 1
            anchors.append((j, t[i]))
    return out


def applied_commands_check(signals, truth: dict, hold_periods: int = 3, period_s: float = PERIOD_S,
                           modulo: int = 256, disowned: tuple[int, ...] | list[int] = (), cycles=None) -> dict:
    """Every command the drive applied (truth ``on_time``) is the one the controller computed for that very
    SYNC; every cycle without its command holds the previous output. The one exception is the hold's
    expiry: ``hold_periods`` periods after the period of the last applied command the output is zero
    (``coasts``), which a row shows once its cycle lasts past that instant. Nothing stale, nothing else.
    Each truth row is the SYNC of one of the controller's cycles (``controller_cycles``), so a run that
    lost many cycles in a row is matched as exactly as one that lost none.
    ``modulo``: the drive's SYNC counter's (256 in the DBC profile; CiA 402's drive counts 0-239).
    ``disowned``: the cycles (truth's ``cycle``) in which the drive, on a bus shared on purpose, took back
    the previous cycle's command as another master's (firmware-sim's ``disowned_cycles``): there the output
    is what held before that command, one of the controller's own, with the expiry it had then, and is
    counted as ``disowned``. ``cycles``: ``controller_cycles`` of these records, where the caller has them.
    An applied command in a cycle the controller left without a command (its own log says so) is another
    node's that no drive could tell apart, as nothing of the controller's contests it: ``in_missed_cycles``,
    which only a bus shared on purpose lets act (otherwise the stranger's frame faults the drive first); one
    in no cycle of the controller's is ``unmatched``."""
    import math

    import numpy as np

    from hilservo.loop.signal_log import INDEX

    enc_ok = signals[:, INDEX["enc_ok"]] == 1.0
    rows = np.flatnonzero(truth["state"] == "ENABLED")
    mine = controller_cycles(signals, truth, rows, modulo, period_s=period_s) if cycles is None else cycles
    u = np.column_stack([truth["x_u_v"], truth["y_u_v"]])
    t, rtt = truth["t_s"], truth["rtt_us"]
    life = (1 + hold_periods) * period_s
    mismatched, unmatched, changed_without_command, coasts, taken_back, in_missed = 0, 0, 0, 0, 0, 0
    disowned_rows = set(disowned)
    expires = math.inf  # when the output in effect runs out (the applied command's time + its life)
    earlier = [(u[rows[0]], expires)] if len(rows) else []  # the outputs in effect before each row, and expiry
    for n, i in enumerate(rows):
        close = t[rows[n + 1]] if n + 1 < len(rows) else math.inf  # the row shows u at its cycle's close
        if truth["on_time"][i] == 1:
            j = mine[n]
            if j < 0:
                unmatched += 1
                continue
            if not enc_ok[j]:
                in_missed += 1
                continue
            want = signals[j, [INDEX["u_x_v"], INDEX["u_y_v"]]]
            expires = t[i] + (0.0 if math.isnan(rtt[i]) else rtt[i] * 1e-6) + life
        else:
            want = u[i - 1] if n else u[i]
        earlier.append((u[i], expires))
        if np.max(np.abs(u[i] - want)) <= 1e-6:
            continue
        if disowned_rows and int(truth["cycle"][i]) in disowned_rows:
            back = next((e for e in reversed(earlier[-4:-1]) if np.max(np.abs(u[i] - e[0])) <= 1e-6), None)
            if back is not None:
                taken_back += 1
                expires = back[1]  # the output taken back runs out when it would have
                earlier[-1] = (u[i], expires)
                continue
        if close >= expires - 1e-9 and not np.any(u[i]):
            coasts += 1
            expires = math.inf
            earlier[-1] = (u[i], expires)
        elif truth["on_time"][i] == 1:
            mismatched += 1
        else:
            changed_without_command += 1
    return {"applied": int(np.sum(truth["on_time"][rows] == 1)), "not_the_controllers": mismatched,
            "unmatched": unmatched, "changed_without_command": changed_without_command, "coasts": coasts,
            "disowned": taken_back, "in_missed_cycles": in_missed}


def frame_faults(spec_factory, out: Path, inject: str, seconds: float = 3.0, mode: Pacing = Pacing.PACED,
                 clean: bool = True) -> dict:
    """A clean run (unless ``clean`` is false) and one with ``--inject`` on the controller's frames, side by
    side: what the drive did with the damaged stream and what it cost in tracking."""
    from hilservo.loop.signal_log import SignalLog

    result: dict = {"inject": inject, "mode": mode.value}
    for name, extra in (("clean", []), ("injected", ["--inject", inject]))[0 if clean else 1:]:
        s, report, truth = _run_with_drive(spec_factory(), out / name, ["--seconds", str(seconds), *extra], mode)
        check = applied_commands_check(SignalLog.load(out / name / "controller" / "signals.npy"), truth)
        result[name] = {
            "completed": s["completed"], "stop_reason": s["stop_reason"],
            "e_max_um": [s["axes"][a]["e_max_um"] for a in "xy"], "l2_e_um": [s["axes"][a]["l2_e_um"] for a in "xy"],
            "c_u": [s["axes"][a]["c_u"] for a in "xy"],
            "cycles": s["timing"]["cycles"], "deadline_misses": s["timing"]["deadline_misses"],
            "drive": report.get("drive", {}), "injected": s.get("injected"), "commands": check,
            **_pauses(s["timing"], "controller"), **_pauses(report.get("pauses", {}), "drive"),
        }
    return result
