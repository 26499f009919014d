"""The ``canopen`` library's own ``BaseNode402`` masters, set up as its documentation shows (PDOs remapped by
SDO, its state walk and ``op_mode`` setter), drive ``firmware-sim --profile cia402 --nodes 1,2``: one
single-axis node per axis, in CST, CSP and CSV.

The device runs in lockstep at its default watchdog (50 SYNCs without a target fault an axis), and the test
steps the masters (``Stepper``): each cycle it sends every node's RPDO1, then the SYNC, and waits for every
node's TPDO1 before the next, so no SYNC ever goes out without its targets, however the host schedules the
threads, and every figure below is exact. The library's own SYNC and RPDO threads on a wall clock are a
timing question this test does not ask.

The masters here use nothing of hilservo's but the bus they connect to by name, ``hilservo_udp``
(hilservo.shared.udp_bus): python-can's udp_multicast on the wire, the device's bus, that does not hand a process its
own frames back, as a SocketCAN socket does not (CAN_RAW_RECV_OWN_MSGS being off). On udp_multicast the
library takes its own RPDO for one received and never reaches OPERATION ENABLED; here the masters are as the
library's documentation has them, nothing dropped.
"""

import contextlib
import struct
import subprocess
import sys
import time
from pathlib import Path

import canopen
import pytest
from canopen.sdo import SdoAbortedError
from canopen_stepper import REPLY_TIMEOUT_S, Stepper, fence

ROOT = Path(__file__).resolve().parents[1]
AXIS_EDS = str(ROOT / "dbc" / "hilservo_cia402_axis.eds")
DUAL_EDS = str(ROOT / "dbc" / "hilservo_cia402.eds")
MASTER_ID = 0x7F
CSP, CSV, CST = "CYCLIC SYNCHRONOUS POSITION", "CYCLIC SYNCHRONOUS VELOCITY", "CYCLIC SYNCHRONOUS TORQUE"


