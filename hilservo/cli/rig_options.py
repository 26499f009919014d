"""The options of the commands that run the rig: the controller, the clock, limits, the path, the folder."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from hilservo.shared.options import UsageError
from hilservo.shared.pacing import PERIOD_S

if TYPE_CHECKING:  # the rig (scipy with it) loads when a command runs it, not for `hilservo estop`
    from hilservo.rig.experiment import ControllerConfig


def add_controller_arguments(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("controller (PD + ZPETC of Section V-C-1; DOB and ARC on top of it; or your own)")
    g.add_argument("--controller", default="pd", metavar="NAME",
                   help="pd (default), dob (Section II, tau = 0.006 s), arc (Section III, K = 350 J_id), a name "
                        "registered under the entry-point group hilservo.controllers, package.module:NAME or "
                        "path/to/file.py:NAME (see README, plug-ins)")
    g.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter for the controller (repeatable; numbers are parsed as numbers)")
    g.add_argument("--wn", type=float, default=200.0, help="PD corner frequency, rad/s (default 200)")
    g.add_argument("--pd-discretisation", choices=("backward", "bilinear"), default="backward",
                   help="derivative as backward difference (default) or bilinear (pole at z = -1)")
    g.add_argument("--no-friction-compensation", action="store_true",
                   help="Set 1: no Coulomb friction compensation (default: Set 2, eq. 29)")
    g.add_argument("--machine", metavar="TOML",
                   help="design the law from this identified machine (hilservo identify's identified.toml): "
                        "nominal J and B, f_M, PD's wn, DOB's tau, ARC's K and bounds (hilservo/ident/design.py); "
                        "default: the paper's hand-derived values")


def params_of(args) -> dict:
    from hilservo.controllers.plugins import parse_param

    return dict(parse_param(p) for p in args.param)


def controller_config(args) -> ControllerConfig:
    """The controller the arguments name, checked by building it once on the circle: a plug-in that does
    not import, or whose law lacks step(), is one line and exit 2 before any process starts."""
    from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle

    if not 1.0 <= args.wn <= 20000.0:
        raise UsageError(f"--wn {args.wn:g}: must be in [1, 20000] rad/s")
    cfg = ControllerConfig(name=args.controller, wn=args.wn, discretisation=args.pd_discretisation,
                           friction_compensation=not args.no_friction_compensation,
                           params=tuple(sorted(params_of(args).items())))
    if getattr(args, "machine", None):
        cfg = machine_config(args.machine, cfg)
    build_controller(cfg, paper_circle())
    return cfg


def machine_config(path: str, base: ControllerConfig) -> ControllerConfig:
    """``base`` designed from the machine in ``path`` (``hilservo.ident.design``); a bad file is one line."""
    from hilservo.ident.design import design, load_identified
    from hilservo.shared.schema import ConfigError

    if not Path(path).is_file():
        raise UsageError(f"--machine {path}: no such file")
    try:
        return design(load_identified(path), base)
    except ConfigError as exc:
        raise UsageError(f"--machine: {exc}") from None


def add_period_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--period-ms", type=float, default=PERIOD_S * 1e3,
                   help="the control period (default %(default)g ms, the paper's): the laws are discretised for "
                        "it, the drive told it (firmware-sim --period-ms, CiA 402 0x1006)")


def period_of(args) -> float:
    period_ms = getattr(args, "period_ms", PERIOD_S * 1e3)
    if not 0.1 <= period_ms <= 100:
        raise UsageError(f"--period-ms {period_ms:g}: must be in [0.1, 100]")
    return period_ms * 1e-3


def check_bus_load(profile, args, cfg: ControllerConfig) -> None:
    """The profile must carry the laws' commands, and its frames fit the period at the bus's bit rate:
    else one line, exit 2."""
    from hilservo.rig.experiment import build_controller, paper_circle

    if not 10_000 <= args.bitrate <= 1_000_000:
        raise UsageError(f"--bitrate {args.bitrate}: classic CAN runs at 10 kbit/s to 1 Mbit/s")
    commands = build_controller(cfg, paper_circle()).commands
    try:
        profile.check_commands(commands)
        profile.check_bus_load(args.bitrate, period_of(args), commands)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def add_limit_arguments(p: argparse.ArgumentParser) -> None:
    """The safety limits of a run on a bus: a silent drive, a following error (demo, run)."""
    p.add_argument("--drive-timeout-ms", type=float, default=None,
                   help="stop when nothing came from the drive for this long (default 20 in real time, 1000 "
                        "paced, of the controller's running time; 1.2 = 3 periods)")
    p.add_argument("--following-error-mm", type=float, default=1.0,
                   help="fault the drive when the tracking error exceeds this (default 1 mm)")


def following_error(args) -> float:
    if not 0.001 <= args.following_error_mm <= 1000:
        raise UsageError(f"--following-error-mm {args.following_error_mm:g}: must be in [0.001, 1000]")
    return args.following_error_mm * 1e-3


def drive_timeout(args) -> float | None:
    if args.drive_timeout_ms is None:
        return None  # the mode's default (session.default_drive_timeout)
    if not 0.4 <= args.drive_timeout_ms <= 10000:
        raise UsageError(f"--drive-timeout-ms {args.drive_timeout_ms:g}: must be in [0.4, 10000]")
    return args.drive_timeout_ms * 1e-3


def inject_of(args) -> dict | None:
    from hilservo.bus.faultbus import parse_inject

    if not args.inject:
        return None
    try:
        return parse_inject(args.inject)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


MAX_SECONDS = 7 * 86400  # --seconds: memory does not grow with it, and the disk is checked


def trajectory_of(args):
    """The run's path: ``--path`` or the paper's circle, repeated back to back for ``--seconds`` if given
    (a path only if it ends at rest where it starts, as the circle does; else one line saying how far off)."""
    period = period_of(args)
    path, seconds = getattr(args, "path", None), getattr(args, "seconds", None)
    if seconds is not None and not 0.1 <= seconds <= MAX_SECONDS:
        raise UsageError(f"--seconds {seconds:g}: must be in [0.1, {MAX_SECONDS}] (a week)")
    from hilservo.motion.trajectory import repeated
    from hilservo.rig.experiment import paper_circle, path_trajectory

    if not path:
        if seconds is None:
            return None if period == PERIOD_S else paper_circle(period)
        return repeated(paper_circle(period), seconds)
    traj = path_trajectory(Path(path), period)
    if seconds is None:
        return traj
    try:
        return repeated(traj, seconds)
    except ValueError as exc:  # it ends elsewhere, or moving
        raise UsageError(f"--seconds {seconds:g}: repeats the path back to back, and {path} {exc}: end it at "
                         "rest where it starts (a last G0 to the start), or leave out --seconds") from None


def disk_plan(args, traj, out: Path, files: tuple[str, ...]) -> str:
    """``hilservo.rig.disk.plan`` for the run ``args`` and ``traj`` (None: the paper's circle) describe."""
    from hilservo.rig import disk
    from hilservo.rig.experiment import paper_circle

    traj = traj if traj is not None else paper_circle(period_of(args))
    return disk.plan(out, traj.cycles, traj.period_s, files, keep_of(args), traj.pass_cycles)


def add_keep_argument(p) -> None:
    p.add_argument("--keep", default="all", metavar="POLICY",
                   help="what of the per-cycle rows stays on disk: 'all' (default), or 'recent' with any of "
                        "last=S,head=S,around=S,excursion=UM,burst=N,burst_window=S,max_events=N,segment=S "
                        "(default last=600,head=60,around=5,excursion=50,burst=5,burst_window=0.1,max_events=1000,"
                        "segment=10): the first and last seconds and every event at full rate, per-pass indexes "
                        "of the whole run; bus.log the same, in segments of bus time (docs/long_runs.md)")


def keep_of(args):
    """The keep policy object ``--keep`` names (``hilservo.analysis.keep.parse_keep``)."""
    from hilservo.analysis.keep import KeepAll, parse_keep

    return parse_keep(args.keep) if getattr(args, "keep", None) else KeepAll()


def out_dir(args) -> Path:
    from hilservo.rig.runs import default_out_dir

    return Path(args.out) if args.out else default_out_dir()


def add_log_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", action="append", default=[], metavar="FILE",
                   help="write the run's bus.log again here when it ends, in the format of the suffix, through "
                        "python-can's own writers: .blf, .asc (Vector), .mf4 (ASAM MDF4, asammdf), .trc, .csv, .log")


def logs_of(args) -> tuple[Path, ...]:
    """The ``--log`` files, checked before anything starts: a known suffix, a folder that exists, and asammdf
    for MF4."""
    from hilservo.bus.logfiles import LOG_SUFFIXES, asammdf_installed

    paths = []
    for name in args.log:
        path = Path(name)
        if path.suffix.lower() not in LOG_SUFFIXES:
            raise UsageError(f"--log {name}: unknown format {path.suffix or '(no suffix)'!r} "
                             f"(choose {', '.join(LOG_SUFFIXES)})")
        if not path.resolve().parent.is_dir():
            raise UsageError(f"--log {name}: folder {path.resolve().parent} does not exist")
        if path.suffix.lower() == ".mf4" and not asammdf_installed():
            raise UsageError(f"--log {name}: MF4 needs asammdf (pip install 'hilservo[mf4]')")
        paths.append(path.resolve())
    return tuple(paths)
