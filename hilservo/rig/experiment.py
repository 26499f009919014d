"""Building a run: the machine scenario, the trajectory and the controller, from one place."""

from __future__ import annotations

import importlib.resources
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from firmware_sim.scenario import Scenario, experiment_scenario
from hilservo.controllers import XYController, plugins
from hilservo.controllers.base import PAPER_FRICTION_V, PAPER_NOMINAL, AxisNominal
from hilservo.controllers.dob import PAPER_TAU_S
from hilservo.motion.trajectory import Trajectory, circle, tangent_circle
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.schema import ConfigError, Field, check_table, load_toml

CONTROLLERS = ("pd", "dob", "arc")
Pair = tuple[float, float]


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs besides the trajectory; per axis values are (x, y) pairs. ``name`` is
    a built-in (pd, dob, arc) or any plug-in spec (``hilservo.controllers.plugins``); ``params`` are (key, value)
    pairs for it (``--param``, ``[controller.params]``), which override the fields of the same name."""

    name: str = "pd"
    wn: float = 200.0
    discretisation: str = "backward"
    friction_compensation: bool = True
    resolution_m: Pair = (1e-6, 1e-6)
    nominal: tuple[Pair, Pair] = (PAPER_NOMINAL["x"], PAPER_NOMINAL["y"])  # (Jn, Bn) per axis
    friction_v: Pair = (PAPER_FRICTION_V["x"], PAPER_FRICTION_V["y"])  # f_M of eq. (29)
    velocity_corner_rad_s: float = 3750.0  # Section V-A
    velocity_filter: str = "zoh"
    # DOB (Section V-C-2)
    tau_s: float = PAPER_TAU_S
    # ARC (Section V-C-3): K = 350 J_id, Gamma = 5000 J_id; J_id is the identified inertia, not Jn
    gain_reference_j: Pair = (PAPER_NOMINAL["x"][0], PAPER_NOMINAL["y"][0])
    k_per_j: float = 350.0
    gamma_per_j: float = 5000.0
    d_bounds_v: Pair = (-2.0, 2.0)
    k1: float = 0.0  # Remark 4's u_s1 gain (0: off)
    p1: float = 0.0
    # General ARC (Section IV / V-E): inertia adaptation
    gamma_j: Pair = (0.0, 0.0)
    j_bounds: tuple[Pair, Pair] | None = None
    robust: str = "fixed"
    k_s: float = 0.0
    eps: float = 1.0
    params: tuple = ()

    def describe(self) -> dict:
        d = asdict(self)
        d["wn_rad_s"] = d.pop("wn")
        d["nominal"] = {"x": list(self.nominal[0]), "y": list(self.nominal[1])}
        d["params"] = dict(self.params)
        return d


def axis_context(cfg: ControllerConfig, i: int, traj: Trajectory) -> plugins.LawContext:
    """What axis ``i``'s law is built from: the nominal model, the desired motion (the trajectory's own: a
    user's law gets copies, ``plugins.build``), f_M, and the parameters (the config's fields, then
    ``cfg.params`` over them)."""
    jref = cfg.gain_reference_j[i]
    params = {"wn": cfg.wn, "discretisation": cfg.discretisation, "tau_s": cfg.tau_s,
              "k": cfg.k_per_j * jref, "gamma": cfg.gamma_per_j * jref, "d_bounds_v": cfg.d_bounds_v,
              "k1": cfg.k1, "p1": cfg.p1, "j_bounds": cfg.j_bounds[i] if cfg.j_bounds else None,
              "gamma_j": cfg.gamma_j[i], "gain_reference_j": jref, "robust": cfg.robust, "k_s": cfg.k_s,
              "eps": cfg.eps}
    user = dict(cfg.params)
    params.update(user)
    for name in ("k", "gamma"):  # a gain given per J (--param k_per_j=150) scales the reference J, as the config's
        if f"{name}_per_j" in user and name not in user:
            params[name] = user[f"{name}_per_j"] * params["gain_reference_j"]
    vel = traj.vel[i]
    return plugins.LawContext("xy"[i], AxisNominal(*cfg.nominal[i]), traj.period_s, traj.pos[i], vel,
                              plugins.Derivative(vel, traj.period_s),  # type: ignore[arg-type]
                              cfg.friction_v[i] if cfg.friction_compensation else 0.0, params)


def build_axis(cfg: ControllerConfig, i: int, traj: Trajectory):
    """Axis ``i``'s law, from the registry (``hilservo.controllers.plugins``): the built-ins as plug-ins are."""
    return plugins.build(cfg.name, axis_context(cfg, i, traj))


