"""The logger process: `dcuav record SCENARIO`, one `.rrd` recording per run (issue 5).

`LoggerNode` subscribes to the whole key space of one run (``dcuav/<run>/**``, see
`dcuav.common.net.wire`) into a FIFO held by zenoh, decodes every sample at the edge
(`dcuav.common.net.wire`: an invalid message is dropped, counted and logged with its reason; the
node keeps running) and feeds what arrived, on its own thread, to a
`dcuav.common.recording.recorder.Recorder`. Its liveliness token ``dcuav/<run>/alive/recorder`` is
declared once the subscriber is, while rerun is still being imported on a thread of its own, so a
GCU that waits for it before starting the clock loses nothing and waits for nobody's start-up but
the bus's. The run ends on its `RunDone`, on SIGINT or SIGTERM, after `idle_timeout_s` without
traffic, when no GCU has appeared (its liveliness token ``dcuav/<run>/alive/gcu``) within
`join_timeout_s`, or `gone_timeout_s` after the GCU's token disappeared with no `RunDone` (``dcuav
record`` bounds both by default: `JOIN_TIMEOUT_S`, `GONE_TIMEOUT_S`, so it never waits forever for a
run that is not coming). Then the node leaves the bus at once (the GCU, which waits for its token to
go, is not held up by the recording), records what it has received and flushes the file, in every
case; the process exits once the file is complete, which is what `dcuav.common.runtime.launch` waits
for.

The file survives a killed logger (issue 14). The recording is kept in memory (rerun's memory
sink) and saved whole: once rerun is ready (the scene, before any message is recorded), then
whenever something new was recorded and the last save is `SAVE_EVERY_S` (1 s) old (checked
before each message is recorded and, while the bus is quiet, every `poll_s`), and at the end.
A save encodes everything recorded so far as one complete ``.rrd`` (footer and manifest
included: `rerun rrd verify` accepts it) into ``.NAME.tmp`` beside the file, then renames it
over the file (an atomic replace). Whatever ends the logger, SIGKILL included, or the whole run
(every process of ``dcuav run`` killed at once), the file is therefore either absent or a
complete recording of everything recorded up to its last save, which came at most
`SAVE_EVERY_S` plus one message's recording and one save before the kill (or, once a save
takes more than a tenth of a second, i.e. recordings beyond ~2 MB, `SAVE_SPACING` times its
duration: saving a whole file each second would not scale). Absent: killed before
the first save, i.e. before rerun's start-up ended (~1.5 s into ``dcuav run`` on an idle
machine, later on a busy one, where the logger runs at a lower priority; a short lockstep run
is often over by then, its messages queued and recorded afterwards, so a logger killed during
such a flight leaves no file); an earlier run's file is removed once rerun is ready. A kill
during a save may leave ``.NAME.tmp`` beside the file. With ``--status`` each save during the
run is announced (``saved``: path, ``sim_time_s`` the file holds the run up to, bytes), which
`dcuav run` quotes when the logger dies. Not covered: messages that had reached the logger but
were still queued for recording (a logger behind the bus), and a crash of the machine itself
(nothing is fsynced).

Why not rerun's file sink: it streams the file as it goes, but writes the footer only when the
stream closes, so a killed logger left a file that ``rerun rrd verify`` refuses ("Missing RRD
footer"; killed 2.2-7 s into ``dcuav run case2 --rate 5``: 6 of 6); a rerun flush writes no
footer, and two complete streams appended into one file do not verify either ("More than one
RRD manifest"). The price of saving whole: each save re-encodes the whole recording, 30-60 ms
of CPU per MB of file (measured; case2 ends at ~0.25 MB in lockstep, ~0.5 MB at ``--rate 5``,
grid10 at 1.5-2.4 MB), so a real-time run spends about that per second of flight, growing with
the file; and the recording is held in memory until the end (~6 times the file's size: +17 MB
for a 2.9 MB recording). A live viewer (``--viewer``, ``--serve``) gets the same calls through a
second stream of the same recording id.

Run it as ``dcuav record ...`` (`dcuav run` forks it from its fork server, which has
imported this module, not rerun; with ``fork=False`` it starts the command in a fresh
interpreter) or ``python -m dcuav.common.runtime.logger record ...``.

Viewers (never started by the tests):

- ``--viewer`` starts a native Rerun viewer (``rerun --bind 127.0.0.1 --port P``) and streams to
  it live, besides the file; it needs a display (on Linux ``DISPLAY`` or ``WAYLAND_DISPLAY``,
  checked first), and a viewer that fails to start is reported with its last stderr lines;
- ``--serve`` starts ``rerun --serve-web --bind 127.0.0.1`` (a gRPC proxy and the web viewer,
  both on loopback only; the SDK's own ``serve_grpc`` binds 0.0.0.0) and streams to it; open
  the printed ``http://127.0.0.1:...`` address in a browser.

Both keep running after the run (they hold the data for a late viewer): they are started in
their own session and their pid is printed; stop them with ``kill PID``.

Heavy imports (rerun, zenoh) happen inside the functions: ``dcuav`` loads this module for its
command line only.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import math
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

log = logging.getLogger("dcuav.logger")

APP_ID = "dcuav"
DEFAULT_VIEWER_PORT = 9876
DEFAULT_GRPC_PORT = 9877
DEFAULT_WEB_PORT = 9090
SERVER_START_TIMEOUT_S = 15.0
FIFO_CAPACITY = 1 << 16  # samples zenoh holds for the logger while it is busy
QUIET_FLUSH_S = 0.25  # wall time between flushes of the recorder while the bus is quiet
JOIN_TIMEOUT_S = 120.0  # `dcuav record`: no GCU token within this long ends the recording
GONE_TIMEOUT_S = 10.0  # ... nor traffic for this long after the GCU's token disappeared
# After `RunDone`, asking the GCU's archive for proposals the bus did not bring (one get).
RECOVER_TIMEOUT_S = 5.0
# The recording file is saved whole at most this long after the last save (module docstring).
SAVE_EVERY_S = 1.0
# A save re-encodes the whole recording (~30-60 ms of CPU per MB): saves are at least this many
# times their own duration apart, so they take at most ~1/SAVE_SPACING of the logger's time
# (every second up to ~2 MB; a 50 MB recording is saved every ~20-30 s).
SAVE_SPACING = 10.0


class LoggerError(RuntimeError):
    """The recording could not be set up (a viewer or server that did not start)."""


# ---------------------------------------------------------------------------------------------
# Viewers, on loopback only.
def _rerun_cli() -> list[str]:
    """The rerun binary itself (not the ``rerun`` Python wrapper, which would sit between our
    signals and the server): RERUN_CLI_PATH, else the one rerun-sdk ships."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return [override]
    import rerun_cli

    binary = Path(rerun_cli.__file__).resolve().parent / "rerun"
    if not binary.exists():
        raise LoggerError(f"no rerun binary at {binary} (is rerun-sdk installed?)")
    return [str(binary)]


