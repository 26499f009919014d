"""The console's HTTP server: the page, its static files, the JSON API and a Server-Sent Events stream.

Python's own ``http.server`` (one thread per request; the stream holds one per open page) behind these rules:

- it listens on 127.0.0.1 unless told otherwise;
- every ``/api/`` request and every run file needs the token (``Authorization: Bearer TOKEN``, or
  ``?token=TOKEN`` where a browser cannot set a header: the page's URL, ``EventSource``, ``<img>``);
- the ``Host`` header must name this server (a DNS-rebinding page has some other name), a POST with an
  ``Origin`` must come from this server's origin, and its body must be JSON (a cross-site form cannot send
  that without asking first, and the server never says yes);
- files are served from the package's ``static/`` and from the runs folder only, after resolving links;
- a bad request is a 4xx with a one-line JSON ``error``; a fault in a handler is a 500, never the end of the
  server.
"""

from __future__ import annotations

import hmac
import json
import math
import mimetypes
import socket
import threading
import time
import traceback
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

from hilservo.console.control import Busy, Launcher, RunRequest
from hilservo.console.live import DEFAULT_EVERY, RateMeter, RunFolder, RunsWatcher, headline, run_entry
from hilservo.console.monitor import BusMonitor
from hilservo.console.tuning import CHOICES, TuningError, checked_params, table
from hilservo.loop import live_tuning
from hilservo.shared.pacing import PERIOD_S

STATIC = Path(str(resources.files("hilservo.console").joinpath("static")))
STREAM_HZ = 20.0
WINDOW_ROWS = round(10 / PERIOD_S)  # the page plots the last 10 s
# the plotted columns (live.PLOT_COLUMNS) as sent: t in s, errors in um, commands in V, positions in mm
PLOT_UNITS = ((1.0, 4), (1e6, 3), (1e6, 3), (1.0, 4), (1.0, 4), (1e3, 5), (1e3, 5))
MAX_BODY = 64 << 10
RUN_FILES = {".png": "image/png", ".json": "application/json", ".csv": "text/csv", ".log": "text/plain",
             ".toml": "text/plain"}


def next_event_at(last_s: float, now_s: float, period_s: float) -> float:
    """When the stream's next event is due: a fixed rate, and after a stall half a period from now, not a
    burst that catches up the events missed."""
    return max(last_s + period_s, now_s + 0.5 * period_s)


class HttpError(Exception):
    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


