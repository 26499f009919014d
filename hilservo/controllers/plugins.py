"""Controller plug-ins: a user's own control law on the rig, found as python-can finds its interfaces.

``--controller`` names the law in one of three ways:

- a name registered under the entry-point group ``hilservo.controllers`` (the built-in ``pd``, ``dob`` and
  ``arc`` are registered there the same way, in pyproject.toml);
- ``package.module:NAME``, imported;
- ``path/to/file.py:NAME``, loaded from the file.

``NAME`` is a class or a factory. It is called once per axis as ``NAME(ctx)`` with a ``LawContext`` and
returns a law with ``reset()`` and ``step(k, y, v) -> volts`` (cycle k, measured position in m, velocity
estimate in m/s), and optionally ``name``, ``d_hat`` and ``j_hat`` (logged when present). The law never
sees the bus: it runs unchanged in direct, lockstep, paced and real-time modes and against real drives.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.metadata
import importlib.util
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hilservo.controllers.base import AxisNominal, cosine_stop
from hilservo.controllers.window import Window

ENTRY_POINT_GROUP = "hilservo.controllers"


class PluginError(Exception):
    """A controller plug-in cannot be found, loaded or used; the message is one line naming it."""


@dataclass(frozen=True)
class LawContext:
    """What a law is built from, for one axis. A user's law gets the desired motion as arrays of its
    own (a controlled stop rewrites them), and holds the whole path so; the built-in laws read the
    trajectory's own by slices (``hilservo.controllers.window``), and a run of any length holds a chunk."""

    axis: str  # "x" or "y"
    nominal: AxisNominal  # J_n, B_n of eq. (8): ``jn`` in V/(m/s^2), ``bn`` in V/(m/s)
    period_s: float
    desired_pos: np.ndarray  # m, one sample per cycle, relative to the start
    desired_vel: np.ndarray  # m/s
    desired_acc: np.ndarray  # m/s^2
    friction_v: float  # f_M of eq. (29), or 0 without friction compensation
    params: dict = field(default_factory=dict)  # --param KEY=VALUE and [controller.params]


class Derivative:
    """The derivative of ``values`` (sampled every ``period_s``) as ``np.gradient`` gives it, computed only
    when asked for as an array: the built-in laws never read it."""

    def __init__(self, values, period_s: float):
        self.values, self.period_s = values, period_s

    def __len__(self) -> int:
        return len(self.values)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return np.gradient(np.asarray(self.values, dtype=float), self.period_s).astype(dtype or float)


def with_own_arrays(ctx: LawContext) -> LawContext:
    """``ctx`` with copies of the desired motion, as a user's law gets it."""
    return dataclasses.replace(ctx, desired_pos=np.array(ctx.desired_pos, dtype=float),
                               desired_vel=np.array(ctx.desired_vel, dtype=float),
                               desired_acc=np.array(ctx.desired_acc, dtype=float))


