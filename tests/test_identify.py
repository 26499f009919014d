"""``hilservo identify``: the machine found from the encoder counts alone, against machines whose truth is
known (paper_xy and five it has not seen), in-process, over the bus (DBC and CiA 402, lockstep and paced),
the laws designed from it, and the envelope."""

import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.scenario import builtin_scenario_path, load_scenario, parse_scenario
from hilservo.ident.estimate import IdentificationError
from hilservo.ident.program import Program
from hilservo.ident.session import identify_bus, identify_direct, verify_bus, verify_direct
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.processes import start_drive
from hilservo.shared.pacing import Pacing
from hilservo.shared.profiles import Profile
from hilservo.shared.schema import load_toml
from hilservo.verify import records

ROOT = Path(__file__).resolve().parents[1]
UNSEEN = ("unseen_heavy", "unseen_sticky", "unseen_soft", "unseen_stiff")
# the bounds, in per cent of the true value
BOUNDS = {"inertia": 5, "damping": 5, "coulomb": 15, "stiction": 15, "resonance_hz": 5, "amplifier_lag_s": 30}


def truth(scenario, i: int) -> dict:
    p = scenario.axes[i]
    return {"inertia": p.inertia, "damping": p.damping, "coulomb": p.coulomb, "stiction": p.stiction,
            "strengthening": p.strengthening_v, "strengthening_speed": p.strengthening_speed_m_s,
            "table_fraction": p.table_fraction, "resonance_hz": p.resonance_hz,
            "resonance_damping": p.resonance_damping, "amplifier_lag_s": p.amplifier_lag_s}




def gap_mask(cycles: int, singles: int, bursts: int, burst_cycles: int, seed: int) -> frozenset[int]:
    """Cycles whose measurement is lost, as a busy or paused host loses them over the bus: ``singles`` alone,
    ``bursts`` runs of ``burst_cycles`` (a 10 ms pause is 25), drawn with ``seed``, none in the first 100."""
    rng = random.Random(seed)
    lost = set(rng.sample(range(100, cycles), singles))
    for _ in range(bursts):
        start = rng.randrange(100, cycles - burst_cycles)
        lost.update(range(start, start + burst_cycles))
    return frozenset(lost)


def misses(result: dict, scenario, bounds: dict | None = None) -> list[str]:
    """Every estimate outside the issue's bound or outside its own interval, said as a line; with ``bounds``,
    only those values and only their bounds."""
    bad = []
    for i, axis in enumerate(("x", "y")):
        for key, true in truth(scenario, i).items():
            e = result["axes"][axis][key]
            err = 100 * (e["value"] / true - 1)
            wrong = (abs(err) > bounds[key] if key in bounds else False) if bounds else (
                abs(e["value"] - true) > e["uncertainty"] or abs(err) > BOUNDS.get(key, 100))
            if wrong:
                bad.append(f"{axis} {key}: {e['value']:.5g} +- {e['uncertainty']:.2g}, true {true:.5g} ({err:+.2f} %)")
    return bad


@pytest.mark.figures
@pytest.mark.parametrize("name", ("paper_xy", *UNSEEN))
def test_each_machine_is_found_within_the_bounds_and_its_own_intervals(name, tmp_path):
    scenario = load_scenario(builtin_scenario_path(name))
    r = identify_direct(scenario, Program(), tmp_path)
    assert misses(r, scenario) == []
    # identified.toml is a scenario: firmware-sim can run the machine found
    found = parse_scenario(load_toml(tmp_path / "identified.toml"))
    assert found.axes[0].inertia == pytest.approx(r["axes"]["x"]["inertia"]["value"], rel=1e-5)
    assert json.loads((tmp_path / "identification.json").read_text())["travel_used_mm"] < 40
    assert (tmp_path / "bode.png").stat().st_size > 20_000


