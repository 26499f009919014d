"""Sweep specifications (``hilservo-sweep/1``): the base experiment, the controllers, a grid and/or a sample.

::

    schema = "hilservo-sweep/1"
    set = 2                      # or sets = [1, 2, 3] / sets = "all", or file = "my_experiment.toml"
    controller = "pd"            # or controllers = ["arc", "dob"]; default: each set's own controllers
    identify = true              # the controllers' J_id, B_id, f_M are the swept machine's (Section V-A)

    [grid]                       # the cross product of the lists
    "controller.wn" = [100, 200, 300]
    "scenario.axes.both.resonance_hz" = { values = [0.8, 1.0, 1.2], factor = true }

    [sample]                     # n draws of every parameter, with a seed
    n = 200
    seed = 1
    [sample.params]
    "trajectory.feed_m_per_min" = { range = [5.0, 9.0] }
    "scenario.axes.both.inertia_v_per_m_s2" = { factor = [0.7, 1.3], log = true }
    friction = { factor = [0.7, 1.3], paths = ["scenario.axes.both.coulomb_friction_v",
                                                "scenario.axes.both.stiction_v"] }

A parameter's name is its dotted path (``hilservo.sweep.dotted``) or, with ``paths``, a column name for
several paths set together. ``factor`` values multiply the base experiment's own value (on ``both``, each
axis's own); the column then holds the factor. Every point of the grid runs with every draw of the sample.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilservo.analysis.provenance import model_fingerprint
from hilservo.shared.schema import ConfigError, Field, check_table, load_toml
from hilservo.sweep import dotted

SCHEMA = "hilservo-sweep/1"
TOP_FIELDS = {
    "schema": Field((SCHEMA,), None),
    "name": Field(str, ""),
    "description": Field(str, ""),
    "set": Field(int, 0, 1, 8),
    "file": Field(str, ""),
    "identify": Field(bool, True, doc="J_id, B_id and f_M follow the swept machine"),
}
SAMPLE_FIELDS = {"n": Field(int, None, 1, 1_000_000), "seed": Field(int, 0, 0, 2**63 - 1)}
ALL_SETS = tuple(range(1, 9))


@dataclass(frozen=True)
class Param:
    """One swept parameter: its column ``name``, the ``paths`` it sets, and whether values are factors."""

    name: str
    paths: tuple[str, ...]
    factor: bool = False


@dataclass(frozen=True)
class Base:
    """The experiment a run starts from: a built-in set, or a file (identified by its content)."""

    set: int = 0
    file: str = ""
    file_sha256: str = ""

    def ident(self) -> str:
        return f"set {self.set}" if self.set else f"{self.file} sha256:{self.file_sha256[:16]}"


@dataclass(frozen=True)
class Point:
    run: int
    key: str
    sample: int | None
    values: tuple  # (name, value) per Param, in the spec's order
    base: Base
    controller: str


@dataclass(frozen=True)
class Plan:
    name: str
    source: str
    params: tuple[Param, ...]
    identify: bool
    sampled: bool
    multi_set: bool
    grid_names: tuple[str, ...]
    points: tuple[Point, ...]

    def columns(self) -> list[str]:
        return (["run", "key"] + (["sample"] if self.sampled else []) + [p.name for p in self.params]
                + (["set"] if self.multi_set else []) + ["controller"] + RESULT_COLUMNS)


RESULT_COLUMNS = ["stable", "verdict", "x_e_max_um", "y_e_max_um", "x_l2_e_um", "y_l2_e_um", "x_l2_u_v",
                  "y_l2_u_v", "x_c_u", "y_c_u", "seconds"]


def run_key(base: Base, controller: str, values: tuple, identify: bool) -> str:
    """The run's identity: its base, controller, parameter values and the model's code (its fingerprint:
    a change to any file that decides a run's results makes every key new)."""
    text = json.dumps({"base": base.ident(), "controller": controller, "values": [list(v) for v in values],
                       "identify": identify, "model": model_fingerprint()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _param(where: str, name: str, raw: dict, factor: bool) -> Param:
    targets = raw.get("paths", [name])
    if not isinstance(targets, list) or not targets or not all(isinstance(t, str) for t in targets):
        raise ConfigError(f"{where}.paths = {targets!r}: must be a list of dotted paths")
    for t in targets:
        dotted.check_path(f"{where}", t)
    return Param(name, tuple(targets), factor)


def _grid(src: str, table) -> list[tuple[Param, list]]:
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: grid: must be a table of parameter = [values]")
    out = []
    for name, raw in table.items():
        where = f"{src}: grid.{name!r}" if "." in name else f"{src}: grid.{name}"
        if isinstance(raw, list):
            raw = {"values": raw}
        if not isinstance(raw, dict) or set(raw) - {"values", "factor", "paths"} or "values" not in raw:
            raise ConfigError(f"{where}: must be a list of values, or a table with values (and factor, paths)")
        values = raw["values"]
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}.values: must be a non-empty list")
        if len(set(map(repr, values))) != len(values):
            raise ConfigError(f"{where}.values: repeats a value")
        factor = raw.get("factor", False)
        if not isinstance(factor, bool):
            raise ConfigError(f"{where}.factor = {factor!r}: must be true or false")
        p = _param(where, name, raw, factor)
        if p.factor and not all(_number(v) and v > 0 for v in values):
            raise ConfigError(f"{where}.values: factors must be positive numbers")
        out.append((p, values))
    return out


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _sample(src: str, table) -> tuple[int, list[tuple[Param, np.ndarray]]]:
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: sample: must be a table")
    head = check_table(f"{src}: sample", {k: v for k, v in table.items() if k != "params"}, SAMPLE_FIELDS)
    raw_params = table.get("params")
    if not isinstance(raw_params, dict) or not raw_params:
        raise ConfigError(f"{src}: sample.params: missing (a table of parameter = {{ range = [lo, hi] }})")
    rng = np.random.default_rng(head["seed"])
    # one row of uniforms per draw, in C order: draw i depends only on the seed, i and the parameter count,
    # so a larger n keeps the first draws (and a rerun with more draws resumes the runs already done)
    uniform = rng.random((head["n"], len(raw_params)))
    out = []
    for j, (name, raw) in enumerate(raw_params.items()):
        where = f"{src}: sample.params.{name!r}" if "." in name else f"{src}: sample.params.{name}"
        if not isinstance(raw, dict) or set(raw) - {"range", "factor", "log", "paths"} or \
                ("range" in raw) == ("factor" in raw):
            raise ConfigError(f"{where}: must be a table with one of range = [lo, hi] or factor = [lo, hi] "
                              "(and log, paths)")
        bounds = raw.get("range", raw.get("factor"))
        log = raw.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"{where}.log = {log!r}: must be true or false")
        if not isinstance(bounds, list) or len(bounds) != 2 or not all(map(_number, bounds)) or \
                not bounds[0] < bounds[1] or (log and bounds[0] <= 0) or ("factor" in raw and bounds[0] <= 0):
            raise ConfigError(f"{where} = {bounds!r}: must be [lo, hi] with lo < hi"
                              + (" and lo > 0" if log or "factor" in raw else ""))
        lo, hi = float(bounds[0]), float(bounds[1])
        u = uniform[:, j]
        draws = np.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))) if log else lo + u * (hi - lo)
        out.append((_param(where, name, raw, "factor" in raw), draws))
    return head["n"], out


