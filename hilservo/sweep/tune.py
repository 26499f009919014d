"""``hilservo tune``: the paper's gain tuning (Section V-C) as a search.

"K is gradually increased until the effect of measurement noise and neglected dynamics becomes
noticeable" (ARC), "tau is gradually reduced until it reaches its limit" (DOB). The knob moves by a factor
``step`` per run from a cautious start. The search stops at the first of:

- the run is not stable, or the chatter index c_u (eq. 31's, per axis) exceeds the limit: the bracket
  between the last good value and that one is then halved ``refine`` times (geometrically);
- e_M (the larger axis) improved by at most ``min_gain`` (5 %) over the step.

The answer is the least aggressive good run (stable, within the chatter limit) from which no other good
run improves e_M by more than ``min_gain``: going further buys chatter for no accuracy.

The chatter limit defaults to the paper's measured c_u of that set and controller plus 30 %, per axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hilservo.paper import published
from hilservo.shared.schema import ConfigError
from hilservo.sweep.spec import Base, Param, Point
from hilservo.sweep.worker import run_point


@dataclass(frozen=True)
class Knob:
    path: str
    direction: int  # +1: larger is more aggressive (K, wn); -1: smaller is (tau)
    start: float
    paper: float
    label: str


KNOBS = {
    "arc": Knob("controller.k_per_j", +1, 25.0, 350.0, "K / J_id"),
    "dob": Knob("controller.tau_s", -1, 0.05, 0.006, "tau (s)"),
    "pd": Knob("controller.wn", +1, 25.0, 200.0, "wn (rad/s)"),
}


def chatter_limits(set_number: int, controller: str, max_chatter: float | None) -> tuple[float, float]:
    if max_chatter is not None:
        return (max_chatter, max_chatter)
    ref = published.paper_cells(set_number)[controller]
    if ref["c_u_x"] is None:
        raise ConfigError(f"the paper has no c_u for set {set_number} {controller} (unstable there): give "
                          "--max-chatter")
    return (round(ref["c_u_x"] * 1.3, 4), round(ref["c_u_y"] * 1.3, 4))


def tune(set_number: int, controller: str, max_chatter: float | None = None, step: float = math.sqrt(2),
         refine: int = 4, min_gain: float = 0.05, identify: bool = True, max_runs: int = 60) -> dict:
    if controller not in KNOBS:
        raise ConfigError(f"--controller {controller!r}: tune knows arc (K), dob (tau) and pd (wn)")
    if not 1.01 <= step <= 10:
        raise ConfigError(f"--step {step:g}: must be in [1.01, 10]")
    knob = KNOBS[controller]
    limits = chatter_limits(set_number, controller, max_chatter)
    param = Param(knob.path, (knob.path,))
    base = Base(set=set_number)
    path: list[dict] = []

    def evaluate(value: float, phase: str) -> dict:
        row, _ = run_point(Point(len(path), "", None, ((knob.path, value),), base, controller), (param,), identify)
        e_m = max(row["x_e_max_um"] or math.inf, row["y_e_max_um"] or math.inf)
        within = row["stable"] and all(row[f"{a}_c_u"] is not None and row[f"{a}_c_u"] <= lim
                                       for a, lim in zip("xy", limits))
        entry = {"phase": phase, "value": value, "stable": row["stable"], "verdict": row["verdict"],
                 "x_c_u": row["x_c_u"], "y_c_u": row["y_c_u"], "x_e_max_um": row["x_e_max_um"],
                 "y_e_max_um": row["y_e_max_um"], "e_max_um": e_m, "ok": bool(within)}
        path.append(entry)
        return entry

    good = evaluate(knob.start, "start")
    if not good["ok"]:
        raise ConfigError(f"{controller} at {knob.label} = {knob.start:g} is already {_why(good, limits)}: "
                          "nothing to tune from")
    reason, bad = "", None
    while len(path) < max_runs:
        nxt = evaluate(good["value"] * step ** knob.direction, "step")
        if not nxt["ok"]:
            bad, reason = nxt, _why(nxt, limits)
            break
        gain = 1 - nxt["e_max_um"] / good["e_max_um"]
        nxt["gain"] = round(gain, 4)
        if gain <= min_gain:
            reason = (f"e_M improved by only {gain:.1%} (<= {min_gain:.0%})" if gain >= 0 else
                      f"e_M grew by {-gain:.1%}") + f" over the step to {nxt['value']:.4g}"
            break
        good = nxt
    else:
        reason = f"stopped after {max_runs} runs"
    if bad is not None:
        for _ in range(refine):
            mid = evaluate(math.sqrt(good["value"] * bad["value"]), "refine")
            if mid["ok"]:
                good = mid
            else:
                bad = mid
    good = knee([p for p in path if p["ok"]], knob.direction, min_gain)
    return {"set": set_number, "controller": controller, "parameter": knob.path, "label": knob.label,
            "chatter_limit": {"x": limits[0], "y": limits[1]}, "step": step, "answer": good["value"],
            "answer_run": good, "reason": reason, "paper": knob.paper,
            "ratio_to_paper": good["value"] / knob.paper, "path": path}


def knee(ok: list[dict], direction: int, min_gain: float) -> dict:
    """The least aggressive good run from which no other good run improves e_M by more than ``min_gain``."""
    best = min(p["e_max_um"] for p in ok)
    near = [p for p in ok if p["e_max_um"] * (1 - min_gain) <= best]
    return min(near, key=lambda p: p["value"] * direction)


def _why(entry: dict, limits) -> str:
    if not entry["stable"]:
        return f"not stable ({entry['verdict']})"
    over = [f"c_{a}u {entry[f'{a}_c_u']:.3f} > {lim:g}" for a, lim in zip("xy", limits)
            if entry[f"{a}_c_u"] is None or entry[f"{a}_c_u"] > lim]
    return "chattering: " + ", ".join(over)


def format_tune(r: dict) -> str:
    lines = [f"tune set {r['set']} {r['controller']}: {r['parameter']} ({r['label']}), chatter limit c_u <= "
             f"{r['chatter_limit']['x']:g} / {r['chatter_limit']['y']:g} (x / y), step x{r['step']:.3g}",
             f"{'phase':<8}{'value':>10}{'stable':>8}{'c_xu':>8}{'c_yu':>8}{'e_xM um':>9}{'e_yM um':>9}  verdict"]
    fmt = lambda v, f: "-" if v is None else format(v, f)
    for p in r["path"]:
        lines.append(f"{p['phase']:<8}{p['value']:>10.4g}{'yes' if p['stable'] else 'no':>8}{fmt(p['x_c_u'], '8.3f')}"
                     f"{fmt(p['y_c_u'], '8.3f')}{fmt(p['x_e_max_um'], '9.2f')}{fmt(p['y_e_max_um'], '9.2f')}  "
                     f"{'ok' if p['ok'] else 'over the limit'}")
    a = r["answer_run"]
    lines.append(f"answer: {r['parameter']} = {r['answer']:.4g} (e_M {a['x_e_max_um']:.2f} / {a['y_e_max_um']:.2f} um, "
                 f"c_u {a['x_c_u']:.3f} / {a['y_c_u']:.3f}); stopped: {r['reason']}")
    lines.append(f"the paper: {r['paper']:g}; the answer is {r['ratio_to_paper']:.2f}x the paper's")
    return "\n".join(lines)
