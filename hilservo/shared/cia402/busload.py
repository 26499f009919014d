"""Worst-case bus load of a CiA 402 cycle (``hilservo busload --profile cia402``), beside the layouts that do
not fit. Frame lengths as ``hilservo.shared.busload`` (can-utils canbusload's worst case: 55 + 10 DLC bits)."""

from __future__ import annotations

from hilservo.shared.busload import BUDGET_FRACTION, worst_case_bits
from hilservo.shared.cia402 import objects as o
from hilservo.shared.pacing import PERIOD_S

CHOSEN = (("SYNC + counter (0x1019)", o.SYNC_ID, 1), ("TPDO1 2 x position (INTEGER32)", o.TPDO1 + 1, 8),
          ("RPDO1 2 x target torque (INTEGER16)", o.RPDO1 + 1, 4))


def chosen(nodes: tuple[int, ...] = (), csp: bool = False) -> tuple:
    """The cyclic frames of the layout hilservo's master writes: the dual-axis node's, or one TPDO1 and one
    RPDO1 per single-axis node (in CSP: position + torque actual, and the target position)."""
    if not nodes:
        return CHOSEN
    frames: list[tuple[str, int, int]] = [CHOSEN[0]]
    for axis, n in zip("xy", nodes):
        if csp:
            frames += [(f"TPDO1 node {n} ({axis}) position, torque actual", o.TPDO1 + n, 6),
                       (f"RPDO1 node {n} ({axis}) target position (INTEGER32)", o.RPDO1 + n, 4)]
        else:
            frames += [(f"TPDO1 node {n} ({axis}) position (INTEGER32)", o.TPDO1 + n, 4),
                       (f"RPDO1 node {n} ({axis}) target torque (INTEGER16)", o.RPDO1 + n, 2)]
    return tuple(frames)

ALTERNATIVES = {
    "the same without the SYNC counter": ((0, 1), (8, 1), (4, 1)),
    "two single-axis nodes (SYNC, 2 TPDO of 4 B, 2 RPDO of 2 B)": ((0, 1), (4, 2), (2, 2)),
    "statuswords cyclic too (SYNC + counter, TPDO1 8 B, TPDO2 4 B, RPDO1 4 B)": ((1, 1), (8, 1), (4, 1), (4, 1)),
}


def cycle_load(bitrate: int = 1_000_000, period_s: float = PERIOD_S, nodes: tuple[int, ...] = (),
               csp: bool = False) -> dict:
    capacity = bitrate * period_s
    frames: list[dict] = [{"name": n, "frame_id": fid, "dlc": dlc, "bits": worst_case_bits(dlc), "per_cycle": 1.0}
                          for n, fid, dlc in chosen(nodes, csp)]
    cyclic = sum(f["bits"] for f in frames)
    count = max(len(nodes), 1)
    heartbeat = count * worst_case_bits(1) * period_s / (o.HEARTBEAT_MS * 1e-3)
    # TPDO2 and RPDO2 of each node at their 100 ms event timer
    status_events = count * 2 * worst_case_bits(4 if not nodes else 2) * period_s / 0.1
    alternatives = {name: sum(worst_case_bits(dlc) * k for dlc, k in layout) / capacity
                    for name, layout in ALTERNATIVES.items()}
    return {"profile": "cia402", "bitrate": bitrate, "period_us": period_s * 1e6, "capacity_bits_per_cycle": capacity,
            "frames": frames, "cyclic_bits": cyclic, "cyclic_load": cyclic / capacity,
            "average_load": (cyclic + heartbeat + status_events) / capacity,
            "budget": BUDGET_FRACTION, "within_budget": cyclic / capacity <= BUDGET_FRACTION,
            "shortest_period_us": round(cyclic / (bitrate * BUDGET_FRACTION) * 1e6, 1),
            "alternatives": alternatives}


WIDTH = 46


def format_load(load: dict) -> str:
    rows = [f"CiA 402, bus {load['bitrate'] / 1e6:g} Mbit/s, period {load['period_us']:g} us: "
            f"{load['capacity_bits_per_cycle']:g} bits per cycle (worst-case stuffing, as canbusload)",
            f"{'frame':<{WIDTH}}{'id':>7}{'dlc':>5}{'bits':>6}"]
    for f in load["frames"]:
        rows.append(f"{f['name']:<{WIDTH}}{f['frame_id']:>#7x}{f['dlc']:>5}{f['bits']:>6}")
    verdict = "within" if load["within_budget"] else "OVER"
    rows.append(f"cyclic load {load['cyclic_bits']} bits = {100 * load['cyclic_load']:.2f} % ({verdict} the "
                f"{100 * load['budget']:.0f} % budget; it fits from a period of {load['shortest_period_us']:g} us)")
    rows.append(f"average load {100 * load['average_load']:.2f} % (heartbeat every {o.HEARTBEAT_MS} ms and the "
                "statusword / controlword event PDOs at their 100 ms event timer)")
    rows.append("layouts that were not chosen:")
    for name, share in load["alternatives"].items():
        rows.append(f"  {100 * share:6.2f} %  {name}" + ("" if share <= load["budget"] else "  (does not fit)"))
    return "\n".join(rows)