def parse_param(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> (key, value) with numbers as numbers and true/false as booleans."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise PluginError(f"--param {text!r}: must be KEY=VALUE")
    value = value.strip()
    if value.lower() in ("true", "false"):
        return key.strip(), value.lower() == "true"
    for kind in (int, float):
        try:
            return key.strip(), kind(value)
        except ValueError:
            pass
    return key.strip(), value


@functools.cache
def _entry_points() -> dict:
    """Read once per process: the scan of installed metadata costs milliseconds, a sweep builds laws
    thousands of times."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def registered() -> list[str]:
    """The names registered under ``hilservo.controllers`` (installed packages' plug-ins included)."""
    return sorted(set(_entry_points()) | set(BUILTIN))


def resolve(spec: str) -> Callable:
    """The factory that ``spec`` names (see the module's docstring); PluginError in one line otherwise."""
    target, sep, name = spec.rpartition(":")
    if not sep:
        ep = _entry_points().get(spec)
        if ep is not None:
            try:
                factory = ep.load()
            except Exception as exc:  # a broken installed plug-in: say which
                raise PluginError(f"controller {spec!r}: entry point {ep.value} does not load: "
                                  f"{type(exc).__name__}: {exc}") from None
        elif spec in BUILTIN:  # running from a source tree that was never installed
            factory = BUILTIN[spec]
        else:
            raise PluginError(f"controller {spec!r}: no such controller (registered: {', '.join(registered())}; "
                              "or give module:NAME or path/to/file.py:NAME)")
    else:
        module = _load_module(spec, target)
        factory = getattr(module, name, None)
        if factory is None:
            raise PluginError(f"controller {spec!r}: {target} has no {name!r}")
    if not callable(factory):
        raise PluginError(f"controller {spec!r}: {name or spec} is not callable (a class or a factory)")
    return factory


def _load_module(spec: str, target: str):
    try:
        if target.endswith(".py") or "/" in target:
            path = Path(target).expanduser()
            if not path.is_file():
                raise PluginError(f"controller {spec!r}: no such file {target}")
            mod_name = f"hilservo_plugin_{abs(hash(str(path.resolve())))}"
            loader_spec = importlib.util.spec_from_file_location(mod_name, path)
            if loader_spec is None or loader_spec.loader is None:
                raise PluginError(f"controller {spec!r}: {target} cannot be loaded as a Python module")
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[mod_name] = module
            loader_spec.loader.exec_module(module)
            return module
        return importlib.import_module(target)
    except PluginError:
        raise
    except Exception as exc:
        raise PluginError(f"controller {spec!r}: {target} does not import: {type(exc).__name__}: "
                          f"{str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")) from None


class PluginAxis:
    """A user's law as the cycle loop sees every axis law: ``r`` (its reference: the desired position),
    ``friction_ff``, ``d_hat`` and ``j_hat`` (NaN where the law has none), ``zpetc`` (None: a plug-in
    has its own feedforward, if any) and ``ctx`` (a controlled stop rewrites its desired arrays)."""

    zpetc = None

    def __init__(self, law, ctx: LawContext, spec: str):
        if not callable(getattr(law, "step", None)) or not callable(getattr(law, "reset", None)):
            missing = "step" if not callable(getattr(law, "step", None)) else "reset"
            raise PluginError(f"controller {spec!r}: the law it returned has no {missing}() "
                              "(needs reset() and step(k, y, v) -> volts)")
        self.law, self.ctx = law, ctx
        self.name = f"{law.name} ({spec})" if getattr(law, "name", None) else spec  # for logs and reasons
        self.r = ctx.desired_pos  # logged as the reference; the same array the law reads
        self.friction_ff = Window(lambda a, b: [0.0] * (b - a), len(ctx.desired_pos))
        self._step = law.step

    @property
    def d_hat(self) -> float:
        return float(getattr(self.law, "d_hat", math.nan))

    @property
    def j_hat(self) -> float:
        return float(getattr(self.law, "j_hat", math.nan))

    def reset(self) -> None:
        self.law.reset()

    def step(self, k: int, y: float, v: float) -> float:
        return float(self._step(k, y, v))

    def plan_stop(self, k: int, end: int, stop_s: float, desired: list) -> None:
        """The same stop, written into the desired position, velocity and acceleration the law reads."""
        ctx = self.ctx
        p0, v0 = desired[k], float(ctx.desired_vel[k])
        for j in range(k, min(len(desired), end + 1)):  # the run ends at ``end``
            pos, ctx.desired_vel[j], ctx.desired_acc[j] = cosine_stop(p0, v0, (j - k) * ctx.period_s, stop_s)
            desired[j] = ctx.desired_pos[j] = pos


def build(spec: str, ctx: LawContext):
    """One axis's law from ``spec``: a built-in comes back as it is, a user's law wrapped in PluginAxis."""
    factory = resolve(spec)
    if not getattr(factory, "builtin", False):
        ctx = with_own_arrays(ctx)
    try:
        law = factory(ctx)
    except PluginError:
        raise
    except Exception as exc:
        raise PluginError(f"controller {spec!r}: building the {ctx.axis} law failed: {type(exc).__name__}: "
                          f"{exc}") from None
    return law if getattr(factory, "builtin", False) else PluginAxis(law, ctx, spec)


# -- the built-in laws, as factories of a LawContext (registered as entry points in pyproject.toml) ------

def _builtin(fn):
    fn.builtin = True
    return fn


@_builtin
def pd(ctx: LawContext):
    """PD + ZPETC (+ eq. 29's friction feedforward): params ``wn`` (rad/s), ``discretisation``."""
    from hilservo.controllers.pd import PdZpetcAxis

    p = ctx.params
    return PdZpetcAxis(ctx.nominal, ctx.desired_pos, ctx.desired_vel, ctx.period_s,
                       p.get("wn", 200.0), p.get("discretisation", "backward"), ctx.friction_v)


@_builtin
def dob(ctx: LawContext):
    """DOB of Figs. 1-2 on top of PD: params as pd, plus ``tau_s``."""
    from hilservo.controllers.dob import PAPER_TAU_S, DobAxis

    p = ctx.params
    return DobAxis(ctx.nominal, ctx.desired_pos, ctx.desired_vel, ctx.period_s,
                   p.get("wn", 200.0), p.get("discretisation", "backward"), ctx.friction_v,
                   tau=p.get("tau_s", PAPER_TAU_S))


@_builtin
def arc(ctx: LawContext):
    """Simple or general ARC (eqs. 9-14, 23-28): params as pd, plus ``k``, ``gamma`` (or ``k_per_j``,
    ``gamma_per_j`` times ``gain_reference_j``), ``d_bounds_v``, ``k1``, ``p1``, ``j_bounds``, ``gamma_j``,
    ``robust``, ``k_s``, ``eps``."""
    from hilservo.controllers.arc import GeneralArcAxis

    p = ctx.params
    jref = p.get("gain_reference_j", ctx.nominal.jn)
    return GeneralArcAxis(ctx.nominal, ctx.desired_pos, ctx.desired_vel,
                          ctx.period_s, p.get("wn", 200.0), p.get("discretisation", "backward"), ctx.friction_v,
                          k=p.get("k", p.get("k_per_j", 350.0) * jref),
                          gamma=p.get("gamma", p.get("gamma_per_j", 5000.0) * jref),
                          d_bounds=tuple(p.get("d_bounds_v", (-2.0, 2.0))), k1=p.get("k1", 0.0),
                          p1=p.get("p1", 0.0), j_bounds=p.get("j_bounds"), gamma_j=p.get("gamma_j", 0.0),
                          gain_reference_j=jref, robust=p.get("robust", "fixed"), k_s=p.get("k_s", 0.0),
                          eps=p.get("eps", 1.0))


@_builtin
def csp(ctx: LawContext):
    """The drive's own loop in cyclic synchronous position: the path's next point each cycle (CiA 402)."""
    from hilservo.controllers.drive_loop import DrivePositionAxis

    return DrivePositionAxis(ctx.desired_pos, ctx.desired_vel, ctx.period_s)


BUILTIN = {"pd": pd, "dob": dob, "arc": arc, "csp": csp}
