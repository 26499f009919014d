"""Protocol profiles: what the controller and the drive speak on the bus, one class each in ``PROFILES``.

- ``dbc`` (default): the frames of ``dbc/hilservo.dbc``, the emulator or a drive whose firmware implements
  that DBC;
- ``cia402``: a CANopen CiA 402 drive in cyclic synchronous torque, the emulator with ``--profile cia402``
  or an off-the-shelf servo drive.

A profile names each side's implementation as python-can names its interfaces (module, class), imported
only when that side asks: the controller's link (``link``) and the emulator's node (``node``). So the
emulated drive, which imports this module, never imports the controller's side.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar


def _load(target: tuple[str, str]) -> Any:
    module, name = target
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class Profile:
    """A protocol profile and its options; ``parse`` builds one from its name."""

    name: ClassVar[str]
    link_class: ClassVar[tuple[str, str]]  # the controller's Link (hilservo.loop.link)
    node_class: ClassVar[tuple[str, str]]  # the emulator's node (firmware_sim)
    node_id: int = 1
    volts_at_rated: float = 10.0  # cia402: amplifier volts at 1000 per mille of rated torque
    nodes: tuple[int, ...] = ()  # cia402: one single-axis node per axis (x, y) instead of node_id's two axes

    def __post_init__(self) -> None:
        if type(self) is Profile:
            raise TypeError("Profile is the base of the profiles: use Profile.parse(name) or one of PROFILES")

    @staticmethod
    def parse(name: str, node_id: int = 1, volts_at_rated: float = 10.0, nodes: tuple[int, ...] = ()) -> Profile:
        if name not in PROFILES:
            raise ValueError(f"unknown profile {name!r} (choose {', '.join(PROFILES)})")
        return PROFILES[name](node_id, volts_at_rated, tuple(nodes))

    def link(self, bus, enc_timeout_s: float, spin: bool, period_s: float = 0.0004, commands: str = "volts"):
        """The controller's link to a drive of this profile on ``bus``, cycling every ``period_s``, for laws
        whose commands are ``commands`` ("volts", or "position": the drive's own loop)."""
        raise NotImplementedError

    def check_commands(self, commands: str) -> None:
        """ValueError in one line if this profile cannot carry the laws' ``commands``."""
        if commands != "volts":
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
        return {"name": self.name}

    def cycle_load(self, bitrate: int, period_s: float = 0.0004, commands: str = "volts") -> tuple[dict, str]:
        """The worst-case bus load of one cycle at ``bitrate``, and its printout."""
        raise NotImplementedError

    def check_bus_load(self, bitrate: int, period_s: float, commands: str = "volts") -> None:
        """ValueError in one line (with the shortest period that fits) if the layout does not fit."""
        from hilservo.bus.busload import check_fits

        what = f"the {self.label} layout" + (f" for {commands} commands" if commands != "volts" else "")
        check_fits(self.cycle_load(bitrate, period_s, commands)[0], what)

    def state_command(self, bus, which: str) -> bool:
        """``estop``, ``reset`` or ``disable`` from any terminal; True once the drive confirmed it."""
        raise NotImplementedError


@dataclass(frozen=True)
class DbcProfile(Profile):
    name: ClassVar[str] = "dbc"
    link_class: ClassVar[tuple[str, str]] = ("hilservo.loop.dbc_link", "DbcLink")
    node_class: ClassVar[tuple[str, str]] = ("firmware_sim.node", "DriveNode")

    def link(self, bus, enc_timeout_s: float, spin: bool, period_s: float = 0.0004, commands: str = "volts"):
        from hilservo.bus.protocol import default_protocol

        self.check_commands(commands)
        return _load(self.link_class)(bus, default_protocol(), enc_timeout_s, spin=spin, period_s=period_s)

    def cycle_load(self, bitrate: int, period_s: float = 0.0004, commands: str = "volts") -> tuple[dict, str]:
        from hilservo.bus import busload
        from hilservo.bus.protocol import default_protocol

        load = busload.cycle_load(default_protocol(), bitrate, period_s)
        return load, busload.format_load(load)

    def state_command(self, bus, which: str) -> bool:
        from hilservo.bus import codes

        command, want = {"estop": (codes.CMD_ESTOP, codes.FAULT), "reset": (codes.CMD_FAULT_RESET, codes.DISABLED),
                         "disable": (codes.CMD_DISABLE, codes.DISABLED)}[which]
        return self.link(bus, 0.1, False).wait_state(want, 1.0, resend=command)


@dataclass(frozen=True)
class Cia402Profile(Profile):
    name: ClassVar[str] = "cia402"
    link_class: ClassVar[tuple[str, str]] = ("hilservo.cia402.link", "Cia402Link")
    node_class: ClassVar[tuple[str, str]] = ("firmware_sim.cia402_node", "Cia402Node")

    def link(self, bus, enc_timeout_s: float, spin: bool, period_s: float = 0.0004, commands: str = "volts"):
        self.check_commands(commands)
        return _load(self.link_class)(bus, self.node_id, enc_timeout_s, spin, self.volts_at_rated,
                                      nodes=self.nodes, period_s=period_s, commands=commands)

    def check_commands(self, commands: str) -> None:
        if commands == "position" and not self.nodes:
            raise ValueError("csp over the dual-axis node: its TPDO1 has no room for the torques it would "
                             "report; use one node per axis (--nodes X,Y)")
        if commands not in ("volts", "position"):
            super().check_commands(commands)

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
        from hilservo.cia402.objects import per_mille_to_volts, volts_to_per_mille

        scale = self.volts_at_rated
        return lambda ux, uy: (per_mille_to_volts(volts_to_per_mille(ux, scale), scale),
                               per_mille_to_volts(volts_to_per_mille(uy, scale), scale))

    def drive_args(self) -> list[str]:
        nodes = ["--nodes", ",".join(map(str, self.nodes))] if self.nodes else ["--node-id", str(self.node_id)]
        return ["--profile", self.name, *nodes, "--torque-scale-v", repr(self.volts_at_rated)]

    def describe(self) -> dict:
        where = {"nodes": list(self.nodes)} if self.nodes else {"node_id": self.node_id}
        return {"name": self.name, **where, "volts_at_rated_torque": self.volts_at_rated}

    def cycle_load(self, bitrate: int, period_s: float = 0.0004, commands: str = "volts") -> tuple[dict, str]:
        from hilservo.cia402 import busload

        load = busload.cycle_load(bitrate, period_s, self.nodes, commands == "position")
        return load, busload.format_load(load)

    def state_command(self, bus, which: str) -> bool:
        from hilservo.cia402.controlwords import state_command

        return state_command(bus, self.node_id, which, nodes=self.nodes)


PROFILES: dict[str, type[Profile]] = {"dbc": DbcProfile, "cia402": Cia402Profile}
DBC = DbcProfile()
