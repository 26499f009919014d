"""Running a sweep: the runs not yet in ``DIR/results.csv``, on local processes or a Dask cluster.

Both executors are a ``concurrent.futures.Executor``: a ``ProcessPoolExecutor`` of this machine's cores by
default, or ``distributed.Client(address).get_executor()`` with ``--scheduler``; the tasks, the results
file and the resume logic are the same code for both. Rows are appended and flushed as each task ends, so
a killed sweep leaves every finished run on disk, and a rerun into the same folder runs only the missing
ones (by each run's key: its parameters and the project's version). A finished sweep rewrites the file
in run order: the same spec gives the same bytes, wherever it ran.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import math
import multiprocessing
import os
import signal
import time
from pathlib import Path

from hilservo import __version__
from hilservo.analysis.provenance import model_fingerprint
from hilservo.sweep import worker
from hilservo.sweep.spec import Plan

RESULTS = "results.csv"
TIMING = "timing.csv"
TIMING_COLUMNS = ["run", "key", "pid", "setup_s", "build_s", "cycles_s", "summary_s", "total_s"]


class SweepError(Exception):
    """The sweep cannot run or continue; one line."""


def _init_worker() -> None:
    """A pool process: Ctrl-C is the parent's to handle; die with the parent; kernels loaded now."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from hilservo.rig.processes import _LIBC, PR_SET_PDEATHSIG

    if _LIBC is not None and hasattr(_LIBC, "prctl"):
        _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    worker.one_blas_thread()
    worker.warm()


