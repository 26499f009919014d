"""Scenario files of the emulated machine: parameters in TOML, validated, with units in every name.

Schema ``hilservo-scenario/1``::

    schema = "hilservo-scenario/1"
    name = "..."
    [drive]          period, clock, when commands apply, watchdog, integration substep
    [axes.x], [axes.y]   J, B, friction, amplifier lag, encoder resolution, travel
    [[events]]       at_s, axis, kind = "disturbance" (force_v) | "load" (inertia_v_per_m_s2)
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path

from firmware_sim.plant import AxisParams
from hilservo.configcheck import ConfigError, Field, check_table, load_toml

SCHEMA = "hilservo-scenario/1"

DRIVE_FIELDS = {
    "period_s": Field(float, 0.0004, 5e-5, 0.1, "control period the drive expects"),
    "clock": Field(("realtime", "lockstep"), "realtime"),
    "apply": Field(("on_receipt", "next_sync"), "on_receipt"),
    "lockstep_command_delay_s": Field(float, 0.0001, 0.0, 0.1),
    "watchdog_periods": Field(int, 50, 1, 10000),
    "lockstep_watchdog_s": Field(float, 1.0, 0.01, 3600.0),
    "max_substep_s": Field(float, 5e-5, 1e-7, 0.01),
}

AXIS_FIELDS = {
    "inertia_v_per_m_s2": Field(float, None, 1e-4, 1e3),
    "damping_v_per_m_s": Field(float, None, 1e-4, 1e4),
    "coulomb_friction_v": Field(float, 0.0, 0.0, 10.0),
    "stiction_v": Field(float, 0.0, 0.0, 10.0),
    "amplifier_lag_s": Field(float, 0.0, 0.0, 0.1),
    "encoder_resolution_m": Field(float, 1e-6, 1e-9, 1e-3),
    "initial_position_m": Field(float, 0.0, -1.0, 1.0),
}

EVENT_FIELDS = {
    "at_s": Field(float, None, 0.0, 1e6),
    "axis": Field(("x", "y", "both"), None),
    "kind": Field(("disturbance", "load"), None),
    "force_v": Field(float, 0.0, -100.0, 100.0),
    "inertia_v_per_m_s2": Field(float, 0.0, 0.0, 1e3),
}

TOP_FIELDS = {
    "schema": Field((SCHEMA,), None),
    "name": Field(str, None),
    "description": Field(str, ""),
}


@dataclass(frozen=True)
class Event:
    at_s: float
    axis: int  # 0 x, 1 y
    kind: str
    value: float  # force_v for disturbance, inertia for load


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    period_s: float
    clock: str
    apply: str
    lockstep_command_delay_s: float
    watchdog_periods: int
    lockstep_watchdog_s: float
    axes: tuple[AxisParams, AxisParams]
    encoder_resolution_m: tuple[float, float]
    initial_position_m: tuple[float, float]
    events: tuple[Event, ...]
    source: str = "<built-in>"


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    top = {k: v for k, v in data.items() if k not in ("drive", "axes", "events")}
    top = check_table(source, top, TOP_FIELDS)
    drive = check_table(f"{source}: drive", data.get("drive", {}), DRIVE_FIELDS)
    axes_table = data.get("axes")
    if not isinstance(axes_table, dict):
        raise ConfigError(f"{source}: axes: missing (need [axes.x] and [axes.y])")
    extra = sorted(set(axes_table) - {"x", "y"})
    if extra:
        raise ConfigError(f"{source}: axes.{extra[0]}: unknown axis (allowed: x, y)")
    params, res, x0 = [], [], []
    for name in ("x", "y"):
        if name not in axes_table:
            raise ConfigError(f"{source}: axes.{name}: missing")
        a = check_table(f"{source}: axes.{name}", axes_table[name], AXIS_FIELDS)
        if a["stiction_v"] < a["coulomb_friction_v"]:
            raise ConfigError(f"{source}: axes.{name}.stiction_v = {a['stiction_v']}: must be >= "
                              f"coulomb_friction_v ({a['coulomb_friction_v']})")
        params.append(AxisParams(a["inertia_v_per_m_s2"], a["damping_v_per_m_s"], a["coulomb_friction_v"],
                                 a["stiction_v"], a["amplifier_lag_s"], drive["max_substep_s"]))
        res.append(a["encoder_resolution_m"])
        x0.append(a["initial_position_m"])
    events = []
    raw_events = data.get("events", [])
    if not isinstance(raw_events, list):
        raise ConfigError(f"{source}: events: must be an array of tables ([[events]])")
    for i, raw in enumerate(raw_events):
        e = check_table(f"{source}: events[{i}]", raw, EVENT_FIELDS)
        if e["kind"] == "load" and e["inertia_v_per_m_s2"] <= 0:
            raise ConfigError(f"{source}: events[{i}].inertia_v_per_m_s2: a load event needs a positive inertia")
        value = e["force_v"] if e["kind"] == "disturbance" else e["inertia_v_per_m_s2"]
        for axis in ((0, 1) if e["axis"] == "both" else (("x", "y").index(e["axis"]),)):
            events.append(Event(e["at_s"], axis, e["kind"], value))
    events.sort(key=lambda ev: ev.at_s)
    return Scenario(top["name"], top["description"], drive["period_s"], drive["clock"], drive["apply"],
                    drive["lockstep_command_delay_s"], drive["watchdog_periods"], drive["lockstep_watchdog_s"],
                    tuple(params), tuple(res), tuple(x0), tuple(events), source)


def load_scenario(path: Path | str) -> Scenario:
    return parse_scenario(load_toml(path), str(path))


def builtin_scenario_path(name: str = "paper_xy") -> Path:
    return Path(str(importlib.resources.files("firmware_sim.scenarios").joinpath(f"{name}.toml")))


def default_scenario() -> Scenario:
    return load_scenario(builtin_scenario_path())
