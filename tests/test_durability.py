"""Logs are on disk as the run goes: a SIGKILLed process leaves its completed cycles."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from hilservo.loop.signal_log import SignalLog

CHILD = textwrap.dedent("""
    import sys, time
    from hilservo.loop.signal_log import SignalLog
    log = SignalLog(10000, sys.argv[1])
    for k in range(10000):
        log.data[k] = (k,) + (float(k),) * (log.data.shape[1] - 1)
        log.rows_written = k + 1
        if k == 2500:
            print("half", flush=True)
        time.sleep(0.0004)
""")


def test_signal_log_survives_sigkill(tmp_path):
    path = tmp_path / "signals.npy"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "half"
    time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    rows = SignalLog.load(path)
    assert rows.shape[0] >= 2500
    assert np.array_equal(rows[:, 0], np.arange(rows.shape[0]))  # complete rows, in order, no holes


def test_truth_file_is_flushed_while_running(tmp_path, local_bus):
    truth = tmp_path / "truth.csv"
    args = [sys.executable, "-m", "firmware_sim", "--interface", "udp_multicast", "--channel",
            local_bus.channel, "--port", str(local_bus.options["port"]), "--truth", str(truth), "--clock", "lockstep"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
    try:
        assert "ready" in proc.stdout.readline()
        from hilservo.loop.dbc_link import DbcLink
        from hilservo.shared.protocol import default_protocol
        from hilservo.shared.transport import open_bus
        bus = open_bus(local_bus)
        link = DbcLink(bus, default_protocol(), 2.0)
        link.start()
        for k in range(500):
            assert link.sync(k % 256) is not None
            link.command(k % 256, 0.0, 0.0)
        time.sleep(0.3)  # > the 100 ms flush interval
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        bus.shutdown()
        lines = truth.read_text().splitlines()
        assert lines[0].startswith("cycle,session,t_s,x_pos_m")
        assert len(lines) - 1 >= 499 - 250  # all but at most the last 100 ms
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_truth_file_cut_mid_line_by_a_kill_reads_up_to_its_last_whole_row(tmp_path):
    from hilservo.analysis.summary import read_truth

    path = tmp_path / "truth.csv"
    for cut in ("2,1,0.00", "2,1,0.0008,ENAB"):  # killed mid-row: a field short, or a field cut
        path.write_text("cycle,session,t_s,state\n0,1,0.0,ENABLED\n1,1,0.0004,ENABLED\n" + cut)
        truth = read_truth(path)
        assert list(truth["cycle"]) == [0.0, 1.0] and list(truth["state"]) == ["ENABLED", "ENABLED"]
