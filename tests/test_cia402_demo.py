"""The rig on the CiA 402 profile: the demo in lockstep against the DBC profile's, every frame of its bus.log
decoded by the generated DBC, the bus load, and the shipped DBC is the generator's."""

import json
import subprocess
import sys

import cantools
import pytest

from hilservo.cia402 import dbcgen

INDEXES = ("e_max_um", "l2_e_um", "l2_u_v", "c_u")


def demo(tmp_path, local_bus, profile, name, *extra):
    out = tmp_path / name
    res = subprocess.run([sys.executable, "-m", "hilservo", "demo", "--mode", "lockstep", "--profile", profile,
                          "--out", str(out), *local_bus.cli_args(), *extra], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    return out, json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_cia402_lockstep_demo_is_the_dbc_demo_within_the_torque_quantisation(tmp_path, local_bus):
    _, dbc = demo(tmp_path, local_bus, "dbc", "dbc")
    out, c4 = demo(tmp_path, local_bus, "cia402", "cia402")
    assert c4["stable"] and c4["completed"] and c4["transport"]["profile"]["name"] == "cia402"
    for axis in "xy":
        for key in INDEXES:
            a, b = dbc["axes"][axis][key], c4["axes"][axis][key]
            assert abs(b / a - 1) < 0.05, (axis, key, a, b)  # 1 per mille = 10 mV against the DAC's 0.3 mV
    # the whole difference is the torque's resolution: a direct run quantised to 1 per mille is the same run
    from hilservo.rig.experiment import ControllerConfig
    from hilservo.rig.runs import run_direct
    from hilservo.shared.profiles import Profile

    assert run_direct(ControllerConfig(), profile=Profile.parse("cia402"))["axes"] == c4["axes"]
    assert run_direct(ControllerConfig())["axes"] == dbc["axes"]
    assert c4["cia402"]["axes"] == ["SWITCH_ON_DISABLED"] * 2 and c4["cia402"]["nmt"] == "PRE-OPERATIONAL"
    assert c4["drive"]["cia402"][0]["axes"] == ["SWITCH_ON_DISABLED"] * 2  # the device's own view agrees
    assert c4["drive"]["cia402"][0]["nmt"] == 0x7F
    # every frame of the run decodes with the generated DBC (cantools' own command line, as a user runs it)
    log = (out / "bus.log").read_text()
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbcgen_path())],
                             input=log, capture_output=True, text=True, timeout=120)
    assert decoded.returncode == 0, decoded.stderr
    lines = decoded.stdout.splitlines()
    assert len(lines) == len(log.splitlines()) > 3 * 3744
    assert not [line for line in lines if "Unknown frame id" in line or "::" not in line]
    for name in ("SYNC(", "TPDO1(", "RPDO1(", "TPDO2(", "RPDO2(", "NMT(", "SDO_REQUEST(", "SDO_RESPONSE(",
                 "HEARTBEAT("):
        assert any(name in line for line in lines), name


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["pd", "csp"])
def test_two_single_axis_nodes_at_1_ms_in_lockstep_are_the_direct_run(tmp_path, local_bus, controller):
    """One node per axis at --period-ms 1, the paper's PD (CST) and the drive's own loop (CSP): the bus run
    is its direct twin, index for index (the twin runs the same ServoLoop for CSP)."""
    from hilservo.rig.experiment import ControllerConfig, paper_circle
    from hilservo.rig.runs import run_direct
    from hilservo.shared.profiles import Profile

    out, s = demo(tmp_path, local_bus, "cia402", controller, "--nodes", "1,2", "--period-ms", "1",
                  "--controller", controller)
    assert s["completed"] and s["period_s"] == 0.001 and s["timing"]["cycles"] == paper_circle(0.001).cycles
    twin = run_direct(ControllerConfig(name=controller), traj=paper_circle(0.001),
                      profile=Profile.parse("cia402", nodes=(1, 2)))
    assert twin["axes"] == s["axes"]
    assert [d["node_id"] for d in s["drive"]["cia402"]] == [1, 2]
    assert [d["modes"] for d in s["drive"]["cia402"]] == [[8 if controller == "csp" else 10]] * 2
    assert s["cia402"]["nodes"] == [1, 2] and s["cia402"]["axes"] == ["SWITCH_ON_DISABLED"] * 2


def test_a_layout_that_does_not_fit_the_period_and_csp_over_the_dbc_profile_are_one_line_each(local_bus):
    for extra, expect in ((["--profile", "cia402", "--nodes", "1,2"],
                           "the shortest period that fits is 0.54 ms (--period-ms)"),
                          (["--controller", "csp"], "carries amplifier volts only"),
                          (["--profile", "cia402", "--controller", "csp"], "use one node per axis"),
                          (["--profile", "cia402", "--nodes", "5"], "--nodes takes two IDs")):
        res = subprocess.run([sys.executable, "-m", "hilservo", "demo", *local_bus.cli_args(), *extra],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and expect in res.stderr and len(res.stderr.splitlines()) == 1, res.stderr


def dbcgen_path():
    from hilservo.shared.cia402.eds import eds_path

    return eds_path().with_name(dbcgen.DBC_NAME)


def test_the_shipped_inspection_dbc_is_generated_from_the_eds():
    assert dbcgen_path().read_bytes() == dbcgen.render().encode()  # cantools writes CRLF lines
    db = cantools.database.load_file(str(dbcgen_path()))
    tpdo1 = db.get_message_by_name("TPDO1")
    assert tpdo1.frame_id == 0x181 and [s.length for s in tpdo1.signals] == [32, 32]
    assert db.decode_message(0x181, (-5).to_bytes(4, "little", signed=True) + (7).to_bytes(4, "little")) == {
        "Position_actual_value_axis_1": -5, "Position_actual_value_axis_2": 7}
    assert db.get_message_by_name("RPDO1").signals[0].unit == "permille"


def test_the_shipped_two_node_dbc_is_generated_from_the_axis_eds():
    path = dbcgen_path().with_name(dbcgen.AXES_DBC_NAME)
    assert path.read_bytes() == dbcgen.render(nodes=dbcgen.DEFAULT_NODES, sync_counter=False).encode()
    db = cantools.database.load_file(str(path))
    assert db.get_message_by_name("TPDO1_X").frame_id == 0x181 and db.get_message_by_name("TPDO1_Y").frame_id == 0x182
    assert db.decode_message(0x182, (-9).to_bytes(4, "little", signed=True)) == {"Position_actual_value": -9}
    assert db.get_message_by_name("EMCY_Y").frame_id == 0x82 and db.get_message_by_name("RPDO1_X").length == 2
    assert db.get_message_by_name("SYNC").length == 0  # a master that leaves 0x1019 at its default


def test_busload_of_the_cia402_layout():
    res = subprocess.run([sys.executable, "-m", "hilservo", "busload", "--profile", "cia402", "--json"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    load = json.loads(res.stdout)
    assert load["cyclic_bits"] == 65 + 135 + 95 and load["cyclic_load"] == pytest.approx(0.7375)
    alt = load["alternatives"]
    assert alt["the same without the SYNC counter"] == pytest.approx(0.7125)
    assert alt["two single-axis nodes (SYNC, 2 TPDO of 4 B, 2 RPDO of 2 B)"] == pytest.approx(0.9875)
