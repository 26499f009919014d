"""Scenario files of the emulated machine: parameters in TOML, validated, with units in every name.

Schema ``hilservo-scenario/1``::

    schema = "hilservo-scenario/1"
    name = "..."
    [drive]          period, clock, when commands apply, watchdog, integration substep
    [axes.x], [axes.y]   J, B, friction, amplifier lag, encoder resolution, initial position
    [plant]          optional: an FMU as the physics (``firmware_sim.fmu``); then [axes.*] give only the
                     drive's parts (amplifier lag, encoder, travel limits) and J, B, friction are the FMU's
    [[events]]       at_s, axis, kind, and by kind:
                     "disturbance": force_v (a step) from at_s until until_s (default: for ever)
                     "amplifier_input": signal_v (volts) added to the amplifier's input, the same window:
                             it passes the amplifier's lag and saturates with the command at +-10 V
                     "cutting": force_v mean + ripple_v * sin(2 pi frequency_hz (t - at_s)), the same window
                     "load": from at_s on, the axis's inertia becomes inertia_v_per_m_s2, or grows by
                             mass_kg / force_constant_n_per_v (a mass mounted on the table)
                     "milling": end-milling forces (``firmware_sim.milling``), axis "both": spindle_rpm,
                             flutes, tool_diameter_mm, axial_depth_mm, radial_depth_mm, until_s
    Forces of overlapping events add up.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from firmware_sim.plant import AxisParams

if TYPE_CHECKING:
    from firmware_sim.fmu import FmuPlantSpec
from hilservo.shared.pacing import PERIOD_S, Pacing
from hilservo.shared.schema import ConfigError, Field, check_table, load_toml

SCHEMA = "hilservo-scenario/1"

DRIVE_FIELDS = {
    "period_s": Field(float, PERIOD_S, 5e-5, 0.1, "control period the drive expects"),
    "clock": Field(tuple(p.value for p in Pacing), Pacing.REALTIME.value),
    "apply": Field(("on_receipt", "next_sync"), "on_receipt"),
    "lockstep_command_delay_s": Field(float, 0.0001, 0.0, 0.1),
    "watchdog_periods": Field(int, 50, 1, 10000),
    "hold_periods": Field(int, 3, 0, 10000, "missed commands the last one is held for; then the output is 0"),
    "paced_sync_timeout_s": Field(float, 0.5, 0.001, 3600.0,
                                  "paced clock: fault when the drive ran this long without a SYNC"),
    "lockstep_watchdog_s": Field(float, 1.0, 0.01, 3600.0),
    "max_substep_s": Field(float, 5e-5, 1e-7, 0.01),
    # the drive's own loops in CiA 402 CSP and CSV (firmware_sim.servo_loop; the device's 0x2100 defaults)
    "servo_position_gain_per_s": Field(float, 120.0, 0.0, 10000.0, "CSP: position loop gain"),
    "servo_velocity_gain_v_per_m_s": Field(float, 150.0, 0.0, 100000.0, "CSP, CSV: velocity loop gain"),
    "servo_integral_time_s": Field(float, 0.008, 0.0, 10.0, "velocity loop integral time (0: none)"),
    "servo_velocity_feedforward": Field(float, 1.0, 0.0, 2.0, "CSP: share of the targets' speed fed forward"),
}

AXIS_FIELDS = {
    "inertia_v_per_m_s2": Field(float, None, 1e-4, 1e3),
    "damping_v_per_m_s": Field(float, None, 1e-4, 1e4),
    "coulomb_friction_v": Field(float, 0.0, 0.0, 10.0),
    "stiction_v": Field(float, 0.0, 0.0, 10.0),
    "amplifier_lag_s": Field(float, 0.0, 0.0, 0.1),
    "table_fraction": Field(float, 0.0, 0.0, 0.95, "table share of J (two-mass axis; 0: rigid)"),
    "resonance_hz": Field(float, 0.0, 0.0, 1e4, "coupled mode of a two-mass axis"),
    "resonance_damping": Field(float, 0.0, 0.0, 2.0, "damping ratio of that mode"),
    "strengthening_friction_v": Field(float, 0.0, 0.0, 10.0, "velocity-strengthening friction at speed"),
    "strengthening_speed_m_s": Field(float, 0.001, 1e-6, 1.0, "speed at which it reaches 63 %"),
    "encoder_resolution_m": Field(float, 1e-6, 1e-9, 1e-3),
    "force_constant_n_per_v": Field(float, 1000.0, 1.0, 1e6, "thrust per volt of command"),
    "initial_position_m": Field(float, 0.0, -1.0, 1.0),
    "travel_min_m": Field(float, -1.0, -10.0, 10.0, "soft travel limit: the drive faults below it"),
    "travel_max_m": Field(float, 1.0, -10.0, 10.0, "soft travel limit: the drive faults above it"),
}

FOREVER_S = 1e9

EVENT_FIELDS = {
    "at_s": Field(float, None, 0.0, 1e6),
    "until_s": Field(float, FOREVER_S, 0.0, FOREVER_S),
    "axis": Field(("x", "y", "both"), None),
    "kind": Field(("disturbance", "amplifier_input", "cutting", "load", "milling"), None),
    "force_v": Field(float, 0.0, -100.0, 100.0),
    "signal_v": Field(float, 0.0, -20.0, 20.0),
    "ripple_v": Field(float, 0.0, 0.0, 100.0),
    "frequency_hz": Field(float, 0.0, 0.0, 1e5),
    "inertia_v_per_m_s2": Field(float, 0.0, 0.0, 1e3),
    "mass_kg": Field(float, 0.0, 0.0, 1e5),
    "spindle_rpm": Field(float, 14000.0, 1.0, 1e6),
    "flutes": Field(int, 2, 1, 64),
    "tool_diameter_mm": Field(float, 25.4, 0.1, 1000.0),
    "axial_depth_mm": Field(float, 5.0, 0.0, 1000.0),
    "radial_depth_mm": Field(float, 0.2, 0.0, 1000.0),
}
EVENT_KEYS = {"disturbance": {"force_v", "until_s"}, "amplifier_input": {"signal_v", "until_s"},
              "cutting": {"force_v", "ripple_v", "frequency_hz", "until_s"},
              "load": {"inertia_v_per_m_s2", "mass_kg"},
              "milling": {"spindle_rpm", "flutes", "tool_diameter_mm", "axial_depth_mm", "radial_depth_mm",
                          "until_s"}}

TOP_FIELDS = {
    "schema": Field((SCHEMA,), None),
    "name": Field(str, None),
    "description": Field(str, ""),
}


BOTH_AXES = 2


@dataclass(frozen=True)
class Event:
    at_s: float
    axis: int  # 0 x, 1 y, BOTH_AXES (milling)
    kind: str
    value: float  # force_v (disturbance, cutting: the mean), signal_v (amplifier_input) or the inertia (load)
    until_s: float = FOREVER_S
    ripple_v: float = 0.0
    frequency_hz: float = 0.0
    milling: object = None  # a firmware_sim.milling.MillingForce for kind "milling"

    @property
    def varying(self) -> bool:
        """The force changes within a period (sampled at the middle of short substeps)."""
        return self.ripple_v != 0.0 or self.milling is not None

    def force(self, t: float) -> float:
        if self.ripple_v == 0.0:
            return self.value
        return self.value + self.ripple_v * math.sin(2 * math.pi * self.frequency_hz * (t - self.at_s))


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    period_s: float
    clock: Pacing
    apply: str
    lockstep_command_delay_s: float
    watchdog_periods: int
    lockstep_watchdog_s: float
    axes: tuple[AxisParams, ...]  # x, y; empty when an FMU is the physics (``plant``)
    encoder_resolution_m: tuple[float, float]
    force_constant_n_per_v: tuple[float, float]
    initial_position_m: tuple[float, float]
    travel_m: tuple[tuple[float, float], tuple[float, float]]
    events: tuple[Event, ...]
    source: str = "<built-in>"
    hold_periods: int = 3
    paced_sync_timeout_s: float = 0.5
    servo_gains: tuple[float, float, float, float] = (120.0, 150.0, 0.008, 1.0)  # kp, kv, ti, velocity ff
    plant: FmuPlantSpec | None = None  # an FMU as the table's physics (scenario ``[plant]``)
    max_substep_s: float = 5e-5

    def true_axes(self, what: str) -> tuple[AxisParams, ...]:
        """The machine's own parameters, for ``what`` needs them; an FMU's are not hilservo's to know."""
        if self.plant is not None:
            raise ConfigError(f"{self.source}: {what} needs the machine's true parameters, but its physics is "
                              f"the FMU {self.plant.path.name}: identify it (hilservo identify) and use the "
                              "identified machine")
        return self.axes


