"""Dotted parameter paths: where a swept value lands in the experiment's and the machine's TOML.

- ``scenario.axes.x.KEY`` (``y``; ``both`` sets x and y), ``scenario.drive.KEY``: the machine's file
  (``hilservo-scenario/1``: ``scenario.axes.both.resonance_hz``, ``scenario.drive.hold_periods``);
- ``trajectory.KEY``: the experiment's ``[trajectory]`` (``trajectory.feed_m_per_min``);
- ``events.I.KEY``: the experiment's I-th ``[[events]]``, from 0 (``events.0.force_v``);
- ``controller.KEY``: ``wn``, ``tau_s``, ``k_per_j``, ``gamma_per_j`` (as ``ControllerConfig`` names them),
  or the experiment file's own keys (``wn_rad_s``, ``friction_compensation``, ``dob.tau_s``,
  ``arc.k_per_j``, ...); ``controller.params.KEY`` for a plug-in's parameters.

Every changed document goes through the same validation as a file the user wrote (``parse_experiment``),
so an unknown key or an out-of-range value is the same one-line error.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path

from firmware_sim.scenario import AXIS_FIELDS, DRIVE_FIELDS, EVENT_FIELDS, resolve_scenario
from hilservo.rig.experiment import (
    ARC_FIELDS,
    CONTROLLER_FIELDS,
    DOB_FIELDS,
    TRAJECTORY_FIELDS,
    Experiment,
    build_controller,
    builtin_experiment_path,
    parse_experiment,
)
from hilservo.shared.schema import ConfigError, load_toml

HEADS = ("scenario", "trajectory", "events", "controller")
CONTROLLER_ALIASES = {"wn": "wn_rad_s", "tau_s": "dob.tau_s", "k_per_j": "arc.k_per_j",
                      "gamma_per_j": "arc.gamma_per_j", "d_bounds_v": "arc.d_bounds_v", "gamma_j": "arc.gamma_j",
                      "j_bounds_ratio": "arc.j_bounds_ratio", "inertia_adaptation": "arc.inertia_adaptation"}
USAGE = ("scenario.axes.<x|y|both>.KEY, scenario.drive.KEY, trajectory.KEY, events.<i>.KEY, controller.KEY or "
         "controller.params.KEY")


def check_path(where: str, path: str) -> None:
    """The path's shape (its keys are checked when a value is applied)."""
    parts = path.split(".")
    ok = parts[0] in HEADS and all(parts) and (
        (parts[0] == "scenario" and ((len(parts) == 4 and parts[1] == "axes" and parts[2] in ("x", "y", "both"))
                                     or (len(parts) == 3 and parts[1] == "drive")))
        or (parts[0] == "trajectory" and len(parts) == 2)
        or (parts[0] == "events" and len(parts) == 3 and parts[1].isdigit())
        or (parts[0] == "controller" and 2 <= len(parts) <= 3 and (len(parts) == 2 or parts[1] in ("dob", "arc",
                                                                                                       "params"))))
    if not ok:
        raise ConfigError(f"{where}: {path!r}: unknown parameter path (use {USAGE})")


@functools.cache
def _documents(base) -> tuple[Path, dict, dict]:
    """The base's experiment file, its TOML and its machine's TOML (read once per process)."""
    path = Path(base.file) if base.file else builtin_experiment_path(base.set)
    data = load_toml(path)
    name = data.get("scenario")
    if not isinstance(name, str):
        raise ConfigError(f"{path}: scenario: missing")
    return path, data, load_toml(resolve_scenario(name, path.parent))


def base_controllers(base) -> tuple[str, ...]:
    _path, data, _ = _documents(base)
    return tuple(data.get("controllers", ("pd", "dob", "arc")))


def _targets(path: str, exp: dict, scen: dict) -> list[tuple[dict, str, object]]:
    """(table, key, schema default) that ``path`` sets; the tables are created when missing."""
    parts = path.split(".")
    head = parts[0]
    if head == "scenario":
        if parts[1] == "drive":
            return [(scen.setdefault("drive", {}), parts[2], _default(DRIVE_FIELDS, parts[2]))]
        axes = ("x", "y") if parts[2] == "both" else (parts[2],)
        return [(scen.setdefault("axes", {}).setdefault(a, {}), parts[3], _default(AXIS_FIELDS, parts[3]))
                for a in axes]
    if head == "trajectory":
        return [(exp.setdefault("trajectory", {}), parts[1], _default(TRAJECTORY_FIELDS, parts[1]))]
    if head == "events":
        events, i = exp.get("events", []), int(parts[1])
        if i >= len(events):
            raise ConfigError(f"{path}: the experiment has {len(events)} event(s) ([[events]], counted from 0)")
        return [(events[i], parts[2], _default(EVENT_FIELDS, parts[2]))]
    rest = ".".join(parts[1:])
    rest = CONTROLLER_ALIASES.get(rest, rest)
    keys = rest.split(".")
    table = exp.setdefault("controller", {})
    if len(keys) == 1:
        return [(table, keys[0], _default(CONTROLLER_FIELDS, keys[0]))]
    sub = {"dob": DOB_FIELDS, "arc": ARC_FIELDS}.get(keys[0], {})
    return [(table.setdefault(keys[0], {}), keys[1], _default(sub, keys[1]))]


def _default(schema: dict, key: str):
    field = schema.get(key)
    return None if field is None else field.default


def apply(param, value, exp: dict, scen: dict) -> None:
    """Set ``param``'s paths to ``value`` (a factor: times the base value) in the documents."""
    for path in param.paths:
        for table, key, default in _targets(path, exp, scen):
            if not param.factor:
                table[key] = value
                continue
            base = table.get(key, default)
            if isinstance(base, bool) or not isinstance(base, (int, float)):
                raise ConfigError(f"{path}: has no numeric base value to scale")
            table[key] = base * value


def experiment(base, values: dict, params, identify: bool = True) -> Experiment:
    """The base experiment with ``values`` (name -> value) applied, validated as a file would be."""
    path, exp_data, scen_data = _documents(base)
    exp_data, scen_data = copy.deepcopy(exp_data), copy.deepcopy(scen_data)
    for p in params:
        if p.name in values:
            apply(p, values[p.name], exp_data, scen_data)
    return parse_experiment(exp_data, path, scen_data)


def check_value(src: str, base, param, value, identify: bool, controllers=()) -> None:
    """Apply ``value`` alone on the base and validate it: ConfigError naming the parameter otherwise."""
    try:
        exp = experiment(base, {param.name: value}, (param,), identify)
        if any(p.startswith("controller.") for p in param.paths):
            for ctl in controllers or exp.controllers:
                build_controller(exp.controller_config(ctl, identify=identify), exp.trajectory())
        elif any(p.startswith("trajectory.") for p in param.paths):
            exp.trajectory()
    except ConfigError as exc:
        raise ConfigError(f"{src}: {param.name} = {value!r} (on {base.ident()}): {exc}") from None


def check_controller(src: str, base, controller: str) -> None:
    """The controller builds on the base experiment (a plug-in that does not load fails here, once)."""
    exp = experiment(base, {}, ())
    build_controller(exp.controller_config(controller), exp.trajectory())
