"""Paths from the user: G-code and CSV against their geometry and limits, their one-line errors, and the
shipped part with every controller."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilservo.motion import FeedLimits, load_path
from hilservo.motion.gcode import load_gcode
from hilservo.paper.tables import run_experiment
from hilservo.rig.experiment import builtin_experiment_path, load_experiment
from hilservo.shared.schema import ConfigError

ROOT = Path(__file__).resolve().parent.parent
POCKET = ROOT / "examples" / "pocket.nc"
T = 0.0004


def gcode(tmp_path, text, **kw):
    path = tmp_path / "part.nc"
    path.write_text(text)
    return load_gcode(path, T, FeedLimits(**kw) if kw else None)


def derivatives(traj):
    acc = np.diff(traj.vel, axis=1) / T
    return np.hypot(*traj.vel), np.hypot(*acc), np.hypot(*(np.diff(acc, axis=1) / T))


def test_the_part_keeps_its_feeds_and_the_acceleration_and_jerk_limits():
    traj = load_path(POCKET)
    speed, acc, jerk = derivatives(traj)
    assert speed.max() <= 10.0 / 60 + 1e-9  # the rapid feed
    assert acc.max() <= 1.5 * 1.001 and jerk.max() <= 30.0 * 1.05  # sampled: within a few per cent
    assert np.abs(traj.pos[:, -1]).max() < 1e-12 and np.all(traj.vel[:, -1] == 0)  # back at the start, at rest
    # the position is the integral of the velocity (consistent derivatives for the feedforward)
    integral = np.cumsum(traj.vel, axis=1) * T
    assert np.max(np.abs(integral[:, -1] - traj.pos[:, -1])) < 5e-5


def test_lines_and_arcs_follow_their_geometry(tmp_path):
    traj = gcode(tmp_path, "G21 G90\nG1 X10 F600\nG3 X20 Y10 I0 J10\nG2 X30 Y20 R10\nG4 P0.5\nG91 G1 Y-20\n")
    x, y = traj.pos * 1e3
    first_arc = (x > 10 + 1e-6) & (x < 20 - 1e-6) & (y < 10)
    assert np.allclose(np.hypot(x[first_arc] - 10, y[first_arc] - 10), 10, atol=1e-9)  # centre (10, 10)
    second = (x > 20 + 1e-6) & (x < 30 - 1e-6) & (y > 10)
    assert np.allclose(np.hypot(x[second] - 30, y[second] - 10), 10, atol=1e-9)  # R10 clockwise: centre (30, 10)
    assert np.allclose(traj.pos[:, -1] * 1e3, [30, 0])  # G91: 20 mm down from (30, 20)
    at_dwell = np.flatnonzero((np.abs(x - 30) < 1e-9) & (np.abs(y - 20) < 1e-9))
    assert (at_dwell[-1] - at_dwell[0]) * T == pytest.approx(0.5, abs=0.001)  # G4 P0.5 at rest
    speed = derivatives(traj)[0]
    assert speed.max() == pytest.approx(0.01, rel=1e-6)  # F600 = 10 mm/s


def test_inches_a_long_r_arc_and_a_full_circle(tmp_path):
    traj = gcode(tmp_path, "G20\nG1 X1 F60\n")
    assert traj.pos[0, -1] == pytest.approx(0.0254)
    long = gcode(tmp_path, "G1 X10 F600\nG3 X10 Y10 R-10\n")  # R < 0: the arc over 180 degrees
    x, y = long.pos * 1e3
    assert x.max() > 19.9 and long.pos[1, -1] == pytest.approx(0.01)
    full = gcode(tmp_path, "G2 X0 Y0 I5 J0 F600\n")
    x, y = full.pos * 1e3
    assert x.max() == pytest.approx(10.0, abs=1e-6) and abs(y).max() == pytest.approx(5.0, abs=1e-6)
    assert np.hypot(*full.pos[:, -1]) < 1e-12


@pytest.mark.parametrize("text,expect", [
    ("G21\nG1 X1 F100\nG18\n", "line 3: unsupported word G18"),
    ("G1 X1 F100\nG1 X2 Z-1\n", "line 2: unsupported word Z-1 (the rig has X and Y only)"),
    ("G1 X10 F100\nG3 X20 Y5 I0 J10\n", "line 2: I: the end point is not on the arc's circle"),
    ("G2 X30 Y0 R10 F100\n", "line 1: R10: the end point is not on the circle"),
    ("G1 X10\n", "line 1: G1 with no feed (F) given yet"),
    ("N5 G1 X10 F100 Q3\n", "line 1: unsupported word Q3"),
])
def test_a_bad_program_is_one_line_naming_the_line_and_the_word(tmp_path, text, expect):
    with pytest.raises(ConfigError) as exc:
        gcode(tmp_path, text)
    assert expect in str(exc.value) and "\n" not in str(exc.value) and "part.nc" in str(exc.value)


def test_a_bad_program_from_the_command_line(tmp_path):
    path = tmp_path / "bad.nc"
    path.write_text("G21 G90\nG1 X5 F1000\nG18 G1 X6\n")
    out = subprocess.run([sys.executable, "-m", "hilservo", "experiment", "--set", "2", "--controller", "pd",
                          "--path", str(path)], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.strip() == f"hilservo: error: {path}: line 3: unsupported word G18"


def test_csv_is_resampled_by_a_spline(tmp_path):
    t = np.linspace(0.0, 1.0, 101)  # 10 ms rows
    x = 0.01 * (1 - np.cos(2 * np.pi * t))
    path = tmp_path / "path.csv"
    path.write_text("t_s,x_m,y_m\n" + "".join(f"{a},{b},{0.5 * b}\n" for a, b in zip(t, x)))
    traj = load_path(path, T, dwell_s=0.1)
    k = int(round(0.3 / T))
    assert traj.pos[0, k] == pytest.approx(0.01 * (1 - math.cos(2 * math.pi * 0.3)), abs=1e-8)
    assert traj.vel[0, k] == pytest.approx(0.02 * math.pi * math.sin(2 * math.pi * 0.3), rel=1e-4)
    assert traj.pos[1, k] == pytest.approx(0.5 * traj.pos[0, k])
    assert traj.cycles == int(round(1.1 / T)) + 1


@pytest.mark.parametrize("rows,expect", [
    ("0,0,0\n0.1,0,0\n0.1,0.001,0\n0.3,0,0\n0.4,0,0\n", "row 4: t_s = 0.1 does not increase"),
    ("0,0,0\n0.1,0,0\n0.2,0.05,0\n0.3,0.05,0\n0.4,0.05,0\n", "the amplifiers give 10 V"),
    ("0,0,0\n0.1,x,0\n", "row 3: need three numbers"),
])
def test_a_bad_csv_is_one_line_naming_the_row(tmp_path, rows, expect):
    path = tmp_path / "path.csv"
    path.write_text("t_s,x_m,y_m\n" + rows)
    with pytest.raises(ConfigError) as exc:
        load_path(path)
    assert expect in str(exc.value) and "row " in str(exc.value)


def test_an_experiment_file_reads_its_path_relative_to_itself(tmp_path):
    (tmp_path / "part.nc").write_text(POCKET.read_text())
    text = builtin_experiment_path(2).read_text()
    text = text.replace('kind = "circle"', 'kind = "gcode"\nfile = "part.nc"\nmax_acc_m_s2 = 1.0')
    (tmp_path / "exp.toml").write_text(text.replace("radius_m = 0.02\n", "").replace("feed_m_per_min = 7.0\n", ""))
    exp = load_experiment(tmp_path / "exp.toml")
    assert exp.trajectory().name == "G-code part.nc" and derivatives(exp.trajectory())[1].max() <= 1.001
    (tmp_path / "part.nc").unlink()
    with pytest.raises(ConfigError, match=r"part\.nc: no such file"):
        load_experiment(tmp_path / "exp.toml")


@pytest.mark.parametrize("controller", ["pd", "dob", "arc"])
def test_the_shipped_part_runs_with_each_controller(controller):
    from hilservo.rig.experiment import builtin_experiment

    s = run_experiment(builtin_experiment(2), controller, traj=load_path(POCKET))
    assert s["completed"] and s["stable"], s["stability"]
    assert max(s["axes"][a]["e_max_um"] for a in "xy") < 15.0


@pytest.mark.figures
@pytest.mark.slow
def test_a_part_program_through_the_processes_is_bit_identical_to_direct(local_bus, tmp_path):
    """``hilservo demo --path`` in lockstep: firmware-sim and the bus carry a G-code path exactly as the
    in-process run does."""
    import json

    from hilservo.loop.signal_log import INDEX, SignalLog

    part = tmp_path / "small.nc"
    part.write_text("G21 G90\nG1 X5 F3000\nG3 X5 Y5 R2.5\nG2 X0 Y0 I-2.5 J-2.5\n")
    out = subprocess.run([sys.executable, "-m", "hilservo", "demo", "--mode", "lockstep", "--controller", "arc",
                          "--path", str(part), "--out", str(tmp_path / "bus"), *local_bus.cli_args()],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr + out.stdout
    direct = subprocess.run([sys.executable, "-m", "hilservo", "direct", "--controller", "arc", "--path", str(part),
                             "--out", str(tmp_path / "direct")], capture_output=True, text=True, timeout=300)
    assert direct.returncode == 0, direct.stderr
    a, b = SignalLog.load(tmp_path / "direct" / "signals.npy"), SignalLog.load(tmp_path / "bus" / "signals.npy")
    for col in ("x_count", "y_count", "u_x_v", "u_y_v"):
        np.testing.assert_array_equal(a[:, INDEX[col]], b[:, INDEX[col]], err_msg=col)
    assert json.loads((tmp_path / "bus" / "summary.json").read_text())["stable"]
    assert (tmp_path / "bus" / "errors.png").stat().st_size > 0


CLOSED = "G21 G90\nG1 X5 F3000\nG3 X5 Y5 R2.5\nG2 X0 Y0 I-2.5 J-2.5\n"  # back at the start, X0 Y0


def test_a_path_that_ends_where_it_starts_repeats_for_seconds_one_pass_a_row(tmp_path):
    """``--path`` with ``--seconds``: whole passes back to back, as the circle repeats; under ``--keep recent``
    a row of Section V-B's indexes for every pass, each pass's errors those of the first."""
    import json

    from hilservo.analysis.keep import read_passes

    part = tmp_path / "closed.nc"
    part.write_text(CLOSED)
    one = load_path(part, T).cycles
    out = subprocess.run([sys.executable, "-m", "hilservo", "direct", "--path", str(part), "--seconds", "2",
                          "--keep", "recent", "--out", str(tmp_path / "run")], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    passes = read_passes(tmp_path / "run" / "passes.csv")
    reps = -(-round(2 / T) // one)
    assert s["completed"] and s["timing"]["cycles"] == reps * one and reps >= 2
    assert len(passes) == reps and all(int(p["cycles"]) == one for p in passes)
    first, last = passes[0], passes[-1]
    assert abs(float(last["e_max_x_um"]) - float(first["e_max_x_um"])) <= 1.0, (first, last)


@pytest.mark.parametrize("command", ["direct", "run", "demo"])
def test_seconds_with_a_path_that_ends_elsewhere_is_one_line(tmp_path, command):
    part = tmp_path / "open.nc"
    part.write_text("G21 G90\nG1 X5 F3000\n")
    out = subprocess.run([sys.executable, "-m", "hilservo", command, "--path", str(part), "--seconds", "2",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert f"{part} ends 5 mm from where it starts" in out.stderr and not (tmp_path / "run").exists()
