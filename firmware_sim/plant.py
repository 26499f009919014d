"""One axis of the X-Y table: the paper's J y'' + B y' = u + d (eq. (7)) plus what eq. (7) leaves out.

Pure and transport-free. Between commands the amplifier input u is held (the DAC is a zero-order hold);
the amplifier output f follows u through a first-order lag (``amplifier_lag_s``). Friction is Coulomb
with stiction: moving, ``-coulomb * sign(v)``; at rest the axis sticks while the net force stays within
``stiction`` (the breakaway the paper measured as 0.22 V x, 0.24 V y) and slips in its direction
otherwise. B is the viscous part. On top, an optional velocity-strengthening friction
``strengthening_v * (1 - exp(-|v| / strengthening_speed_m_s)) * sign(v)``, zero at rest and continuous, as
polymer-lined (PTFE, Turcite) slideways show: friction that grows with speed, so the moving friction
exceeds the breakaway level one measures by slowly raising the voltage.

Two-mass option (``table_fraction`` > 0): the encoder sits on the motor, as on the paper's machine (12000
counts per motor revolution). The inertia J splits into the rotor and screw side J1 (friction and B act
here) and the table J2 = table_fraction * J, coupled by the screw and nut stiffness k with damping c,
given as the coupled resonance ``resonance_hz`` and its damping ratio:
k = (2 pi f_r)^2 J1 J2 / J, c = 2 zeta (2 pi f_r) J1 J2 / J. Below the resonance the axis is eq. (7);
near and above it the encoder sees the rotor alone: the "neglected high-frequency dynamics" of
Section V-C that bound tau of the DOB.

Integration, per substep h (at most ``max_substep_s``): the lag output is held at its exact average over
the substep, the velocity-strengthening friction at its value at the substep's start; the motor body
moves exactly under that force plus the coupling force, which is held at its value predicted for the
middle of the substep (stick-slip resolved at the instant the velocity reaches zero); the table moves
under the opposite coupling force, so momentum passes between the bodies exactly. The kernel is compiled
by numba (``advance_axis``) when the first plant is built (``compile_kernels``): a process that only reads
a machine's parameters (a controller parsing its scenario) never imports numba. ``advance_axis.py_func`` is
the same code in plain Python, which the tests compare it with.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np


def _plain_njit(*args: Any, **kwargs: Any) -> Any:
    """numba.njit's stand-in: the function itself, run as plain Python (its ``py_func`` is itself)."""
    def plain(f: Any) -> Any:
        f.py_func = f
        return f
    return plain(args[0]) if args and callable(args[0]) else plain


njit = _plain_njit  # the kernels below as plain Python until ``compile_kernels``

X1, V1, X2, V2, F = range(5)  # state: motor position and velocity, table position and velocity, lag output
# parameter vector
P_J1, P_J2, P_B, P_COULOMB, P_STICTION, P_LAG, P_K, P_C, P_SUBSTEP, P_DF, P_VS = range(11)


@dataclass(frozen=True)
class AxisParams:
    inertia: float  # J, V/(m/s^2): the whole axis, as the paper identified it
    damping: float  # B, V/(m/s)
    coulomb: float  # V, kinetic friction level
    stiction: float  # V, breakaway force (>= coulomb)
    amplifier_lag_s: float = 0.0  # first-order lag of the amplifier; 0 means none
    max_substep_s: float = 5e-5
    table_fraction: float = 0.0  # J2 / J; 0 is a rigid axis
    resonance_hz: float = 0.0  # coupled mode of the two-mass axis
    resonance_damping: float = 0.0  # its damping ratio
    strengthening_v: float = 0.0  # velocity-strengthening friction: its level at speed, V
    strengthening_speed_m_s: float = 0.001  # ... reached (to 63 %) at this speed

    def __post_init__(self):
        if self.inertia <= 0 or self.damping <= 0:
            raise ValueError("inertia and damping must be positive")
        if not 0 <= self.coulomb <= self.stiction:
            raise ValueError("need 0 <= coulomb <= stiction")
        if self.amplifier_lag_s < 0 or self.max_substep_s <= 0:
            raise ValueError("amplifier_lag_s must be >= 0 and max_substep_s > 0")
        if not 0 <= self.table_fraction < 1:
            raise ValueError("table_fraction must be in [0, 1)")
        if self.table_fraction > 0 and not (self.resonance_hz > 0 and self.resonance_damping >= 0):
            raise ValueError("a two-mass axis needs resonance_hz > 0 and resonance_damping >= 0")
        if self.strengthening_v < 0 or self.strengthening_speed_m_s <= 0:
            raise ValueError("strengthening_v must be >= 0 and strengthening_speed_m_s > 0")

    def vector(self, inertia: float | None = None) -> np.ndarray:
        """The kernel's parameters; ``inertia`` replaces J (a load adds to the table side)."""
        j = self.inertia if inertia is None else inertia
        if self.table_fraction == 0.0:
            return np.array([j, 0.0, self.damping, self.coulomb, self.stiction, self.amplifier_lag_s, 0.0, 0.0,
                             self.max_substep_s, self.strengthening_v, self.strengthening_speed_m_s])
        j1 = self.inertia * (1.0 - self.table_fraction)
        j2 = j - j1
        w = 2.0 * math.pi * self.resonance_hz
        m = j1 * j2 / j
        return np.array([j1, j2, self.damping, self.coulomb, self.stiction, self.amplifier_lag_s, w * w * m,
                         2.0 * self.resonance_damping * w * m, self.max_substep_s, self.strengthening_v,
                         self.strengthening_speed_m_s])


