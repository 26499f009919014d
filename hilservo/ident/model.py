"""The sampled frequency response of one axis, exactly as the rig sees it: command u_k held from
t_k + ``delay_s`` for a period (the DAC's zero-order hold, applied after the bus's latency), through the
amplifier's first-order lag, into the two-mass axis of ``firmware_sim.plant`` (eq. (7) below its
resonance), the encoder on the motor sampled at t_k.

State (lag output f, motor x1, v1, table x2, v2), with J1 = (1 - table_fraction) J, J2 = table_fraction J,
k = (2 pi f_r)^2 J1 J2 / J, c = 2 zeta (2 pi f_r) J1 J2 / J, as the plant defines them. Over a period the
state goes z+ = Phi z + G_b u_k + G_a u_(k-1) (the command changes ``delay_s`` into the period), so
X/U(z) = C (zI - Phi)^-1 (G_b + G_a z^-1), evaluated on the unit circle. No aliasing approximation: this is
the sampled system itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

MIN_LAG_S = 1e-7  # below this, no lag state


@dataclass(frozen=True)
class AxisModel:
    inertia: float  # J, V/(m/s^2)
    damping: float  # B (plus the slope of the friction at the operating speed), V/(m/s)
    table_fraction: float = 0.0
    resonance_hz: float = 0.0
    resonance_damping: float = 0.0
    lag_s: float = 0.0

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, b, c) of x' = A x + b u, y = c x."""
        j, b = self.inertia, self.damping
        lag = self.lag_s > MIN_LAG_S
        two = self.table_fraction > 0 and self.resonance_hz > 0
        j1 = j * (1 - self.table_fraction) if two else j
        n = (1 if lag else 0) + (4 if two else 2)
        a = np.zeros((n, n))
        bu = np.zeros(n)
        i_x1 = 1 if lag else 0  # the lag's state, if any, is the first
        i_v1 = i_x1 + 1
        if lag:
            a[0, 0] = -1.0 / self.lag_s
            bu[0] = 1.0 / self.lag_s
        a[i_x1, i_v1] = 1.0
        a[i_v1, i_v1] = -b / j1
        if lag:
            a[i_v1, 0] = 1.0 / j1
        else:
            bu[i_v1] = 1.0 / j1
        if two:
            j2 = j * self.table_fraction
            w = 2 * math.pi * self.resonance_hz
            m = j1 * j2 / j
            k, c = w * w * m, 2 * self.resonance_damping * w * m
            i_x2, i_v2 = i_v1 + 1, i_v1 + 2
            a[i_x2, i_v2] = 1.0
            a[i_v1, i_x1] += -k / j1
            a[i_v1, i_x2] += k / j1
            a[i_v1, i_v1] += -c / j1
            a[i_v1, i_v2] += c / j1
            a[i_v2, i_x1] += k / j2
            a[i_v2, i_x2] += -k / j2
            a[i_v2, i_v1] += c / j2
            a[i_v2, i_v2] += -c / j2
        c_out = np.zeros(n)
        c_out[i_x1] = 1.0
        return a, bu, c_out

    def response(self, freqs_hz: np.ndarray, period_s: float, delay_s: float) -> np.ndarray:
        """X/U (m per V) at ``freqs_hz``, sampled at ``period_s``, the command acting ``delay_s`` late."""
        a, bu, c_out = self.matrices()
        n = a.shape[0]
        whole, part = divmod(max(0.0, delay_s), period_s)
        phi, g_first = _zoh(a, bu, part)  # over the delay: the previous command acts
        phi_rest, g_rest = _zoh(a, bu, period_s - part)
        big_phi = phi_rest @ phi
        g_a = phi_rest @ g_first  # u_(k-1), over [t_k, t_k + part)
        g_b = g_rest  # u_k, over the rest
        z = np.exp(2j * np.pi * np.asarray(freqs_hz, dtype=float) * period_s)
        lhs = z[:, None, None] * np.eye(n) - big_phi  # one (zI - Phi) per frequency, solved together
        rhs = (g_b[None, :] + g_a[None, :] / z[:, None])[:, :, None]
        return (np.linalg.solve(lhs, rhs)[:, :, 0] @ c_out) * z ** (-int(whole))


def _zoh(a: np.ndarray, b: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^(A t), int_0^t e^(A s) ds b)."""
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a * t
    m[:n, n] = b * t
    e = expm(m)
    return e[:n, :n], e[:n, n]