def _port_in_use(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _check_ports_free(*ports: int) -> None:
    """Refuse ports something already listens on (an old viewer left running): whatever
    answered there would not be the viewer this run starts."""
    for port in ports:
        if _port_in_use(port):
            raise LoggerError(
                f"127.0.0.1:{port} is already in use (a viewer left running?): stop it or pick "
                "another port (--viewer-port, --grpc-port, --web-port)"
            )


def _listening_inodes(port: int) -> set[str]:
    """Socket inodes listening on `port` (Linux /proc; empty where there is none)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            next(f, None)
            for line in f:
                cols = line.split()
                if len(cols) > 9 and cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                    found.add(cols[9])
    return found


def _owns_port(pid: int, port: int) -> bool:
    """Whether process `pid` holds a socket listening on `port` (True where /proc cannot say)."""
    inodes = _listening_inodes(port)
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return not os.path.isdir("/proc/self/fd")  # no /proc: the liveness check must do
    for fd in fds:
        with contextlib.suppress(OSError):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:[") and target[8:-1] in inodes:
                return True
    return False


def check_display(env: Mapping[str, str] | None = None) -> None:
    """A native viewer needs a display: on Linux, `LoggerError` (saying what to do instead)
    when neither ``DISPLAY`` nor ``WAYLAND_DISPLAY`` is set."""
    env = os.environ if env is None else env
    if not sys.platform.startswith("linux") or env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"):
        return
    raise LoggerError(
        "--viewer needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set): use --serve "
        "for a web viewer on 127.0.0.1, or open DIR/recording.rrd later with `rerun`"
    )


def _tail(log: IO[bytes] | None, lines: int = 3) -> str:
    """The last `lines` non-empty lines of what a process wrote to `log`, on one line."""
    if log is None:
        return ""
    with contextlib.suppress(OSError):
        log.seek(0)
        text = log.read()[-4096:].decode(errors="replace")
        kept = [line.strip() for line in text.splitlines() if line.strip()][-lines:]
        return " | ".join(kept)
    return ""


def _wait_listening(
    port: int, timeout_s: float, proc: subprocess.Popen, log: IO[bytes] | None = None
) -> None:
    """Until `proc` itself listens on 127.0.0.1:`port` (alive, owning the socket); `log`, a
    binary file holding its stderr, gives the last lines a failure quotes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            said = _tail(log)
            raise LoggerError(
                f"rerun exited with code {proc.returncode} before listening"
                + (f": {said}" if said else "")
            )
        if _port_in_use(port) and proc.poll() is None and _owns_port(proc.pid, port):
            return
        time.sleep(0.05)
    said = _tail(log)
    raise LoggerError(
        f"rerun did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s"
        + (f": {said}" if said else "")
    )


def _start_detached(cmd: list[str], *ports: int) -> subprocess.Popen:
    """`cmd` in its own session, once it listens on every one of `ports`; stopped if not.
    Its stderr goes to an anonymous temporary file (it outlives this process: a pipe would
    break), read back only to say why it failed."""
    import tempfile

    _check_ports_free(*ports)
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
            start_new_session=True,
        )
        try:
            for port in ports:
                _wait_listening(port, SERVER_START_TIMEOUT_S, proc, log)
        except BaseException:
            stop_viewers([proc])
            raise
    return proc


def stop_viewers(procs) -> None:
    """Terminate (then kill) viewer processes this process started, and reap them."""
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            proc.wait(timeout=5.0)


@dataclass
class ViewerProcess:
    """A Rerun viewer or server started for a run: its process, gRPC url and (web) address."""

    proc: subprocess.Popen
    grpc_url: str
    address: str


def start_viewer(*, port: int = DEFAULT_VIEWER_PORT) -> ViewerProcess:
    """A native viewer listening on 127.0.0.1:`port` (detached: it outlives the run).

    `LoggerError` when the port is taken already, there is no display (`check_display`), or
    the viewer does not listen on the port itself (with the end of what it wrote on stderr).
    """
    _check_ports_free(port)
    check_display()
    proc = _start_detached(
        [*_rerun_cli(), "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"], port
    )
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    return ViewerProcess(proc, url, url)


def start_web_server(
    *, grpc_port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT, web: bool = True
) -> ViewerProcess:
    """A gRPC proxy (and with `web` the web viewer) on loopback only (detached).

    ``rr.serve_grpc()`` binds 0.0.0.0 with no option to change it, hence the CLI.
    """
    cmd = [*_rerun_cli(), "--bind", "127.0.0.1", "--port", str(grpc_port)]
    cmd += ["--serve-web", "--web-viewer-port", str(web_port)] if web else ["--serve-grpc"]
    proc = _start_detached(cmd, *((grpc_port, web_port) if web else (grpc_port,)))
    grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    if web:
        address = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
    else:
        address = grpc_url
    return ViewerProcess(proc, grpc_url, address)


