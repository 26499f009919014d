"""Frames with unknown IDs, wrong lengths, odd flags or random payloads: counted and ignored, never a crash."""

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.drive import ENABLED, Drive
from firmware_sim.node import DriveNode
from firmware_sim.scenario import default_scenario
from hilservo.loop.dbc_link import DbcLink
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol

P = default_protocol()


class NullBus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def node():
    n = DriveNode(NullBus(), P, Drive(default_scenario()), Pacing.LOCKSTEP)
    n.drive.on_command(1, 0.0)
    return n


def msg(fid, data, **kw):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=kw.pop("ext", False), **kw)


def test_drive_counts_unknown_ids_and_wrong_lengths():
    n = node()
    n.handle(msg(0x123, b"\x00"), 0.0)
    n.handle(msg(P.sync.frame_id, b"\x00\x00"), 0.0)  # SYNC is 1 byte
    n.handle(msg(P.dac.frame_id, b"\x00" * 4), 0.0)  # DAC_COMMAND is 5
    n.handle(msg(P.sync.frame_id, b"\x00", ext=True), 0.0)  # same number, 29-bit: another frame
    n.handle(msg(P.sync.frame_id, b"", is_remote_frame=True, dlc=1), 0.0)
    assert n.counters["unknown_ids"] == 3
    assert n.counters["wrong_lengths"] == 2
    assert n.drive.cycles == 0 and n.bus.sent == []  # none of them did anything
    assert n.drive.state == ENABLED


@settings(max_examples=400, deadline=None)
@given(fid=st.integers(0, 0x7FF), data=st.binary(max_size=8), ext=st.booleans())
def test_random_frames_never_crash_the_drive(fid, data, ext):
    n = node()
    n.handle(msg(fid, data, ext=ext), 0.0)
    assert n.drive.state in (0, 1, 2)


@settings(max_examples=200, deadline=None)
@given(noise=st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=20))
def test_noise_between_cycles_does_not_change_the_control(noise):
    """The same commands with random non-protocol frames in between give the same table motion."""
    def run(with_noise):
        n = node()
        for k in range(20):
            n.handle(msg(P.sync.frame_id, bytes([k])), 0.0)
            if with_noise:
                for fid, data in noise:
                    if (fid in P.by_id and len(data) == P.by_id[fid].length) or fid in n.own_ids:
                        continue  # a well-formed protocol frame is not noise; one with our IDs is foreign
                    n.handle(msg(fid, data), 0.0)
            n.handle(msg(P.dac.frame_id, P.dac.encode(k, 1.0, -1.0)), 0.0)
        return n.drive.axes[0].x, n.drive.axes[1].x, n.drive.state
    assert run(True) == run(False)


class ListBus:
    def __init__(self, frames):
        self.frames = list(frames)

    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return self.frames.pop(0) if self.frames else None


def test_controller_link_skips_garbage_and_stale_encoders():
    good = msg(P.encoder.frame_id, P.encoder.encode(3, 10, -20))
    frames = [msg(0x555, b"\x01"), msg(P.encoder.frame_id, b"\x00" * 3),
              msg(P.encoder.frame_id, P.encoder.encode(2, 1, 1)),  # stale counter
              good]
    link = DbcLink(ListBus(frames), P, 0.5)
    assert link.sync(3) == (10, -20)
    assert link.counters["unknown_ids"] == 1
    assert link.counters["wrong_lengths"] == 1
    assert link.counters["stale_encoder"] == 1


def test_drive_enabled_stays_enabled_under_garbage():
    n = node()
    for fid in range(0, 0x800, 7):
        if fid not in n.own_ids:  # those are another node speaking as this one: tests/test_own_frames.py
            n.handle(msg(fid, b"\xff" * 8), 0.0)
    assert n.drive.state == ENABLED


def test_a_fuzz_kind_or_profile_it_cannot_make_is_refused_at_the_call_not_in_the_thrower():
    """``fuzz.frames`` refuses before the stream's first frame, so a ``Sprayer`` built with it fails in the
    caller, not later in its own thread."""
    import random

    import pytest

    from hilservo.shared.profiles import Profile
    from hilservo.shared.transport import LOCAL_GROUP, BusSpec
    from hilservo.verify import fuzz

    with pytest.raises(ValueError, match=r"unknown kind 'nope' \(choose random, spoof-dac, spoof-heard"):
        fuzz.frames("nope", random.Random(1))
    cia402 = Profile.parse("cia402", nodes=(1, 2))
    with pytest.raises(ValueError, match="spoof-heard speaks the DBC profile"):
        fuzz.Sprayer(BusSpec("hilservo_udp", LOCAL_GROUP, {"port": 43131}), "spoof-heard", 100.0, profile=cia402)
    m = next(fuzz.frames("spoof-dac", random.Random(1)))
    assert m.arbitration_id == P.dac.frame_id and P.dac.decode(bytes(m.data))[1:] == (5.0, 5.0)
