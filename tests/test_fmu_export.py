"""The built-in table exported as an FMU (``hilservo export-fmu``, PythonFMU) and run behind the drive: every
run of both of the paper's tables gives the built-in plant's log cell for cell, and so does a run over the
bus in lockstep."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.scenario import load_scenario
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.paper.tables import TABLE_SETS, run_experiment
from hilservo.rig.experiment import builtin_experiment, builtin_experiment_path
from hilservo.shared.schema import ConfigError
from hilservo.verify.fmu_tables import with_machine

WALL_CLOCK = {"enc_wait_us", "compute_us", "period_error_us"}  # the controller's own timings, not the physics
COLUMNS = [c for c in INDEX if c not in WALL_CLOCK]


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "paper_xy.fmu"
    r = subprocess.run([sys.executable, "-m", "hilservo", "export-fmu", "--out", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"{out} (FMI 2.0 co-simulation, PythonFMU)" in r.stdout
    return out.with_suffix(".toml")


def same_cells(a: np.ndarray, b: np.ndarray) -> list[str]:
    return [c for c in COLUMNS if not np.array_equal(a[:, INDEX[c]], b[:, INDEX[c]], equal_nan=True)]


@pytest.mark.parametrize("table", (1, 2))
def test_every_run_of_both_tables_through_the_exported_fmu_is_the_built_in_plants_cell_for_cell(
        exported, tmp_path, table):
    # the FMU in a process of its own (hilservo.verify.fmu_tables): PythonFMUs of other PythonFMU versions
    # (crane-fmu's, in tests/test_fmu.py) may share this worker's interpreter, and they do not mix
    sets = ",".join(map(str, TABLE_SETS[table]))
    r = subprocess.run([sys.executable, "-m", "hilservo.verify.fmu_tables", str(exported), str(tmp_path / "fmu"),
                        "--sets", sets], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert with_machine(TABLE_SETS[table][0], exported).scenario().plant is not None
    for n in TABLE_SETS[table]:
        exp = builtin_experiment(n)
        for law in exp.controllers:
            run_experiment(exp, law, out=tmp_path / "built-in" / f"set{n}" / law)
            a, b = (SignalLog.load(tmp_path / side / f"set{n}" / law / "signals.npy") for side in ("built-in", "fmu"))
            assert len(a) == len(b) and same_cells(a, b) == [], (n, law, same_cells(a, b))


@pytest.mark.slow
def test_over_the_bus_in_lockstep_set_6s_milling_through_the_fmu_is_the_built_in_direct_run(exported, tmp_path,
                                                                                               local_bus):
    """Set 6 (end milling: forces from the table's speed, on both axes) with ARC: firmware-sim serves the
    exported FMU, hilservo experiment drives it in lockstep (each a process of its own)."""
    experiment = tmp_path / "set6.toml"
    experiment.write_text(builtin_experiment_path(6).read_text().replace('scenario = "paper_xy"',
                                                                         f'scenario = "{exported}"'))
    r = subprocess.run([sys.executable, "-m", "hilservo", "experiment", "--file", str(experiment), "--controller",
                        "arc", "--clock", "lockstep", "--out", str(tmp_path / "bus"), *local_bus.cli_args()],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout, r.stderr)
    run_experiment(builtin_experiment(6), "arc", out=tmp_path / "direct")
    a, b = SignalLog.load(tmp_path / "direct" / "signals.npy"), SignalLog.load(tmp_path / "bus" / "signals.npy")
    assert len(a) == len(b) and same_cells(a, b) == []


def test_a_scenario_that_cannot_be_exported_is_one_line(exported, tmp_path):
    with pytest.raises(ConfigError, match="its physics is already an FMU"):
        from firmware_sim.fmu_export import export

        export(load_scenario(exported), tmp_path / "again.fmu")
    r = subprocess.run([sys.executable, "-m", "hilservo", "export-fmu", "--out", str(tmp_path / "table.zip")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().endswith("the FMU's file name must end in .fmu"), r.stderr