def _firmware_sim(local_bus, *args):
    proc = subprocess.Popen([sys.executable, "-m", "firmware_sim", "--profile", "cia402", "--clock", "lockstep",
                             "--interface", "udp_multicast", "--channel", local_bus.channel, "--port",
                             str(local_bus.options["port"]), "--cpu", "-1", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    line = proc.stdout.readline()
    assert "ready" in line, line + proc.stderr.read()
    return proc


@contextlib.contextmanager
def _device(local_bus, *args):
    """firmware-sim and a canopen network on its bus; the device must not have left a traceback."""
    proc = _firmware_sim(local_bus, *args)
    network = canopen.Network()
    network.connect(interface="hilservo_udp", channel=local_bus.channel, port=local_bus.options["port"])
    try:
        yield network, proc
    finally:
        network.disconnect()
        proc.terminate()
        out, err = proc.communicate(timeout=10)
        assert "Traceback" not in err, err


@pytest.fixture
def two_nodes(local_bus):
    with _device(local_bus, "--nodes", "1,2") as rig:
        yield rig


def _basenode402(network, node_id, eds):
    """The library's BaseNode402 on ``network``, pre-operational, every wait of it REPLY_TIMEOUT_S."""
    node = canopen.BaseNode402(node_id, eds)
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = REPLY_TIMEOUT_S
    node.TIMEOUT_SWITCH_STATE_SINGLE = node.TIMEOUT_SWITCH_STATE_FINAL = REPLY_TIMEOUT_S
    node.TIMEOUT_SWITCH_OP_MODE = node.TIMEOUT_CHECK_TPDO = REPLY_TIMEOUT_S
    node.nmt.state = "PRE-OPERATIONAL"
    return node


def _master(network, node_id, eds, target, tpdo=("Statusword", "Position actual value")):
    """A BaseNode402 with RPDO1 = controlword + ``target``, TPDO1 = ``tpdo`` on every SYNC; 0x1019 untouched."""
    node = _basenode402(network, node_id, eds)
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
    return node


def _enable(network, nodes, mode, target, before=None) -> Stepper:
    """NMT operational, the cyclic ``target`` (where the axis stands in CSP, else 0), then the library's
    op_mode and 402 walk while the test steps the cycles; returns the stepper, stopped."""
    stepper = Stepper(network, nodes, before)
    for node in nodes:
        node.nmt.state = "OPERATIONAL"
        fence(node)  # the NMT command is handled
    stepper.step(rpdo=False)  # the first TPDO: where each axis stands
    for node in nodes:
        node.rpdo[1][target].raw = _position(node) if mode == CSP else 0
    with stepper.running():
        for node in nodes:
            node.op_mode = mode
            assert node.op_mode == mode
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
    return stepper


def _position(node, name="Position actual value"):
    return node.tpdo[1][name].raw


def _codes(*nodes):
    return [hex(e.code) for node in nodes for e in node.emcy.log]


def _silent_until_fault(stepper, nodes) -> int:
    """SYNCs without targets, each fenced by its TPDOs, until every node shows the fault bit: how many."""
    for n in range(1, 200):
        stepper.step(rpdo=False)
        if all(_position(node, "Statusword") & 0x08 for node in nodes):
            return n
    return -1


@pytest.mark.slow
def test_basenode402_masters_drive_two_single_axis_nodes_in_cst_then_go_silent(two_nodes):
    network, proc = two_nodes
    x, y = (_master(network, n, AXIS_EDS, "Target torque") for n in (1, 2))
    assert x.sdo[0x1019].raw == 0 and y.sdo[0x1019].raw == 0  # CiA 301's default: the library's empty SYNC fits
    assert x.sdo[0x6502].raw & (1 << 7 | 1 << 8 | 1 << 9) == 0x380  # CSP, CSV, CST
    stepper = _enable(network, (x, y), CST, "Target torque")
    x0, y0 = _position(x), _position(y)
    x.rpdo[1]["Target torque"].raw = 300  # +300 per mille (3 V) on x, nothing on y
    stepper.steps(300)  # 0.3 s of the table's time
    moved_x, moved_y = _position(x) - x0, _position(y) - y0
    assert moved_x >= 2000 and abs(moved_y) < moved_x / 50, (moved_x, moved_y)
    # the master goes silent: SYNCs on, no targets; the 50th without one (the default watchdog) faults each
    # node, with EMCY 0x8250 and the fault bit
    assert _silent_until_fault(stepper, (x, y)) == 50, _codes(x, y)
    for node in (x, y):
        assert [e.code for e in node.emcy.log] == [0x8250], _codes(node)
        assert node.sdo[0x6041].raw & 0x08 and node.sdo[0x603F].raw == 0x8250
        axis, span_ms, gap_ms = struct.unpack("<BHH", bytes(node.emcy.log[0].data))  # the device's detail
        assert axis == node.id - 1 and span_ms >= gap_ms, (axis, span_ms, gap_ms)  # node 1: x, node 2: y
    assert proc.poll() is None


@pytest.mark.slow
def test_a_1000_count_csp_ramp_ends_within_a_few_counts(two_nodes):
    network, proc = two_nodes
    x, y = (_master(network, n, AXIS_EDS, "Target position") for n in (1, 2))
    stepper = _enable(network, (x, y), CSP, "Target position")
    x0, y0 = _position(x), _position(y)
    for k in range(1, 1001):  # 1 count a SYNC: 1 mm/s at 1 ms, then hold for 0.5 s
        x.rpdo[1]["Target position"].raw = x0 + k
        y.rpdo[1]["Target position"].raw = y0 - k
        stepper.step()
    stepper.steps(500)
    assert abs(_position(x) - (x0 + 1000)) <= 3 and abs(_position(y) - (y0 - 1000)) <= 3, (
        _position(x) - x0, _position(y) - y0, _codes(x, y))
    assert x.sdo[0x60F4].raw in range(-3, 4)  # following error actual
    assert _codes(x, y) == [] and proc.poll() is None


@pytest.mark.slow
def test_csv_holds_the_target_velocity(two_nodes):
    network, proc = two_nodes
    y = _master(network, 2, AXIS_EDS, "Target velocity")
    stepper = _enable(network, (y,), CSV, "Target velocity")
    y.rpdo[1]["Target velocity"].raw = -20_000  # 20 mm/s, in counts/s
    stepper.steps(300)  # well past the speed-up
    speeds = []
    for _ in range(5):
        stepper.steps(7)
        speeds.append(y.sdo[0x606C].raw)  # velocity actual: counts per period / period
    assert all(abs(v + 20_000) <= 1000 for v in speeds), speeds  # 1 count a period is 1000 counts/s at 1 ms
    y.rpdo[1]["Target velocity"].raw = 0
    stepper.steps(200)
    assert abs(y.sdo[0x606C].raw) <= 1000 and _codes(y) == []


@pytest.mark.slow
@pytest.mark.host  # a heartbeat is consumed in wall time (CiA 301): the test's sender is a thread on this host
def test_a_lost_master_heartbeat_faults_the_node(two_nodes):
    network, proc = two_nodes
    x = _master(network, 1, AXIS_EDS, "Target torque")
    x.sdo[0x1016][1].raw = (MASTER_ID << 16) | 100  # consume the master's heartbeat, 100 ms
    beat = network.send_periodic(0x700 + MASTER_ID, [0x05], 0.02)
    stepper = _enable(network, (x,), CST, "Target torque")
    stepper.steps(100)
    assert x.state == "OPERATION ENABLED"
    with stepper.running():
        beat.stop()
        end = time.monotonic() + REPLY_TIMEOUT_S
        while 0x8130 not in [e.code for e in x.emcy.log] and time.monotonic() < end:
            time.sleep(0.01)
    assert 0x8130 in [e.code for e in x.emcy.log], _codes(x)
    assert x.sdo[0x6041].raw & 0x08 and x.sdo[0x603F].raw == 0x8130


@pytest.mark.slow
def test_a_sync_of_the_wrong_length_gives_emcy_8240_not_silence(two_nodes):
    network, proc = two_nodes
    node = network.add_node(1, AXIS_EDS)
    node.sdo.RESPONSE_TIMEOUT = REPLY_TIMEOUT_S
    node.nmt.state = "OPERATIONAL"
    fence(node)  # operational now
    received = []
    network.subscribe(0x181, lambda cob, data, ts: received.append(bytes(data)))
    network.sync.transmit(1)  # a counter, but 0x1019 = 0
    fence(node)  # the SYNC is handled, and anything it brought is heard
    assert [(e.code, e.data[:2]) for e in node.emcy.log] == [(0x8240, bytes([1, 0]))]  # got 1 byte, expected 0
    assert not received
    # 0x1001 agrees with the EMCY (generic and communication errors) until the error-reset EMCY says it cleared
    assert node.emcy.log[0].register == 0x11 and node.sdo[0x1001].raw == 0x11
    network.sync.transmit()  # the right one
    fence(node)
    assert len(received) == 1
    assert [(e.code, e.register) for e in node.emcy.log] == [(0x8240, 0x11), (0x0000, 0x00)]
    assert node.sdo[0x1001].raw == 0 and node.emcy.active == []
    # 0x1003, the pre-defined error field: the EMCY's code kept (the reset is not an error); only 0 clears it
    history = node.sdo[0x1003]
    assert history[0].raw == 1 and history[1].raw == 0x8240
    with pytest.raises(SdoAbortedError) as exc:
        history[0].raw = 2
    assert exc.value.code == 0x06090030
    history[0].raw = 0
    assert history[0].raw == 0


@pytest.mark.slow
def test_a_mapping_the_node_cannot_serve_is_refused_by_its_sdo_abort_code(two_nodes):
    network, proc = two_nodes
    node = network.add_node(2, AXIS_EDS)
    node.sdo.RESPONSE_TIMEOUT = REPLY_TIMEOUT_S
    node.nmt.state = "PRE-OPERATIONAL"
    mapping = node.sdo[0x1A00]
    with pytest.raises(SdoAbortedError) as exc:  # CiA 301: an entry only once sub-index 0 is 0 (mapping off)
        mapping[1].raw = 0x60640020
    assert exc.value.code == 0x06010000 and mapping[0].raw == 1 and mapping[1].raw == 0x60640020
    mapping[0].raw = 0
    refused = {}
    for name, value in (("not mappable (device type)", 0x10000020), ("no such object (axis 2)", 0x68640020),
                        ("wrong size", 0x60640010)):
        with pytest.raises(SdoAbortedError) as exc:
            mapping[1].raw = value
        refused[name] = exc.value.code
    assert refused == {"not mappable (device type)": 0x06040041, "no such object (axis 2)": 0x06040041,
                       "wrong size": 0x06040043}
    for sub, index in ((1, 0x6064), (2, 0x607A), (3, 0x60F4)):
        mapping[sub].raw = (index << 16) | 32
    with pytest.raises(SdoAbortedError) as exc:  # 96 bits do not fit a frame
        mapping[0].raw = 3
    assert exc.value.code == 0x06040042
    mapping[0].raw = 2  # 64 bits do
    node.nmt.state = "OPERATIONAL"
    fence(node)  # operational now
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
    position; axis 1 has its own power stage, so a single-axis master moves it, at the default watchdog."""
    with _device(local_bus, "--node-id", "1") as (network, _):
        node = _master(network, 1, DUAL_EDS, "Target torque (axis 1)",
                       tpdo=("Statusword (axis 1)", "Position actual value (axis 1)"))
        stepper = _enable(network, (node,), CST, "Target torque (axis 1)")
        x0 = _position(node, "Position actual value (axis 1)")
        node.rpdo[1]["Target torque (axis 1)"].raw = 300
        stepper.steps(300)
        assert _position(node, "Position actual value (axis 1)") - x0 >= 2000, _codes(node)
        assert _codes(node) == []


@pytest.mark.slow
def test_one_node_alone_for_a_single_axis_master(local_bus):
    """``--nodes 5``: one single-axis node, x, for a master of one axis; y has no node and stays unpowered.
    Any other ID list than one or two distinct IDs in 1-127 is one line and exit 2."""
    with _device(local_bus, "--nodes", "5") as (network, proc):
        node = _master(network, 5, AXIS_EDS, "Target torque")
        stepper = _enable(network, (node,), CST, "Target torque")
        x0 = _position(node)
        node.rpdo[1]["Target torque"].raw = 300
        stepper.steps(300)
        assert _position(node) - x0 >= 2000 and _codes(node) == [], _codes(node)
    for bad in ("1,1", "0", "1,2,3", "128"):
        res = subprocess.run([sys.executable, "-m", "firmware_sim", "--profile", "cia402", "--nodes", bad,
                              "--interface", local_bus.interface, "--channel", local_bus.channel, "--port",
                              str(local_bus.options["port"])], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, (bad, res.stderr)


DOCUMENTED = {  # mode: the RPDO's target, its value at the enable (None: where the axis stands)
    CST: ("Target torque", 0), CSP: ("Target position", None), CSV: ("Target velocity", 0)}


@pytest.mark.slow
@pytest.mark.host  # the library's own SYNC and RPDO threads, on the wall clock
@pytest.mark.parametrize("mode", [CST, CSP, CSV], ids=["cst", "csp", "csv"])
def test_basenode402_as_documented_with_its_own_sync_and_rpdo_threads_at_1_ms(two_nodes, mode):
    """The library's way, nothing stepped by the test: ``network.sync.start(0.001)``, each RPDO1 sent every
    1 ms by ``rpdo[1].start(0.001)``, the 402 walk and ``op_mode`` by its setters. On hilservo_udp no master
    hears its own RPDO, so both nodes reach OPERATION ENABLED, and x moves while y stays: 300 per mille of
    torque (CST), a target 500 counts on (CSP), 20000 counts/s (CSV). The device's watchdog is its default
    (50 SYNCs without a target): after a stall of the whole host the library's SYNC thread may send 50 before
    its RPDO thread sends one, and the axis faults. The EMCY's record tells that burst from a master that went
    quiet (``_burst``); the master resets it as the library documents and x moves on. Any other fault fails."""
    network, proc = two_nodes
    target, start = DOCUMENTED[mode]
    x, y = (_master(network, n, AXIS_EDS, target) for n in (1, 2))
    network.sync.start(0.001)
    try:
        for node in (x, y):
            node.nmt.state = "OPERATIONAL"
            fence(node)
            _until(lambda node=node: node.tpdo[1].timestamp, "the first TPDO1")
            node.rpdo[1][target].raw = _position(node) if start is None else start
            node.rpdo[1].start(0.001)  # before enabling: 50 SYNCs without a target fault the axis
        for node in (x, y):
            node.op_mode = mode
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED" and node.op_mode == mode
        x0, y0 = _position(x), _position(y)
        if mode == CST:
            def start():
                x.rpdo[1][target].raw = 300
            resets = _move(start, lambda: _position(x) - x0 >= 2000, "x to move 2000 counts", (x, y))
        elif mode == CSP:
            def start():
                here = _position(x)
                for k in range(10, x0 + 500 - here + 10, 10):  # 10 counts each 10 ms: 1 mm/s
                    x.rpdo[1][target].raw = min(here + k, x0 + 500)
                    time.sleep(0.01)
            resets = _move(start, lambda: abs(_position(x) - (x0 + 500)) <= 3, "x at its target", (x, y))
        else:
            def start():
                x.rpdo[1][target].raw = 20_000
            resets = _move(start, lambda: _position(x) - x0 >= 4000, "x to move 4000 counts", (x, y))
        x.rpdo[1][target].raw = _position(x) if mode == CSP else 0
        assert abs(_position(y) - y0) < 40, (_position(y) - y0)
        late = [e for node in (x, y) for e in _faults(node)]  # since the last reset: a burst at most
        assert all(_burst(e) for e in late), _codes(x, y)
        print(f"{mode}: {resets + len(late)} faults after a stall of the host ({resets} reset)")
    finally:
        for node in (x, y):
            node.rpdo[1].stop()
        network.sync.stop()
    assert proc.poll() is None


@pytest.mark.slow
@pytest.mark.host  # the library's own SYNC and RPDO threads, on the wall clock
def test_basenode402_on_the_eds_default_pdos_as_documented_reaches_operation_enabled(two_nodes):
    """The shortest documented master: ``setup_402_state_machine()`` reads the node's PDOs (the EDS's
    defaults: RPDO1 the torque, RPDO2 the controlword; TPDO1 the position, TPDO2 the statusword), the library's
    SYNC and RPDO1 every 1 ms, the 402 walk by its setter. On udp_multicast this very master times out in the
    walk on both nodes (it hears its own RPDOs back; docs/measurements.md); here both enable and x moves."""
    network, proc = two_nodes
    nodes = [_basenode402(network, nid, AXIS_EDS) for nid in (1, 2)]
    for node in nodes:
        node.setup_402_state_machine()  # reads the node's PDOs
    x, y = nodes
    network.sync.start(0.001)
    try:
        for node in nodes:
            node.nmt.state = "OPERATIONAL"
            node.rpdo[1]["Target torque"].raw = 0
            node.rpdo[1].start(0.001)
        for node in nodes:
            node.op_mode = CST
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
        x0, y0 = _position(x), _position(y)
        def start():
            x.rpdo[1]["Target torque"].raw = 300
        _move(start, lambda: _position(x) - x0 >= 2000, "x to move 2000 counts", nodes)
        assert abs(_position(y) - y0) < 40, (_position(y) - y0)
        assert all(_burst(e) for node in nodes for e in _faults(node)), _codes(x, y)
    finally:
        for node in nodes:
            node.rpdo[1].stop()
        network.sync.stop()
    assert proc.poll() is None


def _move(start, condition, what, nodes, tries=5) -> int:
    """``start()`` a move and wait for ``condition``; where a stall of the host faulted a node on a burst
    (reset by ``_until``), start it again from where it stands. How many resets it took."""
    for resets in range(tries):
        start()
        if _until(condition, what, nodes=nodes):
            return resets
    raise AssertionError(f"{what}: a node faulted on a burst {tries} times")


def _until(condition, what, timeout_s=30.0, nodes=()):
    """Poll ``condition``; False (the node reset from its fault) where one of ``nodes`` faulted on a burst."""
    end = time.monotonic() + timeout_s
    while not condition():
        for node in nodes:
            if node.is_faulted():
                _reset_after_a_burst(node)
                return False
        assert time.monotonic() < end, f"timed out waiting for {what}: {_codes(*nodes)}"
        time.sleep(0.01)
    return True


WATCHDOG_PERIODS, SYNC_PERIOD_S = 50, 0.001


def _burst(emcy) -> bool:
    """A target watchdog (0x8250) whose SYNCs without a target, but for the longest gap between two (the
    stall), came in under half the master's periods: the library's SYNC thread paying what it owed after the
    whole process stalled (python-can's cyclic task sends every missed period at once), before its RPDO
    thread did. The device's fault is right; the stall is the host's (the EMCY's bytes: the device's
    ``watchdog_detail``)."""
    span_ms, gap_ms = struct.unpack_from("<HH", bytes(emcy.data), 1)
    return emcy.code == 0x8250 and span_ms - gap_ms < 0.5 * (WATCHDOG_PERIODS - 2) * SYNC_PERIOD_S * 1e3


def _reset_after_a_burst(node) -> None:
    """A fault of ``node`` must be a burst (else the test fails on it); the master resets it as the library
    documents (``reset_from_fault``), its cyclic target first set to where the axis stands (CSP) or 0."""
    faults = _faults(node)
    assert faults and all(_burst(e) for e in faults), _codes(node)
    (target,) = (v for v in node.rpdo[1].map if v.name.startswith("Target"))
    target.raw = _position(node) if target.name == "Target position" else 0
    node.reset_from_fault()
    assert node.state == "OPERATION ENABLED"
    node.emcy.log.clear()


def _faults(node) -> list:
    """The EMCYs ``node`` logged that name an error (not the error reset, code 0)."""
    return [e for e in node.emcy.log if e.code]


@pytest.mark.slow
def test_the_eds_lists_what_the_node_serves_and_nothing_else(two_nodes):
    """Every readable object of the EDS uploads by SDO from the running node; objects the EDS does not list
    are answered 'object does not exist' (0x06020000), as a conformance tool probes them."""
    import canopen.objectdictionary as od_types

    network, proc = two_nodes
    node = network.add_node(1, AXIS_EDS)
    node.sdo.RESPONSE_TIMEOUT = REPLY_TIMEOUT_S
    uploaded, failed = 0, []
    for obj in node.object_dictionary.values():
        subs = [obj] if isinstance(obj, od_types.ODVariable) else list(obj.values())
        for var in subs:
            if not var.readable:
                continue
            try:
                node.sdo.upload(var.index, var.subindex)
                uploaded += 1
            except SdoAbortedError as exc:
                failed.append((hex(var.index), var.subindex, hex(exc.code)))
    assert failed == [] and uploaded > 100, failed
    listed = set(node.object_dictionary.keys())
    unlisted = [i for i in (0x1002, 0x1008, 0x100C, 0x1010, 0x1200, 0x1402, 0x1802, 0x2500, 0x6080, 0x60B1)
                if i not in listed]
    assert len(unlisted) >= 8, unlisted
    for index in unlisted:
        with pytest.raises(SdoAbortedError) as exc:
            node.sdo.upload(index, 0)
        assert exc.value.code == 0x06020000, hex(index)
    assert proc.poll() is None
