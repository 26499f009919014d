"""A user's machine as the table's physics: an FMI 2.0 or 3.0 co-simulation FMU (scenario ``[plant]``).

FMPy loads and steps the FMU; the drive keeps everything around the physics (the DAC, the encoder, the
travel limits, the watchdog, the state machine). Per mapped axis, between two switching times of the drive
(a command applied, a held command's expiry, an event), the FMU's ``input`` is held at
``input_per_volt * (f + d)``: f the amplifier output, the command u through the first-order lag of
``[axes.<axis>].amplifier_lag_s`` at its exact average over the step, d the scenario's external force in
volts. The axis's encoder reads ``position * position_to_m``.

``parse_plant`` checks the file, the FMI version, the co-simulation interface, this platform's binary, each
name (with the nearest ones when it is not there), causality and type before the drive starts: one line
each (``ConfigError``). At run time a failing ``doStep`` or a position that is not finite sets ``failed``
(the drive faults with reason PLANT_MODEL); the FMU is not stepped again.
"""

from __future__ import annotations

import atexit
import ctypes
import difflib
import math
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hilservo.shared.process_exit import skip_native_exit
from hilservo.shared.schema import ConfigError, Field, check_table

PLANT_FIELDS = {
    "fmu": Field(str, None, doc="FMI 2.0 or 3.0 co-simulation FMU, relative to the scenario file"),
    "substeps": Field(int, 1, 1, 1000, "doStep calls per period (a shorter step splits in proportion)"),
}
AXIS_MAP_FIELDS = {
    "input": Field(str, None, doc="the FMU input the axis's amplifier drives"),
    "input_per_volt": Field(float, 1.0, -1e12, 1e12, "FMU input units per volt of amplifier output"),
    "position": Field(str, None, doc="the FMU output read as the axis's (encoder's) position"),
    "position_to_m": Field(float, 1.0, -1e12, 1e12, "metres per FMU position unit"),
    "velocity": Field(str, "", doc="optional FMU output of the axis's speed (else: differences of position)"),
    "velocity_to_m_s": Field(float, 1.0, -1e12, 1e12, "m/s per FMU velocity unit"),
    "force_input": Field(str, "", doc="optional FMU input for the scenario's external forces (else they add to "
                                      "the amplifier output on 'input')"),
    "force_per_volt": Field(float, 1.0, -1e12, 1e12, "FMU force units per volt of external force"),
    "table_velocity": Field(str, "", doc="optional FMU output of the table side's speed (milling forces)"),
    "table_velocity_to_m_s": Field(float, 1.0, -1e12, 1e12, "m/s per FMU table velocity unit"),
    "inertia_parameter": Field(str, "", doc="optional tunable FMU parameter a load event sets (V/(m/s^2))"),
}
AXIS_KEYS_WITH_FMU = {"amplifier_lag_s", "encoder_resolution_m", "force_constant_n_per_v", "travel_min_m",
                      "travel_max_m"}
"""What ``[axes.*]`` may still say when ``[plant]`` names an FMU: the drive's parts, not the physics."""

REAL_TYPES = {"Real", "Float64", "Float32"}
PARAMETER_KINDS = {"Real": float, "Float64": float, "Float32": float, "Integer": int, "Int8": int, "Int16": int,
                   "Int32": int, "Int64": int, "UInt8": int, "UInt16": int, "UInt32": int, "UInt64": int,
                   "Enumeration": int, "Boolean": bool, "String": str}


@dataclass(frozen=True)
class AxisMap:
    name: str  # "x", "y", "z", ...
    input_vr: int
    input_per_volt: float
    position_vr: int
    position_to_m: float
    velocity_vr: int | None
    velocity_to_m_s: float
    amplifier_lag_s: float = 0.0
    force_vr: int | None = None
    force_per_volt: float = 1.0
    table_velocity_vr: int | None = None
    table_velocity_to_m_s: float = 1.0
    inertia_vr: int | None = None
    inertia: float = math.nan  # the inertia parameter's value at the start (its start, or [plant.parameters])


