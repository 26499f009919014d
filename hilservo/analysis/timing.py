"""Did a run's timing hold? The verdict beside ``stable``, from the run's deterministic twin and its misses.

``stable`` speaks of the physics (no divergence, no 1 mm error, no saturation). A run on the emulator can
be stable and still 25x worse than the same run in lockstep, because its timing failed: the drive did not
run when it should have, or the host paused. The twin is the same experiment run in one process with no
bus (``hilservo direct``, bit-identical to lockstep), so the ratio of a run's e_M and L2[e] to the twin's
measures what timing cost it. With real drives there is no twin, and the verdict rests on the misses.

- ``held``: every twin ratio (e_M and L2[e], both axes) within ``HELD_RATIO`` and at most ``HELD_MISSES``
  of the cycles missed (deadline misses and overruns);
- ``failed``: a twin ratio above ``FAILED_RATIO``, or more than ``FAILED_MISSES`` of the cycles missed;
- ``degraded``: between.
"""

from __future__ import annotations

from hilservo.shared.pacing import Pacing, pacing_of_label

HELD_RATIO, FAILED_RATIO = 1.5, 2.0
HELD_MISSES, FAILED_MISSES = 0.01, 0.05
RATIOS = {"e_max_ratio": ("e_M", "e_max_um"), "l2_e_ratio": ("L2[e]", "l2_e_um")}  # ratio -> (name, index)
DRIVE_STALL_NOTE_MS = 1.0  # an emulated-drive stall this long or longer is named in the advice
PLANT_LATE_SHARE = 0.01  # the plant's step is named in the advice when this share of SYNCs or more took over T/2


def twin_record(s: dict, twin: dict | None, why: str = "") -> dict:
    """``summary.json``'s ``twin``: the direct run's indexes and the ratios of the run's to them."""
    if twin is None:
        return {"available": False, "why": why}
    out: dict = {"available": True, "mode": twin["mode"], "axes": {}, "e_max_ratio": {}, "l2_e_ratio": {}}
    for axis in ("x", "y"):
        a, t = s["axes"][axis], twin["axes"][axis]
        out["axes"][axis] = {"e_max_um": t["e_max_um"], "l2_e_um": t["l2_e_um"]}
        out["e_max_ratio"][axis] = _ratio(a["e_max_um"], t["e_max_um"])
        out["l2_e_ratio"][axis] = _ratio(a["l2_e_um"], t["l2_e_um"])
    return out


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else round(a / b, 3)


def verdict(s: dict) -> dict:
    """``summary.json``'s ``timing_verdict``: ``held``, ``degraded`` or ``failed``, why, and what to do."""
    t = s["timing"]
    cycles = max(t.get("cycles") or 0, 1)
    missed = (t.get("deadline_misses") or 0) / cycles
    twin = s.get("twin") or {}
    entries = [(r, axis, key) for key in RATIOS for axis, r in (twin.get(key) or {}).items() if r is not None]
    worst_entry = max(entries, key=lambda e: e[0], default=None)  # the first of equals, in RATIOS order
    worst = None if worst_entry is None else worst_entry[0]
    pacing = pacing_of_label(s["mode"])
    if pacing is None or not pacing.on_wall_clock:  # no wall clock: timing cannot fail
        return {"verdict": "held", "worst_twin_ratio": worst, "missed_share": round(missed, 5), "why": [],
                "advice": []}
    why = []
    if worst_entry is not None and worst_entry[0] > HELD_RATIO:
        _, axis, key = worst_entry
        name, index = RATIOS[key]
        ours, theirs = s["axes"][axis][index], twin["axes"][axis][index]
        why.append(f"{name} {axis} {ours:.2f} um is {worst:.1f}x its deterministic twin's {theirs:.2f} um")
    if missed > HELD_MISSES:
        why.append(f"{t['deadline_misses']} of {t['cycles']} cycles missed their command ({100 * missed:.1f} %)")
    if (worst is not None and worst > FAILED_RATIO) or missed > FAILED_MISSES:
        result = "failed"
    elif why:
        result = "degraded"
    else:
        result = "held"
    return {"verdict": result, "worst_twin_ratio": worst, "missed_share": round(missed, 5), "why": why,
            "advice": advice(s) if result != "held" else []}


def advice(s: dict) -> list[str]:
    """What the run's own records say caused it, and what to do."""
    t, out = s["timing"], []
    drive = s.get("drive") or {}
    stalls = drive.get("worst_stalls") or []
    longest_ms = max((st.get("gap_us") or 0 for st in stalls), default=0) / 1e3
    if drive.get("loop_stalls") and longest_ms >= DRIVE_STALL_NOTE_MS:
        out.append(f"the emulated drive's process was held up {drive['loop_stalls']} times (longest "
                   f"{longest_ms:.1f} ms): another process used the drive's CPU")
    plant = drive.get("plant_step") or {}
    if plant.get("over_half_period", 0) > PLANT_LATE_SHARE * (drive.get("cycles") or 0):  # not a pause or two
        out.append(f"the drive's plant took more than half the period to step on {plant['over_half_period']} "
                   f"SYNCs (longest {plant['longest_us'] / 1e3:.2f} ms): the drive's own lateness")
    if t.get("drive_paced_cycles"):
        out.append(f"the drive answered later than the period on {t['drive_paced_cycles']} cycles and paced the "
                   "rig (waited for, not missed)")
    if t.get("host_pauses"):
        out.append(f"this host paused the controller {t['host_pauses']} times (longest {t['host_pause_max_ms']:g} ms)")
    strict = pacing_of_label(s["mode"]) is Pacing.REALTIME
    if strict and (s.get("host") or {}).get("chosen_mode") == Pacing.REALTIME.value:
        out.append("auto chose strict real time from its probe, but it did not hold during the run: with the "
                   "emulator, --mode paced is the safe choice")
    elif strict:
        out.append("strict real time did not hold here: rerun with --mode paced")
    elif not out:
        out.append("rerun on a quieter machine, or with --mode lockstep for deterministic figures")
    return out


EXIT_OK, EXIT_STOPPED, EXIT_TIMING_FAILED = 0, 1, 3  # 2: a bad argument, file or bus (hilservo.shared.options)


def exit_code(s: dict) -> int:
    """A run's exit status: 0 completed with its timing held or degraded, 1 stopped early or its keep
    policy's keeper failed (its record is not the one asked for), 3 completed but its timing failed (its
    figures say more about the host than about the controller)."""
    if not s["completed"] or (s.get("keep") or {}).get("failed"):
        return EXIT_STOPPED
    return EXIT_TIMING_FAILED if (s.get("timing_verdict") or {}).get("verdict") == "failed" else EXIT_OK


def headline(s: dict) -> str | None:
    """The line printed first when timing did not hold; None when it held."""
    v = s.get("timing_verdict") or {}
    if v.get("verdict") in (None, "held"):
        return None
    return f"TIMING {v['verdict'].upper()}: " + "; ".join(v["why"]) + (". " + "; ".join(v["advice"]) if v["advice"]
                                                                         else "")
