"""The host's own limit beside the probe (``hilservo.rt.cyclictest``): cyclictest's ``--json`` read as the
probe's report has its figures, from a document cyclictest 2.40 wrote on this kind of host, and ``hilservo
latency`` running the real one beside its probe."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilservo.rt import cyclictest, hostprobe

DOC = json.loads((Path(__file__).parent / "data" / "cyclictest-2.40.json").read_text())


def wakeups(doc):
    """Every wake-up of every thread, expanded from the histogram; the overflows at the thread's max."""
    out = []
    for t in doc["thread"].values():
        for us, n in t["histogram"].items():
            out += [float(us)] * n
        out += [float(t["max"])] * (t["cycles"] - sum(t["histogram"].values()))
    return np.array(out)


def test_cyclictests_histogram_gives_the_probes_figures_overflows_included():
    r = cyclictest.read(DOC)
    every = wakeups(DOC)
    assert r["tool"] == "cyclictest 2.40" and r["cpus"] == 2 and r["cpu_ids"] == [0, 1]
    assert r["periods"] == sum(t["cycles"] for t in DOC["thread"].values()) == every.size
    assert r["late_us"]["max"] == 8287.0  # an overflow of its 1 ms histogram: the max it reported
    for key, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9)):
        assert r["late_us"][key] == np.percentile(every, q, method="inverted_cdf"), key
    assert r["late_over_half_period_share"] == round(float(np.mean(every > 200)), 5)
    assert r["late_over_period_share"] == round(float(np.mean(every > 400)), 5) > 0  # the three overflows


def test_beside_is_the_probes_figure_over_cyclictests():
    probe = {"late_us": {"p99": 90.0, "p99.9": 600.0}, "late_over_half_period_share": 0.004}
    reference = {"late_us": {"p99": 45.0, "p99.9": 0.0}, "late_over_half_period_share": 0.002}
    assert hostprobe.beside(probe, reference) == {"p99_ratio": 2.0, "p99.9_ratio": None, "late_share_ratio": 2.0}


def test_the_command_is_the_probes_period_priority_and_cpus(tmp_path, monkeypatch):
    monkeypatch.setattr(cyclictest, "path", lambda: "/usr/bin/cyclictest")
    cmd = cyclictest.command(2.4, [0, 1], 0.0004, 80, tmp_path / "c.json")
    assert cmd[0] == "/usr/bin/cyclictest"
    assert {"--interval=400", "--priority=80", "--affinity=0,1", "--threads=2", "--duration=2", "--mlockall",
            f"--histogram={cyclictest.HISTOGRAM_US}", f"--json={tmp_path / 'c.json'}"} <= set(cmd)
    monkeypatch.setattr(cyclictest, "path", lambda: None)
    with pytest.raises(cyclictest.CyclictestError, match=r"not installed \(Debian: apt install rt-tests\)"):
        cyclictest.command(1, [0], 0.0004, 80, tmp_path / "c.json")


@pytest.mark.host  # two SCHED_FIFO loops on every CPU for two seconds: run apart
def test_hilservo_latency_prints_cyclictests_figures_beside_its_own():
    run = subprocess.run([sys.executable, "-m", "hilservo", "latency", "--seconds", "1", "--json", "--cyclictest"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    r = json.loads(run.stdout)
    ref = r["cyclictest"]
    assert ref["tool"].startswith("cyclictest ") and ref["cpu_ids"] == r["cpu_ids"] and ref["period_us"] == 400
    assert ref["periods"] > 0 and 0 <= ref["late_us"]["p50"] <= ref["late_us"]["p99.9"] <= ref["late_us"]["max"]
    assert set(r["beside_cyclictest"]) == {"p99_ratio", "p99.9_ratio", "late_share_ratio"}
    text = subprocess.run([sys.executable, "-m", "hilservo", "latency", "--seconds", "1"], capture_output=True,
                          text=True).stdout
    assert "cyclictest 2." in text and "probe / cyclictest: p99.9 " in text, text
