"""Worst-case CAN bus load of one control cycle, computed from the DBC.

Frame lengths follow can-utils' ``canbusload`` worst-case mode (canframelen.c, CFL_WORSTCASE): a classic
frame with an 11-bit ID takes at most ``55 + 10 * DLC`` bits on the wire with bit stuffing (29-bit ID:
``80 + 10 * DLC``), inter-frame space included.
"""

from __future__ import annotations

from dataclasses import dataclass

from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.protocol import Protocol

CYCLIC_FRAMES = ("SYNC", "ENCODER", "DAC_COMMAND")
HEARTBEAT_PERIOD_S = 0.1
BUDGET_FRACTION = 0.75


def worst_case_bits(dlc: int, extended: bool = False) -> int:
    """can-utils canbusload's worst-case length of a classic CAN frame, in bits."""
    return (80 if extended else 55) + 10 * dlc


@dataclass(frozen=True)
class FrameLoad:
    name: str
    frame_id: int
    dlc: int
    bits: int
    per_cycle: float  # how many of this frame one cycle carries (fractional for slower frames)


def cycle_load(protocol: Protocol, bitrate: int = 1_000_000, period_s: float = PERIOD_S) -> dict:
    """Per-cycle frames, their worst-case bits and the load as a fraction of the bus."""
    frames = [FrameLoad(n, protocol.messages[n].frame_id, protocol.messages[n].length,
                        worst_case_bits(protocol.messages[n].length), 1.0) for n in CYCLIC_FRAMES]
    hb = protocol.drive_state
    heartbeat = FrameLoad(hb.name, hb.frame_id, hb.length, worst_case_bits(hb.length),
                          period_s / HEARTBEAT_PERIOD_S)
    capacity = bitrate * period_s
    cyclic_bits = sum(f.bits for f in frames)
    average_bits = cyclic_bits + heartbeat.bits * heartbeat.per_cycle
    return {
        "bitrate": bitrate,
        "period_us": period_s * 1e6,
        "capacity_bits_per_cycle": capacity,
        "frames": [f.__dict__ for f in frames + [heartbeat]],
        "cyclic_bits": cyclic_bits,
        "cyclic_load": cyclic_bits / capacity,
        "average_load": average_bits / capacity,
        "peak_cycle_load": (cyclic_bits + heartbeat.bits) / capacity,
        "budget": BUDGET_FRACTION,
        "within_budget": cyclic_bits / capacity <= BUDGET_FRACTION,
        "shortest_period_us": round(cyclic_bits / (bitrate * BUDGET_FRACTION) * 1e6, 1),
    }


def check_fits(load: dict, layout: str) -> None:
    """Raise ValueError, in one line naming the shortest period that fits, if ``load`` is over the budget."""
    if not load["within_budget"]:
        raise ValueError(f"{layout}: {load['cyclic_bits']} bits a cycle are {100 * load['cyclic_load']:.0f} % of "
                         f"{load['bitrate'] / 1e6:g} Mbit/s at a period of {load['period_us'] / 1e3:g} ms, over the "
                         f"{100 * load['budget']:.0f} % budget; the shortest period that fits is "
                         f"{load['shortest_period_us'] / 1e3:g} ms (--period-ms)")


def format_load(load: dict) -> str:
    rows = [f"bus {load['bitrate'] / 1e6:g} Mbit/s, period {load['period_us']:g} us: "
            f"{load['capacity_bits_per_cycle']:g} bits per cycle (worst-case stuffing, as canbusload)"]
    rows.append(f"{'frame':<14}{'id':>6}{'dlc':>5}{'bits':>6}{'per cycle':>11}")
    for f in load["frames"]:
        rows.append(f"{f['name']:<14}{f['frame_id']:>#6x}{f['dlc']:>5}{f['bits']:>6}{f['per_cycle']:>11.4g}")
    verdict = "within" if load["within_budget"] else "OVER"
    rows.append(f"cyclic load   {load['cyclic_bits']} bits = {100 * load['cyclic_load']:.2f} % "
                f"({verdict} the {100 * load['budget']:.0f} % budget)")
    rows.append(f"average load  {100 * load['average_load']:.2f} % (heartbeat every "
                f"{HEARTBEAT_PERIOD_S * 1e3:g} ms included)")
    rows.append(f"peak cycle    {100 * load['peak_cycle_load']:.2f} % (a cycle that also carries a heartbeat)")
    return "\n".join(rows)
