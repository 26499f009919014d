"""The emulated devices' EDS files (CiA 306), written from this module: ``python -m hilservo.shared.cia402.eds``
rewrites ``dbc/hilservo_cia402.eds`` (the dual-axis node) and ``dbc/hilservo_cia402_axis.eds`` (one axis per
node), and a test checks that the shipped files are this module's output and that the ``canopen`` library
reads them.

The default PDO layout is the one that fits the bus (docs/cia402.md), per node:

- TPDO1 (0x180 + N, on every SYNC): position actual value of each axis, INTEGER32;
- RPDO1 (0x200 + N, acts on receipt): target torque of each axis, INTEGER16, per mille of rated;
- TPDO2 (0x280 + N, on change, inhibit 1 ms, event timer 100 ms): the statuswords;
- RPDO2 (0x300 + N, on change): the controlwords.

Every object marked PDOMapping=1 may be mapped instead, up to 8 bytes a PDO.
"""

from __future__ import annotations

import importlib.resources
import sys
from dataclasses import dataclass
from pathlib import Path

from hilservo.shared.cia402 import objects as o

EDS_NAME = "hilservo_cia402.eds"
AXIS_EDS_NAME = "hilservo_cia402_axis.eds"
EDS_NAMES = {2: EDS_NAME, 1: AXIS_EDS_NAME}  # by the axes a node has
BOOLEAN, INT8, INT16, INT32, UINT8, UINT16, UINT32 = 0x1, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7


def eds_path(axes: int = 2) -> Path:
    return Path(str(importlib.resources.files("hilservo.dbc").joinpath(EDS_NAMES[axes])))


@dataclass(frozen=True)
class Var:
    name: str
    data_type: int
    access: str
    default: str | int = 0
    pdo: bool = False
    low: int | None = None
    high: int | None = None


@dataclass(frozen=True)
class Record:
    name: str
    subs: tuple  # Var per sub-index from 0
    object_type: int = 0x9  # RECORD (0x8: ARRAY)


def _pdo_comm(name: str, cob: str, transmission: int, inhibit: int = 0, event_ms: int = 0, tpdo: bool = True):
    subs = [Var("Highest sub-index supported", UINT8, "const", 5 if tpdo else 2),
            Var("COB-ID used by PDO", UINT32, "rw", cob),
            Var("Transmission type", UINT8, "rw", transmission)]
    if tpdo:
        subs += [Var("Inhibit time", UINT16, "rw", inhibit), Var("Reserved", UINT8, "rw", 0),
                 Var("Event timer", UINT16, "rw", event_ms)]
    return Record(name, tuple(subs))


def _pdo_map(name: str, entries: list[int]):
    subs = [Var("Number of mapped objects", UINT8, "rw", len(entries), low=0, high=8)]
    subs += [Var(f"Mapped object {i}", UINT32, "rw", f"0x{entries[i - 1]:08X}" if i <= len(entries) else 0)
             for i in range(1, 9)]
    return Record(name, tuple(subs))


def _entry(index: int, bits: int, sub: int = 0) -> int:
    return (index << 16) | (sub << 8) | bits


def _heartbeat_consumers() -> Record:
    subs = [Var("Highest sub-index supported", UINT8, "const", o.HEARTBEAT_CONSUMERS)]
    subs += [Var(f"Consumer heartbeat time {i}", UINT32, "rw", 0) for i in range(1, o.HEARTBEAT_CONSUMERS + 1)]
    return Record("Consumer heartbeat time", tuple(subs), object_type=0x8)


def _servo_gains(axis_name: str) -> Record:
    return Record("Drive servo loop (CSP, CSV)" + axis_name, (
        Var("Highest sub-index supported", UINT8, "const", 4),
        Var("Position gain (0.1/s)", UINT32, "rw", 1200, low=0, high=100_000),
        Var("Velocity gain (mV per mm/s)", UINT32, "rw", 150, low=0, high=100_000),
        Var("Velocity integral time (us, 0: none)", UINT32, "rw", 8000, low=0, high=10_000_000),
        Var("Velocity feed-forward (per mille)", UINT16, "rw", 1000, low=0, high=2000)))


