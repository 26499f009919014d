"""An independent CANopen master, written with the ``canopen`` library alone (none of hilservo's code),
drives ``firmware-sim --profile cia402`` over the node-local UDP bus: it reads the EDS, remaps a PDO by
SDO in pre-operational, walks both axes to Operation enabled in CST, runs SYNC / TPDO / RPDO cycles, and
sees EMCY plus the fault bit when it goes silent; then a fault reset."""

import subprocess
import sys
import time
from pathlib import Path

import canopen
import pytest

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

EDS = Path(__file__).resolve().parents[1] / "dbc" / "hilservo_cia402.eds"
NODE = 3


def state(sw: int) -> str:  # CiA 402 table 30, written out here on purpose (no hilservo code)
    if sw & 0x4F == 0x08:
        return "FAULT"
    if sw & 0x4F == 0x40:
        return "SWITCH_ON_DISABLED"
    return {0x21: "READY_TO_SWITCH_ON", 0x23: "SWITCHED_ON", 0x27: "OPERATION_ENABLED",
            0x07: "QUICK_STOP_ACTIVE"}.get(sw & 0x6F, hex(sw))


@pytest.fixture
def device(local_bus):
    port = local_bus.options["port"]
    proc = subprocess.Popen([sys.executable, "-m", "firmware_sim", "--profile", "cia402", "--node-id", str(NODE),
                             "--clock", "lockstep", "--interface", "udp_multicast", "--channel", local_bus.channel,
                             "--port", str(port), "--cpu", "-1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    line = proc.stdout.readline()
    assert "ready" in line, line + proc.stderr.read()
    network = canopen.Network()
    network.connect(interface="udp_multicast", channel=local_bus.channel, port=port)
    try:
        yield network
    finally:
        network.disconnect()
        proc.terminate()
        proc.wait(10)


def test_an_independent_canopen_master_drives_the_emulated_cia402_device(device):
    network = device
    boots = []
    network.subscribe(0x700 + NODE, lambda cob, data, ts: boots.append(bytes(data)) if data[0] == 0 else None)
    node = network.add_node(NODE, str(EDS))
    node.nmt.send_command(0x82)  # reset communication: the device answers with a boot-up
    deadline = time.time() + 5
    while not boots and time.time() < deadline:
        time.sleep(0.01)
    assert boots, "no boot-up after the reset"
    node.nmt.wait_for_heartbeat(2)
    assert node.nmt.state == "PRE-OPERATIONAL"

    assert node.sdo[0x1000].raw & 0xFFFF == 402
    for axis in (0x6502, 0x6D02):
        assert node.sdo[axis].raw & (1 << 9), "CST is not among the supported drive modes"
    assert node.sdo[0x1006].raw == 400
    assert node.sdo[0x1019].raw == 0  # CiA 301's default: SYNC without counter
    node.sdo[0x1019].raw = 240  # this master sends the counter

    # remap in pre-operational: TPDO1 with the axes swapped (y first), as a master may lay it out
    node.tpdo.read(from_od=False)
    node.rpdo.read(from_od=False)
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6864)
    node.tpdo[1].add_variable(0x6064)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo.save()
    node.rpdo.save()
    assert node.sdo[0x1A00][1].raw == 0x68640020 and node.sdo[0x1A00][2].raw == 0x60640020
    for mode in (0x6060, 0x6860):
        node.sdo[mode].raw = 10
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)

    for word, want in ((0x06, "READY_TO_SWITCH_ON"), (0x07, "SWITCHED_ON"), (0x0F, "OPERATION_ENABLED")):
        for cw in (0x6040, 0x6840):
            node.sdo[cw].raw = word
        assert [state(node.sdo[sw].raw) for sw in (0x6041, 0x6841)] == [want, want]
    assert node.sdo[0x6061].raw == 10

    # cyclic: SYNC with its counter -> TPDO1 (y, x); RPDO1 target torques, +150 per mille on x only
    lock = node.tpdo[1].receive_condition
    positions = []
    node.rpdo[1]["Target torque (axis 1)"].raw = 150
    node.rpdo[1]["Target torque (axis 2)"].raw = 0
    for k in range(300):
        with lock:  # held across the SYNC, so the TPDO cannot come before the wait
            node.tpdo[1].is_received = False
            network.sync.transmit(k % 240 + 1)
            lock.wait(1.0)
            assert node.tpdo[1].is_received, f"no TPDO1 after SYNC {k}"
        positions.append((node.tpdo[1]["Position actual value (axis 2)"].raw,
                          node.tpdo[1]["Position actual value (axis 1)"].raw))
        node.rpdo[1].transmit()
    x_moved = positions[-1][1] - positions[0][1]
    assert x_moved > 100, positions[-1]  # 1.5 V against about 0.35 V of friction: x moves, many microns
    assert abs(positions[-1][0] - positions[0][0]) < abs(x_moved) / 10  # y (swapped into the first slot) hardly

    # the master goes silent: the drive's watchdog trips -> EMCY 0x8250 and the fault bit
    emcy = node.emcy.wait(0x8250, timeout=5)
    assert emcy is not None and emcy.code == 0x8250
    sw = node.sdo[0x6041].raw
    assert sw & 0x08 and state(sw) == "FAULT" and state(node.sdo[0x6841].raw) == "FAULT"
    assert node.sdo[0x603F].raw == 0x8250 and node.sdo[0x1001].raw & 0x01

    for cw in (0x6040, 0x6840):  # fault reset (bit 7 rising)
        node.sdo[cw].raw = 0x00
        node.sdo[cw].raw = 0x80
    assert [state(node.sdo[sw].raw) for sw in (0x6041, 0x6841)] == ["SWITCH_ON_DISABLED"] * 2
    node.nmt.state = "PRE-OPERATIONAL"


