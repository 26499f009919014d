"""The bus log under a keep policy (``hilservo.bus.kept_log``): the head, the last seconds and the segments
around each event stay on disk, whole and in order, as python-can reads them; the rest is deleted and
listed; a run's readers (its export) read the segments as one log."""

import json
import subprocess
import sys
import time

import can
import pytest

from hilservo.analysis.keep import KeepRecent, parse_keep
from hilservo.bus.kept_log import MANIFEST, KeptBusLog, log_files, read_manifest, segments
from hilservo.shared.segments import JUDGED_FILE

SYNC, ENCODER = 0x080, 0x181


def _frames(n_cycles, t0=1000.0, period=0.001):
    for k in range(n_cycles):
        t = t0 + k * period
        yield can.Message(timestamp=t, arbitration_id=SYNC, data=[k & 0xFF], is_extended_id=False)
        yield can.Message(timestamp=t + period / 4, arbitration_id=ENCODER, data=k.to_bytes(4, "little"),
                          is_extended_id=False)


def _read(paths):
    return [(round(m.timestamp, 6), m.arbitration_id, bytes(m.data)) for p in paths for m in can.LogReader(str(p))]


def test_the_head_the_last_seconds_and_the_events_stay_whole_and_the_rest_goes(tmp_path):
    # 10 s of a 1 ms cycle in 0.5 s segments; an event at cycles 5000-5010, 0.1 s either side
    (tmp_path / "events.csv").write_text("first_cycle,last_cycle,t_s,kinds,kept\n"
                                         "5000,5010,5.0,burst,1\n7200,7201,7.2,excursion,0\n")
    (tmp_path / JUDGED_FILE).write_text("1000000\n")  # the keeper has judged every cycle
    log = KeptBusLog(tmp_path / "bus.log", head_s=1.0, last_s=2.0, around_s=0.1, period_s=0.001, sync_id=SYNC,
                     segment_s=0.5, channel="vcan0")
    sent = list(_frames(10_000))
    for msg in sent:
        log.on_message_received(msg)
    log.stop()
    rows = read_manifest(tmp_path)
    kinds = [r["kept"] for r in rows]
    assert [int(r["index"]) for r in rows] == list(range(20))  # every segment listed, in order
    assert kinds[:2] == ["head", "head"] and kinds[9:11] == ["event", "event"]  # cycles 4500-5500
    assert kinds[14:] == ["last"] * 6 and set(kinds[2:9] + kinds[11:14]) == {"dropped"}  # the event not kept: no pin
    on_disk = [p.name for p in segments(tmp_path)]
    assert on_disk == [r["file"] for r in rows if r["kept"] != "dropped"] and on_disk[-1] == "bus.log"
    # each kept segment holds exactly its span of the frames sent, in order, as python-can reads candump
    expected = [(round(m.timestamp, 6), m.arbitration_id, bytes(m.data)) for m in sent]
    got = _read(segments(tmp_path))
    kept_spans = [(int(r["first_cycle"]), int(r["end_cycle"])) for r in rows if r["kept"] != "dropped"]
    assert got == [f for a, b in kept_spans for f in expected[2 * a:2 * b]]
    assert log.report() == {"policy": "recent", "segment_s": 0.5, "segments": 20, "dropped_segments": 10,
                            "frames_on_disk": len(got)}
    assert log_files(tmp_path / "bus.log") == segments(tmp_path)


def test_the_ring_waits_for_the_keepers_judgement_and_then_keeps_what_an_event_meets(tmp_path):
    """The keeper lists an event only once no later cycle can join it; a segment the ring leaves stays
    until the keeper says every event that could meet it is listed (``events.judged``)."""
    log = KeptBusLog(tmp_path / "bus.log", head_s=0.0, last_s=1.0, around_s=0.0, period_s=0.001, sync_id=SYNC,
                     segment_s=0.5, channel="vcan0")
    for i, msg in enumerate(_frames(4000)):
        if i == 2 * 2500:  # 2.5 s in, a second after the ring would have let segment 0 go: the event listed
            (tmp_path / "events.csv").write_text("first_cycle,last_cycle,t_s,kinds,kept\n100,100,0.1,burst,1\n")
            (tmp_path / JUDGED_FILE).write_text("2400\n")
        if i == 2 * 2000:
            assert not read_manifest(tmp_path)  # nothing judged yet: nothing decided, nothing deleted
        log.on_message_received(msg)
    log.stop()
    kinds = [r["kept"] for r in read_manifest(tmp_path)]
    assert kinds[:4] == ["event", "dropped", "dropped", "dropped"] and set(kinds[4:]) == {"last"}, kinds


