"""A machine as an FMU (scenario ``[plant]``, ``firmware_sim.fmu``), with an FMU hilservo did not write:
crane-fmu's HarmonicOscillator6D (a PythonFMU, FMI 2.0 co-simulation) made the paper's rigid table.

That FMU integrates m x'' = ... as x'' = f - (c/m) x' - (k/m) x: its input f is an acceleration, its mass
divides only c and k. So with m = 1, k = 0, ``input_per_volt`` = 1/J and c = B/J it is eq. (7) without
friction, and the drive's encoder counts must equal the built-in plant's rigid axis with that J and B."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.scenario import load_scenario, parse_scenario
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import run_direct_signals
from hilservo.shared.pacing import Pacing
from hilservo.shared.schema import ConfigError
from hilservo.verify.bench_plant import third_party_fmu

J = {"x": 0.58522, "y": 0.7216}  # the paper's identified J and B (Section V-A)
B = {"x": 32.385, "y": 32.19}
FAULTY_SOURCE = Path(__file__).parent / "fmus" / "faulty_table.py"
RIGID3_SOURCE = Path(__file__).parent / "fmus" / "rigid_table3.py"


def oscillator_fmu() -> Path:
    fmu = third_party_fmu()
    assert fmu is not None, "crane-fmu (a test dependency) ships HarmonicOscillator6D.fmu"
    return fmu


def oscillator_scenario(folder: Path, fmu: Path | None = None, extra: str = "", axes: str = "") -> Path:
    rows = [f'"m[{i}]" = 1.0\n"k[{i}]" = 0.0\n"c[{i}]" = {B[a] / J[a]!r}' for i, a in enumerate("xy")]
    text = f'''schema = "hilservo-scenario/1"
name = "oscillator-xy"
[plant]
fmu = "{fmu or oscillator_fmu()}"
[plant.parameters]
{chr(10).join(rows)}
[plant.axes.x]
input = "f[0]"
input_per_volt = {1 / J["x"]!r}
position = "x[0]"
velocity = "v[0]"
[plant.axes.y]
input = "f[1]"
input_per_volt = {1 / J["y"]!r}
position = "x[1]"
velocity = "v[1]"
{extra}
{axes}'''
    path = folder / "oscillator.toml"
    path.write_text(text)
    return path


def rigid_twin():
    """The built-in plant with the same J and B, rigid, no friction, no amplifier lag."""
    return parse_scenario({"schema": "hilservo-scenario/1", "name": "rigid", "axes": {
        a: {"inertia_v_per_m_s2": J[a], "damping_v_per_m_s": B[a]} for a in "xy"}})


COUNTS = ("x_count", "y_count", "u_x_v", "u_y_v")


def direct_in_a_process(scenario: Path, out: Path) -> tuple[dict, np.ndarray]:
    """``hilservo direct`` on ``scenario``, as a process of its own: PythonFMUs built by different PythonFMU
    versions share an interpreter's modules, so this suite never loads one into a pytest worker."""
    r = subprocess.run([sys.executable, "-m", "hilservo", "direct", "--scenario", str(scenario), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert "Traceback" not in r.stderr, r.stderr
    return json.loads((out / "summary.json").read_text()), SignalLog.load(out / "signals.npy")


@pytest.fixture(scope="module")
def fmu_direct(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fmu")
    path = oscillator_scenario(folder)
    return path, direct_in_a_process(path, folder / "direct")


def test_a_third_party_fmu_behind_the_drive_gives_the_built_in_plants_counts_cycle_for_cycle(fmu_direct):
    _, (s, fmu) = fmu_direct
    _, rigid = run_direct_signals(ControllerConfig(), rigid_twin())
    assert s["completed"] and s["stable"]
    for name in COUNTS:  # every encoder count the controller read, every command it wrote
        np.testing.assert_array_equal(fmu[:, INDEX[name]], rigid[:, INDEX[name]], err_msg=name)
    assert len(fmu) == 3744 and np.ptp(fmu[:, INDEX["x_count"]]) > 1000  # the whole circle, moving


@pytest.mark.slow
def test_the_fmu_machine_over_the_bus_in_lockstep_is_its_direct_run_bit_for_bit(fmu_direct, local_bus, tmp_path):
    path, (_, direct) = fmu_direct
    r = subprocess.run([sys.executable, "-m", "hilservo", "demo", "--clock", "lockstep", "--scenario", str(path),
                        "--out", str(tmp_path), *local_bus.cli_args()], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout, r.stderr)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] and s["stable"], s.get("stop_reason")
    bus = SignalLog.load(tmp_path / "signals.npy")
    for name in COUNTS + ("r_x_m", "v_x_m_s", "v_y_m_s"):
        np.testing.assert_array_equal(bus[:, INDEX[name]], direct[:, INDEX[name]], err_msg=name)


def test_an_fmi3_fmu_gives_the_built_in_plants_counts_too(tmp_path):
    """FMI 3.0: two rigid axes built into an FMU by PythonFMU3."""
    subprocess.run([sys.executable, "-m", "pythonfmu3", "build", "-f", str(RIGID3_SOURCE), "-d", str(tmp_path)],
                   check=True, capture_output=True)
    axes = "\n".join(f'[plant.axes.{a}]\ninput = "f_{a}"\nposition = "x_{a}"\nvelocity = "v_{a}"' for a in "xy")
    scenario = tmp_path / "rigid3.toml"
    scenario.write_text(f'schema = "hilservo-scenario/1"\nname = "rigid3"\n[plant]\nfmu = "RigidTable3.fmu"\n'
                        f'[plant.parameters]\nJ_x = {J["x"]}\nB_x = {B["x"]}\nJ_y = {J["y"]}\nB_y = {B["y"]}\n{axes}\n')
    assert load_scenario(scenario).plant.fmi_version == "3.0"
    s, fmu = direct_in_a_process(scenario, tmp_path / "run")
    assert s["completed"]
    _, rigid = run_direct_signals(ControllerConfig(), rigid_twin())
    for name in COUNTS:
        np.testing.assert_array_equal(fmu[:, INDEX[name]], rigid[:, INDEX[name]], err_msg=name)


def _faulty_fmu(folder: Path) -> Path:
    """tests/fmus/faulty_table.py built into an FMU by PythonFMU's own builder."""
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(FAULTY_SOURCE), "-d", str(folder)],
                   check=True, capture_output=True)
    return folder / "FaultyTable.fmu"