class RecordingFile:
    """The ``.rrd`` file of one recording, saved whole as it goes (the module docstring).

    rec: the stream to log into; it keeps what is logged in memory, and with `grpc_urls` also
    streams it live (a second stream of the same recording, fed the same calls). `save`
    writes the file; `close` saves it a last time and closes the streams.
    """

    def __init__(
        self,
        path: str | Path | None,
        blueprint,
        *,
        recording_id: str,
        grpc_urls: tuple[str, ...] = (),
    ) -> None:
        import rerun as rr

        self.path = None if path is None else Path(path)
        self.saves = 0
        self._saved_at = -math.inf  # perf_counter at the end of the last save
        self._last_save_s = 0.0  # how long it took
        self.save_s = 0.0  # wall time spent saving (encoding and writing)
        self.save_cpu_s = 0.0  # ... and this thread's CPU time in it
        self.bytes = 0  # size of the last save
        self._saved_msgs = -1
        self._memory = None
        self._streams = []
        try:
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._tmp = self.path.with_name(f".{self.path.name}.tmp")
                self._check_writable()
                stream = rr.RecordingStream(APP_ID, recording_id=recording_id)
                self._streams.append(stream)
                if blueprint is not None:  # as a file sink's default layout
                    stream.send_blueprint(blueprint, make_active=False, make_default=True)
                self._memory = stream.memory_recording()
            if grpc_urls:
                live = rr.RecordingStream(APP_ID, recording_id=recording_id)
                self._streams.append(live)
                live.set_sinks(*[rr.GrpcSink(url) for url in grpc_urls],
                               default_blueprint=blueprint)  # fmt: skip
            if not self._streams:  # no file, no viewer: a stream without sinks, as ever
                self._streams.append(rr.RecordingStream(APP_ID, recording_id=recording_id))
        except (OSError, RuntimeError) as exc:
            self._disconnect()
            raise LoggerError(f"cannot write the recording {path}: {exc}") from None
        self.rec = self._streams[0] if len(self._streams) == 1 else _Tee(self._streams)

    def _check_writable(self) -> None:
        """Refuse now a path no save could write (a folder, a read-only place)."""
        if self.path.is_dir():
            raise OSError(f"{self.path} is a directory")
        with open(self._tmp, "wb"):
            pass
        os.unlink(self._tmp)
        # An earlier run's file goes now (as a file sink truncates it): never taken for this
        # run's if this one dies before its first save.
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def save(self, *, force: bool = False) -> bool:
        """Write everything logged so far as a complete file (beside it, then renamed over it),
        unless nothing was logged since the last save, or (unless `force`) the last save ended
        less than `SAVE_SPACING` times its duration ago; True if written."""
        if self._memory is None:
            return False
        if not force and time.perf_counter() - self._saved_at < SAVE_SPACING * self._last_save_s:
            return False
        started, cpu = time.perf_counter(), time.thread_time()
        storage = self._memory.storage
        msgs = storage.num_msgs()  # flushes rerun's batcher
        if msgs == self._saved_msgs:
            return False
        data = storage.concat_as_bytes()
        try:
            with open(self._tmp, "wb") as f:
                f.write(data)
            os.replace(self._tmp, self.path)
        except OSError as exc:
            raise LoggerError(f"cannot save the recording {self.path}: {exc}") from None
        self._saved_msgs = msgs
        self.saves += 1
        self.bytes = len(data)
        self._saved_at = time.perf_counter()
        self._last_save_s = self._saved_at - started
        self.save_s += time.perf_counter() - started
        self.save_cpu_s += time.thread_time() - cpu
        return True

    def close(self) -> None:
        """Save a last time (if anything is new) and close the streams."""
        try:
            for stream in self._streams:
                stream.flush()
            self.save(force=True)
        finally:
            self._disconnect()

    def _disconnect(self) -> None:
        for stream in self._streams:
            with contextlib.suppress(Exception):
                stream.disconnect()


class _Tee:
    """The calls a `Recorder` makes on a recording stream, made on several streams."""

    def __init__(self, streams) -> None:
        self._streams = list(streams)

    def __getattr__(self, name: str):
        methods = [getattr(s, name) for s in self._streams]

        def call(*args, **kwargs):
            result = None
            for method in methods:
                result = method(*args, **kwargs)
            return result

        return call


@contextlib.contextmanager
def recording_file(
    path: str | Path | None,
    blueprint,
    *,
    recording_id: str,
    grpc_urls: tuple[str, ...] = (),
) -> Iterator[RecordingFile]:
    """A `RecordingFile`, closed (saved a last time) on exit whatever happens."""
    out = RecordingFile(path, blueprint, recording_id=recording_id, grpc_urls=grpc_urls)
    try:
        yield out
    finally:
        out.close()


@contextlib.contextmanager
def open_recording(
    path: str | Path | None,
    blueprint,
    *,
    recording_id: str,
    grpc_urls: tuple[str, ...] = (),
) -> Iterator[Any]:
    """A recording stream writing `path` (and streaming to `grpc_urls`), with `blueprint` as
    its default layout; saved and closed on exit whatever happens (`RecordingFile`: a
    recorder made with ``checkpoint=file.save`` also saves it as it goes)."""
    with recording_file(path, blueprint, recording_id=recording_id, grpc_urls=grpc_urls) as out:
        yield out.rec


def _start_viewers(viewer: bool, serve: bool, ports: dict) -> list[ViewerProcess]:
    """The viewers asked for, all started or none (one that fails stops the others)."""
    started: list[ViewerProcess] = []
    try:
        if viewer:
            started.append(start_viewer(port=ports.get("viewer_port", DEFAULT_VIEWER_PORT)))
        if serve:
            started.append(
                start_web_server(
                    grpc_port=ports.get("grpc_port", DEFAULT_GRPC_PORT),
                    web_port=ports.get("web_port", DEFAULT_WEB_PORT),
                )
            )
    except BaseException:
        stop_viewers([v.proc for v in started])
        raise
    return started


