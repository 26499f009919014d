"""The CAN protocol, read from ``dbc/hilservo.dbc`` (the single source of truth), with a compiled codec.

cantools reads the DBC once at start-up; from each message's layout a small decode/encode pair is generated
as Python source and compiled, so the per-cycle path never calls cantools. ``tests/test_protocol.py`` checks
the generated codec byte for byte against cantools.
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cantools

DBC_PATH = Path(str(importlib.resources.files("hilservo.dbc").joinpath("hilservo.dbc")))


class ProtocolError(Exception):
    """The DBC does not describe a protocol the codec can compile."""


@dataclass(frozen=True)
class SignalLayout:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    raw_min: int
    raw_max: int
    choices: dict[int, str]

    @property
    def is_integer(self) -> bool:
        return self.scale == 1 and self.offset == 0


def _signal_layout(sig) -> SignalLayout:
    if sig.byte_order != "little_endian":
        raise ProtocolError(f"signal {sig.name}: only little-endian (Intel) signals are supported")
    if sig.is_float:
        raise ProtocolError(f"signal {sig.name}: IEEE float signals are not supported")
    lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    scale, offset = float(sig.scale), float(sig.offset)
    if sig.minimum is not None:
        lo = max(lo, round((sig.minimum - offset) / scale))
    if sig.maximum is not None:
        hi = min(hi, round((sig.maximum - offset) / scale))
    choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    return SignalLayout(sig.name, sig.start, sig.length, sig.is_signed, scale, offset, lo, hi, choices)


class CompiledMessage:
    """One DBC message with generated ``decode(data) -> tuple`` and ``encode_into(buf, *values)``.

    Values are physical (scaled); integer signals (scale 1, offset 0) decode to ``int``. Encoding rounds
    like cantools (``round``, ties to even) and clamps to the signal's DBC range: that clamp is the
    saturation of the +/-10 V DAC. ``encode_into`` writes into a caller-owned ``bytearray`` so a hot
    loop reuses one buffer per message.
    """

    def __init__(self, frame_id: int, name: str, length: int, signals: list[SignalLayout]):
        self.frame_id = frame_id
        self.name = name
        self.length = length
        self.signals = tuple(signals)
        self.signal_names = tuple(s.name for s in signals)
        self.decode: Callable[[bytes | bytearray], tuple] = self._generate_decoder()
        self.encode_into: Callable[..., bytearray] = self._generate_encoder()

    def encode(self, *values) -> bytes:
        return bytes(self.encode_into(bytearray(self.length), *values))

    def decode_dict(self, data: bytes) -> dict:
        return dict(zip(self.signal_names, self.decode(data)))

    def _generate_decoder(self):
        lines = ["def decode(data, _fb=int.from_bytes):", "    r = _fb(data, 'little')"]
        outs = []
        for i, s in enumerate(self.signals):
            mask = (1 << s.length) - 1
            lines.append(f"    v{i} = (r >> {s.start}) & {mask:#x}")
            if s.signed:
                lines.append(f"    if v{i} & {1 << (s.length - 1):#x}: v{i} -= {1 << s.length:#x}")
            outs.append(f"v{i}" if s.is_integer else f"v{i} * {s.scale!r} + {s.offset!r}")
        lines.append(f"    return ({', '.join(outs)},)")
        return self._compile(lines, "decode")

    def _generate_encoder(self):
        args = ", ".join(f"p{i}" for i in range(len(self.signals)))
        lines = [f"def encode_into(buf, {args}):", "    r = 0"]
        for i, s in enumerate(self.signals):
            if s.is_integer:
                lines.append(f"    v = int(p{i})")
            else:
                lines.append(f"    v = round((p{i} - {s.offset!r}) / {s.scale!r})")
            lines.append(f"    if v < {s.raw_min}: v = {s.raw_min}")
            lines.append(f"    elif v > {s.raw_max}: v = {s.raw_max}")
            lines.append(f"    r |= (v & {(1 << s.length) - 1:#x}) << {s.start}")
        lines.append(f"    buf[:] = r.to_bytes({self.length}, 'little')")
        lines.append("    return buf")
        return self._compile(lines, "encode_into")

    def _compile(self, lines: list[str], fname: str):
        namespace: dict = {}
        exec(compile("\n".join(lines), f"<hilservo codec {self.name}.{fname}>", "exec"), namespace)
        return namespace[fname]

    def quantise(self, index: int, value: float) -> float:
        """The physical value a signal actually carries once encoded (rounding and clamping)."""
        s = self.signals[index]
        raw = round((value - s.offset) / s.scale)
        raw = min(max(raw, s.raw_min), s.raw_max)
        return raw * s.scale + s.offset


class Protocol:
    """All messages of the DBC, compiled, with the frame IDs and value tables as attributes."""

    def __init__(self, dbc_path: Path | str = DBC_PATH):
        try:
            self.db = cantools.database.load_file(str(dbc_path))
        except Exception as exc:  # cantools raises many types for a bad file
            raise ProtocolError(f"cannot load DBC {dbc_path}: {exc}") from None
        self.dbc_path = Path(dbc_path)
        self.messages: dict[str, CompiledMessage] = {}
        for m in self.db.messages:  # type: ignore[union-attr]  # a .dbc loads as a CAN database
            if m.is_extended_frame or m.is_fd:
                raise ProtocolError(f"message {m.name}: only classic CAN with 11-bit IDs is supported")
            self.messages[m.name] = CompiledMessage(
                m.frame_id, m.name, m.length, [_signal_layout(s) for s in m.signals]
            )
        self.by_id = {m.frame_id: m for m in self.messages.values()}
        need = ("SYNC", "ENCODER", "DAC_COMMAND", "DRIVE_STATE", "EMERGENCY", "CONTROL_COMMAND")
        missing = [n for n in need if n not in self.messages]
        if missing:
            raise ProtocolError(f"DBC {dbc_path} lacks messages {missing}")
        self.sync = self.messages["SYNC"]
        self.encoder = self.messages["ENCODER"]
        self.dac = self.messages["DAC_COMMAND"]
        self.drive_state = self.messages["DRIVE_STATE"]
        self.emergency = self.messages["EMERGENCY"]
        self.control_command = self.messages["CONTROL_COMMAND"]
        self.states = self._table(self.drive_state, "state")
        self.fault_reasons = self._table(self.drive_state, "fault_reason")
        self.commands = self._table(self.control_command, "command")
        self.counter_modulo = 1 << self.sync.signals[0].length
        self.dac_lsb_v = self.dac.signals[1].scale

    @staticmethod
    def _table(msg: CompiledMessage, signal: str) -> dict[str, int]:
        sig = msg.signals[msg.signal_names.index(signal)]
        return {name: value for value, name in sig.choices.items()}

    def state_name(self, value: int) -> str:
        return self.drive_state.signals[0].choices.get(value, f"UNKNOWN_{value}")

    def reason_name(self, value: int) -> str:
        return self.drive_state.signals[1].choices.get(value, f"UNKNOWN_{value}")


_DEFAULT: Protocol | None = None


def default_protocol() -> Protocol:
    """The packaged DBC, loaded once per process."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Protocol()
    return _DEFAULT
