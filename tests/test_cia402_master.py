"""An independent CANopen master, written with the ``canopen`` library alone (none of hilservo's code),
drives ``firmware-sim --profile cia402`` over the node-local UDP bus: it reads the EDS, remaps a PDO by
SDO in pre-operational, walks both axes to Operation enabled in CST, runs SYNC / TPDO / RPDO cycles, and
sees EMCY plus the fault bit when it goes silent; then a fault reset.

The master is stepped from the test against a lockstep device, at the device's default watchdog (50 SYNCs):
it sends each SYNC and RPDO itself, and before it looks at what came back (or that nothing did) it puts a
``fence``, an SDO upload: the device handles its frames in order, and the library dispatches theirs in order,
so once the answer is in, everything before it has been handled and heard. No sleep stands in for one."""

import subprocess
import sys
import time
from pathlib import Path

import canopen
import pytest
from canopen_stepper import fence

EDS = Path(__file__).resolve().parents[1] / "dbc" / "hilservo_cia402.eds"
NODE = 3
SDO_TIMEOUT_S = 5.0  # an answer, however slow the host: an SDO that times out is a lost frame, not a slow one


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
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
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
    fence(node)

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


def _node(network):
    node = network.add_node(NODE, str(EDS))
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
    return node


def test_pdo_mapping_is_refused_while_operational(device):
    node = _node(device)
    node.nmt.state = "OPERATIONAL"
    fence(node)
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x1A00][0].raw = 0
    node.nmt.state = "PRE-OPERATIONAL"
    fence(node)
    node.sdo[0x1A00][0].raw = 2  # allowed again in pre-operational
    with pytest.raises(canopen.SdoAbortedError):  # a mode the device does not have (profile velocity)
        node.sdo[0x6060].raw = 3


def _walk_up(node):
    for mode in (0x6060, 0x6860):
        node.sdo[mode].raw = 10
    node.nmt.state = "OPERATIONAL"
    fence(node)
    for word in (0x06, 0x07, 0x0F):
        for cw in (0x6040, 0x6840):
            node.sdo[cw].raw = word
    assert [state(node.sdo[sw].raw) for sw in (0x6041, 0x6841)] == ["OPERATION_ENABLED"] * 2


def test_target_torques_lost_while_sync_runs_trip_the_watchdog(device):
    """SYNC keeps coming, RPDO1 stops: the last torque holds 3 SYNCs (the hold), then zero, and the 50th SYNC
    without a target (the default watchdog) faults both axes with EMCY 0x8250; each SYNC fenced, so exactly."""
    network = device
    node = _node(network)
    node.tpdo.read(from_od=False)
    node.rpdo.read(from_od=False)
    _walk_up(node)
    node.rpdo[1]["Target torque (axis 1)"].raw = 150
    node.rpdo[1]["Target torque (axis 2)"].raw = 0
    for _ in range(5):
        node.rpdo[1].transmit()
        network.sync.transmit()  # 0x1019 = 0: no counter
        fence(node)
    assert node.sdo[0x6077].raw == 150
    torques, states = [], []
    for _ in range(50):
        network.sync.transmit()
        states.append(state(node.sdo[0x6041].raw))  # the upload is this SYNC's fence too
        torques.append(node.sdo[0x6077].raw)
    assert torques[:3] == [150] * 3 and set(torques[3:]) == {0}
    assert states[:49] == ["OPERATION_ENABLED"] * 49 and states[49] == "FAULT"
    assert [e.code for e in node.emcy.log] == [0x8250, 0x8250]  # one for each axis
    assert node.sdo[0x603F].raw == 0x8250 and state(node.sdo[0x6841].raw) == "FAULT"


def _wait_for(condition, timeout_s: float = 5.0) -> bool:
    """``condition()`` true within ``timeout_s`` (a wall-clock producer's frame: the heartbeat)."""
    end = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def test_nmt_stopped_silences_pdos_and_reset_node_restores_the_defaults(device):
    network = device
    beats = []
    network.subscribe(0x700 + NODE, lambda cob, data, ts: beats.append(data[0]))
    node = _node(network)
    node.sdo[0x1017].raw = 50  # heartbeat every 50 ms from now on
    node.tpdo.read(from_od=False)
    node.nmt.state = "OPERATIONAL"
    fence(node)
    received = []
    network.subscribe(0x180 + NODE, lambda cob, data, ts: received.append(bytes(data)))
    network.sync.transmit()
    fence(node)
    assert received, "no TPDO1 on SYNC while operational"
    node.nmt.send_command(0x02)  # stop: SDO is silent too now, so the heartbeat says when it is taken
    beats.clear()
    assert _wait_for(lambda: beats and beats[-1] == 0x04), beats  # STOPPED
    received.clear()
    network.sync.transmit()
    node.nmt.send_command(0x01)  # start again: the fence is the heartbeat that says so, after the SYNC
    beats.clear()
    assert _wait_for(lambda: beats and beats[-1] == 0x05), beats
    fence(node)
    assert not received, "a TPDO while stopped"
    node.nmt.send_command(0x02)
    beats.clear()
    assert _wait_for(lambda: beats and beats[-1] == 0x04), beats
    beats.clear()
    node.nmt.send_command(0x81)  # reset node: boot-up, then pre-operational, every object to its default
    assert _wait_for(lambda: 0x00 in beats and beats[-1] == 0x7F), beats
    assert node.sdo[0x1017].raw == 100
