"""One sweep run, as a worker process does it: the point's experiment, a direct run, one results row.

Pure and picklable: a task is a list of ``Point`` and the plan's parameters; it returns rows and timings.
The same function runs in the local process pool and on Dask workers.
"""

from __future__ import annotations

import os
import time

from hilservo.rig.runs import run_direct_signals
from hilservo.sweep import dotted

AXIS_KEYS = (("e_max_um", "e_max_um"), ("l2_e_um", "l2_e_um"), ("l2_u_v", "l2_u_v"), ("c_u", "c_u"))


def run_point(point, params, identify: bool, ctrl_c: bool = True) -> tuple[dict, dict]:
    """The point's run: (row of results, timings in seconds). ``ctrl_c``: the run takes Ctrl-C as a controlled
    stop (in the user's process); a pool's worker passes False, the sweep handles Ctrl-C there."""
    t0 = time.perf_counter()
    exp = dotted.experiment(point.base, dict(point.values), params, identify)
    cfg = exp.controller_config(point.controller, identify=identify)
    traj = exp.trajectory()
    scenario = exp.scenario()
    t1 = time.perf_counter()
    timings: dict = {}
    s, _ = run_direct_signals(cfg, scenario, traj, timings=timings, ctrl_c=ctrl_c)
    row = {"run": point.run, "key": point.key}
    if point.sample is not None:
        row["sample"] = point.sample
    row.update(dict(point.values))
    if point.base.set:
        row["set"] = point.base.set
    row["controller"] = point.controller
    row["stable"] = bool(s["stable"])
    row["verdict"] = s["stability"]["verdict"]
    for axis in "xy":
        a = s["axes"][axis]
        for key, col in AXIS_KEYS:
            row[f"{axis}_{col}"] = a.get(key)
    row["seconds"] = round(traj.cycles * traj.period_s, 6)
    timings.update(setup_s=t1 - t0, total_s=time.perf_counter() - t0, pid=os.getpid())
    return row, timings


def run_chunk(points, params, identify: bool) -> list[tuple[dict, dict]]:
    """A pool's task (a local process or a Dask worker): the sweep's process handles Ctrl-C, not the run."""
    if _limits is None:  # a Dask worker, which no initializer of ours started
        one_blas_thread()
    return [run_point(p, params, identify, ctrl_c=False) for p in points]


_limits = None


def one_blas_thread() -> None:
    """One BLAS thread in this worker. The runs' linear algebra is tiny, and OpenBLAS's idle threads spin:
    with a worker per core they took the other worker's CPU, and 2 workers ran slower than 1."""
    global _limits
    from threadpoolctl import threadpool_limits

    _limits = threadpool_limits(1)


def warm() -> int:
    """Load the compiled plant kernel, the imports and the ZPETC design's code paths once (a worker's
    first run would pay 40 ms for them)."""
    from firmware_sim.plant import AxisParams, AxisPlant
    from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle

    AxisPlant(AxisParams(1.0, 1.0, 0.0, 0.0))
    for name in ("pd", "dob", "arc"):
        build_controller(ControllerConfig(name=name), paper_circle())
    return os.getpid()
