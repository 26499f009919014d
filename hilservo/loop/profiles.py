"""Protocol profiles: what the controller and the drive speak on the bus, behind the one link interface the
cycle loop uses (``start``, ``sync``, ``command``, ``stop``; see ``hilservo.loop.links``).

- ``dbc`` (default): the frames of ``dbc/hilservo.dbc`` (``BusLink``), the emulator or a drive whose firmware
  implements that DBC;
- ``cia402``: a CANopen CiA 402 drive in cyclic synchronous torque (``hilservo.cia402.link.Cia402Link``),
  the emulator with ``--profile cia402`` or an off-the-shelf servo drive.
"""

from __future__ import annotations

from dataclasses import dataclass

PROFILES = ("dbc", "cia402")


@dataclass(frozen=True)
class Profile:
    name: str = "dbc"
    node_id: int = 1
    volts_at_rated: float = 10.0  # cia402: amplifier volts at 1000 per mille of rated torque

    def link(self, bus, enc_timeout_s: float, spin: bool):
        if self.name == "cia402":
            from hilservo.cia402.link import Cia402Link

            return Cia402Link(bus, self.node_id, enc_timeout_s, spin, self.volts_at_rated)
        from hilservo.loop.links import BusLink
        from hilservo.bus.protocol import default_protocol

        return BusLink(bus, default_protocol(), enc_timeout_s, spin=spin)

    def quantiser(self):
        """The command resolution of the profile for a direct run (None: the DBC's DAC codec)."""
        if self.name == "dbc":
            return None
        from hilservo.cia402.objects import per_mille_to_volts, volts_to_per_mille

        scale = self.volts_at_rated
        return lambda ux, uy: (per_mille_to_volts(volts_to_per_mille(ux, scale), scale),
                               per_mille_to_volts(volts_to_per_mille(uy, scale), scale))

    def drive_args(self) -> list[str]:
        """firmware-sim's arguments for this profile."""
        if self.name == "dbc":
            return []
        return ["--profile", self.name, "--node-id", str(self.node_id), "--torque-scale-v", repr(self.volts_at_rated)]

    def describe(self) -> dict:
        return {"name": self.name} if self.name == "dbc" else {"name": self.name, "node_id": self.node_id,
                                                               "volts_at_rated_torque": self.volts_at_rated}


DBC = Profile()
