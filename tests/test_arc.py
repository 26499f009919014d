"""ARC (Sections III and IV) against hand-computed steps of its equations, and Remark 3 / Theorem 1."""

import dataclasses

import numpy as np
import pytest

from firmware_sim.plant import AxisParams, AxisPlant
from firmware_sim.scenario import Event, default_scenario
from hilservo.controllers import AxisNominal
from hilservo.controllers.arc import ArcAxis, GeneralArcAxis, project
from hilservo.controllers.base import PAPER_NOMINAL
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.motion.trajectory import circle
from hilservo.paper.stability import arc_closed_loop_poles, arc_condition21_bound
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import run_direct

T = 0.0004
J, B = PAPER_NOMINAL["x"]


def test_simple_arc_steps_are_eqs_9_11_14():
    traj = circle(T)
    nominal = AxisNominal(J, B)
    law = ArcAxis(nominal, traj.pos[0], traj.vel[0], T, friction_v=0.22)
    k_gain, gamma, lam = 350 * J, 5000 * J, B / J
    assert (law.k, law.gamma) == (pytest.approx(k_gain), pytest.approx(gamma))
    integral, d_hat, e_prev = 0.0, 0.0, 0.0
    kp, kd = J * 200**2, 2 * J * 200 - B
    for k, y, v in [(300, 1e-5, 0.01), (301, 1.3e-5, 0.012), (302, 1.2e-5, 0.011), (303, 1.6e-5, 0.013)]:
        u = law.step(k, y, v)
        e = law.r[k] - y
        mu = kp * e + kd * (e - e_prev) / T if k > 300 else kp * e + kd * e / T
        p = v + lam * y - integral / J  # (9)
        ff = 0.22 * np.sign(traj.vel[0][k])  # -F_f of (29)
        assert u == pytest.approx(-k_gain * p + mu + ff - d_hat, rel=1e-10)  # (11)
        d_hat = min(max(d_hat + gamma * p * T, -2.0), 2.0)  # (14)
        assert law.d_hat == pytest.approx(d_hat, rel=1e-12)
        integral += mu * T
        e_prev = e


def test_general_arc_step_is_eq_23_with_the_p_factor_in_25():
    traj = circle(T)
    jn = J / 3
    nominal = AxisNominal(jn, B)
    law = GeneralArcAxis(nominal, traj.pos[0], traj.vel[0], T, k=350 * J, gamma=5000 * J,
                         j_bounds=(J / 3, J), gamma_j=7500.0)
    assert law.j_hat == pytest.approx(jn)
    law.mu_integral = 1e-4
    law.d_hat = 0.3
    law.j_hat = 0.3
    law.e_prev = law.r[400] - 2e-5
    law.k_prev = 399
    y, v = 2.1e-5, 0.05
    mu_expected = law.kp * (law.r[400] - y) + law.kd * ((law.r[400] - y) - law.e_prev) / T
    u = law.step(400, y, v)
    lam = B / jn
    p = v + lam * y - 1e-4 / jn
    phi = mu_expected / jn - lam * v
    assert u == pytest.approx(-350 * J * p + 0.3 * phi + B * v - 0.3, rel=1e-10)  # (23), B_hat = Bn
    assert law.j_hat == pytest.approx(min(max(0.3 - 7500.0 * phi * p * T, J / 3), J), rel=1e-12)  # (25) with p


def test_simple_arc_is_general_arc_without_parameter_adaptation():
    traj = circle(T)
    a = ArcAxis(AxisNominal(J, B), traj.pos[0], traj.vel[0], T)
    g = GeneralArcAxis(AxisNominal(J, B), traj.pos[0], traj.vel[0], T)
    rng = np.random.default_rng(0)
    for k in range(500):
        y, v = traj.pos[0][k] + rng.normal(0, 1e-6), traj.vel[0][k] + rng.normal(0, 1e-3)
        assert a.step(k, y, v) == pytest.approx(g.step(k, y, v), rel=1e-9, abs=1e-12)


def test_k_t_of_28():
    traj = circle(T)
    law = GeneralArcAxis(AxisNominal(J, B), traj.pos[0], traj.vel[0], T, j_bounds=(J / 3, J),
                         b_bounds=(30.0, 35.0), robust="k_t", k_s=100.0, eps=0.5)
    v, phi = 0.1, 2.0
    expect = 100.0 + (5.0 * 0.1 + (J - J / 3) * 2.0 + 4.0) ** 2 / (4 * 0.5)
    assert law.gain(v, phi) == pytest.approx(expect)
    assert law.robust_term(1e-3, v, phi) == pytest.approx(-expect * 1e-3)


def test_projection_never_leaves_its_bounds():
    rng = np.random.default_rng(1)
    value = 0.0
    for rate in rng.normal(0, 1e5, 5000):
        value = project(value, rate, -2.0, 2.0, T)
        assert -2.0 <= value <= 2.0
    assert project(2.0, 1.0, -2.0, 2.0, T) == 2.0 and project(2.0, -1.0, -2.0, 2.0, T) < 2.0


