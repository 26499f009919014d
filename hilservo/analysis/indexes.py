"""Performance indexes of Section V-B, per axis.

L2[e] = sqrt(1/T_f int e^2 dt), e_M = max |e|, L2[u] = sqrt(1/T_f int u^2 dt) and
c_u = L2[du] / L2[u] with L2[du] = sqrt(1/N sum_{k=1}^N (u(k) - u(k-1))^2). Integrals over the sampled
signals are sample means (the signals are piecewise constant between samples). ``from_sums`` is the one
place the formulas are written: ``indexes`` gives it the sums of whole arrays, ``summary.AxisFigures``
the running sums of a log read a block at a time.
"""

from __future__ import annotations

import math

import numpy as np


def from_sums(e_n: int, e_max: float, e_sq: float, u_n: int, u_sq: float, du_sq: float) -> dict[str, float]:
    """The indexes from ``e_n`` errors (m) with largest magnitude ``e_max`` and sum of squares ``e_sq``, and
    ``u_n`` commands (V) with sum of squares ``u_sq``, whose ``u_n - 1`` increments have ``du_sq``;
    errors reported in um."""
    l2_u = math.sqrt(u_sq / u_n) if u_n else 0.0
    l2_du = math.sqrt(du_sq / (u_n - 1)) if u_n > 1 else 0.0
    return {
        "e_max_um": e_max * 1e6,
        "l2_e_um": math.sqrt(e_sq / e_n) * 1e6,
        "l2_u_v": l2_u,
        "c_u": l2_du / l2_u if l2_u > 0 else 0.0,
    }


def indexes(e_m: np.ndarray, u_v: np.ndarray) -> dict[str, float]:
    """Indexes of one axis from its tracking error (m) and command (V); errors reported in um."""
    e = np.asarray(e_m, dtype=float)
    u = np.asarray(u_v, dtype=float)
    du = np.diff(u)
    return from_sums(e.size, float(np.max(np.abs(e))), float(np.dot(e, e)), u.size, float(np.dot(u, u)),
                     float(np.dot(du, du)))