@dataclass(frozen=True)
class FmuPlantSpec:
    """A checked ``[plant]`` section: what ``FmuTable`` instantiates."""
    path: Path
    fmi_version: str  # "2.0" or "3.0"
    model_identifier: str
    guid: str
    substeps: int
    parameters: tuple[tuple[int, str, Any], ...]  # (value reference, FMI type, value)
    axes: tuple[AxisMap, ...]
    model_name: str = ""

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)


def _nearest(name: str, names: list[str]) -> str:
    near = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    return f" (nearest: {', '.join(near)})" if near else ""


def read_description(path: Path, where: str):
    """The FMU's model description, or a one-line ConfigError saying why it is not a usable FMU."""
    from fmpy import read_model_description, supported_platforms

    if not path.is_file():
        raise ConfigError(f"{where}.fmu = {str(path)!r}: no such file")
    version = _fmi_version(path, where)
    if version not in ("2.0", "3.0"):
        raise ConfigError(f"{where}.fmu: FMI {version} (hilservo takes FMI 2.0 or 3.0 co-simulation FMUs)")
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # FMPy's XML and schema errors, of many types
        raise ConfigError(f"{where}.fmu = {str(path)!r}: not a readable FMU: {_first_line(exc)}") from None
    if md.coSimulation is None:
        raise ConfigError(f"{where}.fmu: {md.modelName} is for model exchange only (it has no co-simulation "
                          "interface; export it for co-simulation)")
    platforms = supported_platforms(str(path))
    if "linux64" not in platforms:
        raise ConfigError(f"{where}.fmu: {md.modelName} has no binary for linux64 (it has: "
                          f"{', '.join(platforms) or 'none'})")
    if not md.coSimulation.canHandleVariableCommunicationStepSize:
        raise ConfigError(f"{where}.fmu: {md.modelName} cannot take variable communication steps (the drive "
                          "steps to each command's instant within a period)")
    return md


def _fmi_version(path: Path, where: str) -> str:
    """The ``fmiVersion`` of the FMU's model description (its root element), before FMPy reads the rest."""
    import xml.etree.ElementTree as ET

    try:
        with zipfile.ZipFile(path) as z, z.open("modelDescription.xml") as fh:
            for _, element in ET.iterparse(fh, events=("start",)):
                return str(element.get("fmiVersion", "?"))
    except zipfile.BadZipFile:
        raise ConfigError(f"{where}.fmu = {str(path)!r}: not an FMU (not a zip archive)") from None
    except KeyError:
        raise ConfigError(f"{where}.fmu = {str(path)!r}: not an FMU (no modelDescription.xml in it)") from None
    except ET.ParseError as exc:
        raise ConfigError(f"{where}.fmu = {str(path)!r}: its modelDescription.xml is not XML: {exc}") from None
    return "?"


