"""Disturbance observer in the velocity loop (Section II, Figs. 1 and 2), on the PD + ZPETC of ``pd``.

    u = mu - F_f - d_hat,    d_hat = Q(s) [(Jn s + Bn) v] - Q(s) w,    w = mu - d_hat

w is the DOB's own share of the command (the friction compensation -F_f of eq. (29) is added outside, so
the observer estimates the lumped disturbance d_l = d - F_f + (1 - Gpn/Gp) mu of eq. (1)). Q is the
filter of Section V-C-2, Q(s) = (3 tau s + 1) / ((tau s)^3 + 3 (tau s)^2 + 3 tau s + 1), tau = 0.006 s;
both Q(s) and Q(s)(Jn s + Bn) are discretised with the bilinear transform, as the paper does. The bilinear
Q(z) has a direct feedthrough q0, so d_hat(k) depends on w(k) = mu(k) - d_hat(k): the algebraic loop is
solved exactly, d_hat(k) = (Qv(k) - q0 mu(k) - sQ(k)) / (1 - q0), with sQ(k) the part of Q w from past
samples.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from hilservo.controllers.base import AxisNominal
from hilservo.controllers.pd import PdZpetcAxis

PAPER_TAU_S = 0.006


def q_filter(tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Q(s) of Section V-C-2 (numerator, denominator; descending powers of s)."""
    return np.array([3 * tau, 1.0]), np.array([tau**3, 3 * tau**2, 3 * tau, 1.0])


class Iir:
    """A discrete filter in transposed direct form II with preallocated state (one float per order)."""

    __slots__ = ("a", "b", "order", "z")

    def __init__(self, num: np.ndarray, den: np.ndarray):
        num, den = np.ravel(num).astype(float), np.ravel(den).astype(float)
        order = max(num.size, den.size) - 1
        num = np.pad(num, (order + 1 - num.size, 0))
        den = np.pad(den, (order + 1 - den.size, 0))
        self.b = (num / den[0]).tolist()
        self.a = (den / den[0]).tolist()
        self.order = order
        self.z = [0.0] * order

    def reset(self) -> None:
        for i in range(self.order):
            self.z[i] = 0.0

    def past(self) -> float:
        """The output's share from past inputs (y(k) = b0 x(k) + past())."""
        return self.z[0] if self.order else 0.0

    def push(self, x: float, y: float) -> None:
        """Advance the state with input ``x`` and the output ``y`` it produced."""
        z, b, a, n = self.z, self.b, self.a, self.order
        for i in range(n - 1):
            z[i] = z[i + 1] + b[i + 1] * x - a[i + 1] * y
        if n:
            z[n - 1] = b[n] * x - a[n] * y

    def step(self, x: float) -> float:
        y = self.b[0] * x + self.past()
        self.push(x, y)
        return y


def dob_filters(nominal: AxisNominal, tau: float, period_s: float) -> tuple[Iir, Iir]:
    """(Q(z), Qv(z)) with Qv(s) = Q(s) (Jn s + Bn), both by the bilinear transform."""
    qn, qd = q_filter(tau)
    q = signal.cont2discrete((qn, qd), period_s, method="bilinear")
    qv = signal.cont2discrete((np.polymul(qn, [nominal.jn, nominal.bn]), qd), period_s, method="bilinear")
    return Iir(q[0], q[1]), Iir(qv[0], qv[1])


class DobAxis(PdZpetcAxis):
    name = "dob"

    def __init__(self, nominal: AxisNominal, desired_pos: np.ndarray, desired_vel: np.ndarray, period_s: float,
                 wn: float = 200.0, discretisation: str = "backward", friction_v: float = 0.0,
                 tau: float = PAPER_TAU_S):
        self.tau = tau
        self.q, self.qv = dob_filters(nominal, tau, period_s)
        self.q0 = self.q.b[0]
        super().__init__(nominal, desired_pos, desired_vel, period_s, wn, discretisation, friction_v)

    def reset(self) -> None:
        super().reset()
        self.q.reset()
        self.qv.reset()
        self.d_hat = 0.0

    def step(self, k: int, y: float, v: float) -> float:
        mu = self.position_loop(k, y)
        qv = self.qv.step(v)
        d_hat = (qv - self.q0 * mu - self.q.past()) / (1.0 - self.q0)
        w = mu - d_hat
        self.q.push(w, qv - d_hat)  # Q w = Qv v - d_hat
        self.d_hat = d_hat
        return w + self.friction_ff[k]