def test_pdo_mapping_is_refused_while_operational(device):
    network = device
    node = network.add_node(NODE, str(EDS))
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x1A00][0].raw = 0
    node.nmt.state = "PRE-OPERATIONAL"
    time.sleep(0.05)
    node.sdo[0x1A00][0].raw = 2  # allowed again in pre-operational
    with pytest.raises(canopen.SdoAbortedError):  # a mode the device does not have (profile velocity)
        node.sdo[0x6060].raw = 3


def _walk_up(node):
    for mode in (0x6060, 0x6860):
        node.sdo[mode].raw = 10
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for word in (0x06, 0x07, 0x0F):
        for cw in (0x6040, 0x6840):
            node.sdo[cw].raw = word
    assert [state(node.sdo[sw].raw) for sw in (0x6041, 0x6841)] == ["OPERATION_ENABLED"] * 2


def test_target_torques_lost_while_sync_runs_trip_the_watchdog(device):
    """SYNC keeps coming, RPDO1 stops: the last torque holds, then zero, then the watchdog (50 periods)."""
    network = device
    node = network.add_node(NODE, str(EDS))
    node.tpdo.read(from_od=False)
    _walk_up(node)
    for _ in range(120):
        network.sync.transmit()  # 0x1019 = 0: no counter
        time.sleep(0.002)
    deadline = time.time() + 3  # the EMCY came during the SYNCs: look in the library's log, not for a new one
    while not any(e.code == 0x8250 for e in node.emcy.log) and time.time() < deadline:
        time.sleep(0.01)
    assert any(e.code == 0x8250 for e in node.emcy.log), node.emcy.log
    assert state(node.sdo[0x6041].raw) == "FAULT" and node.sdo[0x603F].raw == 0x8250


def test_nmt_stopped_silences_pdos_and_reset_node_restores_the_defaults(device):
    network = device
    beats = []
    network.subscribe(0x700 + NODE, lambda cob, data, ts: beats.append(data[0]))
    node = network.add_node(NODE, str(EDS))
    node.sdo[0x1017].raw = 50  # heartbeat every 50 ms from now on
    node.tpdo.read(from_od=False)
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    received = []
    network.subscribe(0x180 + NODE, lambda cob, data, ts: received.append(bytes(data)))
    network.sync.transmit()
    time.sleep(0.1)
    assert received, "no TPDO1 on SYNC while operational"
    node.nmt.send_command(0x02)  # stop
    time.sleep(0.15)
    assert beats[-1] == 0x04  # STOPPED
    received.clear()
    network.sync.transmit()
    time.sleep(0.1)
    assert not received, "a TPDO while stopped"
    beats.clear()
    node.nmt.send_command(0x81)  # reset node: boot-up, then pre-operational, every object to its default
    time.sleep(0.3)
    assert 0x00 in beats and beats[-1] == 0x7F
    assert node.sdo[0x1017].raw == 100