def parse_scenario(data: dict, source: str = "<scenario>", base_dir: Path | None = None) -> Scenario:
    """``base_dir``: where a ``[plant]`` FMU's path starts (the scenario file's folder)."""
    top = {k: v for k, v in data.items() if k not in ("drive", "axes", "events", "plant")}
    top = check_table(source, top, TOP_FIELDS, top=True)
    drive = check_table(f"{source}: drive", data.get("drive", {}), DRIVE_FIELDS)
    if "plant" in data:
        return _fmu_scenario(data, source, top, drive, base_dir or Path("."))
    axes_table = data.get("axes")
    if not isinstance(axes_table, dict):
        raise ConfigError(f"{source}: axes: missing (need [axes.x] and [axes.y])")
    extra = sorted(set(axes_table) - {"x", "y"})
    if extra:
        raise ConfigError(f"{source}: axes.{extra[0]}: unknown axis (allowed: x, y)")
    params, res, x0, kf, travel = [], [], [], [], []
    for name in ("x", "y"):
        if name not in axes_table:
            raise ConfigError(f"{source}: axes.{name}: missing")
        a = check_table(f"{source}: axes.{name}", axes_table[name], AXIS_FIELDS)
        if a["stiction_v"] < a["coulomb_friction_v"]:
            raise ConfigError(f"{source}: axes.{name}.stiction_v = {a['stiction_v']}: must be >= "
                              f"coulomb_friction_v ({a['coulomb_friction_v']})")
        if a["table_fraction"] > 0 and a["resonance_hz"] <= 0:
            raise ConfigError(f"{source}: axes.{name}.resonance_hz: a two-mass axis (table_fraction > 0) needs "
                              "a positive resonance")
        params.append(AxisParams(a["inertia_v_per_m_s2"], a["damping_v_per_m_s"], a["coulomb_friction_v"],
                                 a["stiction_v"], a["amplifier_lag_s"], drive["max_substep_s"],
                                 a["table_fraction"], a["resonance_hz"], a["resonance_damping"],
                                 a["strengthening_friction_v"], a["strengthening_speed_m_s"]))
        res.append(a["encoder_resolution_m"])
        kf.append(a["force_constant_n_per_v"])
        if not a["travel_min_m"] < a["initial_position_m"] < a["travel_max_m"]:
            raise ConfigError(f"{source}: axes.{name}: need travel_min_m < initial_position_m < travel_max_m "
                              f"({a['travel_min_m']}, {a['initial_position_m']}, {a['travel_max_m']})")
        travel.append((a["travel_min_m"], a["travel_max_m"]))
        x0.append(a["initial_position_m"])
    events = parse_events(data.get("events", []), params, kf, source)
    return Scenario(axes=(params[0], params[1]), encoder_resolution_m=tuple(res), force_constant_n_per_v=tuple(kf),
                    initial_position_m=tuple(x0), travel_m=(travel[0], travel[1]), events=tuple(events),
                    **_drive_fields(top, drive, source))


