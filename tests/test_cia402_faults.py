"""The fault matrix's CiA 402 rows with the processes (paced: a pause of the host is absorbed)."""

import time

import pytest

from hilservo.verify import faults_cia402

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially


@pytest.mark.slow
def test_master_killed_trips_the_watchdog_with_emcy_and_the_fault_bit(local_bus, tmp_path):
    r = faults_cia402.master_killed(local_bus, tmp_path)
    assert r["killed_mid_run"] and r["emcy_codes"] == ["0x8250"] and r["fault_reason"] == "WATCHDOG"
    assert r["limit_ms"] <= r["reaction_ms"] < r["limit_ms"] + 50  # the drive's running time without SYNC
    assert r["bus_rpdo_to_fault_status_ms"] is not None and r["device"]["axes"] == ["FAULT", "FAULT"]
    assert r["truth_last_u_v"] == (0.0, 0.0)


@pytest.mark.slow
def test_sync_lost_then_fault_reset(local_bus, tmp_path):
    r = faults_cia402.sync_lost(local_bus, tmp_path)
    assert r["emcy_code"] == "0x8250" and r["fault_status"] == ["FAULT", "FAULT"]
    assert r["reaction_ms"] >= 500 and r["bus_sync_to_emcy_ms"] >= 500
    assert r["reset_confirmed"] and r["emcy_error_reset_seen"]
    assert r["device"]["axes"] == ["SWITCH_ON_DISABLED"] * 2 and r["device"]["error_code"] == "0x0000"


@pytest.mark.slow
def test_estop_is_a_quick_stop_that_ends_the_run(local_bus, tmp_path):
    r = faults_cia402.quick_stop(local_bus, tmp_path)
    assert r["confirmed"] and r["bus_quick_stop_to_status_ms"] is not None
    assert r["commands_applied_after"] == 0 and r["truth_last_u_v"] == (0.0, 0.0)
    assert r["controller_exit_code"] == 1 and "left Operation enabled" in r["controller_message"]
    assert r["device"]["axes"] == ["SWITCH_ON_DISABLED"] * 2


@pytest.mark.slow
def test_a_master_heartbeat_that_stops_faults_the_drive_with_emcy_8130(local_bus, tmp_path):
    r = faults_cia402.heartbeat_lost(local_bus, tmp_path)
    assert r["enabled_before"] == ["OPERATION_ENABLED"] * 2
    assert r["emcy_code"] == "0x8130" and r["status_after"] == ["FAULT", "FAULT"] and r["error_code"] == "0x8130"
    assert r["bus_last_heartbeat_to_emcy_ms"] >= r["consumer_ms"]  # not before the consumer time
    assert r["syncs_after_the_last_heartbeat"] > 0  # SYNC went on: the heartbeat alone tripped it


@pytest.mark.slow
def test_a_sync_with_a_counter_while_0x1019_is_0_is_one_emcy_8240_and_no_tpdo(local_bus, tmp_path):
    r = faults_cia402.wrong_sync(local_bus, tmp_path)
    assert r["emcy_8240"] == 1 and r["counted"] == r["wrong_syncs"]
    assert r["tpdo1_before_the_right_sync"] == 0 and r["tpdo1_after_it"] > 0


@pytest.mark.slow
def test_estop_from_any_terminal_stops_both_single_axis_nodes(local_bus, tmp_path):
    """``hilservo estop --profile cia402 --nodes 1,2`` while hilservo's master cycles both nodes: both axes
    leave Operation enabled, and the master's next statusword says so."""
    import sys
    import threading

    import children

    from hilservo.cia402.link import Cia402Link
    from hilservo.loop.link import DriveFault
    from hilservo.rig.processes import start_drive
    from hilservo.shared.pacing import Pacing
    from hilservo.shared.transport import open_bus

    drive = start_drive(local_bus, None, Pacing.PACED, None, None, ["--profile", "cia402", "--nodes", "1,2"])
    bus = open_bus(local_bus)
    ended: list[str] = []
    try:
        link = Cia402Link(bus, nodes=(1, 2), enc_timeout_s=0.05, period_s=0.001)
        link.start()

        def cycle() -> None:
            try:
                for k in range(20_000):
                    if link.sync(k & 0xFF) is not None:
                        link.command(k & 0xFF, 0.0, 0.0)
                    time.sleep(0.001)
            except DriveFault as exc:
                ended.append(str(exc))

        cycler = threading.Thread(target=cycle, daemon=True)
        cycler.start()
        res = children.run([sys.executable, "-m", "hilservo", "estop", "--profile", "cia402", "--nodes", "1,2",
                            *local_bus.cli_args()], timeout=60)
        cycler.join(5)
        assert res.returncode == 0 and "confirmed by the drive" in res.stdout, res.stdout + res.stderr
        assert ended and "left Operation enabled" in ended[0], ended
    finally:
        bus.shutdown()
        report = drive.stop()[1]
    assert report.count('"axes": ["SWITCH_ON_DISABLED"]') == 2