def build_controller(cfg: ControllerConfig, traj: Trajectory) -> XYController:
    return XYController([build_axis(cfg, i, traj) for i in range(2)], cfg.resolution_m, traj.period_s,
                        cfg.velocity_corner_rad_s, cfg.velocity_filter)


def paper_circle(period_s: float = PERIOD_S) -> Trajectory:
    """The paper's circle (Section V), sampled at ``period_s``."""
    return circle(period_s)


# -- experiment files (hilservo-experiment/1) ---------------------------------------------------------

EXPERIMENT_SCHEMA = "hilservo-experiment/1"
SETS = tuple(range(1, 9))

TOP_FIELDS = {
    "schema": Field((EXPERIMENT_SCHEMA,), None),
    "set": Field(int, None, 1, 99),
    "name": Field(str, None),
    "title": Field(str, ""),
    "description": Field(str, ""),
    "paper": Field(str, ""),
    "table": Field(int, 0, 0, 2),
    "scenario": Field(str, None),
}
TRAJECTORY_FIELDS = {
    "kind": Field(("circle", "tangent_circle", "gcode", "csv"), None),
    "file": Field(str, "", doc="gcode, csv: the path's file, relative to the experiment file"),
    "rapid_m_per_min": Field(float, 10.0, 0.01, 100.0, "gcode: G0's feed"),
    "max_acc_m_s2": Field(float, 1.5, 0.01, 100.0, "gcode: the path's acceleration limit"),
    "max_jerk_m_s3": Field(float, 30.0, 0.1, 1e5, "gcode: the path's jerk limit"),
    "radius_m": Field(float, 0.02, 1e-4, 1.0),
    "feed_m_per_min": Field(float, 7.0, 0.01, 100.0),
    "ramp_s": Field(float, 0.0, 0.0, 10.0, "0: the kind's default (0.26 s circle, 0.35 s tangent_circle)"),
    "dwell_s": Field(float, -1.0, -1.0, 10.0, "-1: the kind's default (0.16 s, 0.1 s)"),
}
CONTROLLER_FIELDS = {
    "friction_compensation": Field(bool, True),
    "nominal_inertia_ratio": Field("pair", (1.0, 1.0), 0.01, 100.0, "Jn / J_id per axis"),
    "wn_rad_s": Field(float, 200.0, 1.0, 20000.0),
    "discretisation": Field(("backward", "bilinear"), "backward"),
    "velocity_filter": Field(("zoh", "bilinear"), "zoh"),
    "machine": Field(str, "", doc="an identified.toml (hilservo identify), relative to the experiment file: the "
                                  "nominal model (J_id, B_id) and f_M come from it, not from the paper"),
}
DOB_FIELDS = {"tau_s": Field(float, PAPER_TAU_S, 1e-5, 1.0)}
ARC_FIELDS = {
    "k_per_j": Field(float, 350.0, 0.0, 1e5, "K / J_id"),
    "gamma_per_j": Field(float, 5000.0, 0.0, 1e7, "Gamma / J_id"),
    "d_bounds_v": Field("pair", (-2.0, 2.0), -10.0, 10.0),
    "inertia_adaptation": Field(bool, False),
    "gamma_j": Field("pair", (7500.0, 7000.0), 0.0, 1e7),
    "j_bounds_ratio": Field("pair", (1.0 / 3.0, 1.0), 0.01, 100.0, "[J_m, J_M] / J_id"),
}


