"""The paper's experiments: files, the Section V claims on the rerun tables, and direct = lockstep."""

import json
import subprocess
import sys

import numpy as np
import pytest

from firmware_sim.milling import EndMill, MillingForce
from firmware_sim.scenario import default_scenario
from hilservo.loop.signal_log import SignalLog
from hilservo.motion.trajectory import tangent_circle
from hilservo.paper import published
from hilservo.paper.claims import check
from hilservo.paper.tables import run_experiment, run_table
from hilservo.rig.experiment import SETS, builtin_experiment, builtin_experiment_path, load_experiment
from hilservo.shared.pacing import Pacing
from hilservo.shared.schema import ConfigError


@pytest.fixture(scope="module")
def tables():
    return {n: run_table(n, progress=False) for n in (1, 2)}


def test_every_set_is_one_machine_plus_conditions():
    """No per-set retuning of the plant: every experiment runs the default machine's axes and drive."""
    base = default_scenario()
    for n in SETS:
        sc = builtin_experiment(n).scenario()
        assert sc.axes == base.axes and sc.period_s == base.period_s and sc.watchdog_periods == base.watchdog_periods
    assert {ev.kind for ev in builtin_experiment(3).scenario().events} == {"amplifier_input"}  # issue 10
    assert {ev.kind for ev in builtin_experiment(5).scenario().events} == {"load"}
    assert {ev.kind for ev in builtin_experiment(6).scenario().events} == {"milling"}


def test_set3_disturbance_follows_from_the_papers_pd_row():
    """(e_M Set 3 - e_M Set 2) * Kp with Kp = J_id wn^2."""
    events = {ev.axis: ev.value for ev in builtin_experiment(3).scenario().events}
    for i, a in enumerate("xy"):
        kp = (0.58522, 0.7216)[i] * 200**2
        expect = (published.TABLE_I[3]["pd"][f"e_{a}_max_um"] - published.TABLE_I[2]["pd"][f"e_{a}_max_um"]) * 1e-6 * kp
        assert events[i] == pytest.approx(expect, abs=0.01)


def test_section_v_qualitative_claims_hold(tables):
    results = check(tables)
    ordering = [r for r in results if "<" in r["claim"] or "unstable" in r["claim"] or "1.5x" in r["claim"]]
    assert len(ordering) == 6 + 8 + 2
    for r in ordering:
        assert r["met"], r


def test_the_papers_stable_rows_stay_stable_and_set8_dob_diverges(tables):
    """The growth test (issue 10) leaves every run the paper calls stable stable; Set 7 DOB is unstable
    (it stops at 1 mm); Set 8 DOB, "near unstable" in the paper, grows a mode under motion here: its
    envelope rises > 1/s over the last 0.5 s of the circle (repeated, it reaches 1 mm at 2.6 s)."""
    verdicts = {(n, c): s["stability"]["verdict"] for t in tables.values() for n, runs in t["sets"].items()
                for c, s in runs.items()}
    assert verdicts.pop(("7", "dob")) == "unstable"
    assert verdicts.pop(("8", "dob")) == "diverging"
    assert set(verdicts.values()) == {"stable"}, verdicts
    st = tables[2]["sets"]["8"]["dob"]["stability"]
    assert st["growth_per_s"] > 1.0 and "the last part of the motion" in st["reason"]


def test_a_growing_oscillation_is_diverging_although_it_is_still_under_1_mm(tmp_path):
    """DOB with 300 kg on the table: a 19 Hz mode grows 3 -> 13 -> 52 um over successive 0.5 s. The run
    completes under 1 mm and used to be called stable; the envelope's growth says it diverges."""
    path = tmp_path / "set5_300kg.toml"
    path.write_text(builtin_experiment_path(5).read_text().replace("mass_kg = 120.0", "mass_kg = 300.0"))
    s = run_experiment(load_experiment(path), "dob")
    assert s["completed"] and max(s["axes"][a]["e_max_um"] for a in "xy") < 1000.0
    assert s["stable"] is False and s["stability"]["verdict"] == "diverging"
    assert s["stability"]["growth_per_s"] > 2.0
    assert run_experiment(load_experiment(path), "arc")["stability"]["verdict"] == "stable"


