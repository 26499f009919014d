"""A third process on the bus during a paced run (``hilservo.verify.fuzz``): random frames at 2 kHz, spoofed
commands, a CANopen master's every request. Both rig processes live, the run ends with a reason that names
the foreign frames (or, on a bus shared on purpose, completes), and no command outside the protocol's rules
is applied (truth.csv against the controller's own log, cycle by cycle)."""

import pytest

from hilservo.shared.profiles import Profile
from hilservo.verify import fuzz

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

CIA402_NODES = Profile.parse("cia402", nodes=(1, 2))


def _alive(r):
    assert not r["controller_traceback"] and not r["drive_traceback"], r
    assert r["drive_alive_at_the_end"] and r["drive_exit_code"] == 0, r  # it served to the end, then stopped
    assert r["controller_exit_code"] in (0, 1, 3) and r["controller_error"] is None, r  # a run, with its record
    assert r["thrown"] > 0, r  # how many the thrower got out, beside the rig on a busy host, is its own business


@pytest.mark.slow
def test_random_frames_at_2_khz_end_the_run_with_a_reason_that_names_them(local_bus, tmp_path):
    r = fuzz.round_(local_bus, tmp_path, "random", seed=3)
    _alive(r)
    assert not r["completed"] and ("foreign" in r["stop_reason"] or "FOREIGN_FRAME" in r["stop_reason"]), r
    assert r["drive_foreign"] > 0 and r["drive_fault"] == "FOREIGN_FRAME", r  # its own IDs, not a watchdog later
    assert r["applied_outside_the_rules"] == 0, r["commands"]


@pytest.mark.slow
def test_spoofed_dac_commands_end_the_run_and_none_is_applied(local_bus, tmp_path):
    r = fuzz.round_(local_bus, tmp_path, "spoof-dac", seed=4)
    _alive(r)
    assert r["stop_reason"].startswith("foreign DAC_COMMAND on the bus at cycle "), r
    assert r["applied_outside_the_rules"] == 0 and r["commands"]["applied"] > 100, r["commands"]


@pytest.mark.slow
def test_on_a_shared_bus_spoofed_commands_are_contested_never_applied_and_the_run_completes(local_bus, tmp_path):
    """A spoofer that listens sends +5 V with the counter of the SYNC it just heard, 100 times a second: it
    meets the controller's command in the same cycle, and the drive takes neither (the previous output holds)
    and counts the cycle as contested. Each contested cycle is one of the spoofer's frames."""
    r = fuzz.round_(local_bus, tmp_path, "spoof-heard", seed=5, shared_bus=True, seconds=1.0, rate_hz=100.0)
    _alive(r)
    assert r["completed"] and 1 <= r["drive_contested"] <= r["thrown"], r
    assert r["controller_foreign"] >= 1, r  # and the controller heard them as another node's
    assert r["drive_state"] == "DISABLED", r
    assert r["applied_outside_the_rules"] == 0, r["commands"]
    # a spoof that guessed the counter of a cycle the controller left without a command met nothing of the
    # controller's: on a shared bus it acts (the controller's own log shows that cycle empty)
    assert r["commands"]["in_missed_cycles"] <= r["controller_misses"], r["commands"]


@pytest.mark.slow
def test_cia402_random_frames_end_the_run_with_a_reason_that_names_them(local_bus, tmp_path):
    r = fuzz.round_(local_bus, tmp_path, "random", CIA402_NODES, seed=6)
    _alive(r)
    assert not r["completed"] and ("foreign" in r["stop_reason"] or "0x8150" in r["stop_reason"]), r


@pytest.mark.slow
def test_cia402_sdo_nmt_and_mapping_fuzz_never_ends_a_process(local_bus, tmp_path):
    """On a shared bus the run carries on under a CANopen master's every request (SDO of every command
    specifier, mapping and communication writes, NMT) until one of them stops it, and says which."""
    r = fuzz.round_(local_bus, tmp_path, "cia402", CIA402_NODES, seed=7, shared_bus=True, rate_hz=1000.0)
    _alive(r)
    assert r["completed"] or r["stop_reason"], r
