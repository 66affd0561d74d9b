"""Who may say what on the bus: one Zenoh user per role, and the access control of the hub.

Every process of a run authenticates with Zenoh's user/password mechanism
(``transport/auth/usrpwd``) under the identity of its role: ``gcu``, ``recorder``, and
its id for each UAV. The node that others connect to (the GCU's session in ``dcuav run``,
a router in a compose stack) holds the dictionary of every role's password and the access
control list (ACL) below; a connection without valid credentials is refused, and a message
outside its role's rights is dropped by the hub, before any decoder sees it.

What `access_control` allows, per role, on the keys of `dcuav.common.net.wire` (``P`` is
``dcuav/<run>``, or ``dcuav/*`` for any run); everything else is denied (``default_permission:
"deny"``; ``delete`` and ``liveliness_query`` are used by nobody and allowed to nobody).
"ingress" is a message from that role to the hub, "egress" one from the hub to it.

==========  ============================================================================
role        what the hub lets in (ingress) / gives out (egress)
==========  ============================================================================
gcu         in: put P/clock, P/obstacles, P/uav/*/verdict, P/events, P/done;
            declare_subscriber P/uav/*/state, P/uav/*/plan; liveliness_token P/alive/gcu;
            declare_liveliness_subscriber P/alive/uav/*, P/alive/recorder;
            declare_queryable and reply P/archive/plans.
            out: put P/uav/*/state, P/uav/*/plan; liveliness_token P/alive/uav/*,
            P/alive/recorder; query P/archive/plans; declare_subscriber P/** (matching)
uav <id>    in: put P/uav/<id>/state, P/uav/<id>/plan, P/events; declare_subscriber
            P/clock, P/uav/<id>/verdict, P/done; liveliness_token P/alive/uav/<id>;
            declare_liveliness_subscriber P/alive/gcu.
            out: put P/clock, P/uav/<id>/verdict, P/done; liveliness_token P/alive/gcu;
            declare_subscriber P/** (matching)
recorder    in: declare_subscriber P/**; liveliness_token P/alive/recorder;
            declare_liveliness_subscriber P/alive/gcu; query P/archive/plans.
            out: put P/**; liveliness_token P/alive/gcu; reply P/archive/plans
==========  ============================================================================

Each allowance is needed: without any one rule a test of tests/test_auth.py fails (real
sessions, zenoh 1.10.2, the GCU as the hub and a router); an egress ``declare_queryable`` for
the recorder is not (its query reaches the hub anyway). A role that may not
``declare_subscriber``, or is not given the egress ``put``, receives nothing; the egress
``declare_subscriber`` is what tells a publisher that someone matches (without it a client's
publisher reports no match and sends nothing); a liveliness subscriber sees tokens only with
the egress ``liveliness_token``; the archive needs the query in and out and the reply in and
out. A rule matches a message only if its key expression includes the message's (``P/**`` for
the recorder's ``dcuav/<run>/**``). The hub's own session is not a remote of itself: its
messages pass no ACL (the ``gcu`` rules matter when the GCU is a client of a router).

Limits: ``events`` is one key for the GCU and every UAV, so a UAV may write events naming
someone else (they are only recorded); a UAV's stolen credentials speak for that UAV.

Files (`write`, ``dcuav auth``), each mode 0600: ``<role>.json`` = ``{"user": ..., "password":
...}`` for ``gcu``, ``recorder`` and every UAV id; ``users.txt``, the dictionary
(``user:password`` lines, zenoh's ``dictionary_file``); ``acl.json5``, a zenoh configuration
holding only ``access_control`` (a router: ``zenohd -c acl.json5 --cfg
'transport/auth/usrpwd/dictionary_file:"/path/users.txt"'``). `load` gives a process its
`BusAuth`; a node that listens (the hub) also loads the dictionary and the ACL.
"""

from __future__ import annotations

import json
import os
import re
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dcuav.common.net import wire