@njit(cache=True)
def _rigid_body(s, inertia, damping, coulomb, stiction, h, force):
    """Exact motion of the motor body over ``h`` under a constant ``force`` with Coulomb friction and
    stiction (state in ``s[X1]``, ``s[V1]``)."""
    a = damping / inertia
    x, v = s[X1], s[V1]
    remaining = h
    while remaining > 0.0:
        if v == 0.0:
            if abs(force) <= stiction:
                break  # stuck for the rest of the substep
            sg = 1.0 if force > 0.0 else -1.0
        else:
            sg = 1.0 if v > 0.0 else -1.0
        v_inf = (force - sg * coulomb) / damping
        if v != 0.0 and v_inf * sg < 0.0:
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
        if v * sg < 0.0:  # rounding past zero at the very end of the interval
            v = 0.0
        break
    s[X1], s[V1] = x, v


@njit(cache=True)
def advance_axis(s, p, dt, u, d):
    """Evolve state ``s`` for ``dt`` seconds with amplifier input ``u`` and external force ``d`` held."""
    if dt <= 0.0:
        return
    n = max(1, math.ceil(dt / p[P_SUBSTEP] - 1e-9))
    h = dt / n
    tau = p[P_LAG]
    e_lag = math.exp(-h / tau) if tau > 0.0 else 0.0
    avg_gain = tau / h * (1.0 - e_lag) if tau > 0.0 else 0.0
    two_mass = p[P_J2] > 0.0
    k, c, j2 = p[P_K], p[P_C], p[P_J2]
    for _ in range(n):
        if tau > 0.0:
            gap = s[F] - u
            f_avg = u + gap * avg_gain
            s[F] = u + gap * e_lag
        else:
            f_avg = u
            s[F] = u
        v1 = s[V1]
        if p[P_DF] > 0.0 and v1 != 0.0:  # continuous in v (zero at rest), held over the substep
            f_avg -= p[P_DF] * -math.expm1(-abs(v1) / p[P_VS]) * (1.0 if v1 > 0.0 else -1.0)
        if two_mass:
            # the coupling force at the middle of the substep, predicted from the start (Heun), acting
            # equally and oppositely on both bodies, so momentum is exchanged exactly
            dx, dv = s[X2] - s[X1], s[V2] - s[V1]
            coupling0 = k * dx + c * dv
            friction = p[P_COULOMB] * (1.0 if v1 > 0.0 else -1.0) if v1 != 0.0 else 0.0
            a1 = (f_avg + d + coupling0 - p[P_B] * v1 - friction) / p[P_J1]
            a2 = -coupling0 / j2
            coupling = k * (dx + 0.5 * h * dv + 0.125 * h * h * (a2 - a1)) + c * (dv + 0.5 * h * (a2 - a1))
            _rigid_body(s, p[P_J1], p[P_B], p[P_COULOMB], p[P_STICTION], h, f_avg + d + coupling)
            a2 = -coupling / j2
            s[X2] += h * s[V2] + 0.5 * h * h * a2
            s[V2] += h * a2
        else:
            _rigid_body(s, p[P_J1], p[P_B], p[P_COULOMB], p[P_STICTION], h, f_avg + d)


_compiled = False


def compile_kernels() -> None:
    """numba's compiled kernels (its cache, once built) in place of the plain-Python ones, once per process.
    Call it before taking ``advance_axis`` by name (``AxisPlant`` does): what was taken before is plain."""
    global _compiled, _rigid_body, advance_axis
    if _compiled:
        return
    _compiled = True
    if os.environ.get("NUMBA_DISABLE_JIT") == "1":  # numba's own switch: then its import (seconds on an
        return                                      # emulated CPU, tools/vcan-vm) would buy nothing
    try:
        from numba import njit as numba_njit
    except ImportError:  # a copy of this module without numba beside it (an exported table FMU)
        return
    _rigid_body = numba_njit(cache=True)(_rigid_body.py_func)  # first: advance_axis calls it by this name
    advance_axis = numba_njit(cache=True)(advance_axis.py_func)


class AxisPlant:
    """State: motor (encoder) position ``x`` (m) and velocity ``v`` (m/s), amplifier output ``f`` (V);
    the table's ``table_x`` and ``table_v`` (equal to the motor's on a rigid axis)."""

    __slots__ = ("_inertia", "p", "s", "vec")

    def __init__(self, params: AxisParams, x0: float = 0.0):
        self.p = params
        self.s = np.array([x0, 0.0, x0, 0.0, 0.0])
        self._inertia = params.inertia
        self.vec = params.vector()
        compile_kernels()
        advance_axis(self.s, self.vec, 0.0, 0.0, 0.0)  # compile (or load the cached kernel) now, not mid-run

    def advance(self, dt: float, u: float, d: float) -> None:
        advance_axis(self.s, self.vec, dt, u, d)

    @property
    def inertia(self) -> float:
        return self._inertia

    @inertia.setter
    def inertia(self, value: float) -> None:
        """A load: the axis's new total inertia (the added part moves with the table)."""
        if self.p.table_fraction > 0 and value <= self.p.inertia * (1.0 - self.p.table_fraction):
            raise ValueError("a load cannot take the table side's inertia below zero")
        self._inertia = value
        self.vec = self.p.vector(value)

    x = property(lambda self: float(self.s[X1]), lambda self, val: self.s.__setitem__(X1, val))
    v = property(lambda self: float(self.s[V1]), lambda self, val: self.s.__setitem__(V1, val))
    f = property(lambda self: float(self.s[F]), lambda self, val: self.s.__setitem__(F, val))

    @property
    def table_x(self) -> float:
        return float(self.s[X2]) if self.p.table_fraction > 0 else float(self.s[X1])

    @property
    def table_v(self) -> float:
        return float(self.s[V2]) if self.p.table_fraction > 0 else float(self.s[V1])
