"""``hilservo export RUN --mf4 FILE``: a run's cycles and its decoded bus frames in one MDF4 file."""

from __future__ import annotations

from pathlib import Path

from hilservo.shared.options import UsageError


def cmd_export(args) -> int:
    from hilservo.bus.logfiles import LogFileError, asammdf_installed, in_mf4_process

    out = Path(args.mf4)
    if out.suffix.lower() != ".mf4":
        raise UsageError(f"--mf4 {args.mf4}: the file must end in .mf4")
    if not out.resolve().parent.is_dir():
        raise UsageError(f"--mf4 {args.mf4}: folder {out.resolve().parent} does not exist")
    run = Path(args.run)
    if not (run / "summary.json").exists() or not (run / "signals.npy").exists():
        raise UsageError(f"{run}: not a run folder (no summary.json and signals.npy)")
    if not asammdf_installed():
        raise UsageError("MF4 export needs asammdf (pip install 'hilservo[mf4]')")
    try:
        r = in_mf4_process("hilservo.analysis.mdf_export", [str(run), str(out)])
    except LogFileError as exc:
        raise UsageError(str(exc).removeprefix("hilservo export: ")) from None
    print(f"hilservo export: {r['out']}: {r['cycles']} cycles, {r['controller_channels']} controller channels; "
          f"{r['frames']} frames decoded by {r['dbc']} into {r['decoded_groups']} groups")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="a run's cycles and its bus frames, decoded by the DBC, in one MDF4 file")
    p.add_argument("run", help="the run's folder (summary.json, signals.npy, bus.log)")
    p.add_argument("--mf4", required=True, help="the MDF4 file to write (asammdf, CANape)")
    p.set_defaults(func=cmd_export)
