"""Protocol profiles: what the controller and the drive speak on the bus, one class each in ``PROFILES``.

- ``dbc`` (default): the frames of ``dbc/hilservo.dbc``, the emulator or a drive whose firmware implements
  that DBC;
- ``cia402``: a CANopen CiA 402 drive in cyclic synchronous torque, the emulator with ``--profile cia402``
  or an off-the-shelf servo drive.

A profile names each side's implementation as python-can names its interfaces (module, name), imported
only when that side asks: the controller's link (``link_class``), the terminal's state command
(``terminal``) and the emulator's node (``node_class``). So the emulated drive, which imports this module,
never imports the controller's side, and this module imports nothing above the shared layer.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from hilservo.shared import busload
from hilservo.shared.cia402 import busload as cia402_busload
from hilservo.shared.cia402.objects import SYNC_OVERFLOW, per_mille_to_volts, volts_to_per_mille
from hilservo.shared.commands import Commands
from hilservo.shared.pacing import PERIOD_S
from hilservo.shared.protocol import DBC_PATH, default_protocol


def _load(target: tuple[str, str]) -> Any:
    module, name = target
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class Profile:
    """A protocol profile and its options; ``parse`` builds one from its name."""

    name: ClassVar[str]
    link_class: ClassVar[tuple[str, str]]  # the controller's Link (hilservo.loop.link)
    terminal: ClassVar[tuple[str, str]]  # the controller's state command from a terminal: (bus, profile, which)
    node_class: ClassVar[tuple[str, str]]  # the emulator's node (firmware_sim)
    node_id: int = 1
    volts_at_rated: float = 10.0  # cia402: amplifier volts at 1000 per mille of rated torque
    nodes: tuple[int, ...] = ()  # cia402: one single-axis node per axis (x, y) instead of node_id's two axes
    per_axis_nodes: ClassVar[bool] = False  # the profile can put each axis on a node of its own (``nodes``)
    counter_modulo: ClassVar[int]  # the cycle counter's range on the bus (the drive's record keeps it)
    commands_carry_counter: ClassVar[bool]  # a command names its cycle, so a stranger's can be told apart

    def __post_init__(self) -> None:
        if type(self) is Profile:
            raise TypeError("Profile is the base of the profiles: use Profile.parse(name) or one of PROFILES")

    @staticmethod
    def parse(name: str, node_id: int = 1, volts_at_rated: float = 10.0, nodes: tuple[int, ...] = ()) -> Profile:
        if name not in PROFILES:
            raise ValueError(f"unknown profile {name!r} (choose {', '.join(PROFILES)})")
        kind = PROFILES[name]
        if nodes and not kind.per_axis_nodes:
            takes = ", ".join(n for n, k in PROFILES.items() if k.per_axis_nodes)
            raise ValueError(f"the {name} profile has no per-axis nodes (--nodes: only with --profile {takes})")
        return kind(node_id, volts_at_rated, tuple(nodes))

    def link(self, bus, enc_timeout_s: float, spin: bool, period_s: float = PERIOD_S,
             commands: Commands = Commands.VOLTS):
        """The controller's link to a drive of this profile on ``bus``, cycling every ``period_s``, for laws
        whose commands are ``commands`` (volts, or positions for the drive's own loop)."""
        raise NotImplementedError

    def check_commands(self, commands: Commands) -> None:
        """ValueError in one line if this profile cannot carry the laws' ``commands``."""
        if commands is not Commands.VOLTS:
            raise ValueError(f"the {self.label} profile carries amplifier volts only: a law that commands "
                             f"{commands}s (csp) needs --profile cia402 --nodes X,Y")

    def node_type(self) -> Any:
        """The emulated drive's node class of this profile (firmware-sim)."""
        return _load(self.node_class)

    def node(self, bus, protocol, drive, clock):
        """The emulated drive's node of this profile on ``bus`` (firmware-sim)."""
        return self.node_type()(bus, protocol, drive, clock)

    @property
    def label(self) -> str:
        return self.name

    master_view: ClassVar[bool] = False  # the summary keeps the link's report of the drive under the name

    def quantiser(self) -> Callable[[float, float], tuple[float, float]] | None:
        """The command resolution of the profile for a direct run (None: the DBC's DAC codec)."""
        return None

    def drive_args(self) -> list[str]:
        """firmware-sim's arguments for this profile."""
        return []

    def describe(self) -> dict:
        """The profile as a summary records it; ``of_description`` reads it back."""
        return {"name": self.name}

    @staticmethod
    def of_description(described: dict) -> Profile:
        """The profile a summary's ``transport.profile`` describes (``describe``)."""
        return Profile.parse(described.get("name", DBC.name), int(described.get("node_id", 1)),
                             float(described.get("volts_at_rated_torque", 10.0)),
                             tuple(described.get("nodes") or ()))

    def decoding_dbc(self, folder: Path) -> Path:
        """A DBC that decodes this profile's frames as the controller sends them (for ``cantools decode`` and
        the MF4 export), written into ``folder`` where it is generated."""
        return DBC_PATH

    def cycle_load(self, bitrate: int, period_s: float = PERIOD_S,
                   commands: Commands = Commands.VOLTS) -> tuple[dict, str]:
        """The worst-case bus load of one cycle at ``bitrate``, and its printout."""
        raise NotImplementedError

    def check_bus_load(self, bitrate: int, period_s: float, commands: Commands = Commands.VOLTS) -> None:
        """ValueError in one line (with the shortest period that fits) if the layout does not fit."""
        what = f"the {self.label} layout" + (f" for {commands} commands" if commands is not Commands.VOLTS else "")
        busload.check_fits(self.cycle_load(bitrate, period_s, commands)[0], what)

    def state_command(self, bus, which: str) -> bool:
        """``estop``, ``reset`` or ``disable`` from any terminal; True once the drive confirmed it."""
        return _load(self.terminal)(bus, self, which)


@dataclass(frozen=True)
class DbcProfile(Profile):
    name: ClassVar[str] = "dbc"
    link_class: ClassVar[tuple[str, str]] = ("hilservo.loop.dbc_link", "DbcLink")
    terminal: ClassVar[tuple[str, str]] = ("hilservo.loop.dbc_link", "terminal_command")
    node_class: ClassVar[tuple[str, str]] = ("firmware_sim.node", "DriveNode")
    counter_modulo: ClassVar[int] = 256  # the 8-bit counter of SYNC, ENCODER and DAC_COMMAND
    commands_carry_counter: ClassVar[bool] = True

    def link(self, bus, enc_timeout_s: float, spin: bool, period_s: float = PERIOD_S,
             commands: Commands = Commands.VOLTS):
        self.check_commands(commands)
        return _load(self.link_class)(bus, default_protocol(), enc_timeout_s, spin=spin, period_s=period_s)

    def cycle_load(self, bitrate: int, period_s: float = PERIOD_S,
                   commands: Commands = Commands.VOLTS) -> tuple[dict, str]:
        load = busload.cycle_load(default_protocol(), bitrate, period_s)
        return load, busload.format_load(load)


@dataclass(frozen=True)
class Cia402Profile(Profile):
    name: ClassVar[str] = "cia402"
    link_class: ClassVar[tuple[str, str]] = ("hilservo.cia402.link", "Cia402Link")
    terminal: ClassVar[tuple[str, str]] = ("hilservo.cia402.controlwords", "terminal_command")
    node_class: ClassVar[tuple[str, str]] = ("firmware_sim.cia402_node", "Cia402Node")
    per_axis_nodes: ClassVar[bool] = True
    dbc_writer: ClassVar[tuple[str, str]] = ("hilservo.cia402.dbcgen", "render")  # the inspection DBC's text
    counter_modulo: ClassVar[int] = SYNC_OVERFLOW  # the SYNC counter (0x1019)
    commands_carry_counter: ClassVar[bool] = False  # an RPDO has no counter: the first in its cycle acts

    def link(self, bus, enc_timeout_s: float, spin: bool, period_s: float = PERIOD_S,
             commands: Commands = Commands.VOLTS):
        self.check_commands(commands)
        return _load(self.link_class)(bus, self.node_id, enc_timeout_s, spin, self.volts_at_rated,
                                      nodes=self.nodes, period_s=period_s, commands=commands)

    def check_commands(self, commands: Commands) -> None:
        if len(self.nodes) == 1:
            raise ValueError("hilservo's master drives both axes of the X-Y table: --nodes takes two IDs, x then y "
                             "(one ID alone is firmware-sim's, for a master of one axis)")
        if commands is Commands.POSITION and not self.nodes:
            raise ValueError("csp over the dual-axis node: its TPDO1 has no room for the torques it would "
                             "report; use one node per axis (--nodes X,Y)")

    master_view: ClassVar[bool] = True  # NMT, both axes' states, the last EMCY

    def node(self, bus, protocol, drive, clock):
        return self.node_type()(bus, protocol, drive, clock, self.node_id, volts_at_rated=self.volts_at_rated,
                                nodes=self.nodes or None)

    @property
    def label(self) -> str:
        if self.nodes:
            return f"{self.name} nodes {','.join(map(str, self.nodes))}"
        return f"{self.name} node {self.node_id}"

    def quantiser(self) -> Callable[[float, float], tuple[float, float]] | None:
        scale = self.volts_at_rated
        return lambda ux, uy: (per_mille_to_volts(volts_to_per_mille(ux, scale), scale),
                               per_mille_to_volts(volts_to_per_mille(uy, scale), scale))

    def drive_args(self) -> list[str]:
        nodes = ["--nodes", ",".join(map(str, self.nodes))] if self.nodes else ["--node-id", str(self.node_id)]
        return ["--profile", self.name, *nodes, "--torque-scale-v", repr(self.volts_at_rated)]

    def describe(self) -> dict:
        where = {"nodes": list(self.nodes)} if self.nodes else {"node_id": self.node_id}
        return {"name": self.name, **where, "volts_at_rated_torque": self.volts_at_rated}

    def decoding_dbc(self, folder: Path) -> Path:
        path = folder / "run.dbc"  # hilservo's master sends the SYNC counter: that variant of the layout
        path.write_text(_load(self.dbc_writer)(self.node_id, self.nodes, sync_counter=True))
        return path

    def cycle_load(self, bitrate: int, period_s: float = PERIOD_S,
                   commands: Commands = Commands.VOLTS) -> tuple[dict, str]:
        load = cia402_busload.cycle_load(bitrate, period_s, self.nodes, commands is Commands.POSITION)
        return load, cia402_busload.format_load(load)


PROFILES: dict[str, type[Profile]] = {"dbc": DbcProfile, "cia402": Cia402Profile}
DBC = DbcProfile()
