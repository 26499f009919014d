"""``csp``: the drive's own servo loop does the work; the master only interpolates the path.

The CiA 402 masters of PLCs, CNCs and ros2_control mostly run cyclic synchronous position (CSP): every
SYNC they send the next point of the path (0x607A), and the drive closes position and velocity loops
itself (in the emulator ``firmware_sim.servo_loop``). This law is that master: its command for cycle k is
the desired position of cycle k + 1, in metres (``commands = Commands.POSITION``); the link sends it as a target
position and logs the torque the drive reports. It is the row beside PD, DOB and ARC that shows the
drive's loop against the paper's laws.
"""

from __future__ import annotations

import numpy as np

from hilservo.controllers.base import cosine_stop
from hilservo.controllers.window import Window
from hilservo.shared.commands import Commands


class DrivePositionAxis:
    name = "csp"
    commands = Commands.POSITION  # the law's command is a target position (m), not volts
    d_hat = float("nan")
    j_hat = float("nan")
    zpetc = None  # no feedforward of ours: the path itself is the command

    def __init__(self, desired_pos: np.ndarray, desired_vel: np.ndarray, period_s: float):
        self.desired = Window.of(desired_pos)
        self.r = self.desired  # the reference it tracks: the path
        self.desired_vel = desired_vel
        self.period = period_s

    def reset(self) -> None:
        pass

    def step(self, k: int, y: float, v: float) -> float:
        """The target of the next SYNC (the drive acts on it then)."""
        return self.desired[min(k + 1, len(self.desired) - 1)]

    def plan_stop(self, k: int, end: int, stop_s: float, desired: list) -> None:
        p0, v0 = desired[k], float(self.desired_vel[k])
        for j in range(k, min(len(desired), end + 1)):  # the run ends at ``end``; step reads one on
            desired[j] = self.desired[j] = cosine_stop(p0, v0, (j - k) * self.period, stop_s)[0]
