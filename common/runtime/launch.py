"""`dcuav run` over Zenoh: the GCU, one process per UAV and the logger as separate OS processes.

`run_multiprocess` forks every process of the run from the fork server
(`dcuav.common.runtime.forkserver`), which loads the runtime once for all of them (the services,
then the planner before the first UAV); each child runs a service command (``dcuav gcu|record|uav
...``) in a session of its own and ends without the interpreter's teardown; nothing is forked after
a session is open. With ``fork=False`` they start as fresh interpreters instead (``python -m
dcuav.common.runtime.services gcu|record|uav ...``: the benchmarks' baseline). They talk over
loopback without a router: the GCU is the hub listening on a unix socket in a private temporary
directory, everybody else a client of it (`dcuav.common.net.bus`). Multicast scouting is off
everywhere. Each process joins with fresh credentials of its role written in that directory,
and the GCU's session enforces what each role may publish (`dcuav.common.net.auth`).

Sequence, each step waited on with a timeout (never a fixed sleep):

1. Fork server, then GCU and logger, forked as soon as it has loaded the services; the
   GCU's ``ready`` status line (session open, listening) is waited for.
2. Logger (unless ``record=False``): the GCU does not start the clock before the logger's
   liveliness token is up, so the recording misses nothing. It runs at a lower CPU priority
   until the run ends (``--nice``, `dcuav.common.runtime.logger.LowerPriority`): an observer should
   not slow what it records.
3. UAVs: forked once the fork server has loaded the planner (while the GCU and the logger
   start), all at once; the GCU reports ``started`` when every UAV's token is up.
4. Progress: the GCU's status lines (one per step) are shown on stderr.
5. End: the GCU writes ``summary.json``, reports ``done`` and exits; UAVs and the logger exit
   on the run's `RunDone`. Anything still alive after a grace period is terminated. A logger
   that did not exit 0 fails the run (`LaunchError`, naming how it ended and what the file
   holds: the run up to the simulated time of its last save, or no file; the summary stays
   where the GCU wrote it). A fork server that dies is named as such, never as the GCU.

Ctrl-C or SIGTERM: every child gets SIGTERM (then SIGKILL after a grace period), is reaped,
the temporary directory is removed, the fork server is closed last (it reaps its children), and
`KeyboardInterrupt` propagates (exit code 130). The children run in their own sessions (so a
terminal's Ctrl-C reaches only the launcher, which stops them in order) and watch their
stdin: if the launcher itself dies, its pipes close and they exit.

Status lines: a child writes ``@dcuav {json}`` lines on stdout (`status_line`); every other
line of its output is passed through to stderr with the child's name.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from dcuav.common.runtime.forkserver import ForkedProcess, ForkServer, ForkServerError
from dcuav.common.runtime.process import CliError, check_out_dir, parse_status

READY_TIMEOUT_S = 30.0
# How long the GCU waits for everyone to join: its own default (120 s), or longer for a fleet
# whose processes take longer than that to start (2 s per UAV on top of READY_TIMEOUT_S).
JOIN_TIMEOUT_S = 120.0
JOIN_S_PER_UAV = 2.0
GRACE_S = 5.0
SERVICE_MODULE = (
    "dcuav.common.runtime.services"  # `python -m` of a fresh service: any dcuav command
)
RECORDER_COMMAND = "record"  # issue 5's logger process
# The logger yields the CPU to the GCU and the UAVs while the run lasts. At 19, starved on a
# busy machine, it missed a UAV's plan message the hub forwards (4 of 6 runs of case2 at load
# 4; none of 8 at 10): the GCU's archive now fills such gaps (`LoggerNode`; at 19 and load 4,
# 3 of 4 runs took one proposal from it, all 4 recordings complete), and 10 is kept as the
# measured compromise between the run's speed and the logger's.
RECORDER_NICE = 10


class LaunchError(CliError):
    """A child failed to start, died, or stalled: says which and why (one line, exit 2)."""


def _auth_args(private: Path, run_id: str, uav_ids: Sequence[str]) -> list[str]:
    """Fresh credentials for every role of this run, the GCU's dictionary and its access
    control pinned to `run_id`, written into `private` (`dcuav.common.net.auth`, files mode
    0600): the flags that make every child authenticate, so that on the bus only the GCU
    commands the UAVs."""
    from dcuav.common.net import auth

    auth.write(private / "auth", uav_ids, run=run_id)
    return ["--auth", str(private / "auth")]


# ---------------------------------------------------------------------------------------------
@dataclass
class Child:
    """One subprocess (started, or forked by the fork server) and the thread that reads its
    stdout into the launcher's queue."""

    name: str
    proc: subprocess.Popen | ForkedProcess
    reader: threading.Thread | None = None
    statuses: list[dict[str, Any]] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None


