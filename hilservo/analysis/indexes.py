"""Performance indexes of Section V-B, per axis.

L2[e] = sqrt(1/T_f int e^2 dt), e_M = max |e|, L2[u] = sqrt(1/T_f int u^2 dt) and
c_u = L2[du] / L2[u] with L2[du] = sqrt(1/N sum_{k=1}^N (u(k) - u(k-1))^2). Integrals over the sampled
signals are sample means (the signals are piecewise constant between samples).
"""

from __future__ import annotations

import numpy as np


def indexes(e_m: np.ndarray, u_v: np.ndarray) -> dict[str, float]:
    """Indexes of one axis from its tracking error (m) and command (V); errors reported in um."""
    e = np.asarray(e_m, dtype=float)
    u = np.asarray(u_v, dtype=float)
    l2_u = float(np.sqrt(np.mean(u**2)))
    du = np.diff(u)
    l2_du = float(np.sqrt(np.mean(du**2))) if du.size else 0.0
    return {
        "e_max_um": float(np.max(np.abs(e)) * 1e6),
        "l2_e_um": float(np.sqrt(np.mean(e**2)) * 1e6),
        "l2_u_v": l2_u,
        "c_u": l2_du / l2_u if l2_u > 0 else 0.0,
    }
