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


@pytest.mark.slow
@pytest.mark.parametrize("inject", ["drop=0.05,seed=2", "late=0.02,dup=0.02,seed=3"])
def test_lost_late_and_duplicated_frames_never_apply_a_stale_command(local_bus, tmp_path, inject):
    """The controller's frames lost (5 %), or delayed past the next SYNC and duplicated (2 % each): the run
    completes, the damage is counted on both sides, and every command the drive applied is the one the
    controller computed for that very SYNC (a late or repeated one is rejected by its counter)."""
    import random

    from hilservo.transport import LOCAL_GROUP, BusSpec

    port = local_bus.options["port"]
    r = faults.frame_faults(lambda: BusSpec("udp_multicast", LOCAL_GROUP, {"port": port + random.randint(1, 50)},
                                            "test"), tmp_path, inject, seconds=2.0)
    bad = r["injected"]
    assert bad["completed"], bad["stop_reason"]
    counts = bad["injected"]
    assert counts["dropped"] + counts["late"] + counts["duplicated"] > 50
    assert bad["commands"] == {**bad["commands"], "not_the_controllers": 0, "unmatched": 0,
                               "changed_without_command": 0}
    if counts["late"] or counts["duplicated"]:
        assert bad["drive"]["stale_commands"] >= counts["duplicated"]  # every repeat was refused
    assert bad["deadline_misses"] > r["clean"]["deadline_misses"]
