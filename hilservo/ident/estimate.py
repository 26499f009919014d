"""The estimates of one axis from an identification run's signal log (``program``), each with an
uncertainty from the data: a 95 % interval, the statistical spread (repeats, periods, residuals) with the
fit's own systematic limits added where they are known.

- friction and B: the steady command of each constant-velocity move, u = B v + s (F_c + F_s (1 -
  exp(-|v| / v_s))) with s the sign of v (the plant's friction law), least squares over both directions;
- breakaway: the command at the first encoder count after release, less what the ramp added while the
  axis accelerated through that count (from J and F_c; on a command staircase, half a step), the mean over
  the repeats;
- J, the table's share of it, the resonance, its damping and the amplifier's lag: the frequency
  response X/U measured at the multisine's lines (the mean over periods and both directions), fitted by
  ``model.AxisModel`` in the complex logarithm, each line weighted by its own spread over the periods.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from hilservo.ident.model import AxisModel
from hilservo.ident.program import Program, Segment

Z95 = 1.96
# The method's own bias, beyond what the data's spread shows: a model that fits the data still differs from
# the machine in what it leaves out (the spread of the friction's slope within a period, the sweep's stick-slip
# at the lowest speeds, the resonance between two lines). On the scenarios whose truth is known
# (tests/test_identify.py) the largest such bias was 0.6 %; every interval has at least 1 % of its value.
METHOD_FLOOR = 0.01
MIN_LINE_SNR = 10.0  # a line's response against its unexcited neighbours' level, or it is left out
SETTLED = 0.4  # of a constant-velocity move, the first part is the loop settling; the rest is measured


class IdentificationError(Exception):
    """The run's data cannot give an estimate; the message says which and why."""


@dataclass(frozen=True)
class Estimate:
    value: float
    uncertainty: float  # 95 % half-width

    def covers(self, true: float) -> bool:
        return abs(self.value - true) <= self.uncertainty

    def as_dict(self) -> dict:
        return {"value": self.value, "uncertainty": self.uncertainty}


def with_floor(e: Estimate, floor: float = METHOD_FLOOR) -> Estimate:
    return Estimate(e.value, math.hypot(e.uncertainty, floor * abs(e.value)))


@dataclass(frozen=True)
class FrequencyResponse:
    freqs_hz: np.ndarray
    response: np.ndarray  # X/U, m per V
    spread: np.ndarray  # standard error of the mean, or the unexcited neighbours' level if larger; m per V
    dropped_lines: int = 0  # lines within the noise (``MIN_LINE_SNR``), left out


