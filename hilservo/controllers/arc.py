"""Adaptive robust control (Sections III and IV), on the PD + ZPETC synthesis input mu of ``pd``.

Simple ARC (Section III, Fig. 3), for J = Jn, B = Bn:

    p = y' + lambda y - (1/Jn) int_0^t mu dt                      (9),  lambda = Bn / Jn
    u = -K p + u_s1(p) + mu - F_f - d_hat                          (11), (17)
    d_hat' = Proj(Gamma p), d_hat in [d_m, d_M]                    (14)

General ARC (Section IV), with J and B estimated within [J_m, J_M] and [B_m, B_M]:

    u = u_s + J_hat (mu/Jn - lambda y') + B_hat y' - F_f - d_hat   (23)
    J_hat' = Proj_J(-Gamma_J (mu/Jn - lambda y') p)                (25), with the factor p (see below)
    B_hat' = Proj_B(-Gamma_B y' p)
    u_s = -K p, or u_s = -K(t) p with K(t) of (28)                 (Remark 6)

Why (25) needs the factor p: with phi = mu/Jn - lambda y', (22) and (23) give
J p' = u_s + J~ phi + B~ y' - d~ (J~ = J_hat - J, B~ = B_hat - B, d~ = d_hat - d_l). Take
V = J p^2 / 2 + J~^2 / (2 Gamma_J) + B~^2 / (2 Gamma_B) + d~^2 / (2 Gamma). Then, for constant J, B, d_l,
V' = p u_s + J~ (p phi + J_hat'/Gamma_J) + B~ (p y' + B_hat'/Gamma_B) + d~ (d_hat'/Gamma - p).
The laws J_hat' = -Gamma_J phi p, B_hat' = -Gamma_B y' p, d_hat' = Gamma p cancel the three brackets and
leave V' = p u_s <= -k_s p^2 by (24 i); the projection only adds non-positive terms (J~ (J_hat' +
Gamma_J phi p) <= 0, the corrected (27)). The printed (25) lacks p; without it J_hat would integrate phi,
which is the reference acceleration, and drift to a bound whatever the error.

Discrete time (period T): the integral in (9) is the rectangle rule over past mu (held by the ZOH);
every estimate is updated after its use in the cycle's command (explicit Euler) and then projected,
i.e. clamped to its bounds, which is (14)/(26) exactly whenever a step does not cross a bound.
"""

from __future__ import annotations

import numpy as np

from hilservo.controllers.base import AxisNominal
from hilservo.controllers.pd import PdZpetcAxis

PAPER_K_PER_J = 350.0  # K = 350 J_id (Section V-C-3)
PAPER_GAMMA_PER_J = 5000.0  # Gamma = 5000 J_id
PAPER_D_BOUNDS_V = (-2.0, 2.0)  # [d_m, d_M]


def project(value: float, rate: float, lo: float, hi: float, period: float) -> float:
    """One step of value' = Proj(rate) within [lo, hi] (eqs. 14, 26): no motion out of a bound."""
    if (value >= hi and rate > 0.0) or (value <= lo and rate < 0.0):
        return value
    value += rate * period
    return hi if value > hi else lo if value < lo else value


class ArcAxis(PdZpetcAxis):
    """Simple ARC, eq. (11) with the adaptation (14); ``k1`` and ``p1`` add the nonlinear robust term of
    Remark 4, u_s1 = -k1 (|p| - p1) sign(p) for |p| > p1 (zero near p = 0, so p u_s1 <= 0)."""

    name = "arc"

    def __init__(self, nominal: AxisNominal, desired_pos: np.ndarray, desired_vel: np.ndarray, period_s: float,
                 wn: float = 200.0, discretisation: str = "backward", friction_v: float = 0.0,
                 k: float | None = None, gamma: float | None = None,
                 d_bounds: tuple[float, float] = PAPER_D_BOUNDS_V, k1: float = 0.0, p1: float = 0.0,
                 gain_reference_j: float | None = None):
        """``gain_reference_j``: the J the paper's K = 350 J_id and Gamma = 5000 J_id refer to (default Jn)."""
        jref = nominal.jn if gain_reference_j is None else gain_reference_j
        self.gain_reference_j = jref  # K / J and Gamma / J are per this J (a live change gives those)
        self.k = PAPER_K_PER_J * jref if k is None else k
        self.gamma = PAPER_GAMMA_PER_J * jref if gamma is None else gamma
        self.d_lo, self.d_hi = d_bounds
        if not self.d_lo < self.d_hi:
            raise ValueError("need d_m < d_M")
        self.k1, self.p1 = k1, p1
        self.lam = nominal.lam
        self.inv_jn = 1.0 / nominal.jn
        super().__init__(nominal, desired_pos, desired_vel, period_s, wn, discretisation, friction_v)

    def reset(self) -> None:
        super().reset()
        self.mu_integral = 0.0
        self.d_hat = 0.0
        self.p = 0.0

    def switching_function(self, y: float, v: float) -> float:
        """p of eq. (9)."""
        return v + self.lam * y - self.inv_jn * self.mu_integral

    def robust_term(self, p: float, v: float, phi: float) -> float:
        """u_s of (11)/(17): -K p plus the optional u_s1 of Remark 4."""
        u = -self.k * p
        if self.k1 and abs(p) > self.p1:
            u -= self.k1 * (abs(p) - self.p1) * (1.0 if p > 0 else -1.0)
        return u

    def step(self, k: int, y: float, v: float) -> float:
        mu = self.position_loop(k, y)
        p = self.switching_function(y, v)
        u = self.robust_term(p, v, 0.0) + mu + self.friction_ff[k] - self.d_hat
        self.d_hat = project(self.d_hat, self.gamma * p, self.d_lo, self.d_hi, self.period)
        self.mu_integral += mu * self.period
        self.p = p
        return u


