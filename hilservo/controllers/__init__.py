"""Controllers: pure, transport-free step objects (they never import the bus).

Each axis law is prepared once for a whole trajectory (feedforward and references are precomputed, as the
DSP would hold them), then ``step(k, y, v)`` maps the measured position y (m) and the velocity estimate v
(m/s) of cycle k to an amplifier command (V).
"""

from hilservo.controllers.base import AxisNominal, VelocityEstimator, XYController
from hilservo.controllers.pd import PdZpetcAxis

__all__ = ["AxisNominal", "PdZpetcAxis", "VelocityEstimator", "XYController"]
