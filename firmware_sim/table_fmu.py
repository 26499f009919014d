"""The built-in X-Y table as a PythonFMU co-simulation slave (FMI 2.0): what ``hilservo export-fmu`` packs.

Per axis (x, y): inputs ``u_<a>`` (the amplifier's input, V; the lag is the kernel's) and ``d_<a>`` (the
external force, V, after the lag); outputs ``x_<a>`` and ``v_<a>`` (the motor, where the encoder sits),
``table_x_<a>`` and ``table_v_<a>`` (the table side of a two-mass axis); parameter ``J_<a>`` (the axis's
inertia, tunable: a load). ``doStep(h)`` is ``firmware_sim.plant.advance_axis`` over h, the very kernel the
drive runs, so the drive through this FMU is the built-in plant bit for bit. The machine's numbers come from
``table_machine.py`` beside it in the FMU's resources; the kernel from the installed hilservo if there is
one (numba's cache), else from the copy ``table_plant.py`` the FMU carries.
"""

from __future__ import annotations

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from table_machine import MACHINE  # written by firmware_sim.fmu_export, beside this file in the FMU

try:
    from firmware_sim import plant as kernel
except ImportError:
    import table_plant as kernel  # type: ignore[no-redef]
kernel.compile_kernels()
V1, V2, X1, X2, AxisParams, advance_axis = (kernel.V1, kernel.V2, kernel.X1, kernel.X2, kernel.AxisParams,
                                            kernel.advance_axis)

AXES = ("x", "y")


class HilservoTable(Fmi2Slave):
    author = "hilservo"
    description = MACHINE["description"]

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._params = {a: AxisParams(**MACHINE["axes"][a]) for a in AXES}
        self._state, self._vec, self._j = {}, {}, {}
        for a in AXES:
            p, x0 = self._params[a], MACHINE["initial_position_m"][a]
            self._state[a] = np.array([x0, 0.0, x0, 0.0, 0.0])
            self._vec[a] = p.vector()
            self._j[a] = p.inertia
            for name, value in ((f"u_{a}", 0.0), (f"d_{a}", 0.0), (f"J_{a}", p.inertia), (f"x_{a}", x0),
                                (f"v_{a}", 0.0), (f"table_x_{a}", x0), (f"table_v_{a}", 0.0)):
                setattr(self, name, value)
            self.register_variable(Real(f"u_{a}", causality=Fmi2Causality.input,
                                        description=f"{a}: the amplifier's input, V"))
            self.register_variable(Real(f"d_{a}", causality=Fmi2Causality.input,
                                        description=f"{a}: the external force, V of command"))
            self.register_variable(Real(f"J_{a}", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable,
                                        description=f"{a}: the axis's inertia, V/(m/s^2)"))
            for name, what in (("x", "motor (encoder) position, m"), ("v", "motor velocity, m/s"),
                               ("table_x", "table position, m"), ("table_v", "table velocity, m/s")):
                self.register_variable(Real(f"{name}_{a}", causality=Fmi2Causality.output,
                                            description=f"{a}: {what}"))

    def do_step(self, current_time, step_size):
        for a in AXES:
            j = getattr(self, f"J_{a}")
            if j != self._j[a]:  # a load: the kernel's parameters for the new inertia, as AxisPlant does
                self._vec[a] = self._params[a].vector(j)
                self._j[a] = j
            s = self._state[a]
            advance_axis(s, self._vec[a], step_size, getattr(self, f"u_{a}"), getattr(self, f"d_{a}"))
            two = self._params[a].table_fraction > 0
            setattr(self, f"x_{a}", float(s[X1]))
            setattr(self, f"v_{a}", float(s[V1]))
            setattr(self, f"table_x_{a}", float(s[X2] if two else s[X1]))
            setattr(self, f"table_v_{a}", float(s[V2] if two else s[V1]))
        return True
