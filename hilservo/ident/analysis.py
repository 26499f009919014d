"""From a finished identification run (its signal log) to the estimates of both axes (``estimate``)."""

from __future__ import annotations

import numpy as np

from hilservo.ident import estimate as est
from hilservo.ident.program import Program
from hilservo.loop.signal_log import INDEX
from hilservo.shared.pacing import pacing_of_label

# an estimate whose 95 % interval is wider than this share of its value (the issue-19 tolerances) is not
# determined: no identified.toml is written, and the command says which and why
DETERMINED = {"inertia": 0.05, "damping": 0.05, "coulomb": 0.15, "stiction": 0.15, "resonance_hz": 0.05,
              "amplifier_lag_s": 0.30}
# a fit whose reduced chi-square exceeds this is not the machine's model: the measured response is not what a
# two-mass axis behind a first-order lag gives, and the intervals that assume it are not to be trusted (the
# axes of a seeded family of 60 machines fitted at 0.2-31 where every value came within its tolerance; the
# fits at 43-1900 held values up to 98 % off inside intervals of 3-30 %: docs/identify.md)
CHI2_LIMIT = 30.0
# an estimate within this of zero, interval and all, is the machine having none of it: written as 0 and
# called "none", judged by this absolute bound instead of a share of a value that is not there; an axis whose
# response the rigid model fits as well has no table share and no resonance to find
NONE_BELOW = {"coulomb": 0.01, "stiction": 0.01, "amplifier_lag_s": 40e-6}  # V, V, s (a tenth of the period)
RIGID_ONLY = ("table_fraction", "resonance_hz", "resonance_damping")  # none where the axis fits as rigid
TRANSIT_UNCERTAINTY_S = 30e-6  # the frames' transit, which the controller does not see (udp_multicast, CAN)


def command_delay_s(summary: dict, data: np.ndarray, lockstep_delay_s: float) -> tuple[float, float]:
    """When a command acts after its SYNC, and the uncertainty of that: in lockstep the drive's definition
    (the emulator's ``lockstep_command_delay_s``, exact); else when this controller sent it, the median over
    the run of SYNC to ENCODER plus compute and send. The drive's own round trip differs from it by the
    frames' transit (``TRANSIT_UNCERTAINTY_S``) and varies cycle to cycle (half the interquartile range)."""
    pacing = pacing_of_label(summary["mode"])
    if pacing is None or not pacing.on_wall_clock:  # direct or lockstep: the drive's own definition
        return lockstep_delay_s, 0.0
    spent = data[:, INDEX["enc_wait_us"]] + data[:, INDEX["compute_us"]]
    spent = spent[~np.isnan(spent)] * 1e-6
    if not spent.size:
        return lockstep_delay_s, lockstep_delay_s
    q1, q2, q3 = np.percentile(spent, [25, 50, 75])
    return float(q2), float(np.hypot(TRANSIT_UNCERTAINTY_S, (q3 - q1) / 2))


def analyse(data: np.ndarray, program: Program, resolution_m: tuple[float, float], delay_s: float,
            about: dict, delay_uncertainty_s: float = 0.0) -> tuple[dict, dict, dict]:
    """(result, measured responses, fitted models) per axis. ``about``: mode, profile and such for the record.
    The delay's uncertainty goes into the fit's intervals (``estimate.fit_response``)."""
    traj, segments, _ = program.build()
    n = min(len(data), traj.cycles)
    if n < traj.cycles:
        raise est.IdentificationError(f"the run ended at cycle {n} of {traj.cycles}: no estimates from a part")
    axes, frfs, models = {}, {}, {}
    travel = 0.0
    for i, axis in enumerate(("x", "y")):
        u, x, missing, filled = est.fill_gaps(data[:n, INDEX[f"u_{axis}_v"]],
                                              data[:n, INDEX[f"{axis}_count"]] * resolution_m[i])
        travel = max(travel, float(np.nanmax(np.abs(x))))
        friction = est.friction_sweep(u, x, segments, program.period_s, missing)
        frf = est.frequency_response(u, x, segments, program, missing)
        if frf.freqs_hz.size < 12:
            raise est.IdentificationError(
                f"{axis}: {frf.freqs_hz.size} lines of the multisine stand out of the noise, need 12 (raise "
                f"--amplitude; {frf.dropped_lines} were within it)")
        damping, spread = est.operating_damping(x, segments, program, friction)
        fit = est.fit_response(frf, damping, program.period_s, delay_s, spread, delay_uncertainty_s)
        at_rest = friction["damping"].value + friction["strengthening"].value / friction["strengthening_speed"].value
        stiction = est.breakaway(u, x, segments, program, resolution_m[i], fit["inertia"].value,
                                 friction["coulomb"].value, at_rest)
        estimates = {"inertia": fit["inertia"], "damping": friction["damping"], "coulomb": friction["coulomb"],
                     "stiction": stiction, "strengthening": friction["strengthening"],
                     "strengthening_speed": friction["strengthening_speed"],
                     "table_fraction": fit["table_fraction"], "resonance_hz": fit["resonance_hz"],
                     "resonance_damping": fit["resonance_damping"], "amplifier_lag_s": fit["amplifier_lag_s"]}
        axes[axis] = {k: est.with_floor(e).as_dict() for k, e in estimates.items()}
        for key, bound in NONE_BELOW.items():
            e = axes[axis][key]
            if abs(e["value"]) + e["uncertainty"] < bound:
                e["none"] = True
        if fit["rigid"]:  # the rigid axis fits the response as well (``estimate._rigid_f_ratio``)
            for key in RIGID_ONLY:
                axes[axis][key]["none"] = True
        axes[axis]["fit"] = {"reduced_chi2": fit["reduced_chi2"], "rigid": fit["rigid"],
                             "rigid_f_ratio": fit["rigid_f_ratio"],
                             "operating_damping_v_per_m_s": damping,
                             "cycles_filled": filled, "lines_used": int(frf.freqs_hz.size),
                             "lines_in_the_noise": frf.dropped_lines,
                             "friction_points": friction["points"]}
        frfs[axis], models[axis] = frf, fit["model"]
    undetermined = [f"{axis}: the model does not fit this machine (reduced chi-square "
                    f"{axes[axis]['fit']['reduced_chi2']:.3g}, above {CHI2_LIMIT:g})" for axis in axes
                    if axes[axis]["fit"]["reduced_chi2"] > CHI2_LIMIT]
    undetermined += [f"{axis} {key} {e['value']:.4g} +- {e['uncertainty']:.2g}" for axis in axes
                     for key, e in axes[axis].items()
                     if key in DETERMINED and not e.get("none")
                     and e["uncertainty"] > DETERMINED[key] * abs(e["value"])]
    result = {"schema": "hilservo-identification/1", "undetermined": undetermined, **about,
              "period_s": program.period_s,
              "cycles": traj.cycles, "seconds": traj.cycles * program.period_s, "command_delay_s": delay_s,
              "command_delay_uncertainty_s": delay_uncertainty_s,
              "resolution_m": list(resolution_m), "travel_used_mm": travel * 1e3,
              "program": program.params(), "axes": axes}
    return result, frfs, models
