"""The emulated drive's own cascade (CSP, CSV), pure, on the drive model at 1 ms: a 1000-count ramp ends
where it should, the velocity loop holds a speed, the integrator does not wind up, and the EDS's default
gains are the loop's."""

import dataclasses

import canopen
import pytest

from firmware_sim.drive import Drive
from firmware_sim.scenario import default_scenario
from firmware_sim.servo_loop import AMPLIFIER_LIMIT_V, ServoGains, ServoLoop
from hilservo.shared.cia402 import objects as o
from hilservo.shared.cia402.eds import eds_path
from hilservo.shared.codes import CMD_ENABLE

T = 0.001


def _run(targets, mode="position", gains=None):
    sc = dataclasses.replace(default_scenario(), period_s=T)
    d = Drive(sc, counter_modulo=240)
    d.on_command(CMD_ENABLE, 0.0)
    loop = ServoLoop(gains or ServoGains(), sc.encoder_resolution_m[0], T)
    counts, commands = [], []
    for k, target in enumerate(targets):
        cx, _ = d.on_sync(k % 240, k * T)
        u = loop.position_step(cx, target) if mode == "position" else loop.velocity_step(cx, target)
        d.on_dac(k % 240, u, 0.0, k * T + 5e-5, 5e-5)
        counts.append(cx)
        commands.append(u)
    return counts, commands, loop


def test_a_1000_count_ramp_ends_on_its_target():
    counts, _, loop = _run([min(k, 1000) for k in range(2500)])  # 1 mm/s for 1 s, then hold
    assert counts[-1] == 1000
    assert max(abs(min(k, 1000) - c) for k, c in enumerate(counts)) <= 8  # following error on the way


def test_the_velocity_loop_holds_a_speed():
    counts, _, loop = _run([20_000] * 1500, mode="velocity")  # 20 mm/s
    speed = (counts[-1] - counts[-501]) / 0.5
    assert speed == pytest.approx(20_000, rel=0.01)


def test_a_target_out_of_reach_saturates_without_winding_up():
    _, commands, loop = _run([10**9] * 200)
    assert max(abs(u) for u in commands) == AMPLIFIER_LIMIT_V
    assert abs(loop.integral) < 1e-3  # held while saturated


def test_the_eds_default_gains_are_the_loops():
    od = canopen.import_od(str(eds_path(1)))
    subs = [od[o.SERVO_GAINS][s].default for s in (o.SERVO_KP, o.SERVO_KV, o.SERVO_TI, o.SERVO_VFF)]
    assert ServoGains.from_object(*subs) == ServoGains()


def test_a_scenario_sets_the_drives_loops():
    from firmware_sim.scenario import builtin_scenario_path, parse_scenario
    from hilservo.shared.schema import load_toml

    data = load_toml(builtin_scenario_path())
    data["drive"].update(servo_position_gain_per_s=80.0, servo_integral_time_s=0.0)
    sc = parse_scenario(data)
    assert ServoGains(*sc.servo_gains) == ServoGains(80.0, 150.0, 0.0, 1.0)
    assert ServoGains(*sc.servo_gains).to_object() == (800, 150, 0, 1000)
