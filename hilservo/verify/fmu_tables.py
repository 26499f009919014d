"""Both of the paper's tables with their machine, paper_xy, replaced by another scenario (the built-in table
exported as an FMU, ``hilservo export-fmu``): each set's runs in one process, their signal logs in
``OUT/set<N>/<law>/``. ``python -m hilservo.verify.fmu_tables SCENARIO OUT [--sets 1,2,...]``; the tests
compare the logs with the built-in plant's cell for cell (tests/test_fmu_export.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hilservo.paper.tables import TABLE_SETS, run_experiment
from hilservo.rig.experiment import Experiment, builtin_experiment_path, parse_experiment
from hilservo.shared.schema import load_toml


def with_machine(set_number: int, scenario_toml: Path) -> Experiment:
    """Set ``set_number`` with its machine replaced by ``scenario_toml`` (its FMU's path made absolute)."""
    machine = load_toml(scenario_toml)
    if "plant" in machine:
        machine["plant"]["fmu"] = str((scenario_toml.parent / machine["plant"]["fmu"]).resolve())
    path = builtin_experiment_path(set_number)
    return parse_experiment(load_toml(path), path, machine)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--sets", default=",".join(str(n) for n in TABLE_SETS[1] + TABLE_SETS[2]))
    args = ap.parse_args(argv)
    for n in (int(s) for s in args.sets.split(",")):
        exp = with_machine(n, args.scenario)
        for law in exp.controllers:
            run_experiment(exp, law, out=args.out / f"set{n}" / law)
            print(f"set {n} {law}: {args.out / f'set{n}' / law}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
