"""``hilservo robustness``: Section V's claims over a sampled family of machines around paper_xy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from hilservo.cli.sweep import add_executor_arguments, check_executor_arguments
from hilservo.shared.options import UsageError


def cmd_robustness(args) -> int:
    from hilservo.shared.schema import load_toml
    from hilservo.sweep import robustness
    from hilservo.sweep.run import Executor, run_sweep
    from hilservo.sweep.spec import parse_spec
    from hilservo.sweep.worker import run_point

    check_executor_arguments(args)
    if not 2 <= args.profiles <= 100_000:
        raise UsageError(f"--profiles {args.profiles}: must be in [2, 100000]")
    spec_file = Path(args.spec) if args.spec else robustness.spec_path()
    data = load_toml(spec_file)
    data.setdefault("sample", {})
    data["sample"]["n"] = args.profiles
    if args.seed is not None:
        data["sample"]["seed"] = args.seed
    plan = parse_spec(data, str(spec_file), spec_file.parent)
    if not plan.sampled or not plan.multi_set:
        raise UsageError(f"{spec_file}: a robustness spec samples machines ([sample]) over all sets (sets = \"all\")")
    out = Path(args.out) if args.out else Path("runs") / "robustness"
    ex = Executor(args.workers, args.scheduler)
    try:
        record = run_sweep(plan, out, progress=not args.no_progress, executor=ex,
                           announce=lambda line: print(f"hilservo robustness: {line}", flush=True))
    finally:
        ex.close()
    names = [p.name for p in plan.params]
    ones = tuple((n, 1.0) for n in names)
    base_runs: dict = {}  # the paper_xy profile itself: every factor 1
    for point in plan.points:
        if point.sample == 0:
            row, _ = run_point(dataclasses.replace(point, values=ones), plan.params, plan.identify)
            base_runs.setdefault(point.base.set, {})[point.controller] = row
    result = robustness.analyse(record["rows"], names, base_runs)
    text = robustness.format_markdown(result, result[0]["profiles"] if result else 0)
    print(text)
    (out / "robustness.json").write_text(json.dumps({"claims": result, "sweep": {k: v for k, v in record.items()
                                                                                 if k != "rows"}}, indent=2) + "\n")
    (out / "robustness.md").write_text(text + "\n")
    print(f"{record['runs']} runs ({record['ran']} now) in {record['seconds']:.1f} s; wrote {out}/results.csv, "
          "robustness.md, robustness.json")
    return 0


def register(sub) -> None:
    p = sub.add_parser("robustness", help="Section V's 9 claims over sampled machines around paper_xy (both "
                                          "tables on each; the share where each holds and what decides it)")
    p.add_argument("--profiles", type=int, default=200, help="machine profiles to sample (default 200)")
    p.add_argument("--seed", type=int, default=None, help="the sample's seed (default: the spec's, 1)")
    p.add_argument("--spec", help="another robustness spec (default: the shipped hilservo/sweep/robustness.toml)")
    p.add_argument("--out", help="results folder (default runs/robustness); a rerun resumes")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_robustness)
