"""The service commands for deployment: ``dcuav gcu SCENARIO`` and ``dcuav uav SCENARIO --id ID``.

Each runs one node (`dcuav.gcu.node.GcuNode`, `dcuav.uav.node.UavNode`) until the run ends, SIGINT
or SIGTERM. Zenoh settings come from flags, else the environment (`dcuav.common.net.bus`:
``DCUAV_ZENOH_MODE``, ``DCUAV_ZENOH_LISTEN``, ``DCUAV_ZENOH_CONNECT``, ``DCUAV_ZENOH_LEASE_MS``),
else these defaults: the GCU is a peer listening on ``tcp/127.0.0.1:7447``, a UAV a client
connecting to it. Endpoints must be loopback unless ``--allow-remote``.

``--auth DIR`` (else ``$DCUAV_AUTH_DIR``): the process joins as its role (``gcu``,
``recorder``, or its UAV id) with ``DIR/<role>.json``; a process that listens (the GCU as the
hub) also checks everybody's credentials and rights with ``DIR/users.txt`` and
``DIR/acl.json5`` (`dcuav.common.net.auth`; ``dcuav auth SCENARIO --out DIR`` writes them all).
Without it, a TCP (or any non-unix-socket) endpoint is refused (exit 2) unless ``--insecure``:
whoever reaches it could command the UAVs. A unix socket in a private directory is protected by
its permissions and allowed without authentication.

``--status`` prints machine-readable ``@dcuav {json}`` lines for `dcuav.common.runtime.launch`;
``--parent-watch`` stops the node when its stdin closes (the launcher died).

The run id (``--run``, else ``$DCUAV_RUN``, else the scenario name) is used as given, from
every source alike, so the GCU and the UAVs of one run always share one key space; it must
match `dcuav.common.net.wire`'s name pattern (letters, digits, ``_``, ``-``).

A UAV waits at most ``--join-timeout`` (default 120 s, like the GCU) for the GCU to appear
(connecting to its hub included: it exits with code 3 and one line within the timeout plus
about a second), and, once the GCU has gone, holds at most ``--orphan-timeout`` (default: until
stopped). Before it joins, it loads the planner's compiled kernels (compiling them on first
use: `dcuav.uav.planner_kernel.load_kernels`). The GCU checks its ``--out`` before it starts.

Exit codes:

- 0: GCU: the summary is ``ok``; UAV: the run ended normally (the GCU's RunDone);
- 1: GCU: the run ended, the summary is not ``ok`` (summary.json is written);
- 2: a bad argument (`CliError`);
- 3: the bus or a peer failed (`dcuav.common.net.bus.BusError`, the node's ``NodeError``: the UAVs
  never
  joined, no GCU within ``--join-timeout``, a negotiation without end);
- 4: the node crashed (any other exception: a bug); a status ``error`` line and the
  traceback summary go to stderr;
- 130: stopped by SIGINT/SIGTERM (or stdin closing with ``--parent-watch``); UAV: also when
  it held longer than ``--orphan-timeout`` without a GCU.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from dcuav.common.runtime.process import (
    EXIT_CRASHED,
    EXIT_FAILED,
    EXIT_NOT_OK,
    EXIT_OK,
    EXIT_STOPPED,
    CliError,
    check_out_dir,
    status_line,
)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_RUN = "DCUAV_RUN"
ENV_AUTH_DIR = "DCUAV_AUTH_DIR"  # = dcuav.common.net.auth.ENV_AUTH_DIR (not imported: startup)


def add_bus_flags(p: argparse.ArgumentParser) -> None:
    """Add the flags every service shares: the run id, Zenoh settings, --status and
    --parent-watch (read back by `bus_config`, `run_id`, `status_printer`)."""
    g = p.add_argument_group("zenoh (flags override DCUAV_ZENOH_* environment variables)")
    g.add_argument(
        "--run",
        default=None,
        help=f"run id: keys are dcuav/<run>/... (default: ${ENV_RUN}, else the scenario name)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help="zenoh mode (env DCUAV_ZENOH_MODE)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (env DCUAV_ZENOH_LISTEN, comma-separated)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to, repeatable (env DCUAV_ZENOH_CONNECT)",
    )
    g.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        help="lease announced to the others (ms): how fast they notice that this node died "
        "(env DCUAV_ZENOH_LEASE_MS, default 10000: a stall shorter than that is not a death)",
    )
    g.add_argument(
        "--faults",
        default=None,
        metavar="SPEC",
        help="inject faults into what this node publishes, e.g. drop=0.05,delay_ms=50 "
        "(env DCUAV_FAULTS; dcuav.common.net.faults)",
    )
    g.add_argument("--allow-remote", action="store_true", help="permit non-loopback endpoints")
    g.add_argument(
        "--auth",
        type=Path,
        default=None,
        metavar="DIR",
        help="authenticate with DIR/<role>.json (written by `dcuav auth`); a node that listens "
        f"also enforces DIR/users.txt and DIR/acl.json5 (env {ENV_AUTH_DIR})",
    )
    g.add_argument(
        "--tls",
        type=Path,
        default=None,
        metavar="DIR",
        help="mutual TLS on tls/ endpoints with DIR/ca.pem, DIR/<role>.pem and DIR/<role>.key "
        "(env DCUAV_TLS_DIR)",
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="allow a TCP (or other non-unix-socket) endpoint without --auth: anyone who "
        "reaches it may publish anything",
    )
    g.add_argument("--status", action="store_true", help="print @dcuav status lines")
    g.add_argument("--parent-watch", action="store_true", help="stop when stdin closes")


def register(sub) -> None:
    gcu = sub.add_parser(
        "gcu",
        help="run the GCU service (world, clock, supervisor) over Zenoh",
        description="The Ground Control Unit of one run: owns the world and the clock, checks "
        "every proposed plan, deconflicts UAVs, writes summary.json.",
    )
    gcu.add_argument("scenario", help="shipped scenario name or TOML file")
    gcu.add_argument("--out", type=Path, default=None, help="directory for summary.json")
    gcu.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="real-time mode: simulated steps per wall-clock second (default: lockstep)",
    )
    gcu.add_argument(
        "--expect-recorder", action="store_true", help="start the clock only once the logger is up"
    )
    gcu.add_argument(
        "--join-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="how long to wait for every UAV to join (s)",
    )
    gcu.add_argument(
        "--step-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="how long to wait for a UAV's report before declaring it lost (s)",
    )
    add_bus_flags(gcu)
    gcu.set_defaults(func=cmd_gcu)

    uav = sub.add_parser(
        "uav",
        help="run one UAV service (DC planner) over Zenoh",
        description="One UAV: plans with the DC planner, proposes, flies only approved plans, "
        "holds if the GCU disappears.",
    )
    uav.add_argument("scenario", help="shipped scenario name or TOML file")
    uav.add_argument("--id", required=True, dest="uav_id", help="the UAV id in the scenario")
    uav.add_argument(
        "--orphan-timeout",
        type=float,
        default=None,
        metavar="S",
        help="exit after holding this long without a GCU (s; default: hold until stopped)",
    )
    uav.add_argument(
        "--join-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="how long to wait for the GCU to appear, connecting to the hub included, before "
        "giving up with exit code 3 (s)",
    )
    add_bus_flags(uav)
    uav.set_defaults(func=cmd_uav)


def bus_config(args: argparse.Namespace, *, default_mode: str, role: str | None = None):
    """The `BusConfig` of a service: flags, else the environment, else the defaults; with the
    credentials of `role` (default: the command's, ``gcu``, ``recorder`` or the UAV id) from
    ``--auth`` / ``$DCUAV_AUTH_DIR``. Without them, only unix-socket endpoints are accepted
    unless ``--insecure`` (CliError naming the flag)."""
    from dcuav.common.net.bus import BusConfig, BusError

    try:
        config = BusConfig.from_env(
            default_mode=default_mode,
            default_endpoint=DEFAULT_ENDPOINT,
            mode=args.mode,
            listen=tuple(args.listen) if args.listen else None,
            connect=tuple(args.connect) if args.connect else None,
            lease_ms=args.lease_ms,
            allow_remote=True if args.allow_remote else None,
            faults=getattr(args, "faults", None),
            tls=_tls_files(args, role),
        )
    except BusError as exc:
        raise CliError(str(exc)) from None
    return _with_auth(args, config, role)


def _role_of(args: argparse.Namespace) -> str:
    command = getattr(args, "command", None)
    if command == "uav":
        return args.uav_id
    return {"gcu": "gcu", "record": "recorder"}.get(command, command or "?")


def _with_auth(args: argparse.Namespace, config, role: str | None):
    """`config` with the role's credentials, or refused: a node on a TCP (or any non-unix)
    endpoint without them would obey anyone who reaches it."""
    import dataclasses

    from dcuav.common.net import auth

    flag, auth_dir = "--auth", getattr(args, "auth", None)
    if auth_dir is None and os.environ.get(ENV_AUTH_DIR, "").strip():
        flag, auth_dir = ENV_AUTH_DIR, Path(os.environ[ENV_AUTH_DIR].strip())
    if auth_dir is None:
        exposed = [e for e in (*config.listen, *config.connect) if not e.startswith("unixsock-")]
        if exposed and not getattr(args, "insecure", False):
            raise CliError(
                f"{exposed[0]} is not a unix socket: pass --auth DIR (credentials from `dcuav "
                f"auth`, or {ENV_AUTH_DIR}), or --insecure to accept anyone on it"
            )
        return config
    role = role or _role_of(args)
    try:
        # A node that listens is a hub: it checks the others' credentials and rights.
        return dataclasses.replace(config, auth=auth.load(auth_dir, role, hub=bool(config.listen)))
    except auth.AuthError as exc:
        raise CliError(f"{flag}: {exc}") from None


def _tls_files(args: argparse.Namespace, role: str | None):
    """The role's TLS files from ``--tls`` / ``$DCUAV_TLS_DIR``, or None (not given)."""
    from dcuav.common.net import auth

    flag, tls_dir = "--tls", getattr(args, "tls", None)
    if tls_dir is None and os.environ.get(auth.ENV_TLS_DIR, "").strip():
        flag, tls_dir = auth.ENV_TLS_DIR, Path(os.environ[auth.ENV_TLS_DIR].strip())
    if tls_dir is None:
        return None
    try:
        return auth.load_tls(tls_dir, role or _role_of(args))
    except auth.AuthError as exc:
        raise CliError(f"{flag}: {exc}") from None


def load_scenario(name: str):
    """`Scenario.load(name)` (a shipped name or a TOML file); CliError naming the problem."""
    from dcuav.common.domain.scenario import Scenario

    try:
        return Scenario.load(name)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None


def run_id(args: argparse.Namespace, scenario) -> str:
    """The run id: ``--run``, else ``$DCUAV_RUN``, else the scenario name, used as given
    (one rule for every source, so every process of a run agrees); CliError if invalid."""
    from dcuav.common.net import wire

    run = args.run or os.environ.get(ENV_RUN) or scenario.name
    try:
        return wire.check_name("run", run)
    except wire.WireError as exc:
        raise CliError(f"--run: {exc}") from None


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event, parent_watch: bool) -> Iterator[None]:
    """SIGINT/SIGTERM (and stdin EOF with `parent_watch`) set `stop`; a second signal raises."""

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    if parent_watch:
        fd = sys.stdin.fileno()

        def watch() -> None:
            # os.read on the raw descriptor: a buffered reader's lock held by a daemon thread
            # aborts the interpreter at exit.
            with contextlib.suppress(OSError):
                while os.read(fd, 4096):
                    pass
            stop.set()

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        # The outcome is decided: a late SIGTERM (compose stopping the stack after another
        # service ended) must not turn exit code 0 into 143.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def status_printer(enabled: bool):
    """``emit(event, **fields)``: prints one ``@dcuav {json}`` status line (thread-safe) when
    `enabled`, else does nothing."""

    lock = threading.Lock()

    def emit(event: str, **fields) -> None:
        if enabled:
            # The launcher gone (its pipe closed): the line has no reader; the node goes on
            # (`--parent-watch` stops it), it never dies of a status line.
            with lock, contextlib.suppress(BrokenPipeError, ValueError):
                print(status_line(event, **fields), flush=True)

    return emit


