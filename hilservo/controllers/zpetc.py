"""Zero-phase error tracking controller (Tomizuka 1987), the feedforward of the paper's Fig. 1.

The closed loop from reference r to output y is G_closed(z^-1) = z^-d B(z^-1) / A(z^-1), with
G_closed = G_py Gc / (1 + G_py Gc) (Section II), G_py the zero-order-hold equivalent of 1/(s (Jn s + Bn)).
B splits into cancelable zeros B^a and uncancelable ones B^u: zeros on or outside the unit circle, and
zeros with negative real part (such as the sampling zero near z = -1 of G_py, which the paper treats as
uncancelable; cancelling it would ring at the Nyquist frequency). Then

    G_zpetc(z) = z^d A(z^-1) B^u(z) / (B^a(z^-1) B^u(1)^2)

so that G_closed G_zpetc = B^u(z^-1) B^u(z) / B^u(1)^2: zero phase at every frequency and unit gain at
DC. It is non-causal by d + s samples (s = the order of B^u); the desired trajectory is known in advance,
so the filtered reference is computed for the whole run before it starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal


def _trim(p: np.ndarray) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p, dtype=float))
    nz = np.flatnonzero(np.abs(p) > 1e-14 * max(1.0, np.abs(p).max()))
    return p[nz[0]:] if nz.size else np.zeros(1)


def plant_zoh(jn: float, bn: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """G_py(z) = (1 - z^-1) Z{L^-1{G_p^n(s)/s^2}}: ZOH equivalent of 1/(s (Jn s + Bn)), descending z."""
    num, den, _ = signal.cont2discrete(([1.0], [jn, bn, 0.0]), period_s, method="zoh")
    return _trim(np.ravel(num)), _trim(den)


def pd_discrete(kp: float, kd: float, period_s: float, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Gc(z) for Gc(s) = Kd s + Kp, descending powers of z.

    ``backward``: Kp + Kd (1 - z^-1)/T (the derivative as the difference of two consecutive samples).
    ``bilinear``: s -> (2/T)(z-1)/(z+1), which leaves a controller pole at z = -1 (Nyquist chatter).
    """
    if method == "backward":
        return np.array([kp + kd / period_s, -kd / period_s]), np.array([1.0, 0.0])
    if method == "bilinear":
        g = 2.0 * kd / period_s
        return np.array([kp + g, kp - g]), np.array([1.0, 1.0])
    raise ValueError(f"unknown PD discretisation {method!r} (backward, bilinear)")


@dataclass(frozen=True)
class Zpetc:
    """The designed filter: r(k) = (1/B^a) * fir * y_d(k + preview)."""

    fir: np.ndarray  # A(q^-1) B^u(q) q^-s / B^u(1)^2, ascending powers of q^-1
    ba: np.ndarray  # B^a(q^-1), ascending powers of q^-1
    preview: int  # d + s samples
    closed_num: np.ndarray  # G_closed, descending z
    closed_den: np.ndarray
    uncancelable_zeros: np.ndarray
    cancelled_zeros: np.ndarray

    def apply(self, yd: np.ndarray) -> np.ndarray:
        """The filtered reference for a desired trajectory that starts and ends at rest."""
        yd = np.asarray(yd, dtype=float)
        y0 = yd[0]
        padded = np.concatenate([yd - y0, np.full(self.preview, yd[-1] - y0)])
        r = signal.lfilter(self.fir, self.ba, padded)
        return r[self.preview:] + y0

    def stream(self, yd, n: int | None = None):
        """``apply`` produced in order, a range at a time: ``produce(a, b)`` gives r[a:b] for contiguous
        ranges from 0 (a ``Window``'s producer), reading ``yd`` by slices ``preview`` samples ahead and
        holding only the filter's state, so that the reference of a run of any length is never held
        whole. Exactly ``apply(yd)[a:b]``: the same filter over the same samples, its state carried."""
        n = len(yd) if n is None else n
        y0, y_end = float(yd[0]), float(yd[n - 1])
        zi = [np.zeros(max(self.fir.size, self.ba.size) - 1)]  # the filter's state, carried
        fed = [0]  # samples fed to it
        preview = self.preview

        def produce(a: int, b: int) -> np.ndarray:
            stop = b + preview  # r[a:b] is the filter's output at a + preview..b + preview
            start = fed[0]
            if start != (a + preview if a else 0):
                raise ValueError(f"ZPETC stream: r[{a}:{b}] asked after {start - preview} samples")
            part = np.asarray(yd[start:min(stop, n)], dtype=float) - y0
            if stop > n:  # past the end: held at the last sample, as apply pads it
                part = np.concatenate([part, np.full(stop - max(start, n), y_end - y0)])
            out, zi[0] = signal.lfilter(self.fir, self.ba, part, zi=zi[0])
            fed[0] = stop
            return (out[preview:] if a == 0 else out) + y0

        return produce

    def frequency_response(self, w: np.ndarray, period_s: float) -> np.ndarray:
        """G_closed(e^jwT) G_zpetc(e^jwT) at angular frequencies ``w`` (rad/s)."""
        zinv = np.exp(-1j * np.asarray(w) * period_s)
        closed = np.polyval(self.closed_num, 1 / zinv) / np.polyval(self.closed_den, 1 / zinv)
        fir = np.polyval(self.fir[::-1], zinv)
        ba = np.polyval(self.ba[::-1], zinv)
        return closed * fir / ba * zinv ** (-self.preview)


def design(closed_num: np.ndarray, closed_den: np.ndarray) -> Zpetc:
    """ZPETC for a stable closed loop given in descending powers of z."""
    num, den = _trim(closed_num), _trim(closed_den)
    d = den.size - num.size  # relative degree: the pure delay z^-d
    if d < 0:
        raise ValueError("closed loop must be proper")
    a = den / den[0]  # A(z^-1), monic, ascending powers of z^-1
    b = num / den[0]
    zeros = np.roots(b) if b.size > 1 else np.array([])
    bad = (np.abs(zeros) >= 1.0 - 1e-9) | (zeros.real < 0)
    bu = np.real(np.poly(zeros[bad])) if bad.any() else np.ones(1)  # monic, ascending z^-1
    ba = b[0] * np.real(np.poly(zeros[~bad])) if (~bad).any() else np.array([b[0]])
    s = bu.size - 1
    bu1 = bu.sum()
    fir = np.convolve(a, bu[::-1]) / bu1**2
    return Zpetc(fir, ba, d + s, num, den, zeros[bad], zeros[~bad])


def design_for_pd(jn: float, bn: float, kp: float, kd: float, period_s: float, method: str) -> Zpetc:
    """ZPETC for the nominal plant under the discrete PD position loop (paper Section V-C-1)."""
    pn, pd = plant_zoh(jn, bn, period_s)
    cn, cd = pd_discrete(kp, kd, period_s, method)
    ln, ld = np.convolve(pn, cn), np.convolve(pd, cd)
    width = max(ln.size, ld.size)
    ln = np.pad(ln, (width - ln.size, 0))
    ld = np.pad(ld, (width - ld.size, 0))
    return design(ln, ld + ln)
