"""The emulated drive's own servo loops for CiA 402 cyclic synchronous position (CSP) and velocity (CSV).

Pure: one call a SYNC with the latched encoder count and the master's target, an amplifier command out.
The cascade a servo drive runs (and the one a master that commands positions relies on):

- position loop, proportional: v_ref = K_p (x_target - x) + k_ff (x_target - x_target,prev) / T;
- velocity loop, PI with anti-windup: u = K_v (e_v + (1/T_i) sum e_v T), e_v = v_ref - v, held while the
  amplifier saturates; v is the encoder's backward difference.

CSV skips the position loop (v_ref is the target velocity). Gains in SI (1/s, V per m/s, s) here; the EDS
object 0x2100 (``ServoGains.from_object``) gives them in the drive's integer units.
"""

from __future__ import annotations

from dataclasses import dataclass

AMPLIFIER_LIMIT_V = 10.0


@dataclass(frozen=True)
class ServoGains:
    kp_per_s: float = 120.0
    kv_v_per_m_s: float = 150.0
    ti_s: float = 0.008  # 0: no integral action
    velocity_ff: float = 1.0

    @staticmethod
    def from_object(kp_tenths: int, kv_mv_per_mm_s: int, ti_us: int, ff_per_mille: int) -> ServoGains:
        """From 0x2100's sub-indices 1..4 (0.1/s, mV per mm/s, us, per mille)."""
        return ServoGains(kp_tenths / 10, float(kv_mv_per_mm_s), ti_us / 1e6, ff_per_mille / 1e3)

    def to_object(self) -> tuple[int, int, int, int]:
        """0x2100's sub-indices 1..4, rounded to the object's units."""
        return (round(self.kp_per_s * 10), round(self.kv_v_per_m_s), round(self.ti_s * 1e6),
                round(self.velocity_ff * 1e3))


class ServoLoop:
    """One axis's cascade; ``resolution_m`` is the encoder's metres per count, ``period_s`` the SYNC's."""

    def __init__(self, gains: ServoGains, resolution_m: float, period_s: float):
        self.gains, self.resolution, self.period = gains, resolution_m, period_s
        self.reset(0)

    def reset(self, count: int) -> None:
        """Bumpless start at ``count``: the target is where the axis is, nothing integrated."""
        self.count = self.target = count
        self.integral = 0.0
        self.velocity = 0.0

    def _velocity_loop(self, v_ref: float) -> float:
        g = self.gains
        e = v_ref - self.velocity
        u = g.kv_v_per_m_s * (e + (self.integral / g.ti_s if g.ti_s > 0 else 0.0))
        if -AMPLIFIER_LIMIT_V < u < AMPLIFIER_LIMIT_V:
            self.integral += e * self.period  # anti-windup: no integration while saturated
            return u
        return AMPLIFIER_LIMIT_V if u > 0 else -AMPLIFIER_LIMIT_V

    def _measure(self, count: int) -> None:
        self.velocity = (count - self.count) * self.resolution / self.period
        self.count = count

    def position_step(self, count: int, target: int) -> float:
        """CSP: the amplifier command for this SYNC's ``count`` and the target (counts)."""
        self._measure(count)
        g = self.gains
        ff = (target - self.target) * self.resolution / self.period * g.velocity_ff
        self.target = target
        return self._velocity_loop(g.kp_per_s * (target - count) * self.resolution + ff)

    def velocity_step(self, count: int, target_counts_per_s: int) -> float:
        """CSV: the amplifier command for this SYNC's ``count`` and the target velocity (counts/s)."""
        self._measure(count)
        self.target = count
        return self._velocity_loop(target_counts_per_s * self.resolution)
