"""The ``canopen`` library's own ``BaseNode402`` masters, used as its documentation shows (PDOs remapped by
SDO, ``network.sync.start()`` as the SYNC producer, its state walk and ``op_mode`` setter), drive
``firmware-sim --profile cia402 --nodes 1,2``: one single-axis node per axis, at 1 ms, in CST and in CSP.

The masters here use nothing of hilservo's. One thing of the UDP bus is handled as a master on it must:
udp_multicast hands a process its own frames back (a SocketCAN socket does not, CAN_RAW_RECV_OWN_MSGS
being off), and the library would time its own RPDOs as if they came from elsewhere, take them for
periodic and stop sending the controlword; so each master drops its subscription to its own RPDO.
"""

import contextlib
import subprocess
import sys
import time
from pathlib import Path

import canopen
import pytest
from canopen.sdo import SdoAbortedError

pytestmark = pytest.mark.host  # its outcome depends on the host's timing: run apart, serially

ROOT = Path(__file__).resolve().parents[1]
AXIS_EDS = str(ROOT / "dbc" / "hilservo_cia402_axis.eds")
DUAL_EDS = str(ROOT / "dbc" / "hilservo_cia402.eds")
MASTER_ID = 0x7F
CSP, CSV, CST = "CYCLIC SYNCHRONOUS POSITION", "CYCLIC SYNCHRONOUS VELOCITY", "CYCLIC SYNCHRONOUS TORQUE"
MASTER_WATCHDOG = ("--watchdog-periods", "250")  # targets may go missing this long (``two_nodes``)


