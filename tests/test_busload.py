import json
import subprocess
import sys

from hilservo.shared.busload import cycle_load, worst_case_bits
from hilservo.shared.protocol import default_protocol


def test_worst_case_frame_lengths_are_canbusloads():
    # can-utils canframelen.c, CFL_WORSTCASE: 55 + 10 * len (SFF), 80 + 10 * len (EFF)
    assert worst_case_bits(0) == 55
    assert worst_case_bits(8) == 135
    assert worst_case_bits(8, extended=True) == 160


def test_cycle_fits_75_percent_of_1_mbit():
    load = cycle_load(default_protocol(), 1_000_000)
    assert load["cyclic_bits"] == 65 + 125 + 105
    assert load["cyclic_load"] == 295 / 400
    assert load["within_budget"]
    assert load["peak_cycle_load"] < 1.0  # a heartbeat fits in the idle time of a cycle


def test_busload_cli_json_and_verdict():
    out = subprocess.run([sys.executable, "-m", "hilservo", "busload", "--json"], capture_output=True, text=True)
    assert out.returncode == 0
    assert json.loads(out.stdout)["cyclic_load"] <= 0.75
    slow = subprocess.run([sys.executable, "-m", "hilservo", "busload", "--bitrate", "500000"],
                          capture_output=True, text=True)
    assert slow.returncode == 1 and "OVER" in slow.stdout
