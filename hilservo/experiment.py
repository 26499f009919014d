"""Building a run: the machine scenario, the trajectory and the controller, from one place."""

from __future__ import annotations

from dataclasses import dataclass

from hilservo import PERIOD_S
from hilservo.controllers import AxisNominal, PdZpetcAxis, XYController
from hilservo.controllers.base import PAPER_FRICTION_V, PAPER_NOMINAL
from hilservo.trajectory import Trajectory, circle


@dataclass(frozen=True)
class ControllerConfig:
    name: str = "pd"
    wn: float = 200.0
    discretisation: str = "backward"
    friction_compensation: bool = True
    resolution_m: tuple[float, float] = (1e-6, 1e-6)
    nominal: tuple[tuple[float, float], tuple[float, float]] = (PAPER_NOMINAL["x"], PAPER_NOMINAL["y"])
    friction_v: tuple[float, float] = (PAPER_FRICTION_V["x"], PAPER_FRICTION_V["y"])

    def describe(self) -> dict:
        return {"name": self.name, "wn_rad_s": self.wn, "discretisation": self.discretisation,
                "friction_compensation": self.friction_compensation,
                "nominal": {"x": list(self.nominal[0]), "y": list(self.nominal[1])}}


def build_controller(cfg: ControllerConfig, traj: Trajectory) -> XYController:
    if cfg.name != "pd":
        raise ValueError(f"controller {cfg.name!r} is not available yet (pd)")
    laws = []
    for i in range(2):
        nominal = AxisNominal(*cfg.nominal[i])
        f = cfg.friction_v[i] if cfg.friction_compensation else 0.0
        laws.append(PdZpetcAxis(nominal, traj.pos[i], traj.vel[i], traj.period_s, cfg.wn, cfg.discretisation, f))
    return XYController(laws, cfg.resolution_m, traj.period_s)


def paper_circle() -> Trajectory:
    return circle(PERIOD_S)
