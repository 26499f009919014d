"""The table physics against analytic solutions of J y'' + B y' = u + d - friction."""

import math

import numpy as np
import pytest

from firmware_sim.plant import AxisParams, AxisPlant

J, B = 0.58522, 32.385
A = B / J


def plant(coulomb=0.0, stiction=0.0, lag=0.0, substep=5e-5):
    return AxisPlant(AxisParams(J, B, coulomb, stiction, lag, substep))


def test_free_response_is_exponential():
    p = plant()
    p.v = 0.1
    for k in range(1, 501):
        p.advance(4e-4, 0.0, 0.0)
        t = k * 4e-4
        assert p.v == pytest.approx(0.1 * math.exp(-A * t), rel=1e-10, abs=1e-15)
        assert p.x == pytest.approx(0.1 / A * (1 - math.exp(-A * t)), rel=1e-10, abs=1e-15)


def test_forced_step_response():
    p = plant()
    u = 2.0
    for _k in range(1, 1001):
        p.advance(4e-4, u, 0.0)
    t = 1000 * 4e-4
    assert p.x == pytest.approx(u / B * (t - (1 - math.exp(-A * t)) / A), rel=1e-10)
    assert p.v == pytest.approx(u / B * (1 - math.exp(-A * t)), rel=1e-10)


def test_coulomb_friction_steady_velocity():
    p = plant(coulomb=0.2, stiction=0.22)
    for _ in range(5000):
        p.advance(4e-4, 1.0, 0.0)
    assert p.v == pytest.approx((1.0 - 0.2) / B, rel=1e-9)


@pytest.mark.parametrize("u", [0.0, 0.1, 0.219, -0.219])
def test_stiction_holds_below_breakaway(u):
    p = plant(coulomb=0.2, stiction=0.22)
    for _ in range(2500):
        p.advance(4e-4, u, 0.0)
    assert p.x == 0.0 and p.v == 0.0


def test_breakaway_above_stiction():
    p = plant(coulomb=0.2, stiction=0.22)
    p.advance(4e-4, 0.221, 0.0)
    assert p.v > 0.0
    # moving: kinetic friction 0.2 applies, exact solution with v_inf = (0.221 - 0.2) / B
    v_inf = 0.021 / B
    assert p.v == pytest.approx(v_inf * (1 - math.exp(-A * 4e-4)), rel=1e-9)


def test_decelerates_to_rest_and_sticks_at_the_exact_crossing():
    """Moving at v0 with no drive force: friction stops it at t* = ln(1 + v0 B / Fc) / a and it stays."""
    fc = 0.2
    p = plant(coulomb=fc, stiction=0.22, substep=1e-3)
    v0 = 0.01
    p.v = v0
    p.advance(0.1, 0.0, 0.0)
    v_inf = -fc / B
    t_star = math.log((v0 - v_inf) / -v_inf) / A
    x_star = v_inf * t_star + (v0 - v_inf) * (1 - math.exp(-A * t_star)) / A
    assert p.v == 0.0
    assert p.x == pytest.approx(x_star, rel=1e-12)


def test_reversal_through_zero_with_a_large_force():
    """A force beyond stiction against the motion: stop exactly, then slip the other way."""
    p = plant(coulomb=0.2, stiction=0.22, substep=1e-3)
    p.v = 0.001
    p.advance(0.05, -1.0, 0.0)
    assert p.v < 0
    # after the turn the motion is the free solution from rest with v_inf = (-1 + 0.2) / B
    v_inf1 = (-1 - 0.2) / B
    t_star = math.log((0.001 - v_inf1) / -v_inf1) / A
    v_inf2 = (-1 + 0.2) / B
    expect = v_inf2 * (1 - math.exp(-A * (0.05 - t_star)))
    assert p.v == pytest.approx(expect, rel=1e-9)


def _sine_run(h, coulomb, stiction):
    p = plant(coulomb=coulomb, stiction=stiction, lag=2.5e-4, substep=h)
    xs = []
    for uk in np.sin(np.arange(2500) * 4e-4 * 2 * np.pi * 3) * 3.0:
        p.advance(4e-4, float(uk), 0.0)
        xs.append(p.x)
    return np.array(xs)


def test_amplifier_lag_converges_at_second_order_without_friction():
    """The only approximation (the lag output held per substep) shrinks as h^2."""
    ref = _sine_run(1e-6, 0.0, 0.0)
    errors = [np.abs(_sine_run(h, 0.0, 0.0) - ref).max() for h in (2e-4, 1e-4, 5e-5)]
    assert 3.5 < errors[0] / errors[1] < 4.5 and 3.5 < errors[1] / errors[2] < 4.5
    assert errors[2] < 1e-9