@dataclass(frozen=True)
class Experiment:
    set: int
    name: str
    title: str
    description: str
    paper: str
    table: int
    controllers: tuple[str, ...]
    trajectory_table: dict  # the file's [trajectory], checked (the path is built by ``trajectory()``)
    controller: dict
    dob: dict
    arc: dict
    path: Path
    data: dict  # the raw file, for the emulator's part (scenario and events)
    params: dict = field(default_factory=dict)  # [controller.params]: plug-ins' (and over the built-ins' fields)
    scenario_data: dict | None = None  # the machine's TOML as changed by a sweep (None: the named file)

    def scenario(self) -> Scenario:
        return experiment_scenario(self.data, str(self.path), self.path.parent, self.scenario_data)

    def trajectory(self) -> Trajectory:
        """The desired motion of the file's [trajectory] table, at the paper's period."""
        t = self.trajectory_table
        if t["kind"] in ("gcode", "csv"):
            return path_trajectory(self.path.parent / t["file"], t=t)
        feed = t["feed_m_per_min"] / 60.0
        if t["kind"] == "circle":
            return circle(PERIOD_S, t["radius_m"], feed, t["ramp_s"] or 0.26,
                          0.16 if t["dwell_s"] < 0 else t["dwell_s"])
        return tangent_circle(PERIOD_S, t["radius_m"], feed, t["ramp_s"] or 0.35,
                              0.1 if t["dwell_s"] < 0 else t["dwell_s"])

    def controller_config(self, name: str, params: dict | None = None, identify: bool = False) -> ControllerConfig:
        """The config of controller ``name`` (built-in or plug-in) in this experiment; ``params`` (from
        ``--param``) override the file's ``[controller.params]``. ``identify``: the identified model (J_id,
        B_id of Section V-A, f_M of eq. 29) is this experiment's machine, as if identified on it, instead
        of the paper's numbers (which equal the ``paper_xy`` machine's: the same run either way there)."""
        c, arc = self.controller, self.arc
        if c["machine"] or identify:
            from firmware_sim.scenario import load_scenario

            machine = load_scenario(self.path.parent / c["machine"]) if c["machine"] else self.scenario()
            found = machine.true_axes("the controller's identified model (controller.machine, --identify)")
            jid = (found[0].inertia, found[1].inertia)
            bid = (found[0].damping, found[1].damping)
            friction = (found[0].stiction, found[1].stiction)
        else:
            jid = (PAPER_NOMINAL["x"][0], PAPER_NOMINAL["y"][0])
            bid = (PAPER_NOMINAL["x"][1], PAPER_NOMINAL["y"][1])
            friction = (PAPER_FRICTION_V["x"], PAPER_FRICTION_V["y"])
        ratio = c["nominal_inertia_ratio"]
        nominal = ((jid[0] * ratio[0], bid[0]), (jid[1] * ratio[1], bid[1]))
        adapt = name == "arc" and arc["inertia_adaptation"]
        return ControllerConfig(
            name=name, wn=c["wn_rad_s"], discretisation=c["discretisation"],
            friction_compensation=c["friction_compensation"], nominal=nominal, friction_v=friction,
            velocity_filter=c["velocity_filter"], tau_s=self.dob["tau_s"], gain_reference_j=jid,
            k_per_j=arc["k_per_j"], gamma_per_j=arc["gamma_per_j"], d_bounds_v=arc["d_bounds_v"],
            gamma_j=arc["gamma_j"] if adapt else (0.0, 0.0),
            j_bounds=((jid[0] * arc["j_bounds_ratio"][0], jid[0] * arc["j_bounds_ratio"][1]),
                      (jid[1] * arc["j_bounds_ratio"][0], jid[1] * arc["j_bounds_ratio"][1])) if adapt else None,
            params=tuple(sorted({**self.params, **(params or {})}.items())))


def path_trajectory(path: Path, period_s: float = PERIOD_S, t: dict | None = None) -> Trajectory:
    """A user's path (G-code, or CSV by the ending .csv) with a trajectory table's limits, at ``period_s``."""
    from hilservo.motion import FeedLimits, load_path

    t = t or {k: f.default for k, f in TRAJECTORY_FIELDS.items()}
    limits = FeedLimits(t["rapid_m_per_min"] / 60.0, t["max_acc_m_s2"], t["max_jerk_m_s3"])
    return load_path(path, period_s, limits, 0.1 if t["dwell_s"] < 0 else t["dwell_s"])