@contextlib.contextmanager
def _viewers_kept_on_success(viewer: bool, serve: bool, ports: dict, announce) -> Iterator[list]:
    """The gRPC urls of the viewers asked for, announced; the viewers outlive a recording that
    ends normally (they hold its data), and are stopped if the recording fails (a bus or a
    file that cannot be opened, ...), so a failure leaves none behind."""
    viewers = _start_viewers(viewer, serve, ports)
    for v in viewers:
        announce(
            f"dcuav: Rerun viewer (pid {v.proc.pid}) at {v.address}  (stop: kill {v.proc.pid})"
        )
    try:
        yield [v.grpc_url for v in viewers]
    except Exception:
        if viewers:
            stop_viewers([v.proc for v in viewers])
            announce(
                f"dcuav: stopped the viewer(s) (pid {', '.join(str(v.proc.pid) for v in viewers)})"
            )
        raise


def _announce(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


@contextlib.contextmanager
def run_recording(
    scenario,
    path: str | Path | None,
    *,
    recording_id: str | None = None,
    viewer: bool = False,
    serve: bool = False,
    announce: Callable[[str], None] = _announce,
    **ports: int,
) -> Iterator[Any]:
    """A `Recorder` for one run of `scenario`, writing `path` (DIR/recording.rrd) with the
    default layout, optionally streaming live to a viewer (`viewer`) or a loopback web viewer
    (`serve`); everything flushed on exit. The in-process run uses it as::

        with run_recording(scenario, out_dir / "recording.rrd") as recorder:
            result = run_scenario(scenario, observer=recorder.record)
            recorder.log_summary(result.summary)

    ports: viewer_port, grpc_port, web_port (defaults 9876, 9877, 9090). The file is saved as
    the run goes (at most `SAVE_EVERY_S` after new data, checked at each message recorded).
    """
    from dcuav.common.recording.recorder import Recorder, blueprint_for_scenario

    with (
        _viewers_kept_on_success(viewer, serve, ports, announce) as urls,
        recording_file(
            path,
            blueprint_for_scenario(scenario),
            recording_id=recording_id or scenario.name,
            grpc_urls=tuple(urls),
        ) as out,
        Recorder.for_scenario(
            out.rec, scenario, checkpoint=out.save, checkpoint_every_s=SAVE_EVERY_S
        ) as recorder,
    ):
        yield recorder


# ---------------------------------------------------------------------------------------------
@dataclass
class LoggerStats:
    """What the logger saw: decoded and recorded messages by type, and what it dropped."""

    recorded: Counter = field(default_factory=Counter)
    unrecordable: Counter = field(default_factory=Counter)
    bus: dict[str, Any] = field(default_factory=dict)
    done: bool = False
    reason: str = ""
    # Plan proposals the bus did not bring, taken from the GCU's archive after `RunDone`, and
    # those still missing after that (the recording lacks them: said in the log).
    recovered: int = 0
    missing: int = 0
    # Seconds from the start of the recording (`_record_from_bus`) to: rerun_ready, left_bus,
    # first_recorded, run_done_recorded, closed (the file complete).
    timings_s: dict[str, float] = field(default_factory=dict)
    # Saves of the file (the last one at the end), the wall and CPU time they took, the size.
    saves: int = 0
    save_s: float = 0.0
    save_cpu_s: float = 0.0
    bytes: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "recorded": dict(self.recorded),
            "unrecordable": dict(self.unrecordable),
            "bus": self.bus,
            "done": self.done,
            "reason": self.reason,
            "recovered": self.recovered,
            "missing": self.missing,
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "saves": self.saves,
            "save_s": round(self.save_s, 4),
            "save_cpu_s": round(self.save_cpu_s, 4),
            "bytes": self.bytes,
        }


