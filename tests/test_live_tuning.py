"""ARC's K and Gamma changed during a run (hilservo.loop.live_tuning): at a cycle boundary, within bounds,
kept with their cycle; nothing changes before that cycle, and a law without them takes no change."""

import numpy as np
import pytest

from hilservo.loop import live_tuning
from hilservo.loop.cycle import run_cycles
from hilservo.loop.direct_link import DirectLink
from hilservo.loop.signal_log import INDEX, SignalLog
from hilservo.rig.experiment import ControllerConfig, build_controller, paper_circle


class PostingLink(DirectLink):
    """The in-process drive, with a tuner posting a change while cycle ``at`` is being answered."""

    def __init__(self, *args, folder=None, at=None, values=None):
        super().__init__(*args)
        self.folder, self.at, self.values, self.calls = folder, at, values, 0

    def sync(self, counter, timeout_s):
        if self.calls == self.at:
            box = live_tuning.Box(self.folder)
            box.post(*self.values)
            box.close()
        self.calls += 1
        return super().sync(counter, timeout_s)


def direct_arc(tmp_path, name, at=None, values=None):
    from firmware_sim.drive import Drive
    from firmware_sim.scenario import default_scenario
    from hilservo.shared.protocol import default_protocol

    scenario, traj = default_scenario(), paper_circle()
    ctl = build_controller(ControllerConfig(name="arc"), traj)
    folder = tmp_path / name
    folder.mkdir()
    tuner = live_tuning.LiveTuning.for_laws(folder, ctl.laws, traj.period_s)
    link = PostingLink(Drive(scenario), default_protocol(), traj.period_s, scenario.lockstep_command_delay_s,
                       None, None, folder=folder, at=at, values=values)
    log = SignalLog(traj.cycles)
    result = run_cycles(ctl, traj, link, log, ctrl_c=False, tuner=tuner)
    box = live_tuning.in_effect(folder)
    tuner.close()
    return result, log.data[: log.rows_written].copy(), ctl, box


def test_a_change_takes_effect_at_the_next_cycle_and_not_before(tmp_path):
    plain, before, ctl0, _ = direct_arc(tmp_path, "plain")
    tuned, after, ctl, box = direct_arc(tmp_path, "tuned", at=1500, values=(480.0, 8000.0))
    assert plain.completed and tuned.completed and plain.tuning == []
    assert tuned.tuning == [{"cycle": 1501, "t_s": 1501 * 0.0004, "k_per_j": 480.0, "gamma_per_j": 8000.0,
                             "status": "applied"}]
    u = [INDEX["u_x_v"], INDEX["u_y_v"]]
    assert np.array_equal(before[:1501, u], after[:1501, u])  # bit for bit, up to the cycle it took effect
    assert not np.array_equal(before[1501:1503, u], after[1501:1503, u])
    for law0, law in zip(ctl0.laws, ctl.laws):
        assert law.k == pytest.approx(480.0 * law.gain_reference_j) and law.k > 1.3 * law0.k
        assert law.gamma == pytest.approx(8000.0 * law.gain_reference_j)
    assert box["k_per_j"] == 480.0 and box["last_cycle"] == 1501 and box["last_request"] == 1


def test_values_outside_the_bounds_are_refused_by_the_controller_too(tmp_path):
    tuned, _, ctl, box = direct_arc(tmp_path, "bad", at=100, values=(1e6, float("nan")))
    assert tuned.completed and tuned.tuning[0]["status"].startswith("refused: k_per_j = 1e+06 outside [25, 500]")
    assert box["k_per_j"] == pytest.approx(350.0) and box["gamma_per_j"] == pytest.approx(5000.0)
    assert [law.k / law.gain_reference_j for law in ctl.laws] == pytest.approx([350.0, 350.0])


