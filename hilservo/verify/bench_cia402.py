"""``hilservo bench --profile cia402``: the cyclic frames' cost per cycle, the ``canopen`` library's PDO path
against the precompiled struct codecs, interleaved in one run (medians of ``rounds``).

One cycle's master work on the PDOs: two target torques into RPDO1's data, and two positions out of a
received TPDO1. Library: ``PdoMap`` variables (``.raw`` set, ``on_message``, ``.raw`` read), as a master
written with it does; ours: ``struct.Struct.pack_into`` / ``unpack_from`` (``hilservo.shared.cia402.codec``).
"""

from __future__ import annotations

import statistics
import time

import canopen

from hilservo.shared.cia402 import codec
from hilservo.shared.cia402 import objects as o
from hilservo.shared.cia402.eds import eds_path


def bench_codec(cycles: int = 20000, rounds: int = 5) -> dict:
    node = canopen.RemoteNode(1, str(eds_path()))
    canopen.Network().add_node(node)  # no bus: the maps only need a network to subscribe to
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    rpdo, tpdo = node.rpdo[1], node.tpdo[1]
    signed = codec.signed_in(node.object_dictionary)
    ours_r = codec.build(rpdo.cob_id, [codec.entry(v.index, len(v.od), v.subindex) for v in rpdo.map], signed)
    ours_t = codec.build(tpdo.cob_id, [codec.entry(v.index, len(v.od), v.subindex) for v in tpdo.map], signed)
    t1, t2 = rpdo["Target torque (axis 1)"], rpdo["Target torque (axis 2)"]
    p1, p2 = tpdo["Position actual value (axis 1)"], tpdo["Position actual value (axis 2)"]
    frame = bytearray(ours_t.codec.pack(123456, -7890))
    buf = bytearray(ours_r.length)

    def library() -> None:
        for k in range(cycles):
            t1.raw = k % 1000
            t2.raw = -(k % 1000)
            bytes(rpdo.data)
            tpdo.on_message(tpdo.cob_id, frame, 0.0)
            p1.raw, p2.raw  # noqa: B018

    def ours() -> None:
        pack, unpack = ours_r.codec.pack_into, ours_t.codec.unpack_from
        for k in range(cycles):
            pack(buf, 0, k % 1000, -(k % 1000))
            unpack(frame)

    times: dict[str, list[float]] = {"canopen": [], "struct": []}
    for _ in range(rounds):
        for name, fn in (("canopen", library), ("struct", ours)):
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) / cycles * 1e6)
    med = {k: statistics.median(v) for k, v in times.items()}
    assert ours_t.codec.unpack_from(frame) == (123456, -7890)
    return {"cycles": cycles, "rounds": rounds, "us_per_cycle": {k: round(v, 3) for k, v in med.items()},
            "ratio": round(med["canopen"] / med["struct"], 1), "period_us": o.CYCLE_PERIOD_US}


def format_bench_codec(r: dict) -> str:
    u = r["us_per_cycle"]
    return (f"CiA 402 cyclic PDOs, one cycle's master work (RPDO1 out, TPDO1 in), median of {r['rounds']} rounds of "
            f"{r['cycles']} cycles, interleaved:\n  canopen PdoMap path {u['canopen']:.2f} us per cycle\n"
            f"  struct codecs       {u['struct']:.2f} us per cycle ({r['ratio']:g}x less; the period is "
            f"{r['period_us']} us)")
