"""One axis of the X-Y table: J y'' + B y' = f + d - F_friction (the paper's eq. (7)), with an amplifier lag.

Pure and transport-free. Between commands the amplifier input u is held (the DAC is a zero-order hold);
the amplifier output f follows u through a first-order lag (time constant ``amplifier_lag_s``), the
unmodelled high-frequency dynamics of the drive. Friction is Coulomb with stiction: moving, it is
``-coulomb * sign(v)``; at rest the axis sticks while |f + d| <= stiction (the breakaway force the paper
measured as 0.22 V for x and 0.24 V for y) and slips in the direction of the net force otherwise.

Integration: each substep holds the net force at its exact average over the substep (analytic for the
lag) and integrates the rigid body exactly, including the instant the velocity reaches zero, so
stick-slip is resolved at the crossing time, not at a grid point. The only approximation is the
piecewise-constant lag output inside a substep; ``tests/test_plant.py`` shows it converges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class AxisParams:
    inertia: float  # J, V/(m/s^2)
    damping: float  # B, V/(m/s)
    coulomb: float  # V, kinetic friction level
    stiction: float  # V, breakaway force (>= coulomb)
    amplifier_lag_s: float = 0.0  # first-order lag of the amplifier; 0 means none
    max_substep_s: float = 5e-5

    def __post_init__(self):
        if self.inertia <= 0 or self.damping <= 0:
            raise ValueError("inertia and damping must be positive")
        if not 0 <= self.coulomb <= self.stiction:
            raise ValueError("need 0 <= coulomb <= stiction")
        if self.amplifier_lag_s < 0 or self.max_substep_s <= 0:
            raise ValueError("amplifier_lag_s must be >= 0 and max_substep_s > 0")


class AxisPlant:
    """State: position ``x`` (m), velocity ``v`` (m/s), amplifier output ``f`` (V)."""

    __slots__ = ("p", "inertia", "x", "v", "f")

    def __init__(self, params: AxisParams, x0: float = 0.0):
        self.p = params
        self.inertia = params.inertia
        self.x = x0
        self.v = 0.0
        self.f = 0.0

    def advance(self, dt: float, u: float, d: float) -> None:
        """Evolve for ``dt`` seconds with amplifier input ``u`` and external force ``d`` held."""
        if dt <= 0.0:
            return
        n = max(1, math.ceil(dt / self.p.max_substep_s - 1e-9))
        h = dt / n
        tau = self.p.amplifier_lag_s
        if tau > 0.0:
            e_lag = math.exp(-h / tau)
            avg_gain = tau / h * (1.0 - e_lag)
        for _ in range(n):
            if tau > 0.0:
                gap = self.f - u
                f_avg = u + gap * avg_gain
                self.f = u + gap * e_lag
            else:
                f_avg = self.f = u
            self._rigid_body(h, f_avg + d)

    def _rigid_body(self, h: float, force: float) -> None:
        """Exact motion over ``h`` under a constant applied ``force`` with Coulomb friction and stiction."""
        p = self.p
        a = p.damping / self.inertia
        x, v = self.x, self.v
        remaining = h
        while remaining > 0.0:
            if v == 0.0:
                if abs(force) <= p.stiction:
                    break  # stuck for the rest of the substep
                s = 1.0 if force > 0.0 else -1.0
            else:
                s = 1.0 if v > 0.0 else -1.0
            v_inf = (force - s * p.coulomb) / p.damping
            if v != 0.0 and v_inf * s < 0.0:
                # decelerating towards v = 0: v(t) = v_inf + (v - v_inf) e^{-a t} reaches 0 at t_zero
                t_zero = math.log((v - v_inf) / -v_inf) / a
                if t_zero < remaining:
                    x += v_inf * t_zero - (v - v_inf) * math.expm1(-a * t_zero) / a
                    v = 0.0
                    remaining -= t_zero
                    continue
            em1 = math.expm1(-a * remaining)
            x += v_inf * remaining - (v - v_inf) * em1 / a
            v = v_inf + (v - v_inf) * (1.0 + em1)
            if v * s < 0.0:  # rounding past zero at the very end of the interval
                v = 0.0
            break
        self.x, self.v = x, v