def _faulty_scenario(folder: Path, mode: int, fail_at_s: float = 0.5) -> Path:
    path = folder / f"faulty{mode}.toml"
    path.write_text(f'''schema = "hilservo-scenario/1"
name = "faulty"
[plant]
fmu = "{_faulty_fmu(folder).name}"
[plant.parameters]
fail_at_s = {fail_at_s}
mode = {float(mode)}
[plant.axes.x]
input = "f0"
position = "x0"
[plant.axes.y]
input = "f1"
position = "x1"
''')
    return path


@pytest.mark.parametrize("mode,why", [(1, "output x position is nan"), (2, "doStep at t = 0.5")])
def test_an_fmu_that_fails_mid_run_faults_the_drive_with_plant_model_and_says_why(tmp_path, mode, why):
    s, _ = direct_in_a_process(_faulty_scenario(tmp_path, mode), tmp_path / "run")
    assert not s["completed"] and "PLANT_MODEL" in s["stop_reason"] and why in s["stop_reason"], s["stop_reason"]
    assert 1240 <= s["timing"]["cycles"] <= 1260  # it ran, then stopped at 0.5 s (1250 cycles): no hang


def test_firmware_sim_reports_the_fmus_failure_and_writes_truth_whole(tmp_path, local_bus):
    from hilservo.verify.faults import _Rig

    scenario = _faulty_scenario(tmp_path, 2, fail_at_s=0.3)
    with _Rig(local_bus, tmp_path, ["--scenario", str(scenario)], Pacing.LOCKSTEP) as rig:
        ctl = rig.controller(["--seconds", "2"], wait=False)
        out, err = ctl.communicate(timeout=120)
    assert "PLANT_MODEL" in out, (out, err)
    report = json.loads(rig.drive_stdout.split("firmware-sim: stopped ", 1)[1].splitlines()[0])
    assert report["fault"]["reason"] == "PLANT_MODEL" and "doStep at t = 0.3" in report["fault"]["plant_error"]
    rows = (tmp_path / "truth.csv").read_text().splitlines()
    assert rows[-1].count(",") == rows[0].count(",") and "FAULT" in rows[-1]  # every row whole, the last a FAULT


