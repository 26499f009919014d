"""The fault matrix with the real processes on the node-local bus: a fault, the reaction, what is left.

Reaction times are recorded, not held to timing limits here (this VM's scheduling decides them);
``tools/fault-matrix`` measures their spread for the README's table.
"""

import pytest

from hilservo import faults


@pytest.mark.slow
def test_controller_killed_mid_motion_trips_the_drive_watchdog(local_bus, tmp_path):
    r = faults.controller_killed(local_bus, tmp_path, watchdog_periods=3)
    assert r["killed_mid_motion"], r
    assert r["fault_reason"] == "WATCHDOG"
    assert r["reaction_ms"] >= 3 * 0.4  # it waited its 3 periods, no less
    assert r["bus_reaction_ms"] is not None and r["state_frame_after_ms"] is not None  # EMCY and FAULT state
    assert r["truth_last_state"] == "FAULT" and r["truth_last_u_v"] == (0.0, 0.0)  # outputs zeroed
    assert r["drive_exit_code"] == 0


@pytest.mark.slow
def test_emulator_killed_mid_run_stops_the_controller_with_its_results(local_bus, tmp_path):
    r = faults.emulator_killed(local_bus, tmp_path)
    assert r["killed_mid_run"], r
    assert r["exit_code"] == 1 and r["stderr_lines"] == 0
    assert "drive lost: no frame from it for" in r["message"]
    assert {"summary.json", "signals.npy", "signals.csv", "bus.log"} <= set(r["files"])
    assert r["rows_saved"] >= r["syncs_on_bus"] > 250  # a row for every cycle it ran, up to the kill
    assert r["bus_sync_after_drive_ms"] <= r["drive_timeout_ms"] + 5  # no SYNC long after the drive died


@pytest.mark.slow
def test_estop_from_another_process_disables_the_drive_at_once(local_bus, tmp_path):
    for attempt in range(3):  # the repeated circle rests 0.16 s of every 1.5 s: the e-stop may land there
        r = faults.estop_during_motion(local_bus, tmp_path / str(attempt))
        if r["moving"]:
            break
    assert r["moving"], r
    assert r["estop_exit_code"] == 0 and "confirmed" in r["estop_output"]
    assert r["fault_reason"] == "ESTOP"
    assert r["commands_applied_after"] == 0  # no command moved the table after the e-stop
    assert r["controller_exit_code"] == 1 and "drive emergency: ESTOP" in r["controller_message"]
