"""Sweeps: specs and their one-line errors, dotted paths, the runs against single experiments, resume after a
kill, and the same results through a Dask scheduler."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hilservo.shared.schema import ConfigError
from hilservo.sweep import dotted
from hilservo.sweep.spec import Base, Param, parse_spec

WN = [100, 200, 300, 400, 500, 700, 900]
INDEX_COLUMNS = {"x_e_max_um": ("x", "e_max_um"), "y_e_max_um": ("y", "e_max_um"), "x_l2_e_um": ("x", "l2_e_um"),
                 "y_l2_e_um": ("y", "l2_e_um"), "x_l2_u_v": ("x", "l2_u_v"), "y_l2_u_v": ("y", "l2_u_v"),
                 "x_c_u": ("x", "c_u"), "y_c_u": ("y", "c_u")}


def hilservo(*args, timeout=300, **kw):
    return subprocess.run([sys.executable, "-m", "hilservo", *args], capture_output=True, text=True,
                          timeout=timeout, **kw)


def write_spec(tmp_path, body: str, name="spec.toml") -> Path:
    path = tmp_path / name
    path.write_text('schema = "hilservo-sweep/1"\n' + body)
    return path


def rows(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


WN_SPEC = f'name = "wn"\nset = 2\ncontroller = "pd"\n[grid]\n"controller.wn" = {WN}\n'


def test_pd_wn_sweep_row_at_200_is_the_experiment_command_and_shows_where_stability_is_lost(tmp_path):
    spec = write_spec(tmp_path, WN_SPEC)
    out = hilservo("sweep", str(spec), "--out", str(tmp_path / "sweep"), "--no-progress")
    assert out.returncode == 0, out.stderr
    got = rows(tmp_path / "sweep" / "results.csv")
    assert [int(r["controller.wn"]) for r in got] == WN
    exp = hilservo("experiment", "--set", "2", "--controller", "pd", "--out", str(tmp_path / "exp"))
    assert exp.returncode == 0, exp.stderr
    s = json.loads((tmp_path / "exp" / "summary.json").read_text())
    row = got[WN.index(200)]
    for col, (axis, key) in INDEX_COLUMNS.items():
        assert float(row[col]) == s["axes"][axis][key], col
    assert row["stable"] == "true" and row["verdict"] == s["stability"]["verdict"]
    assert float(row["seconds"]) == pytest.approx(s["timing"]["cycles"] * 0.0004)
    stable = [r["stable"] == "true" for r in got]
    lost = stable.index(False)  # stable up to a gain, then never again: the rows show where it is lost
    assert lost > 0 and not any(stable[lost:]), stable
    assert (tmp_path / "sweep" / "figures" / "controller.wn.png").stat().st_size > 10_000


@pytest.mark.parametrize("body,words", [
    ('set = 2\n[grid]\n"controller.wn" = [0.5]\n', "controller.wn = 0.5"),
    ('set = 2\n[grid]\n"scenario.axes.x.inertia" = [1.0]\n', "axes.x.inertia: unknown key"),
    ('set = 2\n[grid]\n"machine.j" = [1.0]\n', "'machine.j': unknown parameter path"),
    ('set = 2\n[grid]\n"events.0.force_v" = [1.0]\n', "has 0 event(s)"),
    ('set = 2\n[grid]\n"trajectory.feed_m_per_min" = [1000.0]\n', "feed_m_per_min = 1000.0: out of range"),
    ('set = 2\n[sample]\nn = 3\n[sample.params]\n"scenario.axes.both.resonance_hz" = { factor = [0.5] }\n',
     "must be [lo, hi]"),
    ('set = 9\n[grid]\n"controller.wn" = [200]\n', "set = 9: out of range"),
    ('set = 2\ncontroller = "nosuch"\n[grid]\n"controller.wn" = [200]\n', "controller 'nosuch'"),
    ('set = 2\n', "nothing to sweep"),
    ('set = 2\n[grid]\n"controller.wn" = [200, 200]\n', "repeats a value"),
])
def test_bad_specs_are_one_line_errors_naming_the_parameter(tmp_path, body, words):
    out = hilservo("sweep", str(write_spec(tmp_path, body)), "--out", str(tmp_path / "o"), timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert words in out.stderr, out.stderr
    assert not (tmp_path / "o").exists()


def test_dotted_paths_land_where_they_name():
    both = Param("scenario.axes.both.resonance_hz", ("scenario.axes.both.resonance_hz",), factor=True)
    exp = dotted.experiment(Base(set=2), {both.name: 1.25}, (both,))
    assert [a.resonance_hz for a in exp.scenario().axes] == [50.0, 50.0]
    force = Param("events.0.signal_v", ("events.0.signal_v",))
    sc = dotted.experiment(Base(set=3), {force.name: 1.5}, (force,)).scenario()
    assert next(ev.value for ev in sc.events if ev.kind == "amplifier_input") == 1.5
    tau = Param("controller.tau_s", ("controller.tau_s",))
    assert dotted.experiment(Base(set=2), {tau.name: 0.01}, (tau,)).controller_config("dob").tau_s == 0.01
    feed = Param("trajectory.feed_m_per_min", ("trajectory.feed_m_per_min",))
    t7 = dotted.experiment(Base(set=2), {feed.name: 3.5}, (feed,)).trajectory()
    assert t7.cycles > dotted.experiment(Base(set=2), {}, ()).trajectory().cycles  # half the feed: longer
    plug = Param("controller.params.gain", ("controller.params.gain",))
    assert dotted.experiment(Base(set=2), {plug.name: 3}, (plug,)).controller_config("pd").params == (("gain", 3),)


def test_identify_makes_the_controllers_model_the_swept_machine():
    j = Param("j", ("scenario.axes.both.inertia_v_per_m_s2", "scenario.axes.both.stiction_v"), factor=True)
    exp = dotted.experiment(Base(set=2), {"j": 1.2}, (j,))
    base = dotted.experiment(Base(set=2), {}, ())
    machine = exp.scenario().axes
    ident = exp.controller_config("arc", identify=True)
    assert ident.nominal[0][0] == machine[0].inertia == pytest.approx(1.2 * base.scenario().axes[0].inertia)
    assert ident.gain_reference_j[1] == machine[1].inertia and ident.friction_v[0] == machine[0].stiction
    assert exp.controller_config("arc", identify=False) == base.controller_config("arc")
    # on the paper's machine the identified model is the paper's: the same run either way
    assert base.controller_config("arc", identify=True) == base.controller_config("arc")


def test_samples_are_drawn_by_seed_within_their_bounds():
    body = {"schema": "hilservo-sweep/1", "set": 2, "controller": "pd",
            "sample": {"n": 50, "seed": 7, "params": {"scenario.axes.both.damping_v_per_m_s":
                                                      {"factor": [0.7, 1.3], "log": True},
                                                      "trajectory.feed_m_per_min": {"range": [5.0, 9.0]}}}}
    a, b = parse_spec(body), parse_spec(body)
    assert [p.values for p in a.points] == [p.values for p in b.points]
    f = np.array([dict(p.values)["scenario.axes.both.damping_v_per_m_s"] for p in a.points])
    v = np.array([dict(p.values)["trajectory.feed_m_per_min"] for p in a.points])
    assert f.min() >= 0.7 and f.max() <= 1.3 and v.min() >= 5 and v.max() <= 9
    assert np.median(np.log(f)) == pytest.approx(0.5 * (np.log(0.7) + np.log(1.3)), abs=0.08)
    assert len({p.key for p in a.points}) == 50
    other = parse_spec(dict(body, sample=dict(body["sample"], seed=8)))
    assert [p.values for p in other.points] != [p.values for p in a.points]


RESUME_SPEC = ('name = "resume"\nset = 2\ncontroller = "pd"\n[grid]\n"controller.wn" = [150, 200, 250, 300]\n'
               '"trajectory.feed_m_per_min" = [5.0, 6.0, 7.0, 8.0, 9.0]\n')


def test_a_killed_sweep_resumes_with_only_the_missing_runs(tmp_path):
    spec = write_spec(tmp_path, RESUME_SPEC)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "hilservo", "sweep", str(spec), "--out", str(out), "--workers",
                             "1", "--no-progress", "--no-figures"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    results = out / "results.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if results.exists() and len(results.read_text().splitlines()) >= 1 + 6:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)  # the parent only: its worker must go too
    proc.wait(10)
    done = len(rows(results))
    assert 6 <= done < 20, "the sweep finished before it could be killed"
    workers = {int(r["pid"]) for r in rows(out / "timing.csv")}
    time.sleep(2)
    assert not [p for p in workers if Path(f"/proc/{p}").exists()], "a worker outlived its killed sweep"
    again = hilservo("sweep", str(spec), "--out", str(out), "--no-progress", "--no-figures")
    assert again.returncode == 0, again.stderr
    assert f"20 runs, {done} finished before, {20 - done} to run" in again.stdout
    assert len(rows(out / "timing.csv")) == 20  # each run ran once
    whole = hilservo("sweep", str(spec), "--out", str(tmp_path / "whole"), "--no-progress", "--no-figures")
    assert whole.returncode == 0, whole.stderr
    assert results.read_bytes() == (tmp_path / "whole" / "results.csv").read_bytes()
    nothing = hilservo("sweep", str(spec), "--out", str(out), "--no-progress", "--no-figures")
    assert "20 finished before, 0 to run" in nothing.stdout


def test_a_sweep_killed_between_a_runs_timing_and_its_result_runs_it_again_with_one_timing_row(tmp_path):
    """The state a kill leaves between the two flushes (timing.csv written first), and a line cut short."""
    spec = write_spec(tmp_path, 'name = "three"\nset = 2\ncontroller = "pd"\n[grid]\n'
                                '"controller.wn" = [150, 200, 250]\n')
    out = tmp_path / "o"
    assert hilservo("sweep", str(spec), "--out", str(out), "--no-progress", "--no-figures").returncode == 0
    whole = (out / "results.csv").read_bytes()
    lines = whole.decode().splitlines(keepends=True)
    (out / "results.csv").write_text("".join(lines[:2]))  # one run's result; all three runs' timing
    with (out / "timing.csv").open("a") as fh:
        fh.write("2,cut-short")
    again = hilservo("sweep", str(spec), "--out", str(out), "--no-progress", "--no-figures")
    assert again.returncode == 0, again.stderr
    assert "3 runs, 1 finished before, 2 to run" in again.stdout
    timing = rows(out / "timing.csv")
    assert sorted(r["key"] for r in timing) == sorted(r["key"] for r in rows(out / "results.csv"))
    assert len(timing) == 3 and (out / "results.csv").read_bytes() == whole


def test_a_results_file_of_another_sweep_is_refused(tmp_path):
    out = tmp_path / "o"
    assert hilservo("sweep", str(write_spec(tmp_path, WN_SPEC)), "--out", str(out), "--no-figures").returncode == 0
    other = write_spec(tmp_path, 'set = 2\ncontroller = "pd"\n[grid]\n"controller.wn" = [150]\n', "other.toml")
    res = hilservo("sweep", str(other), "--out", str(out))
    assert res.returncode == 2 and "not in this sweep" in res.stderr and "Traceback" not in res.stderr


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_same_sweep_on_a_dask_scheduler_gives_the_same_results_file(tmp_path):
    pytest.importorskip("distributed")
    from distributed import Client

    spec = write_spec(tmp_path, WN_SPEC)
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                  "--port", str(port), "--no-dashboard"], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--host",
                               "127.0.0.1", "--nthreads", "1", "--nworkers", "1", "--no-dashboard", "--no-nanny"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        dask_run = hilservo("sweep", str(spec), "--out", str(tmp_path / "dask"), "--scheduler", address,
                            "--no-progress", "--no-figures")
        assert dask_run.returncode == 0, dask_run.stderr
        assert "Dask scheduler" in dask_run.stdout
    finally:
        for proc in (worker, scheduler):  # the worker first, while its scheduler is still there to leave
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
    local = hilservo("sweep", str(spec), "--out", str(tmp_path / "local"), "--no-progress", "--no-figures")
    assert local.returncode == 0, local.stderr
    assert (tmp_path / "dask" / "results.csv").read_bytes() == (tmp_path / "local" / "results.csv").read_bytes()


def test_an_unreachable_scheduler_is_one_line(tmp_path):
    pytest.importorskip("distributed")
    res = hilservo("sweep", str(write_spec(tmp_path, WN_SPEC)), "--scheduler", f"tcp://127.0.0.1:{_free_port()}",
                   "--out", str(tmp_path / "o"), timeout=120, env=dict(os.environ, HILSERVO_SCHEDULER_TIMEOUT="2s"))
    assert res.returncode == 2 and "cannot connect" in res.stderr and "Traceback" not in res.stderr


def test_check_path_rejects_malformed_paths():
    for bad in ("scenario.axes.z.inertia_v_per_m_s2", "scenario.inertia", "events.x.force_v", "controller",
                "trajectory.a.b"):
        with pytest.raises(ConfigError, match="unknown parameter path"):
            dotted.check_path("spec", bad)


@pytest.mark.parametrize("spec", sorted((Path(__file__).resolve().parents[1] / "examples" / "sweeps").glob("*.toml"))
                         + [Path(__file__).resolve().parents[1] / "hilservo" / "sweep" / "robustness.toml"],
                         ids=lambda p: p.name)
def test_the_shipped_specs_load(spec):
    from hilservo.sweep.spec import load_spec

    plan = load_spec(spec)
    assert plan.points and len({p.key for p in plan.points}) == len(plan.points)
