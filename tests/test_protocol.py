"""The compiled codec against cantools, byte for byte, and the DBC's tables against the drive's codes."""

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim import drive
from hilservo.shared import codes
from hilservo.shared.protocol import DBC_PATH, Protocol, ProtocolError, default_protocol

DB = cantools.database.load_file(str(DBC_PATH))
P = default_protocol()


def _physical_strategy(sig):
    if sig.scale == 1 and sig.offset == 0:
        return st.integers(int(sig.minimum), int(sig.maximum))
    lo = round((sig.minimum - sig.offset) / sig.scale)
    hi = round((sig.maximum - sig.offset) / sig.scale)
    # exact LSB multiples, half-LSB ties and arbitrary values in range
    return st.one_of(st.integers(lo, hi).map(lambda r: r * sig.scale + sig.offset),
                     st.integers(lo, hi - 1).map(lambda r: (r + 0.5) * sig.scale + sig.offset),
                     st.floats(sig.minimum, sig.maximum, allow_nan=False))


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_encode_matches_cantools(name, data):
    msg = DB.get_message_by_name(name)
    values = {s.name: data.draw(_physical_strategy(s)) for s in msg.signals}
    ours = P.messages[name].encode(*(values[s.name] for s in msg.signals))
    assert ours == msg.encode(values, scaling=True, strict=True)


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_decode_matches_cantools(name, data):
    msg = DB.get_message_by_name(name)
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ref = msg.decode(payload, decode_choices=False, scaling=True)
    ours = P.messages[name].decode_dict(payload)
    assert ours.keys() == ref.keys()
    for key in ref:
        assert ours[key] == pytest.approx(ref[key], abs=0, rel=1e-15), key


def test_encode_saturates_like_a_dac():
    dac = P.dac
    _, lo, hi = dac.decode(dac.encode(0, -12.0, 15.0))
    assert lo == -10.0
    assert hi == pytest.approx(10.0 - 20.0 / 65536)
    assert P.dac_lsb_v == 20.0 / 65536
    assert dac.quantise(1, 1.00001) == pytest.approx(round(1.00001 / P.dac_lsb_v) * P.dac_lsb_v)


def test_encode_into_reuses_the_buffer():
    buf = bytearray(P.encoder.length)
    out = P.encoder.encode_into(buf, 7, -5, 1 << 22)
    assert out is buf
    assert P.encoder.decode(buf) == (7, -5, 1 << 22)


def test_the_codes_are_the_dbc_value_tables_as_cantools_reads_them():
    """hilservo.shared.codes against cantools' own reading of the DBC, and the drive uses those very codes."""
    import cantools

    db = cantools.database.load_file(str(DBC_PATH))

    def table(frame: str, signal: str) -> dict:
        choices = db.get_message_by_name(frame).get_signal_by_name(signal).choices
        return {str(name): int(value) for value, name in choices.items()}

    assert table("DRIVE_STATE", "state") == {"DISABLED": codes.DISABLED, "ENABLED": codes.ENABLED, "FAULT": codes.FAULT}
    assert table("EMERGENCY", "state") == table("DRIVE_STATE", "state")
    assert table("DRIVE_STATE", "fault_reason") == table("EMERGENCY", "fault_reason") == {
        "NONE": codes.NONE, "WATCHDOG": codes.WATCHDOG, "ESTOP": codes.ESTOP, "FOLLOWING_ERROR": codes.FOLLOWING_ERROR,
        "TRAVEL_LIMIT": codes.TRAVEL_LIMIT, "BAD_COMMAND": codes.BAD_COMMAND, "INTERNAL": codes.INTERNAL,
        "FOREIGN_FRAME": codes.FOREIGN_FRAME, "PLANT_MODEL": codes.PLANT_MODEL}
    assert table("CONTROL_COMMAND", "command") == {
        "NOP": codes.CMD_NOP, "ENABLE": codes.CMD_ENABLE, "DISABLE": codes.CMD_DISABLE,
        "FAULT_RESET": codes.CMD_FAULT_RESET, "ESTOP": codes.CMD_ESTOP, "FOLLOWING_ERROR": codes.CMD_FOLLOWING_ERROR}
    assert (drive.ENABLED, drive.FAULT, drive.CMD_ESTOP) == (codes.ENABLED, codes.FAULT, codes.CMD_ESTOP)
    assert codes.DAC_LIMIT_V == 10.0  # DAC_COMMAND's 16 bits at 20 V / 65536


def test_counters_agree_across_cyclic_frames():
    lengths = {P.sync.signals[0].length, P.encoder.signals[0].length, P.dac.signals[0].length}
    assert lengths == {8}
    assert P.counter_modulo == 256


def test_bad_dbc_is_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a DBC\n")
    with pytest.raises(ProtocolError) as err:
        Protocol(bad)
    assert "\n" not in str(err.value)


def test_big_endian_signals_are_refused(tmp_path):
    text = DBC_PATH.read_text().replace("SG_ cycle_counter : 0|8@1+ (1,0) [0|255] \"\" Drive\n\nBO_ 129",
                                        "SG_ cycle_counter : 7|8@0+ (1,0) [0|255] \"\" Drive\n\nBO_ 129", 1)
    path = tmp_path / "be.dbc"
    path.write_text(text)
    with pytest.raises(ProtocolError, match="little-endian"):
        Protocol(path)
