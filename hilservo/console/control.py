"""What the console does to the rig: start a demo, an experiment, or the controller alone against the drive
already on the bus (``hilservo run``: real drives, or a firmware-sim started by hand) as a process of its
own, stop it the way
Ctrl-C does (a controlled stop: ``hilservo.loop.cycle.CtrlC``), and e-stop or reset the drive on the bus
whoever started the run (``Profile.state_command``, as ``hilservo estop`` does from a terminal).

The console is never in the cycle: a run it starts is ``hilservo demo`` or ``hilservo experiment`` with
``--out runs/NAME``, and ``console.json`` in that folder records who asked for what: the request with the
gains checked against the tuning limits, the command line, and every stop and e-stop with its time.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from hilservo.console import tuning
from hilservo.console.tuning import TuningError
from hilservo.shared.pacing import Pacing
from hilservo.shared.profiles import DBC, Profile
from hilservo.shared.transport import BusSpec, open_bus

KINDS = ("demo", "experiment", "run")


class Busy(Exception):
    """The rig is already running a run; the message says which."""


@dataclass(frozen=True)
class RunRequest:
    """``POST /api/runs``, checked: ``kind`` demo, experiment (a paper ``set``) or run (the controller
    alone), a law, its gains, the profile and the clock."""

    kind: str
    controller: str
    params: dict
    clock: Pacing
    profile: Profile
    set: int | None = None
    nodes: tuple[int, ...] = ()
    seconds: float | None = None  # demo, run: the circle repeated this long (default one circle, 1.5 s)

    @staticmethod
    def parse(body: object) -> RunRequest:
        if not isinstance(body, dict):
            raise TuningError("the request must be a JSON object")
        unknown = set(body) - {"kind", "controller", "params", "mode", "clock", "profile", "set", "nodes", "seconds"}
        if unknown:
            raise TuningError(f"unknown field {sorted(unknown)[0]!r}")
        kind = body.get("kind", "demo")
        if kind not in KINDS:
            raise TuningError(f"kind {kind!r}: one of {', '.join(KINDS)}")
        controller = body.get("controller", "pd")
        params = tuning.checked_params(controller, body.get("params"))
        named = "clock" if "clock" in body else "mode"  # the clock's name on both command lines, and as before
        clock = _parsed(named, Pacing.parse, body.get(named, tuning.DEFAULT_CLOCK.value))
        set_number = body.get("set")
        if kind == "experiment":
            if isinstance(set_number, bool) or set_number not in tuning.SETS:
                raise TuningError(f"set {set_number!r}: an experiment needs the paper's set, 1-8")
        elif set_number is not None:
            raise TuningError("set: only for an experiment")
        nodes = body.get("nodes") or ()
        if nodes and (not isinstance(nodes, list) or len(nodes) != 2
                      or not all(isinstance(n, int) and 1 <= n <= 127 for n in nodes) or nodes[0] == nodes[1]):
            raise TuningError("nodes: two distinct CANopen node IDs in [1, 127]")
        profile = _parsed("profile", lambda name: Profile.parse(name, nodes=tuple(nodes)),
                          body.get("profile", DBC.name))
        if controller == "csp" and not nodes:
            raise TuningError("controller csp: needs profile cia402 with one node per axis (nodes)")
        seconds = body.get("seconds")
        if seconds is not None:
            if kind == "experiment" or isinstance(seconds, bool) or not isinstance(seconds, int | float) \
                    or not 0.1 <= seconds <= 3600:
                raise TuningError(f"seconds {seconds!r}: a demo's or a run's length, 0.1-3600 s")
            seconds = float(seconds)
        return RunRequest(kind, controller, params, clock, profile, set_number, tuple(nodes), seconds)

    def argv(self, spec: BusSpec, out: Path) -> list[str]:
        args = [sys.executable, "-m", "hilservo", self.kind]
        if self.kind == "experiment":
            args += ["--set", str(self.set)]
        args += ["--controller", self.controller, "--clock", self.clock.value, "--out", str(out)]
        if self.seconds is not None:
            args += ["--seconds", repr(self.seconds)]
        for key, value in self.params.items():
            args += ["--param", f"{key}={value!r}"]
        args += self.profile.drive_args() + spec.cli_args()
        return args


def _parsed(field: str, parse, value: object):
    """``parse(value)`` where ``value`` is a name it knows; else TuningError naming the field and the choices."""
    if not isinstance(value, str):
        raise TuningError(f"{field} {value!r}: must be a name")
    try:
        return parse(value)
    except ValueError as exc:
        raise TuningError(f"{field}: {exc}") from None


def new_run_name(root: Path) -> str:
    base = _dt.datetime.now().strftime("%Y%m%d-%H%M%S") + "-console"
    name, i = base, 1
    while (root / name).exists():
        i += 1
        name = f"{base}-{i}"
    return name


class Launcher:
    """One run at a time from the console, and the state commands for whichever run is on the bus."""

    def __init__(self, root: Path, spec: BusSpec, profile: Profile, on_profile=None):
        self.root, self.spec, self.profile = root, spec, profile
        self.on_profile = on_profile  # told the profile of each run this console starts (the bus monitor)
        self.proc: subprocess.Popen | None = None
        self.run_dir: Path | None = None
        self._lock = threading.Lock()

    def active(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, req: RunRequest, busy_with: str | None = None) -> str:
        with self._lock:
            if self.active():
                raise Busy(f"run {self.run_dir.name if self.run_dir else '?'} is still running: stop it first")
            if busy_with is not None:
                raise Busy(f"run {busy_with} (started elsewhere) is on the bus: wait for it, or e-stop it")
            self.root.mkdir(parents=True, exist_ok=True)
            name = new_run_name(self.root)
            out = self.root / name
            out.mkdir()
            argv = req.argv(self.spec, out)
            self._record(out, {"started_by": "hilservo console", "started_at": _now(), "request": {
                "kind": req.kind, "controller": req.controller, "params": req.params, "clock": req.clock.value,
                "profile": req.profile.name, "set": req.set, "nodes": list(req.nodes), "seconds": req.seconds},
                "tuning_limits": {k: [v.low, v.high] for k, v in tuning.LAWS[req.controller].items()},
                "argv": argv[1:], "events": []})
            log = open(out / "console-run.log", "wb")
            env = {**os.environ, "PYTHONUNBUFFERED": "1"}
            self.proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env=env, cwd=os.getcwd())
            log.close()
            self.run_dir, self.profile = out, req.profile
            if self.on_profile is not None:
                self.on_profile(self.profile)
            return name

    def outcome(self) -> dict | None:
        """The run this console started last: its name, and once it ended its exit code and last line
        (a run that could not start says why there: its folder has no signals.npy for the list)."""
        if self.proc is None or self.run_dir is None:
            return None
        code = self.proc.poll()
        out: dict = {"run": self.run_dir.name, "exit_code": code}
        if code is not None:
            try:
                lines = (self.run_dir / "console-run.log").read_text(errors="replace").strip().splitlines()
            except OSError:
                lines = []
            out["last_line"] = lines[-1][-300:] if lines else ""
        return out

    def stop(self) -> str:
        """The controlled stop of the run this console started (SIGINT, as Ctrl-C in its terminal)."""
        with self._lock:
            if not self.active() or self.proc is None or self.run_dir is None:
                raise Busy("no run started from this console is running (a run started elsewhere stops where it "
                           "was started, or by e-stop)")
            self.proc.send_signal(signal.SIGINT)
            self._event("stop", "controlled stop requested (SIGINT)")
            return self.run_dir.name

    def state_command(self, which: str, current_run: Path | None) -> dict:
        """``estop`` or ``reset`` on the bus, in the current run's profile; True once the drive confirmed."""
        t0 = time.monotonic()
        bus = open_bus(self.spec)
        try:
            confirmed = bool(self.profile.state_command(bus, which))
        finally:
            bus.shutdown()
        ms = round((time.monotonic() - t0) * 1e3, 1)
        if current_run is not None:
            self._event(which, f"{'confirmed' if confirmed else 'not confirmed'} by the drive in {ms} ms",
                        current_run)
        return {"command": which, "confirmed": confirmed, "ms": ms,
                "run": current_run.name if current_run is not None else None}

    def note(self, run: Path, kind: str, text: str) -> None:
        """An event of the run in ``run`` into its console.json (a live gain change, say)."""
        self._event(kind, text, run)

    def _event(self, kind: str, text: str, run: Path | None = None) -> None:
        run = run or self.run_dir
        if run is None:
            return
        path = run / "console.json"
        record: dict = {"started_by": "elsewhere"}
        try:
            read = json.loads(path.read_text()) if path.exists() else record
            record = read if isinstance(read, dict) else record
        except (OSError, ValueError):
            pass
        events = record.get("events")
        record["events"] = [*(events if isinstance(events, list) else []),
                            {"at": _now(), "event": kind, "what": text}]
        self._record(run, record)

    @staticmethod
    def _record(run: Path, record: dict) -> None:
        tmp = run / "console.json.tmp"
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        tmp.replace(run / "console.json")

    def close(self) -> None:
        """A run the console started outlives it only if it is told to stop and does not."""
        if self.active() and self.proc is not None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.terminate()


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")