def _rezip(src: Path, dst: Path, edit) -> Path:
    """``src`` copied to ``dst`` with each member passed through ``edit(name, data)`` (None drops it)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = edit(item.filename, zin.read(item.filename))
            if data is not None:
                zout.writestr(item, data)
    return dst


def _description(edit):
    return lambda name, data: edit(data) if name == "modelDescription.xml" else data


BAD_FMUS = {
    "missing": (lambda src, dst: dst, "no such file"),
    "not a zip": (lambda src, dst: (dst.write_text("not an archive"), dst)[1], "not a zip archive"),
    "no description": (lambda src, dst: _rezip(src, dst, lambda n, d: None if n == "modelDescription.xml" else d),
                       "no modelDescription.xml"),
    "FMI 1.0": (lambda src, dst: _rezip(src, dst, _description(lambda d: d.replace(b'fmiVersion="2.0"',
                                                                                    b'fmiVersion="1.0"'))),
                "FMI 1.0"),
    "model exchange only": (
        lambda src, dst: _rezip(src, dst, _description(
            lambda d: d.replace(b"<CoSimulation ", b"<ModelExchange ").replace(b'canHandleVariableCommunicationStep'
                                                                                b'Size="true" ', b""))),
        "model exchange only"),
    "no linux binary": (lambda src, dst: _rezip(src, dst, lambda n, d: None if n.startswith("binaries/linux64")
                                                else d), "no binary for linux64 (it has: win64)"),
}


@pytest.mark.parametrize("case", BAD_FMUS)
def test_a_file_that_is_no_usable_fmu_is_one_line_naming_why(tmp_path, case):
    make, says = BAD_FMUS[case]
    fmu = make(oscillator_fmu(), tmp_path / "machine.fmu")
    with pytest.raises(ConfigError, match="plant") as err:
        load_scenario(oscillator_scenario(tmp_path, fmu))
    assert says in str(err.value) and "\n" not in str(err.value), str(err.value)


BAD_MAPPINGS = {
    "unknown input": ('input = "f[0]"', 'input = "force[0]"', "has no such variable (nearest: f[0]"),
    "input is an output": ('input = "f[0]"', 'input = "x[3]"', "is 'output', need input"),
    "unknown parameter": ('"m[0]" = 1.0', '"mass[0]" = 1.0', "no such variable (nearest: m[0]"),
    "parameter of the wrong type": ('"m[0]" = 1.0', '"m[0]" = "heavy"', "is of type Real, need a finite number"),
    "unknown key": ('position = "x[0]"', 'position = "x[0]"\nposition_to_mm = 1.0', "unknown key"),
    "no axis y": ('[plant.axes.y]', '[plant.axes.z]', "need x and y"),
}


@pytest.mark.parametrize("case", BAD_MAPPINGS)
def test_a_mapping_the_fmu_does_not_have_is_one_line_with_the_nearest_names(tmp_path, case):
    old, new, says = BAD_MAPPINGS[case]
    path = oscillator_scenario(tmp_path)
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert says in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_with_an_fmu_axes_keep_the_drives_parts_and_refuse_the_physics(tmp_path):
    ok = load_scenario(oscillator_scenario(tmp_path, axes="[axes.x]\namplifier_lag_s = 0.00025\ntravel_max_m = 0.5"))
    assert ok.plant.axes[0].amplifier_lag_s == 0.00025 and ok.travel_m[0] == (-1.0, 0.5)
    with pytest.raises(ConfigError, match=r"axes\.x\.inertia_v_per_m_s2: the FMU of \[plant\] is the physics"):
        load_scenario(oscillator_scenario(tmp_path, axes="[axes.x]\ninertia_v_per_m_s2 = 0.5"))
    with pytest.raises(ConfigError, match="needs the machine's true parameters, but its physics is the FMU"):
        ok.true_axes("designing laws from the machine")


def test_the_command_line_says_it_in_one_line_and_starts_nothing(tmp_path):
    path = oscillator_scenario(tmp_path)
    path.write_text(path.read_text().replace('input = "f[0]"', 'input = "f0"'))
    for cmd in (["firmware_sim", "--scenario", str(path)], ["hilservo", "direct", "--scenario", str(path)]):
        r = subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "has no such variable (nearest: f[0]" in r.stderr


def test_the_plant_bench_measures_all_three_side_by_side():
    """hilservo bench --plant's parts (no speed is asserted: figures are the bench's, not the suite's)."""
    from hilservo.verify.bench_plant import bench_plant, format_bench_plant

    r = bench_plant(rounds=1, periods=50)
    assert set(r["plants"]) == {"built-in", "exported FMU", "third-party FMU"}
    assert all("error" not in p and p["doStep"]["p50_us"] > 0 for p in r["plants"].values()), r
    assert {"set", "get"} <= set(r["plants"]["third-party FMU"]) and "set" not in r["plants"]["built-in"]
    assert "third-party FMU" in format_bench_plant(r)


def test_auto_runs_paced_for_an_fmu_dearer_than_its_share_of_the_period(tmp_path, monkeypatch):
    """The demo's auto on a host that holds the period: the crane FMU (about 1 ms a step, set alone half a
    millisecond) is the drive's own lateness in strict real time, so it runs paced and says why."""
    from firmware_sim import plant_cost
    from hilservo.rig import runs
    from hilservo.rt import hostprobe

    monkeypatch.setattr(hostprobe, "measure", lambda *a, **k: {"holds_period": True, "others_busy_cpus": 0.0,
                                                                "verdict": "the host holds 0.4 ms"})
    pacing, host = runs.choose_mode(scenario=oscillator_scenario(tmp_path))
    assert pacing is Pacing.PACED and host["chosen_mode"] == "paced"
    assert host["plant_step_us"]["p99_us"] > plant_cost.BUDGET_SHARE * 400, host
    assert "the plant FMU costs" in host["verdict"] and host["verdict"].endswith(": running paced"), host
    assert runs.choose_mode(scenario=None)[0] is Pacing.REALTIME  # the same host, the built-in plant
    assert plant_cost.within_budget({"period_us": 400.0, "p99_us": 200.0})
    assert not plant_cost.within_budget({"period_us": 400.0, "p99_us": 201.0})
    assert not plant_cost.within_budget({"error": "no [plant] FMU to measure"})