class LoggerNode:
    """The logger role of one run: configure (subscribe, then announce), receive and run,
    shutdown.

    session: an open zenoh session (the caller owns it). Samples wait in a FIFO on zenoh's side
    (`FIFO_CAPACITY`), not in a Python callback: a callback needs the GIL for every sample,
    and while this process is busy (rerun's start-up, a burst of recording) zenoh's receive
    thread would wait for it and, with the BLOCK congestion control of the runtime, hold back
    the GCU and the UAVs. The thread that calls `receive` and `run` moves them to a backlog,
    decoded (`dcuav.common.net.wire`, at the edge: an invalid sample is dropped, counted and
    logged), and owns the recorder's stream.

    Reception and recording are apart: `receive` queues what arrives while the recorder
    cannot be made yet (rerun's start-up), `run(recorder, ...)` records the backlog and what
    follows. Once the run has ended (its `RunDone`, `stop`, a bound) and what arrived before
    the end is in the backlog, the node leaves the bus (`shutdown`): the GCU, which waits for
    this node's token to go, then ends while the backlog is recorded and the file written.

    What the recording holds does not depend on timing: `RunDone` says how many plan
    proposals the GCU received, and before leaving, a node that saw fewer asks the GCU's
    ``archive`` queryable (a get, answered while the GCU waits for this node's token) for all
    of them and records the ones it lacks, before the `RunDone`. On a starved machine a
    proposal has been seen to reach a spy client of the hub but not the logger (case2 with the
    logger at nice 19, 4 of 6 runs; zenoh's reliable BLOCK delivery notwithstanding).
    """

    def __init__(self, session: Any, run: str, on_end: Callable[[], None] | None = None) -> None:
        from dcuav.common.net import bus, wire

        self.session = session
        self.on_end = on_end  # called once, when the node leaves the bus (the run has ended)
        self.keys = wire.Keys(run)
        self.recorder = None
        self.drops = bus.DropStats()
        self.stats = LoggerStats()
        self._sub = None
        self._gcu = None
        self._token = None
        self.gcu_seen = False
        self.gcu_alive = False
        self._gcu_gone_at: float | None = None
        self._backlog: collections.deque = collections.deque()
        self._ended = False
        self._done = None  # the run's RunDone, once it came
        self._proposals: set[tuple[str, int, int]] = set()  # (uav, step, round) seen
        self._started = self._last = time.monotonic()
        # Monotonic times: the bus left, the first message and the RunDone recorded.
        self.marks: dict[str, float | None] = {
            "left_bus": None,
            "first_recorded": None,
            "run_done_recorded": None,
        }

    def configure(self) -> None:
        """Subscribe to the run's whole key space (and the GCU's liveliness), then declare the
        liveliness token."""
        import zenoh

        self._sub = self.session.declare_subscriber(
            self.keys.all, zenoh.handlers.FifoChannel(FIFO_CAPACITY)
        )
        self._gcu = self.session.liveliness().declare_subscriber(
            self.keys.alive_gcu, zenoh.handlers.FifoChannel(64), history=True
        )
        self._token = self.session.liveliness().declare_token(self.keys.alive_recorder)
        self._started = self._last = time.monotonic()

    def _next(self) -> Any | None:
        """The next decoded message, None when nothing is waiting; invalid samples dropped.

        A sample is valid only as one of the classes its key carries (`wire.Keys.expected_for`)
        and, on a UAV's key, only as that UAV's message: a `RunDone` elsewhere than on ``done``
        does not end the recording, a `UavState` on another UAV's key is not drawn as it.
        """
        from dcuav.common.net import bus, wire

        while (sample := self._sub.try_recv()) is not None:
            try:
                spec = self.keys.expected_for(str(sample.key_expr))
                msg = wire.decode(sample.payload.to_bytes(), spec.types)
                return spec.check_sender(msg)
            except Exception as exc:  # noqa: BLE001 - no sample may stop the logger
                n = self.drops.count(False, bus.drop_reason(exc))
                if n <= 20 or n % 1000 == 0:
                    text = exc if isinstance(exc, wire.WireError) else repr(exc)
                    log.warning(
                        "dropped an invalid message on %s (#%d): %s", sample.key_expr, n, text
                    )
        return None

    def _pull(self, limit: int | None = FIFO_CAPACITY) -> bool:
        """Move what waits in zenoh's FIFO to the backlog (until `limit` messages are queued:
        then the FIFO holds the rest; None: all); True if anything came. A `RunDone` (valid
        only on the run's ``done`` key) ends the reception."""
        came = False
        while (limit is None or len(self._backlog) < limit) and (msg := self._next()) is not None:
            self._backlog.append(msg)
            came = True
            name = type(msg).__name__
            if name == "RunDone":
                self._ended = True
                self._done = msg
            elif name == "Answer" and msg.proposal is not None:
                self._proposals.add((msg.uav_id, msg.step, msg.round))
        if limit is not None and len(self._backlog) >= limit:
            came = True  # stopped by the limit, not by a quiet bus: traffic is still waiting
        if came:
            self._last = time.monotonic()
        return came

    def _poll_gcu(self) -> None:
        """Follow the GCU's liveliness token (PUT: up, DELETE: gone)."""
        import zenoh

        while (sample := self._gcu.try_recv()) is not None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self.gcu_seen |= alive
            if self.gcu_alive and not alive:
                self._gcu_gone_at = time.monotonic()
            self.gcu_alive = alive

    def _give_up(self, join_s: float | None, gone_s: float | None) -> str:
        """Why to stop waiting for the run ("" to go on)."""
        self._poll_gcu()
        now = time.monotonic()
        if join_s is not None and not self.gcu_seen and now - self._started > join_s:
            return f"no GCU joined within {join_s:g} s"
        gone_at = None if self.gcu_alive else self._gcu_gone_at
        if gone_s is not None and gone_at is not None and now - max(gone_at, self._last) > gone_s:
            return f"the GCU left without RunDone ({gone_s:g} s ago)"
        return ""

    def _receive_step(
        self,
        stop: threading.Event,
        idle_timeout_s: float | None,
        join_timeout_s: float | None,
        gone_timeout_s: float | None,
        check_bounds: bool = True,
    ) -> bool:
        """Pull once; end the reception if the run has ended (its `RunDone`, `stop`, a bound;
        the bounds only with `check_bounds`, i.e. when nothing waits to be recorded): then
        whatever is still waiting (it arrived before the end) is pulled too and the node
        leaves the bus. True if anything came."""
        if self._ended and self._token is None:
            return False
        came = self._pull()
        if not self._ended:
            why = ""
            if stop.is_set():
                why = "stopped"
            elif not came and check_bounds:
                idle = time.monotonic() - self._last
                if idle_timeout_s is not None and idle > idle_timeout_s:
                    why = f"no traffic for {idle_timeout_s:g} s"
                else:
                    why = self._give_up(join_timeout_s, gone_timeout_s)
            if why:
                self.stats.reason = why
                self._ended = True
        if self._ended:
            self._pull(limit=None)
            self._recover()
            self.shutdown()
            self.marks["left_bus"] = time.monotonic()
            if self.on_end is not None:
                on_end, self.on_end = self.on_end, None
                on_end()
        return came

    def _recover(self, timeout_s: float = RECOVER_TIMEOUT_S) -> None:
        """Fill the gaps the `RunDone` reveals from the GCU's archive (see the class
        docstring): the missing proposals go into the backlog before the `RunDone`."""
        import zenoh

        from dcuav.common.net import bus, wire

        done = self._done
        if done is None or done.proposals <= len(self._proposals):
            return
        found = []
        try:
            # Every reply is on the same key: zenoh's default consolidation would keep one.
            none = zenoh.ConsolidationMode.NONE
            replies = self.session.get(self.keys.archive, consolidation=none, timeout=timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue  # the timeout's error reply, or the GCU's
                try:
                    msg = wire.decode(reply.ok.payload.to_bytes(), (wire.Answer,))
                except wire.WireError as exc:
                    self.drops.count(False, bus.drop_reason(exc))
                    log.warning("dropped an invalid archive reply: %s", exc)
                    continue
                key = (msg.uav_id, msg.step, msg.round)
                if msg.proposal is not None and key not in self._proposals:
                    self._proposals.add(key)
                    found.append(msg)
        except Exception as exc:  # noqa: BLE001 - the recording goes on without them
            log.warning("could not ask the GCU's archive: %r", exc)
        at = next((i for i, m in enumerate(self._backlog) if m is done), len(self._backlog))
        for msg in reversed(found):
            self._backlog.insert(at, msg)
        self.stats.recovered += len(found)
        self.stats.missing = max(0, done.proposals - len(self._proposals))
        log.info("%d plan proposal(s) the bus did not bring taken from the GCU", len(found))
        if self.stats.missing:
            log.warning("%d plan proposal(s) missing from the recording", self.stats.missing)

    def receive(
        self,
        ready: Callable[[], bool],
        stop: threading.Event,
        *,
        idle_timeout_s: float | None = None,
        join_timeout_s: float | None = None,
        gone_timeout_s: float | None = None,
        poll_s: float = 0.005,
    ) -> None:
        """Queue what arrives until `ready()` (the recorder can be made) or the run ends
        (bounds as in `run`)."""
        bounds = (idle_timeout_s, join_timeout_s, gone_timeout_s)
        while not ready():
            came = self._receive_step(stop, *bounds)
            if self._ended:
                return
            if not came:
                stop.wait(poll_s)

    def handle(self, msg: Any) -> None:
        """Record one decoded message; a message the recorder refuses is counted, not fatal."""
        from dcuav.common.recording.recorder import RecordingError

        name = type(msg).__name__
        self.drops.count(True)
        try:
            self.recorder.record(msg)
        except RecordingError as exc:
            self.stats.unrecordable[name] += 1
            n = sum(self.stats.unrecordable.values())
            if n <= 20 or n % 1000 == 0:
                log.warning("could not record a %s (#%d): %s", name, n, exc)
            return
        self.stats.recorded[name] += 1
        if self.marks["first_recorded"] is None:
            self.marks["first_recorded"] = time.monotonic()
        if name == "RunDone":
            self.marks["run_done_recorded"] = time.monotonic()
            self.stats.done = True
            self.stats.reason = msg.reason

    def run(
        self,
        recorder,
        stop: threading.Event,
        *,
        idle_timeout_s: float | None = None,
        join_timeout_s: float | None = None,
        gone_timeout_s: float | None = None,
        poll_s: float = 0.005,
    ) -> LoggerStats:
        """Record the backlog and what follows until the run has ended: its `RunDone`, `stop`,
        `idle_timeout_s` without any message, no GCU token within `join_timeout_s`, or
        `gone_timeout_s` (without traffic) after the GCU's token disappeared (None: no such
        bound); then the rest of the backlog.

        The FIFO is polled (`poll_s` while it is empty): a blocking receive would not let this
        thread see `stop` or a signal. When nothing waits, what the recorder holds back goes
        out if its last flush is `QUIET_FLUSH_S` old (a live viewer lags by that much at most;
        flushing at every lull of a lockstep run would cost one `send_columns` per entity and
        step), and the recorder's checkpoint (the file's save) runs if it is due (it also
        runs at each message: `Recorder.record`); everything goes out at the end.
        """
        self.recorder = recorder
        bounds = (idle_timeout_s, join_timeout_s, gone_timeout_s)
        while True:
            self._receive_step(stop, *bounds, check_bounds=not self._backlog)
            if self._backlog:
                self.handle(self._backlog.popleft())
                continue
            if self._ended:
                break
            self.recorder.flush_if_older(QUIET_FLUSH_S)  # the bus is quiet: a viewer catches up
            self.recorder.checkpoint_if_due()  # ... and the file holds what came before the lull
            stop.wait(poll_s)
        self.recorder.flush()
        self.stats.bus = self.drops.as_dict()
        return self.stats

    def shutdown(self) -> None:
        """Undeclare the token and the subscriber (before the caller closes the session)."""
        for entity in (self._token, self._gcu, self._sub):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self._token = self._gcu = self._sub = None


def run_logger(
    scenario,
    *,
    run: str,
    bus,
    out: str | Path | None,
    viewer: bool = False,
    serve: bool = False,
    viewer_port: int = DEFAULT_VIEWER_PORT,
    grpc_port: int = DEFAULT_GRPC_PORT,
    web_port: int = DEFAULT_WEB_PORT,
    stop: threading.Event | None = None,
    idle_timeout_s: float | None = None,
    join_timeout_s: float | None = None,
    gone_timeout_s: float | None = None,
    on_ready: Callable[[], None] | None = None,
    on_end: Callable[[], None] | None = None,
    announce: Callable[[str], None] = _announce,
    on_save: Callable[..., None] | None = None,
) -> LoggerStats:
    """Record run `run` of `scenario` (a `Scenario`) from the bus into `out` (an .rrd path).

    bus: the `dcuav.common.net.bus.BusConfig` to join with. viewer / serve: also stream to a native
    viewer / a loopback web viewer (see the module docstring). on_ready: called once the
    subscriber and the liveliness token are declared; on_end: once the run has ended (the
    node leaves the bus), before the rest of what arrived is recorded. idle_timeout_s,
    join_timeout_s, gone_timeout_s: the bounds of `LoggerNode.run` (None: none). on_save:
    called after each save of the file during the run (``path``, ``sim_time_s`` the file holds
    the run up to, ``bytes``, ``saves``: keyword arguments), not after the last one at the end.
    """
    stop = stop or threading.Event()
    bounds = {
        "idle_timeout_s": idle_timeout_s,
        "join_timeout_s": join_timeout_s,
        "gone_timeout_s": gone_timeout_s,
    }
    # Viewers first: one that cannot start fails the logger before it joins the run.
    ports = {"viewer_port": viewer_port, "grpc_port": grpc_port, "web_port": web_port}
    with _viewers_kept_on_success(viewer, serve, ports, announce) as urls:
        return _record_from_bus(
            scenario, run, bus, out, urls, stop, on_ready, on_end, bounds, on_save
        )


def _record_from_bus(
    scenario, run, bus, out, urls, stop, on_ready, on_end, bounds, on_save=None
) -> LoggerStats:
    from dcuav.common.net import bus as bus_mod

    # rerun's start-up (~0.4 s of CPU, measured) overlaps joining the bus and the run itself:
    # the token goes up first, what arrives meanwhile is queued (`LoggerNode.receive`), and a
    # run that ends before rerun is ready is not held up by it (the node leaves the bus).
    started = time.monotonic()
    loader = _RerunLoader()
    with bus_mod.open_session(bus) as session:
        node = LoggerNode(session, run, on_end=on_end)
        try:
            node.configure()
            if on_ready is not None:
                on_ready()
            node.receive(loader.ready, stop, **bounds)
            recorder_cls, blueprint = loader.result(scenario)
            rerun_ready = time.monotonic()
            with recording_file(out, blueprint, recording_id=run, grpc_urls=tuple(urls)) as file:

                def save() -> None:
                    if file.save() and on_save is not None:
                        on_save(path=str(out), sim_time_s=recorder.sim_time_s, bytes=file.bytes,
                                saves=file.saves)  # fmt: skip

                recorder = recorder_cls.for_scenario(
                    file.rec, scenario, checkpoint=save, checkpoint_every_s=SAVE_EVERY_S
                )
                stats = node.run(recorder, stop, **bounds)
            marks = {"rerun_ready": rerun_ready, **node.marks, "closed": time.monotonic()}
            stats.timings_s = {k: t - started for k, t in marks.items() if t is not None}
            stats.saves, stats.bytes = file.saves, file.bytes
            stats.save_s, stats.save_cpu_s = file.save_s, file.save_cpu_s
            return stats
        finally:
            node.shutdown()


class _RerunLoader:
    """Imports rerun (and pyarrow's first array conversion) on a thread of its own, started at
    once; `result` waits for it. Only third-party modules are imported there, so the main
    thread's own imports can never wait on it in a cycle."""

    def __init__(self) -> None:
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._load, name="rerun-import", daemon=True)
        self._thread.start()

    def _load(self) -> None:
        try:
            import numpy as np
            import rerun as rr

            rr.Points3D(np.zeros((1, 3)))  # pyarrow's lazy set-up on the first array
        except Exception as exc:  # noqa: BLE001 - reported by `result`, in the caller's thread
            self._error = exc

    def ready(self) -> bool:
        """Whether the import has ended (well or not)."""
        return not self._thread.is_alive()

    def result(self, scenario):
        """The `Recorder` class and the default layout of `scenario` (LoggerError if rerun
        cannot be imported)."""
        self._thread.join()
        if self._error is not None:
            raise LoggerError(f"cannot start rerun: {self._error}") from None
        try:
            from dcuav.common.recording.recorder import Recorder, blueprint_for_scenario
        except ImportError as exc:
            raise LoggerError(f"cannot start rerun: {exc}") from None
        return Recorder, blueprint_for_scenario(scenario)


