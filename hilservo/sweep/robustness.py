"""How robust the reproduction is: Section V's 9 qualitative claims over a family of machines.

The sweep ``robustness.toml`` (shipped beside this module) samples machine profiles around ``paper_xy``
and runs both tables on each. ``analyse`` checks each claim on each profile, gives the share of
profiles on which it holds (with a 95 % Wilson interval), and, for a claim that fails somewhere, the
parameter that decides it: the single split ``parameter < t`` (or ``>``) that best separates the
profiles where it holds from those where it fails (balanced accuracy).
"""

from __future__ import annotations

import importlib.resources
import math
from pathlib import Path

import numpy as np

INDEXES = ("e_max_um", "l2_e_um")


def spec_path() -> Path:
    return Path(str(importlib.resources.files("hilservo.sweep").joinpath("robustness.toml")))


def _value(row: dict, axis: str, index: str) -> float:
    """An index of a run, infinite where the run was not stable (a worse result than any number)."""
    if row["stable"] not in (True, "true"):
        return math.inf
    return float(row[f"{axis}_{index}"])


def _less(a: dict, b: dict) -> bool:
    return all(_value(a, ax, i) < _value(b, ax, i) for ax in "xy" for i in INDEXES)


def _stable(row: dict) -> bool:
    return row["stable"] in (True, "true")


def claims(runs: dict) -> list[tuple[str, bool]]:
    """Section V's 9 qualitative claims on one profile: ``runs[set][controller]`` -> a results row."""
    out = []
    for n in (1, 2, 3):
        r = runs[n]
        out.append((f"Set {n}: ARC < DOB < PD on e_M and L2[e], both axes",
                    _stable(r["arc"]) and _less(r["arc"], r["dob"]) and _less(r["dob"], r["pd"])))
    for n in (4, 5, 6, 8):
        r = runs[n]
        out.append((f"Set {n}: ARC < DOB on e_M and L2[e], both axes (or DOB not stable)",
                    _stable(r["arc"]) and (not _stable(r["dob"]) or _less(r["arc"], r["dob"]))))
    out.append(("Set 7 (Jn = J_id / 3): DOB not stable", not _stable(runs[7]["dob"])))
    arc7, arc2 = runs[7]["arc"], runs[2]["arc"]
    out.append(("Set 7: ARC stable, within 1.5x its Set 2 e_M and L2[e]",
                _stable(arc7) and _stable(arc2) and all(_value(arc7, ax, i) <= 1.5 * _value(arc2, ax, i)
                                                        for ax in "xy" for i in INDEXES)))
    return out


def by_profile(rows: list[dict]) -> dict[int, dict]:
    profiles: dict[int, dict] = {}
    for r in rows:
        profiles.setdefault(int(r["sample"]), {}).setdefault(int(r["set"]), {})[r["controller"]] = r
    return profiles


def best_split(x: np.ndarray, holds: np.ndarray) -> tuple[float, str, float]:
    """(threshold, side where the claim fails: "<" or ">", balanced accuracy) of the best single split."""
    order = np.argsort(x)
    xs, hs = x[order], holds[order]
    n_fail, n_hold = np.sum(~hs), np.sum(hs)
    best = (math.nan, "<", 0.0)
    for i in range(1, xs.size):
        if xs[i] == xs[i - 1]:
            continue
        below_fail, below_hold = np.sum(~hs[:i]), np.sum(hs[:i])
        for side, tpr, tnr in (("<", below_fail / n_fail, (n_hold - below_hold) / n_hold),
                               (">", (n_fail - below_fail) / n_fail, below_hold / n_hold)):
            acc = 0.5 * (tpr + tnr)
            if acc > best[2]:
                best = (0.5 * (xs[i] + xs[i - 1]), side, acc)
    return best


def analyse(rows: list[dict], param_names: list[str], base_runs: dict | None = None) -> list[dict]:
    """One entry per claim: the share of profiles on which it holds, its interval, and the deciding split."""
    from scipy.stats import binomtest

    profiles = by_profile(rows)
    complete = {k: v for k, v in profiles.items() if len(v) == 8}
    keys = sorted(complete)
    table = [claims(complete[k]) for k in keys]
    base = claims(base_runs) if base_runs else None
    values = {p: np.array([float(complete[k][2]["arc"][p]) for k in keys]) for p in param_names}
    out = []
    for j in range(len(table[0]) if table else 0):
        holds = np.array([t[j][1] for t in table])
        k, n = int(holds.sum()), holds.size
        ci = binomtest(k, n).proportion_ci(method="wilson")
        entry = {"claim": table[0][j][0], "holds": k, "profiles": n, "share": k / n,
                 "ci95": [round(ci.low, 3), round(ci.high, 3)], "on_paper_xy": base[j][1] if base else None}
        if 0 < k < n:
            splits = sorted(((p, *best_split(values[p], holds)) for p in param_names), key=lambda s: -s[3])
            p, t, side, acc = splits[0]
            fails = (values[p] < t) if side == "<" else (values[p] > t)
            entry["decided_by"] = {"parameter": p, "fails_when": f"{p} {side} {t:.3f}", "balanced_accuracy":
                                   round(acc, 3), "share_failing_there": round(float(np.mean(~holds[fails])), 3),
                                   "runner_up": f"{splits[1][0]} ({splits[1][3]:.2f})" if len(splits) > 1 else None}
        out.append(entry)
    return out


def format_markdown(result: list[dict], profiles: int, note: str = "") -> str:
    lines = [f"| # | Section V claim | holds on ({profiles} profiles) | 95 % interval | on paper_xy | where it "
             "fails (best single split, balanced accuracy) |", "|---|---|---|---|---|---|"]
    for i, r in enumerate(result, 1):
        d = r.get("decided_by")
        where = (f"{d['fails_when']} ({d['balanced_accuracy']:.2f}; next: {d['runner_up']})" if d else
                 ("never fails" if r["holds"] == r["profiles"] else "fails everywhere"))
        base = {True: "holds", False: "fails", None: "-"}[r["on_paper_xy"]]
        lines.append(f"| {i} | {r['claim']} | {r['share']:.1%} ({r['holds']}) | {r['ci95'][0]:.1%} - "
                     f"{r['ci95'][1]:.1%} | {base} | {where} |")
    if note:
        lines.append("")
        lines.append(note)
    return "\n".join(lines)