def _drive_fields(top: dict, drive: dict, source: str) -> dict:
    """The Scenario's fields that do not depend on what the physics is: its name and its drive."""
    return {"name": top["name"], "description": top["description"], "period_s": drive["period_s"],
            "clock": Pacing.parse(drive["clock"]), "apply": drive["apply"],
            "lockstep_command_delay_s": drive["lockstep_command_delay_s"],
            "watchdog_periods": drive["watchdog_periods"], "lockstep_watchdog_s": drive["lockstep_watchdog_s"],
            "source": source, "hold_periods": drive["hold_periods"],
            "paced_sync_timeout_s": drive["paced_sync_timeout_s"], "max_substep_s": drive["max_substep_s"],
            "servo_gains": (drive["servo_position_gain_per_s"], drive["servo_velocity_gain_v_per_m_s"],
                            drive["servo_integral_time_s"], drive["servo_velocity_feedforward"])}


def _fmu_scenario(data: dict, source: str, top: dict, drive: dict, base_dir: Path) -> Scenario:
    """A scenario whose physics is an FMU: ``[axes.*]`` keep the drive's parts only."""
    from firmware_sim.fmu import AXIS_KEYS_WITH_FMU, parse_plant

    axes_table = data.get("axes", {})
    if not isinstance(axes_table, dict):
        raise ConfigError(f"{source}: axes: must be a table of axes")
    fields = {k: f for k, f in AXIS_FIELDS.items() if k in AXIS_KEYS_WITH_FMU}
    checked = {}
    for name, table in axes_table.items():
        if isinstance(table, dict):
            physics = sorted(set(table) - AXIS_KEYS_WITH_FMU)
            if physics and physics[0] in AXIS_FIELDS:
                raise ConfigError(f"{source}: axes.{name}.{physics[0]}: the FMU of [plant] is the physics; with it "
                                  f"[axes.{name}] takes only {', '.join(sorted(AXIS_KEYS_WITH_FMU))}")
        checked[name] = check_table(f"{source}: axes.{name}", table, fields)
    plant = parse_plant(data["plant"], source, base_dir, axes_table)
    stray = sorted(set(checked) - set(plant.axis_names))
    if stray:
        raise ConfigError(f"{source}: axes.{stray[0]}: not an axis of [plant.axes] ({', '.join(plant.axis_names)})")
    axis = [checked.get(n) or {k: f.default for k, f in fields.items()} for n in ("x", "y")]
    for name, a in zip(("x", "y"), axis):
        if not a["travel_min_m"] < a["travel_max_m"]:
            raise ConfigError(f"{source}: axes.{name}: need travel_min_m < travel_max_m")
    kf = [a["force_constant_n_per_v"] for a in axis]
    events = parse_events(data.get("events", []), fmu_inertias(plant, source), kf, source)
    return Scenario(axes=(), encoder_resolution_m=tuple(a["encoder_resolution_m"] for a in axis),
                    force_constant_n_per_v=tuple(kf), initial_position_m=(0.0, 0.0),
                    travel_m=((axis[0]["travel_min_m"], axis[0]["travel_max_m"]),
                              (axis[1]["travel_min_m"], axis[1]["travel_max_m"])), events=tuple(events),
                    plant=plant, **_drive_fields(top, drive, source))