def _crashed(emit, who: str, exc: BaseException) -> int:
    """Report an unexpected exception (status ``error`` line, traceback summary on stderr)."""
    import traceback

    emit("error", message=f"{type(exc).__name__}: {exc}", crashed=True)
    print(f"{who}: crashed: {type(exc).__name__}: {exc}", file=sys.stderr)
    print("".join(traceback.format_exception(exc, limit=-8)), file=sys.stderr, end="")
    return EXIT_CRASHED


def cmd_gcu(args: argparse.Namespace) -> int:
    from dcuav.gcu.node import GcuNode

    scenario = load_scenario(args.scenario)
    if args.rate is not None and not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    if args.out is not None:
        check_out_dir(args.out)  # now, not when the run is over
    emit = status_printer(args.status)
    stop = threading.Event()
    node = GcuNode(
        scenario,
        run=run_id(args, scenario),
        bus=bus_config(args, default_mode="peer"),
        out_dir=args.out,
        rate_hz=args.rate,
        expect_recorder=args.expect_recorder,
        join_timeout_s=args.join_timeout,
        step_timeout_s=args.step_timeout,
        on_status=emit,
    )
    failed, summary = _serve(node, "dcuav gcu", emit, stop, args.parent_watch, run=node.run_id)
    if failed is not None:
        return failed
    if summary is None:
        return EXIT_STOPPED
    return EXIT_OK if summary.get("ok") else EXIT_NOT_OK


