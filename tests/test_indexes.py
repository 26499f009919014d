import numpy as np
import pytest

from hilservo.indexes import indexes


def test_sine_error_and_alternating_command():
    t = np.arange(10000) * 0.0004
    e = 2e-6 * np.sin(2 * np.pi * 5 * t)  # an integer number of periods
    u = np.where(np.arange(t.size) % 2, 1.0, -1.0)
    r = indexes(e, u)
    assert r["e_max_um"] == pytest.approx(2.0, rel=1e-3)
    assert r["l2_e_um"] == pytest.approx(2.0 / np.sqrt(2), rel=1e-6)
    assert r["l2_u_v"] == pytest.approx(1.0)
    assert r["c_u"] == pytest.approx(2.0 * np.sqrt((t.size - 1) / t.size) / 1.0 * np.sqrt(t.size / (t.size - 1)), rel=1e-9)


def test_constant_command_has_no_chatter():
    r = indexes(np.zeros(10), np.full(10, 2.5))
    assert r["c_u"] == 0.0 and r["l2_u_v"] == 2.5 and r["e_max_um"] == 0.0


def test_cu_uses_increments_over_n():
    u = np.array([0.0, 1.0, 1.0, 3.0])
    r = indexes(np.zeros(4), u)
    l2_du = np.sqrt((1 + 0 + 4) / 3)
    assert r["c_u"] == pytest.approx(l2_du / np.sqrt((0 + 1 + 1 + 9) / 4))