def test_a_keep_policy_names_the_bus_logs_segment_and_refuses_a_bad_one():
    assert parse_keep("recent,segment=2").segment_s == 2.0 and KeepRecent().describe()["segment_s"] == 10.0
    with pytest.raises(Exception, match="segment > 0"):
        parse_keep("recent,segment=0")


def test_the_recorder_keeps_its_log_as_the_run_does_and_loses_no_frame_it_keeps(local_bus, tmp_path):
    """``python -m hilservo.bus.recorder --keep``: the frames it heard are on disk or in a segment listed
    as dropped, every kept segment whole (the frames carry their number)."""
    policy = {**KeepRecent(last_s=0.6, head_s=0.3, around_s=0.0, segment_s=0.2).describe()}
    (tmp_path / JUDGED_FILE).write_text("1000000\n")  # a keeper that judged every cycle, none an event
    rec = subprocess.Popen([sys.executable, "-m", "hilservo.bus.recorder", "--out", str(tmp_path / "bus.log"),
                            "--keep", json.dumps(policy), "--period-s", "0.001", *local_bus.cli_args()],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert rec.stdout.readline().startswith("hilservo-recorder: ready")
    bus = can.Bus(interface=local_bus.interface, channel=local_bus.channel, **local_bus.options)
    n = 3000
    try:
        for k in range(n):  # 3 s: about 15 segments of 0.2 s
            bus.send(can.Message(arbitration_id=SYNC, data=k.to_bytes(4, "little"), is_extended_id=False))
            time.sleep(0.001)
    finally:
        bus.shutdown()
    time.sleep(0.3)
    rec.terminate()
    out, err = rec.communicate(timeout=30)
    report = json.loads(out.strip().splitlines()[-1].split("stopped ", 1)[1])
    assert rec.returncode == 0 and report["frames"] == n and report["kernel_drops"] == 0, (report, err)
    rows = read_manifest(tmp_path)
    kept = [r for r in rows if r["kept"] != "dropped"]
    assert rows[0]["kept"] == "head" and rows[-1]["kept"] == "last" and report["kept"]["dropped_segments"] >= 1
    numbers = [int.from_bytes(m.data, "little") for p in segments(tmp_path) for m in can.LogReader(str(p))]
    assert len(numbers) == report["kept"]["frames_on_disk"] == sum(int(r["rows"]) for r in kept)
    spans, at = [], 0
    for r in kept:  # each kept segment: consecutive numbers, from its first SYNC on
        part = numbers[at:at + int(r["rows"])]
        assert part == list(range(int(r["first_cycle"]), int(r["end_cycle"]))), r
        spans.append(part)
        at += len(part)
    assert (tmp_path / MANIFEST).exists() and sum(int(r["rows"]) for r in rows) == n


def test_a_log_into_a_folder_with_an_earlier_kept_log_has_none_of_its_segments(tmp_path):
    log = KeptBusLog(tmp_path / "bus.log", head_s=0.0, last_s=5.0, around_s=0.0, period_s=0.001, sync_id=SYNC,
                     segment_s=0.5, channel="vcan0")
    (tmp_path / JUDGED_FILE).write_text("1000000\n")
    for msg in _frames(3000):
        log.on_message_received(msg)
    log.stop()
    later = KeptBusLog(tmp_path / "bus.log", head_s=0.0, last_s=5.0, around_s=0.0, period_s=0.001, sync_id=SYNC,
                       segment_s=10.0, channel="vcan0")
    for msg in _frames(100):
        later.on_message_received(msg)
    later.stop()
    assert segments(tmp_path) == [tmp_path / "bus.log"] and len(_read(segments(tmp_path))) == 200