def parse_plant(table: Any, source: str, base_dir: Path, axes_table: dict) -> FmuPlantSpec:
    """``[plant]``, checked against the FMU itself (module docstring). ``axes_table``: the scenario's
    ``[axes]`` (the amplifier lag per axis, where given)."""
    where = f"{source}: plant"
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table")
    top = check_table(where, {k: v for k, v in table.items() if k not in ("parameters", "axes")}, PLANT_FIELDS)
    path = (base_dir / top["fmu"]).resolve()
    md = read_description(path, where)
    variables = {v.name: v for v in md.modelVariables}
    names = sorted(variables)

    def variable(key: str, name: str, causalities: tuple[str, ...]):
        if name not in variables:
            raise ConfigError(f"{key} = {name!r}: {md.modelName} has no such variable{_nearest(name, names)}")
        v = variables[name]
        if v.causality not in causalities:
            raise ConfigError(f"{key} = {name!r}: is {v.causality!r}, need {' or '.join(causalities)}")
        return v

    params = []
    raw_params = table.get("parameters", {})
    if not isinstance(raw_params, dict):
        raise ConfigError(f"{where}.parameters: must be a table of FMU parameter names and values")
    for name, value in raw_params.items():
        key = f"{where}.parameters.{name!r}"
        v = variable(key, name, ("parameter", "input"))
        kind = PARAMETER_KINDS.get(v.type)
        ok = (kind is float and isinstance(value, (int, float)) and not isinstance(value, bool)
              and math.isfinite(value)) or (kind is int and isinstance(value, int) and not isinstance(value, bool)) \
            or (kind is not None and kind not in (float, int) and isinstance(value, kind))
        if not ok:
            raise ConfigError(f"{key} = {value!r}: {name} is of type {v.type}, need "
                              f"{'a finite number' if kind is float else (kind.__name__ if kind else v.type)}")
        if v.variability == "constant":
            raise ConfigError(f"{key}: {name} is a constant of the FMU; it cannot be set")
        params.append((v.valueReference, v.type, float(value) if kind is float else value))
    raw_axes = table.get("axes")
    if not isinstance(raw_axes, dict) or not raw_axes:
        raise ConfigError(f"{where}.axes: missing (need [plant.axes.x] and [plant.axes.y])")
    if not {"x", "y"} <= set(raw_axes):
        raise ConfigError(f"{where}.axes: need x and y (then any more: z, ...); found {', '.join(raw_axes)}")
    axes = []
    for name in ["x", "y"] + [a for a in raw_axes if a not in ("x", "y")]:
        a = check_table(f"{where}.axes.{name}", raw_axes[name], AXIS_MAP_FIELDS)
        key = f"{where}.axes.{name}"
        vin = variable(f"{key}.input", a["input"], ("input",))
        vpos = variable(f"{key}.position", a["position"], ("output", "local"))
        optional = {k: variable(f"{key}.{k}", a[k], causes) if a[k] else None for k, causes in
                    (("velocity", ("output", "local")), ("force_input", ("input",)),
                     ("table_velocity", ("output", "local")), ("inertia_parameter", ("parameter",)))}
        for k, v in (("input", vin), ("position", vpos), *optional.items()):
            if v is not None and v.type not in REAL_TYPES:
                raise ConfigError(f"{key}.{k} = {v.name!r}: is of type {v.type}, need a real (Real, Float64)")
        vj = optional["inertia_parameter"]
        if vj is not None and vj.variability != "tunable":
            raise ConfigError(f"{key}.inertia_parameter = {vj.name!r}: is {vj.variability!r}, need a tunable "
                              "parameter (a load changes it during the run)")
        inertia = math.nan
        if vj is not None:
            given = {vr: value for vr, _, value in params}
            inertia = float(given.get(vj.valueReference, vj.start if vj.start is not None else math.nan))
        if a["input_per_volt"] == 0 or a["position_to_m"] == 0:
            raise ConfigError(f"{key}: input_per_volt and position_to_m must not be 0")
        lag = 0.0
        if isinstance(axes_table.get(name), dict):
            lag = float(axes_table[name].get("amplifier_lag_s", 0.0))
        vr = {k: None if v is None else v.valueReference for k, v in optional.items()}
        axes.append(AxisMap(name, vin.valueReference, a["input_per_volt"], vpos.valueReference, a["position_to_m"],
                            vr["velocity"], a["velocity_to_m_s"], lag, vr["force_input"], a["force_per_volt"],
                            vr["table_velocity"], a["table_velocity_to_m_s"], vr["inertia_parameter"], inertia))
    return FmuPlantSpec(path, md.fmiVersion, md.coSimulation.modelIdentifier, md.guid, top["substeps"],
                        tuple(params), tuple(axes), md.modelName)


_unzipped: dict[Path, str] = {}


def _unzip(path: Path) -> str:
    """One extracted copy per FMU and process, removed at exit."""
    if path not in _unzipped:
        from fmpy import extract

        _unzipped[path] = str(extract(str(path)))
        atexit.register(shutil.rmtree, _unzipped[path], True)
    return _unzipped[path]


class PlantFailure(Exception):
    """The FMU failed (a doStep's status, a value that is not finite)."""


