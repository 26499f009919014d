"""DOB (Section II) against its defining equations, and its stability condition (5) against simulation."""

import dataclasses

import numpy as np
import pytest
from scipy import signal

from firmware_sim.scenario import default_scenario
from hilservo.controllers import AxisNominal
from hilservo.controllers.base import PAPER_NOMINAL
from hilservo.controllers.dob import DobAxis, q_filter
from hilservo.controllers.pd import PdZpetcAxis
from hilservo.motion.trajectory import circle
from hilservo.paper.stability import dob_closed_loop_poles, dob_condition5_margin, dob_condition6_holds
from hilservo.rig.experiment import ControllerConfig
from hilservo.rig.runs import run_direct

T = 0.0004
J, B = PAPER_NOMINAL["x"]


def test_q_filter_is_the_papers_and_discretised_bilinear():
    law = DobAxis(AxisNominal(J, B), np.zeros(10), np.zeros(10), T)
    qn, qd = q_filter(0.006)
    assert np.allclose(qn, [0.018, 1.0]) and np.allclose(qd, [0.006**3, 3 * 0.006**2, 0.018, 1.0])
    assert np.polyval(qn, 0) / np.polyval(qd, 0) == 1.0  # Q(0) = 1: DC disturbances are fully estimated
    for w in (10.0, 300.0, 3000.0):
        z = np.exp(1j * w * T)
        s = 2 / T * (z - 1) / (z + 1)  # the bilinear map
        qz = np.polyval(law.q.b, z) / np.polyval(law.q.a, z)
        assert qz == pytest.approx(np.polyval(qn, s) / np.polyval(qd, s), rel=1e-9)
        qvz = np.polyval(law.qv.b, z) / np.polyval(law.qv.a, z)
        assert qvz == pytest.approx(np.polyval(qn, s) / np.polyval(qd, s) * (J * s + B), rel=1e-9)


def test_algebraic_loop_is_solved_exactly():
    """d_hat = Qv(z) v - Q(z) w with w = mu - d_hat holds sample by sample, with the same PD mu as PD alone
    and u = w - F_f."""
    traj = circle(T)
    n = 600
    rng = np.random.default_rng(3)
    y = traj.pos[0][:n] + rng.normal(0, 2e-6, n)
    v = traj.vel[0][:n] + rng.normal(0, 1e-3, n)
    nominal = AxisNominal(J, B)
    dob = DobAxis(nominal, traj.pos[0], traj.vel[0], T, friction_v=0.22)
    pd = PdZpetcAxis(nominal, traj.pos[0], traj.vel[0], T, friction_v=0.22)
    u, d_hat, mu = [], [], []
    for k in range(n):
        u.append(dob.step(k, y[k], v[k]))
        d_hat.append(dob.d_hat)
        mu.append(pd.step(k, y[k], v[k]) - pd.friction_ff[k])
    u, d_hat, mu = map(np.array, (u, d_hat, mu))
    w = mu - d_hat
    assert np.allclose(u, w + np.array(dob.friction_ff[:n]), rtol=0, atol=1e-12)
    ref = signal.lfilter(dob.qv.b, dob.qv.a, v) - signal.lfilter(dob.q.b, dob.q.a, w)
    assert np.allclose(d_hat, ref, rtol=0, atol=1e-9)


def test_dob_estimates_a_constant_disturbance(tmp_path):
    """With Q(0) = 1 a constant force is estimated exactly once the table is at rest: d_hat -> d (and
    u = mu - d_hat cancels it), on a frictionless axis."""
    from firmware_sim.scenario import Event
    from hilservo.loop.signal_log import INDEX, SignalLog

    sc = dataclasses.replace(_ideal(), events=(Event(0.0, 0, "disturbance", 1.5), Event(0.0, 1, "disturbance", -1.0)))
    s = run_direct(ControllerConfig(name="dob", friction_compensation=False), sc, circle(T, dwell_s=0.6), tmp_path)
    assert s["stable"]
    data = SignalLog.load(tmp_path / "signals.npy")
    # at rest the encoder count still toggles by one now and then: average the last 0.2 s
    assert data[-500:, INDEX["dhat_x_v"]].mean() == pytest.approx(1.5, abs=2e-3)
    assert data[-500:, INDEX["dhat_y_v"]].mean() == pytest.approx(-1.0, abs=2e-3)


def _ideal():
    sc = default_scenario()
    return dataclasses.replace(sc, axes=tuple(dataclasses.replace(
        a, table_fraction=0.0, amplifier_lag_s=0.0, coulomb=0.0, stiction=0.0, strengthening_v=0.0)
        for a in sc.axes))


@pytest.mark.parametrize("ratio", [1.0, 2.0, 3.0, 3.5, 4.0, 6.0])
def test_condition_5_predicts_the_simulated_stability(ratio):
    """Remark 1 on a grid of J / Jn: condition (5) holds exactly where the closed-loop poles of (4) are stable,
    and the simulated DOB (rigid axis, no lag, no friction: the model the remark assumes) agrees. (6), as
    the paper applies it (|J~/Jn| < 1), is the conservative rule: it fails from J = 2 Jn on."""
    jn = J / ratio
    margin = dob_condition5_margin(J, B, jn, B, 200.0, 0.006)
    poles_stable = bool(np.all(dob_closed_loop_poles(J, B, jn, B, 200.0, 0.006).real < 0))
    assert (margin > 0) == poles_stable
    nominal = tuple((PAPER_NOMINAL[a][0] / ratio, PAPER_NOMINAL[a][1]) for a in "xy")
    s = run_direct(ControllerConfig(name="dob", nominal=nominal, friction_compensation=False), _ideal())
    assert s["stable"] == poles_stable
    assert dob_condition6_holds(J, B, jn, B) == (ratio < 2.0)


def test_the_machines_unmodelled_dynamics_make_set_7_unstable_and_set_8_near_unstable():
    """On the default machine (two-mass axis, amplifier lag) DOB loses stability before (5) says: J = 3 Jn
    (Set 7) reaches 1 mm within the circle, while J = 2 Jn and 1.8 Jn (Set 8) complete it under 1 mm with a
    growing error envelope (near unstable in the paper; diverging by the growth test, and a repeated
    circle does reach 1 mm: see README), and J = Jn is stable."""
    sc = default_scenario()
    for ratios, verdict in (((3.0, 3.0), "unstable"), ((2.0, 1.8), "diverging"), ((1.0, 1.0), "stable")):
        nominal = tuple((PAPER_NOMINAL[a][0] / r, PAPER_NOMINAL[a][1]) for a, r in zip("xy", ratios))
        s = run_direct(ControllerConfig(name="dob", nominal=nominal), sc)
        assert s["stability"]["verdict"] == verdict, s["stability"]
        assert s["completed"] == (verdict != "unstable")
