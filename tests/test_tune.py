"""hilservo tune: the paper's gain tuning as a search, against the rule it states."""

import subprocess
import sys

import pytest

from hilservo.shared.schema import ConfigError
from hilservo.sweep.tune import chatter_limits, knee, tune


def test_pd_tuning_stops_at_the_chatter_limit_and_its_answer_obeys_the_rule():
    r = tune(2, "pd")
    assert r["chatter_limit"] == {"x": round(0.14 * 1.3, 4), "y": round(0.17 * 1.3, 4)}  # Table I, Set 2 PD
    ok = [p for p in r["path"] if p["ok"]]
    answer = r["answer_run"]
    assert answer["ok"] and answer["value"] == r["answer"]
    # no good run improves e_M on the answer by more than 5 %, and every less aggressive one is worse than that
    assert all(p["e_max_um"] >= 0.95 * answer["e_max_um"] for p in ok)
    assert all(p["e_max_um"] * 0.95 > min(q["e_max_um"] for q in ok) for p in ok if p["value"] < r["answer"])
    # the next value tried above the answer is over the chatter limit or not stable
    above = [p for p in r["path"] if p["value"] > r["answer"]]
    assert (above and not min(above, key=lambda p: p["value"])["ok"]) or \
        all(p["e_max_um"] >= 0.95 * answer["e_max_um"] for p in above)
    assert 100 < r["answer"] < 400  # the paper ran wn = 200


def test_the_knee_is_the_least_aggressive_value_within_5_percent_of_the_best():
    runs = [{"value": v, "e_max_um": e} for v, e in ((1, 10.0), (2, 5.0), (4, 4.0), (8, 3.9), (16, 3.85))]
    assert knee(runs, +1, 0.05)["value"] == 4
    assert knee(runs, -1, 0.05)["value"] == 16  # smaller is more aggressive: the largest value near the best


def test_an_unstable_paper_cell_needs_an_explicit_limit():
    with pytest.raises(ConfigError, match="--max-chatter"):
        chatter_limits(7, "dob", None)
    assert chatter_limits(7, "dob", 0.3) == (0.3, 0.3)


def test_tune_prints_its_path_and_compares_with_the_paper():
    out = subprocess.run([sys.executable, "-m", "hilservo", "tune", "--set", "2", "--controller", "dob"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "refine" in out.stdout or "step" in out.stdout
    assert "the paper: 0.006" in out.stdout and "answer: controller.tau_s = " in out.stdout
