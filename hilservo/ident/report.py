"""What an identification leaves: ``identified.toml`` (the scenario schema, so firmware-sim can run the
machine found and the laws can be designed from it), ``identification.json`` (every estimate with its 95 %
interval, the fits' points) and ``bode.png`` (the measured response against the fitted model)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

# scenario keys, in the order of firmware_sim/scenarios/paper_xy.toml, and the estimate each one takes
SCENARIO_KEYS = (
    ("inertia_v_per_m_s2", "inertia"),
    ("damping_v_per_m_s", "damping"),
    ("coulomb_friction_v", "coulomb"),
    ("stiction_v", "stiction"),
    ("strengthening_friction_v", "strengthening"),
    ("strengthening_speed_m_s", "strengthening_speed"),
    ("table_fraction", "table_fraction"),
    ("resonance_hz", "resonance_hz"),
    ("resonance_damping", "resonance_damping"),
    ("amplifier_lag_s", "amplifier_lag_s"),
)


def scenario_toml(result: dict, name: str = "identified") -> str:
    """``identified.toml``: each axis's estimates under the scenario's key names, the interval beside each."""
    lines = ["# Identified over the bus by `hilservo identify` (hilservo/ident): each value with its 95 % interval.",
             f"# Run: mode {result['mode']}, profile {result['profile']}, {result['cycles']} cycles "
             f"({result['seconds']:.1f} s of schedule), travel used +-{result['travel_used_mm']:.1f} mm.",
             'schema = "hilservo-scenario/1"', f'name = "{name}"',
             f'description = "identified by hilservo identify ({result["mode"]}, {result["profile"]})"', "",
             "[drive]", f"period_s = {result['period_s']!r}", ""]
    for axis in ("x", "y"):
        a = result["axes"][axis]
        lines.append(f"[axes.{axis}]")
        for key, est in SCENARIO_KEYS:
            e = a[est]
            if e.get("none"):  # the machine has none of it (``analysis.NONE_BELOW``)
                lines.append(f"{key} = 0  # none: {e['value']:.2g} +- {e['uncertainty']:.2g}")
                continue
            value = max(e["value"], 0.0)
            if key == "stiction_v":  # the scenario needs breakaway >= Coulomb; equal within the intervals
                value = max(value, 0.0 if a["coulomb"].get("none") else a["coulomb"]["value"])
            lines.append(f"{key} = {value:.6g}  # +- {e['uncertainty']:.2g}")
        lines.append(f"encoder_resolution_m = {result['resolution_m'][('x', 'y').index(axis)]!r}")
        lines.append("")
    return "\n".join(lines)


def write(result: dict, out: Path, frfs: dict, models: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    if not result["undetermined"]:  # nobody designs from values the data did not fix
        (out / "identified.toml").write_text(scenario_toml(result))
    (out / "identification.json").write_text(json.dumps(result, indent=1) + "\n")
    if not os.environ.get("HILSERVO_NO_FIGURES"):
        bode(frfs, models, result, out / "bode.png")


def bode(frfs: dict, models: dict, result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    for col, axis in enumerate(("x", "y")):
        frf, model = frfs[axis], models[axis]
        f = frf.freqs_hz
        fine = np.geomspace(f[0], f[-1], 400)
        g_model = model.response(fine, result["period_s"], result["command_delay_s"])
        mag, ph = axes[0][col], axes[1][col]
        mag.loglog(f, np.abs(frf.response) * 1e6, "o", ms=3, label=f"measured ({result['mode']})")
        mag.loglog(fine, np.abs(g_model) * 1e6, "-", label="fitted model")
        band = 1 + 2 * frf.spread / np.abs(frf.response)  # +-2 sigma, as a factor on the log axis
        mag.fill_between(f, np.abs(frf.response) / band * 1e6, np.abs(frf.response) * band * 1e6, alpha=0.3, lw=0,
                         label="2 sigma")
        ph.semilogx(f, np.degrees(np.unwrap(np.angle(frf.response))), "o", ms=3)
        ph.semilogx(fine, np.degrees(np.unwrap(np.angle(g_model))), "-")
        a = result["axes"][axis]
        mag.set_title(f"{axis}: J {a['inertia']['value']:.4g} V/(m/s^2), f_r {a['resonance_hz']['value']:.1f} Hz, "
                      f"lag {a['amplifier_lag_s']['value'] * 1e3:.3f} ms", fontsize=9)
        mag.set_ylabel("|X/U| (um/V)")
        ph.set_ylabel("phase (deg)")
        ph.set_xlabel("Hz")
        mag.grid(True, which="both", alpha=0.3)
        ph.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"frequency response, command to encoder ({result['mode']}, {result['profile']}; "
                 f"command delay {result['command_delay_s'] * 1e6:.0f} us)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
