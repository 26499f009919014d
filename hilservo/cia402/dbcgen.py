"""The inspection DBC of a CiA 402 run, generated from the EDS's PDO mapping: ``candump -l`` of a run
decodes with ``cantools decode dbc/hilservo_cia402.dbc`` (every frame: NMT, SYNC, EMCY, the four PDOs,
SDO headers, heartbeat). ``python -m hilservo.cia402.dbcgen`` rewrites the shipped files, and a test checks
they are this module's output:

- ``hilservo_cia402.dbc``: the dual-axis node 1, SYNC with its counter (0x1019 = 240, as hilservo's master
  writes it);
- ``hilservo_cia402_axes.dbc``: two single-axis nodes 1,2 (each node's frames suffixed ``_X``, ``_Y``) with
  the empty SYNC of a master that leaves 0x1019 at its default 0 (canopen's ``network.sync.start()``).

``python -m hilservo.cia402.dbcgen --nodes 1,2 --sync-counter --out FILE`` writes any other variant (for
hilservo's own two-node runs: the SYNC with its counter).
"""

from __future__ import annotations

import sys
from pathlib import Path

import canopen
import cantools
from cantools.database.can import Message, Node, Signal
from cantools.database.conversion import BaseConversion

from hilservo.shared.cia402 import objects as o
from hilservo.shared.cia402.eds import eds_path

DBC_NAME = "hilservo_cia402.dbc"
AXES_DBC_NAME = "hilservo_cia402_axes.dbc"
DEFAULT_NODES = (1, 2)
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
        base = index & ~o.AXIS_OFFSET if index >= 0x6000 else index
        unit = {o.POSITION_ACTUAL: "count", o.TARGET_TORQUE: "permille", o.TARGET_POSITION: "count",
                o.TARGET_VELOCITY: "count/s", o.VELOCITY_ACTUAL: "count/s"}.get(base)
        signals.append(_sig(_name(obj.name), start, bits, obj.data_type in SIGNED, unit,
                            comment=f"0x{index:04X}:{sub} {obj.name}",
                            receivers=("Drive",) if sender == "Controller" else ("Controller",)))
        start += bits
    return Message(cob, name, (start + 7) // 8, signals, senders=[sender],
                   comment=f"{name}: mapped by 0x{mapping:04X} (EDS default; the master writes the same layout)")


def _node_messages(od, n: int, suffix: str) -> list[Message]:
    return [
        Message(o.EMCY_BASE + n, "EMCY" + suffix, 8, [
            _sig("error_code", 0, 16, choices={c: _name(t) for c, t in o.ERROR_TEXT.items()}),
            _sig("error_register", 16, 8), _sig("fault_reason", 24, 8, comment="hilservo: the DBC profile's reason"),
            _sig("sync_counter", 32, 8, comment="hilservo: the last SYNC counter"), _sig("reserved", 40, 24)],
            senders=["Drive"], comment="Emergency (CiA 301 / 402 error codes)"),
        _pdo_message("TPDO1" + suffix, o.TPDO1 + n, od, 0x1A00, "Drive"),
        _pdo_message("TPDO2" + suffix, o.TPDO2 + n, od, 0x1A01, "Drive"),
        _pdo_message("RPDO1" + suffix, o.RPDO1 + n, od, 0x1600, "Controller"),
        _pdo_message("RPDO2" + suffix, o.RPDO2 + n, od, 0x1601, "Controller"),
        Message(o.SDO_RX + n, "SDO_REQUEST" + suffix, 8, [_sig("command", 0, 8, receivers=("Drive",)),
                                                          _sig("index", 8, 16, receivers=("Drive",)),
                                                          _sig("subindex", 24, 8, receivers=("Drive",)),
                                                          _sig("data", 32, 32, receivers=("Drive",))],
                senders=["Controller"], comment="SDO client -> server (the header and an expedited payload)"),
        Message(o.SDO_TX + n, "SDO_RESPONSE" + suffix, 8, [_sig("command", 0, 8), _sig("index", 8, 16),
                                                           _sig("subindex", 24, 8), _sig("data", 32, 32)],
                senders=["Drive"], comment="SDO server -> client"),
        Message(o.HEARTBEAT + n, "HEARTBEAT" + suffix, 1, [_sig("nmt_state", 0, 8, choices=NMT_STATES)],
                senders=["Drive"], comment="Heartbeat and boot-up (0x1017 = 100 ms)"),
    ]


