"""In strict real time (SCHED_FIFO, pinned) nothing waits on a library's worker threads: the controller
limits BLAS to one thread before it enters (``scheduling.enter``), so ``hilservo bench`` and a plug-in law
that does linear algebra inside the loop run to the end. Without the limit, ``bench`` hung in scipy's expm
for 300 s, and the law's 128 x 128 product below never returns on this host (OpenBLAS with 2 threads,
SCHED_FIFO 80 on one CPU: killed after 20 s; with one thread it takes 80 us)."""

import json
import subprocess
import sys

import pytest

from firmware_sim.scenario import default_scenario
from hilservo.rig.experiment import ControllerConfig
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.verify import records

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

LAW = '''
import numpy as np


class Law:
    """PD with the model's feedforward, its gains solved from a 2x2 system every cycle, and a 128 x 128
    product (threaded by OpenBLAS where it may) every 25th cycle from the first, inside the real-time loop
    (one thread takes 80 to 250 us: every cycle, it would eat the period on a slow host)."""

    name = "linalg-pd"

    def __init__(self, ctx):
        self.ctx = ctx
        jn, wn = ctx.nominal.jn, 100.0
        self.a, self.b = np.array([[2.0, 0.0], [0.0, 4.0]]), np.array([2 * jn * wn**2, 4 * 2 * jn * wn])
        self.m = np.eye(128) + np.full((128, 128), 1e-3)
        self.check = float((self.m @ self.m)[0, 0])  # warm, before the loop

    def reset(self):
        pass

    def step(self, k, y, v):
        if k % 25 == 0:
            self.check = float((self.m @ self.m)[0, 0])
        kp, kd = np.linalg.solve(self.a, self.b)
        c, n = self.ctx, self.ctx.nominal
        return float(kp * (c.desired_pos[k] - y) + kd * (c.desired_vel[k] - v) + n.bn * c.desired_vel[k]
                     + n.jn * c.desired_acc[k] + c.friction_v * np.sign(c.desired_vel[k]))
'''


@pytest.mark.slow
def test_bench_runs_to_the_end_in_strict_real_time():
    res = subprocess.run([sys.executable, "-m", "hilservo", "bench", "--seconds", "1", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    result = json.loads(res.stdout)
    assert result["realtime"]["blas_threads"] == 1 and result["realtime"]["sched"].startswith("SCHED_FIFO")
    assert result["hilservo"] and result["naive_rt"]  # both real-time loops ran


@pytest.mark.slow
def test_a_plugin_law_with_numpy_linalg_runs_in_strict_real_time_to_the_end(tmp_path, local_bus):
    """The run ends, its records replaying to what both sides logged: its circle, or the drive's 20 ms
    watchdog after a silence that long on its record (a pause of this host), or a following error after the
    table coasted through one. A law waiting on BLAS threads
    would hang the controller at its first cycle, past the timeout."""
    law = tmp_path / "linalg_law.py"
    law.write_text(LAW)
    res = subprocess.run([sys.executable, "-m", "hilservo", "demo", "--mode", "realtime", "--controller",
                          f"{law}:Law", "--out", str(tmp_path / "run"), *local_bus.cli_args()],
                         capture_output=True, text=True, timeout=120)
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["realtime"]["blas_threads"] == 1 and s["realtime"]["sched"].startswith("SCHED_FIFO")
    assert s["timing"]["cycles"] > 100  # the law's step ran in real time, many times
    # the law's linear algebra gave, at every cycle, what it gives on the same counts off real time
    cfg = ControllerConfig(name=f"{law}:Law")
    judged = records.judge_demo(tmp_path / "run", cfg, Pacing.REALTIME)
    assert judged, (judged.problems, judged.figures)
    if s["completed"]:
        assert res.returncode == (3 if s["timing_verdict"]["verdict"] == "failed" else 0), res.stdout + res.stderr
    else:  # stopped by what a silence on the drive's own record explains: its watchdog, after one that long,
        # or the following error of a table that coasted (a silence past the command's hold)
        assert res.returncode == 1, res.stdout + res.stderr
        sc = default_scenario()
        if "WATCHDOG" in s["stop_reason"]:  # the drive's own record of the silence it faulted on
            after = s["drive"]["fault"]["after_last_command_ms"]
            assert after >= sc.watchdog_periods * PERIOD_S * 1e3 - 1e-6, s["drive"]["fault"]
        else:
            assert "following error" in s["stop_reason"], s["stop_reason"]
            assert judged.figures["longest_silence_ms"] > (1 + sc.hold_periods) * PERIOD_S * 1e3, judged.figures