class GeneralArcAxis(ArcAxis):
    """General ARC, eq. (23) with (14), (25) (with its factor p) and (26); ``robust = "fixed"`` uses
    u_s = -K p (Remark 6, as in the experiments), ``"k_t"`` the K(t) of (28) with ``k_s`` and ``eps``."""

    name = "arc"

    def __init__(self, nominal: AxisNominal, desired_pos: np.ndarray, desired_vel: np.ndarray, period_s: float,
                 wn: float = 200.0, discretisation: str = "backward", friction_v: float = 0.0,
                 k: float | None = None, gamma: float | None = None,
                 d_bounds: tuple[float, float] = PAPER_D_BOUNDS_V, k1: float = 0.0, p1: float = 0.0,
                 gain_reference_j: float | None = None,
                 j_bounds: tuple[float, float] | None = None, gamma_j: float = 0.0, j0: float | None = None,
                 b_bounds: tuple[float, float] | None = None, gamma_b: float = 0.0, b0: float | None = None,
                 robust: str = "fixed", k_s: float = 0.0, eps: float = 1.0):
        self.j_lo, self.j_hi = j_bounds or (nominal.jn, nominal.jn)
        self.b_lo, self.b_hi = b_bounds or (nominal.bn, nominal.bn)
        self.j0 = nominal.jn if j0 is None else j0
        self.b0 = nominal.bn if b0 is None else b0
        if not (self.j_lo <= self.j0 <= self.j_hi and self.b_lo <= self.b0 <= self.b_hi):
            raise ValueError("the initial estimates must lie within their bounds")
        if robust not in ("fixed", "k_t"):
            raise ValueError(f"unknown robust term {robust!r} (fixed, k_t)")
        self.gamma_j, self.gamma_b = gamma_j, gamma_b
        self.robust, self.k_s, self.eps = robust, k_s, eps
        super().__init__(nominal, desired_pos, desired_vel, period_s, wn, discretisation, friction_v, k, gamma,
                         d_bounds, k1, p1, gain_reference_j)  # ends with reset(), which sets the estimates

    def reset(self) -> None:
        super().reset()
        self.j_hat, self.b_hat = self.j0, self.b0

    def gain(self, v: float, phi: float) -> float:
        """K(t) of (28)."""
        spread = abs(self.b_hi - self.b_lo) * abs(v) + abs(self.j_hi - self.j_lo) * abs(phi) \
            + abs(self.d_hi - self.d_lo)
        return self.k_s + spread * spread / (4.0 * self.eps)

    def robust_term(self, p: float, v: float, phi: float) -> float:
        if self.robust == "k_t":
            return -self.gain(v, phi) * p
        return super().robust_term(p, v, phi)

    def step(self, k: int, y: float, v: float) -> float:
        mu = self.position_loop(k, y)
        p = self.switching_function(y, v)
        phi = mu * self.inv_jn - self.lam * v
        u = self.robust_term(p, v, phi) + self.j_hat * phi + self.b_hat * v + self.friction_ff[k] - self.d_hat
        t = self.period
        self.d_hat = project(self.d_hat, self.gamma * p, self.d_lo, self.d_hi, t)
        if self.gamma_j:
            self.j_hat = project(self.j_hat, -self.gamma_j * phi * p, self.j_lo, self.j_hi, t)
        if self.gamma_b:
            self.b_hat = project(self.b_hat, -self.gamma_b * v * p, self.b_lo, self.b_hi, t)
        self.mu_integral += mu * t
        self.p = p
        return u
