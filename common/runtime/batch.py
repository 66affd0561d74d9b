"""Many in-process runs in parallel (`run_batch`): on this machine's cores, or on a Dask cluster.

A batch is a list of `BatchRun`: one scenario (resolved plain data, or a function that builds
it in the worker, as `dcuav bench avoidance` does for its random scenes) flown once by
`dcuav.gcu.sim.run_scenario`. `run_one` flies it and never raises: a run that fails (a
scenario that does not validate, a run that raises) comes back as an `Outcome` with its error,
and the others go on. Two engines run them:

- local (the default): `workers` processes of this machine (spawned, each loads the kernels
  once and then flies run after run). A worker that dies (killed, out of memory, a crash in
  native code) is seen at once by its process sentinel: its run becomes a row "worker died"
  naming the exit code, and a new worker takes its place;
- a Dask distributed cluster (``cluster="tcp://host:8786"``, `distributed.Client`): every run
  is one task; a run whose workers died ``distributed.scheduler.allowed-failures`` times is a
  row "worker died". Dask needs the optional extra ``dcuav[batch]`` on this machine and on every
  worker (with the same dcuav): the runs travel as plain data, so the workers need no shared
  file system.

Files, when `out_dir` is given (written here, by the client, as the outcomes arrive)::

    DIR/results.csv            one row per run (`COLUMNS`), appended as each run ends
                               (so Ctrl-C keeps what is done) and rewritten in the batch's
                               order at the end
    DIR/runs/<key>/summary.json  the run's summary (issue 3's contract, as `dcuav run` writes it)
    DIR/runs/<key>/run.json      the resolved scenario, the batch's row and fingerprint, the
                               GCU's events, interventions and planner times
    DIR/runs/<key>/error.txt     a failed run: its traceback

Resume: a run whose summary.json is in DIR with the same fingerprint (the resolved scenario
and the run's options) is not flown again; its row is read back from its files. Failed runs
are flown again. summary.json is written last and atomically, so its presence means the run
is complete.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

# The results table, one row per run (docs/batch.md): the scenario as given and the seed
# (empty: the file's own seeds), the run's folder under DIR/runs, its summary's figures
# (ok; UAVs; reached: how many reached their goals; collisions: summed over the UAVs;
# min_clearance_m: over the UAVs; replans: summed), the simulated and wall times, the error.
COLUMNS = (
    "scenario",
    "seed",
    "key",
    "ok",
    "uavs",
    "reached",
    "collisions",
    "min_clearance_m",
    "replans",
    "sim_time_s",
    "wall_time_s",
    "error",
)
NO_WORKER_LIMIT_S = 120.0  # a cluster without any worker this long: the rest is not run
CONNECT_TIMEOUT_S = 20.0  # reaching the scheduler of --cluster
JOIN_TIMEOUT_S = 10.0  # a local worker asked to stop, before it is killed
POLL_S = 1.0  # the engines wake at least this often (progress, Ctrl-C, lost workers)


class BatchError(ValueError):
    """A batch that cannot start or go on (no scheduler at the address, Dask missing)."""


@dataclass(frozen=True)
class BatchRun:
    """One run of a batch. key: its folder under DIR/runs (unique in the batch, segments of
    [A-Za-z0-9_.-] joined by "/"); scenario, seed: its row's columns (seed None: the file's
    own seeds); data: the resolved scenario (`Scenario.to_dict`), or make: a picklable
    function that builds it in the worker; fingerprint: what resume compares (default: a
    hash of data and the options); gcu_enabled, envelopes: `run_scenario`'s; error: a run
    that cannot start (its scenario did not load): its row says this and nothing is flown."""

    key: str
    scenario: str
    seed: int | None = None
    data: dict | None = None
    make: Callable[[], Any] | None = None
    fingerprint: str = ""
    gcu_enabled: bool | None = None
    envelopes: bool = True
    error: str | None = None

    def __post_init__(self) -> None:
        parts = self.key.split("/")
        if not all(p and p not in (".", "..") and _SAFE.issuperset(p) for p in parts):
            raise ValueError(f"batch run key {self.key!r}: segments of [A-Za-z0-9_.-] only")
        if self.error is None and (self.data is None) == (self.make is None):
            raise ValueError(f"batch run {self.key!r}: give data or make, not both or neither")
        if not self.fingerprint:
            options = {"gcu_enabled": self.gcu_enabled, "envelopes": self.envelopes}
            text = json.dumps([self.data, options, self.error], sort_keys=True)
            object.__setattr__(self, "fingerprint", hashlib.sha256(text.encode()).hexdigest())


_SAFE = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


@dataclass
class Outcome:
    """What a run gives back: its summary and its run record (run.json without the row), or
    the error (one line) and the traceback that ended it; the wall time of the whole run."""

    key: str
    summary: dict | None = None
    record: dict | None = None
    error: str | None = None
    traceback: str = ""
    wall_time_s: float = 0.0


def run_one(run: BatchRun) -> Outcome:
    """Fly `run` in this process; every failure comes back as the outcome's error."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.gcu.sim import run_scenario

    if run.error is not None:
        return Outcome(run.key, error=run.error)
    t0 = time.perf_counter()
    try:
        if run.data is not None:
            scenario = Scenario.from_dict(run.data, source=run.scenario)
        else:
            scenario = run.make()
        result = run_scenario(scenario, gcu_enabled=run.gcu_enabled, envelopes=run.envelopes)
    except Exception as exc:  # one run's failure is its row; the batch goes on
        return Outcome(
            run.key,
            error=_one_line(exc),
            traceback=traceback.format_exc(),
            wall_time_s=time.perf_counter() - t0,
        )
    record = {
        "scenario": result.scenario,
        "runtime": "in-process (dcuav batch)",
        "ticks": result.ticks,
        "wall_time_s": result.wall_time_s,
        "interventions": result.interventions,
        "failed_plans": result.failed_plans,
        "solve_times_s": result.solve_times_s,
        "events": result.events,
        **({"sensing": result.sensing} if result.sensing is not None else {}),
    }
    return Outcome(run.key, result.summary, record, wall_time_s=result.wall_time_s)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    where = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    at = f" (at {Path(where[0].filename).name}:{where[0].lineno})" if where else ""
    return f"{type(exc).__name__}: {text[:300]}{at}"


