"""hilservo console: the rules of its server in-process (token, Host, Origin, bodies, files, bad requests),
the run folder read while it is written, the tuning limits; and the page in a real browser (Debian's
headless Chromium driven by selenium) against firmware-sim: live plots and values during a paced demo,
the e-stop button faulting the drive, the token required, runs compared. The browser test writes the
README's screenshots where HILSERVO_SCREENSHOTS names a folder."""

import http.client
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilservo.analysis.summary import read_truth
from hilservo.console import tuning
from hilservo.console.control import Launcher, RunRequest
from hilservo.console.live import RunFolder
from hilservo.console.server import Console, make_server
from hilservo.console.tuning import TuningError
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.processes import start_drive
from hilservo.shared.pacing import Pacing
from hilservo.shared.profiles import DBC, Profile
from hilservo.shared.protocol import default_protocol
from hilservo.verify.browser import ConsoleProcess, browser_available, chromium

TOKEN = "t0ken-for-the-tests-0123456789"


class RecordingLauncher(Launcher):
    """The launcher with its bus commands recorded instead of sent."""

    def __init__(self, root, spec):
        super().__init__(root, spec, DBC)
        self.sent: list[str] = []

    def state_command(self, which, current_run):
        self.sent.append(which)
        return {"command": which, "confirmed": False, "ms": 0.0, "run": None}

    def start(self, req, busy_with=None):  # checked as the real one checks, started nowhere
        self.sent.append(f"start {req.kind}")
        return "not-started"


@pytest.fixture
def server(tmp_path, local_bus):
    root = tmp_path / "runs"
    root.mkdir()
    launcher = RecordingLauncher(root, local_bus)
    console = Console(root, None, launcher, TOKEN)
    srv = make_server(console, "127.0.0.1", 0)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield srv, root, launcher
    srv.closing = True
    srv.shutdown()
    srv.server_close()


def request(srv, method, path, body=None, headers=None, token=TOKEN, host=None):
    port = srv.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    h = {"Host": host or f"127.0.0.1:{port}"}
    if token is not None:
        h["Authorization"] = f"Bearer {token}"
    if isinstance(body, dict | list):
        body = json.dumps(body).encode()
        h["Content-Type"] = "application/json"
    h.update(headers or {})
    conn.request(method, path, body=body, headers=h)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    return r.status, data, dict(r.getheaders())


def write_run(root: Path, name: str, rows: int, total: int = 5000, summary: dict | None = None) -> SignalLog:
    """A run folder as the controller leaves it while ``rows`` of ``total`` cycles are done."""
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    log = SignalLog(total, d / "signals.npy")
    for k in range(rows):
        r = log.data[k]  # a copy of the unwritten row: written back whole, as the loop writes a row
        r[INDEX["cycle"]], r[INDEX["t_s"]] = k, k * 4e-4
        r[INDEX["e_x_m"]], r[INDEX["e_y_m"]] = 3e-6 * np.sin(k / 50), -2e-6
        r[INDEX["u_x_v"]], r[INDEX["u_y_v"]] = 0.5, -0.25
        r[INDEX["yd_x_m"]], r[INDEX["yd_y_m"]] = 0.025 * np.cos(k / 1000), 0.025 * np.sin(k / 1000)
        r[INDEX["period_error_us"]] = 2500.0 if k == 7 else 3.0
        log.data[k] = r
    log.rows_written = rows
    log.flush()
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    return log


# -- the server's rules ----------------------------------------------------------------------------------

@pytest.mark.parametrize("method,path", [("GET", "/"), ("GET", "/api/live"), ("GET", "/api/runs"),
                                         ("GET", "/api/stream"), ("GET", "/runs/a/summary.json"),
                                         ("POST", "/api/estop"), ("POST", "/api/reset"), ("POST", "/api/stop"),
                                         ("POST", "/api/runs"), ("POST", "/api/tune")])
def test_every_request_needs_the_token(server, method, path):
    srv, _, launcher = server
    status, body, _ = request(srv, method, path, token=None)
    assert status == 401 and "token" in json.loads(body)["error"]
    status, body, _ = request(srv, method, path, token="not-the-token")
    assert status == 403 and json.loads(body)["error"] == "wrong token"
    status, _, _ = request(srv, method, path + "?token=not-the-token", token=None)
    assert status == 403
    assert launcher.sent == []  # nothing reached the bus or started


