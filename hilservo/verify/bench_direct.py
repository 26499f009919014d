"""Speed of direct mode (``hilservo bench --direct``): medians of repeated runs, measured side by side.

Each controller runs Set 2 (the paper's circle, 1.4976 s of machine time) in direct mode with the compiled
plant kernel and with the same kernel's plain-Python source (``advance_axis.py_func``), interleaved so
both see the same machine load; then both tables in direct mode, timed whole.
"""

from __future__ import annotations

import contextlib
import statistics
import time

from firmware_sim import plant
from hilservo.rig.experiment import builtin_experiment
from hilservo.shared.pacing import PERIOD_S


@contextlib.contextmanager
def plain_python_plant():
    """Run the plant kernel as plain Python (its numba source), for the reference figures."""
    plant.compile_kernels()
    compiled = plant.advance_axis, plant._rigid_body
    plant.advance_axis, plant._rigid_body = compiled[0].py_func, compiled[1].py_func
    original = plant.AxisPlant.advance
    plant.AxisPlant.advance = lambda self, dt, u, d: plant.advance_axis(self.s, self.vec, dt, u, d)
    try:
        yield
    finally:
        plant.advance_axis, plant._rigid_body = compiled
        plant.AxisPlant.advance = original


def bench_direct(repeats: int = 5) -> dict:
    from hilservo.paper.tables import run_experiment, run_table

    exp = builtin_experiment(2)
    machine_s = exp.trajectory().cycles * PERIOD_S
    run_experiment(exp, "arc")  # warm: kernels loaded, imports done
    result: dict = {"machine_seconds": machine_s, "repeats": repeats, "controllers": {}}
    for ctl in ("pd", "dob", "arc"):
        fast, slow = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            run_experiment(exp, ctl)
            fast.append(time.perf_counter() - t)
            with plain_python_plant():
                t = time.perf_counter()
                run_experiment(exp, ctl)
                slow.append(time.perf_counter() - t)
        f, s = statistics.median(fast), statistics.median(slow)
        result["controllers"][ctl] = {"compiled_s": round(f, 4), "plain_python_s": round(s, 4),
                                      "compiled_x_real_time": round(machine_s / f, 1),
                                      "plain_python_x_real_time": round(machine_s / s, 1)}
    for n in (1, 2):
        t = time.perf_counter()
        run_table(n, progress=False)
        result[f"table_{n}_s"] = round(time.perf_counter() - t, 2)
    return result


def format_bench_direct(r: dict) -> str:
    lines = [f"direct mode, Set 2 ({r['machine_seconds']:.4f} s of machine time), median of {r['repeats']} runs each, "
             "compiled and plain-Python plant interleaved:"]
    lines.append(f"{'controller':<11}{'compiled':>10}{'x real time':>13}{'plain Python':>14}{'x real time':>13}")
    for c, v in r["controllers"].items():
        lines.append(f"{c:<11}{v['compiled_s']:>9.3f}s{v['compiled_x_real_time']:>13.1f}{v['plain_python_s']:>13.3f}s"
                     f"{v['plain_python_x_real_time']:>13.1f}")
    lines.append(f"Table I (9 runs): {r['table_1_s']:.1f} s; Table II (10 runs): {r['table_2_s']:.1f} s")
    return "\n".join(lines)
