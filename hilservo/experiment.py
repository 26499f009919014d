"""Building a run: the machine scenario, the trajectory and the controller, from one place."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from hilservo import PERIOD_S
from hilservo.controllers import AxisNominal, XYController
from hilservo.controllers.arc import GeneralArcAxis
from hilservo.controllers.base import PAPER_FRICTION_V, PAPER_NOMINAL
from hilservo.controllers.dob import PAPER_TAU_S, DobAxis
from hilservo.controllers.pd import PdZpetcAxis
from hilservo.trajectory import Trajectory, circle

CONTROLLERS = ("pd", "dob", "arc")
Pair = tuple[float, float]


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs besides the trajectory; per axis values are (x, y) pairs."""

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

    def describe(self) -> dict:
        d = asdict(self)
        d["wn_rad_s"] = d.pop("wn")
        d["nominal"] = {"x": list(self.nominal[0]), "y": list(self.nominal[1])}
        return d


def build_axis(cfg: ControllerConfig, i: int, traj: Trajectory):
    nominal = AxisNominal(*cfg.nominal[i])
    f = cfg.friction_v[i] if cfg.friction_compensation else 0.0
    args = (nominal, traj.pos[i], traj.vel[i], traj.period_s, cfg.wn, cfg.discretisation, f)
    if cfg.name == "pd":
        return PdZpetcAxis(*args)
    if cfg.name == "dob":
        return DobAxis(*args, tau=cfg.tau_s)
    if cfg.name == "arc":
        jref = cfg.gain_reference_j[i]
        return GeneralArcAxis(*args, k=cfg.k_per_j * jref, gamma=cfg.gamma_per_j * jref,
                              d_bounds=cfg.d_bounds_v, k1=cfg.k1, p1=cfg.p1,
                              j_bounds=cfg.j_bounds[i] if cfg.j_bounds else None, gamma_j=cfg.gamma_j[i],
                              robust=cfg.robust, k_s=cfg.k_s, eps=cfg.eps)
    raise ValueError(f"unknown controller {cfg.name!r} ({', '.join(CONTROLLERS)})")


def build_controller(cfg: ControllerConfig, traj: Trajectory) -> XYController:
    return XYController([build_axis(cfg, i, traj) for i in range(2)], cfg.resolution_m, traj.period_s,
                        cfg.velocity_corner_rad_s, cfg.velocity_filter)


def paper_circle() -> Trajectory:
    return circle(PERIOD_S)