class Console:
    """The console's state: the runs folder, the bus monitor and the launcher; ``live()`` what the page shows."""

    def __init__(self, root: Path, monitor: BusMonitor | None, launcher: Launcher, token: str):
        self.watcher, self.monitor, self.launcher, self.token = RunsWatcher(root), monitor, launcher, token
        self.root = root
        self.rate = RateMeter()
        self._lock = threading.Lock()

    def current(self) -> RunFolder | None:
        if self.launcher.active() and self.launcher.run_dir is not None:
            run = self.watcher.get(self.launcher.run_dir.name)
            if run is not None:
                return run
        return self.watcher.current()

    def is_running(self, run: RunFolder) -> bool:
        return run.running() or (self.launcher.active() and self.launcher.run_dir == run.path)

    def live(self) -> dict:
        with self._lock:
            run = self.current()
            out: dict = {"cycle": None, "t_s": None, "e_x_um": None, "e_y_um": None, "u_x_v": None, "u_y_v": None,
                         "run": None, "run_status": "none", "late_syncs": None, "late_max_ms": None,
                         "host_pauses": None, "deadline_misses": None, "realtime_factor": None,
                         "started_here": False}
            if run is not None:
                rows = run.rows()
                run.count_pauses(rows)
                running = self.is_running(run)
                out.update(run=run.name, run_status="running" if running else "finished", rows=rows,
                           late_syncs=run.pauses, late_max_ms=round(run.late_max_ms, 3),
                           started_here=self.launcher.run_dir == run.path)
                tuning = live_tuning.in_effect(run.path) if running else None
                out["live_tuning"] = tuning if tuning is not None and tuning["cycling"] else None
                if rows:
                    r = run.row(rows - 1)
                    out.update(cycle=int(r["cycle"]), t_s=r["t_s"], e_x_um=_num(r["e_x_m"] * 1e6),
                               e_y_um=_num(r["e_y_m"] * 1e6), u_x_v=_num(r["u_x_v"]), u_y_v=_num(r["u_y_v"]))
                    factor = self.rate.update(run.name, r["t_s"], time.monotonic()) if running else None
                    out["realtime_factor"] = factor
            out["last_start"] = self.launcher.outcome()
            bus = self.monitor.snapshot() if self.monitor is not None else {"state": "NO BUS"}
            out["state"], out["bus"] = bus["state"], bus
            out["deadline_misses"] = bus.get("deadline_misses")
            if run is not None and out["run_status"] == "finished":  # the run's own figures, once it wrote them
                timing = (run.summary() or {}).get("timing", {})
                for key in ("host_pauses", "deadline_misses", "realtime_factor"):
                    out[key] = timing.get(key, out[key])
            return _finite(out)

    def tune(self, body: object) -> dict:
        """ARC's K / J and Gamma / J in the run in progress, from the next cycle (``hilservo.loop.live_tuning``)."""
        if not isinstance(body, dict) or set(body) - {"k_per_j", "gamma_per_j"} or not body:
            raise HttpError(HTTPStatus.BAD_REQUEST, "tune takes k_per_j and/or gamma_per_j")
        run = self.current()
        if run is None or not self.is_running(run):
            raise HttpError(HTTPStatus.CONFLICT, "no run in progress")
        now = live_tuning.in_effect(run.path)
        if now is None:
            raise HttpError(HTTPStatus.CONFLICT, f"run {run.name} takes no live changes (only ARC's K and Gamma can "
                                                 "change during a run)")
        if not now["cycling"]:
            raise HttpError(HTTPStatus.CONFLICT, f"run {run.name} is not cycling (its drive is being enabled, or "
                                                 "its path has ended): no cycle would take the change")
        values = {"k_per_j": now["k_per_j"], "gamma_per_j": now["gamma_per_j"]}
        try:
            values.update(checked_params("arc", body))
        except TuningError as exc:
            raise HttpError(HTTPStatus.BAD_REQUEST, str(exc)) from None
        try:
            answer = live_tuning.request(run.path, values["k_per_j"], values["gamma_per_j"])
        except live_tuning.TuningUnavailable as exc:
            raise HttpError(HTTPStatus.CONFLICT, str(exc)) from None
        self.launcher.note(run.path, "tune", f"K/J {values['k_per_j']:g}, Gamma/J {values['gamma_per_j']:g}: "
                                             f"{answer['status']} at cycle {answer['cycle']}")
        return {"run": run.name, **answer}

    def runs(self) -> list[dict]:
        return [run_entry(r) for r in reversed(self.watcher.folders())]

    def run_detail(self, name: str) -> dict:
        run = self._run(name)
        s = run.summary()
        entry = run_entry(run)
        try:
            entry["console"] = json.loads((run.path / "console.json").read_text())
        except (OSError, ValueError):
            entry["console"] = None
        entry["summary"] = s
        return entry

    def compare(self, a: str, b: str) -> dict:
        out = {}
        for name in (a, b):
            s = self._run(name).summary()
            if s is None:
                raise HttpError(HTTPStatus.CONFLICT, f"run {name} has no summary yet")
            out[name] = headline(s)
        return {"runs": [a, b], "headline": out}

    def _run(self, name: str) -> RunFolder:
        run = self.watcher.get(name)
        if run is None:
            raise HttpError(HTTPStatus.NOT_FOUND, f"no run {name!r} under {self.root}")
        return run


def _num(v: float) -> float | None:
    return None if not math.isfinite(v) else round(v, 4)


def _rounded(v: float, digits: int) -> float | None:
    return round(v, digits) if math.isfinite(v) else None


