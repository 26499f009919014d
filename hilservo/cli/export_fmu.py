"""``hilservo export-fmu [--scenario NAME|FILE] --out table.fmu``: the built-in table as an FMU, and its scenario."""

from __future__ import annotations

from pathlib import Path


def cmd_export_fmu(args) -> int:
    from firmware_sim.fmu_export import export
    from firmware_sim.scenario import load_scenario, resolve_scenario

    scenario = load_scenario(resolve_scenario(args.scenario, Path.cwd()))
    fmu, toml = export(scenario, Path(args.out))
    print(f"hilservo export-fmu: {fmu} (FMI 2.0 co-simulation, PythonFMU) and {toml} (firmware-sim --scenario "
          f"{toml}: the drive runs {scenario.name}'s table through the FMU)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export-fmu", help="the built-in X-Y table of a scenario as a co-simulation FMU, with the "
                                          "scenario that runs it behind firmware-sim")
    p.add_argument("--scenario", default="paper_xy", help="a built-in scenario's name or a .toml (default paper_xy)")
    p.add_argument("--out", required=True, help="the FMU to write (.fmu); its scenario goes beside it (.toml)")
    p.set_defaults(func=cmd_export_fmu)