def _read_lines(child: Child, stream: IO[str], events: queue.Queue) -> None:
    try:
        for line in stream:
            line = line.rstrip("\n")
            status = parse_status(line)
            if status is None:
                print(f"[{child.name}] {line}", file=sys.stderr, flush=True)
            else:
                events.put((child.name, status))
    except (ValueError, OSError):
        pass  # the launcher closed the pipe while tearing the run down: it has ended
    events.put((child.name, {"event": "eof"}))


class Launcher:
    """Starts and stops the children of one run; `stop_all` leaves nothing behind."""

    def __init__(self, python: str = sys.executable) -> None:
        self.python = python
        self.children: dict[str, Child] = {}
        self.forks: ForkServer | None = None
        self.events: queue.Queue = queue.Queue()
        env = dict(os.environ)
        for key in [k for k in env if k.startswith("DCUAV_ZENOH_") or k == "DCUAV_FAULTS"]:
            del env[key]  # the launcher passes explicit flags; stray settings must not leak in
        env["PYTHONUNBUFFERED"] = "1"
        # One BLAS thread: a fresh child runs `dcuav.common.cli.main`, which defaults it to 1 (the
        # user may choose); a forked one always has 1 (`ForkServer`: no thread may run in it).
        self.env = env

    def start(self, name: str, args: Sequence[str]) -> Child:
        """A ``dcuav ARGS`` service process started as a fresh interpreter."""
        cmd = [self.python, "-m", SERVICE_MODULE, *args]
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,  # kept open: its EOF tells the child the launcher is gone
            stdout=subprocess.PIPE,
            stderr=None,
            text=True,
            bufsize=1,
            env=self.env,
            start_new_session=True,
        )
        return self._add(name, proc)

    def start_forked(self, name: str, args: Sequence[str]) -> Child:
        """A ``dcuav ARGS`` service process forked from the fork server
        (`dcuav.common.runtime.forkserver`, started at the first call); waits for the server to have
        loaded what the command
        needs."""
        if self.forks is None:
            self.forks = ForkServer(self.python, self.env)
            self.forks.start()
        try:
            proc = self.forks.spawn(name, list(args))
        except ForkServerError as exc:
            raise LaunchError(str(exc)) from None
        return self._add(name, proc)

    def _add(self, name: str, proc) -> Child:
        child = Child(name, proc)
        child.reader = threading.Thread(
            target=_read_lines, args=(child, proc.stdout, self.events), daemon=True
        )
        child.reader.start()
        self.children[name] = child
        return child

    def wait_for(
        self, predicate, timeout_s: float, what: str, *, watch: Sequence[str] = ()
    ) -> tuple[str, dict[str, Any]]:
        """The next status for which ``predicate(name, status)`` holds.

        Raises `LaunchError` after `timeout_s`, or when a watched child ends first.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LaunchError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            try:
                name, status = self.events.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                for w in watch:
                    child = self.children.get(w)
                    if child is not None and not child.alive() and not child.reader.is_alive():
                        raise LaunchError(f"{_ended(self, w)} while waiting for {what}") from None
                continue
            self.children[name].statuses.append(status)
            if predicate(name, status):
                return name, status
            if status["event"] == "eof" and name in watch:
                self.children[name].proc.wait(timeout=GRACE_S)
                raise LaunchError(f"{_ended(self, name)} while waiting for {what}")
            if status["event"] == "error" and name in watch:
                raise LaunchError(f"{name}: {status.get('message', 'failed')}")

    def wait_exit(self, names: Sequence[str], timeout_s: float) -> dict[str, int | None]:
        """Exit codes of `names` (None for those still running after `timeout_s`)."""
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for name in names:
            proc = self.children[name].proc
            try:
                codes[name] = proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                codes[name] = None
        return codes

    def stop_all(self, grace_s: float = GRACE_S) -> None:
        """SIGTERM every live child, SIGKILL whatever is left after `grace_s`, reap all."""
        live = [c for c in self.children.values() if c.alive()]
        for child in live:
            with contextlib.suppress(ProcessLookupError):
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in live:
            try:
                child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    child.proc.kill()
        for child in self.children.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(timeout=grace_s)
            for stream in (child.proc.stdin, child.proc.stdout):
                if stream is not None:
                    with contextlib.suppress(OSError):
                        stream.close()
            if child.reader is not None:
                child.reader.join(timeout=grace_s)
        if self.forks is not None:  # last: it reaps and reports the forked children
            self.forks.close(grace_s)
            self.forks = None


@contextlib.contextmanager
def _terminate_on_sigterm() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt (like Ctrl-C) while the run is on (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _Progress:
    """One line per second at most on stderr (rewritten in place on a terminal)."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def show(self, status: dict[str, Any], force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < (0.2 if self.tty else 2.0):
            return
        self.last = now
        text = (
            f"[{self.label}] t={status.get('sim_time_s', 0):.1f}/{status.get('duration_s', 0):g} s"
            f"  step {status.get('step', 0)}  reached {status.get('reached', 0)}"
            f"/{status.get('uavs', 0)}  replans {status.get('replans', 0)}"
        )
        end = "\r" if self.tty and not force else "\n"
        print(text.ljust(78), end=end, file=sys.stderr, flush=True)


