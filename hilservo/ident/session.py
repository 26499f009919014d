"""An identification from start to files: the program's run (in-process against a scenario, or over the bus
against whatever drive is there), the analysis, ``identified.toml``, ``identification.json``, ``bode.png``;
and the verification, the circle with the laws designed from it beside the hand-derived ones."""

from __future__ import annotations

import time
from collections.abc import Collection, Mapping
from pathlib import Path

from firmware_sim.scenario import Scenario, default_scenario
from hilservo.ident import report
from hilservo.ident.analysis import analyse, command_delay_s
from hilservo.ident.design import design, machine_of
from hilservo.ident.estimate import IdentificationError
from hilservo.ident.program import Program
from hilservo.loop.signal_log import SignalLog
from hilservo.rig.experiment import ControllerConfig
from hilservo.shared.profiles import DBC, Profile

LAW = "hilservo.ident.program:law"


def law_config(program: Program, resolution_m: tuple[float, float] = (1e-6, 1e-6)) -> ControllerConfig:
    return ControllerConfig(name=LAW, resolution_m=resolution_m, params=tuple(sorted(program.params().items())))


def identify_direct(scenario: Scenario | None, program: Program, out: Path, profile: Profile = DBC,
                    gaps: Collection[int] = (), held: Collection[int] = (), delay_uncertainty_s: float = 0.0,
                    delays: Mapping[int, float] | None = None, delay_s: float | None = None) -> dict:
    """The program against ``scenario`` in this process (``run_direct``: lockstep, no bus); ``gaps``: the
    cycles whose measurement is lost (a bus run's misses, or a seeded mask of them); ``held``: the cycles
    whose command the drive did not apply in time (its truth's misses: it held the one before); ``delays``:
    per cycle, when its command acted (a bus run's round trips, ``records.run_record``); ``delay_s`` and
    ``delay_uncertainty_s``: the command delay the analysis assumes and how well it is known (the scenario's,
    exactly, unless given: a bus run's, for its twin)."""
    from hilservo.rig.runs import run_direct_signals

    scenario = scenario or default_scenario()
    traj, _, _ = program.build()
    t0 = time.perf_counter()
    s, data = run_direct_signals(law_config(program, scenario.encoder_resolution_m), scenario, traj, out / "run",
                                 profile=profile, lost=gaps, held=held, delays=delays)
    return _finish(s, data, program, scenario.encoder_resolution_m, out, time.perf_counter() - t0,
                   {"mode": "direct", "profile": profile.name},
                   scenario.lockstep_command_delay_s if delay_s is None else delay_s, delay_uncertainty_s)


def identify_bus(spec, program: Program, pacing, out: Path, profile: Profile = DBC,
                 resolution_m: tuple[float, float] = (1e-6, 1e-6), delay_s: float | None = None,
                 shared_bus: bool = False, start_timeout_s: float = 10.0) -> dict:
    """The program over the bus against the drive there (``run_on_bus``), with the recorder."""
    from hilservo.rig.runs import RunOptions, run_recorded

    traj, _, _ = program.build()
    run_dir = out / "run"
    t0 = time.perf_counter()
    s = run_recorded(spec, law_config(program, resolution_m), pacing, run_dir, traj,
                     RunOptions(profile, shared_bus, start_timeout_s=start_timeout_s))
    wall = time.perf_counter() - t0
    data = SignalLog.load(run_dir / "signals.npy")
    lockstep = default_scenario().lockstep_command_delay_s
    delay = (delay_s, 0.0) if delay_s is not None else command_delay_s(s, data, lockstep)
    return _finish(s, data, program, resolution_m, out, wall,
                   {"mode": str(pacing), "profile": profile.name, "bus": spec.describe()}, *delay)


def _finish(s: dict, data, program: Program, resolution_m, out: Path, wall_s: float, about: dict,
            delay_s: float, delay_uncertainty_s: float = 0.0) -> dict:
    if not s["completed"]:
        raise IdentificationError(f"the identification run stopped: {s['stop_reason']}")
    t0 = time.perf_counter()
    result, frfs, models = analyse(data, program, tuple(resolution_m), delay_s, about, delay_uncertainty_s)
    result["run_wall_s"] = round(wall_s, 2)
    result["analysis_s"] = round(time.perf_counter() - t0, 2)
    report.write(result, out, frfs, models)
    if result["undetermined"]:
        gaps = max(a["fit"]["cycles_filled"] for a in result["axes"].values())
        raise IdentificationError(f"not determined: {'; '.join(result['undetermined'])} ({gaps} cycles without a "
                                  f"measurement; the fits are in {out}/identification.json, no identified.toml)")
    return result


def designed(identified: dict, law: str) -> ControllerConfig:
    """Law ``law`` designed from an identification's result (``design``)."""
    machine = {axis: {k: 0.0 if v.get("none") else v["value"] for k, v in identified["axes"][axis].items()
                      if isinstance(v, dict) and "value" in v} for axis in ("x", "y")}
    unc = {axis: {k: v["uncertainty"] for k, v in identified["axes"][axis].items() if isinstance(v, dict)
                  and "uncertainty" in v} for axis in ("x", "y")}
    return design(machine, ControllerConfig(name=law), unc)


def verify_direct(identified: dict, scenario: Scenario, laws=("pd", "dob", "arc")) -> dict:
    """The paper's circle on ``scenario`` with each law designed from the identified machine and from the
    hand-derived model (the paper's values), side by side: e_M per axis and their ratio."""
    from hilservo.rig.runs import run_direct

    rows = _compare(laws, lambda cfg, _label: run_direct(cfg, scenario), identified)
    if scenario.plant is not None:  # an FMU's parameters are not hilservo's to know: no such row
        return rows
    truth = machine_of(scenario)
    for law in laws:  # the machine's own values, as a perfect identification would give them
        s = run_direct(design(truth, ControllerConfig(name=law)), scenario)
        rows[law]["true_model_e_max_um"] = [s["axes"][a]["e_max_um"] for a in ("x", "y")]
    return rows


def verify_bus(identified: dict, spec, pacing, out: Path, profile: Profile = DBC, laws=("pd", "dob", "arc")) -> dict:
    """``verify_direct`` over the bus, against the drive there."""
    from hilservo.rig.runs import RunOptions, run_on_bus

    def run(cfg: ControllerConfig, label: str) -> dict:
        s = run_on_bus(spec, cfg, pacing, out / f"{cfg.name}-{label}", options=RunOptions(profile))
        if not s["completed"]:
            raise IdentificationError(f"verify: {cfg.name} ({label}) stopped: {s['stop_reason']}")
        return s

    return _compare(laws, run, identified)


def _compare(laws, run, identified: dict) -> dict:
    """Each law on the circle, ``run(cfg, label)``, with the hand-derived model and with the identified."""
    rows = {}
    for law in laws:
        hand = run(ControllerConfig(name=law), "hand")
        ident = run(designed(identified, law), "identified")
        rows[law] = {
            "hand_e_max_um": [hand["axes"][a]["e_max_um"] for a in ("x", "y")],
            "identified_e_max_um": [ident["axes"][a]["e_max_um"] for a in ("x", "y")],
            "ratio": [round(ident["axes"][a]["e_max_um"] / hand["axes"][a]["e_max_um"], 3) for a in ("x", "y")],
            "stable": [hand["stable"], ident["stable"]]}
    return rows