GCU = "gcu"
RECORDER = "recorder"
DICTIONARY = "users.txt"
ACL = "acl.json5"
ENV_AUTH_DIR = "DCUAV_AUTH_DIR"
ENV_TLS_DIR = "DCUAV_TLS_DIR"
TLS_CA = "ca.pem"
_USER = re.compile(r"[A-Za-z0-9_.-]{1,80}")
_PASSWORD = re.compile(r"[!-9;-~]{8,256}")  # printable, no space, no ':' (the dictionary's)


class AuthError(ValueError):
    """Credentials or access-control files that are missing or malformed (names the file)."""


@dataclass(frozen=True)
class BusAuth:
    """How one process authenticates, and, for a node others connect to, what it checks.

    user / password: this process's identity; dictionary_file: the ``user:password`` file of
    every identity the node accepts (None for a node that only connects); access_control:
    zenoh's ``access_control`` section as JSON text (None: no ACL on this node).
    """

    user: str
    password: str = field(repr=False)
    dictionary_file: str | None = None
    access_control: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.user, str) or not _USER.fullmatch(self.user):
            raise AuthError(f"user must match {_USER.pattern}, got {self.user!r}")
        if not isinstance(self.password, str) or not _PASSWORD.fullmatch(self.password):
            raise AuthError("password must be 8-256 printable characters without ':' or spaces")

    def to_json(self) -> dict[str, Any]:
        """The keys of the zenoh configuration this adds (``transport/auth``, and the ACL)."""
        usrpwd: dict[str, Any] = {"user": self.user, "password": self.password}
        if self.dictionary_file is not None:
            usrpwd["dictionary_file"] = self.dictionary_file
        out: dict[str, Any] = {"transport": {"auth": {"usrpwd": usrpwd}}}
        if self.access_control is not None:
            out["access_control"] = json.loads(self.access_control)
        return out


@dataclass(frozen=True)
class TlsFiles:
    """Mutual TLS on ``tls/`` endpoints, between hosts: the CA certificate that signed every
    node's, and this node's certificate and private key (PEM files, `load_tls`). A node
    that listens presents its certificate to those that connect, and asks theirs (mTLS); both
    sides check the other's against the CA, and a client checks that the hub's certificate
    names the host it dialled (a subjectAltName: an IP address or a DNS name)."""

    ca: str
    cert: str
    key: str

    def to_json(self, *, listening: bool, connecting: bool) -> dict[str, Any]:
        """zenoh's ``transport/link/tls`` section for this node."""
        tls: dict[str, Any] = {"root_ca_certificate": self.ca, "enable_mtls": True}
        if listening:
            tls |= {"listen_certificate": self.cert, "listen_private_key": self.key}
        if connecting:
            tls |= {"connect_certificate": self.cert, "connect_private_key": self.key}
        return tls


def load_tls(tls_dir: str | Path, role: str) -> TlsFiles:
    """The TLS files of `role` in `tls_dir`: ``ca.pem``, ``<role>.pem`` and ``<role>.key``
    (README, "Who may say what", shows how to make them); AuthError naming a missing one."""
    base = Path(tls_dir)
    files = [base / TLS_CA, base / f"{role}.pem", base / f"{role}.key"]
    for path in files:
        if not path.is_file():
            raise AuthError(f"{path}: no such TLS file (need {TLS_CA}, {role}.pem, {role}.key)")
    return TlsFiles(*(str(path.resolve()) for path in files))


def user_of(role: str) -> str:
    """The zenoh user name of `role` (``gcu``, ``recorder`` or a UAV id): the role itself."""
    return role


def roles(uav_ids: Iterable[str]) -> list[str]:
    """The roles of a run: the GCU, the recorder, then every UAV id (checked: no UAV may be
    called like another role, its file would be theirs)."""
    ids = [wire.check_name("uav_id", u) for u in uav_ids]
    for u in ids:
        if u in (GCU, RECORDER):
            raise AuthError(f"UAV id {u!r} is the name of a role: rename the UAV")
    return [GCU, RECORDER, *dict.fromkeys(ids)]


