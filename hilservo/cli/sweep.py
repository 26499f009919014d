"""``hilservo sweep SPEC.toml``: many direct runs of one experiment over a grid and/or a sample."""

from __future__ import annotations

from pathlib import Path

from hilservo.shared.options import UsageError


def add_executor_arguments(p) -> None:
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: every core this process may use)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster instead (tcp://host:8786; needs hilservo[cluster] "
                        "installed on the workers too)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_executor_arguments(args) -> None:
    if args.workers is not None and not 1 <= args.workers <= 1024:
        raise UsageError(f"--workers {args.workers}: must be in [1, 1024]")
    if args.workers is not None and args.scheduler:
        raise UsageError("--workers and --scheduler: give one (a cluster has its own workers)")


def cmd_sweep(args) -> int:
    from hilservo.sweep import figures
    from hilservo.sweep.run import run_sweep
    from hilservo.sweep.spec import load_spec

    check_executor_arguments(args)
    plan = load_spec(args.spec)
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{plan.name}"
    record = run_sweep(plan, out, args.workers, args.scheduler, progress=not args.no_progress,
                       announce=lambda line: print(f"hilservo sweep: {line}", flush=True))
    written = figures.draw(plan, record["rows"], out) if not args.no_figures else []
    rate = f", {record['runs_per_minute']:g} runs/min" if record["runs_per_minute"] else ""
    print(f"hilservo sweep: {record['runs']} runs ({record['ran']} now, {record['finished_before']} before) in "
          f"{record['seconds']:.1f} s{rate}; {record['stable']} stable")
    print(f"wrote {out}/results.csv, timing.csv, sweep.json" + (f" and {len(written)} figure(s) in {out}/figures/"
                                                                  if written else ""))
    return 0


def register(sub) -> None:
    p = sub.add_parser("sweep", help="many direct runs over a grid and/or a random sample of parameters "
                                     "(spec hilservo-sweep/1; resumable; local cores or a Dask cluster)")
    p.add_argument("spec", help="the sweep's TOML (see README, sweeps)")
    p.add_argument("--out", help="results folder (default runs/sweep-<name>); a rerun into it resumes")
    p.add_argument("--no-figures", action="store_true", help="results only")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_sweep)