def test_the_token_in_the_url_or_the_header_opens_it(server):
    srv, _, launcher = server
    status, body, headers = request(srv, "GET", f"/?token={TOKEN}", token=None)
    assert status == 200 and b"E-STOP" in body
    assert "frame-ancestors 'none'" in headers["Content-Security-Policy"] and headers["X-Frame-Options"] == "DENY"
    status, body, _ = request(srv, "POST", "/api/estop")
    assert status == 200 and launcher.sent == ["estop"]
    status, _, _ = request(srv, "POST", f"/api/reset?token={TOKEN}", token=None)
    assert status == 200 and launcher.sent == ["estop", "reset"]


def test_another_host_name_another_origin_and_a_form_are_refused(server):
    srv, _, launcher = server
    status, body, _ = request(srv, "GET", "/api/live", host="rebound.example:8050")
    assert status == 403 and "Host" in json.loads(body)["error"]
    port = srv.server_address[1]
    status, body, _ = request(srv, "POST", "/api/estop", body={}, headers={"Origin": "http://evil.example"})
    assert status == 403 and "Origin" in json.loads(body)["error"]
    status, _, _ = request(srv, "POST", "/api/estop", body={}, headers={"Origin": f"http://127.0.0.1:{port}"})
    assert status == 200
    status, body, _ = request(srv, "POST", "/api/runs", body=b"kind=demo",
                              headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert status == 415
    status, _, _ = request(srv, "POST", "/api/runs", body=b"{not json", headers={"Content-Type": "application/json"})
    assert status == 400
    status, _, _ = request(srv, "POST", "/api/runs", body=b"x" * (65 << 10),
                           headers={"Content-Type": "application/json"})
    assert status == 413
    assert launcher.sent == ["estop"]


def test_no_file_outside_runs_is_served(server, tmp_path):
    srv, root, _ = server
    write_run(root, "r1", 10, summary={"timing": {}})
    (tmp_path / "secret.json").write_text('{"secret": 1}')
    (root / "r1" / "escape.json").symlink_to(tmp_path / "secret.json")
    (root / "r1" / "code.py").write_text("print('no')")
    status, body, _ = request(srv, "GET", "/runs/r1/summary.json")
    assert status == 200 and json.loads(body) == {"timing": {}}
    for path in ("/runs/../secret.json", "/runs/r1/../../secret.json", "/runs/%2e%2e/secret.json",
                 "/runs/r1/escape.json", "/runs/r1/code.py", "/runs//etc/passwd", "/runs/r1/signals.npy",
                 "/static/../server.py", "/static/%2e%2e/server.py", "/static/../../../../etc/passwd"):
        status, body, _ = request(srv, "GET", path)
        assert status == 404, path
        assert b'"secret": 1' not in body and b"root:x:" not in body and b"from __future__" not in body


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(method=st.sampled_from(["GET", "POST", "PUT", "DELETE", "HEAD", "OPTIONS", "PATCH"]),
       path=st.one_of(st.sampled_from(["/", "/api/live", "/api/runs", "/api/runs/x", "/api/compare?a=1",
                                       "/api/laws", "/runs/", "/api/estop", "/static/"]),
                      st.text(alphabet=st.characters(min_codepoint=33, max_codepoint=126), max_size=40)
                      .map(lambda s: "/" + s)),
       body=st.one_of(st.none(), st.binary(max_size=200), st.dictionaries(st.text(max_size=8),
                                                                        st.integers() | st.text(max_size=8),
                                                                        max_size=4)))
def test_a_bad_request_is_a_4xx_and_the_server_stays_up(server, method, path, body):
    srv, _, launcher = server
    if method == "POST" and path.startswith(("/api/estop", "/api/reset")):
        path = "/api/nowhere"
    headers = {"Content-Type": "application/json"} if isinstance(body, bytes) else None
    try:
        status, data, _ = request(srv, method, path, body=body, headers=headers)
    except http.client.HTTPException:
        return  # a request line http.client itself will not send
    assert status < 500, (method, path, body, data)
    if status >= 400 and method != "HEAD":
        assert json.loads(data)["error"]
    assert request(srv, "GET", "/api/laws")[0] == 200


# -- what it reads and what it starts --------------------------------------------------------------------

def test_a_run_is_read_while_it_is_written(server):
    srv, root, _ = server
    log = write_run(root, "20261216-120000", 120)
    run = RunFolder(root / "20261216-120000")
    assert run.rows() == 120 and run.running()
    status, body, _ = request(srv, "GET", "/api/live")
    live = json.loads(body)
    for key in ("cycle", "t_s", "e_x_um", "e_y_um", "u_x_v", "u_y_v", "state", "run"):
        assert key in live, key
    assert live["run"] == "20261216-120000" and live["run_status"] == "running" and live["cycle"] == 119
    assert live["u_x_v"] == 0.5 and live["e_y_um"] == -2.0 and live["late_syncs"] == 1
    for k in range(120, 300):
        log.data[k, INDEX["cycle"]], log.data[k, INDEX["t_s"]] = k, k * 4e-4
    log.flush()
    assert json.loads(request(srv, "GET", "/api/live")[1])["cycle"] == 299
    (root / "20261216-120000" / "summary.json").write_text(json.dumps(
        {"mode": "paced", "controller": {"law": "pd", "params": {"wn": 150.0}}, "completed": True,
         "axes": {"x": {"e_max_um": 7.1}, "y": {"e_max_um": 9.2}}, "timing": {"deadline_misses": 3}}))
    live = json.loads(request(srv, "GET", "/api/live")[1])
    assert live["run_status"] == "finished" and live["deadline_misses"] == 3
    runs = json.loads(request(srv, "GET", "/api/runs")[1])
    assert runs[0]["name"] == "20261216-120000" and runs[0]["e_M_um"] == [7.1, 9.2]
    assert runs[0]["params"] == {"wn": 150.0}


def test_the_stream_sends_the_rows_as_they_come(server):
    srv, root, _ = server
    write_run(root, "r", 2000)
    port = srv.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", f"/api/stream?hz=20&token={TOKEN}", headers={"Host": f"127.0.0.1:{port}"})
    r = conn.getresponse()
    assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
    events = []
    while len(events) < 3:
        line = r.fp.readline()
        if line.startswith(b"data: "):
            events.append(json.loads(line[6:]))
    conn.close()
    first = events[0]
    assert first["new_run"] and first["run"] == "r"
    t, ex = first["points"][0], first["points"][1]
    assert len(t) == 200 and t[1] - t[0] == pytest.approx(10 * 4e-4)  # every 10th cycle; errors in um
    assert max(ex) == pytest.approx(3.0, abs=0.01)
    assert events[1]["points"] is None  # nothing new was written


def test_gains_outside_the_tuning_limits_are_refused(server):
    srv, _, launcher = server
    for body, words in (({"controller": "arc", "params": {"k_per_j": 5000}}, "outside the tuning limits"),
                        ({"controller": "pd", "params": {"k_per_j": 100}}, "no tunable parameter"),
                        ({"controller": "pd", "params": {"wn": "fast"}}, "not a number"),
                        ({"controller": "evil.module:Law"}, "the console runs"),
                        ({"kind": "experiment", "set": 9}, "set 9"),
                        ({"mode": "direct"}, "mode"), ({"seconds": 1e6}, "seconds"),
                        ({"controller": "csp"}, "one node per axis"), ({"shell": "rm"}, "unknown field")):
        status, data, _ = request(srv, "POST", "/api/runs", body=body)
        assert status == 400 and words in json.loads(data)["error"], (body, data)
    assert launcher.sent == []
    status, data, _ = request(srv, "POST", "/api/runs", body={"controller": "arc", "params": {"k_per_j": 450}})
    assert status == 201 and launcher.sent == ["start demo"]
    status, data, _ = request(srv, "POST", "/api/tune", body={"k_per_j": 400})
    assert status == 409 and "no run in progress" in json.loads(data)["error"]
    for body in ({"wn": 300}, {}, [1]):
        assert request(srv, "POST", "/api/tune", body=body)[0] == 400, body
    req = RunRequest.parse({"kind": "experiment", "set": 2, "controller": "dob", "params": {"tau_s": 0.004},
                            "mode": "paced"})
    argv = req.argv(launcher.spec, Path("runs/x"))
    assert argv[3:6] == ["experiment", "--set", "2"] and "tau_s=0.004" in argv
    with pytest.raises(TuningError, match=r"\[25, 350\]"):
        tuning.checked_params("pd", {"wn": 351})
    assert tuning.table()["arc"]["k_per_j"]["paper"] == 350.0


def test_the_console_listens_on_127_0_0_1_only_and_prints_one_line(local_bus, tmp_path):
    console = ConsoleProcess(local_bus, tmp_path / "runs", cwd=tmp_path)
    try:
        hex_port = f"{console.port:04X}"
        listening = [line.split()[1] for line in Path("/proc/net/tcp").read_text().splitlines()[1:]
                     if line.split()[1].endswith(":" + hex_port) and line.split()[3] == "0A"]
        six = [line.split()[1] for line in Path("/proc/net/tcp6").read_text().splitlines()[1:]
               if line.split()[1].endswith(":" + hex_port) and line.split()[3] == "0A"]
        assert listening == [f"0100007F:{hex_port}"] and six == []
    finally:
        assert console.stop() == 0
    res = subprocess.run([sys.executable, "-m", "hilservo", "console", "--http-port", "70000"], capture_output=True,
                         text=True)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    # --listen ADDR: there and nowhere else (IPv6 loopback here, which stays on this machine too)
    proc = subprocess.Popen([sys.executable, "-m", "hilservo", "console", "--http-port", "0", "--listen", "::1",
                             "--runs", str(tmp_path / "runs"), *local_bus.cli_args()], stdout=subprocess.PIPE,
                            text=True, cwd=tmp_path)
    try:
        line = proc.stdout.readline().strip()
        m = re.match(r"^console: http://\[::1\]:(\d+)/\?token=([\w-]+)$", line)
        assert m, line
        hex_port = f"{int(m.group(1)):04X}"
        six = [row.split()[1] for row in Path("/proc/net/tcp6").read_text().splitlines()[1:]
               if row.split()[1].endswith(":" + hex_port) and row.split()[3] == "0A"]
        assert six == ["00000000000000000000000001000000:" + hex_port]
        conn = http.client.HTTPConnection("::1", int(m.group(1)), timeout=10)
        conn.request("GET", "/api/laws", headers={"Authorization": f"Bearer {m.group(2)}"})
        assert conn.getresponse().status == 200
    finally:
        proc.terminate()
        proc.wait(timeout=20)


# -- in a real browser -----------------------------------------------------------------------------------

def _need_browser():
    why = browser_available()
    if why and os.environ.get("CI"):
        pytest.fail(f"CI installs the browser (.ci/run), yet it is missing: {why}")
    if why:
        pytest.skip(f"no browser here: {why}")


def _wait(what, fn, timeout_s=60.0, seen=None):
    """``fn()`` once it is true; else fail, with what ``seen()`` shows then (the page's message, say)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}" + (f": {seen()}" if seen is not None else ""))


def console_live(console):
    """The console's own ``/api/live`` (what its bus monitor heard), for a failure's message."""
    conn = http.client.HTTPConnection("127.0.0.1", console.port, timeout=10)
    conn.request("GET", "/api/live", headers={"Authorization": f"Bearer {console.token}"})
    live = json.loads(conn.getresponse().read())
    return {k: live.get(k) for k in ("run", "run_status", "state", "cycle", "bus")}


def _screenshot(driver, name, element=None):
    folder = os.environ.get("HILSERVO_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        path = str(Path(folder) / name)
        element.screenshot(path) if element is not None else driver.save_screenshot(path)


@pytest.mark.slow
@pytest.mark.host
def test_the_page_in_a_real_browser_drives_and_stops_the_machine(local_bus, tmp_path):
    """A paced demo started from the page: its plot and values change while it runs; E-STOP faults the
    drive (truth.csv ends in FAULT); a second run, ARC, its K changed from the page while it runs; the two
    compared; e-stop and reset of a drive started by hand; no token, no page."""
    _need_browser()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    runs = tmp_path / "runs"
    console = ConsoleProcess(local_bus, runs, cwd=tmp_path)
    driver = chromium(1400, 1000)
    try:
        status = http.client.HTTPConnection("127.0.0.1", console.port, timeout=10)
        status.request("GET", "/")
        assert status.getresponse().status == 401  # the page itself needs the token
        driver.get(console.url)
        text = lambda i: driver.find_element(By.ID, i).text
        _wait("the page to load the laws", lambda: driver.find_elements(By.CSS_SELECTOR, "#f-params input"))
        field = driver.find_element(By.ID, "f-seconds")
        field.clear()
        field.send_keys("300")  # e-stopped from the page mid-run: on a pausing host its steps took over 30 s
        wn = driver.find_element(By.CSS_SELECTOR, "#f-params input[name=wn]")
        wn.clear()
        wn.send_keys("180")
        driver.find_element(By.ID, "start").click()
        _wait("the drive to be enabled", lambda: text("state") == "ENABLED", 120)
        _wait("cycles to count", lambda: text("v-cycle") not in ("-", "") and int(text("v-cycle")) > 2000, 60)
        canvas = "return document.querySelector('#plot-e canvas').toDataURL()"
        look = lambda: (int(text("v-cycle")), text("v-ex"), driver.execute_script(canvas),
                        driver.execute_script("return series.t[series.t.length - 1]"),  # the newest point
                        driver.execute_script("return consoleStats.events"), time.monotonic())
        first = look()
        time.sleep(3.0)
        second = look()
        assert second[0] > first[0] and second[2] != first[2] and second[3] != first[3], \
            (first[:2], second[:2], first[3:], second[3:], driver.execute_script("return consoleStats"),
             driver.get_log("browser"))
        # live, not a snapshot: events kept coming (their rate, 10 a second or more, is the benchmark's: on a
        # loaded CI host these two looks took 7.3 s for the 3 s between them, and 20 events came)
        assert second[4] - first[4] >= 2, (first[4:], second[4:])
        run_name = text("run-name")
        assert not driver.find_element(By.ID, "tune-form").is_displayed()  # PD: no gain changes mid-run
        driver.find_element(By.ID, "estop").click()
        _wait("the drive to fault", lambda: text("state") == "FAULT", 30, seen=lambda: console_live(console))
        _wait("the run to end", lambda: text("run-status") == "finished", 60)
        assert "E-STOP" in text("message")
        truth = read_truth(runs / run_name / "truth.csv")
        assert truth["state"][-1] == "FAULT" and "FAULT" not in set(truth["state"][:100])
        summary = json.loads((runs / run_name / "summary.json").read_text())
        assert summary["completed"] is False and "ESTOP" in summary["stop_reason"]
        assert summary["controller"]["params"] == {"wn": 180.0}
        record = json.loads((runs / run_name / "console.json").read_text())
        assert record["request"]["params"] == {"wn": 180.0} and record["events"][0]["event"] == "estop"
        # a second run, a different law, stopped from the page; then the two compared
        Select(driver.find_element(By.ID, "f-controller")).select_by_value("arc")
        field = driver.find_element(By.ID, "f-seconds")
        field.clear()
        field.send_keys("300")  # stopped from the page once its change is in: a slow host's page lags by seconds
        _wait("start to be enabled again", lambda: driver.find_element(By.ID, "start").is_enabled(), 30)
        driver.find_element(By.ID, "start").click()
        _wait("the second run", lambda: text("run-name") != run_name, 60)
        # ARC's K changed while it runs, from the page: applied at a cycle, kept in the run's record
        _wait("the live tuning form", lambda: driver.find_element(By.ID, "tune-form").is_displayed(), 60)
        k_field = driver.find_element(By.ID, "t-k")
        k_field.clear()
        k_field.send_keys("450")
        driver.find_element(By.ID, "tune").click()
        applied = _wait("the change", lambda: re.search(r"gains applied at cycle (\d+)", text("message")), 30,
                        lambda: (text("message"), text("run-status"), text("v-cycle")))
        second = text("run-name")
        time.sleep(1.0)
        driver.execute_script("window.scrollTo(0, 0)")
        _screenshot(driver, "console-live.png")
        driver.find_element(By.ID, "stop").click()  # a controlled stop, as Ctrl-C
        _wait("it to finish", lambda: text("run-status") == "finished", 120)
        summary = json.loads((runs / second / "summary.json").read_text())
        assert "controlled stop" in summary["stop_reason"], summary["stop_reason"]
        events = summary["tuning_events"]
        assert [(e["cycle"], e["k_per_j"], e["status"]) for e in events] == [(int(applied.group(1)), 450.0,
                                                                              "applied")]
        assert "tune" in [e["event"] for e in json.loads((runs / second / "console.json").read_text())["events"]]
        _wait("both in the list", lambda: len(driver.find_elements(By.CSS_SELECTOR, "#runs tbody tr")) >= 2, 30)
        boxes = driver.find_elements(By.CSS_SELECTOR, "#runs tbody input[type=checkbox]")
        _wait("the checkboxes", lambda: all(b.is_enabled() for b in boxes[:2]), 30)
        boxes[0].click()
        boxes[1].click()
        driver.find_element(By.ID, "compare").click()
        _wait("the comparison", lambda: " against " in text("detail-title"), 30)
        detail = driver.find_element(By.ID, "detail")
        assert "ESTOP" in detail.text and "arc" in detail.text
        _wait("its figures", lambda: driver.execute_script(
            "return [...document.querySelectorAll('#detail-figures img')].every(i => i.complete && i.naturalWidth)"))
        driver.set_window_size(1400, 1900)  # the whole page in the window: the header covers nothing
        _screenshot(driver, "console-compare.png", detail)
        # a drive of its own on the bus, started by hand: e-stop and reset from the page, each confirmed
        drive = start_drive(local_bus, None, Pacing.PACED, tmp_path / "drive-truth.csv")
        try:
            _wait("the standalone drive's heartbeat", lambda: text("state") == "DISABLED", 30)
            driver.find_element(By.ID, "estop").click()
            _wait("the e-stop", lambda: text("state") == "FAULT" and "confirmed" in text("message"), 30)
            driver.find_element(By.ID, "reset").click()
            _wait("the reset", lambda: text("state") == "DISABLED" and "fault reset" in text("message"), 30)
        finally:
            drive.stop()
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
        page = driver.execute_script("return consoleStats")
        assert page["draw_errors"] == 0 and page["draws"] > 10, page
    finally:
        driver.quit()
        assert console.stop() == 0


def test_screenshots_in_the_readme_are_the_browser_tests():
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    for name in ("console-live.png", "console-compare.png"):
        assert f"docs/{name}" in readme
        assert (Path(__file__).parent.parent / "docs" / name).stat().st_size > 20_000
    assert re.search(r"HILSERVO_SCREENSHOTS=docs", readme)
    assert shutil.which("chromium") or not os.environ.get("CI")


def test_the_bus_monitor_decodes_the_drive_and_survives_anything(tmp_path):
    """DRIVE_STATE and EMERGENCY (DBC), statuswords, EMCY and heartbeats (CiA 402), load by the frames' own
    time; malformed frames counted, never the end of the listener."""
    import can

    from hilservo.console.monitor import BusMonitor
    from hilservo.shared.cia402 import objects as o
    from hilservo.shared.protocol import default_protocol
    from hilservo.shared.transport import BusSpec

    spec = BusSpec("virtual", f"console-{os.getpid()}", {}, "test")
    monitor = BusMonitor(spec, DBC)
    sender = can.Bus(interface="virtual", channel=spec.channel)
    p = default_protocol()
    try:
        state = bytearray(4)
        p.drive_state.encode_into(state, p.states["FAULT"], p.fault_reasons["ESTOP"], 17, 40)
        for data, frame_id in ((bytes(state), p.drive_state.frame_id), (b"", p.drive_state.frame_id),
                               (b"\xff" * 8, 0x123), (b"\x01", p.emergency.frame_id)):
            sender.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        snap = _wait("the DBC frames", lambda: monitor.snapshot() if monitor.frames >= 4 else None, 10)
        assert snap["state"] == "FAULT" and snap["fault"] == "ESTOP" and snap["deadline_misses"] == 17
        assert snap["malformed"] == 2 and snap["frames_per_s"] == 4 and snap["bus_load"] > 0
        monitor.set_profile(Profile.parse("cia402", node_id=3))
        words = o.statusword(o.OPERATION_ENABLED).to_bytes(2, "little") * 2
        for data, frame_id in ((bytes([5]), 0x703), (words, 0x283), (b"\x50\x81\x11\x00\x00\x00\x00\x00", 0x083),
                               (b"", 0x283), (b"\x01", 0x083)):
            sender.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        snap = _wait("the CiA 402 frames", lambda: monitor.snapshot() if monitor.frames >= 9 else None, 10)
        assert snap["state"] == "OPERATION_ENABLED" and snap["nmt"] == {"3": "OPERATIONAL"}
        assert snap["fault"] == "0x8150" and "node 3" in snap["last_emergency"] and snap["malformed"] == 4
    finally:
        sender.shutdown()
        monitor.close()


class _QueuedBus:
    """A bus whose socket holds ``frames`` already: (state, seconds before the recv that takes it)."""

    def __init__(self, frames):
        self.frames, self.taken, self.shut = list(frames), 0, False

    def recv(self, timeout):
        if not self.frames:
            time.sleep(min(timeout, 0.01))
            return None
        state, ago = self.frames.pop(0)
        self.taken += 1
        p = default_protocol()
        data = bytearray(p.drive_state.length)
        p.drive_state.encode_into(data, p.states[state], 0, 0, 0)
        return can.Message(arbitration_id=p.drive_state.frame_id, data=bytes(data), is_extended_id=False,
                           timestamp=time.time() - ago)

    def fileno(self):
        raise NotImplementedError

    def shutdown(self):
        self.shut = True


def test_a_monitor_that_fell_behind_skips_to_the_present_and_hears_the_drives_last_word(monkeypatch):
    """A console starved for seconds takes a frame long after it was on the bus: the queue behind it is
    history (and its buffer, once full, drops the newest frames, the drive's FAULT at a run's end among
    them), so it reopens the bus and goes on from the frames sent now."""
    import hilservo.console.monitor as monitor_module
    from hilservo.shared.transport import BusSpec

    backlog = [("DISABLED", 0.0), ("ENABLED", 3.0)] + [("ENABLED", 2.9)] * 50  # taken 3 s late, and 50 behind it
    buses = [_QueuedBus(backlog), _QueuedBus([("FAULT", 0.0)]), _QueuedBus([])]
    opened = iter(buses)
    monkeypatch.setattr(monitor_module, "open_bus", lambda spec: next(opened))
    monkeypatch.setattr(monitor_module, "set_receive_buffer", lambda bus, size: size)
    monitor = monitor_module.BusMonitor(BusSpec("virtual", "unused", {}, "test"), DBC)
    try:
        snap = _wait("the drive's FAULT", lambda: monitor.snapshot() if monitor.view.state == "FAULT" else None, 10,
                     seen=lambda: (monitor.snapshot(), [b.taken for b in buses]))
        assert buses[0].shut and buses[0].taken <= 2 and len(buses[0].frames) >= 50  # the history left unread
        assert snap["resyncs"] >= 1 and snap["state"] == "FAULT"
    finally:
        monitor.close()


def test_the_consoles_bus_listener_keeps_its_nice_and_the_page_is_niced(local_bus, tmp_path):
    """``--nice`` yields the page's work to other programs; the listener that must keep up with every frame
    on the bus keeps the nice the console was started with (Linux's nice is each thread's own)."""
    console = ConsoleProcess(local_bus, tmp_path / "runs", cwd=tmp_path, extra=["--nice", "7"])
    try:
        tasks = Path(f"/proc/{console.proc.pid}/task")
        nice = {}
        for task in tasks.iterdir():
            name = (task / "comm").read_text().strip()
            nice.setdefault(name, set()).add(int((task / "stat").read_text().rsplit(")", 1)[1].split()[16]))
        start = os.getpriority(os.PRIO_PROCESS, 0)
        assert nice.get("console-bus") == {start}, nice
        main = int((tasks / str(console.proc.pid) / "stat").read_text().rsplit(")", 1)[1].split()[16])
        assert main == min(start + 7, 19), nice
    finally:
        assert console.stop() == 0


def test_the_stream_keeps_its_rate_and_sends_no_burst_after_a_stall():
    from hilservo.console.server import next_event_at

    p = 0.05
    assert next_event_at(1.0, 1.004, p) == pytest.approx(1.05)  # on time: the fixed grid
    t, now, sent = 1.0, 1.3, []  # a stall of 300 ms: the next events come 25 ms, then 50 ms apart
    for _ in range(3):
        t = next_event_at(t, now, p)
        sent.append(t)
        now = t + 0.001
    assert sent == pytest.approx([1.325, 1.375, 1.425])
