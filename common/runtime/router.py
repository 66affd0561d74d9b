"""``dcuav router``: a Zenoh router for a compose stack; ``dcuav health``: a container's health.

``dcuav router --listen tcp/[::]:7447 --allow-remote --auth DIR`` opens a zenoh session in
router mode (the Rust router of the zenoh library the project pins: the same code as
``zenohd``, without its plugins) listening on the given endpoints, multicast scouting off, the
admin space off, and with ``--auth DIR`` (else ``$DCUAV_AUTH_DIR``) the hub's side of
authentication: the dictionary ``DIR/users.txt`` that every client's user and password are
checked against, and the access control ``DIR/acl.json5`` (both written by ``dcuav auth``;
`dcuav.common.net.auth` says who may say what). A connection without valid credentials is
refused and a message outside its role's rights is dropped by this router. The router itself
joins nobody, so it needs no ``<role>.json``. Without ``--auth`` a non-unix-socket endpoint
is refused unless ``--insecure``, as for every service. ``--tls DIR`` (else
``$DCUAV_TLS_DIR``): mutual TLS on ``tls/`` endpoints with ``DIR/ca.pem``, ``DIR/router.pem``
and ``DIR/router.key``.

It routes until SIGTERM or SIGINT, then closes its session and exits 0 (stopping is how a
router's work ends); 2 for a bad argument, 3 if the session cannot open (an endpoint taken).

The official image (``eclipse/zenoh`` at the library's version, ``zenohd``) does the same
with ``-c acl.json5 --cfg 'transport/auth/usrpwd/dictionary_file:"users.txt"'``; see
docs/compose.md for when to use which.

``dcuav health`` is the image's HEALTHCHECK: it finds the container's dcuav service in
/proc and exits 0 if a router listens on its endpoint, or if a GCU, UAV or logger holds an
established TCP connection to the port it connects to (what a cut-off or stuck-in-connect
service does not); 1 otherwise, with one line saying why. It reads /proc only: no bus
traffic, no imports beyond the standard library.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
ENV_AUTH_DIR = "DCUAV_AUTH_DIR"
ENV_TLS_DIR = "DCUAV_TLS_DIR"
ROLE = "router"  # the name of its TLS files


def register(sub) -> None:
    p = sub.add_parser(
        "router",
        help="run a zenoh router (the hub of a compose stack) enforcing dcuav's access control",
        description="A zenoh router: listens on --listen, multicast scouting off; with --auth "
        "DIR it checks every client against DIR/users.txt and enforces DIR/acl.json5 (from "
        "`dcuav auth`). Runs until SIGTERM/SIGINT.",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (env DCUAV_ZENOH_LISTEN, comma-separated; "
        f"default {DEFAULT_LISTEN})",
    )
    p.add_argument("--lease-ms", type=int, default=None, help="lease (env DCUAV_ZENOH_LEASE_MS)")
    p.add_argument("--allow-remote", action="store_true", help="permit non-loopback endpoints")
    p.add_argument(
        "--auth",
        type=Path,
        default=None,
        metavar="DIR",
        help="enforce DIR/users.txt and DIR/acl.json5 (written by `dcuav auth`; "
        f"env {ENV_AUTH_DIR})",
    )
    p.add_argument(
        "--tls",
        type=Path,
        default=None,
        metavar="DIR",
        help=f"mutual TLS on tls/ endpoints with DIR/ca.pem, DIR/{ROLE}.pem, DIR/{ROLE}.key "
        f"(env {ENV_TLS_DIR})",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow a non-unix-socket endpoint without --auth: anyone who reaches it may "
        "publish anything",
    )
    p.set_defaults(func=cmd_router)

    h = sub.add_parser(
        "health",
        help="the container health check: is this container's dcuav service on the bus?",
        description="Exit 0 if this container's router listens, or its GCU, UAV or logger "
        "holds a TCP connection to its router; 1 otherwise (reads /proc only).",
    )
    h.set_defaults(func=cmd_health)


def hub_section(auth_dir: Path) -> dict:
    """The zenoh configuration keys of a hub that only checks others (it joins nobody): the
    dictionary of `auth_dir` and its access control, checked; CliError naming a bad file."""
    import json

    import zenoh

    from dcuav.common.net import auth
    from dcuav.common.runtime.process import CliError

    dictionary, acl_path = auth_dir / auth.DICTIONARY, auth_dir / auth.ACL
    for path, what in ((dictionary, "the users it accepts"), (acl_path, "the access control")):
        if not path.is_file():
            raise CliError(f"--auth: {path}: missing ({what}; `dcuav auth` writes it)")
        try:
            path.read_bytes()
        except OSError as exc:
            raise CliError(f"--auth: {path}: cannot read it ({exc.strerror})") from None
    try:
        section = zenoh.Config.from_file(str(acl_path)).get_json("access_control")
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError or a parse error: say where
        reason = " ".join(str(exc).split())[:200]
        raise CliError(
            f"--auth: {acl_path}: not a zenoh access_control section ({reason})"
        ) from None
    acl = json.loads(section)
    if not (isinstance(acl, dict) and acl.get("enabled")):
        raise CliError(f"--auth: {acl_path}: access_control is not enabled")
    return {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary.resolve())}}},
        "access_control": acl,
    }


def router_config(args: argparse.Namespace, env=None) -> dict:
    """The whole zenoh configuration of ``dcuav router`` with `args` (flags, else the
    environment, else the defaults); CliError for a bad setting."""
    from dcuav.common.net import auth
    from dcuav.common.net.bus import BusConfig, BusError
    from dcuav.common.runtime.process import CliError

    env = os.environ if env is None else env
    tls, tls_dir = None, args.tls
    if tls_dir is None and env.get(ENV_TLS_DIR, "").strip():
        tls_dir = Path(env[ENV_TLS_DIR].strip())
    if tls_dir is not None:
        try:
            tls = auth.load_tls(tls_dir, ROLE)
        except auth.AuthError as exc:
            raise CliError(f"--tls: {exc}") from None
    try:
        config = BusConfig.from_env(
            env,
            default_mode="router",
            default_endpoint=DEFAULT_LISTEN,
            mode="router",
            listen=tuple(args.listen) if args.listen else None,
            lease_ms=args.lease_ms,
            allow_remote=True if args.allow_remote else None,
            tls=tls,
        )
    except BusError as exc:
        raise CliError(str(exc)) from None
    auth_dir = args.auth
    if auth_dir is None and env.get(ENV_AUTH_DIR, "").strip():
        auth_dir = Path(env[ENV_AUTH_DIR].strip())
    cfg = config.to_json()
    if auth_dir is None:
        exposed = [e for e in (*config.listen, *config.connect) if not e.startswith("unixsock-")]
        if exposed and not args.insecure:
            raise CliError(
                f"{exposed[0]} is not a unix socket: pass --auth DIR (users.txt and acl.json5 "
                f"from `dcuav auth`, or {ENV_AUTH_DIR}), or --insecure to accept anyone on it"
            )
        return cfg
    hub = hub_section(Path(auth_dir))
    cfg["transport"].update(hub["transport"])
    cfg["access_control"] = hub["access_control"]
    return cfg


def cmd_router(args: argparse.Namespace) -> int:
    import json
    import signal

    import zenoh

    from dcuav.common.net.bus import zenoh_reason
    from dcuav.common.runtime.process import EXIT_FAILED, EXIT_OK

    cfg = router_config(args)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    zenoh.init_log_from_env_or("error")
    try:
        try:
            session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
        except zenoh.ZError as exc:
            print(f"dcuav router: cannot open the router: {zenoh_reason(exc)}", file=sys.stderr)
            return EXIT_FAILED
        try:
            checks = "users and access control enforced" if "access_control" in cfg else "insecure"
            endpoints = ", ".join(cfg["listen"]["endpoints"])
            print(f"dcuav router: listening on {endpoints} ({checks})", file=sys.stderr, flush=True)
            while not stop.wait(3600):
                pass
        finally:
            session.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    print("dcuav router: stopped", file=sys.stderr)
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# The health check.
_TCP_LISTEN, _TCP_ESTABLISHED = "0A", "01"
_COMMANDS = ("router", "gcu", "uav", "record", "run")


def find_service(proc: Path = Path("/proc")) -> tuple[int, str, list[str], dict[str, str]] | None:
    """(pid, command, its arguments, its environment) of the dcuav service in this PID
    namespace (not this health check), or None."""
    me = os.getpid()
    for entry in sorted(proc.iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else 0):
        if not entry.name.isdigit() or int(entry.name) in (me, os.getppid()):
            continue
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        for i, word in enumerate(argv[:-1]):
            if os.path.basename(word) == "dcuav" and argv[i + 1] in _COMMANDS:
                try:
                    raw = (entry / "environ").read_bytes().decode(errors="replace")
                except OSError:
                    raw = ""
                environ = dict(kv.split("=", 1) for kv in raw.split("\0") if "=" in kv)
                return int(entry.name), argv[i + 1], [a for a in argv[i + 2 :] if a], environ
    return None


def _endpoint_ports(argv: list[str], environ: dict[str, str], flag: str, var: str) -> set[int]:
    """The TCP/TLS ports of the service's `flag` endpoints (else those of `var`)."""
    endpoints = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == flag]
    endpoints += [a.split("=", 1)[1] for a in argv if a.startswith(flag + "=")]
    if not endpoints:
        endpoints = [e.strip() for e in environ.get(var, "").split(",") if e.strip()]
    ports = set()
    for e in endpoints:
        proto, _, address = e.partition("/")
        port = address.split("#", 1)[0].rpartition(":")[2]
        if proto in ("tcp", "tls") and port.isdigit():
            ports.add(int(port))
    return ports


