"""The laws designed from an identified machine, the way Section V designs them from J_id and B_id.

- nominal model (ZPETC, PD, DOB's J_n, B_n; ARC's J_n, B_n): the identified J and B;
- friction compensation f_M (eq. (29)): the identified breakaway level, as the paper took the voltage that
  initiates motion;
- PD: the paper's corner wn = 200 rad/s, lowered where a heavier axis would raise Kd = 2 J wn - B above the
  paper's (the chatter index grows with Kd: one encoder count through the backward difference is Kd * 1 um / T);
- DOB: tau scaled from the paper's 6 ms (on the paper's table, whose first resonance the emulator puts at
  40 Hz) by 40 Hz over the identified resonance: the Q filter's bandwidth stays as far below the neglected
  dynamics as it was (Section V-C-2);
- ARC: K = 350 J_id and Gamma = 5000 J_id as in Section V-C-3, with J_id the identified J; the bounds of
  the disturbance estimate cover the identified moving friction (Coulomb + strengthening, plus their
  intervals) at least twice, and never less than the paper's +-2 V.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from hilservo.controllers.base import PAPER_NOMINAL
from hilservo.controllers.dob import PAPER_TAU_S
from hilservo.rig.experiment import ControllerConfig

PAPER_WN = 200.0
PAPER_RESONANCE_HZ = 40.0  # the emulator's paper_xy table (docs/machine-profile.md)
PAPER_D_BOUND_V = 2.0


def load_identified(path: Path | str) -> dict:
    """Per axis the values ``design`` takes, from an ``identified.toml`` (or any scenario file)."""
    from firmware_sim.scenario import load_scenario

    return machine_of(load_scenario(path))


def machine_of(scenario) -> dict:
    """Per axis the values ``design`` takes, from a scenario (an identified one, or a machine's own)."""
    out = {}
    axes = scenario.true_axes("designing laws from the machine")
    for i, axis in enumerate(("x", "y")):
        p = axes[i]
        out[axis] = {"inertia": p.inertia, "damping": p.damping, "coulomb": p.coulomb, "stiction": p.stiction,
                     "strengthening": p.strengthening_v, "resonance_hz": p.resonance_hz,
                     "table_fraction": p.table_fraction}
    return out


def design(machine: dict, base: ControllerConfig | None = None, uncertainty: dict | None = None) -> ControllerConfig:
    """``base`` (the law, its other settings) with everything the machine determines replaced (module
    docstring). ``uncertainty``: per axis the 95 % half-widths of the estimates, for ARC's bounds."""
    base = base or ControllerConfig()
    ax = [machine["x"], machine["y"]]
    nominal = ((ax[0]["inertia"], ax[0]["damping"]), (ax[1]["inertia"], ax[1]["damping"]))
    kd_paper = [2 * PAPER_NOMINAL[k][0] * PAPER_WN - PAPER_NOMINAL[k][1] for k in ("x", "y")]
    wn = min(PAPER_WN, *[(kd_paper[i] + a["damping"]) / (2 * a["inertia"]) for i, a in enumerate(ax)])
    resonances = [a["resonance_hz"] for a in ax if a.get("resonance_hz")]
    tau = PAPER_TAU_S * PAPER_RESONANCE_HZ / min(resonances) if resonances else PAPER_TAU_S
    bound = PAPER_D_BOUND_V
    for axis, a in zip(("x", "y"), ax):
        u = (uncertainty or {}).get(axis, {})
        moving = a["coulomb"] + a.get("strengthening", 0.0) + u.get("coulomb", 0.0) + u.get("strengthening", 0.0)
        bound = max(bound, 2 * moving)
    return dataclasses.replace(
        base, nominal=nominal, friction_v=(ax[0]["stiction"], ax[1]["stiction"]), wn=round(wn, 3),
        tau_s=round(tau, 6), gain_reference_j=(ax[0]["inertia"], ax[1]["inertia"]), d_bounds_v=(-bound, bound))


def describe(cfg: ControllerConfig) -> dict:
    return {"nominal": {"x": list(cfg.nominal[0]), "y": list(cfg.nominal[1])},
            "friction_v": list(cfg.friction_v), "wn_rad_s": cfg.wn, "tau_s": cfg.tau_s,
            "arc_k": [cfg.k_per_j * j for j in cfg.gain_reference_j],
            "arc_gamma": [cfg.gamma_per_j * j for j in cfg.gain_reference_j], "d_bounds_v": list(cfg.d_bounds_v)}
