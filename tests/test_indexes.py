import numpy as np
import pytest

from hilservo.analysis.indexes import indexes


def test_sine_error_and_alternating_command():
    t = np.arange(10000) * 0.0004
    e = 2e-6 * np.sin(2 * np.pi * 5 * t)  # an integer number of periods
    u = np.where(np.arange(t.size) % 2, 1.0, -1.0)
    r = indexes(e, u)
    assert r["e_max_um"] == pytest.approx(2.0, rel=1e-3)
    assert r["l2_e_um"] == pytest.approx(2.0 / np.sqrt(2), rel=1e-6)
    assert r["l2_u_v"] == pytest.approx(1.0)
    n = t.size
    assert r["c_u"] == pytest.approx(2.0 * np.sqrt((n - 1) / n) / 1.0 * np.sqrt(n / (n - 1)), rel=1e-9)


def test_constant_command_has_no_chatter():
    r = indexes(np.zeros(10), np.full(10, 2.5))
    assert r["c_u"] == 0.0 and r["l2_u_v"] == 2.5 and r["e_max_um"] == 0.0


def test_cu_uses_increments_over_n():
    u = np.array([0.0, 1.0, 1.0, 3.0])
    r = indexes(np.zeros(4), u)
    l2_du = np.sqrt((1 + 0 + 4) / 3)
    assert r["c_u"] == pytest.approx(l2_du / np.sqrt((0 + 1 + 1 + 9) / 4))


def _log(e_x):
    import numpy as np

    from hilservo.loop.signal_log import COLUMNS, INDEX

    n = e_x.size
    data = np.zeros((n, len(COLUMNS)))
    data[:, INDEX["t_s"]] = np.arange(n) * 0.0004
    data[:, INDEX["enc_ok"]] = 1.0
    data[:, INDEX["e_x_m"]] = e_x
    moving = int(n * 0.9)
    data[:moving, INDEX["yd_x_m"]] = np.arange(moving) * 1e-7  # motion, then a rest of 10 %
    data[moving:, INDEX["yd_x_m"]] = data[moving - 1, INDEX["yd_x_m"]]
    return data


def test_stability_sees_a_growing_oscillation_and_not_a_decaying_transient():
    import numpy as np

    from hilservo.analysis.summary import axis_indexes, stability

    t = np.arange(3750) * 0.0004
    growing = 3e-6 * np.exp(2.8 * t) * np.sin(2 * np.pi * 19 * t)  # 3 -> 200 um in 1.5 s
    data = _log(growing)
    st = stability(axis_indexes(data), data, True)
    assert st["verdict"] == "diverging" and st["growth_per_s"] == pytest.approx(2.8, rel=0.15)
    transient = 40e-6 * np.exp(-8 * np.clip(t - 1.2, 0, None)) * (t > 1.2) * np.sin(2 * np.pi * 19 * t)
    data = _log(transient)  # a disturbance switched off at 1.2 s: a jump, then decay
    assert stability(axis_indexes(data), data, True)["verdict"] == "stable"
    data = _log(np.full(t.size, 2e-3))
    assert stability(axis_indexes(data), data, True) == {"verdict": "unstable", "growth_per_s": None,
                                                        "reason": "x: |e| reached 1000 um"}
