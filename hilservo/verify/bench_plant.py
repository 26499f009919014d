"""The plant's cost per period (``hilservo bench --plant``): the built-in table, the same table exported as an
FMU, and a third-party FMU (crane-fmu's HarmonicOscillator6D), side by side in one run.

Each plant runs in a process of its own (PythonFMUs of different PythonFMU versions do not share an
interpreter), in interleaved rounds so all see the same machine load: per period one interval of 0.4 ms with
a command on both axes, timed as its parts: set (the inputs), doStep, get (the outputs). The built-in plant
has no such parts: its whole ``advance`` of both axes is the doStep. Figures: per round p50 and p99, then
the median over the rounds.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from firmware_sim.plant_cost import percentiles_us

PERIOD_S = 0.0004
KINDS = ("built-in", "exported FMU", "third-party FMU")


def third_party_fmu() -> Path | None:
    """The HarmonicOscillator6D FMU that the crane-fmu package ships (in its ``examples`` folder), if installed."""
    try:
        files = importlib.metadata.files("crane-fmu") or []
    except importlib.metadata.PackageNotFoundError:
        return None
    return next((Path(str(f.locate())) for f in files if f.name == "HarmonicOscillator6D.fmu"), None)


def _third_party_scenario(folder: Path) -> Path | None:
    fmu = third_party_fmu()
    if fmu is None:
        return None
    path = folder / "oscillator.toml"
    axes = "\n".join(f'[plant.axes.{a}]\ninput = "f[{i}]"\ninput_per_volt = 1.7\nposition = "x[{i}]"\n'
                     f'velocity = "v[{i}]"' for i, a in enumerate("xy"))
    path.write_text(f'schema = "hilservo-scenario/1"\nname = "oscillator"\n[plant]\nfmu = "{fmu}"\n'
                    f'[plant.parameters]\n"m[0]" = 1.0\n"m[1]" = 1.0\n"k[0]" = 0.0\n"k[1]" = 0.0\n'
                    f'"c[0]" = 55.3\n"c[1]" = 44.6\n{axes}\n')
    return path


def one(kind: str, scenario: str, periods: int) -> dict:
    """In this process: ``periods`` periods of plant ``kind``; its parts' samples' p50 and p99 (us)."""
    from firmware_sim.scenario import default_scenario, load_scenario

    parts: dict[str, list[float]] = {"set": [], "doStep": [], "get": []}
    clock = time.perf_counter
    if kind == "built-in":
        from firmware_sim.plant import AxisPlant

        axes = [AxisPlant(p) for p in default_scenario().axes]
        for k in range(periods):
            u = math.sin(k * 0.01)
            t0 = clock()
            axes[0].advance(PERIOD_S, u, 0.0)
            axes[1].advance(PERIOD_S, -u, 0.0)
            parts["doStep"].append(clock() - t0)
    else:
        from firmware_sim.fmu import FmuTable

        sc = load_scenario(scenario)
        assert sc.plant is not None and sc.plant.fmi_version == "2.0"  # both FMUs the bench runs
        table = FmuTable(sc.plant, PERIOD_S)
        fmu = table.fmu
        t = 0.0
        for k in range(periods):
            u = math.sin(k * 0.01)
            table._in[0], table._in[1] = u, -u
            t0 = clock()
            table._set(fmu.component, table._in_vr, table._n_in, table._in)
            t1 = clock()
            fmu.fmi2DoStep(fmu.component, t, PERIOD_S, 1)
            t2 = clock()
            table._get(fmu.component, table._out_vr, table._n_out, table._out)
            t3 = clock()
            t += PERIOD_S
            parts["set"].append(t1 - t0)
            parts["doStep"].append(t2 - t1)
            parts["get"].append(t3 - t2)
        table.close()
    return {name: percentiles_us(s) for name, s in parts.items() if s}


def bench_plant(rounds: int = 3, periods: int = 2500) -> dict:
    """Interleaved rounds of each plant, each in a process of its own; the rounds' median p50 and p99."""
    from firmware_sim.fmu_export import export
    from firmware_sim.scenario import default_scenario

    with tempfile.TemporaryDirectory(prefix="hilservo-bench-plant-") as tmp:
        folder = Path(tmp)
        scenarios = {"built-in": ""}
        try:
            scenarios["exported FMU"] = str(export(default_scenario(), folder / "paper_xy.fmu")[1])
        except Exception as exc:  # no PythonFMU here: the row says so
            scenarios["exported FMU"] = f"!{exc}"
        third = _third_party_scenario(folder)
        scenarios["third-party FMU"] = str(third) if third else "!crane-fmu is not installed"
        samples: dict[str, list[dict]] = {k: [] for k in KINDS}
        for _ in range(rounds):
            for kind in KINDS:
                if scenarios[kind].startswith("!"):
                    continue
                r = subprocess.run([sys.executable, "-m", "hilservo.verify.bench_plant", kind, scenarios[kind],
                                    str(periods)], capture_output=True, text=True, timeout=600, check=False)
                if r.returncode != 0:
                    scenarios[kind] = "!" + (r.stderr.strip().splitlines() or ["failed"])[-1]
                    continue
                samples[kind].append(json.loads(r.stdout.strip().splitlines()[-1]))
    result: dict = {"period_us": PERIOD_S * 1e6, "rounds": rounds, "periods_per_round": periods, "plants": {}}
    for kind in KINDS:
        if scenarios[kind].startswith("!"):
            result["plants"][kind] = {"error": scenarios[kind][1:]}
            continue
        result["plants"][kind] = {part: {"p50_us": round(statistics.median(s[part][0] for s in samples[kind]), 2),
                                         "p99_us": round(statistics.median(s[part][1] for s in samples[kind]), 2)}
                                  for part in samples[kind][0]}
    return result


def format_bench_plant(result: dict) -> str:
    lines = [f"plant cost per {result['period_us']:g} us period, both axes ({result['rounds']} interleaved rounds "
             f"of {result['periods_per_round']} periods, each plant in a process of its own; medians of the "
             "rounds' p50 / p99, us)",
             f"{'plant':18} {'set':>16} {'doStep':>18} {'get':>16} {'of the period':>14}"]
    for kind, r in result["plants"].items():
        if "error" in r:
            lines.append(f"{kind:18} not measured: {r['error']}")
            continue
        cells = [f"{r[p]['p50_us']:.1f} / {r[p]['p99_us']:.1f}" if p in r else "-" for p in ("set", "doStep", "get")]
        total = sum(r[p]["p50_us"] for p in r)
        lines.append(f"{kind:18} {cells[0]:>16} {cells[1]:>18} {cells[2]:>16} "
                     f"{100 * total / result['period_us']:>13.1f}%")
    return "\n".join(lines)


if __name__ == "__main__":
    from hilservo.shared.process_exit import finish

    print(json.dumps(one(sys.argv[1], sys.argv[2], int(sys.argv[3]))))
    sys.exit(finish(0))
