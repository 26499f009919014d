"""Run data in the formats measurement tools read: ``--log FILE.blf|.asc|.mf4`` through python-can's own
writers, read back with python-can and asammdf; ``hilservo export RUN --mf4`` opened with asammdf, the
controller's signals and the DBC-decoded frames named and in units."""

import json
import os
import subprocess
import sys

import can
import pytest


def hilservo(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hilservo", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    import random

    from conftest import worker_ports

    from hilservo.shared.transport import LOCAL_GROUP

    d = tmp_path_factory.mktemp("logged")
    ports = worker_ports()
    port = str(random.randint(ports.start, ports.stop - 1))
    res = hilservo("demo", "--mode", "lockstep", "--out", str(d / "run"), "--log", str(d / "run.blf"),
                   "--log", str(d / "run.asc"), "--log", str(d / "run.mf4"), "--interface", "udp_multicast",
                   "--channel", LOCAL_GROUP, "--port", port)
    assert res.returncode == 0, res.stdout + res.stderr
    return d, res.stdout


@pytest.mark.slow
def test_blf_asc_and_mf4_hold_every_frame_of_bus_log_and_mf4_its_signals(logged_run):
    d, stdout = logged_run
    reference = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(d / "run" / "bus.log"))]
    assert len(reference) > 3 * 3744  # SYNC, ENCODER, DAC_COMMAND a cycle, and the heartbeats
    for name, reader in (("run.blf", can.BLFReader), ("run.asc", can.ASCReader), ("run.mf4", can.MF4Reader)):
        frames = [(m.arbitration_id, bytes(m.data)) for m in reader(str(d / name))]
        assert frames == reference, name
        assert f"{d / name}: {len(reference)} frames" in stdout
    from asammdf import MDF

    with MDF(str(d / "run.mf4")) as mdf:  # beside the raw frames, the same frames decoded by the DBC
        volts, counts = mdf.get("DAC_COMMAND.x_voltage"), mdf.get("ENCODER.y_position")
        assert volts.unit == "V" and counts.unit == "count" and len(volts.samples) >= 3744
        assert abs(volts.samples).max() > 1.0


@pytest.mark.slow
def test_the_export_opens_in_asammdf_with_the_signals_named_and_in_units(logged_run, tmp_path):
    from asammdf import MDF

    d, _ = logged_run
    res = hilservo("export", str(d / "run"), "--mf4", str(tmp_path / "run.mf4"))
    assert res.returncode == 0, res.stderr
    cycles = json.loads((d / "run" / "summary.json").read_text())["timing"]["cycles"]
    with MDF(str(tmp_path / "run.mf4")) as mdf:
        for name, unit in (("x_desired", "m"), ("x_measured", "m"), ("x_command", "V"), ("x_error", "m"),
                           ("y_desired", "m"), ("y_measured", "m"), ("y_command", "V"), ("y_error", "m"),
                           ("x_velocity", "m/s"), ("compute_and_send", "us")):
            s = mdf.get(name)
            assert s.unit == unit and len(s.samples) == cycles, name
        e = mdf.get("x_error").samples
        assert abs(float(mdf.get("x_desired").samples[1000] - mdf.get("x_measured").samples[1000]) - e[1000]) < 1e-12
        # the frames, decoded by the DBC, with its units: the controller's commands as the drive received them
        volts = mdf.get("DAC_COMMAND.x_voltage")
        assert volts.unit == "V" and len(volts.samples) == cycles
        assert abs(volts.samples - mdf.get("x_command").samples).max() < 1e-9
        assert mdf.get("ENCODER.x_position").unit == "count"


def test_bad_log_and_export_arguments_are_one_line(tmp_path):
    for args in (("demo", "--log", str(tmp_path / "run.xyz")), ("demo", "--log", str(tmp_path / "no" / "run.blf")),
                 ("export", str(tmp_path), "--mf4", str(tmp_path / "x.mf4")),
                 ("export", str(tmp_path), "--mf4", str(tmp_path / "x.txt"))):
        res = hilservo(*args)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr, args


def test_the_rigs_processes_start_without_asammdf_and_pandas():
    """python-can loads asammdf (and pandas) at ``import can`` where it is installed: 0.6 s a process start.
    hilservo hides it from its own processes; the MF4 writers run with HILSERVO_MF4=1 and have it."""
    probe = "import sys, hilservo, can.io.mf4 as m; print(m.asammdf is not None, 'pandas' in sys.modules)"
    env = {k: v for k, v in os.environ.items() if k != "HILSERVO_MF4"}
    hidden = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    assert hidden.stdout.split() == ["False", "False"], hidden.stderr
    shown = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                           env={**env, "HILSERVO_MF4": "1"})
    assert shown.stdout.split()[0] == "True", shown.stderr
