"""The cyclic PDO codecs byte for byte against the canopen library's PdoMap and against cantools with the
generated DBC; the codec bench's figures come from what it ran."""

import canopen
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilservo.cia402 import dbcgen
from hilservo.shared.cia402 import codec
from hilservo.shared.cia402.eds import eds_path
from hilservo.verify.bench_cia402 import bench_codec


@pytest.fixture(scope="module")
def maps():
    node = canopen.RemoteNode(1, str(eds_path()))
    canopen.Network().add_node(node)
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    signed = codec.signed_in(node.object_dictionary)
    built = {}
    for name, pdo in (("TPDO1", node.tpdo[1]), ("RPDO1", node.rpdo[1]), ("TPDO2", node.tpdo[2]),
                      ("RPDO2", node.rpdo[2])):
        built[name] = (pdo, codec.build(pdo.cob_id, [codec.entry(v.index, len(v.od), v.subindex) for v in pdo.map],
                                        signed))
    return built, cantools.database.load_file(str(eds_path().with_name(dbcgen.DBC_NAME)))


@settings(max_examples=200, deadline=None)
@given(x=st.integers(-2**31, 2**31 - 1), y=st.integers(-2**31, 2**31 - 1), tx=st.integers(-1000, 1000),
       ty=st.integers(-1000, 1000), s1=st.integers(0, 0xFFFF), s2=st.integers(0, 0xFFFF))
def test_struct_codecs_equal_canopen_and_cantools(maps, x, y, tx, ty, s1, s2):
    built, db = maps
    for name, values in (("TPDO1", (x, y)), ("RPDO1", (tx, ty)), ("TPDO2", (s1, s2)), ("RPDO2", (s1, s2))):
        pdo, ours = built[name]
        for var, v in zip(pdo.map, values):
            var.raw = v
        data = ours.codec.pack(*values)
        assert data == bytes(pdo.data), name
        message = db.get_message_by_name(name)
        assert message.frame_id == ours.cob_id and message.length == ours.length
        assert db.encode_message(message.frame_id, dict(zip([s.name for s in message.signals], values))) == data
        assert ours.codec.unpack_from(data) == values


def test_a_mapping_the_codec_cannot_pack_is_refused():
    with pytest.raises(codec.MappingError):
        codec.build(0x181, [codec.entry(0x6064, 32)] * 3, lambda i, s: True)  # 12 bytes
    with pytest.raises(codec.MappingError):
        codec.build(0x181, [codec.entry(0x6064, 24)], lambda i, s: True)


def test_codec_bench_reports_both_paths():
    r = bench_codec(cycles=500, rounds=1)
    assert set(r["us_per_cycle"]) == {"canopen", "struct"} and r["ratio"] > 0
