"""The command line: one module per ``hilservo`` subcommand (as cantools keeps its ``subparsers/``), each with
``register(subparsers)``, which adds its parser and sets ``func``; ``main`` composes them, ``rig_options`` holds
the options of the commands that run the rig (those firmware-sim shares are ``hilservo.shared.options``)."""

from __future__ import annotations

import importlib

MODULES = ("demo", "run", "direct", "experiment", "table", "claims", "latency", "busload", "bench", "sweep", "tune",
           "robustness", "drive_state", "identify", "export", "export_fmu", "bus",
           "console")


def register_all(subparsers) -> None:
    for name in MODULES:
        importlib.import_module(f"hilservo.cli.{name}").register(subparsers)