def fill_gaps(u: np.ndarray, x: np.ndarray, hold_cycles: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """A cycle without a measurement (paced or strict real time: the encoder frame came late) sent no
    command, so the drive held the previous one (for ``hold_cycles``; the DBC profile's hold_periods): the
    command is that one, the position the straight line between its neighbours. Longer gaps stay NaN (the
    analysis leaves their periods out). Returns the filled copies, which cycles had no measurement, and how
    many were filled."""
    missing = np.isnan(x) | np.isnan(u)
    u, x = u.copy(), x.copy()
    filled = 0
    k, n = 1, len(x)
    while k < n:
        if not missing[k]:
            k += 1
            continue
        end = k
        while end < n and missing[end]:
            end += 1
        if end - k <= hold_cycles and not missing[k - 1] and end < n:
            u[k:end] = u[k - 1]
            x[k:end] = np.interp(np.arange(k, end), [k - 1, end], [x[k - 1], x[end]])
            filled += end - k
        k = end
    return u, x, missing, filled


def _gappy(missing: np.ndarray | None, a: int, b: int, most: float) -> bool:
    """More than the fraction ``most`` of cycles ``a`` to ``b`` had no measurement: a loop that ran on
    held commands for that long did not hold the steady state the estimate assumes."""
    return missing is not None and float(np.mean(missing[a:b])) > most


def friction_sweep(u: np.ndarray, x: np.ndarray, segments: list[Segment], period_s: float,
                   missing: np.ndarray | None = None) -> dict:
    """B, F_c, F_s, v_s from the sweep's constant-velocity moves (module docstring); a move with more than
    5 % of its cycles unmeasured (``missing``) is left out."""
    speeds, volts, spread = [], [], []
    for s in segments:
        if s.kind != "sweep":
            continue
        a = s.start + int(SETTLED * (s.stop - s.start))
        window = u[a:s.stop]
        if np.isnan(window).any() or np.isnan(x[[a, s.stop - 1]]).any() or _gappy(missing, a, s.stop, 0.05):
            continue
        speeds.append((x[s.stop - 1] - x[a]) / ((s.stop - 1 - a) * period_s))
        volts.append(float(np.mean(window)))
        spread.append(float(np.std(window)) / math.sqrt(max(1.0, window.size / 25.0)))  # ~25 correlated cycles
    if len(speeds) < 6:
        raise IdentificationError(f"friction: {len(speeds)} constant-velocity moves with data, need 6")
    v, uu = np.array(speeds), np.array(volts)
    sgn = np.sign(v)

    def design(vs: float) -> np.ndarray:
        return np.column_stack([v, sgn, sgn * -np.expm1(-np.abs(v) / vs)])

    best = None
    for vs in np.geomspace(2e-4, 0.05, 60):
        coef, *_ = np.linalg.lstsq(design(vs), uu, rcond=None)
        r = float(np.sum((design(vs) @ coef - uu) ** 2))
        if best is None or r < best[0]:
            best = (r, vs, coef)
    assert best is not None
    _, vs0, (b0, fc0, fs0) = best

    def fit_points(keep: np.ndarray):
        def resid(p):
            b, fc, fs, lvs = p
            return (b * v + sgn * (fc + fs * -np.expm1(-np.abs(v) / math.exp(lvs))) - uu)[keep]
        return least_squares(resid, [max(b0, 1e-3), max(fc0, 0.0), max(fs0, 1e-4), math.log(vs0)],
                             bounds=([1e-4, 0.0, 0.0, math.log(2e-4)], [np.inf, np.inf, np.inf, math.log(0.05)]))

    everything = np.ones(len(uu), dtype=bool)
    fit = fit_points(everything)
    b, fc, fs, lvs = fit.x
    # the interval: the larger of the covariance's and the jackknife's (leave one move out), which also
    # sees how much a single speed's bias moves the fit
    jack = np.array([fit_points(everything & (np.arange(len(uu)) != i)).x for i in range(len(uu))])
    sd_jack = np.sqrt((len(uu) - 1) * np.mean((jack - jack.mean(0)) ** 2, axis=0))
    err = Z95 * np.maximum(np.sqrt(np.diag(_covariance(fit, len(uu)))), sd_jack)
    return {"damping": Estimate(b, err[0]), "coulomb": Estimate(fc, err[1]),
            "strengthening": Estimate(fs, err[2]),
            "strengthening_speed": Estimate(math.exp(lvs), math.exp(lvs) * err[3]),
            "points": {"speed_m_s": v.tolist(), "volts": uu.tolist(), "spread_v": spread}}


def breakaway(u: np.ndarray, x: np.ndarray, segments: list[Segment], program: Program, resolution_m: float,
              inertia: float, coulomb: float, damping_at_rest: float = 1e-9) -> Estimate:
    """The breakaway (stiction) level from the ramps (module docstring)."""
    levels = []
    rate, period = program.breakaway_rate_v_s, program.period_s
    for s in segments:
        if s.kind != "breakaway":
            continue
        x0 = x[s.ramp_from]
        moved = np.nonzero(np.abs(x[s.ramp_from:s.stop] - x0) >= 0.5 * resolution_m)[0]
        if moved.size == 0 or np.isnan(x0):
            continue
        k = s.ramp_from + int(moved[0])
        # the ramp as the drive applied it: a coarse command resolution (CiA 402's per mille of rated torque)
        # makes it a staircase, and the axis broke away somewhere on the last step
        steps = np.abs(np.diff(u[s.ramp_from:k]))
        steps = steps[steps > 1e-9]
        step = float(np.median(steps)) if steps.size else 0.0
        stair = step if step > 20 * rate * period else 0.0  # a DAC's fine steps (DBC: 0.3 mV) are still a ramp
        u_first = abs(float(u[k - 1]))  # the last command before the count: what moved it
        if stair:  # it broke away on the step it reached: somewhere in the step below it
            levels.append((u_first - stair / 2, stair))
            continue
        level = u_first
        for _ in range(20):  # time from breakaway to the first count: res = (F_s - F_c) t^2 / 2J + rate t^3 / 6J
            excess = max(level - coulomb, 1e-4)
            t = _first_count_time(resolution_m, inertia, excess, rate, max(damping_at_rest, 1e-9))
            level = u_first - rate * t
        levels.append((level, rate * t))
    if len(levels) < 2:
        raise IdentificationError(f"breakaway: {len(levels)} ramps moved the axis, need 2 (raise breakaway_window_s "
                                  f"or max_volts)")
    vals = np.array([lv for lv, _ in levels])
    correction = max(c for _, c in levels)
    stat = Z95 * float(np.std(vals, ddof=1)) / math.sqrt(len(vals))
    return Estimate(float(np.mean(vals)), math.hypot(stat, 0.5 * correction + rate * period))


def _first_count_time(res: float, j: float, excess: float, rate: float, b: float) -> float:
    """Time from breakaway to a travel of ``res``: J v' = excess + rate t - b v from rest, where b is B plus
    the strengthening friction's slope at rest (it acts from the first micrometre)."""
    tau = j / b
    a = (excess - rate * tau) / b

    def travel(t: float) -> float:
        return a * (t + tau * math.expm1(-t / tau)) + rate * t * t / (2 * b)

    lo, hi = 0.0, 1.0
    for _ in range(60):
        t = 0.5 * (lo + hi)
        if travel(t) < res:
            lo = t
        else:
            hi = t
    return 0.5 * (lo + hi)


def frequency_response(u: np.ndarray, x: np.ndarray, segments: list[Segment], program: Program,
                       missing: np.ndarray | None = None) -> FrequencyResponse:
    """X/U at the excited lines: the mean spectrum over the measured periods of both directions (a period
    with more than 5 % of its cycles unmeasured is left out; the filled ones show in the neighbours)."""
    n, period = program.frf_cycles, program.period_s
    bins = program.excited_bins()
    xs, us = _period_spectra(u, x, segments, program, bins, missing)
    if len(xs) < 2:
        raise IdentificationError(f"frequency response: {len(xs)} whole periods of data, need 2")
    xa, ua = np.array(xs), np.array(us)
    x_mean, u_mean = xa.mean(0), ua.mean(0)
    g = x_mean / u_mean
    spread = np.abs(xa / ua - g).std(0, ddof=1) / math.sqrt(len(xa))
    # what the mean spectra hold at the unexcited bins beside each line: noise, quantisation, distortion.
    # Where it repeats period after period (the encoder's quantisation of a motion that repeats), the spread
    # over periods does not see it; the neighbours do.
    nx, nu = _neighbours(segments, program, x, u, missing)
    floor = np.abs(g) * np.hypot(nx / np.abs(x_mean), nu / np.abs(u_mean))
    keep = np.abs(x_mean) >= MIN_LINE_SNR * nx  # a line within the noise biases the fit, beyond its interval
    return FrequencyResponse(bins[keep] / (n * period), g[keep], np.maximum(spread, floor)[keep],
                             int(np.count_nonzero(~keep)))


def _period_spectra(u: np.ndarray, x: np.ndarray, segments: list[Segment], program: Program, bins: np.ndarray,
                    missing: np.ndarray | None) -> tuple[list, list]:
    """X and U at ``bins`` for each whole measured period of the multisine (more than 5 % of it unmeasured:
    left out). X comes from the velocity, which is periodic, where the position drifts."""
    n, period = program.frf_cycles, program.period_s
    w = 2 * np.pi * bins / (n * period)
    xs, us = [], []
    for s in segments:
        if s.kind != "frf":
            continue
        for q in range(1, program.frf_periods + 1):
            a = s.start + q * n
            if (a + n > s.stop or np.isnan(u[a:a + n]).any() or np.isnan(x[a - 1:a + n]).any()
                    or _gappy(missing, a, a + n, 0.05)):
                continue
            us.append(np.fft.fft(u[a:a + n])[bins])
            xs.append(np.fft.fft(x[a:a + n] - x[a - 1:a + n - 1])[bins] / (1 - np.exp(-1j * w * period)))
    return xs, us


def _neighbours(segments: list[Segment], program: Program, x: np.ndarray, u: np.ndarray,
                missing: np.ndarray | None = None):
    """RMS magnitude of the mean spectra of X and U at the bins just below and above each excited one."""
    bins = program.excited_bins()
    side = np.concatenate([np.where(bins > 1, bins - 1, bins + 1), bins + 1])  # never the DC bin
    xs, us = _period_spectra(u, x, segments, program, side, missing)
    mx, mu = np.abs(np.mean(xs, axis=0)), np.abs(np.mean(us, axis=0))
    k = bins.size
    return np.sqrt((mx[:k] ** 2 + mx[k:] ** 2) / 2), np.sqrt((mu[:k] ** 2 + mu[k:] ** 2) / 2)


def operating_damping(x: np.ndarray, segments: list[Segment], program: Program, friction: dict) -> tuple[float, float]:
    """The damping the axis shows while the multisine runs: B plus the slope of the velocity-strengthening
    friction, averaged over the speeds it passed through (4-cycle differences). Also the spread of that
    slope, which the fit's systematic uncertainty takes (the slope varies within a period)."""
    fs, vs = friction["strengthening"].value, friction["strengthening_speed"].value
    slopes = []
    for s in segments:
        if s.kind == "frf":
            v = np.abs(x[s.start + 4:s.stop] - x[s.start:s.stop - 4]) / (4 * program.period_s)
            slopes.append(fs / vs * np.exp(-v[~np.isnan(v)] / vs))
    slope = np.concatenate(slopes) if slopes else np.zeros(1)
    return friction["damping"].value + float(np.mean(slope)), float(np.std(slope))


def fit_response(frf: FrequencyResponse, damping: float, period_s: float, delay_s: float,
                 damping_spread: float = 0.0, delay_uncertainty_s: float = 0.0) -> dict:
    """J, table fraction, resonance, its damping and the lag from the measured response, with the damping
    (``operating_damping``) and the command delay known. What their uncertainties cost is what the fit
    moves when repeated at the damping +- 1.96 times its spread and at the delay +- its uncertainty (the
    data fix lag and delay together: the delay's uncertainty becomes mostly the lag's)."""
    best = _fit_response(frf, damping, period_s, delay_s)
    causes = [[(damping + sign * Z95 * damping_spread, delay_s) for sign in (-1, 1)]] if damping_spread > 0 else []
    if delay_uncertainty_s > 0:
        causes.append([(damping, max(0.0, delay_s + sign * delay_uncertainty_s)) for sign in (-1, 1)])
    for cause in causes:  # each cause's larger shift, the causes added in quadrature
        alts = [_fit_response(frf, b, period_s, d, start=best["_x"]) for b, d in cause]
        for key, e in list(best.items()):
            if isinstance(e, Estimate):
                shift = max(abs(alt[key].value - e.value) for alt in alts)
                best[key] = Estimate(e.value, math.hypot(e.uncertainty, shift))
    return best


RESONANCE_STARTS_HZ = (15.0, 22.0, 33.0, 50.0, 75.0, 110.0, 160.0)


def _fit_response(frf: FrequencyResponse, damping: float, period_s: float, delay_s: float,
                  start: np.ndarray | None = None) -> dict:
    f, g = frf.freqs_hz, frf.response
    rel = np.maximum(frf.spread / np.abs(g), 2e-3)
    low = (f >= 8) & (f <= 20)
    s = 2j * np.pi * f[low]
    j0 = float(np.median(np.real((1 / g[low] - damping * s) / s ** 2)))
    j0 = j0 if j0 > 0 else 1.0
    rigid = np.abs(g * (2j * np.pi * f) * (j0 * 2j * np.pi * f + damping))
    mid = (f > 10) & (f < 300)
    f_r0 = float(f[mid][np.argmax(rigid[mid])])
    f_a0 = float(f[mid & (f < f_r0)][np.argmin(rigid[mid & (f < f_r0)])]) if np.any(mid & (f < f_r0)) else f_r0 / 2
    tf0 = min(0.9, max(0.05, 1 - (f_a0 / f_r0) ** 2))

    def model(p) -> AxisModel:
        lj, tf, lfr, lz, lag_ms = p
        return AxisModel(math.exp(lj), damping, tf, math.exp(lfr), math.exp(lz), lag_ms * 1e-3)

    def resid(p):
        r = np.log(model(p).response(f, period_s, delay_s) / g) / rel
        return np.concatenate([r.real, r.imag])

    # the response's own peak, and a grid over the band: a resonance near the holding loop's or the low lines'
    # frequencies (below about 30 Hz) leaves the peak search a local minimum
    resonances = [f_r0] + [fr for fr in RESONANCE_STARTS_HZ if abs(math.log(fr / f_r0)) > 0.2]
    starts = ([list(start)] if start is not None else
              [[math.log(j0), tf0, math.log(f_r0), math.log(z), lag] for z in (0.03, 0.1) for lag in (0.1, 0.4)]
              + [[math.log(j0), 0.6, math.log(fr), math.log(0.08), 0.25] for fr in resonances[1:]])
    bounds = ([math.log(j0 / 5), 0.0, math.log(2.0), math.log(1e-3), 0.0],
              [math.log(j0 * 5), 0.95, math.log(0.45 / period_s), math.log(1.0), 5.0])
    fits = [least_squares(resid, st, bounds=bounds, x_scale=[0.1, 0.1, 0.1, 0.5, 0.1]) for st in starts]
    fit = min(fits, key=lambda r: r.cost)
    cov = _covariance(fit, 2 * f.size)
    sd = np.sqrt(np.diag(cov))
    lj, tf, lfr, lz, lag_ms = fit.x
    chi2 = float(2 * fit.cost / max(1, 2 * f.size - 5))
    rigid = _rigid_f_ratio(f, g, rel, damping, period_s, delay_s, j0, bounds, fit.cost) if start is None else None
    return {"inertia": Estimate(math.exp(lj), Z95 * math.exp(lj) * sd[0]),
            "table_fraction": Estimate(tf, Z95 * sd[1]),
            "resonance_hz": Estimate(math.exp(lfr), Z95 * math.exp(lfr) * sd[2]),
            "resonance_damping": Estimate(math.exp(lz), Z95 * math.exp(lz) * sd[3]),
            "amplifier_lag_s": Estimate(lag_ms * 1e-3, Z95 * sd[4] * 1e-3),
            "reduced_chi2": chi2, "model": model(fit.x), "_x": fit.x,
            "rigid_f_ratio": None if rigid is None else rigid[0], "rigid": None if rigid is None else rigid[1]}


RIGID_CONFIDENCE = 0.999  # a resonance is believed only beyond doubt: one in band gives F in the hundreds


def _rigid_f_ratio(f, g, rel, damping: float, period_s: float, delay_s: float, j0: float, bounds,
                   cost: float) -> tuple[float, bool]:
    """Whether the response shows no resonance: the rigid axis (J and the lag alone) fits it as well as the
    two-mass one, by the F-test of the nested models (the three parameters more do not lower the residuals
    beyond chance at ``RIGID_CONFIDENCE``). Returns the F ratio and that verdict."""
    from scipy.stats import f as f_dist

    def resid(p):
        lj, lag_ms = p
        r = np.log(AxisModel(math.exp(lj), damping, lag_s=lag_ms * 1e-3).response(f, period_s, delay_s) / g) / rel
        return np.concatenate([r.real, r.imag])

    fit = least_squares(resid, [math.log(j0), 0.1], bounds=([bounds[0][0], 0.0], [bounds[1][0], 5.0]),
                        x_scale=[0.1, 0.1])
    n, extra = 2 * f.size, 3
    if cost <= 0:
        return (0.0 if fit.cost <= 0 else math.inf), fit.cost <= 0
    ratio = float(((fit.cost - cost) / extra) / (cost / max(1, n - 5)))
    return round(ratio, 3), bool(ratio < f_dist.ppf(RIGID_CONFIDENCE, extra, max(1, n - 5)))


def _covariance(fit, n: int) -> np.ndarray:
    """The parameters' covariance from the fit's Jacobian, scaled by the residuals' own variance (so a
    model that misses the data reports the wider interval it deserves)."""
    jac = fit.jac
    dof = max(1, n - jac.shape[1])
    s2 = float(2 * fit.cost / dof)
    try:
        return np.linalg.pinv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full((jac.shape[1], jac.shape[1]), np.inf)