class _LoadOnly:
    """What a load event needs of an axis: its inertia; an FMU's, where it maps one, else none (refused)."""

    def __init__(self, source: str, axis: str, inertia: float | None):
        self.source, self.axis, self._inertia = source, axis, inertia

    @property
    def inertia(self) -> float:
        if self._inertia is None or math.isnan(self._inertia):
            raise ConfigError(f"{self.source}: a load event on {self.axis} needs the FMU's inertia: map "
                              f"[plant.axes.{self.axis}].inertia_parameter to a tunable parameter with a start value")
        return self._inertia


def fmu_inertias(plant: FmuPlantSpec, source: str) -> list:
    return [_LoadOnly(source, m.name, None if m.inertia_vr is None else m.inertia) for m in plant.axes[:2]]


def parse_events(raw_events, params, kf, source: str) -> list[Event]:
    """The ``[[events]]`` of a scenario or an experiment file, validated, by start time."""
    events = []
    if not isinstance(raw_events, list):
        raise ConfigError(f"{source}: events: must be an array of tables ([[events]])")
    for i, raw in enumerate(raw_events):
        e = check_table(f"{source}: events[{i}]", raw, EVENT_FIELDS)
        where = f"{source}: events[{i}]"
        if isinstance(raw, dict):
            stray = sorted(set(raw) - {"at_s", "axis", "kind"} - EVENT_KEYS[e["kind"]])
            if stray:
                raise ConfigError(f"{where}.{stray[0]}: not a key of a {e['kind']} event "
                                  f"(allowed: {', '.join(sorted(EVENT_KEYS[e['kind']]))})")
        if e["kind"] == "load" and (e["inertia_v_per_m_s2"] > 0) == (e["mass_kg"] > 0):
            raise ConfigError(f"{where}: a load event needs exactly one of inertia_v_per_m_s2 and mass_kg > 0")
        if e["kind"] == "cutting" and e["ripple_v"] > 0 and e["frequency_hz"] <= 0:
            raise ConfigError(f"{where}.frequency_hz: a cutting force with ripple needs a positive frequency")
        if e["kind"] == "milling" and e["axis"] != "both":
            raise ConfigError(f"{where}.axis = {e['axis']!r}: a milling force acts on both axes (\"both\")")
        if e["kind"] == "milling" and e["radial_depth_mm"] > e["tool_diameter_mm"]:
            raise ConfigError(f"{where}.radial_depth_mm = {e['radial_depth_mm']}: must not exceed the tool "
                              f"diameter ({e['tool_diameter_mm']})")
        if e["until_s"] <= e["at_s"]:
            raise ConfigError(f"{where}.until_s = {e['until_s']}: must be after at_s ({e['at_s']})")
        milling = None
        if e["kind"] == "milling":
            from firmware_sim.milling import EndMill, MillingForce

            milling = MillingForce(EndMill(e["spindle_rpm"], e["flutes"], e["tool_diameter_mm"],
                                           e["axial_depth_mm"], e["radial_depth_mm"]))
        if milling is not None:  # one event for both axes: the force model gives X and Y together
            events.append(Event(e["at_s"], BOTH_AXES, e["kind"], 0.0, e["until_s"], milling=milling))
            continue
        for axis in ((0, 1) if e["axis"] == "both" else (("x", "y").index(e["axis"]),)):
            if e["kind"] == "load":
                base = params[axis].inertia  # an FMU without a mapped inertia refuses a load here
                value = e["inertia_v_per_m_s2"] or base + e["mass_kg"] / kf[axis]
            elif e["kind"] == "amplifier_input":
                value = e["signal_v"]
            else:
                value = e["force_v"]
            events.append(Event(e["at_s"], axis, e["kind"], value, e["until_s"], e["ripple_v"], e["frequency_hz"],
                                milling))
    events.sort(key=lambda ev: ev.at_s)
    return events