def test_a_machine_without_friction_resonance_or_lag_is_found_to_have_none(tmp_path):
    """The paper's J and B on a rigid, frictionless axis without amplifier lag: J and B within their bounds,
    and friction, the table's share (so its resonance) and the lag each "none": written as 0, judged by an
    absolute bound, where their share of a value that is not there refused the machine before. The laws
    designed from it track the circle better than the paper's, whose friction compensation pushes against
    friction that is not there."""
    from hilservo.ident import family
    from hilservo.ident.analysis import NONE_BELOW, RIGID_ONLY

    scenario = parse_scenario({"schema": "hilservo-scenario/1", "name": "bare", "axes": {
        a: {"inertia_v_per_m_s2": j, "damping_v_per_m_s": b} for a, (j, b) in
        {"x": (0.58522, 32.385), "y": (0.7216, 32.19)}.items()}})
    r = identify_direct(scenario, Program(), tmp_path)
    for i, axis in enumerate(("x", "y")):
        a = r["axes"][axis]
        assert abs(a["inertia"]["value"] / scenario.axes[i].inertia - 1) < 0.05, a["inertia"]
        assert abs(a["damping"]["value"] / scenario.axes[i].damping - 1) < 0.05, a["damping"]
        none = {k for k, e in a.items() if isinstance(e, dict) and e.get("none")}
        assert none == {*NONE_BELOW, *RIGID_ONLY} and a["fit"]["rigid"], none
    found = parse_scenario(load_toml(tmp_path / "identified.toml"))
    assert all(p.coulomb == p.stiction == p.table_fraction == p.amplifier_lag_s == 0.0 for p in found.axes)
    judged = family.judge(r, scenario)
    assert all(v["verdict"] == "within" for axis in judged.values() for v in axis.values()), judged
    rows = verify_direct(r, scenario)
    assert all(max(row["ratio"]) < 1.0 and all(row["stable"]) for row in rows.values()), rows


def test_on_machines_unlike_the_papers_every_value_written_is_within_its_tolerance_or_nothing_is(tmp_path):
    """The first five of the seeded family of issue 29 (tools/identify-family --family 20 --seed 29 runs all):
    resonances of 19-139 Hz, lags of 0.13-1.8 ms, J and B from x0.32 to x2.99. Each identification writes
    values within the issue-19 tolerances of the truth, or refuses and says why (a fit the model does not
    explain, an interval too wide, a run that stopped); among them some are written, so the check can fail."""
    from hilservo.ident import family

    judged, written = [], 0
    for m in family.draw(5, 29):
        try:
            r = identify_direct(m.scenario, Program(), tmp_path / m.name)
        except IdentificationError as exc:
            assert str(exc).startswith(("not determined: ", "the identification run stopped: ")), str(exc)
            assert not (tmp_path / m.name / "identified.toml").exists()
            judged.append(family.judge(None, m.scenario))
            continue
        written += 1
        judged.append(family.judge(r, m.scenario))
    counts = family.tally(judged)
    assert all(c["wrong"] == 0 for c in counts.values()), counts
    assert written >= 2 and counts["inertia"]["refused"] >= 2, counts  # both outcomes occur in these five


def test_the_light_machine_is_refused_for_its_lags_interval_not_for_its_value(tmp_path):
    """unseen_light: its lag found 1 % off, but with an interval of 34 % (the fit's reduced chi-square of 12
    widens every interval), beyond the 30 % a written lag must hold: refused, and the reason names it."""
    scenario = load_scenario(builtin_scenario_path("unseen_light"))
    with pytest.raises(IdentificationError, match=r"not determined: y amplifier_lag_s 0\.000148\d \+- 5e-05"):
        identify_direct(scenario, Program(), tmp_path)
    found = json.loads((tmp_path / "identification.json").read_text())["axes"]["y"]["amplifier_lag_s"]
    assert abs(found["value"] / 150e-6 - 1) < 0.05 and found["uncertainty"] / found["value"] > 0.30
    assert not (tmp_path / "identified.toml").exists()


def test_the_laws_designed_from_it_track_the_circle_as_the_hand_derived_ones_do():
    scenario = load_scenario(builtin_scenario_path("paper_xy"))
    import tempfile

    r = identify_direct(scenario, Program(), Path(tempfile.mkdtemp()))
    rows = verify_direct(r, scenario)
    for law, row in rows.items():
        assert all(row["stable"]), law
        assert max(row["ratio"]) <= 1.2, (law, row)


def test_a_small_multisine_widens_the_intervals_and_they_still_cover_the_truth(tmp_path):
    """A multisine at a tenth of the default puts its high lines near the encoder's quantisation: the
    intervals are wider, and still cover the truth (lines within the noise are left out)."""
    scenario = load_scenario(builtin_scenario_path("paper_xy"))
    r = identify_direct(scenario, Program(amplitude=0.1), tmp_path)
    full = identify_direct(scenario, Program(), tmp_path / "full")
    assert misses(r, scenario) == []
    assert r["axes"]["x"]["amplifier_lag_s"]["uncertainty"] > full["axes"]["x"]["amplifier_lag_s"]["uncertainty"]