def test_a_plant_that_cannot_be_timed_is_one_line(tmp_path):
    from firmware_sim import plant_cost

    assert plant_cost.measure_apart(tmp_path / "nope.toml") == {"error": f"plant cost: {tmp_path / 'nope.toml'}: "
                                                                         "no such file"}


JUDGE = """import json, sys
from pathlib import Path
from firmware_sim.scenario import load_scenario
from hilservo.rig.experiment import ControllerConfig
from hilservo.shared.pacing import Pacing
from hilservo.verify import records
j = records.judge_demo(Path(sys.argv[1]), ControllerConfig(), Pacing.PACED, scenario=load_scenario(sys.argv[2]))
print(json.dumps({"problems": j.problems, "record": j.figures["twin_with_the_runs_record"]}))
"""


@pytest.mark.host
@pytest.mark.slow
def test_paced_with_an_fmu_slower_than_the_period_is_waited_for_and_exact(local_bus, tmp_path):
    """The crane FMU costs about three periods a step: paced, the controller waits for each reply instead of
    calling it a miss (before, every other cycle was one), the drive sets the rig's pace, and the run is its
    twin meeting the run's record (its misses, if the host made any, and each command's round trip), command
    for command; judged in a process of its own, as every FMU here is loaded."""
    path = oscillator_scenario(tmp_path)
    out = tmp_path / "paced"
    r = subprocess.run([sys.executable, "-m", "hilservo", "demo", "--clock", "paced", "--scenario", str(path),
                        "--out", str(out), *local_bus.cli_args()], capture_output=True, text=True, timeout=600)
    s = json.loads((out / "summary.json").read_text())
    t = s["timing"]
    assert s["completed"], (s["stop_reason"], t, r.stderr)
    # a command later than the period is a miss, the previous one held: on a busy host the misses alone
    # (7-25 % of the cycles in three runs) can saturate a law, so "stable" is asked only of a run without
    # them; with them the run must be what its twin with the same misses is, command for command (below)
    assert s["stable"] or t["deadline_misses"] > 0, (s["stability"], t)
    assert t["drive_paced_cycles"] > t["cycles"] / 2, t  # the drive answered later than the period
    judged = subprocess.run([sys.executable, "-c", JUDGE, str(out), str(path)], capture_output=True, text=True,
                            timeout=600)
    assert judged.returncode == 0, judged.stderr
    verdict = json.loads(judged.stdout.strip().splitlines()[-1])
    assert verdict["problems"] == [] and verdict["record"]["round_trips"], verdict
    print(f"paced crane FMU: {t['cycles'] - t['cycles_with_encoder']} cycles without counts, "
          f"{t.get('deadline_misses')} commands late, realtime factor {t['realtime_factor']}")


@pytest.mark.slow
def test_the_third_party_fmu_is_identified_and_the_laws_designed_from_it_track_the_circle(tmp_path):
    """crane-fmu's oscillator as the paper's rigid table, identified over its own program: J and B within the
    issue's 5 %, and friction, a table share (so a resonance) and the lag each "none", as the FMU has none;
    the laws designed from that track the circle better than the paper's, which push against friction the
    FMU does not have (in a process of its own, as every FMU here)."""
    path = oscillator_scenario(tmp_path)
    out = tmp_path / "identified"
    r = subprocess.run([sys.executable, "-m", "hilservo", "identify", "--direct", str(path), "--out", str(out),
                        "--verify"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout, r.stderr)
    found = json.loads((out / "identification.json").read_text())["axes"]
    for axis in "xy":
        a = found[axis]
        assert abs(a["inertia"]["value"] / J[axis] - 1) < 0.05 and abs(a["damping"]["value"] / B[axis] - 1) < 0.05, a
        none = {k for k, e in a.items() if isinstance(e, dict) and e.get("none")}
        assert none == {"coulomb", "stiction", "amplifier_lag_s", "table_fraction", "resonance_hz",
                        "resonance_damping"}, none
    rows = json.loads((out / "verify.json").read_text())
    assert all(all(row["stable"]) and max(row["ratio"]) < 1.0 for row in rows.values()), rows
