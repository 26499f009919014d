"""The gains a person may set from the console, each with the paper's value and the bounds it must stay in.

The bounds were measured (direct runs on the paper's machine, docs/console.md): the aggressive end is the
last value at which the chatter index c_u stays at or below 0.35 on both axes (about 1.5 times ARC's at
the paper's gains) and the command's RMS within 10 % of the paper's setting; the gentle end is where
``hilservo tune`` starts its search (a slow loop, not a dangerous one). A value outside, or a parameter not
listed here, is refused with the bound it broke: the console does not pass through what it cannot bound.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from hilservo.loop.live_tuning import LIMITS as LIVE_LIMITS
from hilservo.shared.pacing import Pacing
from hilservo.shared.profiles import PROFILES


@dataclass(frozen=True)
class Limit:
    low: float
    high: float
    paper: float
    unit: str
    text: str


WN = Limit(25.0, 350.0, 200.0, "rad/s", "closed-loop bandwidth of the PD part, omega_n")
_K, _GAMMA = LIVE_LIMITS["k_per_j"], LIVE_LIMITS["gamma_per_j"]  # the same bounds as during a run
LAWS: dict[str, dict[str, Limit]] = {
    "pd": {"wn": WN},
    "dob": {"wn": WN, "tau_s": Limit(0.003, 0.05, 0.006, "s", "DOB Q-filter time constant tau (Fig. 2)")},
    "arc": {"wn": WN,
            "k_per_j": Limit(*_K, 350.0, "1/s", "robust feedback gain K over J_id (eq. 11); also during a run"),
            "gamma_per_j": Limit(*_GAMMA, 5000.0, "", "adaptation rate Gamma over J_id (eq. 14); also during a run")},
    "csp": {},
}
SETS = range(1, 9)  # the paper's experiment sets
DEFAULT_CLOCK = Pacing.PACED  # the clock that keeps its timing on a host that pauses; the page's first choice
CLOCKS = (DEFAULT_CLOCK, *(p for p in Pacing if p is not DEFAULT_CLOCK))
CHOICES = {"clocks": [p.value for p in CLOCKS], "profiles": list(PROFILES)}  # ``GET /api/choices``: the page's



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