def test_leaving_the_envelope_stops_the_run_with_the_reason(tmp_path):
    """An 8 V push for 50 ms the identification did not ask for (a scenario event): the axis runs away, the
    run stops at once with the reason (the loop's following error, or the law's speed limit) and the drive
    is faulted or disabled; nothing is identified from it."""
    sc = load_toml(builtin_scenario_path("paper_xy"))
    sc["events"] = [{"at_s": 2.0, "until_s": 2.05, "axis": "x", "kind": "amplifier_input", "signal_v": 8.0}]
    with pytest.raises(IdentificationError, match=r"the identification run stopped: (following error "
                                                  r"[+-]\d\.\d+ mm on x at cycle \d+ .*drive faulted|"
                                                  r".*EnvelopeExceeded: x .*disabled)"):
        identify_direct(parse_scenario(sc), Program(), tmp_path)
    assert not (tmp_path / "identified.toml").exists()


def test_the_law_keeps_its_travel_window_and_its_speed_limit():
    from hilservo.ident.program import OVERSPEED_CYCLES, EnvelopeExceeded, IdentificationAxis

    p = Program()
    traj, _, _ = p.build()
    law = IdentificationAxis(p, traj.pos[0].copy(), traj.vel[0].copy(), "x")
    with pytest.raises(EnvelopeExceeded, match=r"x at \+40\.001 mm left its travel window of \+-40 mm"):
        law.step(100, 0.040001, 0.0)
    law.reset()
    for k in range(OVERSPEED_CYCLES - 1):  # a late SYNC's stretched difference, for a few cycles: carry on
        law.step(100 + k, 0.0, 0.07)
    law.step(200, 0.0, 0.0)
    for k in range(OVERSPEED_CYCLES - 1):
        law.step(300 + k, 0.0, -0.07)
    with pytest.raises(EnvelopeExceeded, match=r"x at -70\.0 mm/s exceeded 64\.0 mm/s for 10 cycles"):
        law.step(400, 0.0, -0.07)