def cmd_uav(args: argparse.Namespace) -> int:
    from dcuav.uav.node import UavNode

    scenario = load_scenario(args.scenario)
    if args.uav_id not in [u.id for u in scenario.uavs]:
        known = ", ".join(u.id for u in scenario.uavs)
        raise CliError(f"--id {args.uav_id!r} is not a UAV of {scenario.name} (known: {known})")
    if not args.join_timeout > 0:
        raise CliError(f"--join-timeout must be > 0, got {args.join_timeout}")
    run, bus = run_id(args, scenario), bus_config(args, default_mode="client")
    # The planner's kernels before joining (compiled on first use, announced on stderr; a
    # child of the fork server has them already): not in the middle of the first step.
    from dcuav.uav.planner_kernel import load_kernels

    load_kernels()
    emit = status_printer(args.status)
    stop = threading.Event()
    node = UavNode(
        scenario,
        args.uav_id,
        run=run,
        bus=bus,
        orphan_timeout_s=args.orphan_timeout,
        join_timeout_s=args.join_timeout,
        on_status=emit,
    )
    failed, ended = _serve(
        node, f"dcuav uav {args.uav_id}", emit, stop, args.parent_watch, uav_id=args.uav_id
    )
    if failed is not None:
        return failed
    return EXIT_OK if ended else EXIT_STOPPED


def _serve(node, name: str, emit, stop: threading.Event, parent_watch: bool, **ready):
    """A node's whole lifecycle under the signal handlers: (None, what `run` returned), or
    (an exit code, None) when it failed: EXIT_FAILED for the bus or a peer, the crash code
    for a bug (never 1, which means "summary not ok")."""
    from dcuav.common.net.bus import BusError, NodeError

    with stop_on_signals(stop, parent_watch):
        try:
            node.configure()
            node.activate()
            emit("ready", **ready)
            return None, node.run(stop)
        except (BusError, NodeError) as exc:
            emit("error", message=str(exc))
            print(f"{name}: {exc}", file=sys.stderr)
            return EXIT_FAILED, None
        except Exception as exc:  # a bug: say so with a code of its own
            return _crashed(emit, name, exc), None
        finally:
            node.shutdown()


# ``python -m dcuav.common.runtime.services COMMAND ...``: `dcuav.common.runtime.launch` with
# fork=False.
if __name__ == "__main__":
    from dcuav.common.runtime import process

    process.exit_without_teardown(process.main())