class FmuAxis:
    """One mapped axis, as the drive reads it: ``x`` (encoder side) and ``v``; ``table_v``, the table side's
    speed where the FMU gives it (else ``v``); the amplifier output ``f``; ``inertia``, where mapped, set by
    a load event."""

    __slots__ = ("_inertia", "_set_inertia", "_table_v", "f", "m", "v", "x")

    def __init__(self, m: AxisMap, set_inertia):
        self.m, self._set_inertia, self._inertia = m, set_inertia, m.inertia
        self.x = self.v = self.f = self._table_v = 0.0

    @property
    def table_v(self) -> float:
        return self.v if self.m.table_velocity_vr is None else self._table_v

    @property
    def inertia(self) -> float:
        return self._inertia

    @inertia.setter
    def inertia(self, value: float) -> None:
        if self.m.inertia_vr is None:
            raise ValueError(f"axis {self.m.name}: a load needs [plant.axes.{self.m.name}].inertia_parameter")
        self._set_inertia(self.m.inertia_vr, value)
        self._inertia = value


class FmuTable:
    """The FMU instance and its mapped axes: ``advance(dt, inputs, forces)`` steps all of them at once."""

    def __init__(self, spec: FmuPlantSpec, period_s: float, instance_name: str = "hilservo"):
        self.spec, self.period = spec, period_s
        self.axes = [FmuAxis(m, self._set_real) for m in spec.axes]
        self.failed = ""  # why the FMU stopped (then it is not stepped again)
        self.t = 0.0
        n = len(spec.axes)
        forced = [m.force_vr for m in spec.axes if m.force_vr is not None]
        self._in_vr = (ctypes.c_uint * (n + len(forced)))(*[m.input_vr for m in spec.axes], *forced)
        self._in = (ctypes.c_double * (n + len(forced)))()
        self._n_in = n + len(forced)
        self._held = [math.nan] * self._n_in  # the inputs the FMU holds (NaN: none set yet)
        self._force_slot = [n + forced.index(m.force_vr) if m.force_vr is not None else -1 for m in spec.axes]
        out = ([m.position_vr for m in spec.axes] + [m.velocity_vr for m in spec.axes if m.velocity_vr is not None]
               + [m.table_velocity_vr for m in spec.axes if m.table_velocity_vr is not None])
        self._out_vr = (ctypes.c_uint * len(out))(*out)
        self._out = (ctypes.c_double * len(out))()
        self._n_out = len(out)
        self._lags = [m.amplifier_lag_s for m in spec.axes]
        self._x_before = [0.0] * n
        unzipped = _unzip(spec.path)
        skip_native_exit(f"FMU {spec.path.name}")
        try:
            if spec.fmi_version == "2.0":
                from fmpy.fmi2 import FMU2Slave

                self.fmu: Any = FMU2Slave(guid=spec.guid, unzipDirectory=unzipped,
                                          modelIdentifier=spec.model_identifier, instanceName=instance_name)
                self.fmu.instantiate()
                self._set_parameters()
                self.fmu.setupExperiment(startTime=0.0)
                self.fmu.enterInitializationMode()
                self.fmu.exitInitializationMode()
                self._set, self._get = self.fmu.fmi2SetReal, self.fmu.fmi2GetReal
            else:
                from fmpy.fmi3 import FMU3Slave

                self.fmu = FMU3Slave(guid=spec.guid, unzipDirectory=unzipped,
                                     modelIdentifier=spec.model_identifier, instanceName=instance_name)
                self.fmu.instantiate()
                self._set_parameters()
                self.fmu.enterInitializationMode(startTime=0.0)
                self.fmu.exitInitializationMode()
                self._set, self._get = self._set3, self._get3
                self._flags = [ctypes.c_bool() for _ in range(3)]
                self._last_t = ctypes.c_double()
        except Exception as exc:
            raise ConfigError(f"{spec.path}: the FMU would not start: {_first_line(exc)}") from None
        self._read(0.0)
        if self.failed:
            raise ConfigError(f"{spec.path}: {self.failed}")

    def _set_parameters(self) -> None:
        for vr, kind, value in self.spec.parameters:
            if kind in REAL_TYPES:
                self._set_real(vr, value)
            elif kind == "Boolean":
                self.fmu.setBoolean([vr], [value])
            elif kind == "String":
                self.fmu.setString([vr], [value])
            elif self.spec.fmi_version == "2.0":
                self.fmu.setInteger([vr], [value])
            else:
                getattr(self.fmu, f"set{'Int32' if kind in ('Integer', 'Enumeration') else kind}")([vr], [value])

    def _set_real(self, vr: int, value: float) -> None:
        """A real parameter set during the run (a load's inertia), before the next doStep."""
        (self.fmu.setReal if self.spec.fmi_version == "2.0" else self.fmu.setFloat64)([vr], [value])

    def _set3(self, component, vrs, n, values) -> None:
        self.fmu.fmi3SetFloat64(component, vrs, n, values, n)

    def _get3(self, component, vrs, n, values) -> None:
        self.fmu.fmi3GetFloat64(component, vrs, n, values, n)

    def advance(self, dt: float, inputs: list[float], forces: list[float]) -> None:
        """Step the FMU by ``dt`` with the amplifier inputs ``inputs`` (V) held and the external forces
        ``forces`` (V) added to the amplifier outputs, in ``substeps`` per period."""
        if self.failed or dt <= 0.0:
            return
        steps = max(1, math.ceil(self.spec.substeps * dt / self.period - 1e-9))
        h = dt / steps
        for i, a in enumerate(self.axes):
            self._x_before[i] = a.x
        for _ in range(steps):
            for i, a in enumerate(self.axes):
                u, lag = inputs[i], self._lags[i]
                if lag > 0.0:
                    decay = math.exp(-h / lag)
                    mean = u + (a.f - u) * lag / h * (1.0 - decay)
                    a.f = u + (a.f - u) * decay
                else:
                    mean = a.f = u
                slot = self._force_slot[i]
                if slot < 0:
                    self._in[i] = a.m.input_per_volt * (mean + forces[i])
                else:
                    self._in[i] = a.m.input_per_volt * mean
                    self._in[slot] = a.m.force_per_volt * forces[i]
            try:
                if self._in[:] != self._held:  # an FMU holds its inputs: set them only when they change (one
                    self._set(self.fmu.component, self._in_vr, self._n_in, self._in)  # call costs as a step)
                    self._held[:] = self._in[:]
                if self.spec.fmi_version == "2.0":
                    self.fmu.fmi2DoStep(self.fmu.component, self.t, h, 1)
                else:
                    f = self._flags
                    self.fmu.fmi3DoStep(self.fmu.component, self.t, h, True, ctypes.byref(f[0]),
                                        ctypes.byref(f[1]), ctypes.byref(f[2]), ctypes.byref(self._last_t))
                    if f[1].value:
                        raise PlantFailure("the FMU asked to terminate the simulation")
            except Exception as exc:
                self.failed = f"doStep at t = {self.t:.6f} s failed: {_first_line(exc)}"
                return
            self.t += h
        self._read(dt)

    def _read(self, dt: float) -> None:
        try:
            self._get(self.fmu.component, self._out_vr, self._n_out, self._out)
        except Exception as exc:
            self.failed = f"reading the outputs at t = {self.t:.6f} s failed: {_first_line(exc)}"
            return
        k = len(self.axes)
        for i, a in enumerate(self.axes):
            value = self._out[i]
            if not math.isfinite(value):
                self.failed = f"output {a.m.name} position is {value} at t = {self.t:.6f} s"
                return
            a.x = value * a.m.position_to_m
        for i, a in enumerate(self.axes):
            if a.m.velocity_vr is not None:
                a.v = self._out[k] * a.m.velocity_to_m_s
                k += 1
            elif dt > 0.0:
                a.v = (a.x - self._x_before[i]) / dt
        for a in self.axes:
            if a.m.table_velocity_vr is not None:
                a._table_v = self._out[k] * a.m.table_velocity_to_m_s
                k += 1

    def close(self) -> None:
        """Terminate and free the instance; the FMU's library stays loaded until the process ends.

        FMPy's ``freeInstance`` also unloads the library, and unloading a PythonFMU (crane-fmu's oscillator,
        our own export) inside a Python process corrupts its heap now and then: glibc aborts the process at
        exit ("corrupted double-linked list", PythonFMU issue 228), after the run's files are written."""
        free = self.fmu.fmi2FreeInstance if self.spec.fmi_version == "2.0" else self.fmu.fmi3FreeInstance
        try:
            self.fmu.terminate()
            free(self.fmu.component)
        except Exception:  # a failed FMU may refuse even this; the process is ending its use of it
            pass


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
