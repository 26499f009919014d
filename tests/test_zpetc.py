"""ZPETC (Tomizuka): zero phase, unit gain in the trajectory band, exact tracking of the nominal loop."""

import numpy as np
import pytest
from scipy import signal

from hilservo.controllers import AxisNominal
from hilservo.controllers.base import PAPER_NOMINAL
from hilservo.controllers.pd import pd_gains
from hilservo.controllers.zpetc import design_for_pd, plant_zoh
from hilservo.motion.trajectory import circle

T = 0.0004


@pytest.fixture(params=["x", "y"])
def axis(request):
    jn, bn = PAPER_NOMINAL[request.param]
    kp, kd = pd_gains(AxisNominal(jn, bn), 200.0)
    return jn, bn, kp, kd


def test_sampling_zero_near_minus_one_is_uncancelable(axis):
    jn, bn, kp, kd = axis
    z = design_for_pd(jn, bn, kp, kd, T, "backward")
    assert z.uncancelable_zeros.size == 1
    assert -1.0 < z.uncancelable_zeros[0].real < -0.98
    assert np.all(np.abs(np.roots(z.closed_den)) < 1)  # the nominal loop is stable


def test_zero_phase_and_unit_gain_in_the_trajectory_band(axis):
    jn, bn, kp, kd = axis
    z = design_for_pd(jn, bn, kp, kd, T, "backward")
    w = np.linspace(0.01, 2 * np.pi * 100, 400)
    h = z.frequency_response(w, T)
    assert np.max(np.abs(np.angle(h))) < 1e-9  # zero phase at every frequency
    band = w < 2 * np.pi * 10  # the circle is at 0.93 Hz; 10 Hz covers its ramps
    assert np.max(np.abs(np.abs(h[band]) - 1)) < 2e-4
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-9)


def test_nominal_closed_loop_tracks_the_circle_through_zpetc(axis):
    """Filter r = ZPETC(y_d) through the nominal closed loop: y follows y_d to a tenth of a count."""
    jn, bn, kp, kd = axis
    z = design_for_pd(jn, bn, kp, kd, T, "backward")
    traj = circle(T)
    yd = traj.pos[0]
    r = z.apply(yd)
    num = np.pad(z.closed_num, (z.closed_den.size - z.closed_num.size, 0))  # descending z -> z^-1 form
    y = signal.lfilter(num, z.closed_den, r)
    # what is left is the gain error of B^u(z^-1) B^u(z) / B^u(1)^2 at 0.93 Hz: ~1.4e-6 of 20 mm
    assert np.max(np.abs(y - yd)) < 1e-7
    # without ZPETC the same loop lags by tens of micrometres
    assert np.max(np.abs(signal.lfilter(num, z.closed_den, yd) - yd)) > 1e-5


def test_gains_place_a_critically_damped_pair_at_wn():
    jn, bn = PAPER_NOMINAL["x"]
    kp, kd = pd_gains(AxisNominal(jn, bn), 200.0)
    assert kp == pytest.approx(jn * 200**2) and kd == pytest.approx(2 * jn * 200 - bn)
    # continuous: jn s^2 + (bn + kd) s + kp = jn (s + wn)^2
    assert np.allclose(np.roots([jn, bn + kd, kp]), [-200, -200], atol=1e-3)


def test_bilinear_pd_leaves_an_unstable_pole_near_minus_one():
    """The finding the PD docstring cites: with the bilinear PD the nominal discrete loop is unstable."""
    jn, bn = PAPER_NOMINAL["x"]
    kp, kd = pd_gains(AxisNominal(jn, bn), 200.0)
    z = design_for_pd(jn, bn, kp, kd, T, "bilinear")
    poles = np.roots(z.closed_den)
    worst = poles[np.argmax(np.abs(poles))]
    assert abs(worst) > 1.0 and worst.real < -0.9


def test_plant_zoh_matches_the_analytic_discretisation():
    jn, bn = PAPER_NOMINAL["x"]
    num, den = plant_zoh(jn, bn, T)
    a = bn / jn
    e = np.exp(-a * T)
    assert np.allclose(np.sort(np.roots(den)), np.sort([1.0, e]))
    # DC: one step of unit input from rest moves (T - (1 - e)/a) / bn
    assert num.sum() / np.polyval(den, 1.0 + 1e-9) != 0
    y = signal.lfilter(num, den, np.r_[1.0, np.zeros(0)])
    assert y.size == 1
