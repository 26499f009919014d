"""``hilservo export RUN --mf4 FILE``: a run's cycles and its decoded bus frames in one MDF4 file."""

from __future__ import annotations

from pathlib import Path

from hilservo.cli.args import UsageError


def cmd_export(args) -> int:
    from hilservo.analysis.mdf_export import ExportError, export_mf4

    out = Path(args.mf4)
    if out.suffix.lower() != ".mf4":
        raise UsageError(f"--mf4 {args.mf4}: the file must end in .mf4")
    if not out.resolve().parent.is_dir():
        raise UsageError(f"--mf4 {args.mf4}: folder {out.resolve().parent} does not exist")
    try:
        r = export_mf4(Path(args.run), out)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"hilservo export: {r['out']}: {r['cycles']} cycles, {r['controller_channels']} controller channels; "
          f"{r['frames']} frames decoded by {r['dbc']} into {r['decoded_groups']} groups")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="a run's cycles and its bus frames, decoded by the DBC, in one MDF4 file")
    p.add_argument("run", help="the run's folder (summary.json, signals.npy, bus.log)")
    p.add_argument("--mf4", required=True, help="the MDF4 file to write (asammdf, CANape)")
    p.set_defaults(func=cmd_export)