def objects(axes: int = 2) -> dict[int, Var | Record]:
    a2 = o.AXIS_OFFSET
    per_axis = [f" (axis {a + 1})" for a in range(axes)] if axes > 1 else [""]
    od: dict[int, Var | Record] = {
        0x1000: Var("Device type", UINT32, "ro", f"0x{o.DEVICE_TYPE:08X}"),
        0x1001: Var("Error register", UINT8, "ro", 0),
        0x1003: Record("Pre-defined error field", (Var("Number of errors", UINT8, "rw", 0),
                                                   *(Var(f"Standard error field {k}", UINT32, "ro", 0)
                                                     for k in range(1, o.ERROR_HISTORY + 1))), object_type=0x8),
        0x1005: Var("COB-ID SYNC message", UINT32, "rw", f"0x{o.SYNC_ID:08X}"),
        0x1006: Var("Communication cycle period", UINT32, "rw", o.CYCLE_PERIOD_US),
        0x1014: Var("COB-ID EMCY", UINT32, "ro", "$NODEID+0x80"),
        0x1016: _heartbeat_consumers(),
        0x1017: Var("Producer heartbeat time", UINT16, "rw", o.HEARTBEAT_MS),
        0x1018: Record("Identity object", (Var("Highest sub-index supported", UINT8, "const", 4),
                                           Var("Vendor-ID", UINT32, "ro", 0),
                                           Var("Product code", UINT32, "ro", 402 if axes == 2 else 401),
                                           Var("Revision number", UINT32, "ro", 1),
                                           Var("Serial number", UINT32, "ro", 1))),
        0x1019: Var("Synchronous counter overflow value", UINT8, "rw", o.SYNC_OVERFLOW_DEFAULT),
        0x1400: _pdo_comm("RPDO1 communication parameter", "$NODEID+0x200", 255, tpdo=False),
        0x1401: _pdo_comm("RPDO2 communication parameter", "$NODEID+0x300", 255, tpdo=False),
        0x1600: _pdo_map("RPDO1 mapping parameter", [_entry(o.TARGET_TORQUE + a2 * a, 16) for a in range(axes)]),
        0x1601: _pdo_map("RPDO2 mapping parameter", [_entry(o.CONTROLWORD + a2 * a, 16) for a in range(axes)]),
        0x1800: _pdo_comm("TPDO1 communication parameter", "$NODEID+0x180", 1),
        0x1801: _pdo_comm("TPDO2 communication parameter", "$NODEID+0x280", 255, inhibit=10, event_ms=100),
        0x1A00: _pdo_map("TPDO1 mapping parameter", [_entry(o.POSITION_ACTUAL + a2 * a, 32) for a in range(axes)]),
        0x1A01: _pdo_map("TPDO2 mapping parameter", [_entry(o.STATUSWORD + a2 * a, 16) for a in range(axes)]),
        o.TORQUE_SCALE_INDEX: Var("Amplifier command at rated torque (mV)", UINT16, "rw",
                                  round(o.DEFAULT_VOLTS_AT_RATED * 1000), low=1, high=65535),
    }
    for axis, n in enumerate(per_axis):
        off = a2 * axis
        od[o.SERVO_GAINS + off] = _servo_gains(n)
        od.update({
            o.ERROR_CODE + off: Var("Error code" + n, UINT16, "ro", 0, pdo=True),
            o.CONTROLWORD + off: Var("Controlword" + n, UINT16, "rw", 0, pdo=True),
            o.STATUSWORD + off: Var("Statusword" + n, UINT16, "ro", 0, pdo=True),
            o.QUICK_STOP_OPTION + off: Var("Quick stop option code" + n, INT16, "rw", 2),
            o.MODES + off: Var("Modes of operation" + n, INT8, "rw", 0, pdo=True),
            o.MODES_DISPLAY + off: Var("Modes of operation display" + n, INT8, "ro", 0, pdo=True),
            o.POSITION_ACTUAL + off: Var("Position actual value" + n, INT32, "ro", 0, pdo=True),
            o.FOLLOWING_ERROR_WINDOW + off: Var("Following error window" + n, UINT32, "rw",
                                                o.FOLLOWING_ERROR_WINDOW_COUNTS),
            o.VELOCITY_ACTUAL + off: Var("Velocity actual value" + n, INT32, "ro", 0, pdo=True),
            o.TARGET_POSITION + off: Var("Target position" + n, INT32, "rw", 0, pdo=True),
            o.FOLLOWING_ERROR_ACTUAL + off: Var("Following error actual value" + n, INT32, "ro", 0, pdo=True),
            o.TARGET_VELOCITY + off: Var("Target velocity" + n, INT32, "rw", 0, pdo=True),
            o.TARGET_TORQUE + off: Var("Target torque" + n, INT16, "rw", 0, pdo=True, low=-1000, high=1000),
            o.MAX_TORQUE + off: Var("Max torque" + n, UINT16, "rw", 1000),
            o.RATED_TORQUE + off: Var("Motor rated torque (mN, a linear axis: 10 kN)" + n, UINT32, "rw", 10_000_000),
            o.TORQUE_ACTUAL + off: Var("Torque actual value" + n, INT16, "ro", 0, pdo=True),
            o.SUPPORTED_DRIVE_MODES + off: Var("Supported drive modes" + n, UINT32, "ro",
                                               f"0x{o.ALL_SUPPORTED_MODES:08X}"),
        })
    return dict(sorted(od.items()))