def test_stick_slip_converges_with_substeps():
    """With friction the breakaway instant is resolved to a substep: slower convergence, still tiny."""
    ref = _sine_run(1e-6, 0.2, 0.22)
    errors = [np.abs(_sine_run(h, 0.2, 0.22) - ref).max() for h in (4e-4, 5e-5, 1e-5)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] < 1e-8  # the default substep: under 1 % of a 1 um encoder count


def _two_mass(fraction=0.6, f_r=40.0, zeta=0.05, substep=5e-5):
    return AxisPlant(AxisParams(J, B, 0.0, 0.0, 0.0, substep, fraction, f_r, zeta))


def _two_mass_exact(u, t, fraction=0.6, f_r=40.0, zeta=0.05):
    """x1(t) of the linear two-mass axis under a force step, by the matrix exponential."""
    from scipy.linalg import expm

    j1, j2 = J * (1 - fraction), J * fraction
    w = 2 * math.pi * f_r
    m = j1 * j2 / J
    k, c = w * w * m, 2 * zeta * w * m
    a = np.array([[0, 1, 0, 0], [-k / j1, -(B + c) / j1, k / j1, c / j1], [0, 0, 0, 1],
                  [k / j2, c / j2, -k / j2, -c / j2]])
    aug = np.zeros((5, 5))
    aug[:4, :4] = a
    aug[1, 4] = u / j1
    return (expm(aug * t) @ np.array([0, 0, 0, 0, 1.0]))[:4]


@pytest.mark.parametrize("t_end", [0.004, 0.05, 0.2])
def test_two_mass_axis_against_the_matrix_exponential(t_end):
    p = _two_mass()
    n = int(round(t_end / 4e-4))
    for _ in range(n):
        p.advance(4e-4, 1.0, 0.0)
    x1, v1, x2, v2 = _two_mass_exact(1.0, n * 4e-4)
    assert p.x == pytest.approx(x1, rel=2e-4)
    assert p.table_x == pytest.approx(x2, rel=2e-4)
    assert p.v == pytest.approx(v1, rel=2e-3, abs=1e-7)


def test_two_mass_error_shrinks_with_the_substep():
    errs = []
    for h in (1e-4, 5e-5, 2.5e-5):
        p = _two_mass(substep=h)
        for _ in range(125):
            p.advance(4e-4, 1.0, 0.0)
        errs.append(abs(p.x - _two_mass_exact(1.0, 0.05)[0]))
    assert errs[2] < errs[1] < errs[0]
    assert errs[0] / errs[2] > 5  # second order: about 16


def test_two_mass_mode_is_where_the_parameters_put_it():
    """Free vibration of the relative coordinate rings at the coupled resonance (B ~ 0 here: the axis's
    viscous friction would damp and detune it)."""
    p = AxisPlant(AxisParams(J, 1e-4, 0.0, 0.0, 0.0, 5e-5, 0.6, 40.0, 0.0))
    p.s[2] = 1e-6  # displace the table against the motor
    xs = []
    for _ in range(2500):
        p.advance(1e-4, 0.0, 0.0)
        xs.append(p.table_x - p.x)
    xs = np.array(xs) - np.mean(xs)
    crossings = np.nonzero(np.diff(np.sign(xs)) != 0)[0]
    f = (len(crossings) - 1) / 2 / ((crossings[-1] - crossings[0]) * 1e-4)
    assert f == pytest.approx(40.0, rel=0.01)


def test_velocity_strengthening_friction_at_speed():
    p = AxisPlant(AxisParams(J, B, 0.2, 0.22, strengthening_v=0.15, strengthening_speed_m_s=0.005))
    for _ in range(5000):
        p.advance(4e-4, 3.0, 0.0)
    v = p.v
    assert 3.0 - 0.2 - 0.15 * (1 - math.exp(-v / 0.005)) - B * v == pytest.approx(0.0, abs=1e-6)


def test_compiled_kernel_equals_the_python_source():
    from firmware_sim.plant import advance_axis

    params = AxisParams(J, B, 0.198, 0.22, 2.5e-4, 5e-5, 0.6, 40.0, 0.05, 0.15, 0.005)
    a, b = AxisPlant(params), AxisPlant(params)
    rng = np.random.default_rng(2)
    for u in rng.normal(0, 2, 400):
        a.advance(4e-4, u, 0.1)
        advance_axis.py_func(b.s, b.vec, 4e-4, u, 0.1)
    assert np.allclose(a.s, b.s, rtol=1e-12, atol=1e-18)
