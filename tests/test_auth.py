"""A bus that obeys only the GCU (issue 14, item 4): credentials per role, the hub's access control.

Real Zenoh sessions in this process, on a unix socket in a private directory or on TCP loopback,
multicast scouting off (`bus.BusConfig`): the hub holds the GCU's credentials, the dictionary
and the ACL of `dcuav.common.net.auth`, the others connect with their role's credentials.
What must not arrive is shown absent after a barrier, not after a sleep: zenoh delivers one
link's messages in order, so once a message the attacker sent *after* its forgeries has
crossed the hub (a legitimate put, or the archive's query answered), and the hub's own
legitimate message sent after that has reached the victim, a forgery the hub had let through
would have been delivered first. A short grace period on top covers what that order does not:
the callbacks of a session's subscribers run on threads of their own, and liveliness
declarations may travel on another priority. Then a real ``dcuav run case2`` under attack.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dcuav.common.domain import messages
from dcuav.common.net import auth, bus, wire

WAIT_S = 10.0
GRACE_S = 0.3  # for a forged liveliness token to show up, were it let through (~ms when it is)
RUN = "t-auth"
KEYS = wire.Keys(RUN)
DCUAV = [sys.executable, "-m", "dcuav.common.cli"]
ROOT = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------------------------
# Messages: valid on the wire (a forgery that arrived would be decoded and acted on).
def tick(step: int) -> bytes:
    return wire.encode(wire.Tick(step=step, sim_time_s=float(step)))


def turn(uav: str, step: int, approve: int | None = None) -> bytes:
    verdict = None
    if approve is not None:
        verdict = messages.Verdict(
            uav_id=uav, plan_id=approve, sim_time_s=float(step), decision="approved"
        )
    return wire.encode(wire.Turn(uav_id=uav, step=step, round=0, verdict=verdict))


def state(uav: str, t: float, where=(0.0, 0.0, 0.0), reached: bool = False) -> bytes:
    x = np.zeros(12)
    x[:3] = where
    return wire.encode(messages.UavState(uav_id=uav, sim_time_s=t, state=x, reached=reached))


def answer(uav: str, step: int) -> bytes:
    return wire.encode(wire.Answer(uav_id=uav, step=step, round=0, proposal=None))


def done(reason: str) -> bytes:
    return wire.encode(wire.RunDone(sim_time_s=9.0, reason=reason, ok=True, summary_json="{}"))


def event(source: str, text: str) -> bytes:
    return wire.encode(wire.RunEvent(sim_time_s=0.0, source=source, kind="note", text=text))


def obstacles(t: float) -> bytes:
    empty = np.zeros((0, 3))
    return wire.encode(
        messages.ObstacleStates(
            sim_time_s=t, ids=(), shapes=(), positions_m=empty, velocities_mps=empty,
            half_sizes_m=empty, yaw_rad=np.zeros(0),
        )
    )  # fmt: skip


FORGED_TICK = tick(9999)
FORGED_DONE = done("forged")


def forgeries(target: str) -> list[tuple[str, bytes]]:
    """Everything only the GCU, or UAV `target`, may publish, forged."""
    return [
        (KEYS.clock, FORGED_TICK),
        (KEYS.obstacles, obstacles(9999.0)),
        (KEYS.done, FORGED_DONE),
        (KEYS.uav_verdict(target), turn(target, 9999, approve=666)),
        (KEYS.uav_state(target), state(target, 9999.0, (9.0, 9.0, 9.0), reached=True)),
        (KEYS.uav_plan(target), answer(target, 9999)),
    ]


# ---------------------------------------------------------------------------------------------
# Sessions
@pytest.fixture
def private():
    """A short private directory (a socket path has at most ~100 bytes)."""
    tmp = Path(tempfile.mkdtemp(prefix="dcuav-a-"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(params=["unix", "tcp"])
def endpoint(request, private) -> str:
    if request.param == "unix":
        return f"unixsock-stream/{private}/hub.sock"
    return f"tcp/127.0.0.1:{_free_port()}"


def client(creds: Path | None, role: str | None, endpoint: str, **kw) -> bus.BusConfig:
    """A client of the hub with `role`'s credentials from `creds` (None: none)."""
    cred = auth.load(creds, role, hub=False) if role is not None else None
    return bus.BusConfig(mode="client", connect=(endpoint,), auth=cred, **kw)