def _scenario_uav_ids(scenario: str) -> tuple[str, list[str], float]:
    """The resolved name, UAV ids and duration of `scenario` (a shipped name or a file)."""
    from dcuav.common.domain.scenario import Scenario

    sc = Scenario.load(scenario)
    return sc.name, [u.id for u in sc.uavs], float(sc.duration_s)


def _role(name: str) -> str:
    """A child's name as its role, for a message."""
    return {"gcu": "the GCU", "recorder": "the logger (recorder)"}.get(name, f"UAV {name}")


def _ended(launcher: Launcher, name: str) -> str:
    """How child `name` ended, for a message: its exit code or the signal that killed it; for
    a forked child whose fork server died first, the server's death (the child's own code was
    lost with it, `ForkedProcess.exit_known`)."""
    from dcuav.common.runtime.forkserver import exit_text

    proc = launcher.children[name].proc
    code = proc.returncode
    if code is None:
        return f"{_role(name)} did not end"
    if not getattr(proc, "exit_known", True):
        return f"{_fork_server_death(launcher)}, and {_role(name)} ended (its exit code unknown)"
    return f"{_role(name)} {exit_text(code)}"


def _fork_server_death(launcher: Launcher) -> str:
    """How the fork server died, if it did during the run (else ""): ``the fork server (pid
    N) was killed by signal 9 (SIGKILL)``."""
    from dcuav.common.runtime.forkserver import exit_text

    forks = launcher.forks
    code = None if forks is None else forks.died()
    if code is None:
        return ""
    return f"the fork server (pid {forks.proc.pid}) {exit_text(code)}"


def _take_statuses(launcher: Launcher) -> None:
    """Move the status lines still queued (the run is over) to their children's lists, once
    the ended children's output is read to its end (1 s at most in all)."""
    deadline = time.monotonic() + 1.0
    for child in launcher.children.values():
        if child.reader is not None and not child.alive():
            child.reader.join(timeout=max(0.0, deadline - time.monotonic()))
    while True:
        try:
            name, status = launcher.events.get_nowait()
        except queue.Empty:
            return
        launcher.children[name].statuses.append(status)


def _summary_state(out: Path, kept: bool) -> str:
    summary = out / "summary.json"
    if not kept:
        return "pass --out to keep the GCU's summary"
    return f"the GCU's summary is at {summary}" if summary.is_file() else "the GCU wrote no summary"


def _recording_state(out: Path, statuses: Sequence[dict[str, Any]]) -> str:
    """What the logger's file holds, from its status lines: ``done`` once it closed the file,
    ``saved`` after each save during the run (`dcuav.common.runtime.logger`)."""
    path = out / "recording.rrd"
    if not path.is_file():
        return f"no recording was written ({path} is missing)"
    events = {s.get("event"): s for s in statuses}  # the last of each kind
    closed, saved = events.get("done"), events.get("saved")
    if closed is not None:
        return f"the recording at {path} was closed complete"
    if saved is None:
        return f"{path} is incomplete (no save of it was announced)"
    t = saved.get("sim_time_s")
    held = "the scene only" if t is None else f"the run up to t={t:g} s (simulated time)"
    return f"the partial recording at {path} holds {held}, as of its last save"


