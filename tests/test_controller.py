"""Controllers against hand-computed steps of the paper's equations."""

import math

import numpy as np
import pytest
from scipy import signal

from hilservo.controllers import AxisNominal, PdZpetcAxis, VelocityEstimator, XYController
from hilservo.controllers.base import PAPER_NOMINAL
from hilservo.motion.trajectory import circle

T = 0.0004


def test_pd_step_is_backward_difference_pd_plus_coulomb_compensation():
    traj = circle(T)
    nominal = AxisNominal(*PAPER_NOMINAL["x"])
    law = PdZpetcAxis(nominal, traj.pos[0], traj.vel[0], T, 200.0, "backward", friction_v=0.22)
    kp, kd = nominal.jn * 200**2, 2 * nominal.jn * 200 - nominal.bn
    e_prev = 0.0
    for k, y in [(100, 1e-6), (101, 3e-6), (102, -2e-6), (103, 0.0)]:
        u = law.step(k, y, 0.0)
        e = law.r[k] - y
        mu = kp * e + kd * (e - e_prev) / T  # Gc(z) = Kp + Kd (1 - z^-1) / T
        ff = 0.22 * math.copysign(1.0, traj.vel[0][k]) if traj.vel[0][k] else 0.0  # -F_f, eq. (29)
        assert u == pytest.approx(mu + ff, rel=1e-12)
        e_prev = e


def test_skipped_cycles_differentiate_over_the_gap():
    """After cycles without a measurement, the derivative spans the real interval, not one period."""
    traj = circle(T)
    nominal = AxisNominal(*PAPER_NOMINAL["x"])
    law = PdZpetcAxis(nominal, traj.pos[0], traj.vel[0], T)
    law.step(500, 1e-3, 0.0)
    e_prev = law.e_prev
    u = law.step(503, 1.01e-3, 0.0)  # cycles 501 and 502 were skipped
    e = law.r[503] - 1.01e-3
    assert u - law.friction_ff[503] == pytest.approx(law.kp * e + law.kd * (e - e_prev) / (3 * T), rel=1e-12)
    est = VelocityEstimator(T)
    est.update(0.0)
    fresh = VelocityEstimator(T)
    fresh.update(0.0)
    assert est.update(3e-6, gap=3) == pytest.approx(fresh.update(1e-6))


def test_no_friction_compensation_at_rest():
    traj = circle(T)
    law = PdZpetcAxis(AxisNominal(*PAPER_NOMINAL["y"]), traj.pos[1], traj.vel[1], T, friction_v=0.24)
    assert law.step(0, 0.0, 0.0) == pytest.approx(law.c0 * law.r[0])  # v_d(0) = 0: sign(0) = 0


def test_velocity_estimate_is_the_filtered_difference():
    """Default: v(k) = a v(k-1) + (1 - a) (y(k) - y(k-1)) / T with a = exp(-3750 T) (the DSP's recursive
    first-order filter); ``bilinear``: the Tustin form of the same filter."""
    y = np.cumsum(np.random.default_rng(1).normal(0, 1e-6, 500))
    raw = np.diff(np.r_[0.0, y]) / T
    a = math.exp(-3750.0 * T)
    ref = signal.lfilter([1 - a], [1, -a], raw)
    est = VelocityEstimator(T, 3750.0)
    assert np.allclose([est.update(v) for v in y], ref, rtol=1e-12, atol=1e-15)
    num, den, _ = signal.cont2discrete(([3750.0], [1, 3750.0]), T, method="bilinear")
    ref = signal.lfilter(num.ravel(), den, raw)
    est = VelocityEstimator(T, 3750.0, "bilinear")
    assert np.allclose([est.update(v) for v in y], ref, rtol=1e-12, atol=1e-15)


def test_velocity_estimate_settles_on_a_ramp():
    est = VelocityEstimator(T)
    for k in range(50):
        v = est.update(k * T * 0.1)
    assert v == pytest.approx(0.1, rel=1e-9)


def test_xy_controller_converts_counts_with_the_resolution():
    traj = circle(T)
    laws = [PdZpetcAxis(AxisNominal(*PAPER_NOMINAL[a]), traj.pos[i], traj.vel[i], T) for i, a in enumerate("xy")]
    ctl = XYController(laws, (1e-6, 0.5e-6), T)
    ctl.reset()
    ux, uy = ctl.step(0, 10, 10)
    assert ux == pytest.approx(laws[0].c0 * (laws[0].r[0] - 10e-6))
    assert uy == pytest.approx(laws[1].c0 * (laws[1].r[0] - 5e-6))
