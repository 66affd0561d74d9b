"""Zenoh plumbing: configuration from explicit arguments, sessions, counted publishers, receivers.

Topology used by the runtime (see `dcuav.common.runtime.launch`): the GCU is the hub, a ``peer``
that listens on one loopback endpoint (``unixsock-stream/<dir>/gcu.sock`` by default, or
``tcp/127.0.0.1:<port>``); every UAV and the logger are ``client``s connecting to it, so the hub
routes every sample and a logger sees all traffic. Multicast scouting is always off; nothing
listens unless told to (zenoh's default peer listener ``tcp/[::]:0`` is replaced by the explicit
list), and endpoints must be loopback unless ``allow_remote`` is set (``--allow-remote``).
With ``auth`` (`dcuav.common.net.auth.BusAuth`) a node joins as its role, user and password,
and the hub also enforces the dictionary of users and the access control of the run.
Zenoh's errors are reported without the Rust source locations they carry (`zenoh_reason`).

Environment (read only by `BusConfig.from_env`, used by the service commands):
``DCUAV_ZENOH_MODE`` (peer | client | router), ``DCUAV_ZENOH_LISTEN`` and
``DCUAV_ZENOH_CONNECT`` (comma-separated endpoints), ``DCUAV_ZENOH_LEASE_MS``, and
``DCUAV_FAULTS`` (faults injected into what the node publishes: `dcuav.common.net.faults`).

Pitfalls handled here (../shared/NOTES-deps.md): BLOCK congestion control for everything
counted (DROP lost 15-80 % of bursts); a put before the remote subscriber is known is lost, so
`CountedPublisher.wait_matched`; callbacks run on zenoh threads and exceptions in them are only
logged by zenoh, so `Receiver` catches everything and hands decoded messages to a queue that
the node's own thread drains; a callback subscriber alive at exit hangs the interpreter, so
`open_session` closes in ``finally``. Zenoh's ``lowlatency`` unicast transport (with QoS off)
is not used, although it made the logger's share of a run smaller in ad-hoc trials: it drops
a message larger than its batch (64 KiB) and the link stops carrying anything after it
(zenoh 1.10, tried on loopback), and a `RunDone` carries the run's whole summary.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import queue
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from dcuav.common.net import wire
from dcuav.common.net.auth import BusAuth, TlsFiles
from dcuav.common.net.faults import ENV_FAULTS, FaultError, FaultInjector, FaultSpec

log = logging.getLogger("dcuav.bus")

MODES = ("peer", "client", "router")
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
ENV_MODE = "DCUAV_ZENOH_MODE"
ENV_LISTEN = "DCUAV_ZENOH_LISTEN"
ENV_CONNECT = "DCUAV_ZENOH_CONNECT"
ENV_LEASE = "DCUAV_ZENOH_LEASE_MS"


class BusError(ValueError):
    """A bad bus setting (names the setting and the value) or a bus that is not there."""


class BusUnreachable(BusError):
    """Nothing accepted a connection at any of `endpoints` within the connect timeout."""

    def __init__(self, endpoints: tuple[str, ...], timeout_s: float) -> None:
        self.endpoints = endpoints
        super().__init__(
            f"nothing accepted a connection at {', '.join(endpoints)} within {timeout_s:g} s"
        )


_ZENOH_SOURCE = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")  # " at /root/.cargo/.../x.rs:388."


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error message without the Rust source locations it carries."""
    return _ZENOH_SOURCE.sub("", str(exc)).strip().rstrip(".") or type(exc).__name__


