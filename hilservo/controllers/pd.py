"""PD position loop with ZPETC feedforward and optional Coulomb friction compensation (Section V-C-1).

Gc(s) = (2 Jn wn - Bn) s + Jn wn^2 places the nominal closed loop at a critically damped pair with corner
wn (200 rad/s in the paper). Discretised ``backward`` (default: the derivative is the difference of two
consecutive samples) or ``bilinear`` (a controller pole at z = -1). The paper's PD chatter index
(c_u = 0.14 x, 0.16 y in Table I) is what encoder quantisation through the backward difference gives:
Kd * 1 um / T * sqrt(1/2) / L2[u] = 0.504 V * 0.707 / 2.6 V = 0.137 for x; the bilinear form makes the
nominal loop unstable outright (a closed-loop pole at |z| = 1.0005 near z = -1).

    mu = Gc(z) (r - y),  r = ZPETC(y_d),  u = mu - F_f,  F_f = -f_M sign(y_d')   (eq. 29)
"""

from __future__ import annotations

import numpy as np
from scipy import signal as scipy_signal

from hilservo.controllers.base import AxisNominal, cosine_stop
from hilservo.controllers.window import Window
from hilservo.controllers.zpetc import Zpetc, design_for_pd, pd_discrete


def pd_gains(nominal: AxisNominal, wn: float) -> tuple[float, float]:
    """(Kp, Kd) of Gc(s) = Kd s + Kp for a critically damped nominal loop at ``wn``."""
    return nominal.jn * wn**2, 2.0 * nominal.jn * wn - nominal.bn


class PdZpetcAxis:
    name = "pd"
    d_hat = float("nan")  # the disturbance estimate (V) of the laws that have one, for the signal log
    j_hat = float("nan")  # the inertia estimate (V/(m/s^2)) of the adaptive law

    def __init__(self, nominal: AxisNominal, desired_pos: np.ndarray, desired_vel: np.ndarray, period_s: float,
                 wn: float = 200.0, discretisation: str = "backward", friction_v: float = 0.0):
        self.nominal = nominal
        self.kp, self.kd = pd_gains(nominal, wn)
        num, den = pd_discrete(self.kp, self.kd, period_s, discretisation)
        self.c0, self.c1 = float(num[0] / den[0]), float(num[1] / den[0])
        self.d1 = float(den[1] / den[0])
        self.period = period_s
        self.backward = discretisation == "backward"
        self.zpetc: Zpetc = design_for_pd(nominal.jn, nominal.bn, self.kp, self.kd, period_s, discretisation)
        self.desired_vel = desired_vel
        n = len(desired_pos)
        self.r = Window(self.zpetc.stream(desired_pos), n)  # the reference, produced as the run reaches it
        self.friction_ff = Window(lambda a, b: friction_v * np.sign(desired_vel[a:b]), n)  # -F_f of eq. (29)
        self.reset()

    def reset(self) -> None:
        self.e_prev = 0.0
        self.mu_prev = 0.0
        self.k_prev = -1

    def position_loop(self, k: int, y: float) -> float:
        """mu(k) = Gc(z) (r - y): the PD position loop on the ZPETC reference (Fig. 1)."""
        e = self.r[k] - y
        gap = k - self.k_prev
        if gap > 1 and self.backward and self.k_prev >= 0:  # cycles were skipped: differentiate over the gap
            mu = self.kp * e + self.kd * (e - self.e_prev) / (gap * self.period)
        else:
            mu = self.c0 * e + self.c1 * self.e_prev - self.d1 * self.mu_prev
        self.e_prev, self.mu_prev, self.k_prev = e, mu, k
        return mu

    def step(self, k: int, y: float, v: float) -> float:
        return self.position_loop(k, y) + self.friction_ff[k]

    def plan_stop(self, k: int, end: int, stop_s: float, desired: list) -> None:
        """The stop as a change of the desired motion from ``k``: the ZPETC is linear, so the new reference
        is the old one plus the ZPETC of the change, which is zero before ``k`` (filtered over the stop's
        window only, so planning takes well under a period); the friction feedforward follows the new
        velocity's sign."""
        z, period, n = self.zpetc, self.period, len(desired)
        window = min(n, end + z.preview + 1)
        p0, v0 = desired[k], float(self.desired_vel[k])
        change = np.zeros(window - k)
        for j in range(k, window):
            pos, vel, _ = cosine_stop(p0, v0, (j - k) * period, stop_s)
            change[j - k] = pos - desired[j]
            desired[j] = pos
            if self.friction_ff[j]:
                self.friction_ff[j] = abs(self.friction_ff[j]) * (1.0 if vel > 0 else -1.0 if vel < 0 else 0.0)
        shifted = scipy_signal.lfilter(z.fir, z.ba, change)  # (h * change)[j - k]; r[j] takes it at j + preview
        for j in range(k, min(end, window - z.preview)):
            self.r[j] += float(shifted[j - k + z.preview])
