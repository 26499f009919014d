"""``hilservo estop | reset | disable --profile cia402``: controlwords from any terminal, confirmed by the
statuswords. E-stop is the CiA 402 quick stop (both axes to Quick stop active, then Switch on disabled);
reset is a fault reset (bit 7 rising); disable is Disable voltage. They use the EDS's default RPDO2 and
TPDO2 layout (the node's controlwords and statuswords: two in the dual-axis node, one in a single-axis
node), which the master writes too. RPDOs reach the drive only
while it is NMT operational; a drive that is not has its outputs off already."""

from __future__ import annotations

import struct
import time

import can

from hilservo.shared.cia402 import objects as o

WORDS = {"estop": (o.CW_QUICK_STOP,), "reset": (o.CW_DISABLE_VOLTAGE, o.CW_FAULT_RESET),
         "disable": (o.CW_DISABLE_VOLTAGE,)}
CONFIRMS = {"estop": (o.QUICK_STOP_ACTIVE, o.SWITCH_ON_DISABLED), "reset": (o.SWITCH_ON_DISABLED,),
            "disable": (o.SWITCH_ON_DISABLED,)}


def state_command(bus: can.BusABC, node_id: int, which: str, timeout_s: float = 1.0,
                  nodes: tuple[int, ...] = ()) -> bool:
    """Send ``which``'s controlwords (again every 100 ms) to the dual-axis node ``node_id``, or to each
    single-axis node of ``nodes``; True once every statusword confirms it."""
    words = WORDS[which]
    layout = {n: struct.Struct("<H") for n in nodes} if nodes else {node_id: struct.Struct("<HH")}
    confirmed: dict[int, bool] = dict.fromkeys(layout, False)
    end, resend, step = time.perf_counter() + timeout_s, 0.0, 0
    while time.perf_counter() < end:
        now = time.perf_counter()
        if now >= resend:
            word = words[min(step, len(words) - 1)]
            for n, codec in layout.items():
                bus.send(can.Message(arbitration_id=o.RPDO2 + n, is_extended_id=False,
                                     data=codec.pack(*[word] * (codec.size // 2))))
            step += 1
            resend = now + 0.1
        msg = bus.recv(0.02)
        if msg is None or step < len(words):
            continue
        n = msg.arbitration_id - o.TPDO2
        status = layout.get(n)
        if status is None or msg.dlc != status.size:
            continue
        confirmed[n] = all(o.state_of(sw) in CONFIRMS[which] for sw in status.unpack(msg.data))
        if all(confirmed.values()):
            return True
    return False


def terminal_command(bus: can.BusABC, profile, which: str) -> bool:
    """``Profile.state_command`` of the CiA 402 profile: ``which`` to its node or nodes."""
    return state_command(bus, profile.node_id, which, nodes=profile.nodes)
