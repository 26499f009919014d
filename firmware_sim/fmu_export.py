"""The built-in table of any scenario as an FMU, and the scenario that puts it behind the drive.

``export(scenario, out)`` packs ``firmware_sim/table_fmu.py`` with PythonFMU's builder (FMI 2.0
co-simulation): the machine's numbers as ``table_machine.py``, the kernel's source as ``table_plant.py``.
Beside ``out`` (``table.fmu``) it writes ``table.toml``: the scenario's drive, its encoders and travel limits,
and a ``[plant]`` whose mapping sends the amplifier input to ``u_<a>`` and the scenario's forces to ``d_<a>``
(after the kernel's own lag), reads ``x_<a>``, ``v_<a>`` and ``table_v_<a>``, and lets load events set
``J_<a>``. Through it the drive runs the built-in plant bit for bit.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from firmware_sim.scenario import Scenario
from hilservo.shared.schema import ConfigError

HERE = Path(__file__).resolve().parent


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def mapping_toml(scenario: Scenario, fmu_name: str) -> str:
    """The scenario that puts the exported table behind the drive (module docstring)."""
    drive = {"period_s": scenario.period_s, "clock": scenario.clock.value, "apply": scenario.apply,
             "lockstep_command_delay_s": scenario.lockstep_command_delay_s,
             "watchdog_periods": scenario.watchdog_periods, "hold_periods": scenario.hold_periods,
             "paced_sync_timeout_s": scenario.paced_sync_timeout_s,
             "lockstep_watchdog_s": scenario.lockstep_watchdog_s, "max_substep_s": scenario.max_substep_s,
             "servo_position_gain_per_s": scenario.servo_gains[0],
             "servo_velocity_gain_v_per_m_s": scenario.servo_gains[1],
             "servo_integral_time_s": scenario.servo_gains[2], "servo_velocity_feedforward": scenario.servo_gains[3]}
    lines = ['schema = "hilservo-scenario/1"', f'name = "{scenario.name}-fmu"',
             f'description = "{scenario.name} (hilservo\'s built-in table) as an FMU: hilservo export-fmu"', "",
             "[drive]", *(f"{k} = {_toml_value(v)}" for k, v in drive.items()), "", "[plant]",
             f'fmu = "{fmu_name}"']
    for i, a in enumerate(("x", "y")):
        lines += ["", f"[plant.axes.{a}]", f'input = "u_{a}"', f'force_input = "d_{a}"', f'position = "x_{a}"',
                  f'velocity = "v_{a}"', f'table_velocity = "table_v_{a}"', f'inertia_parameter = "J_{a}"',
                  "", f"[axes.{a}]", f"encoder_resolution_m = {scenario.encoder_resolution_m[i]!r}",
                  f"force_constant_n_per_v = {scenario.force_constant_n_per_v[i]!r}",
                  f"travel_min_m = {scenario.travel_m[i][0]!r}", f"travel_max_m = {scenario.travel_m[i][1]!r}"]
    return "\n".join(lines) + "\n"


def export(scenario: Scenario, out: Path) -> tuple[Path, Path]:
    """Write ``out`` (the FMU) and ``out`` with ``.toml`` (its scenario); their paths."""
    if scenario.plant is not None:
        raise ConfigError(f"{scenario.source}: its physics is already an FMU ({scenario.plant.path.name})")
    if scenario.events:
        raise ConfigError(f"{scenario.source}: has events: export the machine alone (an experiment adds its "
                          "events to the exported scenario as to any other)")
    if importlib.util.find_spec("pythonfmu") is None:
        raise ConfigError("exporting an FMU needs PythonFMU: pip install pythonfmu")
    if out.suffix != ".fmu":
        raise ConfigError(f"{out}: the FMU's file name must end in .fmu")
    machine = {"name": scenario.name, "description": f"{scenario.name}: hilservo's X-Y table (firmware_sim.plant)",
               "axes": {a: dataclasses.asdict(p) for a, p in zip(("x", "y"), scenario.axes)},
               "initial_position_m": dict(zip(("x", "y"), scenario.initial_position_m))}
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hilservo-fmu-") as tmp:
        folder = Path(tmp)
        (folder / "table_machine.py").write_text(f'"""{scenario.name}, as exported."""\n\nMACHINE = {machine!r}\n')
        shutil.copy(HERE / "plant.py", folder / "table_plant.py")
        shutil.copy(HERE / "table_fmu.py", folder / "table_fmu.py")
        r = subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(folder / "table_fmu.py"), "-d",
                            str(folder), str(folder / "table_machine.py"), str(folder / "table_plant.py")],
                           capture_output=True, text=True, cwd=folder, check=False)
        built = folder / "HilservoTable.fmu"
        if r.returncode != 0 or not built.exists():
            raise ConfigError(f"PythonFMU could not build the FMU: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
        shutil.move(str(built), out)
    toml = out.with_suffix(".toml")
    toml.write_text(mapping_toml(scenario, out.name))
    return out, toml