AUTOGROUP = Path("/proc/self/autogroup")  # Linux: the scheduling group of this session
AUTOGROUP_RETRY_S = 0.3  # unprivileged writes are refused for 100 ms after any other one


class LowerPriority:
    """The logger's lower CPU priority while the run lasts (``dcuav record --nice N``).

    Why: the logger is an observer; while the run lasts the GCU and the UAVs should have the
    CPU first and the logger what they leave (on two cores, recording a short run otherwise
    slowed its flight by a quarter). `lower` turns two knobs, because Linux weighs the CPU
    between groups first: with autogroups (the default) every session is one group, and the
    children of `dcuav run` each lead a session of their own, so it lowers the nice value of
    the session's group (only when this process leads its session: run from a shell, it
    would lower the shell and its jobs); where autogroups do not apply (disabled, or the
    processes share a cgroup with the cpu controller, as in a container) the threads' own
    nice values rank them, so it lowers every thread's (threads started later inherit it).
    Call it once the logger has joined the run: joining is not slowed. `restore` puts both
    back, idempotent; a group's nice value can always be put back to a value >= 0, the
    threads' only with the privilege to raise a priority (otherwise they stay lowered for
    the little the logger does after the run).
    """

    def __init__(self, by: int) -> None:
        self.by = by
        self._group_before: int | None = None
        self._threads_before: dict[int, int] = {}

    def lower(self) -> None:
        if self.by <= 0:
            return
        if os.getsid(0) == os.getpid():
            before = autogroup_nice()
            if before is not None and _write_autogroup(min(19, before + self.by)):
                self._group_before = before
        for tid in _thread_ids():
            with contextlib.suppress(OSError):
                before = os.getpriority(os.PRIO_PROCESS, tid)
                os.setpriority(os.PRIO_PROCESS, tid, min(19, before + self.by))
                self._threads_before[tid] = before

    def restore(self) -> None:
        if self._group_before is not None:
            _write_autogroup(self._group_before)
            self._group_before = None
        for tid, before in self._threads_before.items():
            with contextlib.suppress(OSError):  # a thread ended, or no privilege to raise it
                os.setpriority(os.PRIO_PROCESS, tid, before)
        self._threads_before = {}


