"""The rig on a machine where another program keeps a CPU busy (``hilservo.verify.load.CpuHog``): each CPU
in turn, and unpinned. What must hold whatever the host does: the run completes, carries its deterministic
twin, and tells the truth about its timing (its headline and exit code match its twin ratio). How well
paced holds under load is measured by ``tools/demo-series --hog CPU``, not asserted here: a timed goal in
a test would fail CI on the day the host pauses."""

import json
import os
import subprocess
import sys
import time

import pytest

from hilservo.analysis import timing
from hilservo.rig.experiment import ControllerConfig
from hilservo.shared.pacing import Pacing
from hilservo.verify import records
from hilservo.verify.load import CpuHog, parse_hog

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

CPUS = sorted(os.sched_getaffinity(0))


def test_the_hog_is_a_busy_process_on_its_cpu():
    def cpu_ticks(pid: int) -> int:  # utime + stime (/proc/PID/stat fields 14 and 15, after the name)
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])

    with CpuHog(CPUS[0]) as hog:
        pid = hog.pid
        assert os.sched_getaffinity(pid) == {CPUS[0]}
        before = cpu_ticks(pid)
        time.sleep(1.0)
        busy = (cpu_ticks(pid) - before) / os.sysconf("SC_CLK_TCK") / 1.0
        # it burns its CPU (a state letter said R, S or even D: starting up, paging in); a share, not all of
        # it: another busy program on that CPU left it 0.24 of 0.5 s
        assert busy > 0.1, busy
    assert not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"
    assert parse_hog("any") is None and parse_hog(str(CPUS[-1])) == CPUS[-1]
    with pytest.raises(ValueError, match="may use CPUs"):
        parse_hog("999")


@pytest.mark.slow
@pytest.mark.parametrize("hog", [*(str(c) for c in CPUS[:2]), "any"])
def test_a_paced_demo_beside_a_busy_loop_completes_and_tells_the_truth_about_its_timing(local_bus, tmp_path, hog):
    out = tmp_path / "run"
    with CpuHog(parse_hog(hog)):
        proc = subprocess.run([sys.executable, "-m", "hilservo", "demo", "--mode", "paced", "--out", str(out),
                               *local_bus.cli_args()], capture_output=True, text=True, timeout=300)
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] and s["stable"], proc.stdout + proc.stderr
    # judged from both processes' records, not from its own summary: a regression on the bus path (a command
    # applied that was not the controller's, counts garbled, a law answering other counts) fails here
    judged = records.judge_demo(out, ControllerConfig(), Pacing.PACED)
    assert judged, (judged.problems, judged.figures)
    twin, v = s["twin"], s["timing_verdict"]
    assert twin["available"] and twin["axes"]["x"]["e_max_um"] == pytest.approx(6.76, abs=0.01)  # Set 2 PD, direct
    worst = max([*twin["e_max_ratio"].values(), *twin["l2_e_ratio"].values()])
    assert v["worst_twin_ratio"] == worst
    lines = proc.stdout.splitlines()
    if v["verdict"] == "held":
        assert worst <= timing.HELD_RATIO and not any(line.startswith("TIMING") for line in lines)
        assert proc.returncode == 0
    else:  # said first, with the cause, and a failure is in the exit code
        assert lines[1].startswith(f"TIMING {v['verdict'].upper()}: "), proc.stdout
        assert proc.returncode == (3 if v["verdict"] == "failed" else 0)
    assert f"timing {v['verdict']}" in proc.stdout