def load_scenario(path: Path | str) -> Scenario:
    return parse_scenario(load_toml(path), str(path), Path(path).resolve().parent)


def builtin_scenario_path(name: str = "paper_xy") -> Path:
    return Path(str(importlib.resources.files("firmware_sim.scenarios").joinpath(f"{name}.toml")))


def default_scenario() -> Scenario:
    return load_scenario(builtin_scenario_path())


def resolve_scenario(name: str, base_dir: Path) -> Path:
    """A built-in scenario's name (``paper_xy``) or a path, relative to ``base_dir``."""
    if name.endswith(".toml") or "/" in name:
        return (base_dir / name).resolve()
    path = builtin_scenario_path(name)
    if not path.exists():
        raise ConfigError(f"scenario {name!r}: no such built-in scenario (and not a .toml path)")
    return path


def experiment_scenario(data: dict, source: str, base_dir: Path, scenario_data: dict | None = None) -> Scenario:
    """The machine of an experiment file: its ``scenario`` plus the experiment's own ``[[events]]``
    (conditions such as a disturbance, a load or a cut; never different machine parameters).
    ``scenario_data``: that machine's TOML as a sweep changed it, instead of the file."""
    name = data.get("scenario")
    if not isinstance(name, str):
        raise ConfigError(f"{source}: scenario: missing (a built-in name such as 'paper_xy', or a path)")
    path = resolve_scenario(name, base_dir)
    sc = load_scenario(path) if scenario_data is None else parse_scenario(scenario_data, str(path), path.parent)
    params = list(sc.axes) if sc.plant is None else fmu_inertias(sc.plant, source)
    extra = parse_events(data.get("events", []), params, list(sc.force_constant_n_per_v), source)
    events = tuple(sorted(sc.events + tuple(extra), key=lambda ev: ev.at_s))
    return dataclasses.replace(sc, events=events, source=f"{sc.source} + {source}")