def row_of(run: BatchRun, out: Outcome) -> dict:
    """The results table's row (`COLUMNS`) of `run` and its outcome, typed as `read_table`
    reads it back."""
    row: dict[str, Any] = dict.fromkeys(COLUMNS)  # None: an empty cell (a failed run's figures)
    row.update(scenario=run.scenario, seed=run.seed, key=run.key, error="")
    row["wall_time_s"] = round(out.wall_time_s, 4)
    if out.summary is None:
        row.update(ok=False, error=out.error or "no summary")
        return row
    uavs = out.summary["uavs"].values()
    row.update(
        ok=bool(out.summary["ok"]),
        uavs=len(uavs),
        reached=sum(bool(u["reached"]) for u in uavs),
        collisions=sum(int(u["collisions"]) for u in uavs),
        min_clearance_m=min((float(u["min_clearance_m"]) for u in uavs), default=math.inf),
        replans=sum(int(u["replans"]) for u in uavs),
        sim_time_s=float(out.summary["sim_time_s"]),
    )
    return row


@dataclass
class BatchResult:
    """A batch's rows (in the runs' order; on interrupt only those finished), and counts:
    flown now, skipped (already in DIR), failed (error rows, `died` of them by a worker's
    death), not run (interrupted, or a cluster left without workers); wall time."""

    rows: list[dict]
    flown: int = 0
    skipped: int = 0
    failed: int = 0
    died: int = 0
    not_run: int = 0
    interrupted: bool = False
    elapsed_s: float = 0.0
    notes: list[str] = field(default_factory=list)


