"""A console process and a real browser on it, for the tests and the benchmark.

``ConsoleProcess`` runs ``hilservo console --http-port 0`` as a child and reads the one line it prints
(``console: http://127.0.0.1:PORT/?token=TOKEN``). ``chromium`` is Debian's headless Chromium driven by
selenium through Debian's chromedriver, with the flags that keep it off the network (the machine's network
is closed: without them it tries Google's hosts at every start).
"""

from __future__ import annotations

import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hilservo.shared.transport import BusSpec

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
URL_LINE = re.compile(r"^console: (http://127\.0\.0\.1:(\d+)/\?token=([A-Za-z0-9_-]{20,}))$")
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--disable-extensions", "--metrics-recording-only")


class BrowserMissing(RuntimeError):
    """Chromium, chromedriver or selenium is not installed; the message says what to install."""


def browser_available() -> str | None:
    """None if the browser can run here, else what is missing."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip install selenium)")
    return ", ".join(missing) or None


def chromium(width: int = 1400, height: int = 1000):
    """A selenium WebDriver on headless Chromium with an empty profile of its own."""
    why = browser_available()
    if why:
        raise BrowserMissing(f"no browser: missing {why} (Debian: apt-get install chromium chromium-driver)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--window-size={width},{height}")
    opts.add_argument(f"--user-data-dir={tempfile.mkdtemp(prefix='hilservo-chromium-')}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


class ConsoleProcess:
    """``hilservo console`` as a child in ``cwd``, watching ``runs``; ``url``, ``base``, ``token``."""

    def __init__(self, spec: BusSpec, runs: Path, cwd: Path | None = None, extra: list[str] | None = None,
                 timeout_s: float = 60.0):
        args = [sys.executable, "-m", "hilservo", "console", "--http-port", "0", "--runs", str(runs),
                *spec.cli_args(), *(extra or [])]
        self.log = open(Path(tempfile.mkstemp(prefix="hilservo-console-", suffix=".err")[1]), "w+")
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self.log, text=True, cwd=cwd,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.line = self._first_line(timeout_s)
        m = URL_LINE.match(self.line)
        if m is None:
            self.stop()
            raise RuntimeError(f"the console printed {self.line!r}, not its URL line")
        self.url, self.port, self.token = m.group(1), int(m.group(2)), m.group(3)
        self.base = f"http://127.0.0.1:{self.port}"

    def _first_line(self, timeout_s: float) -> str:
        assert self.proc.stdout is not None
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if ready:
                return self.proc.stdout.readline().rstrip("\n")
            if self.proc.poll() is not None:
                break
        self.log.seek(0)
        raise RuntimeError(f"the console did not print its URL: {self.log.read().strip()[-500:]}")

    def cpu_s(self) -> float:
        """User and system CPU seconds the console process has used."""
        return process_cpu_s(self.proc.pid)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


def process_cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tree_cpu_s(pid: int) -> float:
    """CPU seconds of ``pid`` and every process below it (a browser's renderer, GPU and utility processes)."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += process_cpu_s(p)
        todo += parents.get(p, [])
    return total