def local_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class Executor:
    """The pool a sweep runs on, and how to describe and close it."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        self.client = None
        if scheduler:
            try:
                from distributed import Client
            except ImportError:
                raise SweepError("--scheduler needs dask.distributed: pip install 'hilservo[cluster]'") from None
            try:
                self.client = Client(scheduler, timeout=os.environ.get("HILSERVO_SCHEDULER_TIMEOUT", "10s"))
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
            if not self.client.nthreads():
                try:
                    self.client.wait_for_workers(1, timeout=30)
                except TimeoutError:
                    pass
            self.workers = sum(self.client.nthreads().values())
            if self.workers == 0:
                self.client.close()
                raise SweepError(f"--scheduler {scheduler}: the cluster has no workers")
            self.pool = self.client.get_executor(pure=False)
            self.description = f"Dask scheduler {scheduler}, {self.workers} worker thread(s)"
        else:
            self.workers = workers or local_workers()
            # fork: the workers start with this process's imports and loaded kernels, and a user's script
            # without a __main__ guard works (spawn and forkserver re-import it). The fork context starts
            # every worker at the first task, before the pool's own thread, and warm() makes that now,
            # before any progress-bar thread exists.
            self.pool = cf.ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("fork"),
                                               initializer=_init_worker)
            self.description = f"{self.workers} local worker process(es)"
            self.warm()

    def warm(self) -> None:
        """Every worker started and its kernels loaded (the runs are then timed alone)."""
        list(self.pool.map(_sleep_then_warm, [0.05] * self.workers))

    def close(self, cancel: bool = False) -> None:
        if self.client is not None:  # Dask's executor has no cancel_futures; its futures were cancelled
            self.pool.shutdown(wait=not cancel)
        else:
            self.pool.shutdown(wait=not cancel, cancel_futures=cancel)
        if self.client is not None:
            self.client.close()


def _sleep_then_warm(seconds: float) -> int:
    time.sleep(seconds)  # keeps one worker from taking every warm-up task
    return worker.warm()


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def read_finished(path: Path, columns: list[str], keys: set[str]) -> dict[str, dict]:
    """The rows already in ``results.csv`` (as text), by key; SweepError if it belongs to another sweep."""
    if not path.exists() or path.stat().st_size == 0:
        return {}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames != columns:
            raise SweepError(f"{path}: its columns are another sweep's ({', '.join(reader.fieldnames or [])}); "
                             "give another --out")
        rows = {}
        for row in reader:
            if None in row or any(v is None for v in row.values()):
                continue  # a line cut short by a kill: that run runs again
            rows[row["key"]] = row
    stale = [k for k in rows if k not in keys]
    if stale:
        raise SweepError(f"{path}: {len(stale)} finished run(s) are not in this sweep (another spec, or "
                         f"another model's code than {model_fingerprint()}); give another --out")
    return rows


def _keep_timing_of(path: Path, finished: set[str]) -> None:
    """Rewrite ``timing.csv`` with the rows of the runs in ``finished`` only: a run killed after its timing
    was written and before its result runs again, and its row with it."""
    if not path.exists():
        return
    with path.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("key") in finished and None not in r.values() and None not in r]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, TIMING_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _chunks(points: list, workers: int) -> list[list]:
    size = max(1, min(16, math.ceil(len(points) / (workers * 8))))
    return [points[i:i + size] for i in range(0, len(points), size)]


def run_sweep(plan: Plan, out: Path, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, executor: Executor | None = None, announce=print) -> dict:
    """Run the plan's missing runs into ``out``; returns the sweep's record (also ``out/sweep.json``)."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    columns = plan.columns()
    results = out / RESULTS
    finished = read_finished(results, columns, {p.key for p in plan.points})
    todo = [p for p in plan.points if p.key not in finished]
    own = executor is None
    ex = executor or (Executor(workers, scheduler) if todo else None)
    announce(f"{plan.name}: {len(plan.points)} runs, {len(finished)} finished before, {len(todo)} to run"
             + (f" on {ex.description}" if ex else ""))
    t0 = time.perf_counter()
    new_header = not results.exists() or results.stat().st_size == 0
    timing_path = out / TIMING
    _keep_timing_of(timing_path, set(finished))
    new_timing = not timing_path.exists()
    with results.open("a", newline="") as fh, timing_path.open("a", newline="") as th:
        writer = csv.DictWriter(fh, columns)
        timing = csv.DictWriter(th, TIMING_COLUMNS, extrasaction="ignore")
        if new_header:
            writer.writeheader()
        if new_timing:
            timing.writeheader()
        bar = tqdm(total=len(todo), unit="run", desc=plan.name, disable=not progress or not todo, smoothing=0.1)
        futures = []
        try:
            if todo:
                assert ex is not None  # made above whenever there is something to run
                futures = [ex.pool.submit(worker.run_chunk, chunk, plan.params, plan.identify)
                           for chunk in _chunks(todo, ex.workers)]
            for fut in cf.as_completed(futures):
                try:
                    done = fut.result()
                except Exception as exc:  # a run that raised: the sweep stops, the finished runs stay
                    raise SweepError(f"a run failed: {type(exc).__name__}: {exc}") from None
                for row, t in done:
                    writer.writerow({k: _cell(row.get(k)) for k in columns})
                    finished[row["key"]] = {k: _cell(row.get(k)) for k in columns}
                    timing.writerow({"run": row["run"], "key": row["key"],
                                     **{k: (round(v, 6) if isinstance(v, float) else v) for k, v in t.items()}})
                th.flush()  # a run's timing before its result: a kill between them runs it again, once
                fh.flush()
                bar.update(len(done))
        except BaseException:
            for f in futures:
                f.cancel()
            bar.close()
            if own and ex is not None:
                ex.close(cancel=True)
            raise
        bar.close()
    seconds = time.perf_counter() - t0
    if own and ex is not None:
        ex.close()
    rows = [finished[p.key] for p in plan.points]
    tmp = results.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, columns)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, results)
    record = {"name": plan.name, "spec": plan.source, "hilservo_version": __version__, "model": model_fingerprint(),
              "runs": len(plan.points),
              "finished_before": len(plan.points) - len(todo), "ran": len(todo),
              "executor": ex.description if ex else None, "seconds": round(seconds, 3),
              "runs_per_minute": round(60 * len(todo) / seconds, 1) if todo and seconds > 0 else None,
              "stable": sum(r["stable"] == "true" for r in rows)}
    (out / "sweep.json").write_text(json.dumps(record, indent=2) + "\n")
    return record | {"rows": rows}