def run_batch(
    runs: Sequence[BatchRun],
    *,
    workers: int | None = None,
    cluster: str | None = None,
    out_dir: str | Path | None = None,
    progress: TextIO | None = None,
    on_outcome: Callable[[BatchRun, Outcome], None] | None = None,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> BatchResult:
    """Fly `runs` (module docstring) on `workers` local processes (default: one per core) or
    on the Dask scheduler at `cluster`; with `out_dir`, write and resume from the files there.
    progress: a stream for the progress bar (None: silent); on_outcome: called in this process
    with each run and its outcome: first those already done (read back from DIR), then each
    run flown now as it arrives; connect_timeout_s: how long to try reaching `cluster`.
    Ctrl-C (KeyboardInterrupt) stops the engine and returns what is finished, `interrupted`
    set; nothing is raised for a run."""
    keys = [r.key for r in runs]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise BatchError(f"two runs share the key {dup!r}")
    if workers is not None and workers < 1:
        raise BatchError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = {}
    todo = []
    for run in runs:
        done = _done_row(out, run) if out is not None else None
        if done is not None:
            rows[run.key] = done
        else:
            todo.append(run)
    result = BatchResult(rows=[], skipped=len(rows))
    if on_outcome is not None:  # the runs already done, as read back from their files
        for run in runs:
            if run.key in rows:
                on_outcome(run, _read_outcome(out, run, rows[run.key]))
    if out is not None and result.skipped:
        result.notes.append(f"{result.skipped} runs already in {out} (skipped)")
    by_key = {r.key: r for r in todo}
    table = _Table(out / "results.csv", rows.values()) if out is not None else None
    bar = Progress(len(runs), progress, done=len(rows))
    client = None
    try:
        client = _connect(cluster, connect_timeout_s) if cluster is not None else None
        failed = [run_one(r) for r in todo if r.error is not None]  # nothing to fly
        todo = [r for r in todo if r.error is None]
        engine = (
            _dask(todo, client, result)
            if client is not None
            else _local(todo, workers or os.cpu_count() or 1, result)
        )
        try:
            for outcome in itertools.chain(failed, engine):
                run = by_key[outcome.key]
                row = row_of(run, outcome)
                if out is not None:
                    _write_run(out, run, outcome, row)
                    table.append(row)
                rows[run.key] = row
                result.flown += 1
                result.failed += bool(row["error"])
                if on_outcome is not None:
                    on_outcome(run, outcome)
                bar.update(len(rows), result.failed)
        finally:
            engine.close()  # stops the workers or cancels the cluster's tasks
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        bar.close()
        result.rows = [rows[k] for k in keys if k in rows]
        result.not_run = len(runs) - len(result.rows)
        if table is not None:
            table.close(result.rows)
        if client is not None:
            client.close()
        result.elapsed_s = time.perf_counter() - t0
    return result


# -- files ------------------------------------------------------------------------------------
def _run_dir(out: Path, run: BatchRun) -> Path:
    return out.joinpath("runs", *run.key.split("/"))


def _write_run(out: Path, run: BatchRun, outcome: Outcome, row: dict) -> None:
    d = _run_dir(out, run)
    d.mkdir(parents=True, exist_ok=True)
    summary = d / "summary.json"
    summary.unlink(missing_ok=True)  # a run flown again: no stale summary while it is written
    batch = {"row": row, "fingerprint": run.fingerprint}
    if outcome.summary is None:
        (d / "error.txt").write_text(f"{row['error']}\n\n{outcome.traceback}")
        (d / "run.json").write_text(json.dumps({"batch": batch}, indent=1) + "\n")
        return
    (d / "error.txt").unlink(missing_ok=True)
    record = {**outcome.record, "batch": batch}
    (d / "run.json").write_text(json.dumps(record, indent=1, allow_nan=False) + "\n")
    tmp = d / "summary.json.tmp"
    tmp.write_text(json.dumps(outcome.summary, indent=1, allow_nan=False) + "\n")
    tmp.replace(summary)


def _done_row(out: Path, run: BatchRun) -> dict | None:
    """The row of `run` when DIR holds its finished run with the same fingerprint."""
    d = _run_dir(out, run)
    if not (d / "summary.json").is_file():
        return None
    try:
        batch = json.loads((d / "run.json").read_text())["batch"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # a run.json from elsewhere or torn: fly it again
    if batch.get("fingerprint") != run.fingerprint or batch["row"].get("error"):
        return None
    return dict(batch["row"])


def _read_outcome(out: Path, run: BatchRun, row: dict) -> Outcome:
    d = _run_dir(out, run)
    record = json.loads((d / "run.json").read_text())
    record.pop("batch")
    summary = json.loads((d / "summary.json").read_text())
    return Outcome(run.key, summary, record, wall_time_s=float(row["wall_time_s"]))


class _Table:
    """DIR/results.csv: the rows already done first, then each new row appended and flushed as
    it arrives; at the end rewritten (atomically) with the batch's rows in its order."""

    def __init__(self, path: Path, done) -> None:
        self.path = path
        self.f = path.open("w", newline="")
        self.w = csv.DictWriter(self.f, COLUMNS, lineterminator="\n")
        self.w.writeheader()
        for row in done:
            self.w.writerow(row)
        self.f.flush()

    def append(self, row: dict) -> None:
        self.w.writerow(row)
        self.f.flush()

    def close(self, rows: list[dict]) -> None:
        self.f.close()
        write_table(self.path, rows)


def write_table(path: str | Path, rows: Sequence[dict]) -> None:
    """Write `rows` as the results table (`COLUMNS`) at `path`, atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def read_table(path: str | Path) -> list[dict]:
    """The rows of a results table, typed: seed and counts int (seed None when empty), ok bool,
    the figures float (None when empty: a failed run)."""
    ints, floats = ("uavs", "reached", "collisions", "replans"), ("min_clearance_m", "sim_time_s")
    rows = []
    with Path(path).open(newline="") as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = dict(raw)
            row["seed"] = int(raw["seed"]) if raw["seed"] else None
            row["ok"] = raw["ok"] == "True"
            for k in ints:
                row[k] = int(raw[k]) if raw[k] else None
            for k in (*floats, "wall_time_s"):
                row[k] = float(raw[k]) if raw[k] else None
            rows.append(row)
    return rows


# -- progress ---------------------------------------------------------------------------------
class Progress:
    """A progress bar on `stream` (None: silent): redrawn in place on a terminal (at most 5 a
    second), else one line per 5 % of the runs or per minute. Runs done, failed, the rate of
    this session's runs and the time left at that rate."""

    def __init__(self, total: int, stream: TextIO | None, done: int = 0) -> None:
        self.total, self.stream, self.start_done = total, stream, done
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.t0 = self.last = time.perf_counter()
        self.last_done = done
        self.line = ""
        if stream is not None and total:
            self.update(done, 0, force=True)

    def update(self, done: int, failed: int, *, force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if self.tty:
            due = now - self.last >= 0.2 or done == self.total
        else:
            step = max(1, self.total // 20)
            due = done // step > self.last_done // step or now - self.last >= 60
            due = due or done == self.total
        if not (due or force):
            return
        self.last, self.last_done = now, done
        rate = (done - self.start_done) / max(now - self.t0, 1e-9) * 60.0
        width = 24
        filled = round(width * done / self.total) if self.total else width
        left = (self.total - done) / rate * 60.0 if rate > 0 else math.nan
        self.line = (
            f"batch [{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} runs"
            + (f", {failed} failed" if failed else "")
            + (f", {rate:.1f} runs/min, {_duration(left)} left" if done > self.start_done else "")
        )
        self.stream.write(("\r" + self.line + "\033[K") if self.tty else self.line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self.tty and self.line:
            self.stream.write("\n")
            self.stream.flush()


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = round(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# -- engines: each yields the outcomes as they arrive; closing it stops what still runs -------
_READY = "ready"  # a local worker's first message: its kernels are loaded


def _worker_main(conn) -> None:
    """A local worker: load the kernels, say so, then fly each run it is sent until None."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    from dcuav.uav.planner_kernel import load_kernels

    load_kernels()
    import dcuav.gcu.sim  # noqa: F401  (the run's modules, before the first run's clock)

    conn.send(_READY)
    while True:
        try:
            run = conn.recv()
        except EOFError:  # the parent is gone
            return
        if run is None:
            return
        conn.send(run_one(run))


class _Worker:
    """A local worker process, its end of the pipe, whether it is ready, the run it flies."""

    def __init__(self, ctx) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), name="dcuav-batch", daemon=True)
        self.proc.start()
        child.close()
        self.ready = False
        self.run: BatchRun | None = None


def _local(runs: Sequence[BatchRun], workers: int, result: BatchResult) -> Iterator[Outcome]:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")  # no fork of a process that may hold threads (Dask, numba)
    queue = deque(runs)
    pool = [_Worker(ctx) for _ in range(min(workers, len(runs)))]
    failed_starts = 0
    try:
        while queue or any(w.run is not None for w in pool):
            for w in pool:
                if w.ready and w.run is None and queue:
                    w.run = queue.popleft()
                    with contextlib.suppress(OSError):  # dead: its sentinel says so below
                        w.conn.send(w.run)
            ready = set(wait([x for w in pool for x in (w.conn, w.proc.sentinel)], POLL_S))
            for w in list(pool):
                if w.conn not in ready and w.proc.sentinel not in ready:
                    continue
                got = None
                with contextlib.suppress(EOFError, OSError):
                    if w.conn.poll():
                        got = w.conn.recv()
                if isinstance(got, Outcome):
                    w.run = None
                    yield got
                elif got == _READY:
                    w.ready = True
                elif w.proc.sentinel in ready:  # died (an answer it sent first was read above)
                    w.proc.join()
                    w.conn.close()
                    pool.remove(w)
                    if w.run is not None:
                        result.died += 1
                        yield Outcome(w.run.key, error=f"worker died ({_exit(w.proc.exitcode)})")
                    elif not w.ready:
                        failed_starts += 1
                        if failed_starts > workers + 2:
                            raise BatchError(
                                f"the local workers do not start ({_exit(w.proc.exitcode)}; "
                                "their error is above)"
                            )
                    if queue:
                        pool.append(_Worker(ctx))
    finally:
        for w in pool:
            with contextlib.suppress(OSError):
                w.conn.send(None)
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        for w in pool:
            if w.run is not None:  # interrupted mid-run: no need to wait for its end
                w.proc.terminate()
            w.proc.join(max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()


def _exit(code: int | None) -> str:
    if code is not None and code < 0:
        import signal

        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def _connect(address: str, timeout_s: float):
    """A `distributed.Client` of the scheduler at `address`; BatchError (one line) if not."""
    try:
        from distributed import Client
    except ImportError:
        raise BatchError(
            "--cluster needs Dask distributed: pip install 'dcuav[batch]' (here and on the workers)"
        ) from None
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"--cluster {address}: cannot reach the scheduler ({exc})") from None


def _dask(runs: Sequence[BatchRun], client, result: BatchResult) -> Iterator[Outcome]:
    import queue

    from distributed.scheduler import KilledWorker

    address = client.scheduler.address
    token = uuid.uuid4().hex[:8]  # this batch's tasks, apart from another client's same runs
    futures: dict[str, tuple[Any, BatchRun]] = {}
    finished: queue.Queue = queue.Queue()  # futures, put there by Dask as each one ends
    try:
        for run in runs:
            fut = client.submit(run_one, run, key=f"dcuav-{token}-{run.key}", pure=False)
            futures[fut.key] = (fut, run)
            fut.add_done_callback(finished.put)
        without_workers = None
        while futures:
            try:
                fut = finished.get(timeout=POLL_S)
            except queue.Empty:
                if client.nthreads():
                    without_workers = None
                elif without_workers is None:
                    without_workers = time.monotonic()
                elif time.monotonic() - without_workers > NO_WORKER_LIMIT_S:
                    result.notes.append(
                        f"the cluster at {address} had no worker for {NO_WORKER_LIMIT_S:g} s: "
                        f"{len(futures)} runs not run"
                    )
                    return
                continue
            _, run = futures.pop(fut.key)
            if fut.status == "finished":
                outcome = fut.result()
            else:
                exc = fut.exception() if fut.status == "error" else None
                if isinstance(exc, KilledWorker):
                    result.died += 1
                    error = f"worker died (Dask: {_one_line(exc)})"
                else:
                    error = _one_line(exc) if exc is not None else f"Dask task {fut.status}"
                outcome = Outcome(run.key, error=error)
            fut.release()
            yield outcome
    finally:
        with contextlib.suppress(Exception):  # the cluster may be gone: nothing left to stop
            client.cancel([f for f, _ in futures.values()])
