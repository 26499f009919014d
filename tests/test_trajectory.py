import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from hilservo.motion.trajectory import _smoothstep7, circle, repeated, velocity_reversals


def test_circle_matches_the_papers_figure_5():
    tr = circle()
    speed = np.hypot(*tr.vel)
    assert speed.max() == pytest.approx(7 / 60, rel=1e-9)
    radius = np.hypot(tr.pos[0], tr.pos[1] + 0.02)
    assert np.allclose(radius, 0.02, atol=1e-15)
    x_rev, y_rev = velocity_reversals(tr, 0), velocity_reversals(tr, 1)
    assert len(x_rev) == 2 and len(y_rev) == 1  # X reverses twice, Y once
    assert x_rev[0] == pytest.approx(0.4, abs=0.03) and x_rev[1] == pytest.approx(0.92, abs=0.03)
    assert y_rev[0] == pytest.approx(0.65, abs=0.03)
    assert np.allclose(tr.pos[:, -1], 0, atol=1e-15) and np.all(tr.vel[:, -1] == 0)


def test_ramp_has_continuous_acceleration_jerk_and_snap():
    # omega = w s(t / T_ramp): alpha ~ s' and its derivatives ~ s'', s''' must vanish at both ends of
    # the ramp, so that they are continuous where the ramps meet the cruise and the stop.
    h = 1e-3
    for end in (0.0, 1.0):
        x = end + h * np.arange(-3, 4)
        s = _smoothstep7(np.clip(x, 0.0, 1.0))[0]
        d1 = (s[4] - s[2]) / (2 * h)
        d2 = (s[4] - 2 * s[3] + s[2]) / h**2
        d3 = (s[5] - 2 * s[4] + 2 * s[2] - s[1]) / (2 * h**3)
        assert abs(d1) < 1e-6 and abs(d2) < 1e-4 and abs(d3) < 1.0, (end, d1, d2, d3)
    # while the fourth derivative does jump (this is the order that ends continuity)
    s = _smoothstep7(np.array([0.0, h, 2 * h, 3 * h, 4 * h]))[0]
    assert abs((s[4] - 4 * s[3] + 6 * s[2] - 4 * s[1] + s[0]) / h**4) > 100
    tr = circle()
    omega = np.hypot(*tr.vel) / 0.02
    assert omega[0] == 0 and omega.max() == pytest.approx(7 / 60 / 0.02)


def test_positions_integrate_the_velocities():
    tr = circle()
    integral = cumulative_trapezoid(tr.vel, dx=tr.period_s, axis=1, initial=0)
    # the trapezoid rule errs by at most T^2/12 max|a| t_f = 1.4e-8 m here
    assert np.max(np.abs(integral - tr.pos)) < 3e-8


def test_repeated():
    tr = circle()
    r = repeated(tr, 3.5)
    assert r.cycles == 3 * tr.cycles  # whole circles, at least 3.5 s: it ends at rest where it started
    assert np.array_equal(r.pos[:, : tr.cycles], tr.pos) and np.array_equal(r.pos[:, -tr.cycles:], tr.pos)
    assert np.all(r.vel[:, -1] == 0.0)