def _recorder_failed(code: int | None, out: Path, *, kept: bool, statuses=()) -> None:
    """A run whose logger failed is a failed run: says how it ended and what its file holds."""
    from dcuav.common.runtime.forkserver import exit_text

    how = "did not end after the run" if code is None else exit_text(code)
    raise LaunchError(
        f"the logger (recorder) {how}: {_recording_state(out, statuses)}; "
        f"{_summary_state(out, kept)}"
    )


def _fork_server_failed(launcher: Launcher, out: Path, *, kept: bool) -> None:
    """A fork server that died during the run took its children's exit codes with it (it was
    their parent): the run cannot be judged by them, and it is the server that failed, not the
    GCU or a UAV (which run on; the GCU has reported the run done by now)."""
    death = _fork_server_death(launcher)
    lost = [n for n, c in launcher.children.items() if not getattr(c.proc, "exit_known", True)]
    if not death or not lost:
        return
    recorder = launcher.children.get("recorder")
    recording = "" if recorder is None else f"; {_recording_state(out, recorder.statuses)}"
    raise LaunchError(
        f"{death} during the run: the exit codes of {', '.join(lost)} are unknown (the GCU "
        f"reported the run done; {_summary_state(out, kept)}){recording}"
    )


def run_multiprocess(
    scenario: str,
    out_dir: str | Path | None = None,
    *,
    record: bool = True,
    rate_hz: float | None = None,
    progress: bool = True,
    viewer: bool = False,
    serve: bool = False,
    timeout_s: float | None = None,
    stall_timeout_s: float = 300.0,
    fork: bool = True,
    lease_ms: int | None = None,
    faults: str | None = None,
) -> dict[str, Any]:
    """Fly `scenario` with one OS process per role; returns the summary (issue 3's contract).

    out_dir: where ``summary.json`` (and ``recording.rrd``) go, checked before anything starts
    (`check_out_dir`: `CliError` if it cannot be written); None keeps them in a temporary
    directory that is removed afterwards. record: start the logger (viewer, serve: it also
    opens a live Rerun viewer, or serves a web viewer on loopback). rate_hz: real-time mode
    (steps per wall-clock second) instead of lockstep. timeout_s: bound on the whole run's wall
    time (None: none, but a GCU silent for `stall_timeout_s` aborts the run). fork: False
    starts every process as a fresh interpreter instead of forking it from the fork server
    (the benchmarks' baseline). lease_ms: the bus lease of every process (None: the service
    default, `dcuav.common.net.bus.BusConfig`): how long a process may stall before the others
    drop it. faults: a `dcuav.common.net.faults` spec applied to what the GCU and every UAV
    publish (None: none).
    """
    try:
        name, uav_ids, duration_s = _scenario_uav_ids(scenario)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    if rate_hz is not None and not rate_hz > 0:
        raise CliError(f"--rate must be > 0, got {rate_hz!r}")
    if (viewer or serve) and not record:
        raise CliError("--viewer and --serve show the recording: drop --no-record")
    if viewer:
        from dcuav.common.runtime.logger import LoggerError, check_display

        try:
            check_display()
        except LoggerError as exc:
            raise CliError(str(exc)) from None
    if out_dir is not None:
        check_out_dir(out_dir)  # before any process starts: not a crash after the flight
    tmp = Path(tempfile.mkdtemp(prefix="dcuav-"))
    out = Path(out_dir) if out_dir is not None else tmp / "out"
    out.mkdir(parents=True, exist_ok=True)
    # Kept as it is (``_`` included: `dcuav.common.net.wire.check_name` allows it), as every service
    # derives it, so all the processes of a run agree on one id.
    run_id = f"{name[:40]}-{os.getpid()}-{secrets.token_hex(3)}"
    endpoint = f"unixsock-stream/{tmp}/gcu.sock"
    launcher = Launcher()
    bar = _Progress(name, progress)
    started = time.monotonic()
    try:
        with _terminate_on_sigterm():
            creds = _auth_args(tmp, run_id, uav_ids)
            if lease_ms is not None:
                creds = [*creds, "--lease-ms", str(int(lease_ms))]
            if faults:  # the logger publishes nothing: for it the flag changes nothing
                creds = [*creds, "--faults", faults]
            join_s = max(JOIN_TIMEOUT_S, READY_TIMEOUT_S + JOIN_S_PER_UAV * len(uav_ids))
            gcu_args = [
                "gcu", scenario, "--run", run_id, "--mode", "peer", "--listen", endpoint,
                "--out", str(out), "--status", "--parent-watch", "--join-timeout", f"{join_s:g}",
                *creds,
            ]  # fmt: skip
            if record:
                gcu_args.append("--expect-recorder")
            if rate_hz is not None:
                gcu_args += ["--rate", str(rate_hz)]
            # The clients retry their connection every 50-100 ms until the GCU listens
            # (`BusConfig`), so their start-ups overlap. Forked, the order matters: the GCU
            # and the logger are forked before the first UAV makes the server load the
            # planner (they start meanwhile, and never carry numba).
            start = launcher.start_forked if fork else launcher.start

            start("gcu", gcu_args)
            client = ["--run", run_id, "--mode", "client", "--connect", endpoint, *creds]
            if record:
                start(
                    "recorder",
                    [RECORDER_COMMAND, scenario, *client, "--out", str(out / "recording.rrd"),
                     "--status", "--parent-watch", "--nice", str(RECORDER_NICE),
                     *(["--viewer"] if viewer else []), *(["--serve"] if serve else [])],
                )  # fmt: skip
            for uav_id in uav_ids:
                start(uav_id, ["uav", scenario, "--id", uav_id, *client, "--status",
                               "--parent-watch"])  # fmt: skip
            everyone = ["gcu", *uav_ids] + (["recorder"] if record else [])
            launcher.wait_for(
                lambda n, s: n == "gcu" and s["event"] == "ready",
                READY_TIMEOUT_S,
                "the GCU to listen",
                watch=everyone,
            )
            launcher.wait_for(  # a little longer than the GCU: its error names who is missing
                lambda n, s: n == "gcu" and s["event"] == "started",
                join_s + READY_TIMEOUT_S,
                f"{len(uav_ids)} UAV(s){' and the logger' if record else ''} to join",
                watch=everyone,
            )
            if progress:
                pace = f"{rate_hz:g} Hz" if rate_hz else "lockstep"
                print(
                    f"[{name}] GCU, {len(uav_ids)} UAV process(es)"
                    f"{' and the logger' if record else ''} up in "
                    f"{time.monotonic() - started:.1f} s ({pace})",
                    file=sys.stderr,
                )
            while True:
                limit = stall_timeout_s
                if timeout_s is not None:
                    left = timeout_s - (time.monotonic() - started)
                    if left <= 0:
                        raise LaunchError(f"the run exceeded its wall-time bound of {timeout_s} s")
                    limit = min(limit, left)
                _, status = launcher.wait_for(
                    lambda n, s: n == "gcu" and s["event"] in ("progress", "done"),
                    limit,
                    "progress from the GCU",
                    watch=["gcu"],
                )
                if status["event"] == "done":
                    bar.show(status, force=True)
                    break
                bar.show(status)
            codes = launcher.wait_exit(everyone, 30.0)
            _take_statuses(launcher)
            _fork_server_failed(launcher, out, kept=out_dir is not None)
            if codes.get("gcu") not in (0, 1):
                raise LaunchError(_ended(launcher, "gcu"))
            late = [n for n, c in codes.items() if c is None]
            if late:
                print(f"[{name}] still running after the end, stopped: {', '.join(late)}",
                      file=sys.stderr)  # fmt: skip
            failed = [
                f"{n} ({f'signal {-c}' if c < 0 else f'code {c}'})"
                for n, c in codes.items()
                if n != "recorder" and c not in (None, 0, 1)
            ]
            if failed:
                print(f"[{name}] exited abnormally: {', '.join(failed)}", file=sys.stderr)
            if record and codes.get("recorder") != 0:
                _recorder_failed(codes.get("recorder"), out, kept=out_dir is not None,
                                 statuses=launcher.children["recorder"].statuses)  # fmt: skip
        summary_path = out / "summary.json"
        try:
            return json.loads(summary_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise LaunchError(f"no readable summary at {summary_path}: {exc}") from None
    finally:
        launcher.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)
