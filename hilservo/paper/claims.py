"""The qualitative claims of Section V and the issue's tolerances, checked on rerun tables.

``check(tables)`` takes ``{1: run_table(1), 2: run_table(2)}`` results and returns one entry per claim:
``{"claim": text, "met": bool, "detail": text}``.
"""

from __future__ import annotations

from hilservo.paper import published

TOLERANCE = {"c_u": 0.30, "l2_u": 0.25, "e_max": 2.0}


def _runs(tables: dict) -> dict:
    runs = {}
    for result in tables.values():
        for n, by_ctl in result["sets"].items():
            runs[int(n)] = by_ctl
    return runs


def _axis(s: dict, axis: str) -> dict:
    return s["axes"][axis]


def check(tables: dict) -> list[dict]:
    runs = _runs(tables)
    out = []

    def claim(text: str, met: bool, detail: str = "") -> None:
        out.append({"claim": text, "met": bool(met), "detail": detail})

    for n in (1, 2, 3):
        if n not in runs:
            continue
        for idx, label in (("e_max_um", "e_M"), ("l2_e_um", "L2[e]")):
            vals = {c: {a: _axis(runs[n][c], a)[idx] for a in "xy"} for c in ("arc", "dob", "pd")}
            ok = all(vals["arc"][a] < vals["dob"][a] < vals["pd"][a] for a in "xy")
            claim(f"Set {n}: ARC < DOB < PD on {label}, both axes", ok,
                  "; ".join(f"{a}: {vals['arc'][a]:.2f} < {vals['dob'][a]:.2f} < {vals['pd'][a]:.2f}" for a in "xy"))
    for n in (4, 5, 6, 8):
        if n not in runs:
            continue
        for idx, label in (("e_max_um", "e_M"), ("l2_e_um", "L2[e]")):
            vals = {c: {a: _axis(runs[n][c], a)[idx] for a in "xy"} for c in ("arc", "dob")}
            # a DOB run that diverged (or was unstable) beside a stable ARC run: ARC is the better one
            dob_fails = not runs[n]["dob"]["stable"]
            ok = runs[n]["arc"]["stable"] and (dob_fails or all(vals["arc"][a] < vals["dob"][a] for a in "xy"))
            claim(f"Set {n}: ARC < DOB on {label}, both axes", ok,
                  "; ".join(f"{a}: {vals['arc'][a]:.2f} < {vals['dob'][a]:.2f}" for a in "xy")
                  + (f" (DOB {runs[n]['dob']['stability']['verdict']})" if dob_fails else ""))
    if 7 in runs:
        claim("Set 7: DOB unstable", not runs[7]["dob"]["stable"])
        if 2 in runs:
            ratios = {f"{idx} {a}": _axis(runs[7]["arc"], a)[idx] / _axis(runs[2]["arc"], a)[idx]
                      for idx in ("e_max_um", "l2_e_um") for a in "xy"}
            claim("Set 7: ARC within 1.5x its own Set 2 errors", runs[7]["arc"]["stable"]
                  and max(ratios.values()) <= 1.5, ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    for n, by_ctl in sorted(runs.items()):
        for c, s in by_ctl.items():
            ref = published.paper_cells(n)[c]
            if ref["c_u_x"] is None or not s["stable"]:
                continue
            amp = s.get("axes_amplifier_input")
            for a in "xy":
                ours = _axis(s, a)
                cu_ref, l2u_ref, em_ref = ref[f"c_u_{a}"], ref[f"l2_u_{a}_v"], ref[f"e_{a}_max_um"]
                cu_err = ours["c_u"] / cu_ref - 1
                claim(f"Set {n} {c.upper()} {a}: c_u within 30 % of the paper's", abs(cu_err) <= TOLERANCE["c_u"],
                      f"{ours['c_u']:.3f} vs {cu_ref} ({cu_err:+.0%})")
                l2u = ours["l2_u_v"]
                l2u_err = l2u / l2u_ref - 1
                detail = f"{l2u:.2f} vs {l2u_ref} V ({l2u_err:+.0%})"
                if amp:  # Set 3: the paper's u is the amplifier's input (see README)
                    amp_err = amp[a]["l2_u_v"] / l2u_ref - 1
                    detail += f"; amplifier input {amp[a]['l2_u_v']:.2f} V ({amp_err:+.0%})"
                claim(f"Set {n} {c.upper()} {a}: L2[u] within 25 % of the paper's", abs(l2u_err) <= TOLERANCE["l2_u"],
                      detail)
                if c in ("arc", "dob"):
                    ratio = ours["e_max_um"] / em_ref
                    claim(f"Set {n} {c.upper()} {a}: e_M within a factor 2 of the paper's",
                          1 / TOLERANCE["e_max"] <= ratio <= TOLERANCE["e_max"],
                          f"{ours['e_max_um']:.2f} vs {em_ref} um ({ratio:.2f}x)")
    return out


def format_claims(results: list[dict], only_failed: bool = False) -> str:
    met = sum(r["met"] for r in results)
    lines = [f"{met} of {len(results)} claims met"]
    for r in results:
        if only_failed and r["met"]:
            continue
        lines.append(f"  [{'met' if r['met'] else 'NOT MET'}] {r['claim']}: {r['detail']}")
    return "\n".join(lines)
