"""``hilservo estop | reset | disable --profile cia402``: controlwords from any terminal, confirmed by the
statuswords. E-stop is the CiA 402 quick stop (both axes to Quick stop active, then Switch on disabled);
reset is a fault reset (bit 7 rising); disable is Disable voltage. They use the EDS's default RPDO2 and
TPDO2 layout (both controlwords, both statuswords), which the master writes too. RPDOs reach the drive only
while it is NMT operational; a drive that is not has its outputs off already."""

from __future__ import annotations

import struct
import time

import can

from hilservo.cia402 import objects as o

WORDS = {"estop": (o.CW_QUICK_STOP,), "reset": (o.CW_DISABLE_VOLTAGE, o.CW_FAULT_RESET),
         "disable": (o.CW_DISABLE_VOLTAGE,)}
CONFIRMS = {"estop": (o.QUICK_STOP_ACTIVE, o.SWITCH_ON_DISABLED), "reset": (o.SWITCH_ON_DISABLED,),
            "disable": (o.SWITCH_ON_DISABLED,)}


def state_command(bus: can.BusABC, node_id: int, which: str, timeout_s: float = 1.0) -> bool:
    """Send ``which``'s controlwords (again every 100 ms); True once both statuswords confirm it."""
    words = WORDS[which]
    end, resend, step = time.perf_counter() + timeout_s, 0.0, 0
    while time.perf_counter() < end:
        now = time.perf_counter()
        if now >= resend:
            word = words[min(step, len(words) - 1)]
            bus.send(can.Message(arbitration_id=o.RPDO2 + node_id, is_extended_id=False,
                                 data=struct.pack("<HH", word, word)))
            step += 1
            resend = now + 0.1
        msg = bus.recv(0.02)
        if msg is None or msg.arbitration_id != o.TPDO2 + node_id or msg.dlc != 4 or step < len(words):
            continue
        states = [o.state_of(sw) for sw in struct.unpack("<HH", msg.data)]
        if all(s in CONFIRMS[which] for s in states):
            return True
    return False
