"""Controller plug-ins: found three ways, the built-ins registered the same way, bad ones one line, and a
law that raises stops the run safely; the README's example is this repository's file and runs the same
over the bus as in-process."""

import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilservo.controllers import plugins
from hilservo.controllers.plugins import PluginError
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle
from hilservo.rig.runs import demo, run_direct
from hilservo.shared.pacing import Pacing
from hilservo.verify import records

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "pd_feedforward.py"
EXAMPLE_SPEC = f"{EXAMPLE}:PdFeedforward"

RAISES_AT_1000 = EXAMPLE.read_text() + '''

class Law(PdFeedforward):
    def step(self, k, y, v):
        if k == 1000:
            raise ZeroDivisionError("gain blew up")
        return super().step(k, y, v)
'''


def test_the_built_ins_are_registered_as_entry_points_and_build_as_before():
    names = {ep.name: ep.value for ep in importlib.metadata.entry_points(group=plugins.ENTRY_POINT_GROUP)}
    assert names == {**names, "pd": "hilservo.controllers.plugins:pd", "dob": "hilservo.controllers.plugins:dob",
            "arc": "hilservo.controllers.plugins:arc"}
    for name in ("pd", "dob", "arc"):  # by name, and by module:NAME, the very same run
        a = run_direct(ControllerConfig(name=name))
        b = run_direct(ControllerConfig(name=f"hilservo.controllers.plugins:{name}"))
        assert a["axes"] == b["axes"]


def test_a_plugin_by_module_and_by_file(tmp_path, monkeypatch):
    (tmp_path / "mylaws.py").write_text(EXAMPLE.read_text())
    monkeypatch.syspath_prepend(str(tmp_path))
    by_module = run_direct(ControllerConfig(name="mylaws:PdFeedforward"))
    by_file = run_direct(ControllerConfig(name=EXAMPLE_SPEC))
    assert by_module["completed"] and by_module["axes"] == by_file["axes"]
    assert by_file["controller"]["law"] == f"pd-ff ({EXAMPLE_SPEC})" and by_file["controller"]["plugin"]


def test_params_reach_the_law_and_are_parsed_as_numbers():
    assert plugins.parse_param("wn=150") == ("wn", 150)
    assert plugins.parse_param("gain=1.5e3") == ("gain", 1500.0)
    assert plugins.parse_param("mode=fast") == ("mode", "fast")
    assert plugins.parse_param("on=true") == ("on", True)
    with pytest.raises(PluginError):
        plugins.parse_param("nothing")
    ctl = build_controller(ControllerConfig(name=EXAMPLE_SPEC, params=(("wn", 150),)), paper_circle())
    assert ctl.laws[0].law.kp == pytest.approx(0.58522 * 150**2)


def test_a_built_in_gain_given_per_j_reaches_the_law():
    """``--param k_per_j=150`` once lost to the config's own K (350 J): the law ran the paper's gain."""
    ctl = build_controller(ControllerConfig(name="arc", params=(("k_per_j", 150), ("gamma_per_j", 2000))),
                           paper_circle())
    law = ctl.laws[0]
    assert law.k == pytest.approx(150 * 0.58522) and law.gamma == pytest.approx(2000 * 0.58522)
    explicit = build_controller(ControllerConfig(name="arc", params=(("k", 42.0), ("k_per_j", 150))), paper_circle())
    assert explicit.laws[1].k == 42.0  # an absolute K wins over one per J


@pytest.mark.parametrize("spec,expect", [
    ("nope", "no such controller (registered: arc, csp, dob, pd"),
    ("no_such_module_here:Law", "no_such_module_here does not import: ModuleNotFoundError"),
    ("examples/pd_feedforward.py:Nope", "has no 'Nope'"),
    ("math:pi", "is not callable"),
    ("builtins:str", "the law it returned has no step()"),  # str(ctx): a law without step()
])
def test_a_bad_plugin_is_one_line_and_exit_2(spec, expect):
    out = subprocess.run([sys.executable, "-m", "hilservo", "direct", "--controller", spec], capture_output=True,
                         text=True, cwd=ROOT)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and expect in out.stderr, out.stderr


def test_a_plugin_that_raises_stops_the_run_at_that_cycle(tmp_path):
    path = tmp_path / "bad.py"
    path.write_text(RAISES_AT_1000)
    s = run_direct(ControllerConfig(name=f"{path}:Law"), out=tmp_path / "run")
    assert not s["completed"] and not s["stable"]
    assert f"controller pd-ff ({path}:Law) raised ZeroDivisionError: gain blew up at cycle 1000" in s["stop_reason"]
    assert SignalLog.load(tmp_path / "run" / "signals.npy").shape[0] == 1001  # every cycle up to it, on disk
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["stop_reason"] == s["stop_reason"]


@pytest.mark.slow
def test_a_plugin_that_raises_with_the_processes_disables_the_drive(local_bus, tmp_path):
    path = tmp_path / "bad.py"
    path.write_text(RAISES_AT_1000)
    s = demo(local_bus, ControllerConfig(name=f"{path}:Law"), tmp_path / "run", Pacing.LOCKSTEP)
    assert not s["completed"] and "at cycle 1000" in s["stop_reason"]
    assert s["drive"]["state"] == "DISABLED"  # the drive was disabled, not left enabled or faulted
    for name in ("summary.json", "signals.csv", "truth.csv", "bus.log"):
        assert (tmp_path / "run" / name).stat().st_size > 0


def test_the_documented_example_is_the_shipped_file():
    readme = (ROOT / "docs" / "plugins-and-paths.md").read_text()
    block = re.search(r"<!-- example plug-in: examples/pd_feedforward.py -->\n```python\n(.*?)```", readme, re.S)
    assert block and block.group(1) == EXAMPLE.read_text()
    assert 20 <= len(EXAMPLE.read_text().splitlines()) <= 40


@pytest.mark.slow
@pytest.mark.parametrize("mode", [Pacing.LOCKSTEP, pytest.param(Pacing.PACED, marks=pytest.mark.host)],
                         ids=str)
def test_the_documented_example_runs_on_the_bus(local_bus, tmp_path, mode):
    """Lockstep: bit-identical signals to the in-process run. Paced (the real-time path): it completes,
    stable, both processes' records replay to what they logged, and it tracks as its twin tracks when that
    meets the run's recorded misses (lost counts, late commands)."""
    cfg = ControllerConfig(name=EXAMPLE_SPEC)
    run_direct(cfg, out=tmp_path / "direct")
    s = demo(local_bus, cfg, tmp_path / mode.value, mode)
    assert s["completed"] and s["stable"], s["stop_reason"]
    a, b = SignalLog.load(tmp_path / "direct" / "signals.npy"), SignalLog.load(tmp_path / mode.value / "signals.npy")
    if mode is Pacing.LOCKSTEP:
        for col in ("x_count", "y_count", "u_x_v", "u_y_v", "v_x_m_s", "v_y_m_s"):
            np.testing.assert_array_equal(a[:, INDEX[col]], b[:, INDEX[col]], err_msg=col)
    else:  # the plug-in's every command its answer to the counts it got, and only its commands applied
        judged = records.judge_demo(tmp_path / mode.value, cfg, mode)
        assert judged, (judged.problems, judged.figures)
        met = judged.figures["twin_with_the_runs_misses"]  # it tracks as its twin does, given the run's misses
        for axis in "xy":
            assert s["axes"][axis]["l2_e_um"] < 1.5 * met[axis]["l2_e_um"], (axis, met, judged.figures["twin"])
