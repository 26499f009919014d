"""The paper's stability conditions for J mismatch, in continuous time (discretisation neglected, as the
paper does): DOB, Remark 1, eqs. (4)-(6); ARC, Remark 5, eqs. (20)-(21). J is the true inertia, Jn the
design's, with the PD Gc(s) = Kd s + Kp designed on Jn (Section V-C-1)."""

from __future__ import annotations

import numpy as np

from hilservo.controllers.base import AxisNominal
from hilservo.controllers.dob import q_filter
from hilservo.controllers.pd import pd_gains


def pd_for(jn: float, bn: float, wn: float) -> tuple[float, float]:
    return pd_gains(AxisNominal(jn, bn), wn)


def dob_condition5_margin(j: float, b: float, jn: float, bn: float, wn: float, tau: float,
                          w: np.ndarray | None = None) -> float:
    """min over w of RHS(5) - LHS(5); positive: (5) holds, so the DOB loop is robustly stable.
    G~p/Gpn = Gp/Gpn - 1 = (Jn s + Bn)/(J s + B) - 1."""
    w = np.logspace(-1, 5, 4000) if w is None else w
    s = 1j * w
    kp, kd = pd_for(jn, bn, wn)
    qn, qd = q_filter(tau)
    q = np.polyval(qn, s) / np.polyval(qd, s)
    gpn = 1.0 / (jn * s + bn)
    gc = kd * s + kp
    lhs = np.abs((jn * s + bn) / (j * s + b) - 1.0)
    rhs = np.abs((s + gpn * gc) / (s * q + gpn * gc))
    return float(np.min(rhs - lhs))


def dob_condition6_holds(j: float, b: float, jn: float, bn: float) -> bool:
    """(6) as Remark 1 applies it: |J~/Jn| < 1 (the high-frequency limit of the mismatch, J~ = J - Jn)."""
    return abs(j - jn) / jn < 1.0


def dob_closed_loop_poles(j: float, b: float, jn: float, bn: float, wn: float, tau: float) -> np.ndarray:
    """Roots of s (P (1 - Q) + Pn Q) + Gc = 0 (the denominator of (4) times P Pn, P = J s + B)."""
    kp, kd = pd_for(jn, bn, wn)
    qn, qd = q_filter(tau)
    p, pn = np.array([j, b]), np.array([jn, bn])
    inner = np.polyadd(np.polymul(p, np.polysub(qd, qn)), np.polymul(pn, qn))
    return np.roots(np.polyadd(np.polymul([1.0, 0.0], inner), np.polymul([kd, kp], qd)))


def arc_condition21_bound(jn: float, bn: float, b: float, wn: float, k: float) -> float:
    """The right side of (21): the ARC loop is stable while |J~/Jn| stays below it."""
    kp, kd = pd_for(jn, bn, wn)
    lam = bn / jn
    return ((lam + kd / jn) * (k * k + (b + kd) * k) + (b + kd) * kp) / (k * kp)


def arc_closed_loop_poles(j: float, b: float, jn: float, bn: float, wn: float, k: float) -> np.ndarray:
    """Roots of the denominator of (20): Jn s (J s^2 + B s) + K (Jn s (s + lambda) + Gc) + Jn s Gc."""
    kp, kd = pd_for(jn, bn, wn)
    lam = bn / jn
    gc = np.array([kd, kp])
    den = np.polymul([jn, 0.0], [j, b, 0.0])
    den = np.polyadd(den, k * np.polyadd(np.polymul([jn, 0.0], [1.0, lam]), gc))
    den = np.polyadd(den, np.polymul([jn, 0.0], gc))
    return np.roots(den)