@contextlib.contextmanager
def fleet(private: Path, endpoint: str, roles: dict[str, str], uav_ids=("a", "b")):
    """(hub, {name: session}, stack): the GCU's session listening on `endpoint` with the
    dictionary and the ACL of a run `RUN` of `uav_ids`, and one client session per `roles`
    entry (name -> role whose credentials it uses). Everything is closed at the end, the
    subscribers declared on `stack` first."""
    creds = private / "auth"
    auth.write(creds, uav_ids, run=RUN)
    hub_cfg = bus.BusConfig(mode="peer", listen=(endpoint,), auth=auth.load(creds, "gcu", hub=True))
    with contextlib.ExitStack() as stack:
        hub = stack.enter_context(bus.open_session(hub_cfg))
        sessions = {
            name: stack.enter_context(bus.open_session(client(creds, role, endpoint)))
            for name, role in roles.items()
        }
        with contextlib.ExitStack() as subs:  # closed before the sessions
            yield hub, sessions, subs


class Tap:
    """Every sample of a subscriber, as (key, payload) (liveliness: (key, "PUT"|"DELETE"))."""

    def __init__(self, session, key_expr: str, stack, *, liveliness: bool = False) -> None:
        self.got: list[tuple[str, object]] = []
        self._cv = threading.Condition()

        def on_sample(sample) -> None:
            kind = "DELETE" if "DELETE" in str(sample.kind) else "PUT"
            item = (str(sample.key_expr), kind if liveliness else sample.payload.to_bytes())
            with self._cv:
                self.got.append(item)
                self._cv.notify_all()

        if liveliness:
            sub = session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        else:
            sub = session.declare_subscriber(key_expr, on_sample)
        stack.callback(sub.undeclare)

    def wait_for(self, item, timeout_s: float = WAIT_S) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: item in self.got, timeout_s)

    def items(self) -> list:
        with self._cv:
            return list(self.got)

    def payloads(self) -> set:
        return {p for _, p in self.items()}


def publisher(session, key: str, stack) -> bus.CountedPublisher:
    """A counted publisher, once a subscriber matches it (the ACL's "match" rule at work)."""
    pub = bus.CountedPublisher(session, key)
    stack.callback(pub.undeclare)
    assert pub.wait_matched(WAIT_S), f"nobody matched {key}"
    return pub


def archive_replies(session, timeout_s: float = WAIT_S) -> list[bytes]:
    import zenoh

    replies = session.get(KEYS.archive, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=timeout_s)  # fmt: skip
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]


def serve_archive(session, payloads: list[bytes], stack) -> None:
    def on_query(query) -> None:
        with query:
            for p in payloads:
                query.reply(KEYS.archive, p)

    q = session.declare_queryable(KEYS.archive, on_query)
    stack.callback(q.undeclare)