def test_tolerance_claims_are_as_the_readme_reports(tables):
    """Every c_u, L2[u] and e_M cell within the issue's tolerance except the ones the README explains
    (Set 3's u is the paper's amplifier input; Set 7/8 ARC's J_hat converges; two e_M cells near 2x)."""
    failed = {r["claim"] for r in check(tables) if not r["met"]}
    explained = {f"Set 3 {c} {a}: L2[u] within 25 % of the paper's" for c in ("ARC", "DOB", "PD") for a in "xy"}
    explained |= {f"Set {n} ARC {a}: c_u within 30 % of the paper's" for n in (7, 8) for a in "xy"}
    explained |= {"Set 3 PD y: c_u within 30 % of the paper's", "Set 3 ARC y: e_M within a factor 2 of the paper's",
                  "Set 6 DOB x: e_M within a factor 2 of the paper's"}
    assert failed <= explained, failed - explained
    for r in check(tables):
        if "L2[u]" in r["claim"] and r["claim"].startswith("Set 3"):
            amp = float(r["detail"].split("amplifier input ")[1].split(" V")[0])
            ref = float(r["detail"].split(" vs ")[1].split(" V")[0])
            assert abs(amp / ref - 1) <= 0.25  # the amplifier's input matches the paper's L2[u]


