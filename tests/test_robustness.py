"""The robustness study: Section V's 9 claims per profile, the split that decides a failing claim, the command."""

import json
import subprocess
import sys

import numpy as np

from hilservo.sweep.robustness import analyse, best_split, claims


def test_the_best_split_finds_the_parameter_and_the_side():
    rng = np.random.default_rng(3)
    x = rng.uniform(0.7, 1.3, 300)
    holds = x > 0.85
    t, side, acc = best_split(x, holds)
    assert side == "<" and abs(t - 0.85) < 0.01 and acc == 1.0
    t, side, acc = best_split(-x, holds)
    assert side == ">" and acc == 1.0


def _row(stable=True, e=1.0, l2=1.0, **extra):
    return {"stable": "true" if stable else "false", "x_e_max_um": e, "y_e_max_um": e, "x_l2_e_um": l2,
            "y_l2_e_um": l2, **extra}


def test_claims_read_an_unstable_run_as_worse_than_any_number():
    runs = {n: {"arc": _row(e=1), "dob": _row(e=2, l2=2), "pd": _row(e=3, l2=3)} for n in range(1, 9)}
    runs[7]["dob"] = _row(stable=False)
    assert all(met for _, met in claims(runs))
    runs[1]["pd"] = _row(stable=False)  # PD unstable: still worse than DOB
    runs[4]["dob"] = _row(stable=False)  # DOB unstable beside a stable ARC: ARC is the better
    assert all(met for _, met in claims(runs))
    runs[2]["arc"] = _row(stable=False)
    met = dict(claims(runs))
    assert not met["Set 2: ARC < DOB < PD on e_M and L2[e], both axes"]
    assert not met["Set 7: ARC stable, within 1.5x its Set 2 e_M and L2[e]"]


def test_analyse_names_the_deciding_parameter():
    rows = []
    for k, f in enumerate(np.linspace(0.7, 1.3, 40)):
        for n in range(1, 9):
            pd_e = 3 if f < 1.1 else 0.5  # claim 1 fails where f > 1.1
            for c, e in (("arc", 1), ("dob", 2), ("pd", pd_e if n == 1 else 3)):
                stable = not (n == 7 and c == "dob")
                rows.append(_row(stable, e, e, sample=k, set=n, controller=c, f=f, g=1.0 + 0.01 * (k % 3)))
    result = analyse(rows, ["f", "g"])
    first = result[0]
    assert first["holds"] == sum(np.linspace(0.7, 1.3, 40) < 1.1) and first["profiles"] == 40
    split = first["decided_by"]["fails_when"]
    assert first["decided_by"]["parameter"] == "f" and split.startswith("f > ") and 1.08 < float(split[4:]) < 1.11
    assert all("decided_by" not in r for r in result[1:])


def test_robustness_command_on_two_profiles(tmp_path):
    out = subprocess.run([sys.executable, "-m", "hilservo", "robustness", "--profiles", "2", "--out",
                          str(tmp_path), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    r = json.loads((tmp_path / "robustness.json").read_text())
    assert len(r["claims"]) == 9 and all(c["profiles"] == 2 for c in r["claims"])
    # the paper's own profile: every claim holds, as hilservo claims reports on the tables
    assert all(c["on_paper_xy"] for c in r["claims"])
    assert r["sweep"]["runs"] == 2 * 19
    assert sum(line.startswith(("| 1 ", "| 9 ")) for line in (tmp_path / "robustness.md").read_text().splitlines()) == 2