def test_a_schedule_that_needs_more_travel_than_allowed_is_one_line_before_anything_moves():
    out = subprocess.run([sys.executable, "-m", "hilservo", "identify", "--direct", "paper_xy", "--travel-mm", "20"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0, out.stderr
    assert "the schedule needs 32.8 mm of travel, more than travel_m = 20 mm" in out.stderr


GAP_SEED = 20261220
PROGRAM_CYCLES = Program().build()[0].cycles


@pytest.mark.parametrize("name", ("paper_xy", "unseen_heavy"))
def test_measurements_lost_as_a_busy_host_loses_them_leave_every_value_within_the_bounds(name, tmp_path):
    """160 lost measurements (60 alone, four 10 ms bursts: what a busy CPU beside a paced run leaves), seeded:
    every value within the issue's bounds and its own interval, as without them."""
    scenario = load_scenario(builtin_scenario_path(name))
    gaps = gap_mask(PROGRAM_CYCLES, 60, 4, 25, GAP_SEED)
    r = identify_direct(scenario, Program(), tmp_path, gaps=gaps)
    assert misses(r, scenario) == []
    assert max(a["fit"]["cycles_filled"] for a in r["axes"].values()) > 0  # the gaps reached the fit


def test_gaps_that_leave_a_value_undetermined_are_refused_and_nothing_is_written(tmp_path):
    """150 singles and four bursts, seeded: x's damping is then known to +-7.5 % and y's to +-15 %, wider than
    the 5 % bound: the identification says so and writes no identified.toml for a law to be designed from."""
    scenario = load_scenario(builtin_scenario_path("unseen_heavy"))
    gaps = gap_mask(PROGRAM_CYCLES, 150, 4, 25, GAP_SEED)
    refusal = r"not determined: x damping .*; y damping .* cycles without a measurement"
    with pytest.raises(IdentificationError, match=refusal):
        identify_direct(scenario, Program(), tmp_path, gaps=gaps)
    assert (tmp_path / "identification.json").exists() and not (tmp_path / "identified.toml").exists()


def test_no_drive_on_the_bus_is_one_clear_line(local_bus, tmp_path):
    out = subprocess.run([sys.executable, "-m", "hilservo", "identify", "--mode", "lockstep", "--out", str(tmp_path),
                          "--start-timeout-s", "1", *local_bus.cli_args()], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0, out.stderr
    assert "no drive answered ENABLE within 1 s (is firmware-sim running on this bus?)" in out.stderr


@pytest.mark.slow
@pytest.mark.parametrize("profile, pacing", [("dbc", Pacing.LOCKSTEP), ("cia402", Pacing.LOCKSTEP),
                                             pytest.param("dbc", Pacing.PACED, marks=pytest.mark.host)])
def test_over_the_bus_against_firmware_sim(profile, pacing, local_bus, tmp_path):
    """A machine it has not seen, in a separate firmware-sim process, identified over the bus; once, with the
    issue's bounds. Paced, the host decides which cycles lose their counts or their command and when each
    command acts: the run is then judged against its twin, the same program direct meeting the run's record
    (those misses, and every command's round trip on the drive's record), which the run must equal count for
    count, estimate for estimate, refusal for refusal; what the gaps alone do is tested above, seeded."""
    name = "unseen_heavy"
    prof = Profile.parse(profile)
    scenario = load_scenario(builtin_scenario_path(name))
    truth = tmp_path / "truth.csv"
    drive = start_drive(local_bus, str(builtin_scenario_path(name)), pacing, truth, None, prof.drive_args())
    stopped, refusal = None, None
    try:
        try:
            r = identify_bus(local_bus, Program(), pacing, tmp_path, prof)
        except IdentificationError as refused:
            if pacing is not Pacing.PACED or "the identification run stopped" in str(refused):
                raise  # a paced run waits out the host's pauses: it ends, whole, and only its analysis may refuse
            refusal = refused
        if profile == "dbc" and pacing is Pacing.LOCKSTEP:  # --verify over the bus, against the same drive
            rows = verify_bus(r, local_bus, pacing, tmp_path / "verify", prof, laws=("arc",))
            assert max(rows["arc"]["ratio"]) <= 1.2 and all(rows["arc"]["stable"]), rows
        if pacing is Pacing.PACED:
            stopped = drive.stop()  # its truth.csv whole
            run_twin(tmp_path, scenario, prof, refusal)
    finally:
        code, _, err = stopped or drive.stop()
        assert "Traceback" not in err, err
    if refusal is None:  # every value within the bound; lockstep, within its own interval too
        assert misses(r, scenario, BOUNDS if pacing is Pacing.PACED else None) == [], (r["command_delay_s"], r["mode"])
        assert r["profile"] == profile and (tmp_path / "run" / "bus.log").stat().st_size > 1_000_000


def run_twin(out: Path, scenario, prof: Profile, refusal: IdentificationError | None) -> None:
    """The paced run in ``out`` against its twin: the same signals, the same estimates, the same verdict."""
    found = json.loads((out / "identification.json").read_text())
    lost, held, delays = records.run_record(out / "run", out / "truth.csv", prof)
    # each cycle has its command's round trip on record, or is a miss
    assert sorted([*delays, *lost, *held]) == list(range(len(SignalLog.load(out / "run" / "signals.npy"))))
    try:  # its drive trips no watchdog the run's did not: a run of SYNCs served late is not the controller's
        identify_direct(records.without_watchdog(scenario), Program(), out / "twin", prof, gaps=lost, held=held,
                        delays=delays, delay_s=found["command_delay_s"],
                        delay_uncertainty_s=found["command_delay_uncertainty_s"])
        twin_refusal = None
    except IdentificationError as refused:
        twin_refusal = refused
    assert str(twin_refusal) .replace(str(out / "twin"), "") == str(refusal).replace(str(out), ""), (refusal,
                                                                                                   twin_refusal)
    run, twin = SignalLog.load(out / "run" / "signals.npy"), SignalLog.load(out / "twin" / "run" / "signals.npy")
    for column in ("x_count", "y_count", "u_x_v", "u_y_v", "enc_ok"):
        a, b = run[:, INDEX[column]], twin[:, INDEX[column]]
        assert np.array_equal(a, b, equal_nan=True), (column, np.flatnonzero(~((a == b) | np.isnan(a)))[:5])
    assert json.loads((out / "twin" / "identification.json").read_text())["axes"] == found["axes"]
    print(f"paced: {len(lost)} cycles without counts, {len(held)} commands late; equal to its twin; {refusal}")


def test_an_experiment_takes_the_identified_file_as_its_nominal_model(tmp_path):
    from hilservo.rig.experiment import builtin_experiment_path, load_experiment
    from hilservo.shared.schema import ConfigError

    identify_direct(load_scenario(builtin_scenario_path("unseen_soft")), Program(), tmp_path)
    text = builtin_experiment_path(2).read_text().replace('scenario = "paper_xy"', 'scenario = "unseen_soft"')
    (tmp_path / "exp.toml").write_text(text.replace("[controller]\n", '[controller]\nmachine = "identified.toml"\n'))
    cfg = load_experiment(tmp_path / "exp.toml").controller_config("arc")
    found = json.loads((tmp_path / "identification.json").read_text())["axes"]
    assert cfg.nominal[0][0] == pytest.approx(found["x"]["inertia"]["value"], rel=1e-5)
    assert cfg.friction_v[1] == pytest.approx(found["y"]["stiction"]["value"], rel=1e-5)
    (tmp_path / "bad.toml").write_text(text.replace("[controller]\n", '[controller]\nmachine = "nope.toml"\n'))
    with pytest.raises(ConfigError, match=r"controller.machine = 'nope.toml': no such file"):
        load_experiment(tmp_path / "bad.toml")