def _finite(obj):
    """JSON has no NaN: a value not (yet) known is null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


class Handler(BaseHTTPRequestHandler):
    server_version = "hilservo-console"
    console: Console  # set on the class made by ``make_server``
    allowed_hosts: frozenset[str]
    any_host: bool = False
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args) -> None:  # quiet: the console prints one line at start
        pass

    # -- the rules -------------------------------------------------------------------------------------
    def _split(self) -> tuple[str, dict[str, list[str]]]:
        parts = urlsplit(self.path)
        return unquote(parts.path), parse_qs(parts.query)

    def _check_host(self) -> None:
        host = (self.headers.get("Host") or "").lower()
        if host not in self.allowed_hosts and not self.any_host:
            raise HttpError(HTTPStatus.FORBIDDEN, f"Host {host!r} is not this console (open the URL it printed)")

    def _check_token(self, query: dict[str, list[str]]) -> None:
        auth = self.headers.get("Authorization") or ""
        given = auth[7:].strip() if auth.lower().startswith("bearer ") else (query.get("token") or [""])[0]
        if not given:
            raise HttpError(HTTPStatus.UNAUTHORIZED, "the token is missing: open the URL that hilservo console "
                                                     "printed (/?token=...), or send Authorization: Bearer TOKEN")
        if not hmac.compare_digest(given.encode(), self.console.token.encode()):
            raise HttpError(HTTPStatus.FORBIDDEN, "wrong token")

    def _body(self) -> object:
        origin = self.headers.get("Origin")
        if origin is not None and origin.lower().split("://", 1)[-1] != (self.headers.get("Host") or "").lower():
            raise HttpError(HTTPStatus.FORBIDDEN, f"Origin {origin!r} is not this console")
        length = self.headers.get("Content-Length")
        if length is None:
            return None
        try:
            n = int(length)
        except ValueError:
            raise HttpError(HTTPStatus.BAD_REQUEST, "Content-Length is not a number") from None
        if n < 0 or n > MAX_BODY:
            raise HttpError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"a body of at most {MAX_BODY} bytes")
        raw = self.rfile.read(n) if n else b""
        if not raw:
            return None
        if (self.headers.get("Content-Type") or "").split(";")[0].strip().lower() != "application/json":
            raise HttpError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "the body must be application/json")
        try:
            return json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            raise HttpError(HTTPStatus.BAD_REQUEST, "the body is not JSON") from None

    # -- replies ---------------------------------------------------------------------------------------
    def _headers(self, status: int, ctype: str, length: int | None, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Content-Security-Policy",
                         "default-src 'self'; img-src 'self' data:; style-src 'self'; frame-ancestors 'none'")
        self.end_headers()

    def _json(self, obj: object, status: int = 200) -> None:
        body = json.dumps(obj, allow_nan=False, default=_jsonable).encode()
        self._headers(status, "application/json", len(body))
        self.wfile.write(body)

    def _file(self, path: Path, ctype: str, cache: bool = False) -> None:
        data = path.read_bytes()
        self._headers(200, ctype, len(data), cache)
        self.wfile.write(data)

    def _error(self, status: HTTPStatus, message: str) -> None:
        self._json({"error": message, "status": int(status)}, int(status))

    def _guarded(self, method) -> None:
        try:
            self._check_host()
            method()
        except HttpError as exc:
            self._error(exc.status, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as exc:  # the server stays up; the reply says what failed, in one line
            traceback.print_exc()
            try:
                self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"{type(exc).__name__}: {exc}")
            except OSError:
                pass

    # -- routes ----------------------------------------------------------------------------------------
    def do_GET(self) -> None:
        self._guarded(self._get)

    def do_POST(self) -> None:
        self._guarded(self._post)

    def do_HEAD(self) -> None:  # no body may follow: the status alone
        self.send_response(HTTPStatus.METHOD_NOT_ALLOWED)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _not_allowed(self) -> None:
        self._guarded(lambda: self._error(HTTPStatus.METHOD_NOT_ALLOWED, f"{self.command} is not served"))

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed

    def _get(self) -> None:
        path, query = self._split()
        if path.startswith("/static/"):
            return self._static(path[len("/static/"):])
        if path == "/favicon.ico":
            raise HttpError(HTTPStatus.NOT_FOUND, "no icon")
        self._check_token(query)
        c = self.console
        if path in ("/", "/index.html"):
            return self._file(STATIC / "index.html", "text/html; charset=utf-8")
        if path == "/api/live":
            return self._json(c.live())
        if path == "/api/stream":
            return self._stream(query)
        if path == "/api/runs":
            return self._json(c.runs())
        if path == "/api/laws":
            return self._json(table())
        if path == "/api/choices":
            return self._json(CHOICES)
        if path == "/api/compare":
            a, b = (query.get("a") or [""])[0], (query.get("b") or [""])[0]
            if not a or not b:
                raise HttpError(HTTPStatus.BAD_REQUEST, "compare needs ?a=RUN&b=RUN")
            return self._json(c.compare(a, b))
        if path.startswith("/api/runs/"):
            return self._json(c.run_detail(path[len("/api/runs/"):]))
        if path.startswith("/runs/"):
            return self._run_file(path[len("/runs/"):])
        raise HttpError(HTTPStatus.NOT_FOUND, f"no {path}")

    def _post(self) -> None:
        path, query = self._split()
        self._check_token(query)
        body = self._body()
        c = self.console
        if path == "/api/estop":
            return self._json(c.launcher.state_command("estop", _path_of(c.current())))
        if path == "/api/reset":
            return self._json(c.launcher.state_command("reset", _path_of(c.current())))
        if path == "/api/tune":
            return self._json(c.tune(body))
        if path == "/api/stop":
            try:
                return self._json({"stopping": c.launcher.stop()})
            except Busy as exc:
                raise HttpError(HTTPStatus.CONFLICT, str(exc)) from None
        if path == "/api/runs":
            try:
                req = RunRequest.parse(body if body is not None else {})
                current = c.watcher.current()
                elsewhere = current.name if current is not None and current.running() else None
                name = c.launcher.start(req, busy_with=elsewhere)
            except TuningError as exc:
                raise HttpError(HTTPStatus.BAD_REQUEST, str(exc)) from None
            except Busy as exc:
                raise HttpError(HTTPStatus.CONFLICT, str(exc)) from None
            return self._json({"run": name}, 201)
        raise HttpError(HTTPStatus.NOT_FOUND, f"no {path}")

    def _static(self, rel: str) -> None:
        target = (STATIC / rel).resolve()
        if not target.is_relative_to(STATIC.resolve()) or not target.is_file():
            raise HttpError(HTTPStatus.NOT_FOUND, f"no static file {rel!r}")
        ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        self._file(target, ctype + ("; charset=utf-8" if ctype.startswith(("text/", "application/javascript"))
                                    else ""), cache=True)

    def _run_file(self, rel: str) -> None:
        root = self.console.root.resolve()
        target = (root / rel).resolve()
        if not target.is_relative_to(root) or not target.is_file():
            raise HttpError(HTTPStatus.NOT_FOUND, f"no run file {rel!r}")
        ctype = RUN_FILES.get(target.suffix.lower())
        if ctype is None:
            raise HttpError(HTTPStatus.NOT_FOUND, f"{target.suffix or 'that'} files are not served")
        self._file(target, ctype)

    def _stream(self, query: dict[str, list[str]]) -> None:
        """Server-Sent Events at ``STREAM_HZ``: the live values, and the plotted columns of the rows written
        since the last event (every ``DEFAULT_EVERY``-th cycle)."""
        try:
            hz = min(50.0, max(1.0, float((query.get("hz") or [str(STREAM_HZ)])[0])))
        except ValueError:
            raise HttpError(HTTPStatus.BAD_REQUEST, "hz: a number") from None
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.close_connection = True
        run_name: str | None = None
        sent, tick = 0, time.monotonic()
        while not getattr(self.server, "closing", False):
            live = self.console.live()
            points = None
            if live["run"] is not None:
                if live["run"] != run_name or live["rows"] < sent:  # another run, or this one's log anew
                    run_name, sent = live["run"], max(0, live["rows"] - WINDOW_ROWS)
                    live["new_run"] = True
                run = self.console.watcher.get(live["run"])
                if run is not None and live["rows"] > sent:
                    start = sent + (-sent) % DEFAULT_EVERY
                    rows = run.since(start, live["rows"], DEFAULT_EVERY)
                    sent = live["rows"]
                    points = [[_rounded(float(v) * scale, digits) for v in col]
                              for col, (scale, digits) in zip(rows.T, PLOT_UNITS)]
            live["points"] = points
            self.wfile.write(b"data: " + json.dumps(live, allow_nan=False, default=_jsonable).encode() + b"\n\n")
            self.wfile.flush()
            tick = next_event_at(tick, time.monotonic(), 1.0 / hz)
            time.sleep(max(0.0, tick - time.monotonic()))


def _path_of(run: RunFolder | None) -> Path | None:
    return None if run is None else run.path


def _jsonable(v):
    if hasattr(v, "item"):  # a NumPy scalar
        return _finite(v.item())
    raise TypeError(f"{type(v).__name__} is not JSON")


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    closing = False


class _Server6(_Server):
    address_family = socket.AF_INET6


ANY = ("0.0.0.0", "::")


def make_server(console: Console, listen: str, port: int) -> _Server:
    """A server on ``listen:port`` (port 0: one the kernel picks). The Host header must be ``listen``,
    127.0.0.1 or localhost with the bound port; listening on any address (0.0.0.0, ::) leaves only the
    token, since a client may then name the machine in any way."""
    server = (_Server6 if ":" in listen else _Server)((listen, port), Handler)
    bound = server.server_address[1]
    shown = f"[{listen}]" if ":" in listen else listen
    names = {shown, "127.0.0.1", "localhost", "[::1]"}
    hosts = frozenset(f"{n}:{bound}" for n in names)
    handler = type("ConsoleHandler", (Handler,), {"console": console, "allowed_hosts": hosts,
                                                   "any_host": listen in ANY})
    server.RequestHandlerClass = handler
    return server
