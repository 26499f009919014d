"""Command-line errors are one line, never a traceback."""

import subprocess
import sys

import pytest


def run(*args, module="hilservo"):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("args,words", [
    (("direct", "--wn", "-5"), "--wn"),
    (("bench", "--seconds", "0"), "--seconds"),
    (("busload", "--bitrate", "5"), "--bitrate"),
    (("direct", "--scenario", "/nonexistent.toml"), "no such file"),
    (("run", "--port", "70000"), "--port"),
    (("run", "--inject", "drop=1.5"), "must be a probability in [0, 1]"),
    (("run", "--inject", "lose=0.1"), "unknown fault 'lose'"),
    (("run", "--drive-timeout-ms", "0"), "must be in [0.4, 10000]"),
    (("run", "--seconds", "-1"), "must be in [0.1, 604800] (a week)"),
    (("run", "--following-error-mm", "0"), "--following-error-mm 0: must be in [0.001, 1000]"),
    (("demo", "--drive-timeout-ms", "1e9"), "--drive-timeout-ms"),
    (("experiment", "--set", "1", "--controller", "arc", "--mode", "lockstep", "--port", "0"), "--port"),
])
def test_bad_values_are_one_line_errors(args, words):
    out = run(*args)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0]


CHEAP_MISTAKES = [("demo", "--port", "70000"), ("run", "--drive-timeout-ms", "0"), ("demo", "--seconds", "-1"),
                  ("run", "--following-error-mm", "0")]


def test_a_mistake_in_a_plain_value_is_told_before_the_laws_are_loaded():
    """The bus, the limits and the run's length are checked before the controller is built: those answers
    do not wait for scipy and numba (seconds of imports) to load."""
    probe = ("import sys; from hilservo.cli.main import main; codes = [main(list(a)) for a in %r]; "
             "print(codes, sorted(m for m in ('scipy.signal', 'numba', 'hilservo.rig.runs') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe % (CHEAP_MISTAKES,)], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "[2, 2, 2, 2] []", (out.stdout, out.stderr)
    assert out.stderr.count("hilservo: error: ") == 4 and "Traceback" not in out.stderr, out.stderr


def test_run_without_a_drive_says_so(local_bus):
    out = run("run", "--interface", "udp_multicast", "--channel", local_bus.channel, "--port",
              str(local_bus.options["port"]), "--mode", "lockstep", "--out", "/tmp/hilservo-no-drive",
              "--start-timeout-s", "1")
    assert out.returncode == 2
    assert "no drive answered ENABLE within 1 s" in out.stderr and "Traceback" not in out.stderr


def test_a_controller_without_a_plant_never_imports_numba(local_bus, tmp_path):
    """``hilservo run`` imports the scenario and the plant's module (a machine's parameters) but runs no plant:
    the kernel's compiler (numba) is not imported. With ``-X importtime`` its stderr lists every import; it
    gets as far as asking for a drive."""
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "hilservo", "run", *local_bus.cli_args(),
                          "--mode", "lockstep", "--out", str(tmp_path), "--start-timeout-s", "1"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no drive answered ENABLE" in out.stderr, out.stderr[-2000:]
    imported = {line.rsplit("|", 1)[1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert {"firmware_sim.scenario", "firmware_sim.plant", "can", "hilservo.rig.runs"} <= imported
    assert not {m for m in imported if m.split(".")[0] == "numba"}


def test_firmware_sim_bad_watchdog():
    out = run("--watchdog-periods", "0", module="firmware_sim")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "[1, 10000]" in out.stderr


def test_firmware_sim_unknown_interface():
    out = run("--interface", "nosuchinterface", module="firmware_sim")
    assert out.returncode == 2 and "Traceback" not in out.stderr


def test_help_lists_the_commands():
    out = run("--help")
    for cmd in ("demo", "run", "direct", "busload", "bench", "estop", "reset"):
        assert cmd in out.stdout


def test_version_comes_from_the_installed_metadata():
    import importlib.metadata

    out = subprocess.run([sys.executable, "-m", "hilservo", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"hilservo {importlib.metadata.version('hilservo')}"


def test_one_clock_flag_on_both_processes_and_the_old_name_too():
    """``--clock`` on hilservo's commands and on firmware-sim, ``--mode`` as before: each parses to the same
    ``Pacing``, and a name that is not a clock is refused."""
    import argparse

    from hilservo.shared.options import add_clock_argument, clock_of, clock_or_none
    from hilservo.shared.pacing import AUTO, DIRECT, Pacing

    ap = argparse.ArgumentParser()
    add_clock_argument(ap, Pacing.REALTIME.value)
    for flag in ("--clock", "--mode"):
        assert clock_of(ap.parse_args([flag, "paced"])) is Pacing.PACED
    assert clock_of(ap.parse_args([])) is Pacing.REALTIME
    with pytest.raises(SystemExit):
        ap.parse_args(["--clock", "direct"])
    table = argparse.ArgumentParser()
    add_clock_argument(table, DIRECT, (DIRECT,))
    assert clock_or_none(table.parse_args([]), DIRECT) is None
    assert clock_or_none(table.parse_args(["--mode", "lockstep"]), DIRECT) is Pacing.LOCKSTEP
    demo = argparse.ArgumentParser()
    add_clock_argument(demo, AUTO, (AUTO,))
    assert clock_or_none(demo.parse_args(["--clock", "auto"]), AUTO) is None
    for process in ("hilservo", "firmware_sim"):
        args = ("demo", "--help") if process == "hilservo" else ("--help",)
        text = run(*args, module=process).stdout
        assert "--clock" in text and "--mode" in text, process
