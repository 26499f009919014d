"""Validation of TOML configuration against a declared schema: types, units in names, ranges, no unknown keys.

Every error is one line that names the file, the key, the value and what is allowed, raised as
``ConfigError``; the command-line front ends print it without a traceback.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class ConfigError(Exception):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class Field:
    kind: type | tuple | str  # float, int, str, bool, a tuple of allowed strings, or "pair" ([x, y] floats)
    default: Any = None  # None means required
    lo: float | None = None
    hi: float | None = None
    doc: str = ""

    def check(self, where: str, value: Any) -> Any:
        if self.kind == "pair":  # [x, y]: two numbers, each in range
            if not isinstance(value, list) or len(value) != 2:
                raise ConfigError(f"{where} = {value!r}: must be a pair [x, y] of numbers{self._range()}")
            scalar = Field(float, None, self.lo, self.hi)
            return tuple(scalar.check(f"{where}[{i}]", v) for i, v in enumerate(value))
        if isinstance(self.kind, tuple):
            if value not in self.kind:
                raise ConfigError(f"{where} = {value!r}: must be one of {', '.join(map(repr, self.kind))}")
            return value
        if self.kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where} = {value!r}: must be a number{self._range()}")
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{where} = {value!r}: must be finite{self._range()}")
        elif self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where} = {value!r}: must be an integer{self._range()}")
        elif not isinstance(self.kind, type):
            raise TypeError(f"{where}: the schema's kind {self.kind!r} is not a type")
        elif not isinstance(value, self.kind):
            raise ConfigError(f"{where} = {value!r}: must be a {self.kind.__name__}")
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise ConfigError(f"{where} = {value!r}: out of range{self._range()}")
        return value

    def _range(self) -> str:
        if self.lo is None and self.hi is None:
            return ""
        return f" in [{'-inf' if self.lo is None else self.lo:g}, {'inf' if self.hi is None else self.hi:g}]"


def check_table(where: str, table: Any, schema: dict[str, Field], top: bool = False) -> dict[str, Any]:
    """Validate one TOML table against ``schema``, filling defaults. ``where`` names the table (``file:
    trajectory``), or with ``top`` the file itself, whose keys then read ``file: key``."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table")
    name = (lambda key: f"{where}: {key}") if top else (lambda key: f"{where}.{key}")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise ConfigError(f"{name(unknown[0])}: unknown key (allowed: {', '.join(sorted(schema))})")
    out = {}
    for key, field in schema.items():
        if key in table:
            out[key] = field.check(name(key), table[key])
        elif field.default is None:
            raise ConfigError(f"{name(key)}: missing (required)")
        else:
            out[key] = field.default
    return out


def load_toml(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