# ---------------------------------------------------------------------------------------------
# `dcuav auth` and the services' flags
def test_auth_command_writes_private_credentials_for_every_role(private):
    out = private / "creds"
    res = subprocess.run([*DCUAV, "auth", "case2", "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    creds = {}
    for role in ("gcu", "recorder", "uav1"):  # case2 has one UAV, uav1
        path = out / f"{role}.json"
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        creds[role] = json.loads(path.read_text())
        assert sorted(creds[role]) == ["password", "user"]
        assert creds[role]["user"] == role
        assert len(creds[role]["password"]) >= 24  # 24 random bytes, base64
    assert len({c["password"] for c in creds.values()}) == 3
    for name in (auth.DICTIONARY, auth.ACL):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o600, name
    lines = (out / auth.DICTIONARY).read_text().splitlines()
    assert sorted(lines) == sorted(f"{c['user']}:{c['password']}" for c in creds.values())
    import zenoh  # the ACL file is a zenoh configuration (what a router reads)

    acl = json.loads(zenoh.Config.from_file(str(out / auth.ACL)).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert sorted(u for s in acl["subjects"] for u in s["usernames"]) == sorted(creds)
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert {k for r in acl["rules"] for k in r["key_exprs"]} >= {"dcuav/*/clock"}  # any run
    # Again: new passwords, the same files.
    subprocess.run([*DCUAV, "auth", "case2", "--out", str(out), "--run", "r1"], cwd=ROOT,
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    assert json.loads((out / "gcu.json").read_text())["password"] != creds["gcu"]["password"]
    assert "dcuav/r1/clock" in (out / auth.ACL).read_text()


def test_auth_command_refuses_bad_arguments_in_one_line(private):
    for args, words in ((["--run", "a/b"], "--run"), ([], "no shipped scenario")):
        scenario = "nosuch" if not args else "case2"
        res = subprocess.run([*DCUAV, "auth", scenario, "--out", str(private / "x"), *args],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert res.returncode == 2
        assert len(res.stderr.strip().splitlines()) == 1 and words in res.stderr, res.stderr
    with pytest.raises(auth.AuthError, match="name of a role"):
        auth.roles(["uav1", "recorder"])


def _bus_config(argv: list[str]):
    from dcuav.common.cli import build_parser
    from dcuav.common.runtime.services import bus_config

    args = build_parser().parse_args(argv)
    return bus_config(args, default_mode="peer" if args.command == "gcu" else "client")


@pytest.mark.parametrize(
    "argv",
    [
        ["gcu", "case2"],  # the default endpoint, tcp/127.0.0.1:7447
        ["gcu", "case2", "--listen", "unixsock-stream//tmp/x.sock", "--listen", "tcp/[::1]:7447"],
        ["uav", "case2", "--id", "uav1", "--connect", "tcp/127.0.0.1:7447"],
        ["record", "case2", "--out", "x.rrd", "--connect", "tcp/127.0.0.1:7447"],
    ],
    ids=["gcu-default", "gcu-mixed", "uav", "record"],
)
def test_a_tcp_endpoint_needs_auth_or_insecure(argv, private, monkeypatch):
    from dcuav.common.runtime.process import CliError
    from dcuav.common.runtime.services import ENV_AUTH_DIR

    assert ENV_AUTH_DIR == auth.ENV_AUTH_DIR
    monkeypatch.delenv(ENV_AUTH_DIR, raising=False)
    for key in [k for k in os.environ if k.startswith("DCUAV_ZENOH_")]:
        monkeypatch.delenv(key)
    with pytest.raises(CliError) as err:
        _bus_config(argv)
    assert "is not a unix socket" in str(err.value)
    assert "--auth DIR" in str(err.value) and "--insecure" in str(err.value)
    assert _bus_config([*argv, "--insecure"]).auth is None
    auth.write(private, ["uav1"])
    cfg = _bus_config([*argv, "--auth", str(private)])
    role = {"gcu": "gcu", "uav": "uav1", "record": "recorder"}[argv[0]]
    assert cfg.auth.user == role
    assert (cfg.auth.dictionary_file is not None) == (argv[0] == "gcu")  # the hub checks
    assert (cfg.auth.access_control is not None) == (argv[0] == "gcu")
    monkeypatch.setenv(ENV_AUTH_DIR, str(private))
    assert _bus_config(argv).auth.user == role
    monkeypatch.setenv(ENV_AUTH_DIR, str(private / "nowhere"))
    with pytest.raises(CliError, match=f"{ENV_AUTH_DIR}: .*nowhere/{role}.json: missing"):
        _bus_config(argv)


def test_a_unix_socket_needs_no_auth(private, monkeypatch):
    for key in [k for k in os.environ if k.startswith("DCUAV_")]:
        monkeypatch.delenv(key)
    ep = f"unixsock-stream/{private}/gcu.sock"
    assert _bus_config(["gcu", "case2", "--listen", ep]).auth is None
    assert _bus_config(["uav", "case2", "--id", "uav1", "--connect", ep]).auth is None


def test_the_refusal_is_exit_2_and_one_line():
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    res = subprocess.run(
        [*DCUAV, "uav", "case2", "--id", "uav1", "--connect", "tcp/127.0.0.1:9"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "dcuav uav: error: tcp/127.0.0.1:9 is not a unix socket: pass --auth DIR (credentials "
        "from `dcuav auth`, or DCUAV_AUTH_DIR), or --insecure to accept anyone on it"
    ]


# ---------------------------------------------------------------------------------------------
# The hub's access control, with real sessions
def test_no_credentials_cannot_connect_nor_publish(private, endpoint):
    with fleet(private, endpoint, {"a": "a"}) as (hub, s, stack):
        b_password = auth.load(private / "auth", "b", hub=False).password
        started = time.monotonic()
        for name, cfg in [
            ("no credentials", client(None, None, endpoint, connect_timeout_ms=500)),
            ("a wrong password", bus.BusConfig(mode="client", connect=(endpoint,),
             connect_timeout_ms=500, auth=auth.BusAuth("a", "not-the-password"))),
            ("b's password as a", bus.BusConfig(mode="client", connect=(endpoint,),
             connect_timeout_ms=500, auth=auth.BusAuth("a", b_password))),
        ]:  # fmt: skip
            with pytest.raises(bus.BusUnreachable), bus.open_session(cfg):
                pytest.fail(f"a client with {name} joined the hub")
        assert time.monotonic() - started < 3 * (0.5 + 2.0)
        victim = Tap(s["a"], KEYS.clock, stack)
        verdicts = Tap(s["a"], KEYS.uav_verdict("a"), stack)
        states = Tap(hub, KEYS.uav_states, stack)
        # A peer opens whatever happens (it does not need the hub), but the hub refuses it.
        peer = bus.BusConfig(mode="peer", connect=(endpoint,), connect_timeout_ms=500)
        with bus.open_session(peer) as intruder:
            for key, payload in forgeries("a"):
                intruder.put(key, payload)
        clock = publisher(hub, KEYS.clock, stack)
        clock.put_raw(tick(1))
        assert victim.wait_for((KEYS.clock, tick(1)))
        assert victim.payloads() == {tick(1)}
        assert verdicts.items() == [] and states.items() == []


def test_a_uav_publishes_only_its_own_state_plan_events_and_token(private):
    ep = f"unixsock-stream/{private}/hub.sock"
    with fleet(private, ep, {"a": "a", "b": "b", "rec": "recorder"}) as (hub, s, stack):
        a, b, rec = s["a"], s["b"], s["rec"]
        at_gcu = Tap(hub, f"{KEYS.root}/uav/**", stack)
        at_gcu_tokens = Tap(hub, f"{KEYS.root}/alive/**", stack, liveliness=True)
        at_b = [Tap(b, k, stack) for k in (KEYS.clock, KEYS.uav_verdict("b"), KEYS.done)]
        at_b_gcu = Tap(b, KEYS.alive_gcu, stack, liveliness=True)
        at_rec = Tap(rec, KEYS.all, stack)
        own_state = publisher(a, KEYS.uav_state("a"), stack)
        own_plan = publisher(a, KEYS.uav_plan("a"), stack)
        own_events = publisher(a, KEYS.events, stack)
        # a forges b's messages and the GCU's (a Turn on every verdict key, its own included),
        # and the GCU's, b's and the recorder's liveliness tokens.
        forged = forgeries("b") + [(KEYS.uav_verdict("a"), turn("a", 9999, approve=666))]
        for key, payload in forged:
            a.put(key, payload)
        for key in (KEYS.alive_gcu, KEYS.alive_uav("b"), KEYS.alive_recorder):
            stack.callback(a.liveliness().declare_token(key).undeclare)
        token = a.liveliness().declare_token(KEYS.alive_uav("a"))
        # Then what a may send: after the forgeries, on the same link.
        own_plan.put_raw(answer("a", 1))
        own_events.put_raw(event("a", "mine"))
        own_state.put_raw(state("a", 1.0))
        assert at_gcu.wait_for((KEYS.uav_state("a"), state("a", 1.0)))
        # Then the GCU's own messages to b, after it saw a's last one.
        for key, payload in ((KEYS.uav_verdict("b"), turn("b", 1)), (KEYS.clock, tick(1))):
            publisher(hub, key, stack).put_raw(payload)
        assert at_b[0].wait_for((KEYS.clock, tick(1))) and at_rec.wait_for((KEYS.clock, tick(1)))
        assert at_b[1].wait_for((KEYS.uav_verdict("b"), turn("b", 1)))
        assert at_gcu_tokens.wait_for((KEYS.alive_uav("a"), "PUT"))
        time.sleep(GRACE_S)  # declarations only: see the module docstring
        assert sorted(at_gcu.items()) == [(KEYS.uav_plan("a"), answer("a", 1)),
                                          (KEYS.uav_state("a"), state("a", 1.0)),
                                          (KEYS.uav_verdict("b"), turn("b", 1))]  # fmt: skip
        assert [t.payloads() for t in at_b] == [{tick(1)}, {turn("b", 1)}, set()]
        assert at_rec.payloads() == {answer("a", 1), event("a", "mine"), state("a", 1.0),
                                     turn("b", 1), tick(1)}  # fmt: skip
        assert at_gcu_tokens.items() == [(KEYS.alive_uav("a"), "PUT")]
        assert at_b_gcu.items() == []  # no GCU token: the hub declared none, a's was dropped
        token.undeclare()
        assert at_gcu_tokens.wait_for((KEYS.alive_uav("a"), "DELETE"))


def test_the_recorder_publishes_nothing(private):
    ep = f"unixsock-stream/{private}/hub.sock"
    roles = {"a": "a", "rec": "recorder", "spy": "recorder"}
    with fleet(private, ep, roles) as (hub, s, stack):
        a, rec, spy = s["a"], s["rec"], s["spy"]
        serve_archive(hub, [answer("a", 1)], stack)
        at_gcu = Tap(hub, f"{KEYS.root}/**", stack)
        at_gcu_tokens = Tap(hub, f"{KEYS.root}/alive/**", stack, liveliness=True)
        at_a = [Tap(a, k, stack) for k in (KEYS.clock, KEYS.uav_verdict("a"), KEYS.done)]
        at_a_gcu = Tap(a, KEYS.alive_gcu, stack, liveliness=True)
        at_rec = Tap(rec, KEYS.all, stack)
        # The spy, with the recorder's credentials: every message, tokens, an archive of its own.
        forged = forgeries("a") + [(KEYS.events, event("gcu", "forged"))]
        for key, payload in forged:
            spy.put(key, payload)
        for key in (KEYS.alive_gcu, KEYS.alive_uav("a")):
            stack.callback(spy.liveliness().declare_token(key).undeclare)
        # What it may do, after that on the same link: ask the GCU's archive.
        assert archive_replies(spy) == [answer("a", 1)]
        serve_archive(spy, [answer("a", 666)], stack)  # an archive of its own
        for key, payload in ((KEYS.uav_verdict("a"), turn("a", 1)), (KEYS.clock, tick(1))):
            publisher(hub, key, stack).put_raw(payload)
        assert at_a[0].wait_for((KEYS.clock, tick(1))) and at_rec.wait_for((KEYS.clock, tick(1)))
        assert at_a[1].wait_for((KEYS.uav_verdict("a"), turn("a", 1)))
        time.sleep(GRACE_S)  # declarations only: see the module docstring
        assert archive_replies(rec) == [answer("a", 1)]  # not the spy's
        assert [t.payloads() for t in at_a] == [{tick(1)}, {turn("a", 1)}, set()]
        assert at_rec.payloads() == {turn("a", 1), tick(1)}
        assert at_gcu.payloads() == {turn("a", 1), tick(1)}  # its own, locally
        assert at_gcu_tokens.items() == [] and at_a_gcu.items() == []


def test_the_legitimate_flows_all_work(private, endpoint):
    roles = {"a": "a", "b": "b", "rec": "recorder"}
    with fleet(private, endpoint, roles) as (hub, s, stack):
        gcu = bus.Inbox()
        stack.callback(gcu.close)
        gcu.subscribe(hub, KEYS.uav_states, messages.UavState)
        gcu.subscribe(hub, KEYS.uav_plans, wire.Answer)
        gcu.watch(hub, KEYS.alive_uavs)
        gcu.watch(hub, KEYS.alive_recorder)
        serve_archive(hub, [answer("a", 1), answer("b", 1)], stack)
        stack.callback(hub.liveliness().declare_token(KEYS.alive_gcu).undeclare)
        uavs = {}
        for u in ("a", "b"):
            uavs[u] = inbox = bus.Inbox()
            stack.callback(inbox.close)
            inbox.subscribe(s[u], KEYS.clock, wire.Tick)
            inbox.subscribe(s[u], KEYS.uav_verdict(u), wire.Turn)
            inbox.subscribe(s[u], KEYS.done, wire.RunDone)
            inbox.watch(s[u], KEYS.alive_gcu)
        at_rec = Tap(s["rec"], KEYS.all, stack)
        at_rec_gcu = Tap(s["rec"], KEYS.alive_gcu, stack, liveliness=True)
        tokens = {u: s[u].liveliness().declare_token(KEYS.alive_uav(u)) for u in ("a", "b")}
        stack.callback(s["rec"].liveliness().declare_token(KEYS.alive_recorder).undeclare)
        seen = {gcu.get(WAIT_S) for _ in range(3)}
        assert seen == {bus.Presence(KEYS.alive_uav("a"), True),
                        bus.Presence(KEYS.alive_uav("b"), True),
                        bus.Presence(KEYS.alive_recorder, True)}  # fmt: skip
        for u in ("a", "b"):
            assert uavs[u].get(WAIT_S) == bus.Presence(KEYS.alive_gcu, True)
        assert at_rec_gcu.wait_for((KEYS.alive_gcu, "PUT"))
        # The GCU to the UAVs (and the recorder).
        sent = [(KEYS.clock, tick(1)), (KEYS.obstacles, obstacles(1.0)),
                (KEYS.uav_verdict("a"), turn("a", 1, approve=3)),
                (KEYS.uav_verdict("b"), turn("b", 1)),
                (KEYS.events, event("gcu", "v"))]  # fmt: skip
        for key, payload in sent:
            publisher(hub, key, stack).put_raw(payload)
        for u in ("a", "b"):  # (each subscriber has a thread: no order between them)
            got = {(i.key, wire.encode(i.msg)) for i in (uavs[u].get(WAIT_S) for _ in range(2))}
            mine = turn(u, 1, approve=3 if u == "a" else None)
            assert got == {(KEYS.clock, tick(1)), (KEYS.uav_verdict(u), mine)}, got
        # The UAVs to the GCU.
        for u in ("a", "b"):
            for key, payload in (
                (KEYS.uav_state(u), state(u, 1.0)),
                (KEYS.uav_plan(u), answer(u, 1)),
                (KEYS.events, event(u, "e")),
            ):
                publisher(s[u], key, stack).put_raw(payload)  # fmt: skip
                sent.append((key, payload))
        got = {(i.key, type(i.msg)) for i in (gcu.get(WAIT_S) for _ in range(4))}
        assert got == {(KEYS.uav_state(u), messages.UavState) for u in "ab"} | {
            (KEYS.uav_plan(u), wire.Answer) for u in "ab"
        }
        publisher(hub, KEYS.done, stack).put_raw(done("all goals reached"))
        sent.append((KEYS.done, done("all goals reached")))
        for u in ("a", "b"):
            assert isinstance(uavs[u].get(WAIT_S).msg, wire.RunDone)
        # The recorder: every message of the run, and the archive.
        assert at_rec.wait_for(sent[-1])
        assert bus.wait_until(lambda: len(at_rec.items()) == len(sent), WAIT_S)
        assert sorted(at_rec.items()) == sorted(sent)
        replies = archive_replies(s["rec"])
        assert sorted(replies) == sorted([answer("a", 1), answer("b", 1)])
        # A UAV that leaves: its token goes.
        tokens["a"].undeclare()
        assert gcu.get(WAIT_S) == bus.Presence(KEYS.alive_uav("a"), False)
        tokens["b"].undeclare()


def test_the_acl_file_configures_a_router(private):
    """The compose topology: a router enforces ``acl.json5`` and ``users.txt``; the GCU is a
    client of it like everybody else (the ``gcu`` rules at work)."""
    import zenoh

    creds = private / "auth"
    auth.write(creds, ["a", "b"])  # any run
    ep = f"unixsock-stream/{private}/router.sock"
    cfg = zenoh.Config.from_file(str(creds / auth.ACL))
    for key, value in (
        ("mode", "router"),
        ("listen/endpoints", [ep]),
        ("scouting/multicast/enabled", False),
        ("transport/auth/usrpwd/dictionary_file", str(creds / auth.DICTIONARY)),
    ):
        cfg.insert_json5(key, json.dumps(value))  # fmt: skip
    router = zenoh.open(cfg)
    try:
        roles = {"gcu": "gcu", "a": "a", "b": "b", "rec": "recorder"}
        with contextlib.ExitStack() as stack:
            s = {n: stack.enter_context(bus.open_session(client(creds, r, ep)))
                 for n, r in roles.items()}  # fmt: skip
            subs = stack.enter_context(contextlib.ExitStack())
            serve_archive(s["gcu"], [answer("a", 1)], subs)
            at_gcu = Tap(s["gcu"], KEYS.uav_states, subs)
            at_gcu_a = Tap(s["gcu"], KEYS.alive_uavs, subs, liveliness=True)
            at_a = Tap(s["a"], KEYS.clock, subs)
            at_a_gcu = Tap(s["a"], KEYS.alive_gcu, subs, liveliness=True)
            at_rec = Tap(s["rec"], KEYS.all, subs)
            subs.callback(s["gcu"].liveliness().declare_token(KEYS.alive_gcu).undeclare)
            subs.callback(s["a"].liveliness().declare_token(KEYS.alive_uav("a")).undeclare)
            assert at_a_gcu.wait_for((KEYS.alive_gcu, "PUT"))
            assert at_gcu_a.wait_for((KEYS.alive_uav("a"), "PUT"))
            for key, payload in forgeries("a"):  # b forges a's and the GCU's; then its own
                s["b"].put(key, payload)
            publisher(s["b"], KEYS.uav_state("b"), subs).put_raw(state("b", 1.0))
            publisher(s["a"], KEYS.uav_state("a"), subs).put_raw(state("a", 1.0))
            assert at_gcu.wait_for((KEYS.uav_state("b"), state("b", 1.0)))
            assert at_gcu.wait_for((KEYS.uav_state("a"), state("a", 1.0)))
            publisher(s["gcu"], KEYS.clock, subs).put_raw(tick(1))
            assert at_a.wait_for((KEYS.clock, tick(1))) and at_rec.wait_for((KEYS.clock, tick(1)))
            assert archive_replies(s["rec"]) == [answer("a", 1)]
            assert archive_replies(s["a"], timeout_s=1.0) == []  # only the recorder may ask
            assert at_a.payloads() == {tick(1)}
            assert at_gcu.payloads() == {state("a", 1.0), state("b", 1.0)}
            assert at_rec.payloads() == {state("a", 1.0), state("b", 1.0), tick(1)}
    finally:
        router.close()


# ---------------------------------------------------------------------------------------------
# A real run under attack
def _wait_for_path(pattern: str, where: Path, proc: subprocess.Popen, timeout_s: float) -> Path:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        found = sorted(where.glob(pattern))
        if found:
            return found[0]
        time.sleep(0.005)
    pytest.fail(f"no {pattern} in {where} within {timeout_s} s (run exited: {proc.poll()})")


@pytest.mark.slow
def test_forged_messages_do_not_change_a_real_run(private, tmp_path):
    """``dcuav run case2`` while a client without credentials and one with the UAV's own
    credentials (read from the run's private directory) forge a `Turn` approving a plan, a
    `UavState` at the goal, `Tick`s and a `RunDone`, and the GCU's and the recorder's
    liveliness tokens: the run ends as a clean one does (the UAV's credentials can speak for
    the UAV itself, so they forge nothing on its own keys: see `dcuav.common.net.auth`)."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.gcu.sim import run_scenario

    scenario = Scenario.load("case2")
    clean = run_scenario(scenario).summary
    goal = tuple(scenario.uavs[0].goal_m)
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    env.update(PYTHONUNBUFFERED="1", TMPDIR=str(private))  # the run's private directory here
    proc = subprocess.Popen(
        [*DCUAV, "run", "case2", "--out", str(out), "--quiet"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    stop = threading.Event()
    counts = {"peer_rounds": 0, "ticks_seen": 0, "uav_rounds": 0}
    early = []
    try:
        acl = _wait_for_path("dcuav-*/auth/acl.json5", private, proc, 60.0)
        sock = acl.parent.parent / "gcu.sock"
        _wait_for_path(f"{sock.parent.name}/gcu.sock", private, proc, 60.0)
        ep = f"unixsock-stream/{sock}"
        text = acl.read_text()
        run = text[text.index('"dcuav/') + len('"dcuav/') :].split("/", 1)[0]
        keys = wire.Keys(run)
        uav = "uav1"
        no_creds = [(keys.uav_verdict(uav), turn(uav, 1, approve=1)), (keys.clock, FORGED_TICK),
                    (keys.uav_state(uav), state(uav, 1.0, goal, reached=True)),
                    (keys.done, FORGED_DONE)]  # fmt: skip
        refused = client(None, None, ep, connect_timeout_ms=300)  # no credentials
        with pytest.raises(bus.BusUnreachable), bus.open_session(refused):
            pass
        with contextlib.ExitStack() as stack:
            peer = stack.enter_context(bus.open_session(bus.BusConfig(mode="peer", connect=(ep,))))
            thief = stack.enter_context(bus.open_session(client(acl.parent, uav, ep)))
            for key in (keys.alive_gcu, keys.alive_recorder):  # start the clock, stop the run
                stack.callback(thief.liveliness().declare_token(key).undeclare)
            ticks: queue.Queue = queue.Queue()
            sub = thief.declare_subscriber(keys.clock, lambda s: ticks.put(s.payload.to_bytes()))
            stack.callback(sub.undeclare)

            def from_the_peer() -> None:
                for _ in range(4000):  # bounded: about 20 s at most
                    if stop.is_set():
                        return
                    for key, payload in no_creds:
                        peer.put(key, payload)
                    counts["peer_rounds"] += 1
                    time.sleep(0.005)

            def from_the_thief() -> None:
                for _ in range(2000):
                    if stop.is_set():
                        return
                    try:
                        step = wire.decode(ticks.get(timeout=0.05), wire.Tick).step
                    except queue.Empty:
                        continue
                    counts["ticks_seen"] += 1
                    if not early:
                        early.append(not (out / "summary.json").exists())
                    for key, payload in [(keys.clock, tick(step + 1)),
                                         (keys.uav_verdict(uav), turn(uav, step, approve=step)),
                                         (keys.done, FORGED_DONE)]:  # fmt: skip
                        thief.put(key, payload)
                    counts["uav_rounds"] += 1

            threads = [threading.Thread(target=f, daemon=True)
                       for f in (from_the_peer, from_the_thief)]  # fmt: skip
            for t in threads:
                t.start()
            try:
                _, err = proc.communicate(timeout=300)
            finally:
                stop.set()
                for t in threads:
                    t.join(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert counts["ticks_seen"] >= 1 and counts["uav_rounds"] >= 1, counts
    assert early == [True], "the attack began before the run ended"
    assert counts["peer_rounds"] >= 1, counts
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] is True
    assert summary == clean  # the same min clearance, path, replans as without the attack
    run_json = json.loads((out / "run.json").read_text())
    assert run_json["dropped_messages"]["dropped"] == 0  # nothing forged reached the GCU


# ---------------------------------------------------------------------------------------------
# Mutual TLS between hosts (tls/ endpoints).
def make_tls(out: Path, roles, *, ca_name: str = "dcuav test CA") -> Path:
    """A CA and, per role, a certificate it signed for 127.0.0.1 and localhost (EC P-256),
    as `load_tls` reads them: out/ca.pem, out/<role>.pem, out/<role>.key."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca = (
        x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    pem = serialization.Encoding.PEM
    (out / "ca.pem").write_bytes(ca.public_bytes(pem))
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        names = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca_subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256())
        )  # fmt: skip
        (out / f"{role}.pem").write_bytes(cert.public_bytes(pem))
        (out / f"{role}.key").write_bytes(key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))  # fmt: skip
    return out


def test_mutual_tls_carries_the_run_and_refuses_strangers(private):
    """The hub on tls/127.0.0.1 with the gcu's certificate and the run's credentials and ACL:
    a UAV with its certificate (same CA) and credentials gets its turn; a client whose
    certificate another CA signed, or one with no certificate at all, cannot connect."""
    tls = make_tls(private / "tls", ["gcu", "a", "b"])
    other = make_tls(private / "other", ["a"], ca_name="another CA")
    creds = private / "auth"
    auth.write(creds, ("a", "b"), run=RUN)
    endpoint = f"tls/127.0.0.1:{_free_port()}"
    hub_cfg = bus.BusConfig(mode="peer", listen=(endpoint,), tls=auth.load_tls(tls, "gcu"),
                            auth=auth.load(creds, "gcu", hub=True))  # fmt: skip
    good = client(creds, "a", endpoint, tls=auth.load_tls(tls, "a"))
    with bus.open_session(hub_cfg) as hub, bus.open_session(good) as uav:
        with contextlib.ExitStack() as stack:
            tap = Tap(uav, KEYS.uav_verdict("a"), stack)
            pub = publisher(hub, KEYS.uav_verdict("a"), stack)
            turn = wire.encode(wire.Turn("a", 0, 0, None))
            pub.put_raw(turn)
            assert tap.wait_for((KEYS.uav_verdict("a"), turn))
        for name, files in (("another CA", auth.load_tls(other, "a")), ("no certificate", None)):
            cfg = client(creds, "a", endpoint, tls=files, connect_timeout_ms=1500) if files \
                else bus.BusConfig(mode="client", connect=(f"tcp/{endpoint[4:]}",),
                                   connect_timeout_ms=1500)  # fmt: skip
            with pytest.raises(bus.BusError), bus.open_session(cfg):
                pytest.fail(f"a client with {name} connected")


def test_tls_needs_its_files_and_names_the_missing_one(private):
    with pytest.raises(bus.BusError, match="a tls endpoint needs TLS files"):
        bus.BusConfig(mode="client", connect=("tls/127.0.0.1:7447",))
    make_tls(private / "tls", ["gcu"])
    with pytest.raises(auth.AuthError, match=r"uav1\.pem: no such TLS file"):
        auth.load_tls(private / "tls", "uav1")
    res = subprocess.run(
        [sys.executable, "-m", "dcuav.common.cli", "uav", "case2", "--id", "uav1", "--mode",
         "client", "--connect", "tls/127.0.0.1:7447", "--tls", str(private / "tls"),
         "--insecure", "--join-timeout", "1"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert res.returncode == 2
    assert "--tls:" in res.stderr and "uav1.pem: no such TLS file" in res.stderr
