"""``hilservo``: the controller side of the rig (the DSP's role) and the user's commands.

Each subcommand is a module of this package with ``register(subparsers)`` (``hilservo.cli.MODULES``)."""

from __future__ import annotations

import argparse
import sys

from hilservo import __version__
from hilservo.cli import register_all
from hilservo.loop.link import DriveFault
from hilservo.rig.processes import ChildError
from hilservo.shared.options import run_main


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hilservo", description="hilservo: the controller side of the rig (the DSP's "
                                                              "role) and the user's commands.")
    ap.add_argument("--version", action="version", version=f"hilservo {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    register_all(sub)
    return ap


# by name: their modules (the laws with scipy, the sweep, the estimator) load only where a command uses them
EXPECTED = (DriveFault, ChildError, "hilservo.controllers.plugins:PluginError", "hilservo.sweep.run:SweepError",
            "hilservo.ident.estimate:IdentificationError")


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return run_main("hilservo", lambda: args.func(args), expected=EXPECTED)


if __name__ == "__main__":
    sys.exit(main())
