"""The gains a person may set from the console, each with the paper's value and the bounds it must stay in.

The lower bound is where ``hilservo tune`` starts its search (a cautious loop); the upper one twice the
paper's bandwidth or four times its gain (Section V-C: beyond it measurement noise and the neglected
dynamics show first). A value outside is refused with the bound it broke; a parameter not listed here is
refused too: the console does not pass through what it cannot bound.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Limit:
    low: float
    high: float
    paper: float
    unit: str
    text: str


WN = Limit(25.0, 400.0, 200.0, "rad/s", "closed-loop bandwidth of the PD part, omega_n")
LAWS: dict[str, dict[str, Limit]] = {
    "pd": {"wn": WN},
    "dob": {"wn": WN, "tau_s": Limit(0.001, 0.05, 0.006, "s", "DOB Q-filter time constant tau (Fig. 2)")},
    "arc": {"wn": WN,
            "k_per_j": Limit(25.0, 1400.0, 350.0, "1/s", "robust feedback gain K over J_id (eq. 13)"),
            "gamma_per_j": Limit(0.0, 20000.0, 5000.0, "", "adaptation rate Gamma over J_id (eq. 12)")},
    "csp": {},
}
SETS = range(1, 9)  # the paper's experiment sets
MODES = ("paced", "lockstep", "realtime")
PROFILES = ("dbc", "cia402")


class TuningError(ValueError):
    """A request the console refuses; the message is one line naming what and why."""


def table() -> dict:
    """``GET /api/laws``: every law with its parameters' bounds."""
    return {law: {k: asdict(v) for k, v in params.items()} for law, params in LAWS.items()}


def checked_params(law: str, params: object) -> dict[str, float]:
    """``params`` as numbers inside the law's bounds, or TuningError."""
    if law not in LAWS:
        raise TuningError(f"controller {law!r}: the console runs {', '.join(LAWS)}")
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise TuningError("params: must be an object of name: number")
    out = {}
    for key, value in params.items():
        limit = LAWS[law].get(key)
        if limit is None:
            known = ", ".join(LAWS[law]) or "none"
            raise TuningError(f"{law} has no tunable parameter {key!r} (it has: {known})")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TuningError(f"{key}: {value!r} is not a number")
        if not limit.low <= value <= limit.high:
            raise TuningError(f"{key} = {value:g} {limit.unit}: outside the tuning limits "
                              f"[{limit.low:g}, {limit.high:g}]".replace("  ", " "))
        out[key] = float(value)
    return out