def _check_endpoint(setting: str, endpoint: str, allow_remote: bool) -> str:
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise BusError(f"{setting}: endpoint must look like proto/address, got {endpoint!r}")
    proto, address = endpoint.split("/", 1)
    if proto not in _PROTOCOLS:
        raise BusError(f"{setting}: protocol {proto!r} not one of {', '.join(_PROTOCOLS)}")
    if proto == "unixsock-stream":
        if not address.startswith("/"):
            raise BusError(f"{setting}: unixsock-stream needs an absolute path, got {endpoint!r}")
        return endpoint
    address = address.split("#", 1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        raise BusError(f"{setting}: {endpoint!r} needs host:port")
    if not allow_remote:
        bare = host.strip("[]")
        try:
            loopback = bare == "localhost" or ipaddress.ip_address(bare).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise BusError(
                f"{setting}: {endpoint!r} is not a loopback address; to permit non-loopback "
                "endpoints pass --allow-remote (BusConfig(allow_remote=True) in Python)"
            )
    return endpoint


@dataclass(frozen=True)
class BusConfig:
    """How one process joins the bus.

    mode: zenoh mode; listen / connect: endpoints (``tcp/127.0.0.1:7447``,
    ``unixsock-stream/<abs path>``); lease_ms: the lease this node announces: a peer silent for
    that long (frozen, starved, cut off) is dropped by the others, and a peer this node waited
    on that long for room in its queue (BLOCK congestion control) is closed
    (``wait_before_close``); a killed process is noticed at once all the same, its socket
    closing (SIGKILL to liveliness DELETE: ~2 ms measured). The default, zenoh's 10 s, lets a
    process stall for seconds (CPU starvation, a page-in) without being declared lost: with the
    former 1000 ms a GCU frozen for 1.1 s lost every UAV of crossing (3 of 3 runs, 0 of 1 at
    0.9 s), a UAV frozen for 2.5-3 s was lost (4 of 4). connect_timeout_ms: how long
    a client keeps trying to reach its hub before `open_session` fails; allow_remote: permit
    non-loopback endpoints; auth: this node's credentials and, on a node others connect to, the
    dictionary and access control it enforces (`dcuav.common.net.auth`; None: no authentication);
    faults: the faults injected into what this node publishes (`dcuav.common.net.faults`, a
    `FaultSpec` or its one-line text; None: none); tls: the certificates for ``tls/``
    endpoints (`dcuav.common.net.auth.TlsFiles`, mutual TLS; None: no TLS).
    """

    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = 10_000
    connect_timeout_ms: int = 10_000
    allow_remote: bool = False
    auth: BusAuth | None = None
    faults: FaultSpec | None = None
    tls: TlsFiles | None = None

    def __post_init__(self) -> None:
        if isinstance(self.faults, str):
            try:
                object.__setattr__(self, "faults", FaultSpec.parse(self.faults))
            except FaultError as exc:
                raise BusError(str(exc)) from None
        if self.faults is not None and not isinstance(self.faults, FaultSpec):
            raise BusError(f"faults must be a FaultSpec or None, got {type(self.faults).__name__}")
        if self.mode not in MODES:
            raise BusError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        for name in ("listen", "connect"):
            for ep in getattr(self, name):
                _check_endpoint(name, ep, self.allow_remote)
        if self.mode == "client" and not self.connect:
            raise BusError("mode client needs at least one connect endpoint")
        if self.mode == "client" and self.listen:
            raise BusError("mode client cannot listen")
        if not (isinstance(self.lease_ms, int) and 100 <= self.lease_ms <= 600_000):
            raise BusError(f"lease_ms must be an int in [100, 600000], got {self.lease_ms!r}")
        if not (isinstance(self.connect_timeout_ms, int) and self.connect_timeout_ms > 0):
            raise BusError(
                f"connect_timeout_ms must be a positive int, got {self.connect_timeout_ms!r}"
            )
        tls_endpoints = [e for e in (*self.listen, *self.connect) if e.startswith("tls/")]
        if tls_endpoints and self.tls is None:
            raise BusError(f"{tls_endpoints[0]}: a tls endpoint needs TLS files (--tls DIR)")
        if self.auth is not None and not isinstance(self.auth, BusAuth):
            raise BusError(f"auth must be a BusAuth or None, got {type(self.auth).__name__}")

    @classmethod
    def from_env(
        cls,
        env: Mapping[str, str] | None = None,
        *,
        default_mode: str = "peer",
        default_endpoint: str | None = None,
        **overrides: Any,
    ) -> BusConfig:
        """Settings resolved per field: an override (not None) > DCUAV_ZENOH_* > the default.

        With neither listen nor connect endpoints from anywhere, `default_endpoint` is
        connected to by a client and listened on otherwise.
        """
        env = os.environ if env is None else env
        values: dict[str, Any] = {"mode": env.get(ENV_MODE, "").strip() or default_mode}
        source = {"listen": "--listen", "connect": "--connect"}  # named in the errors
        for key, name in ((ENV_LISTEN, "listen"), (ENV_CONNECT, "connect")):
            if env.get(key, "").strip():
                values[name] = tuple(e.strip() for e in env[key].split(",") if e.strip())
                if overrides.get(name) is None:
                    source[name] = key
        if env.get(ENV_FAULTS, "").strip():
            values["faults"] = env[ENV_FAULTS].strip()
        if env.get(ENV_LEASE, "").strip():
            try:
                values["lease_ms"] = int(env[ENV_LEASE])
            except ValueError:
                raise BusError(f"{ENV_LEASE} must be an int, got {env[ENV_LEASE]!r}") from None
        values.update({k: v for k, v in overrides.items() if v is not None})
        if default_endpoint and not values.get("listen") and not values.get("connect"):
            side = "connect" if values["mode"] == "client" else "listen"
            values[side] = (default_endpoint,)
        allow_remote = bool(values.get("allow_remote", False))
        for name, label in source.items():  # checked here to name the flag or variable
            for endpoint in values.get(name, ()):
                _check_endpoint(label, endpoint, allow_remote)
        return cls(**values)

    def to_json(self) -> dict[str, Any]:
        """The whole zenoh configuration (only these keys; everything else zenoh's default)."""
        cfg: dict[str, Any] = {
            "mode": self.mode,
            "connect": {"endpoints": list(self.connect)},
            "scouting": {"multicast": {"enabled": False}, "delay": 0},
            "transport": {
                # Off: dcuav sends nothing through shared memory, and with it on a listening
                # session refused every client after the 351st ("No available SHM counters",
                # zenoh 1.10.2: a 1000-UAV run could not join); off, 1000 of 1000 join.
                "shared_memory": {"enabled": False},
                "link": {
                    "tx": {
                        "lease": self.lease_ms,
                        "queue": {  # zenoh's default is 5 s, less than the lease
                            "congestion_control": {
                                "block": {"wait_before_close": self.lease_ms * 1000}  # us
                            }
                        },
                    }
                },
            },
            "adminspace": {"enabled": False},
        }
        if self.auth is not None:  # usrpwd beside the link settings, and the ACL
            extra = self.auth.to_json()
            cfg["transport"].update(extra.pop("transport"))
            cfg.update(extra)
        if self.tls is not None:
            cfg["transport"]["link"]["tls"] = self.tls.to_json(
                listening=self.mode != "client" and bool(self.listen),
                connecting=bool(self.connect),
            )
        if self.mode != "client":
            cfg["listen"] = {"endpoints": list(self.listen)}
        if self.connect:
            cfg["connect"]["timeout_ms"] = self.connect_timeout_ms
            # Retry a connection that failed (the hub not listening yet) every 50-100 ms, not
            # zenoh's 1 s: processes started together join as soon as the hub is up (with a
            # back-off to 1 s the logger and the UAVs, up before the GCU listened, joined up
            # to 0.2 s late, measured on case 2). An attempt on loopback costs next to nothing.
            cfg["connect"]["retry"] = {
                "period_init_ms": 50,
                "period_max_ms": 100,
                "period_increase_factor": 2,
            }
        return cfg

    def to_zenoh(self):
        import zenoh

        return zenoh.Config.from_json5(json.dumps(self.to_json()))


def hub_and_client(endpoint: str, lease_ms: int = 10_000) -> tuple[BusConfig, BusConfig]:
    """The hub (GCU) config listening on `endpoint` and the config of everything else."""
    return (
        BusConfig(mode="peer", listen=(endpoint,), lease_ms=lease_ms),
        BusConfig(mode="client", connect=(endpoint,), lease_ms=lease_ms),
    )


@contextlib.contextmanager
def open_session(config: BusConfig) -> Iterator[Any]:
    """A zenoh session for `config`, closed on exit whatever happens."""
    import zenoh

    zenoh.init_log_from_env_or("error")
    try:
        session = zenoh.open(config.to_zenoh())
    except zenoh.ZError as exc:
        reason = zenoh_reason(exc)
        if config.connect and "Unable to connect" in reason:
            raise BusUnreachable(config.connect, config.connect_timeout_ms / 1000) from None
        raise BusError(f"cannot open a zenoh session ({config.mode}): {reason}") from None
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:  # the process is leaving: its peers see it gone either way
            # (a hub with 1000 clients on a starved machine: "close operation timed out!")
            log.warning("the zenoh session did not close cleanly: %s", zenoh_reason(exc))


# ---------------------------------------------------------------------------------------------
class CountedPublisher:
    """A publisher of messages (reliable, BLOCK congestion control), counting what it sent."""

    def __init__(
        self,
        session: Any,
        key: str,
        *,
        express: bool = True,
        faults: FaultInjector | None = None,
    ):
        import zenoh

        self.key = key
        self.sent = 0
        self._faults = faults
        self._pub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=express,
        )

    def put(self, msg: Any) -> None:
        payload = wire.encode(msg)
        if self._faults is not None:
            self._faults.send(self.key, self._pub.put, payload)
        else:
            self._pub.put(payload)
        self.sent += 1

    def put_raw(self, payload: bytes) -> None:
        """Send bytes as they are (tests inject malformed payloads with this)."""
        self._pub.put(payload)
        self.sent += 1

    @property
    def matched(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait until some subscriber matches this key (a put before that is lost)."""
        return wait_until(lambda: self.matched, timeout_s)

    def undeclare(self) -> None:
        self._pub.undeclare()


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.002) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes; returns its last value.

    For conditions zenoh exposes only as state (matching status); events use `Inbox.get`.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Inbound:
    """A decoded message and the key it came on."""

    key: str
    msg: Any


@dataclass(frozen=True)
class Presence:
    """A liveliness token appeared (alive=True) or disappeared."""

    key: str
    alive: bool


MAX_REASONS = 32  # distinct reasons kept by `DropStats`; any further one counts as "other"
OTHER_REASON = "other"
_SUBSCRIPT = re.compile(r"\[[^\]]*\]")
_DIGITS = re.compile(r"\d+")


def drop_reason(exc: BaseException) -> str:
    """The class of problem of an invalid sample, free of the values it carried.

    ``UavState.state: must have shape`` for a `wire.WireError` (the field path without indices
    or map keys, the problem without the value and with every number as ``N``), the exception
    type for anything else. A flood of distinct garbage so maps to few reasons; the full text
    goes to the log.
    """
    if not isinstance(exc, wire.WireError):
        return type(exc).__name__
    where = _SUBSCRIPT.sub("[]", exc.field)[:80]
    problem = exc.problem
    for cut in (" (", ": ", " ["):
        problem = problem.split(cut, 1)[0]
    return f"{where}: {_DIGITS.sub('N', problem)[:80]}"  # N: sizes, counts, ext codes


@dataclass
class DropStats:
    """What a node received (thread-safe): `accepted` valid messages, `dropped` invalid ones
    (by reason), and `ignored` valid messages the node set aside (stale, duplicate, while
    holding; by reason). At most `MAX_REASONS` distinct reasons of each kind are kept apart;
    the rest are counted under `OTHER_REASON`, so the table stays small whatever arrives."""

    received: int = 0
    accepted: int = 0
    dropped: int = 0
    ignored: int = 0
    reasons: Counter = field(default_factory=Counter)
    ignored_reasons: Counter = field(default_factory=Counter)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def count(self, ok: bool, reason: str = "") -> int:
        """One sample received: valid (`ok`) or dropped for `reason`; the drops so far."""
        with self._lock:
            self.received += 1
            if ok:
                self.accepted += 1
            else:
                self.dropped += 1
                _bump(self.reasons, reason)
            return self.dropped

    def ignore(self, reason: str) -> None:
        """A valid message the node did not act on."""
        with self._lock:
            self.ignored += 1
            _bump(self.ignored_reasons, reason)

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return {
                "received": self.received,
                "accepted": self.accepted,
                "dropped": self.dropped,
                "reasons": dict(self.reasons),
                "ignored": self.ignored,
                "ignored_reasons": dict(self.ignored_reasons),
            }


def _bump(table: Counter, reason: str) -> None:
    if reason not in table and len(table) >= MAX_REASONS:
        reason = OTHER_REASON
    table[reason] += 1


class Inbox:
    """One queue per node: receivers and liveliness watchers put, the node's thread gets."""

    def __init__(self) -> None:
        self._q: queue.Queue = queue.Queue()
        self.stats = DropStats()
        self._subs: list[Any] = []

    def put(self, item: Inbound | Presence) -> None:
        self._q.put(item)

    def get(self, timeout_s: float | None) -> Inbound | Presence | None:
        """The next item, or None after `timeout_s` (None = wait forever)."""
        try:
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def get_nowait(self) -> Inbound | Presence | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    # -- declaring -----------------------------------------------------------------------------
    def subscribe(self, session: Any, key_expr: str, expected: type | tuple[type, ...]) -> None:
        """Decode every sample on `key_expr`; valid ones go to the queue, others are dropped."""
        name = key_expr

        def on_sample(sample: Any) -> None:
            try:
                key = str(sample.key_expr)
                payload = sample.payload.to_bytes()
                msg = wire.decode(payload, expected)
            except Exception as exc:  # noqa: BLE001 - never let a sample kill the receiver
                self._drop(name, exc)
                return
            self.stats.count(True)
            self._q.put(Inbound(key, msg))

        self._subs.append(session.declare_subscriber(key_expr, on_sample))

    def watch(self, session: Any, key_expr: str) -> None:
        """Liveliness of tokens matching `key_expr` (with history), as `Presence` items."""
        import zenoh

        def on_token(sample: Any) -> None:
            try:
                alive = sample.kind == zenoh.SampleKind.PUT
                self._q.put(Presence(str(sample.key_expr), alive))
            except Exception as exc:  # never let a callback raise into zenoh
                log.error("liveliness callback failed: %s", exc)

        self._subs.append(session.liveliness().declare_subscriber(key_expr, on_token, history=True))

    def _drop(self, where: str, exc: Exception) -> None:
        n = self.stats.count(False, drop_reason(exc))
        if n <= 20 or n % 1000 == 0:
            text = str(exc) if isinstance(exc, wire.WireError) else f"{type(exc).__name__}: {exc}"
            log.warning("dropped invalid message on %s (#%d): %s", where, n, text)

    def close(self) -> None:
        """Undeclare every subscriber (before the session closes)."""
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()


__all__ = [
    "BusConfig",
    "BusError",
    "BusUnreachable",
    "CountedPublisher",
    "DropStats",
    "drop_reason",
    "Inbound",
    "Inbox",
    "Presence",
    "hub_and_client",
    "open_session",
    "wait_until",
]


class NodeError(RuntimeError):
    """A node cannot go on: names the step and the cause (bus gone, peers never joined, a
    lifecycle call out of order)."""


class Node:
    """What the GCU and UAV nodes share: the lifecycle states (unconfigured -> configured ->
    active -> ... -> finalized), one ExitStack that owns every Zenoh resource, counted
    publishers registered on it, and the drop statistics of the node's `Inbox`."""

    def __init__(self, name: str):
        self.name = name
        self.state = "unconfigured"
        self._stack = contextlib.ExitStack()
        self._session = None
        self._inbox: Inbox | None = None
        self.faults: FaultInjector | None = None  # with BusConfig.faults: what it injected

    def shutdown(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        self._stack.close()
        self._session = None
        self.state = "finalized"

    def _require(self, state: str) -> None:
        if self.state != state:
            raise NodeError(f"{self.name} is {self.state}, expected {state}")

    def _open(self, config: BusConfig) -> Inbox:
        """Open the session and the node's inbox, both closed by `shutdown`."""
        self._session = self._stack.enter_context(open_session(config))
        self._inbox = Inbox()
        self._stack.callback(self._inbox.close)
        if config.faults is not None and config.faults.active:
            self.faults = FaultInjector(config.faults, role=self.name, root=self.keys.root)
            self._stack.callback(self.faults.close)  # what is still delayed then is dropped
        return self._inbox

    def _publisher(self, key: str) -> CountedPublisher:
        pub = CountedPublisher(self._session, key, faults=self.faults)
        self._stack.callback(pub.undeclare)
        return pub

    @property
    def drop_stats(self) -> dict:
        """What the node's receivers dropped and ignored, by reason."""
        return self._inbox.stats.as_dict() if self._inbox is not None else {}
