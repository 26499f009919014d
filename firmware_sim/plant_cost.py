"""What one period of a scenario's plant costs this machine: ``FmuTable.advance`` over a period with a command on
each axis, timed as a whole (set, every substep's doStep, get, the amplifier lag), p50 and p99 in us. The demo's
``auto`` asks it of an FMU scenario in a process of its own (``python -m firmware_sim.plant_cost FILE``): a plant
dearer than its share of the period is the drive's own lateness in strict real time, so ``auto`` runs paced."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

PERIODS = 400  # 0.16 s of plant time; about 0.5 s of a 1 ms-a-step FMU
BUDGET_SHARE = 0.5  # of the period: the rest is the bus's round trip and the controller's law


def percentiles_us(samples: list[float]) -> tuple[float, float]:
    """p50 and p99 (nearest rank) of ``samples`` in seconds, in us."""
    s = sorted(samples)
    return s[len(s) // 2] * 1e6, s[min(len(s) - 1, int(len(s) * 0.99))] * 1e6


def measure(scenario_path: str, periods: int = PERIODS) -> dict:
    """In this process: ``periods`` periods of the scenario's FMU plant; their p50 and p99 (us)."""
    from firmware_sim.fmu import FmuTable
    from firmware_sim.scenario import load_scenario

    sc = load_scenario(scenario_path)
    if sc.plant is None:
        raise ValueError(f"{scenario_path}: no [plant] FMU to measure")
    table = FmuTable(sc.plant, sc.period_s)
    n = len(table.axes)
    inputs, forces = [0.0] * n, [0.0] * n
    spent = []
    try:
        for k in range(periods):
            for i in range(n):
                inputs[i] = 0.5 * math.sin(k * 0.01 + i)
            t0 = time.perf_counter()
            table.advance(sc.period_s, inputs, forces)
            spent.append(time.perf_counter() - t0)
            if table.failed:
                raise ValueError(f"{scenario_path}: the FMU failed while measured: {table.failed}")
    finally:
        table.close()
    p50, p99 = percentiles_us(spent)
    return {"period_us": sc.period_s * 1e6, "periods": periods, "p50_us": p50, "p99_us": p99}


def measure_apart(scenario_path: str | Path, periods: int = PERIODS, timeout_s: float = 60.0) -> dict:
    """``measure`` in a process of its own (PythonFMUs of different PythonFMU versions share no interpreter);
    ``{"error": line}`` where it could not."""
    try:
        r = subprocess.run([sys.executable, "-m", "firmware_sim.plant_cost", str(scenario_path), str(periods)],
                           capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"no result within {timeout_s:g} s"}
    if r.returncode != 0 or not r.stdout.strip():
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def within_budget(cost: dict) -> bool:
    """Whether a measured plant leaves the period its bus and law: p99 at most ``BUDGET_SHARE`` of it."""
    return "error" not in cost and cost["p99_us"] <= BUDGET_SHARE * cost["period_us"]


def _main() -> int:
    try:
        print(json.dumps(measure(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else PERIODS)))
        return 0
    except Exception as exc:  # one line for the caller's report, whatever the FMU raised
        print(f"plant cost: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    from hilservo.shared.process_exit import finish

    sys.exit(finish(_main()))
