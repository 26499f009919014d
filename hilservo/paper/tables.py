"""The paper's comparative experiments: one experiment x controller, a whole table, and its printout.

``run_experiment`` runs one set with one controller in ``direct`` (in-process, no bus), ``lockstep``
(firmware-sim as a process, over the bus, one period per SYNC) or ``realtime`` mode. ``run_table`` runs
every set x controller of Table I or II and ``format_table`` prints it in the paper's layout, each cell as
``ours (paper)``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from hilservo.analysis import plots
from hilservo.loop.signal_log import SignalLog
from hilservo.paper import published
from hilservo.rig.experiment import Experiment, builtin_experiment
from hilservo.rig.runs import RunOptions, demo, run_direct_signals
from hilservo.shared.pacing import Pacing, mode_label
from hilservo.shared.profiles import DBC

TABLE_SETS = {1: (1, 2, 3), 2: (4, 5, 6, 7, 8)}


def run_experiment(exp: Experiment, controller: str, pacing: Pacing | None = None, out: Path | None = None,
                   bus=None, params: dict | None = None, traj=None, profile=None) -> dict:
    """One run: direct (``pacing`` None: in-process, no bus) or over ``bus`` with firmware-sim on that clock;
    ``out`` gets summary.json, the signals and errors.png (direct without ``out``: none).
    ``controller``: a built-in or a plug-in; ``params`` over the file's ``[controller.params]``."""
    cfg = exp.controller_config(controller, params)
    traj = traj or exp.trajectory()
    scenario = exp.scenario()
    injected = [ev for ev in scenario.events if ev.kind == "amplifier_input"]
    data = None
    if pacing is not None and not isinstance(pacing, Pacing):
        raise TypeError(f"pacing {pacing!r}: a Pacing, or None for a direct run")
    if pacing is None:
        s, data = run_direct_signals(cfg, scenario, traj, out)
    else:
        if out is None or bus is None:
            raise ValueError("bus runs need an output folder and a bus")
        s = demo(bus, cfg, out, pacing, traj, RunOptions(profile or DBC, experiment=exp.path))
    if injected:
        if data is None:
            assert out is not None  # a bus run always has its folder
            data = SignalLog.load(out / "signals.npy")
        s["axes_amplifier_input"] = amplifier_input_indexes(data, injected)
    s["experiment"] = {"set": exp.set, "name": exp.name, "title": exp.title, "file": str(exp.path),
                       "trajectory": traj.name, "paper": exp.paper}
    if out is not None:
        (out / "summary.json").write_text(json.dumps(s, indent=2, default=float) + "\n")
    return s


def amplifier_input_indexes(data, events) -> dict:
    """Indexes of the amplifier's input, the controller's command plus the injected electrical signal
    (Set 3's "simulated electrical signal"): the paper's Set 3 L2[u] and c_u are these (see README)."""
    import numpy as np

    from hilservo.analysis.indexes import indexes
    from hilservo.loop.signal_log import INDEX

    ok = data[:, INDEX["enc_ok"]] == 1.0
    t = data[:, INDEX["t_s"]]
    out = {}
    for i, axis in enumerate(("x", "y")):
        u = np.nan_to_num(data[:, INDEX[f"u_{axis}_v"]]).copy()
        for ev in events:
            if ev.axis == i:
                u += np.where((t >= ev.at_s) & (t < ev.until_s), ev.value, 0.0)
        u = np.clip(u, -10.0, 10.0)  # the amplifier's limit, as firmware_sim.drive applies it
        out[axis] = {k: round(v, 4) for k, v in indexes(data[ok, INDEX[f"e_{axis}_m"]], u).items()}
    return out