def _thread_ids() -> list[int]:
    """This process's threads (Linux: a nice value is a thread's; elsewhere the process's)."""
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def autogroup_nice() -> int | None:
    """This session's group nice value, or None where it has no group of its own.

    The file reads "/autogroup-123 nice 0"; it reads empty for a session in the kernel's
    default group (one whose processes never called setsid, such as a container's first
    session), and is missing without autogroups.
    """
    try:
        return int(AUTOGROUP.read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None


def _write_autogroup(nice: int) -> bool:
    """Set this session's group nice value; retries while the kernel's rate limit refuses."""
    deadline = time.monotonic() + AUTOGROUP_RETRY_S
    while True:
        try:
            AUTOGROUP.write_text(str(nice))
            return True
        except BlockingIOError:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        except OSError:
            return False


class _NoPandas:
    """A meta path finder that refuses pandas (see `refuse_pandas`)."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"the logger process does not load {name}", name=name)
        return None


def refuse_pandas() -> None:
    """Keep pandas out of this process (the logger process only: call it from its entry).

    pyarrow imports pandas, when it is installed, at its first array conversion only to test
    whether the input is a pandas object (~0.23 s of CPU, measured); rerun's logging never
    passes one. pandas comes with the test extra (``rerun-sdk[catalog]``), not with the
    runtime's dependencies, so this makes a development install behave as a deployed one.
    """
    if "pandas" not in sys.modules and _NoPandas not in sys.meta_path:
        sys.meta_path.insert(0, _NoPandas)


# ---------------------------------------------------------------------------------------------
# `dcuav record`
def register(sub) -> None:
    from dcuav.common.runtime.services import add_bus_flags

    p = sub.add_parser(
        "record",
        help="run the logger service: record one run from Zenoh into an .rrd file",
        description="Subscribes to dcuav/<run>/** and writes one Rerun recording with the "
        "default layout; ends on the run's RunDone, SIGINT or SIGTERM.",
    )
    p.add_argument("scenario", help="shipped scenario name or TOML file")
    p.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    p.add_argument(
        "--viewer",
        action="store_true",
        help="also stream to a native Rerun viewer (needs a display; else --serve)",
    )
    p.add_argument("--serve", action="store_true", help="also serve a web viewer on loopback")
    p.add_argument(
        "--viewer-port",
        type=int,
        default=DEFAULT_VIEWER_PORT,
        metavar="PORT",
        help=f"port of the --viewer on 127.0.0.1 (default {DEFAULT_VIEWER_PORT})",
    )
    p.add_argument(
        "--grpc-port",
        type=int,
        default=DEFAULT_GRPC_PORT,
        metavar="PORT",
        help=f"--serve: port of the gRPC proxy on 127.0.0.1 (default {DEFAULT_GRPC_PORT})",
    )
    p.add_argument(
        "--web-port",
        type=int,
        default=DEFAULT_WEB_PORT,
        metavar="PORT",
        help=f"--serve: port of the web viewer on 127.0.0.1 (default {DEFAULT_WEB_PORT})",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop after this long without any message (default: no such bound)",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=JOIN_TIMEOUT_S,
        metavar="S",
        help=f"stop if no GCU has appeared within S seconds (default {JOIN_TIMEOUT_S:g}; 0: wait "
        "forever)",
    )
    p.add_argument(
        "--gone-timeout",
        type=float,
        default=GONE_TIMEOUT_S,
        metavar="S",
        help="stop S seconds after the GCU left without RunDone, once the bus is quiet "
        f"(default {GONE_TIMEOUT_S:g}; 0: wait forever)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="once joined, until the run ends, run at a CPU priority N steps below the others "
        "(Linux: the nice value of this process's session group when it leads its session, "
        "and of its threads); `dcuav run` passes 10",
    )
    add_bus_flags(p)
    p.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    from dcuav.common.runtime.process import CliError

    if not 0 <= args.nice <= 19:
        raise CliError(f"--nice must be within 0..19, got {args.nice}")
    refuse_pandas()  # this process is the logger (`dcuav record`)
    from dcuav.common.net.bus import BusError
    from dcuav.common.runtime.process import (
        EXIT_FAILED,
        EXIT_NOT_OK,
        EXIT_OK,
        EXIT_STOPPED,
        check_out_dir,
    )
    from dcuav.common.runtime.services import (
        bus_config,
        load_scenario,
        run_id,
        status_printer,
        stop_on_signals,
    )

    scenario = load_scenario(args.scenario)
    run = run_id(args, scenario)
    check_out_dir(args.out.parent, "--out")  # now, not when the run is over
    emit = status_printer(args.status)
    priority = LowerPriority(args.nice)

    def ready() -> None:
        emit("ready", run=run)
        priority.lower()  # once the token is up: joining the run is not slowed

    def saved(**fields) -> None:
        # Without a reader (the launcher gone) the line is lost, never the recording.
        with contextlib.suppress(OSError, ValueError):
            emit("saved", **fields)

    stop = threading.Event()
    with stop_on_signals(stop, args.parent_watch):
        try:
            stats = run_logger(
                scenario,
                run=run,
                bus=bus_config(args, default_mode="client"),
                out=args.out,
                viewer=args.viewer,
                serve=args.serve,
                viewer_port=args.viewer_port,
                grpc_port=args.grpc_port,
                web_port=args.web_port,
                stop=stop,
                idle_timeout_s=args.idle_timeout,
                join_timeout_s=args.join_timeout or None,
                gone_timeout_s=args.gone_timeout or None,
                on_ready=ready,
                on_end=priority.restore,
                on_save=saved,
            )
        except (BusError, LoggerError) as exc:
            emit("error", message=str(exc))
            print(f"dcuav record: {exc}", file=sys.stderr)
            return EXIT_FAILED
        finally:
            priority.restore()
    dropped = stats.bus.get("dropped", 0)
    emit("done", **stats.as_dict())
    if dropped:
        print(f"dcuav record: dropped {dropped} invalid message(s): {stats.bus.get('reasons')}",
              file=sys.stderr)  # fmt: skip
    if stats.recovered or stats.missing:
        print(f"dcuav record: {stats.recovered} plan proposal(s) the bus did not bring taken "
              f"from the GCU's archive, {stats.missing} missing from the recording",
              file=sys.stderr)  # fmt: skip
    if stats.done:
        return EXIT_OK
    return EXIT_STOPPED if stop.is_set() else EXIT_NOT_OK


if __name__ == "__main__":  # ``python -m dcuav.common.runtime.logger record ...``
    from dcuav.common.runtime import process

    process.exit_without_teardown(process.main())
