"""A seeded family of machines unlike the paper's, and the judge of an identification against their truth.

Each machine is ``paper_xy`` with, per axis, J and B from x0.3 to x3 of the paper's, the first resonance
15-150 Hz with damping 0.02-0.3, a table fraction 0.3-0.9 and an amplifier lag 0.05-3 ms (log-uniform but
the fraction), the paper's friction. An identification is judged value by value: written within the
issue-19 tolerance of the truth, refused (the command said why, nothing written), or wrong: written outside
the tolerance. Identification must never give the last.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from firmware_sim.scenario import Scenario, builtin_scenario_path, parse_scenario
from hilservo.ident.analysis import DETERMINED as TOLERANCE  # the issue-19 tolerances, which intervals meet too
from hilservo.ident.analysis import NONE_BELOW
from hilservo.shared.schema import load_toml

RANGES = {"inertia_factor": (0.3, 3.0), "damping_factor": (0.3, 3.0), "resonance_hz": (15.0, 150.0),
          "resonance_damping": (0.02, 0.3), "amplifier_lag_s": (0.05e-3, 3e-3)}
TABLE_FRACTION = (0.3, 0.9)


@dataclass(frozen=True)
class Machine:
    name: str
    scenario: Scenario
    drawn: dict  # per axis the drawn values, for the record


def _log_uniform(rng: random.Random, lo: float, hi: float) -> float:
    return math.exp(rng.uniform(math.log(lo), math.log(hi)))


def draw(n: int, seed: int) -> list[Machine]:
    """``n`` machines, the same for the same ``seed``."""
    rng = random.Random(seed)
    base = load_toml(builtin_scenario_path("paper_xy"))
    machines = []
    for k in range(n):
        data = {**base, "name": f"family-{seed}-{k}", "axes": {a: dict(t) for a, t in base["axes"].items()}}
        drawn = {}
        for axis, table in data["axes"].items():
            d = {key: _log_uniform(rng, *RANGES[key]) for key in RANGES}
            d["table_fraction"] = rng.uniform(*TABLE_FRACTION)
            table["inertia_v_per_m_s2"] *= d["inertia_factor"]
            table["damping_v_per_m_s"] *= d["damping_factor"]
            for key in ("resonance_hz", "resonance_damping", "amplifier_lag_s", "table_fraction"):
                table[key] = d[key]
            drawn[axis] = {key: round(v, 6) for key, v in d.items()}
        machines.append(Machine(data["name"], parse_scenario(data, data["name"]), drawn))
    return machines


def truth(scenario: Scenario, axis: int) -> dict:
    p = scenario.axes[axis]
    return {"inertia": p.inertia, "damping": p.damping, "coulomb": p.coulomb, "stiction": p.stiction,
            "resonance_hz": p.resonance_hz, "amplifier_lag_s": p.amplifier_lag_s}


def judge(result: dict | None, scenario: Scenario) -> dict:
    """Per axis and value: ``within`` / ``wrong`` (written, and how far off), or all ``refused`` when the
    identification wrote nothing (``result`` None)."""
    out = {}
    for i, axis in enumerate(("x", "y")):
        t = truth(scenario, i)
        row: dict[str, dict] = {}
        for key, tol in TOLERANCE.items():
            if result is None:
                row[key] = {"verdict": "refused"}
                continue
            e = result["axes"][axis][key]
            if e.get("none"):  # written as 0: right only where the truth is within the bound of none
                row[key] = {"verdict": "within" if abs(t[key]) <= NONE_BELOW.get(key, 0.0) else "wrong",
                            "none": True}
                continue
            error = e["value"] / t[key] - 1
            row[key] = {"verdict": "within" if abs(error) <= tol else "wrong", "error": round(error, 4),
                        "half_width": round(e["uncertainty"] / t[key], 4)}
        out[axis] = row
    return out


def tally(judged: list[dict]) -> dict:
    """Per value: how many axes had it written within tolerance, refused, wrong."""
    counts = {key: {"within": 0, "refused": 0, "wrong": 0} for key in TOLERANCE}
    for j in judged:
        for axis in j.values():
            for key, v in axis.items():
                counts[key][v["verdict"]] += 1
    return counts
