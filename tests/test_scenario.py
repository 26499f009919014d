import subprocess
import sys

import pytest

from firmware_sim.scenario import builtin_scenario_path, default_scenario, load_scenario
from hilservo.shared.schema import ConfigError

GOOD = builtin_scenario_path().read_text()


def write(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


def test_builtin_scenario_has_the_papers_values():
    sc = default_scenario()
    assert (sc.axes[0].inertia, sc.axes[0].damping) == (0.58522, 32.385)
    assert (sc.axes[1].inertia, sc.axes[1].damping) == (0.7216, 32.19)
    assert (sc.axes[0].stiction, sc.axes[1].stiction) == (0.22, 0.24)
    assert sc.period_s == 0.0004 and sc.encoder_resolution_m == (1e-6, 1e-6)


@pytest.mark.parametrize("old,new,words", [
    ("inertia_v_per_m_s2 = 0.58522", "inertia_v_per_m_s2 = -1", ["axes.x.inertia_v_per_m_s2", "out of range"]),
    ("inertia_v_per_m_s2 = 0.58522", "inertia_kg = 1", ["axes.x.inertia_kg", "unknown key"]),
    ("period_s = 0.0004", "period_s = \"fast\"", ["drive.period_s", "must be a number"]),
    ("clock = \"realtime\"", "clock = \"wall\"", ["drive.clock", "'realtime'"]),
    ("stiction_v = 0.22", "stiction_v = 0.1", ["axes.x.stiction_v", "coulomb_friction_v"]),
    ("[axes.y]", "[axes.z]", ["axes.z", "unknown axis"]),
    ("schema = \"hilservo-scenario/1\"", "schema = \"v2\"", ["schema"]),
])
def test_bad_values_give_one_line_errors_naming_the_key(tmp_path, old, new, words):
    assert old in GOOD
    with pytest.raises(ConfigError) as err:
        load_scenario(write(tmp_path, GOOD.replace(old, new, 1)))
    msg = str(err.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(write(tmp_path, "[drive\n"))
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "nope.toml")


def test_events_are_parsed_and_sorted(tmp_path):
    text = GOOD + '\n[[events]]\nat_s = 1.22\naxis = "both"\nkind = "cutting"\nforce_v = 0.1\n' \
                  'ripple_v = 0.05\nfrequency_hz = 466.7\n' \
                  '\n[[events]]\nat_s = 0.22\nuntil_s = 1.22\naxis = "x"\nkind = "disturbance"\nforce_v = 3.0\n'
    sc = load_scenario(write(tmp_path, text))
    assert [(e.at_s, e.axis, e.kind, e.value) for e in sc.events] == [
        (0.22, 0, "disturbance", 3.0), (1.22, 0, "cutting", 0.1), (1.22, 1, "cutting", 0.1)]
    assert sc.events[0].until_s == 1.22 and sc.events[1].frequency_hz == 466.7


@pytest.mark.parametrize("event,words", [
    ('kind = "load"\nforce_v = 1.0\ninertia_v_per_m_s2 = 1.0', "not a key of a load event"),
    ('kind = "disturbance"\nforce_v = 1.0\nuntil_s = 0.1', "must be after at_s"),
    ('kind = "cutting"\nripple_v = 1.0', "needs a positive frequency"),
    ('kind = "quake"', "'disturbance'"),
])
def test_bad_events(tmp_path, event, words):
    text = GOOD + f'\n[[events]]\nat_s = 0.5\naxis = "x"\n{event}\n'
    with pytest.raises(ConfigError, match=words):
        load_scenario(write(tmp_path, text))


def test_firmware_sim_reports_a_bad_scenario_in_one_line(tmp_path):
    bad = write(tmp_path, GOOD.replace("damping_v_per_m_s = 32.385", "damping_v_per_m_s = true"))
    out = subprocess.run([sys.executable, "-m", "firmware_sim", "--scenario", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "axes.x.damping_v_per_m_s" in lines[0]