def _sockets(proc: Path, state: str) -> list[tuple[int, int]]:
    """(local port, remote port) of this network namespace's TCP sockets in `state`."""
    out = []
    for name in ("tcp", "tcp6"):
        try:
            lines = (proc / "net" / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 3 and f[3] == state:
                out.append((int(f[1].rsplit(":", 1)[1], 16), int(f[2].rsplit(":", 1)[1], 16)))
    return out


def health(proc: Path = Path("/proc")) -> tuple[bool, str]:
    found = find_service(proc)
    if found is None:
        return False, "no dcuav service process in this container"
    pid, command, argv, environ = found
    if command == "router":
        ports = _endpoint_ports(argv, environ, "--listen", "DCUAV_ZENOH_LISTEN") or {7447}
        listening = {local for local, _ in _sockets(proc, _TCP_LISTEN)}
        if ports & listening:
            return True, f"router (pid {pid}) listens on port {min(ports & listening)}"
        return False, f"router (pid {pid}) does not listen on {sorted(ports)}"
    ports = _endpoint_ports(argv, environ, "--connect", "DCUAV_ZENOH_CONNECT")
    if not ports:
        return True, f"{command} (pid {pid}) runs (no TCP endpoint to check)"
    connected = {remote for _, remote in _sockets(proc, _TCP_ESTABLISHED)}
    if ports & connected:
        return True, f"{command} (pid {pid}) is connected to port {min(ports & connected)}"
    return False, f"{command} (pid {pid}) holds no connection to port {sorted(ports)}"


def cmd_health(args: argparse.Namespace) -> int:
    ok, why = health()
    print(("healthy: " if ok else "unhealthy: ") + why)
    return 0 if ok else 1
