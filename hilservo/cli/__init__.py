"""One module per ``hilservo`` subcommand (as cantools keeps its CLI), so ``cli.py`` does not grow with
each: a module here has ``register(subparsers)``, which adds its parser and sets ``func``."""

from __future__ import annotations

import importlib

MODULES = ("sweep", "tune", "robustness")


def register_all(subparsers) -> None:
    for name in MODULES:
        importlib.import_module(f"hilservo.cli.{name}").register(subparsers)