def _rule(rule_id: str, flow: str, messages: Sequence[str], keys: Sequence[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}  # fmt: skip


def access_control(uav_ids: Iterable[str], run: str | None = None) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a run of these UAVs (the module docstring's
    table); `run` None: valid for any run id."""
    ids = roles(uav_ids)[2:]
    p = f"dcuav/{wire.check_name('run', run) if run is not None else '*'}"
    archive = f"{p}/archive/plans"
    gcu_puts = ("clock", "obstacles", "uav/*/verdict", "events", "done")
    uav_puts = ("uav/*/state", "uav/*/plan")
    others = [f"{p}/alive/uav/*", f"{p}/alive/recorder"]  # the tokens the GCU follows
    rules = [
        # Shared by several roles.
        _rule("match", "egress", ["declare_subscriber"], [f"{p}/**"]),
        _rule("watch-gcu", "ingress", ["declare_liveliness_subscriber"], [f"{p}/alive/gcu"]),
        _rule("see-gcu", "egress", ["liveliness_token"], [f"{p}/alive/gcu"]),
        # The GCU.
        _rule("gcu-put", "ingress", ["put"], [f"{p}/{k}" for k in gcu_puts]),
        _rule("gcu-sub", "ingress", ["declare_subscriber"], [f"{p}/{k}" for k in uav_puts]),
        _rule("gcu-get", "egress", ["put"], [f"{p}/{k}" for k in uav_puts]),
        _rule("gcu-token", "ingress", ["liveliness_token"], [f"{p}/alive/gcu"]),
        _rule("gcu-watch", "ingress", ["declare_liveliness_subscriber"], others),
        _rule("gcu-see", "egress", ["liveliness_token"], others),
        _rule("gcu-serve", "ingress", ["declare_queryable", "reply"], [archive]),
        _rule("gcu-asked", "egress", ["query"], [archive]),
        # The recorder: everything in, nothing out but its token and the archive's query.
        _rule("recorder-sub", "ingress", ["declare_subscriber"], [f"{p}/**"]),
        _rule("recorder-get", "egress", ["put"], [f"{p}/**"]),
        _rule("recorder-token", "ingress", ["liveliness_token"], [f"{p}/alive/recorder"]),
        _rule("recorder-ask", "ingress", ["query"], [archive]),
        _rule("recorder-answer", "egress", ["reply"], [archive]),
    ]
    subjects = [{"id": GCU, "usernames": [GCU]}, {"id": RECORDER, "usernames": [RECORDER]}]
    policies = [
        {"id": GCU, "subjects": [GCU], "rules": ["match", "gcu-put", "gcu-sub", "gcu-get",
         "gcu-token", "gcu-watch", "gcu-see", "gcu-serve", "gcu-asked"]},
        {"id": RECORDER, "subjects": [RECORDER], "rules": ["watch-gcu", "see-gcu", "recorder-sub",
         "recorder-get", "recorder-token", "recorder-ask", "recorder-answer"]},
    ]  # fmt: skip
    for u in ids:
        user, own, r = user_of(u), f"{p}/uav/{u}", f"uav-{u}"  # no shared rule id starts uav-
        rules += [
            _rule(f"{r}-put", "ingress", ["put"], [f"{own}/state", f"{own}/plan", f"{p}/events"]),
            _rule(f"{r}-sub", "ingress", ["declare_subscriber"],
                  [f"{p}/clock", f"{own}/verdict", f"{p}/done"]),
            _rule(f"{r}-get", "egress", ["put"], [f"{p}/clock", f"{own}/verdict", f"{p}/done"]),
            _rule(f"{r}-token", "ingress", ["liveliness_token"], [f"{p}/alive/uav/{u}"]),
        ]  # fmt: skip
        subjects.append({"id": r, "usernames": [user]})
        policies.append({"id": r, "subjects": [r], "rules": ["match", "watch-gcu", "see-gcu",
                         f"{r}-put", f"{r}-sub", f"{r}-get", f"{r}-token"]})  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}  # fmt: skip


def _write_private(path: Path, text: str) -> None:
    """`text` into `path`, readable by its owner only (mode 0600 even if it existed)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(fd, 0o600)
        f.write(text)


def write(out: str | Path, uav_ids: Iterable[str], run: str | None = None) -> dict[str, Path]:
    """Fresh random credentials for every role of a run of these UAVs, the dictionary and the
    ACL, written into `out` (created mode 0700 if need be; files mode 0600). Returns the
    paths by role, plus ``users.txt`` and ``acl.json5`` under their names."""
    every = roles(uav_ids)
    out = Path(out)
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    lines = []
    for role in every:
        user, password = user_of(role), secrets.token_urlsafe(24)
        lines.append(f"{user}:{password}\n")
        written[role] = out / f"{role}.json"
        _write_private(written[role], json.dumps({"user": user, "password": password}) + "\n")
    written[DICTIONARY] = out / DICTIONARY
    _write_private(written[DICTIONARY], "".join(lines))
    written[ACL] = out / ACL
    header = (
        f"// dcuav access control for roles {', '.join(every)}"
        f" of run {run if run is not None else '(any)'}: dcuav.common.net.auth\n"
    )
    _write_private(written[ACL], header + _acl_text(access_control(every[2:], run)))
    return written


def _read(path: Path, what: str) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise AuthError(f"{path}: missing ({what})") from None
    except OSError as exc:
        raise AuthError(f"{path}: cannot read it ({exc.strerror})") from None


def _acl_text(section: dict[str, Any]) -> str:
    """``{"access_control": section}`` as JSON, one rule, subject or policy a line."""
    head = {k: v for k, v in section.items() if not isinstance(v, list)}
    lines = ['{"access_control": {', f" {json.dumps(head)[1:-1]},"]
    lists = [k for k, v in section.items() if isinstance(v, list)]
    for i, name in enumerate(lists):
        items = ",\n".join(f"  {json.dumps(item)}" for item in section[name])
        lines.append(f' "{name}": [\n{items}\n ]' + ("," if i < len(lists) - 1 else ""))
    lines.append("}}")
    return "\n".join(lines) + "\n"


def load(auth_dir: str | Path, role: str, *, hub: bool) -> BusAuth:
    """The `BusAuth` of `role` from `auth_dir` (``<role>.json``); with `hub` (a node others
    connect to) also the dictionary and the ACL, which must be there."""
    auth_dir = Path(auth_dir)
    path = auth_dir / f"{role}.json"
    try:
        creds = json.loads(_read(path, f"the credentials of {role}"))
    except json.JSONDecodeError as exc:
        raise AuthError(f"{path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not (isinstance(creds, dict) and {"user", "password"} <= creds.keys()):
        raise AuthError(f'{path}: expected {{"user": ..., "password": ...}}')
    if not hub:
        try:
            return BusAuth(creds["user"], creds["password"])
        except AuthError as exc:
            raise AuthError(f"{path}: {exc}") from None
    dictionary = auth_dir / DICTIONARY
    _read(dictionary, "the dictionary of the users a listening node accepts")
    acl_path = auth_dir / ACL
    _read(acl_path, "the access control of a listening node")
    import zenoh  # zenoh reads JSON5 (comments, trailing commas) and checks the section

    try:
        section = zenoh.Config.from_file(str(acl_path)).get_json("access_control")
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError or a parse error: say where
        reason = " ".join(str(exc).split())[:200]
        raise AuthError(f"{acl_path}: not a zenoh access_control section ({reason})") from None
    acl = json.loads(section)
    if not (isinstance(acl, dict) and acl.get("enabled")):
        raise AuthError(f"{acl_path}: access_control is not enabled")
    try:
        return BusAuth(creds["user"], creds["password"], str(dictionary.resolve()), section)
    except AuthError as exc:
        raise AuthError(f"{path}: {exc}") from None


__all__ = [
    "ACL",
    "DICTIONARY",
    "ENV_AUTH_DIR",
    "AuthError",
    "BusAuth",
    "access_control",
    "load",
    "roles",
    "user_of",
    "write",
]
