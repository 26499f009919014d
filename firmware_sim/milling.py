"""Cutting forces of end milling (Set 6), the mechanistic model of Altintas (Manufacturing Automation, 2000).

Tooth j of N is at angle phi_j = 2 pi n t + 2 pi j / N; while it is in the cut (phi_st <= phi_j <= phi_ex)
it removes a chip of thickness h = c sin phi_j (c: feed per tooth) and feels, per unit axial depth a,

    F_t = K_tc a h + K_te a (tangential),   F_r = K_rc a h + K_re a (radial)

which in the feed frame (x' along the tool's feed relative to the work, y' normal) are
F_x' = -F_t cos phi - F_r sin phi, F_y' = F_t sin phi - F_r cos phi. The work (the table) feels the
opposite. Assumptions, stated once: down (climb) milling of the outside of a boss, so the cut spans
phi in [pi - phi_e, pi] with cos phi_e = 1 - 2 a_e / D; the feed per tooth follows the table's actual
speed; the coefficients are the published ones for aluminium 7050 (K_tc 796, K_rc 168 N/mm^2, K_te 27.7,
K_re 30.8 N/mm); no tool deflection or runout. The force over one tooth period is precomputed as a
Fourier series (``harmonics`` terms; the table filters the rest), so a substep samples it without
aliasing the short pulses of a 0.2 mm radial cut. Pure: no state but the table's velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ALUMINIUM_7050 = {"k_tc": 796.0, "k_rc": 168.0, "k_te": 27.7, "k_re": 30.8}  # N/mm^2, N/mm


@dataclass(frozen=True)
class EndMill:
    spindle_rpm: float = 14000.0
    flutes: int = 2
    diameter_mm: float = 25.4
    axial_depth_mm: float = 5.0
    radial_depth_mm: float = 0.2
    k_tc: float = ALUMINIUM_7050["k_tc"]
    k_rc: float = ALUMINIUM_7050["k_rc"]
    k_te: float = ALUMINIUM_7050["k_te"]
    k_re: float = ALUMINIUM_7050["k_re"]
    harmonics: int = 4

    @property
    def tooth_hz(self) -> float:
        return self.spindle_rpm / 60.0 * self.flutes

    @property
    def engagement_rad(self) -> float:
        return math.acos(1.0 - 2.0 * self.radial_depth_mm / self.diameter_mm)

    def feed_frame_force(self, phi: np.ndarray, feed_per_tooth_mm: float) -> np.ndarray:
        """Force on the tool (N) in the feed frame, summed over the teeth, at spindle angles ``phi``."""
        total = np.zeros((2, np.size(phi)))
        a = self.axial_depth_mm
        start = math.pi - self.engagement_rad
        for j in range(self.flutes):
            pj = np.mod(phi + 2 * math.pi * j / self.flutes, 2 * math.pi)
            cut = (pj >= start) & (pj <= math.pi)
            h = feed_per_tooth_mm * np.sin(pj)
            ft = np.where(cut, self.k_tc * a * h + self.k_te * a, 0.0)
            fr = np.where(cut, self.k_rc * a * h + self.k_re * a, 0.0)
            total[0] += -ft * np.cos(pj) - fr * np.sin(pj)
            total[1] += ft * np.sin(pj) - fr * np.cos(pj)
        return total


class MillingForce:
    """F(t, table velocity) on the table, in newtons along X and Y."""

    def __init__(self, mill: EndMill, samples: int = 4096):
        self.mill = mill
        self.w = 2 * math.pi * mill.tooth_hz
        # the force is affine in the feed per tooth c: F = F_edge + c F_chip; store both series
        theta = np.arange(samples) * (2 * math.pi / samples)  # one tooth period
        phi = theta / mill.flutes
        edge = mill.feed_frame_force(phi, 0.0)
        chip = mill.feed_frame_force(phi, 1.0) - edge
        self.series = [self._fourier(edge), self._fourier(chip)]

    def _fourier(self, f: np.ndarray) -> np.ndarray:
        """Coefficients [axis][mean, a1, b1, a2, b2, ...] of f over one tooth period."""
        n = f.shape[1]
        spec = np.fft.rfft(f, axis=1) / n
        out = np.zeros((2, 1 + 2 * self.mill.harmonics))
        out[:, 0] = spec[:, 0].real
        for m in range(1, self.mill.harmonics + 1):
            out[:, 2 * m - 1] = 2 * spec[:, m].real
            out[:, 2 * m] = -2 * spec[:, m].imag
        return out

    def feed_frame(self, t: float, feed_per_tooth_mm: float) -> tuple[float, float]:
        phase = self.w * t
        basis = [1.0]
        for m in range(1, self.mill.harmonics + 1):
            basis += [math.cos(m * phase), math.sin(m * phase)]
        edge, chip = self.series
        fx = sum(b * (e + feed_per_tooth_mm * c) for b, e, c in zip(basis, edge[0], chip[0]))
        fy = sum(b * (e + feed_per_tooth_mm * c) for b, e, c in zip(basis, edge[1], chip[1]))
        return fx, fy

    def on_table(self, t: float, vx: float, vy: float) -> tuple[float, float]:
        """Force on the table (N, X and Y) while it moves at (vx, vy) m/s; none at rest."""
        speed = math.hypot(vx, vy)
        if speed < 1e-6:
            return 0.0, 0.0
        c_mm = speed * 1e3 / self.mill.tooth_hz
        fx_tool, fy_tool = self.feed_frame(t, c_mm)
        ux, uy = -vx / speed, -vy / speed  # the tool's feed relative to the work
        # tool force in XY: x' along (ux, uy), y' along (-uy, ux); the table feels the opposite
        return -(fx_tool * ux - fy_tool * uy), -(fx_tool * uy + fy_tool * ux)