def test_table_layout_and_json(tmp_path):
    out = subprocess.run([sys.executable, "-m", "hilservo", "table", "2", "--no-progress", "--json",
                          str(tmp_path / "t2.json"), "--out", str(tmp_path / "runs")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "TABLE II  PERFORMANCE INDEXES" in out.stdout
    assert "unstable (unstable)" in out.stdout  # Set 7, DOB, as the paper prints it
    assert " div (23.1)" in out.stdout and "Set 8 DOB div = diverging (not stable): " in out.stdout
    data = json.loads((tmp_path / "t2.json").read_text())
    assert set(data["sets"]) == {"4", "5", "6", "7", "8"}
    assert data["sets"]["7"]["dob"]["stable"] is False and data["sets"]["7"]["arc"]["stable"] is True
    assert data["sets"]["8"]["dob"]["paper"]["e_y_max_um"] == 53.8
    for n in (4, 5, 6, 7, 8):
        assert (tmp_path / "runs" / f"set{n}.png").stat().st_size > 10000
    assert (tmp_path / "runs" / "set7_jhat.png").exists()


def test_direct_and_lockstep_give_bit_identical_logs(tmp_path, local_bus):
    """Set 6 (milling forces, Fig. 9 path) with ARC, in-process and through firmware-sim over the bus."""
    exp = builtin_experiment(6)
    direct = run_experiment(exp, "arc", None, tmp_path / "direct")
    bus = run_experiment(exp, "arc", Pacing.LOCKSTEP, tmp_path / "lockstep", local_bus)
    assert bus["completed"] and bus["timing"]["deadline_misses"] == 0
    a = SignalLog.load(tmp_path / "direct" / "signals.npy")
    b = SignalLog.load(tmp_path / "lockstep" / "signals.npy")
    cols = [i for i in range(a.shape[1]) if i not in (14, 15, 16)]  # timing columns differ by nature
    assert np.array_equal(a[:, cols], b[:, cols], equal_nan=True)
    assert bus["axes"] == direct["axes"]


def test_bad_experiment_files_give_one_line_errors(tmp_path):
    good = builtin_experiment_path(7).read_text()
    cases = [
        (good.replace("gamma_j = [7500.0, 7000.0]", "gamma_j = 7500.0"), "controller.arc.gamma_j"),
        (good.replace("kind = \"circle\"", "kind = \"square\""), "trajectory.kind"),
        (good.replace("[controller]", "[controller]\nspeed = 3"), "controller.speed: unknown key"),
        (good.replace('scenario = "paper_xy"', 'scenario = "nope"'), "no such built-in scenario"),
        (good.replace("j_bounds_ratio = [0.333333333333, 1.0]", "j_bounds_ratio = [0.5, 1.0]"),
         "must contain the nominal_inertia_ratio"),
        # defects of issue 10: ramps that do not fit in one turn (was a ValueError traceback from
        # trajectory.py), and a top-level key's message (was "bad.toml.axes")
        (good.replace("feed_m_per_min = 7.0", "feed_m_per_min = 30.0"),
         "bad.toml: trajectory.ramp_s = 0.26: the two ramps do not fit in one turn at feed_m_per_min = 30"),
        (good.replace("feed_m_per_min = 7.0", "feed_m_per_min = 7.0\nramp_s = 5"),
         "trajectory.ramp_s = 5: the two ramps do not fit in one turn"),
        (good + "\n[axes.x]\ninertia_v_per_m_s2 = 1.0\n", "bad.toml: axes: unknown key"),
    ]
    for text, expect in cases:
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_experiment(path)
        assert expect in str(exc.value) and "\n" not in str(exc.value)
    for text in (cases[0][0], cases[-3][0]):
        path.write_text(text)
        out = subprocess.run([sys.executable, "-m", "hilservo", "experiment", "--file", str(path), "--controller",
                              "arc"], capture_output=True, text=True)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_fig9_path_has_the_acceleration_jumps_of_section_v_d():
    traj = tangent_circle()
    acc = np.diff(traj.vel, axis=1) / traj.period_s
    jump = np.abs(np.diff(acc, axis=1))
    assert jump[0].max() == pytest.approx((7 / 60) ** 2 / 0.02, rel=0.01)  # X: 0 <-> feed^2 / radius
    assert jump[1].max() < 0.01  # Y stays smooth
    at = traj.t[1:-1][jump[0] > 0.3]
    assert at.min() == pytest.approx(0.35, abs=0.001) and at.max() == pytest.approx(1.427, abs=0.001)
    on_circle = (traj.t > 0.36) & (traj.t < 1.41)
    assert np.allclose(np.hypot(*traj.vel[:, on_circle]), 7 / 60, rtol=1e-9)


def test_milling_mean_force_is_altintas_closed_form():
    """Average forces per tooth period (Altintas, Manufacturing Automation, eq. 2.24)."""
    mill = EndMill()
    c = 0.1
    n, a = mill.flutes, mill.axial_depth_mm
    st, ex = np.pi - mill.engagement_rad, np.pi

    def fx(p):
        return n * a * c / (8 * np.pi) * (mill.k_tc * np.cos(2 * p) - mill.k_rc * (2 * p - np.sin(2 * p))) \
            + n * a / (2 * np.pi) * (-mill.k_te * np.sin(p) + mill.k_re * np.cos(p))

    def fy(p):
        return n * a * c / (8 * np.pi) * (mill.k_tc * (2 * p - np.sin(2 * p)) + mill.k_rc * np.cos(2 * p)) \
            - n * a / (2 * np.pi) * (mill.k_te * np.cos(p) + mill.k_re * np.sin(p))

    model = MillingForce(mill)
    mean = [model.series[0][i][0] + c * model.series[1][i][0] for i in range(2)]
    assert mean[0] == pytest.approx(fx(ex) - fx(st), rel=2e-3)
    assert mean[1] == pytest.approx(fy(ex) - fy(st), rel=2e-3)
    fx_t, fy_t = model.on_table(0.0, 0.0, 0.0)
    assert (fx_t, fy_t) == (0.0, 0.0)  # no cut at rest