def _firmware_sim(local_bus, *args):
    proc = subprocess.Popen([sys.executable, "-m", "firmware_sim", "--profile", "cia402", "--clock", "paced",
                             "--sync-timeout-ms", "300", "--interface", "udp_multicast", "--channel",
                             local_bus.channel, "--port", str(local_bus.options["port"]), "--cpu", "-1", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    line = proc.stdout.readline()
    assert "ready" in line, line + proc.stderr.read()
    return proc


@contextlib.contextmanager
def _device(local_bus, *args):
    """firmware-sim and a canopen network on its bus; the device must not have left a traceback."""
    proc = _firmware_sim(local_bus, *args)
    network = canopen.Network()
    network.connect(interface="udp_multicast", channel=local_bus.channel, port=local_bus.options["port"])
    try:
        yield network, proc
    finally:
        network.sync.stop()
        network.disconnect()
        proc.terminate()
        out, err = proc.communicate(timeout=10)
        assert "Traceback" not in err, err


@pytest.fixture
def two_nodes(local_bus):
    """Targets may go missing for 250 SYNCs (0.25 s) before the device faults, not the default 50: the
    masters' threads (SYNC, two RPDOs, the test's own loop) share one GIL on a 2-core host that also runs
    the device, and a loaded host can starve them past 50 ms. The watchdog has tests of its own, below."""
    with _device(local_bus, "--nodes", "1,2", *MASTER_WATCHDOG) as rig:
        yield rig


def _master(network, node_id, eds, target, tpdo=("Statusword", "Position actual value")):
    """A BaseNode402 with RPDO1 = controlword + ``target``, TPDO1 = ``tpdo`` on every SYNC; 0x1019 untouched."""
    node = canopen.BaseNode402(node_id, eds)
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x1006].raw = 1000  # the master's SYNC period, 1 ms
    node.tpdo.read()
    node.rpdo.read()
    node.tpdo[1].clear()
    for name in tpdo:
        node.tpdo[1].add_variable(name)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo[2].enabled = False
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(tpdo[0].replace("Statusword", "Controlword"))
    node.rpdo[1].add_variable(target)
    node.rpdo[1].trans_type = 255
    node.rpdo[1].enabled = True
    node.rpdo[2].enabled = False
    node.tpdo.save()
    node.rpdo.save()
    node.setup_402_state_machine(read_pdos=False)
    network.unsubscribe(node.rpdo[1].cob_id)  # our own RPDO, echoed by the UDP bus (module docstring)
    return node


def _enable(network, nodes, mode, target):
    """SYNC, NMT operational, the cyclic ``target`` (RPDO1: where the axis stands in CSP, else 0), then the
    402 walk. The target runs before the walk, as a master's must: one missing for the watchdog's 50 SYNCs
    faults its axis (0x8250), and the walk by SDO may take longer than that on a slow host."""
    network.sync.start(0.001)
    for node in nodes:
        node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for node in nodes:
        node.rpdo[1][target].raw = _position(node) if mode == CSP else 0
        node.rpdo[1].start(0.001)
    for node in nodes:
        node.op_mode = mode
        assert node.op_mode == mode
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"


def _emcy(node, code, timeout=3.0):
    """The node's EMCY ``code``, already logged or within ``timeout``."""
    end = time.time() + timeout
    while time.time() < end:
        for emcy in node.emcy.log:
            if emcy.code == code:
                return emcy
        time.sleep(0.01)
    return None


def _position(node, name="Position actual value"):
    node.tpdo[1].wait_for_reception(1.0)
    return node.tpdo[1][name].raw


@pytest.mark.slow
def test_basenode402_masters_drive_two_single_axis_nodes_in_cst_then_go_silent(two_nodes):
    network, proc = two_nodes
    x, y = (_master(network, n, AXIS_EDS, "Target torque") for n in (1, 2))
    assert x.sdo[0x1019].raw == 0 and y.sdo[0x1019].raw == 0  # CiA 301's default: the library's empty SYNC fits
    assert x.sdo[0x6502].raw & (1 << 7 | 1 << 8 | 1 << 9) == 0x380  # CSP, CSV, CST
    _enable(network, (x, y), CST, "Target torque")
    x0, y0 = _position(x), _position(y)
    x.rpdo[1]["Target torque"].raw = 300  # +300 per mille (3 V) on x, nothing on y
    for node in (x, y):
        node.rpdo[1].start(0.001)
    end = time.time() + 5  # however many SYNCs this host lets the library's thread send meanwhile
    while _position(x) - x0 < 2000 and time.time() < end:
        time.sleep(0.01)
    moved_x, moved_y = _position(x) - x0, _position(y) - y0
    assert moved_x >= 2000 and abs(moved_y) < moved_x / 50, (moved_x, moved_y)

    for node in (x, y):  # the master goes silent: each node faults, with EMCY and the fault bit
        node.rpdo[1].stop()
    network.sync.stop()
    for node in (x, y):
        emcy = _emcy(node, 0x8250)
        assert emcy is not None, node.emcy.log
        assert node.sdo[0x6041].raw & 0x08 and node.sdo[0x603F].raw == 0x8250
    assert proc.poll() is None


@pytest.mark.slow
def test_a_1000_count_csp_ramp_ends_within_a_few_counts(two_nodes):
    network, proc = two_nodes
    x, y = (_master(network, n, AXIS_EDS, "Target position") for n in (1, 2))
    _enable(network, (x, y), CSP, "Target position")
    x0, y0 = _position(x), _position(y)
    for node, start in ((x, x0), (y, y0)):
        node.rpdo[1]["Target position"].raw = start
        node.rpdo[1].start(0.001)
    for k in range(1, 1001):  # 1 count a millisecond: 1 mm/s, then hold
        x.rpdo[1]["Target position"].raw = x0 + k
        y.rpdo[1]["Target position"].raw = y0 - k
        time.sleep(0.001)
    time.sleep(0.5)
    assert abs(_position(x) - (x0 + 1000)) <= 3 and abs(_position(y) - (y0 - 1000)) <= 3, (
        _position(x) - x0, _position(y) - y0, [hex(e.code) for e in x.emcy.log + y.emcy.log])
    assert x.sdo[0x60F4].raw in range(-3, 4)  # following error actual
    for node in (x, y):
        node.rpdo[1].stop()
    assert proc.poll() is None


@pytest.mark.slow
def test_csv_holds_the_target_velocity(two_nodes):
    network, proc = two_nodes
    y = _master(network, 2, AXIS_EDS, "Target velocity")
    _enable(network, (y,), CSV, "Target velocity")
    y.rpdo[1]["Target velocity"].raw = -20_000  # 20 mm/s, in counts/s
    y.rpdo[1].start(0.001)
    y0, end = _position(y), time.time() + 5
    while y0 - _position(y) < 3000 and time.time() < end:  # well past the speed-up
        time.sleep(0.01)
    speeds = [y.sdo[0x606C].raw for _ in range(5)]  # velocity actual: counts per period / period
    assert all(abs(v + 20_000) <= 1000 for v in speeds), speeds  # 1 count a period is 1000 counts/s at 1 ms
    y.rpdo[1]["Target velocity"].raw = 0
    time.sleep(0.2)
    y.rpdo[1].stop()


@pytest.mark.slow
def test_a_lost_master_heartbeat_faults_the_node(two_nodes):
    network, proc = two_nodes
    x = _master(network, 1, AXIS_EDS, "Target torque")
    x.sdo[0x1016][1].raw = (MASTER_ID << 16) | 100  # consume the master's heartbeat, 100 ms
    beat = network.send_periodic(0x700 + MASTER_ID, [0x05], 0.02)
    _enable(network, (x,), CST, "Target torque")
    x.rpdo[1].start(0.001)
    time.sleep(0.3)
    assert x.state == "OPERATION ENABLED"
    beat.stop()
    emcy = _emcy(x, 0x8130)
    assert emcy is not None, x.emcy.log
    assert x.sdo[0x6041].raw & 0x08 and x.sdo[0x603F].raw == 0x8130
    x.rpdo[1].stop()


@pytest.mark.slow
def test_a_sync_of_the_wrong_length_gives_emcy_8240_not_silence(two_nodes):
    network, proc = two_nodes
    node = network.add_node(1, AXIS_EDS)
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    received = []
    network.subscribe(0x181, lambda cob, data, ts: received.append(bytes(data)))
    network.sync.transmit(1)  # a counter, but 0x1019 = 0
    emcy = _emcy(node, 0x8240)
    assert emcy is not None and emcy.data[:2] == bytes([1, 0])  # got 1 byte, expected 0
    time.sleep(0.05)
    assert not received
    network.sync.transmit()  # the right one
    time.sleep(0.1)
    assert received


@pytest.mark.slow
def test_a_mapping_the_node_cannot_serve_is_refused_by_its_sdo_abort_code(two_nodes):
    network, proc = two_nodes
    node = network.add_node(2, AXIS_EDS)
    node.nmt.state = "PRE-OPERATIONAL"
    mapping = node.sdo[0x1A00]
    refused = {}
    for name, value in (("not mappable (device type)", 0x10000020), ("no such object (axis 2)", 0x68640020),
                        ("wrong size", 0x60640010)):
        with pytest.raises(SdoAbortedError) as exc:
            mapping[1].raw = value
        refused[name] = exc.value.code
    assert refused == {"not mappable (device type)": 0x06040041, "no such object (axis 2)": 0x06040041,
                       "wrong size": 0x06040043}
    mapping[0].raw = 0
    for sub, index in ((1, 0x6064), (2, 0x607A), (3, 0x60F4)):
        mapping[sub].raw = (index << 16) | 32
    with pytest.raises(SdoAbortedError) as exc:  # 96 bits do not fit a frame
        mapping[0].raw = 3
    assert exc.value.code == 0x06040042
    mapping[0].raw = 2  # 64 bits do
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    with pytest.raises(SdoAbortedError) as exc:  # and not while operational
        mapping[0].raw = 1
    assert exc.value.code == 0x08000022
    with pytest.raises(SdoAbortedError) as exc:
        node.sdo[0x6060].raw = 3  # profile velocity: not a mode of this drive
    assert exc.value.code == 0x06090030
    assert node.sdo[0x1000].raw & 0xFFFF == 402 and proc.poll() is None


@pytest.mark.slow
def test_basenode402_on_axis_1_of_the_dual_node_maps_what_it_likes_and_moves_it(local_bus):
    """The mapping that once killed the device: RPDO1 = controlword + axis 1's torque, TPDO1 = statusword +
    position; axis 1 has its own power stage, so a single-axis master moves it. The watchdog as in
    ``two_nodes``: a CPU kept busy beside it starved the master's RPDO thread past 50 SYNCs."""
    with _device(local_bus, "--node-id", "1", *MASTER_WATCHDOG) as (network, _):
        node = _master(network, 1, DUAL_EDS, "Target torque (axis 1)",
                       tpdo=("Statusword (axis 1)", "Position actual value (axis 1)"))
        _enable(network, (node,), CST, "Target torque (axis 1)")
        x0 = _position(node, "Position actual value (axis 1)")
        node.rpdo[1]["Target torque (axis 1)"].raw = 300
        node.rpdo[1].start(0.001)
        end = time.time() + 5
        while _position(node, "Position actual value (axis 1)") - x0 < 2000 and time.time() < end:
            time.sleep(0.01)
        assert _position(node, "Position actual value (axis 1)") - x0 >= 2000, [hex(e.code) for e in node.emcy.log]
        node.rpdo[1].stop()
