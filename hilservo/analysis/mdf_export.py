"""``hilservo export RUN --mf4 FILE``: a run's record as one ASAM MDF4 file, for asammdf, CANape and the like.

Two parts, each its own channel groups:

- the controller's cycles (signals.npy): for both axes the desired, reference and measured positions, the
  velocity estimate, the command, the error, and the cycle's timing, named ``x_desired`` ... with their
  units, on the plant's time (``t_s``, 0 at the first cycle);
- the bus (bus.log): every frame written as CAN bus logging by python-can's own MF4 writer, then decoded by
  asammdf with the run's DBC (``dbc/hilservo.dbc``, or the CiA 402 one of the run's layout), so each
  message's signals are channels with the DBC's names and units, on the frames' receive time from the first.

It runs in a process of its own with asammdf importable (``hilservo.bus.logfiles.in_mf4_process``):
``python -m hilservo.analysis.mdf_export RUN FILE`` prints what went in as JSON.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from hilservo.bus.kept_log import log_files
from hilservo.bus.logfiles import LogFileError as ExportError
from hilservo.loop.signal_log import INDEX, SignalLog

# (column, channel name, unit, comment)
CHANNELS = [(f"{q}_{a}", f"{a}_{name}", unit, f"{text}, {a} axis")
            for a in "xy"
            for q, name, unit, text in (("yd", "desired", "m", "desired position y_d"),
                                        ("r", "reference", "m", "ZPETC reference r"),
                                        ("v", "velocity", "m/s", "velocity estimate"),
                                        ("u", "command", "V", "amplifier command u (DAC)"),
                                        ("e", "error", "m", "tracking error e = y_d - y"))]
TIMING = [("period_error_us", "period_error", "us", "SYNC sent late by"),
          ("enc_wait_us", "sync_to_encoder", "us", "SYNC to ENCODER"),
          ("compute_us", "compute_and_send", "us", "ENCODER to DAC_COMMAND sent"),
          ("enc_ok", "counts_received", "", "1: the cycle's encoder counts came in time")]


def _column(name: str) -> int:
    suffix = {"yd": "_m", "r": "_m", "v": "_m_s", "u": "_v", "e": "_m"}
    q, a = name.split("_")
    return INDEX[f"{q}_{a}{suffix[q]}"]


def run_dbc(summary: dict, tmp: Path) -> Path:
    """The DBC that decodes this run's frames."""
    from hilservo.shared.profiles import DBC, Profile

    return Profile.of_description(summary.get("transport", {}).get("profile", {"name": DBC.name})).decoding_dbc(tmp)


def decoded_frames(raw: Path, summary: dict, tmp: Path):
    """The frames of ``raw`` (python-can's MF4 bus logging) decoded by the run's DBC: one channel group per
    message, its signals named and in the DBC's units (asammdf's own decoder); and the DBC's path."""
    from asammdf import MDF

    dbc = run_dbc(summary, tmp)
    with MDF(raw) as bus:
        return bus.extract_bus_logging({"CAN": [(str(dbc), 0)]}), dbc


def add_decoded(log: Path, summary: dict) -> int:
    """``--log FILE.mf4``: python-can's bus logging in ``log``, with the same frames decoded by the DBC
    added as channel groups of their own, so that asammdf shows the signals with names and units while the
    raw frames stay for tools that read bus logging. The number of decoded groups."""
    import can  # noqa: F401  (first: see export_mf4)
    from asammdf import MDF

    with tempfile.TemporaryDirectory() as tmpdir:
        decoded, _ = decoded_frames(log, summary, Path(tmpdir))
        if not decoded.groups:
            return 0
        with MDF(log) as raw:
            both = MDF.stack([raw, decoded])
        both.save(log, overwrite=True)
        return len(decoded.groups)


def export_mf4(run: Path, out: Path) -> dict:
    """Write ``out``; return what went in (channel counts, frames, the DBC)."""
    import can  # first: asammdf imports python-can, whose MF4 writer finds asammdf only if can loads first

    try:
        from asammdf import MDF, Signal
    except ImportError:
        raise ExportError("MF4 export needs asammdf (pip install 'hilservo[mf4]')") from None

    if not (run / "summary.json").exists() or not (run / "signals.npy").exists():
        raise ExportError(f"{run}: not a run folder (no summary.json and signals.npy)")
    summary = json.loads((run / "summary.json").read_text())
    data = SignalLog.load(run / "signals.npy")
    rows = int(summary.get("timing", {}).get("cycles", len(data)))
    data = np.ascontiguousarray(data[data[:, INDEX["cycle"]] < rows])  # under a keep policy, the rows kept
    t = data[:, INDEX["t_s"]]
    signals = []
    for a in "xy":
        measured = data[:, INDEX[f"yd_{a}_m"]] - data[:, INDEX[f"e_{a}_m"]]
        signals.append(Signal(measured, t, name=f"{a}_measured", unit="m",
                              comment=f"measured position y (encoder counts x resolution), {a} axis"))
        signals.append(Signal(data[:, INDEX[f"{a}_count"]], t, name=f"{a}_counts", unit="count",
                              comment=f"encoder counts from the run's first, {a} axis"))
    for column, name, unit, comment in CHANNELS:
        signals.append(Signal(data[:, _column(column)], t, name=name, unit=unit, comment=comment))
    for column, name, unit, comment in TIMING:
        signals.append(Signal(data[:, INDEX[column]], t, name=name, unit=unit, comment=comment))
    mdf = MDF(version="4.10")
    mdf.append(signals, comment=f"hilservo run {run.name}: the controller's cycles ({summary.get('mode')}, "
                                f"{summary.get('controller', {}).get('law', '?')})")
    frames, decoded_groups, dbc = 0, 0, None
    if (run / "bus.log").exists():
        with tempfile.TemporaryDirectory() as tmpdir:
            tmp = Path(tmpdir)
            raw = tmp / "frames.mf4"
            writer = can.Logger(str(raw))
            for msg in (m for part in log_files(run / "bus.log") for m in can.LogReader(str(part))):
                msg.channel = 0
                writer.on_message_received(msg)
                frames += 1
            writer.stop()
            if frames:
                decoded, dbc = decoded_frames(raw, summary, tmp)
                decoded_groups = len(decoded.groups)
                mdf = MDF.stack([mdf, decoded])
    mdf.save(out, overwrite=True)
    return {"out": str(out), "cycles": rows, "controller_channels": len(signals), "frames": frames,
            "decoded_groups": decoded_groups, "dbc": None if dbc is None else dbc.name}


def main(argv: list[str] | None = None) -> int:
    from hilservo.bus.logfiles import child_main

    run, out = sys.argv[1:] if argv is None else argv
    return child_main("hilservo export", lambda: export_mf4(Path(run), Path(out)))


if __name__ == "__main__":
    sys.exit(main())