def _bases(src: str, data: dict, top: dict, spec_dir: Path) -> list[Base]:
    sets = data.get("sets")
    chosen = [k for k in ("set", "sets", "file") if k in data]
    if len(chosen) != 1:
        raise ConfigError(f"{src}: name the base experiment with exactly one of set = N, sets = [...] or file = "
                          "\"exp.toml\"")
    if top["file"]:
        path = (spec_dir / top["file"]).resolve()
        if not path.exists():
            raise ConfigError(f"{src}: file = {top['file']!r}: no such file")
        return [Base(file=str(path), file_sha256=hashlib.sha256(path.read_bytes()).hexdigest())]
    if top["set"]:
        return [Base(set=top["set"])]
    if sets == "all":
        return [Base(set=n) for n in ALL_SETS]
    if not isinstance(sets, list) or not sets or any(n not in ALL_SETS for n in sets) or len(set(sets)) != len(sets):
        raise ConfigError(f"{src}: sets = {sets!r}: must be \"all\" or a list of distinct sets 1-8")
    return [Base(set=n) for n in sets]


def load_spec(path: Path | str) -> Plan:
    path = Path(path)
    return parse_spec(load_toml(path), str(path), path.parent)


def parse_spec(data: dict, src: str = "<sweep>", spec_dir: Path = Path(".")) -> Plan:
    """The spec validated and expanded into its runs; every value is checked on the base experiment
    before anything runs (one line naming the parameter and the value)."""
    top = check_table(src, {k: v for k, v in data.items() if k not in ("grid", "sample", "sets", "controller",
                                                                        "controllers")}, TOP_FIELDS, top=True)
    bases = _bases(src, data, top, spec_dir)
    controllers = _controllers(src, data)
    from hilservo.controllers.plugins import PluginError

    for base in bases:
        for ctl in controllers:
            try:
                dotted.check_controller(src, base, ctl)
            except PluginError as exc:
                raise ConfigError(f"{src}: controller {ctl!r}: {exc}") from None
    grid = _grid(src, data.get("grid", {}))
    n, sample = _sample(src, data["sample"]) if "sample" in data else (0, [])
    if not grid and not sample:
        raise ConfigError(f"{src}: neither a [grid] nor a [sample]: nothing to sweep")
    params = tuple(p for p, _ in grid) + tuple(p for p, _ in sample)
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise ConfigError(f"{src}: parameter {next(x for x in names if names.count(x) > 1)!r} is both in the grid "
                          "and in the sample")
    for base in bases:
        for p, values in grid:
            for v in values:
                dotted.check_value(src, base, p, v, top["identify"], controllers)
        for p, drawn in sample:
            for v in (float(drawn.min()), float(drawn.max())):
                dotted.check_value(src, base, p, v, top["identify"], controllers)
    points: list[Point] = []
    draws: list[int | None] = list(range(n)) if sample else [None]
    for i in draws:
        sampled = tuple((p.name, float(d[i])) for p, d in sample) if i is not None else ()
        for combo in itertools.product(*(values for _, values in grid)):
            chosen = tuple((p.name, v) for (p, _), v in zip(grid, combo)) + sampled
            for base in bases:
                for ctl in controllers or dotted.base_controllers(base):
                    points.append(Point(len(points), run_key(base, ctl, chosen, top["identify"]), i, chosen, base,
                                        ctl))
    return Plan(top["name"] or Path(src).stem, src, params, top["identify"], bool(sample), len(bases) > 1,
                tuple(p.name for p, _ in grid), tuple(points))


def _controllers(src: str, data: dict) -> list[str]:
    if "controller" in data and "controllers" in data:
        raise ConfigError(f"{src}: give controller or controllers, not both")
    if "controller" in data:
        names = [data["controller"]]
    else:
        names = data.get("controllers", [])
    if not isinstance(names, list) or not all(isinstance(c, str) and c for c in names) or len(set(names)) != len(names):
        raise ConfigError(f"{src}: controllers = {names!r}: must be a list of distinct controller names")
    return names