def run_table(number: int, pacing: Pacing | None = None, out: Path | None = None, bus=None, progress: bool = True,
              figures: bool = True, profile=None) -> dict:
    """Every set x controller of Table ``number``: ``{"table": n, "mode": ..., "sets": {set: {ctl: summary}}}``."""
    from tqdm import tqdm

    experiments = [builtin_experiment(n) for n in TABLE_SETS[number]]
    jobs = [(exp, c) for exp in experiments for c in exp.controllers]
    result: dict = {"table": number, "mode": mode_label(pacing), "sets": {}}
    t0 = time.perf_counter()
    bar = tqdm(jobs, desc=f"table {number}", unit="run", disable=not progress, leave=False)
    for exp, ctl in bar:
        bar.set_postfix_str(f"set {exp.set} {ctl}")
        run_out = out / f"set{exp.set}" / ctl if out is not None else None
        result["sets"].setdefault(str(exp.set), {})[ctl] = run_experiment(exp, ctl, pacing, run_out, bus,
                                                                          profile=profile)
    bar.close()
    result["seconds"] = round(time.perf_counter() - t0, 2)
    if out is not None and figures:
        for exp in experiments:
            n = exp.set
            logs = {c: SignalLog.load(out / f"set{n}" / c / "signals.npy") for c in exp.controllers}
            plots.set_errors(logs, result["sets"][str(n)], out / f"set{n}.png", f"{exp.title} ({exp.paper})")
            if n == 7:
                plots.inertia_estimate(logs["arc"], out / "set7_jhat.png",
                                       exp.controller_config("arc").gain_reference_j,
                                       "Set 7: estimated inertia, Jn = J_id / 3 (Fig. 15)")
    return result


def _cell(ours, theirs, row: str, diverging: bool = False) -> str:
    digits = 3 if row.startswith("c_u") else 2
    o = "unstable" if ours is None else f"{ours:.{digits}f}" + (" div" if diverging else "")
    t = "unstable" if theirs is None else f"{theirs:g}"
    return f"{o} ({t})"


def format_table(result: dict) -> str:
    """The table as the paper lays it out: rows of indexes, a column per set and controller."""
    number = result["table"]
    sets = TABLE_SETS[number]
    cols = [(n, c) for n in sets for c in builtin_experiment(n).controllers]
    width = 20
    title = {1: "TABLE I  COMPARATIVE EXPERIMENTAL RESULTS FOR DISTURBANCE REJECTION",
             2: "TABLE II  PERFORMANCE INDEXES"}[number]
    lines = [f"{title}  (mode {result['mode']}; each cell: ours (paper))"]
    head = f"{'Controller ->':<14}" + "".join(f"{('Set ' + str(n)) if i == 0 or cols[i - 1][0] != n else '':<{width}}"
                                          for i, (n, _) in enumerate(cols))
    lines.append(head.rstrip())
    lines.append(f"{'':<14}" + "".join(f"{c.upper():<{width}}" for _, c in cols).rstrip())
    for row, label in zip(published.ROWS, published.ROW_LABELS):
        cells = []
        for n, c in cols:
            s = result["sets"][str(n)][c]
            diverging = s.get("stability", {}).get("verdict") == "diverging"
            cell = _cell(published.our_cells(s)[row], published.paper_cells(n)[c][row], row, diverging)
            cells.append(f"{cell:<{width}}")
        lines.append(f"{label:<14}" + "".join(cells).rstrip())
    for n, c in cols:
        st = result["sets"][str(n)][c].get("stability", {})
        if st.get("verdict") == "diverging":
            lines.append(f"  Set {n} {c.upper()} div = diverging (not stable): {st['reason']}")
    for n, c in cols:
        amp = result["sets"][str(n)][c].get("axes_amplifier_input")
        if amp:
            lines.append(f"  Set {n} {c.upper()}, amplifier input (command + injected signal): L2[u] "
                         f"{amp['x']['l2_u_v']:.2f} / {amp['y']['l2_u_v']:.2f} V, c_u "
                         f"{amp['x']['c_u']:.3f} / {amp['y']['c_u']:.3f}")
    return "\n".join(lines)


def table_json(result: dict) -> dict:
    """The JSON of ``hilservo table --json``: ``sets.<set>.<controller>`` -> the run's summary, with the
    paper's cells beside it."""
    out = {"table": result["table"], "mode": result["mode"], "seconds": result.get("seconds"), "sets": {}}
    for n, runs in result["sets"].items():
        out["sets"][n] = {}
        for c, s in runs.items():
            out["sets"][n][c] = dict(s, paper=published.paper_cells(int(n))[c])
    return out

