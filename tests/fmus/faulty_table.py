"""A two-axis rigid table (x'' = f - b x' per axis, explicit Euler) that fails on purpose, for the drive's
failure paths: from ``fail_at_s`` on, axis x's position output is NaN (``mode`` 1) or doStep reports an
error (``mode`` 2). Built into an FMU by PythonFMU (``pythonfmu build``) in the tests."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class FaultyTable(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.f0 = self.f1 = self.x0 = self.x1 = self.v0 = self.v1 = 0.0
        self.b = 50.0
        self.fail_at_s = 1e9
        self.mode = 1.0
        for name in ("f0", "f1"):
            self.register_variable(Real(name, causality=Fmi2Causality.input))
        for name in ("x0", "x1", "v0", "v1"):
            self.register_variable(Real(name, causality=Fmi2Causality.output))
        for name in ("b", "fail_at_s", "mode"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable))

    def do_step(self, current_time, step_size):
        if current_time >= self.fail_at_s:
            if self.mode == 2.0:
                return False
            self.x0 = float("nan")
            return True
        self.v0 += step_size * (self.f0 - self.b * self.v0)
        self.v1 += step_size * (self.f1 - self.b * self.v1)
        self.x0 += step_size * self.v0
        self.x1 += step_size * self.v1
        return True