def _with_events(*events, ideal=False):
    sc = default_scenario()
    if ideal:
        sc = dataclasses.replace(sc, axes=tuple(dataclasses.replace(
            a, table_fraction=0.0, amplifier_lag_s=0.0, coulomb=0.0, stiction=0.0, strengthening_v=0.0)
            for a in sc.axes))
    return dataclasses.replace(sc, events=tuple(events))


def test_no_windup_under_a_disturbance_far_outside_the_bounds(tmp_path):
    """Remark 3: 8 V on X for 0.6 s (four times d_M) saturates its 10 V amplifier now and then. Every estimate
    stays in its bounds; the same ARC with wide bounds (no projection in effect) winds up: larger errors
    while saturated and a slower recovery after the disturbance is removed."""
    sc = _with_events(Event(0.3, 0, "disturbance", 8.0, 0.9))
    runs = {}
    for name, bounds in (("projected", (-2.0, 2.0)), ("wide", (-100.0, 100.0))):
        out = tmp_path / name
        s = run_direct(ControllerConfig(name="arc", d_bounds_v=bounds), sc, out=out)
        assert s["counters"]["clamped_commands"] > 0  # beyond +-10 V: clamped by the DAC, and counted
        runs[name] = SignalLog.load(out / "signals.npy")
    data, wide = runs["projected"], runs["wide"]
    t = data[:, INDEX["t_s"]]
    saturated, recovery = (t > 0.35) & (t < 0.9), (t > 0.95) & (t < 1.5)
    assert np.abs(data[saturated, INDEX["u_x_v"]]).max() >= 9.99
    d_hat = data[:, INDEX["dhat_x_v"]]
    assert d_hat.min() >= -2.0 and d_hat.max() == 2.0  # at the bound, never past it
    assert wide[:, INDEX["dhat_x_v"]].max() > 7.0  # unbounded, it integrates far beyond
    e, e_wide = np.abs(data[:, INDEX["e_x_m"]]), np.abs(wide[:, INDEX["e_x_m"]])
    assert e[saturated].max() < 0.8 * e_wide[saturated].max()
    assert e[recovery].max() < 0.8 * e_wide[recovery].max()


def test_constant_disturbance_is_learnt_and_the_error_goes_to_zero():
    """Theorem 1, part 2: with a constant d_l inside (d_m, d_M), d_hat -> d_l and the final tracking error
    goes to zero, for the paper's K (exact positions and velocities: no quantisation)."""
    plant = AxisPlant(AxisParams(J, B, 0.0, 0.0))
    n = 10000
    law = ArcAxis(AxisNominal(J, B), np.zeros(n), np.zeros(n), T)
    for k in range(n):
        u = law.step(k, plant.x, plant.v)
        plant.advance(T, u, 1.2)
    assert law.d_hat == pytest.approx(1.2, abs=1e-6)
    assert abs(plant.x) < 1e-9


@pytest.mark.parametrize("ratio", [1.0, 2.0, 3.0, 5.0, 10.0])
def test_condition_21_and_simulated_stability(ratio):
    """Remark 5: (21) holds on this grid of J / Jn (up to 10: far beyond (6)), the poles of (20) are
    stable, and the simulated ARC (no adaptation, rigid frictionless axis) is stable."""
    jn = J / ratio
    k = 350 * J
    assert abs(J - jn) / jn < arc_condition21_bound(jn, B, B, 200.0, k)
    assert np.all(arc_closed_loop_poles(J, B, jn, B, 200.0, k).real < 0)
    nominal = tuple((PAPER_NOMINAL[a][0] / ratio, PAPER_NOMINAL[a][1]) for a in "xy")
    s = run_direct(ControllerConfig(name="arc", nominal=nominal, gamma_per_j=0.0, friction_compensation=False),
                   _with_events(ideal=True))
    assert s["stable"]


def test_condition_21_is_the_routh_hurwitz_condition_of_20():
    """(21) against the roots of (20) on random parameters, many of which violate it."""
    rng = np.random.default_rng(0)
    violated = 0
    for _ in range(3000):
        jn, bn = 10 ** rng.uniform(-2, 1), 10 ** rng.uniform(-1, 2)
        j, wn, k = jn * 10 ** rng.uniform(0, 3), 10 ** rng.uniform(1, 3.5), 10 ** rng.uniform(-2, 4)
        if 2 * jn * wn <= bn:
            continue
        predicted = abs(j - jn) / jn < arc_condition21_bound(jn, bn, bn, wn, k)
        violated += not predicted
        assert predicted == bool(np.all(arc_closed_loop_poles(j, bn, jn, bn, wn, k).real < 0))
    assert violated > 300
