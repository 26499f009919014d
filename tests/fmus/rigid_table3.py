"""An FMI 3.0 co-simulation FMU of two rigid axes, J x'' + B x' = f (eq. (7) without friction), integrated
exactly for a force held over the step. Built by PythonFMU3 in the tests, for hilservo's FMI 3.0 path."""

import math

from pythonfmu3 import Float64, Fmi3Causality, Fmi3Slave, Fmi3Variability


class RigidTable3(Fmi3Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.time = 0.0
        self.J_x, self.B_x, self.J_y, self.B_y = 0.58522, 32.385, 0.7216, 32.19
        self.f_x = self.f_y = self.x_x = self.x_y = self.v_x = self.v_y = 0.0
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous))
        for name in ("J_x", "B_x", "J_y", "B_y"):
            self.register_variable(Float64(name, causality=Fmi3Causality.parameter,
                                           variability=Fmi3Variability.tunable))
        for name in ("f_x", "f_y"):
            self.register_variable(Float64(name, causality=Fmi3Causality.input))
        for name in ("x_x", "x_y", "v_x", "v_y"):
            self.register_variable(Float64(name, causality=Fmi3Causality.output))

    @staticmethod
    def _step(x, v, f, j, b, h):
        a = b / j
        e = math.exp(-a * h)
        vf = f / b
        return x + vf * h + (v - vf) * (1.0 - e) / a, vf + (v - vf) * e

    def do_step(self, current_time, step_size):
        self.x_x, self.v_x = self._step(self.x_x, self.v_x, self.f_x, self.J_x, self.B_x, step_size)
        self.x_y, self.v_y = self._step(self.x_y, self.v_y, self.f_y, self.J_y, self.B_y, step_size)
        self.time = current_time + step_size
        return True