def test_a_law_without_k_and_gamma_takes_no_change(tmp_path):
    ctl = build_controller(ControllerConfig(name="pd"), paper_circle())
    assert live_tuning.LiveTuning.for_laws(tmp_path, ctl.laws, 0.0004) is None
    with pytest.raises(live_tuning.TuningUnavailable, match="takes no live changes"):
        live_tuning.request(tmp_path, 500.0, 5000.0)
    assert live_tuning.in_effect(tmp_path) is None


def test_the_check_each_cycle_allocates_nothing(tmp_path):
    """The loop's per-cycle look at the box: one word of a mapping, a small int, no object made."""
    import tracemalloc

    ctl = build_controller(ControllerConfig(name="arc"), paper_circle())
    tuner = live_tuning.LiveTuning.for_laws(tmp_path, ctl.laws, 0.0004)
    box = live_tuning.Box(tmp_path)
    for _ in range(3):  # a few changes first: the request number stays within the small ints CPython keeps
        box.post(400.0, 5000.0)
        tuner.apply(0)
    changed = 0
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(100_000):
        if tuner.seq[0] != tuner.seen:
            changed += 1
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    box.close()
    tuner.close()
    assert changed == 0 and grown < 1024, grown


def test_the_twin_of_a_tuned_run_replays_its_changes_at_their_cycles(tmp_path):
    """A bus run's deterministic twin (the timing verdict's reference) takes the same changes at the same
    cycles: without that, a run tuned live would be judged against a law it no longer ran."""
    from hilservo.rig.runs import run_direct_signals

    tuned, after, _, _ = direct_arc(tmp_path, "tuned", at=1500, values=(480.0, 8000.0))
    s, replayed = run_direct_signals(ControllerConfig(name="arc"), tuning=tuned.tuning)
    u = [INDEX["u_x_v"], INDEX["u_y_v"], INDEX["e_x_m"], INDEX["e_y_m"]]
    assert np.array_equal(replayed[:, u], after[:, u])
    assert s["tuning_events"] == tuned.tuning
    plain = run_direct_signals(ControllerConfig(name="arc"))[1]
    assert not np.array_equal(plain[:, u], after[:, u])


class CyclingLink(DirectLink):
    """The in-process drive, noting at each SYNC whether the box says the loop is cycling."""

    def __init__(self, *args, folder=None):
        super().__init__(*args)
        self.folder, self.seen = folder, set()

    def sync(self, counter, timeout_s):
        self.seen.add(live_tuning.in_effect(self.folder)["cycling"])
        return super().sync(counter, timeout_s)


def test_the_box_says_whether_the_loop_is_cycling_and_a_tuner_is_told_when_not(tmp_path):
    """Before the first cycle (the drive being enabled) and after the last nothing would take a change: the
    box says so, and the console refuses a change then instead of waiting for an answer that cannot come."""
    from firmware_sim.drive import Drive
    from firmware_sim.scenario import default_scenario
    from hilservo.console.server import Console, HttpError
    from hilservo.shared.protocol import default_protocol

    scenario, traj = default_scenario(), paper_circle()
    ctl = build_controller(ControllerConfig(name="arc"), traj)
    tuner = live_tuning.LiveTuning.for_laws(tmp_path, ctl.laws, traj.period_s)
    assert live_tuning.in_effect(tmp_path)["cycling"] is False

    class Run:
        name, path = "r", tmp_path

    console = Console.__new__(Console)
    console.current, console.is_running = Run, (lambda run: True)
    with pytest.raises(HttpError, match="is not cycling"):
        console.tune({"k_per_j": 400.0})
    link = CyclingLink(Drive(scenario), default_protocol(), traj.period_s, scenario.lockstep_command_delay_s,
                       None, None, folder=tmp_path)
    assert run_cycles(ctl, traj, link, SignalLog(traj.cycles), ctrl_c=False, tuner=tuner).completed
    assert link.seen == {True}
    assert live_tuning.in_effect(tmp_path)["cycling"] is False
    tuner.close()
    assert live_tuning.in_effect(tmp_path)["cycling"] is False