def check_trajectory(t: dict, where: str, base_dir: Path | None = None) -> None:
    """The trajectory table's keys together: the circle's two ramps must fit in its one turn; a path
    file must exist and read (its errors name its line)."""
    if t["kind"] in ("gcode", "csv"):
        if not t["file"]:
            raise ConfigError(f"{where}.file: missing (kind {t['kind']!r} reads its path from a file)")
        path_trajectory((base_dir or Path(".")) / t["file"], t=t)
        return
    if t["kind"] != "circle":
        return
    ramp = t["ramp_s"] or 0.26
    limit = 2 * math.pi * t["radius_m"] / (t["feed_m_per_min"] / 60.0)  # the ramps turn w ramp_s in all
    if ramp > limit:
        raise ConfigError(f"{where}.ramp_s = {ramp:g}: the two ramps do not fit in one turn at feed_m_per_min = "
                          f"{t['feed_m_per_min']:g} on radius_m = {t['radius_m']:g} (need ramp_s <= 2 pi radius "
                          f"/ feed = {limit:.4g} s)")


def load_experiment(path: Path | str) -> Experiment:
    path = Path(path)
    return parse_experiment(load_toml(path), path)


def parse_experiment(data: dict, path: Path, scenario_data: dict | None = None) -> Experiment:
    """An experiment from its TOML ``data`` (read from ``path``, which relative names resolve against),
    validated whole; ``scenario_data`` replaces the named machine's file (a sweep's changed copy)."""
    src = str(path)
    top = check_table(src, {k: v for k, v in data.items()
                            if k not in ("trajectory", "controller", "events", "controllers")}, TOP_FIELDS,
                      top=True)
    names = data.get("controllers", list(CONTROLLERS))
    if not isinstance(names, list) or not names or any(n not in CONTROLLERS for n in names):
        raise ConfigError(f"{src}: controllers = {names!r}: must be a list of {', '.join(CONTROLLERS)}")
    traj = check_table(f"{src}: trajectory", data.get("trajectory", {}), TRAJECTORY_FIELDS)
    ctl_raw = dict(data.get("controller", {}))
    params = ctl_raw.pop("params", {})
    if not isinstance(params, dict) or any(isinstance(v, (dict, list)) and not (
            isinstance(v, list) and all(isinstance(x, (int, float)) for x in v)) for v in params.values()):
        raise ConfigError(f"{src}: controller.params: must be a table of numbers, strings, booleans or "
                          "lists of numbers")
    dob = check_table(f"{src}: controller.dob", ctl_raw.pop("dob", {}), DOB_FIELDS)
    arc = check_table(f"{src}: controller.arc", ctl_raw.pop("arc", {}), ARC_FIELDS)
    ctl = check_table(f"{src}: controller", ctl_raw, CONTROLLER_FIELDS)
    if arc["d_bounds_v"][0] >= arc["d_bounds_v"][1] or arc["j_bounds_ratio"][0] > arc["j_bounds_ratio"][1]:
        raise ConfigError(f"{src}: controller.arc: bounds must be [lower, upper] with lower < upper")
    exp = Experiment(top["set"], top["name"], top["title"], top["description"], top["paper"], top["table"],
                     tuple(names), traj, ctl, dob, arc, path, data, dict(params), scenario_data)
    exp.scenario()  # validate the emulator's part now
    if ctl["machine"]:
        from firmware_sim.scenario import load_scenario

        machine = path.parent / ctl["machine"]
        if not machine.is_file():
            raise ConfigError(f"{src}: controller.machine = {ctl['machine']!r}: no such file")
        load_scenario(machine)  # an identified.toml is a scenario: validated as one
    check_trajectory(traj, f"{src}: trajectory", path.parent)
    lo, hi = arc["j_bounds_ratio"]
    if "arc" in names and arc["inertia_adaptation"] and \
            not all(lo - 1e-9 <= x <= hi + 1e-9 for x in ctl["nominal_inertia_ratio"]):
        raise ConfigError(f"{src}: controller.arc.j_bounds_ratio = [{lo:g}, {hi:g}]: must contain the "
                          f"nominal_inertia_ratio (J_hat(0) = Jn)")
    return exp


def builtin_experiment_path(set_number: int) -> Path:
    return Path(str(importlib.resources.files("hilservo.rig.experiments").joinpath(f"set{set_number}.toml")))


def builtin_experiment(set_number: int) -> Experiment:
    if set_number not in SETS:
        raise ConfigError(f"--set {set_number}: no such experiment (1-8)")
    return load_experiment(builtin_experiment_path(set_number))