def _var_lines(section: str, v: Var) -> list[str]:
    lines = [f"[{section}]", f"ParameterName={v.name}", "ObjectType=0x7", f"DataType=0x{v.data_type:04X}",
             f"AccessType={v.access}", f"DefaultValue={v.default}", f"PDOMapping={int(v.pdo)}"]
    if v.low is not None:
        lines += [f"LowLimit={v.low}", f"HighLimit={v.high}"]
    return lines + [""]


def render(axes: int = 2) -> str:
    od = objects(axes)
    mandatory = [0x1000, 0x1001, 0x1018]
    optional = [i for i in od if (i not in mandatory and i < 0x2000) or i >= 0x6000]
    manufacturer = [i for i in od if 0x2000 <= i < 0x6000]
    what = "dual-axis" if axes == 2 else "single-axis"
    out = [f"; hilservo: the emulated {what} CiA 402 drive (CSP, CSV, CST). Generated by",
           "; python -m hilservo.shared.cia402.eds; do not edit by hand.",
           "[FileInfo]", f"FileName={EDS_NAMES[axes]}", "FileVersion=2", "FileRevision=0", "EDSVersion=4.0",
           "Description=hilservo emulated X-Y table drive, CiA 402 CSP/CSV/CST, "
           + ("two axes (+0x800)" if axes == 2 else "one axis"), "CreatedBy=hilservo",
           "", "[DeviceInfo]", "VendorName=hilservo", "VendorNumber=0",
           "ProductName=hilservo X-Y drive" + ("" if axes == 2 else " axis"),
           f"ProductNumber={402 if axes == 2 else 401}", "RevisionNumber=1",
           "OrderCode=hilservo-xy" + ("" if axes == 2 else "-axis"),
           *[f"BaudRate_{b}={int(b == 1000)}" for b in (10, 20, 50, 125, 250, 500, 800, 1000)],
           "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
           "CompactPDO=0", "GroupMessaging=0", "NrOfRXPDO=2", "NrOfTXPDO=2", "LSS_Supported=0", "",
           "[DummyUsage]", *[f"Dummy000{i}=0" for i in range(1, 8)], "", "[Comments]", "Lines=0", ""]
    for title, indices in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                           ("ManufacturerObjects", manufacturer)):
        out += [f"[{title}]", f"SupportedObjects={len(indices)}"]
        out += [f"{k}=0x{i:04X}" for k, i in enumerate(indices, 1)] + [""]
        for i in indices:
            obj = od[i]
            if isinstance(obj, Var):
                out += _var_lines(f"{i:04X}", obj)
                continue
            out += [f"[{i:04X}]", f"ParameterName={obj.name}", f"ObjectType=0x{obj.object_type:X}",
                    f"SubNumber={len(obj.subs)}", ""]
            for s, v in enumerate(obj.subs):
                out += _var_lines(f"{i:04X}sub{s:X}", v)
    return "\n".join(out)


def main() -> int:
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else eds_path().parent  # dbc/
    for axes, name in EDS_NAMES.items():
        (folder / name).write_text(render(axes))
        print(f"wrote {folder / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