def _sync(counter: bool) -> Message:
    if counter:
        return Message(o.SYNC_ID, "SYNC", 1, [_sig("counter", 0, 8, comment="SYNC counter 1..240 (0x1019 = 240)",
                                                  receivers=("Drive",))],
                       senders=["Controller"], comment="SYNC with its counter, every cycle period (0x1006)")
    return Message(o.SYNC_ID, "SYNC", 0, [], senders=["Controller"],
                   comment="SYNC without counter (0x1019 = 0, the CiA 301 default), every cycle period (0x1006)")


def build(node_id: int = o.DEFAULT_NODE_ID, nodes: tuple[int, ...] = (),
          sync_counter: bool = True) -> cantools.database.Database:
    """The dual-axis node ``node_id``, or the single-axis nodes ``nodes`` (x, y)."""
    messages = [
        Message(o.NMT, "NMT", 2, [_sig("command", 0, 8, choices=NMT_COMMANDS, receivers=("Drive",)),
                                  _sig("node_id", 8, 8, receivers=("Drive",))], senders=["Controller"],
                comment="NMT module control (node_id 0: all nodes)"),
        _sync(sync_counter),
    ]
    if nodes:
        od = canopen.import_od(str(eds_path(1)), node_id=nodes[0])
        for n, suffix in zip(nodes, ("_X", "_Y")):
            messages += _node_messages(canopen.import_od(str(eds_path(1)), node_id=n), n, suffix)
    else:
        od = canopen.import_od(str(eds_path()), node_id=node_id)
        messages += _node_messages(od, node_id, "")
    return cantools.database.Database(messages, [Node("Controller"), Node("Drive")])


def render(node_id: int = o.DEFAULT_NODE_ID, nodes: tuple[int, ...] = (), sync_counter: bool = True) -> str:
    return build(node_id, nodes, sync_counter).as_dbc_string()


def main(argv: list[str] | None = None) -> int:
    import argparse

    folder = Path(__file__).resolve().parents[2] / "dbc"
    ap = argparse.ArgumentParser(prog="python -m hilservo.cia402.dbcgen", description=__doc__.split("\n\n")[0])
    ap.add_argument("--node-id", type=int, help="the dual-axis node")
    ap.add_argument("--nodes", help="two single-axis nodes X,Y")
    ap.add_argument("--sync-counter", action=argparse.BooleanOptionalAction, default=None,
                    help="the SYNC with its counter (default: with it for the dual-axis node, without for nodes)")
    ap.add_argument("--out", help="the file to write (default, with --node-id or --nodes: standard output; "
                                  "without any option: the shipped files under dbc/)")
    args = ap.parse_args(argv)
    if args.node_id is None and args.nodes is None and args.out is None:
        targets = [(folder / DBC_NAME, render()), (folder / AXES_DBC_NAME, render(nodes=DEFAULT_NODES,
                                                                                 sync_counter=False))]
    else:
        nodes = tuple(int(n) for n in args.nodes.split(",")) if args.nodes else ()
        counter = args.sync_counter if args.sync_counter is not None else not nodes
        text = render(args.node_id or o.DEFAULT_NODE_ID, nodes, counter)
        if not args.out:
            sys.stdout.write(text)
            return 0
        targets = [(Path(args.out), text)]
    for target, text in targets:
        target.write_text(text)
        print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
