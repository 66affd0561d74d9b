"""The logger process: `dcuav record SCENARIO`, one `.rrd` recording per run (issue 5).

`LoggerNode` subscribes to the whole key space of one run (``dcuav/<run>/**``, see
`common.wire`) into a FIFO held by zenoh, decodes every sample at the edge (`common.wire`: an
invalid message is dropped, counted and logged with its reason; the node keeps running) and
feeds what arrived, on its own thread, to a `common.recorder.Recorder`. Its liveliness token
``dcuav/<run>/alive/recorder`` is declared once the subscriber is and before rerun is even
imported, so a GCU that waits for it before starting the clock loses nothing and waits for
nobody's start-up but the bus's. The node ends on the run's `RunDone`, on SIGINT or SIGTERM, or
after `idle_timeout_s` without traffic; the file is flushed in every case.

Run it as ``python -m common.logger record ...`` (what `common.launch` starts) or, once
registered in `common.cli`, as ``dcuav record ...``.

Viewers (never started by the tests):

- ``--viewer`` starts a native Rerun viewer (``rerun --bind 127.0.0.1 --port P``) and streams to
  it live, besides the file;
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
import contextlib
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger("dcuav.logger")

APP_ID = "dcuav"
DEFAULT_VIEWER_PORT = 9876
DEFAULT_GRPC_PORT = 9877
DEFAULT_WEB_PORT = 9090
SERVER_START_TIMEOUT_S = 15.0
FIFO_CAPACITY = 1 << 16  # samples zenoh holds for the logger while it is busy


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


def _wait_listening(port: int, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise LoggerError(f"rerun exited with code {proc.returncode} before listening")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise LoggerError(f"rerun did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")


@dataclass
class ViewerProcess:
    """A Rerun viewer or server started for a run: its process, gRPC url and (web) address."""

    proc: subprocess.Popen
    grpc_url: str
    address: str


def start_viewer(*, port: int = DEFAULT_VIEWER_PORT) -> ViewerProcess:
    """A native viewer listening on 127.0.0.1:`port` (detached: it outlives the run)."""
    proc = subprocess.Popen(
        [*_rerun_cli(), "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    _wait_listening(port, SERVER_START_TIMEOUT_S, proc)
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
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    _wait_listening(grpc_port, SERVER_START_TIMEOUT_S, proc)
    grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    if web:
        _wait_listening(web_port, SERVER_START_TIMEOUT_S, proc)
        address = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
    else:
        address = grpc_url
    return ViewerProcess(proc, grpc_url, address)


@contextlib.contextmanager
def open_recording(
    path: str | Path | None,
    blueprint,
    *,
    recording_id: str,
    grpc_urls: tuple[str, ...] = (),
) -> Iterator[Any]:
    """A `rr.RecordingStream` writing `path` (and streaming to `grpc_urls`), with `blueprint`
    as its default layout; flushed and closed on exit whatever happens (that writes the
    file's footer)."""
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    sinks = []
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    sinks += [rr.GrpcSink(url) for url in grpc_urls]
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    try:
        yield rec
    finally:
        rec.flush()
        rec.disconnect()


def _viewer_urls(viewer: bool, serve: bool, ports: dict, announce) -> list[str]:
    urls = []
    if viewer:
        v = start_viewer(port=ports.get("viewer_port", DEFAULT_VIEWER_PORT))
        announce(f"dcuav: Rerun viewer (pid {v.proc.pid}) at {v.address}")
        urls.append(v.grpc_url)
    if serve:
        w = start_web_server(
            grpc_port=ports.get("grpc_port", DEFAULT_GRPC_PORT),
            web_port=ports.get("web_port", DEFAULT_WEB_PORT),
        )
        announce(f"dcuav: web viewer (pid {w.proc.pid}) at {w.address}  (stop: kill {w.proc.pid})")
        urls.append(w.grpc_url)
    return urls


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

    ports: viewer_port, grpc_port, web_port (defaults 9876, 9877, 9090).
    """
    from common.recorder import Recorder, blueprint_for_scenario

    urls = _viewer_urls(viewer, serve, ports, announce)
    with (
        open_recording(
            path,
            blueprint_for_scenario(scenario),
            recording_id=recording_id or scenario.name,
            grpc_urls=tuple(urls),
        ) as rec,
        Recorder.for_scenario(rec, scenario) as recorder,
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

    def as_dict(self) -> dict[str, Any]:
        return {
            "recorded": dict(self.recorded),
            "unrecordable": dict(self.unrecordable),
            "bus": self.bus,
            "done": self.done,
            "reason": self.reason,
        }


class LoggerNode:
    """The logger role of one run: configure (subscribe, then announce), run, shutdown.

    session: an open zenoh session (the caller owns it). Samples wait in a FIFO on zenoh's side
    (`FIFO_CAPACITY`), not in a Python callback: a callback needs the GIL for every sample,
    and while this process is busy (rerun's start-up, a burst of recording) zenoh's receive
    thread would wait for it and, with the BLOCK congestion control of the runtime, hold back
    the GCU and the UAVs. So the `Recorder` can be attached after `configure`
    (`run(recorder, ...)`): the logger announces itself first, and what arrives meanwhile
    waits. The thread calling `run` decodes (`common.wire`, at the edge: an invalid sample is
    dropped, counted and logged) and owns the recorder's stream.
    """

    def __init__(self, session: Any, run: str) -> None:
        from common import bus, wire

        self.session = session
        self.keys = wire.Keys(run)
        self.recorder = None
        self.drops = bus.DropStats()
        self.stats = LoggerStats()
        self._expected = tuple(wire.message_types().values())
        self._sub = None
        self._token = None

    def configure(self) -> None:
        """Subscribe to the run's whole key space, then declare the liveliness token."""
        import zenoh

        self._sub = self.session.declare_subscriber(
            self.keys.all, zenoh.handlers.FifoChannel(FIFO_CAPACITY)
        )
        self._token = self.session.liveliness().declare_token(self.keys.alive_recorder)

    def _next(self) -> Any | None:
        """The next decoded message, None when nothing is waiting; invalid samples dropped."""
        from common import wire

        while (sample := self._sub.try_recv()) is not None:
            try:
                return wire.decode(sample.payload.to_bytes(), self._expected)
            except wire.WireError as exc:
                reason = str(exc)
            except Exception as exc:  # noqa: BLE001 - no sample may stop the logger
                reason = f"{type(exc).__name__}: {exc}"
            n = self.drops.count(False, reason.split(" (got", 1)[0])
            if n <= 20 or n % 1000 == 0:
                log.warning(
                    "dropped an invalid message on %s (#%d): %s", sample.key_expr, n, reason
                )
        return None

    def handle(self, msg: Any) -> None:
        """Record one decoded message; a message the recorder refuses is counted, not fatal."""
        from common.recorder import RecordingError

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
        if name == "RunDone":
            self.stats.done = True
            self.stats.reason = msg.reason

    def run(
        self,
        recorder,
        stop: threading.Event,
        *,
        idle_timeout_s: float | None = None,
        poll_s: float = 0.005,
    ) -> LoggerStats:
        """Record until `RunDone`, `stop`, or `idle_timeout_s` without any message.

        The FIFO is polled (`poll_s` while it is empty): a blocking receive would not let this
        thread see `stop` or a signal.
        """
        self.recorder = recorder
        last = time.monotonic()
        flushed = True
        while not stop.is_set():
            msg = self._next()
            if msg is None:
                if not flushed:
                    self.recorder.flush()  # the bus is quiet: let a live viewer catch up
                    flushed = True
                if idle_timeout_s is not None and time.monotonic() - last > idle_timeout_s:
                    self.stats.reason = f"no traffic for {idle_timeout_s:g} s"
                    break
                stop.wait(poll_s)
                continue
            last = time.monotonic()
            flushed = False
            self.handle(msg)
            if self.stats.done:
                break
        else:
            self.stats.reason = self.stats.reason or "stopped"
        # Whatever is still waiting arrived before the end: record it too.
        while (msg := self._next()) is not None:
            self.handle(msg)
        self.recorder.flush()
        self.stats.bus = self.drops.as_dict()
        return self.stats

    def shutdown(self) -> None:
        """Undeclare the token and the subscriber (before the caller closes the session)."""
        for entity in (self._token, self._sub):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self._token = self._sub = None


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
    on_ready: Callable[[], None] | None = None,
    announce: Callable[[str], None] = _announce,
) -> LoggerStats:
    """Record run `run` of `scenario` (a `Scenario`) from the bus into `out` (an .rrd path).

    bus: the `common.bus.BusConfig` to join with. viewer / serve: also stream to a native
    viewer / a loopback web viewer (see the module docstring). on_ready: called once the
    subscriber and the liveliness token are declared.
    """
    from common import bus as bus_mod

    stop = stop or threading.Event()
    # Viewers first: one that cannot start fails the logger before it joins the run.
    ports = {"viewer_port": viewer_port, "grpc_port": grpc_port, "web_port": web_port}
    urls = _viewer_urls(viewer, serve, ports, announce)
    with bus_mod.open_session(bus) as session:
        node = LoggerNode(session, run)
        try:
            # The token goes up before rerun's start-up (~1 s of CPU: rerun, then pyarrow's
            # lazy pandas import on the first array): the GCU waits for the token before
            # tick 0, and whatever arrives in the meantime waits in zenoh's FIFO.
            node.configure()
            if on_ready is not None:
                on_ready()
            recorder_cls, blueprint = _start_rerun(scenario)
            with open_recording(out, blueprint, recording_id=run, grpc_urls=tuple(urls)) as rec:
                recorder = recorder_cls.for_scenario(rec, scenario)
                return node.run(recorder, stop, idle_timeout_s=idle_timeout_s)
        finally:
            node.shutdown()


def _start_rerun(scenario):
    """Import rerun; the `Recorder` class and the default layout of `scenario`."""
    try:
        import numpy as np
        import rerun as rr

        from common.recorder import Recorder, blueprint_for_scenario
    except ImportError as exc:
        raise LoggerError(f"cannot start rerun: {exc}") from None
    # The first array conversion imports pandas inside pyarrow when installed: pay it now.
    rr.Points3D(np.zeros((1, 3)))
    return Recorder, blueprint_for_scenario(scenario)


# ---------------------------------------------------------------------------------------------
# `dcuav record`
def register(sub) -> None:
    from common.services import _add_bus_flags

    p = sub.add_parser(
        "record",
        help="run the logger service: record one run from Zenoh into an .rrd file",
        description="Subscribes to dcuav/<run>/** and writes one Rerun recording with the "
        "default layout; ends on the run's RunDone, SIGINT or SIGTERM.",
    )
    p.add_argument("scenario", help="shipped scenario name or TOML file")
    p.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    p.add_argument("--viewer", action="store_true", help="also stream to a native Rerun viewer")
    p.add_argument("--serve", action="store_true", help="also serve a web viewer on loopback")
    p.add_argument("--viewer-port", type=int, default=DEFAULT_VIEWER_PORT, metavar="PORT")
    p.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT, metavar="PORT")
    p.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT, metavar="PORT")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop after this long without any message (default: wait for RunDone)",
    )
    _add_bus_flags(p)
    p.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    from common.bus import BusError
    from common.services import (
        _load_scenario,
        _run_id,
        _status_printer,
        bus_config,
        stop_on_signals,
    )

    scenario = _load_scenario(args.scenario)
    run = _run_id(args, scenario)
    emit = _status_printer(args.status)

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
                on_ready=lambda: emit("ready", run=run),
            )
        except (BusError, LoggerError) as exc:
            emit("error", message=str(exc))
            print(f"dcuav record: {exc}", file=sys.stderr)
            return 3
    dropped = stats.bus.get("dropped", 0)
    emit("done", **stats.as_dict())
    if dropped:
        print(f"dcuav record: dropped {dropped} invalid message(s): {stats.bus.get('reasons')}",
              file=sys.stderr)  # fmt: skip
    if stats.done:
        return 0
    return 130 if stop.is_set() else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m common.logger record ...``: the `record` command without the rest of dcuav."""
    from common.cli import CliError

    parser = argparse.ArgumentParser(prog="dcuav")
    register(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"dcuav record: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dcuav record: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    code = main()
    # Everything is written and closed by now (the recording's footer, the zenoh session):
    # skip the interpreter's teardown, which with rerun loaded takes ~0.2-0.3 s (measured)
    # that the launcher of a run would wait for.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
