"""``hilservo console``: the operator's page in the browser (the paper's PC), served by a process of its own."""

from __future__ import annotations

import os
import secrets
import signal
import threading
from pathlib import Path

from hilservo.shared.options import UsageError, add_bus_arguments, add_profile_arguments, bus_spec, profile_of

NICE = 10



def cmd_console(args) -> int:
    from hilservo.console.control import Launcher
    from hilservo.console.monitor import BusMonitor
    from hilservo.console.server import Console, make_server
    from hilservo.shared.transport import BusError

    if not 0 <= args.http_port <= 65535:
        raise UsageError(f"--http-port {args.http_port}: must be in [0, 65535]")
    spec, profile = bus_spec(args), profile_of(args)
    root = Path(args.runs)
    if root.exists() and not root.is_dir():
        raise UsageError(f"--runs {args.runs}: not a folder")
    if not 0 <= args.nice <= 19:
        raise UsageError(f"--nice {args.nice}: must be in [0, 19]")
    token = secrets.token_urlsafe(24)
    try:
        monitor = BusMonitor(spec, profile, args.bitrate)
    except BusError as exc:
        raise UsageError(f"the console listens on the bus: {exc}") from None
    # after the monitor's thread started: Linux's nice is a thread's own, and this thread's value passes to
    # the threads it starts later (the page's), not to the listener, which must keep up with every frame
    try:
        os.nice(args.nice)
    except OSError:
        pass
    follow = monitor.set_profile
    console = Console(root, monitor, Launcher(root, spec, profile, on_profile=follow), token)
    try:
        server = make_server(console, args.listen, args.http_port)
    except OSError as exc:
        monitor.close()
        raise UsageError(f"cannot listen on {args.listen}:{args.http_port}: {exc.strerror or exc}") from None

    def shut(*_) -> None:
        server.closing = True
        threading.Thread(target=server.shutdown, daemon=True).start()

    signal.signal(signal.SIGTERM, shut)
    signal.signal(signal.SIGINT, shut)
    host = f"[{args.listen}]" if ":" in args.listen else args.listen
    shown = "127.0.0.1" if args.listen in ("0.0.0.0", "::") else host
    print(f"console: http://{shown}:{server.server_address[1]}/?token={token}", flush=True)
    if args.listen not in ("127.0.0.1", "::1", "localhost"):
        print(f"console: listening on {args.listen}: anyone who can reach it and has the token drives the machine",
              flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.server_close()
        console.launcher.close()
        monitor.close()
    return 0


def register(sub) -> None:
    p = sub.add_parser("console", help="the live operator console in the browser: plots, start/stop, e-stop, runs")
    add_bus_arguments(p)
    add_profile_arguments(p)
    p.add_argument("--http-port", type=int, default=8050, help="the page's port (default 8050; 0: any free one)")
    p.add_argument("--listen", default="127.0.0.1",
                   help="the address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--runs", default="runs",
                   help="the runs folder it watches and starts runs in (default runs/ under the working directory)")
    p.add_argument("--nice", type=int, default=NICE,
                   help=f"the nice value of the console's page (default {NICE}; its bus listener keeps the nice it "
                        "was started with): the loop and the drive run SCHED_FIFO above it either way; higher "
                        "yields more to the recorder and other programs")
    p.set_defaults(func=cmd_console)
