"""The cyclic PDOs as precompiled ``struct`` codecs, derived from a PDO's mapping entries.

A mapping entry (0x1600-0x1A0x sub 1..8) is ``index << 16 | sub << 8 | bits``; the object dictionary says
whether the object is signed. The per-cycle path packs and unpacks with the ``struct.Struct`` built once
when the mapping is read (the ``canopen`` library's PDO path costs about 9 us a cycle, struct 0.2 us).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

SIGNED_TYPES = {0x2, 0x3, 0x4}  # INTEGER8/16/32
FORMATS = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I", (32, True): "i"}


class MappingError(ValueError):
    """A PDO mapping the codec cannot pack (not whole bytes of 8, 16 or 32 bits, or over 8 bytes)."""


@dataclass(frozen=True)
class PdoCodec:
    cob_id: int
    objects: tuple[tuple[int, int], ...]  # (index, sub) per mapped object, in order
    codec: struct.Struct

    @property
    def length(self) -> int:
        return self.codec.size

    def index_of(self, index: int, sub: int = 0) -> int:
        return self.objects.index((index, sub))


def entry(index: int, bits: int, sub: int = 0) -> int:
    return (index << 16) | (sub << 8) | bits


def build(cob_id: int, entries: list[int], signed_of) -> PdoCodec:
    """``signed_of(index, sub) -> bool`` tells the signedness (from the object dictionary)."""
    fmt, objs = "<", []
    for e in entries:
        index, sub, bits = e >> 16, (e >> 8) & 0xFF, e & 0xFF
        key = (bits, bool(signed_of(index, sub)))
        if key not in FORMATS:
            raise MappingError(f"PDO 0x{cob_id:03X}: object 0x{index:04X}:{sub} of {bits} bits cannot be mapped")
        fmt += FORMATS[key]
        objs.append((index, sub))
    codec = struct.Struct(fmt)
    if codec.size > 8:
        raise MappingError(f"PDO 0x{cob_id:03X}: {codec.size} bytes mapped (a CAN frame carries 8)")
    return PdoCodec(cob_id, tuple(objs), codec)


def signed_in(od):
    """``signed_of`` for a ``canopen`` object dictionary."""
    def signed_of(index: int, sub: int) -> bool:
        obj = od[index]
        if not hasattr(obj, "data_type"):
            obj = obj[sub]
        return obj.data_type in SIGNED_TYPES
    return signed_of
