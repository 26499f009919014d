"""The inspection DBC of a CiA 402 run, generated from the EDS's PDO mapping: ``candump -l`` of a run
decodes with ``cantools decode dbc/hilservo_cia402.dbc`` (every frame: NMT, SYNC, EMCY, the four PDOs,
SDO headers, heartbeat). ``python -m hilservo.cia402.dbcgen [NODE_ID]`` rewrites the shipped file (node 1);
a test checks that file is this module's output.
"""

from __future__ import annotations

import sys
from pathlib import Path

import canopen
import cantools
from cantools.database.can import Message, Node, Signal
from cantools.database.conversion import BaseConversion

from hilservo.cia402 import objects as o
from hilservo.cia402.eds import eds_path

DBC_NAME = "hilservo_cia402.dbc"
NMT_STATES = {0: "BOOTUP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE_OPERATIONAL"}
NMT_COMMANDS = {1: "START", 2: "STOP", 128: "PRE_OPERATIONAL", 129: "RESET_NODE", 130: "RESET_COMMUNICATION"}
SIGNED = {0x2, 0x3, 0x4}


def _name(text: str) -> str:
    out = "".join(c if c.isalnum() else "_" for c in text).strip("_")
    while "__" in out:
        out = out.replace("__", "_")
    return out


def _sig(name, start, length, signed=False, unit=None, choices=None, comment=None, receivers=("Controller",)):
    conversion = BaseConversion.factory(scale=1, offset=0, choices=choices, is_float=False)
    return Signal(name, start, length, byte_order="little_endian", is_signed=signed, conversion=conversion,
                  unit=unit, comment=comment, receivers=list(receivers))


def _pdo_message(name: str, cob: int, od, mapping: int, sender: str) -> Message:
    signals, start = [], 0
    record = od[mapping]
    for i in range(1, record[0].default + 1):
        e = record[i].default
        index, sub, bits = e >> 16, (e >> 8) & 0xFF, e & 0xFF
        obj = od[index] if sub == 0 else od[index][sub]
        unit = "count" if index in (o.POSITION_ACTUAL, o.POSITION_ACTUAL + o.AXIS_OFFSET) else \
            ("permille" if index in (o.TARGET_TORQUE, o.TARGET_TORQUE + o.AXIS_OFFSET) else None)
        signals.append(_sig(_name(obj.name), start, bits, obj.data_type in SIGNED, unit,
                            comment=f"0x{index:04X}:{sub} {obj.name}",
                            receivers=("Drive",) if sender == "Controller" else ("Controller",)))
        start += bits
    return Message(cob, name, (start + 7) // 8, signals, senders=[sender],
                   comment=f"{name}: mapped by 0x{mapping:04X} (EDS default; the master writes the same layout)")


def build(node_id: int = o.DEFAULT_NODE_ID) -> cantools.database.Database:
    od = canopen.import_od(str(eds_path()), node_id=node_id)
    n = node_id
    messages = [
        Message(o.NMT, "NMT", 2, [_sig("command", 0, 8, choices=NMT_COMMANDS, receivers=("Drive",)),
                                  _sig("node_id", 8, 8, receivers=("Drive",))], senders=["Controller"],
                comment="NMT module control (node_id 0: all nodes)"),
        Message(o.SYNC_ID, "SYNC", 1, [_sig("counter", 0, 8, comment="SYNC counter 1..240 (0x1019)",
                                            receivers=("Drive",))], senders=["Controller"],
                comment="SYNC with its counter, every 0.4 ms (0x1006 = 400 us)"),
        Message(o.EMCY_BASE + n, "EMCY", 8, [
            _sig("error_code", 0, 16, choices={c: _name(t) for c, t in o.ERROR_TEXT.items()}),
            _sig("error_register", 16, 8), _sig("fault_reason", 24, 8, comment="hilservo: the DBC profile's reason"),
            _sig("sync_counter", 32, 8, comment="hilservo: the last SYNC counter"), _sig("reserved", 40, 24)],
            senders=["Drive"], comment="Emergency (CiA 301 / 402 error codes)"),
        _pdo_message("TPDO1", o.TPDO1 + n, od, 0x1A00, "Drive"),
        _pdo_message("TPDO2", o.TPDO2 + n, od, 0x1A01, "Drive"),
        _pdo_message("RPDO1", o.RPDO1 + n, od, 0x1600, "Controller"),
        _pdo_message("RPDO2", o.RPDO2 + n, od, 0x1601, "Controller"),
        Message(o.SDO_RX + n, "SDO_REQUEST", 8, [_sig("command", 0, 8, receivers=("Drive",)),
                                                 _sig("index", 8, 16, receivers=("Drive",)),
                                                 _sig("subindex", 24, 8, receivers=("Drive",)),
                                                 _sig("data", 32, 32, receivers=("Drive",))],
                senders=["Controller"], comment="SDO client -> server (the header and an expedited payload)"),
        Message(o.SDO_TX + n, "SDO_RESPONSE", 8, [_sig("command", 0, 8), _sig("index", 8, 16),
                                                  _sig("subindex", 24, 8), _sig("data", 32, 32)],
                senders=["Drive"], comment="SDO server -> client"),
        Message(o.HEARTBEAT + n, "HEARTBEAT", 1, [_sig("nmt_state", 0, 8, choices=NMT_STATES)], senders=["Drive"],
                comment="Heartbeat and boot-up (0x1017 = 100 ms)"),
    ]
    return cantools.database.Database(messages, [Node("Controller"), Node("Drive")])


def render(node_id: int = o.DEFAULT_NODE_ID) -> str:
    return build(node_id).as_dbc_string()


def main() -> int:
    node_id = int(sys.argv[1]) if len(sys.argv) > 1 else o.DEFAULT_NODE_ID
    target = Path(__file__).resolve().parents[2] / "dbc" / (DBC_NAME if node_id == o.DEFAULT_NODE_ID
                                                             else f"hilservo_cia402_node{node_id}.dbc")
    target.write_text(render(node_id))
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
