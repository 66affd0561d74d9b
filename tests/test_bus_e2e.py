"""The runtime over real Zenoh sessions in this process (loopback, multicast scouting off).

Tier 1 of the messaging tests (STYLE.md): peers are objects here, each with its own session on
a private unix socket, counting exactly what arrived. Every wait has a timeout; every session
is closed in ``finally`` (a callback subscriber alive at exit would hang the interpreter).
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dcuav.common.domain import messages
from dcuav.common.net import bus, wire

WAIT_S = 10.0


@pytest.fixture
def endpoint():
    """A unix-socket endpoint in a short private directory (socket paths max ~100 bytes)."""
    tmp = Path(tempfile.mkdtemp(prefix="dcuav-t-"))
    try:
        yield f"unixsock-stream/{tmp}/hub.sock"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def hub_and_clients(endpoint: str, n: int):
    """An open hub session and `n` client sessions connected to it; all closed at the end."""
    hub_cfg, client_cfg = bus.hub_and_client(endpoint)
    with contextlib.ExitStack() as stack:
        hub = stack.enter_context(bus.open_session(hub_cfg))
        clients = [stack.enter_context(bus.open_session(client_cfg)) for _ in range(n)]
        yield hub, clients


# ---------------------------------------------------------------------------------------------
# Configuration
def test_config_is_explicit_and_scouting_is_off():
    cfg = bus.BusConfig(mode="peer", listen=("tcp/127.0.0.1:7447",), lease_ms=500)
    js = cfg.to_json()
    assert js["scouting"]["multicast"]["enabled"] is False
    assert js["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert js["transport"]["link"]["tx"]["lease"] == 500
    # A peer told to listen nowhere gets an empty list, not zenoh's default tcp/[::]:0.
    assert bus.BusConfig(mode="peer").to_json()["listen"]["endpoints"] == []
    cfg.to_zenoh()  # zenoh accepts every key


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"mode": "router2"}, "mode must be one of"),
        ({"mode": "client"}, "needs at least one connect"),
        ({"mode": "client", "connect": ("tcp/127.0.0.1:1",), "listen": ("tcp/127.0.0.1:2",)},
         "cannot listen"),
        ({"listen": ("tcp/0.0.0.0:7447",)}, "not a loopback"),
        ({"listen": ("tcp/[::]:7447",)}, "not a loopback"),
        ({"connect": ("tcp/10.0.0.1:7447",)}, "not a loopback"),
        ({"listen": ("tcp/127.0.0.1",)}, "host:port"),
        ({"listen": ("unixsock-stream/rel/path",)}, "absolute path"),
        ({"listen": ("serial/ttyS0",)}, "protocol"),
        ({"lease_ms": 5}, "lease_ms"),
    ],
)  # fmt: skip
def test_bad_configs_are_refused_by_name(kwargs, words):
    with pytest.raises(bus.BusError, match=words):
        bus.BusConfig(**kwargs)


def test_remote_endpoints_need_allow_remote():
    cfg = bus.BusConfig(mode="client", connect=("tcp/10.0.0.1:7447",), allow_remote=True)
    assert cfg.connect == ("tcp/10.0.0.1:7447",)


def test_from_env_precedence():
    env = {
        bus.ENV_MODE: "client",
        bus.ENV_CONNECT: "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002",
        bus.ENV_LEASE: "2000",
    }
    cfg = bus.BusConfig.from_env(env)
    assert (cfg.mode, cfg.connect, cfg.lease_ms) == (
        "client",
        ("tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"),
        2000,
    )
    # Explicit arguments (flags) win over the environment; None means "not given".
    cfg = bus.BusConfig.from_env(env, connect=("tcp/127.0.0.1:9",), lease_ms=None)
    assert cfg.connect == ("tcp/127.0.0.1:9",) and cfg.lease_ms == 2000
    # Nothing anywhere: the default endpoint, connected by a client, listened on otherwise.
    assert bus.BusConfig.from_env({}, default_endpoint="tcp/127.0.0.1:7447").listen == (
        "tcp/127.0.0.1:7447",
    )
    cfg = bus.BusConfig.from_env({}, default_mode="client", default_endpoint="tcp/127.0.0.1:7447")
    assert cfg.connect == ("tcp/127.0.0.1:7447",)
    with pytest.raises(bus.BusError, match="must be an int"):
        bus.BusConfig.from_env({bus.ENV_LEASE: "soon"})


def test_remote_endpoints_name_the_flag_and_where_they_came_from():
    # The flag that permits them, and the setting that gave the endpoint: a flag or a variable.
    remote = "tcp/10.0.0.1:7447"
    for env, overrides, source in [
        ({bus.ENV_CONNECT: remote}, {}, bus.ENV_CONNECT),
        ({bus.ENV_CONNECT: "tcp/127.0.0.1:1"}, {"connect": (remote,)}, "--connect"),
        ({bus.ENV_LISTEN: remote}, {}, bus.ENV_LISTEN),
        ({}, {"listen": (remote,)}, "--listen"),
    ]:
        with pytest.raises(bus.BusError) as err:
            bus.BusConfig.from_env(env, default_mode="peer", **overrides)
        assert str(err.value).startswith(f"{source}: {remote!r} is not a loopback address")
        assert "pass --allow-remote" in str(err.value)
    cfg = bus.BusConfig.from_env({bus.ENV_CONNECT: remote}, mode="client", allow_remote=True)
    assert cfg.connect == (remote,)


def test_zenoh_errors_lose_their_source_locations():
    text = (
        "Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address "
        "already in use (os error 98) at /root/.cargo/git/checkouts/zenoh-9c/cc83980/io/zenoh-"
        "link-commons/src/tcp.rs:61.] at /root/.cargo/git/checkouts/zenoh-9c/cc83980/io/zenoh-"
        "links/zenoh-link-tcp/src/unicast.rs:338."
    )
    assert bus.zenoh_reason(RuntimeError(text)) == (
        "Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: "
        "Address already in use (os error 98)]"
    )


def test_client_without_hub_fails_with_bus_error_in_its_timeout(endpoint):
    cfg = bus.BusConfig(mode="client", connect=(endpoint,), connect_timeout_ms=300)
    started = time.monotonic()
    with pytest.raises(bus.BusUnreachable) as err, bus.open_session(cfg):
        pass
    assert time.monotonic() - started < 0.3 + 2.0  # zenoh gives up on time (a few ms late)
    assert str(err.value) == f"nothing accepted a connection at {endpoint} within 0.3 s"
    assert err.value.endpoints == (endpoint,)


# ---------------------------------------------------------------------------------------------
# Receiving: valid messages arrive, invalid ones are dropped and counted, nothing crashes.
def test_invalid_messages_are_dropped_counted_and_the_receiver_survives(endpoint, caplog):
    keys = wire.Keys("t1")
    with hub_and_clients(endpoint, 1) as (hub, (client,)):
        inbox = bus.Inbox()
        try:
            inbox.subscribe(hub, keys.clock, wire.Tick)
            pub = bus.CountedPublisher(client, keys.clock)
            assert pub.wait_matched(WAIT_S)
            bad = [
                b"",
                b"\xc1",
                b"not msgpack at all",
                wire.encode(wire.RunEvent(sim_time_s=0.0, source="x", kind="k", text="t")),
                wire.encode(wire.Tick(step=1, sim_time_s=1.0))[:-2],
            ]
            for i in range(3):
                for payload in bad:
                    pub.put_raw(payload)
                pub.put(wire.Tick(step=i, sim_time_s=float(i)))
            got = []
            while len(got) < 3:
                item = inbox.get(WAIT_S)
                assert item is not None, f"only {len(got)} valid messages arrived"
                got.append(item)
            assert [m.msg.step for m in got] == [0, 1, 2]
            assert all(m.key == keys.clock for m in got)
            assert bus.wait_until(lambda: inbox.stats.received == 18, WAIT_S)
            stats = inbox.stats.as_dict()
            assert (stats["accepted"], stats["dropped"]) == (3, 15)
            assert sum(stats["reasons"].values()) == 15
            assert any("expected Tick" in r for r in stats["reasons"])
            assert "dropped invalid message" in caplog.text
        finally:
            inbox.close()


def test_blocking_publisher_loses_nothing_in_a_burst(endpoint):
    keys = wire.Keys("t2")
    n = 2000
    with hub_and_clients(endpoint, 2) as (_hub, (a, b)):
        inbox = bus.Inbox()
        try:
            inbox.subscribe(b, keys.events, wire.RunEvent)
            pub = bus.CountedPublisher(a, keys.events)  # client -> hub -> client
            assert pub.wait_matched(WAIT_S)
            for i in range(n):
                pub.put(
                    wire.RunEvent(sim_time_s=float(i), source="a", kind="burst", text="x" * 200)
                )
            assert bus.wait_until(lambda: inbox.stats.accepted == n, 30.0), inbox.stats
            times = []
            while (item := inbox.get_nowait()) is not None:
                times.append(item.msg.sim_time_s)
            assert times == [float(i) for i in range(n)]  # all of them, in order
        finally:
            inbox.close()


def test_liveliness_reports_appear_and_disappear(endpoint):
    keys = wire.Keys("t3")
    with hub_and_clients(endpoint, 2) as (_hub, (watcher, other)):
        inbox = bus.Inbox()
        try:
            inbox.watch(watcher, keys.alive_uavs)
            token = other.liveliness().declare_token(keys.alive_uav("uav1"))
            seen = inbox.get(WAIT_S)
            assert seen == bus.Presence(keys.alive_uav("uav1"), True)
            token.undeclare()
            assert inbox.get(WAIT_S) == bus.Presence(keys.alive_uav("uav1"), False)
        finally:
            inbox.close()


def test_a_hub_takes_a_thousand_clients(endpoint):
    """A 1000-UAV run's hub: every client joins and the last one's token reaches the hub.
    With zenoh's shared memory on (its default), the hub refused every client after the 351st
    ("No available SHM counters"); `BusConfig` turns it off."""
    keys = wire.Keys("t1000")
    assert bus.BusConfig(mode="peer").to_json()["transport"]["shared_memory"] == {"enabled": False}
    with hub_and_clients(endpoint, 1000) as (hub, clients):
        inbox = bus.Inbox()
        try:
            inbox.watch(hub, keys.alive_uavs)
            token = clients[-1].liveliness().declare_token(keys.alive_uav("u999"))
            assert inbox.get(WAIT_S) == bus.Presence(keys.alive_uav("u999"), True)
            token.undeclare()
        finally:
            inbox.close()


def test_a_session_that_does_not_close_in_time_is_logged_not_raised(endpoint, monkeypatch, caplog):
    """The GCU of a starved 1000-UAV run crashed at its very end on zenoh's "close operation
    timed out!" (its summary written, its exit code 4). A real session, wrapped so that its close
    raises so (zenoh's timeout cannot be forced on a real one), is logged and left."""
    real_open = zenoh.open

    class TimesOut:
        def __init__(self, config):
            self.session = real_open(config)

        def close(self):
            self.session.close()
            raise zenoh.ZError("close operation timed out!")

    monkeypatch.setattr(zenoh, "open", TimesOut)
    hub_cfg, _ = bus.hub_and_client(endpoint)
    with bus.open_session(hub_cfg) as session:
        assert isinstance(session, TimesOut)
    assert "did not close cleanly: close operation timed out!" in caplog.text


def test_arrays_cross_the_bus_bitwise(endpoint):
    """A float64 array goes through msgpack and zenoh unchanged (NaN included)."""
    from dataclasses import dataclass, field

    @dataclass(frozen=True)
    class Blob:
        states: np.ndarray = field(metadata=wire.spec(shape=(None, 12)))

    codec = wire.Codec(Blob)
    arr = np.random.default_rng(1).normal(size=(11, 12))
    arr[3, 4] = np.nan
    received = []
    done = threading.Event()
    with hub_and_clients(endpoint, 1) as (hub, (client,)):
        sub = hub.declare_subscriber(
            "dcuav/t4/blob", lambda s: (received.append(s.payload.to_bytes()), done.set())
        )
        try:
            pub = client.declare_publisher("dcuav/t4/blob")
            assert bus.wait_until(lambda: pub.matching_status.matching, WAIT_S)
            pub.put(codec.encode(Blob(arr)))
            assert done.wait(WAIT_S)
            assert codec.decode(received[0], Blob).states.tobytes() == arr.tobytes()
        finally:
            sub.undeclare()


def test_a_long_runs_run_done_crosses_the_hub_whole(endpoint):
    """A `RunDone` carries the whole summary: its flown paths alone make a 10-UAV run of 400
    steps three times zenoh's 64 KiB batch. It must reach a client through the hub whole, and
    the link must go on carrying what follows (zenoh's lowlatency transport fails both: see
    `dcuav.common.net.bus`)."""
    import json

    flown = {f"uav{i}": [[float(t), 1.0 / 3, 2.0 / 3, 1.0] for t in range(401)] for i in range(10)}
    summary = json.dumps({"scenario": "long", "ok": True, "uavs": flown})
    assert len(summary) > 3 * 65536
    done = wire.RunDone(sim_time_s=400.0, reason="all goals reached", ok=True, summary_json=summary)
    keys = wire.Keys("t-long")
    with hub_and_clients(endpoint, 2) as (hub, (sender, receiver)):
        inbox = bus.Inbox()
        try:
            inbox.subscribe(receiver, keys.done, wire.RunDone)
            pub = bus.CountedPublisher(sender, keys.done)
            assert pub.wait_matched(WAIT_S)
            pub.put(done)
            pub.put(wire.RunDone(sim_time_s=0.0, reason="after", ok=False, summary_json="{}"))
            first, second = inbox.get(WAIT_S), inbox.get(WAIT_S)
            assert first is not None and first.msg == done
            assert second is not None and second.msg.reason == "after"
        finally:
            inbox.close()


# ---------------------------------------------------------------------------------------------
# The GCU and UAV nodes as objects here, each with its own session, against the in-process loop.
JOIN_S = 30.0
STEP_S = 60.0  # lockstep: a UAV silent this long is declared lost (never reached here)


@pytest.fixture(scope="module")
def reference():
    """Summaries of the single-process loop, computed once per scenario."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.gcu.sim import run_scenario

    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = run_scenario(Scenario.load(name)).summary
        return cache[name]

    return get


class Fleet:
    """A GcuNode and one UavNode per UAV, all clients of a hub session owned by the test (so
    the bus outlives the GCU), each UAV answering in its own thread.

    Each UAV has its own stop event; `kill(uid)` sets it and that UAV's own thread shuts its
    node down (a node's session is only ever used from one thread)."""

    def __init__(self, scenario_name: str, endpoint: str, *, run: str, orphan_timeout_s=None,
                 gcu_status=None, rate_hz=None):  # fmt: skip
        from dcuav.common.domain.scenario import Scenario
        from dcuav.gcu.node import GcuNode
        from dcuav.uav.node import UavNode

        self.scenario = Scenario.load(scenario_name)
        self.keys = wire.Keys(run)
        self.hub_cfg, self.client_cfg = bus.hub_and_client(endpoint, lease_ms=500)
        self.stack = contextlib.ExitStack()
        self.hub = self.stack.enter_context(bus.open_session(self.hub_cfg))
        self.gcu = GcuNode(
            self.scenario, run=run, bus=self.client_cfg, join_timeout_s=JOIN_S,
            step_timeout_s=STEP_S, on_status=gcu_status, rate_hz=rate_hz,
        )  # fmt: skip
        self.uavs = {
            uid: UavNode(
                self.scenario, uid, run=run, bus=self.client_cfg, orphan_timeout_s=orphan_timeout_s
            )  # fmt: skip
            for uid in self.scenario.uav_ids
        }
        self.stop = threading.Event()
        self.uav_stops = {uid: threading.Event() for uid in self.uavs}
        self.killed: set[str] = set()
        self.ended: dict[str, bool] = {}
        self.threads: list[threading.Thread] = []

    def __enter__(self):
        try:
            for node in (self.gcu, *self.uavs.values()):
                self.stack.callback(node.shutdown)
                node.configure()
                node.activate()
            for uid, node in self.uavs.items():
                th = threading.Thread(target=self._fly, args=(uid, node), name=f"uav-{uid}")
                th.start()
                self.threads.append(th)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _fly(self, uid, node):
        self.ended[uid] = node.run(self.uav_stops[uid])
        if uid in self.killed:
            node.shutdown()  # its session closes: its token disappears

    def kill(self, uid: str) -> None:
        """Make UAV `uid` die: its thread stops running it and shuts it down."""
        self.killed.add(uid)
        self.uav_stops[uid].set()

    def join(self, timeout_s: float = WAIT_S) -> None:
        for th in self.threads:
            th.join(timeout_s)
        assert not any(th.is_alive() for th in self.threads), "a UAV node did not end"

    def __exit__(self, *exc):
        self.stop.set()
        for ev in self.uav_stops.values():
            ev.set()
        for th in self.threads:
            th.join(WAIT_S)
        self.stack.close()  # nodes shut down (their sessions close), then the hub


def _same_as_in_process(summary, reference_summary):
    assert summary == reference_summary  # every number, bit for bit (same calls, same order)


def test_case2_over_zenoh_matches_the_in_process_loop(endpoint, reference):
    with Fleet("case2", endpoint, run="e2e-case2") as fleet:
        summary = fleet.gcu.run(fleet.stop)
        fleet.join()
        assert fleet.ended == {"uav1": True}  # every UAV ended on RunDone
    assert summary["ok"]
    _same_as_in_process(summary, reference("case2"))
    assert fleet.gcu.drop_stats["dropped"] == 0


def test_crossing_with_invalid_messages_injected(endpoint, reference):
    """Four UAVs deconflicted over Zenoh; garbage and impostor messages injected mid-run on
    every key the nodes read are dropped and counted, and the outcome does not change."""
    injected = threading.Event()
    keys = wire.Keys("e2e-cross")
    garbage = [b"", b"\xc1\xc1", b"\x92\x01", wire.encode(wire.Tick(step=1, sim_time_s=1.0))[:-1]]
    n_uavs = 4

    with contextlib.ExitStack() as stack:
        fleet = None

        def on_status(event, **fields):
            if event == "progress" and fields["step"] == 3 and not injected.is_set():
                # From the GCU's own thread, so the injection happens in the middle of the run.
                for key, payloads in inject_on.items():
                    pub = bus.CountedPublisher(injector, key)
                    for p in payloads:
                        pub.put_raw(p)
                    pub.undeclare()
                injected.set()

        fleet = stack.enter_context(Fleet("crossing", endpoint, run="e2e-cross",
                                          gcu_status=on_status))  # fmt: skip
        injector = stack.enter_context(bus.open_session(fleet.client_cfg))
        east = keys.uav_state("east")
        impostor = wire.encode(
            messages.UavState(uav_id="west", sim_time_s=3.0, state=np.zeros(12))
        )  # valid, but on east's key: the GCU must not take it as west's (or east's) state
        wrong_type = wire.encode(wire.Tick(step=3, sim_time_s=3.0))  # a Tick on a UAV's key
        far_tick = wire.encode(wire.Tick(step=10_000, sim_time_s=10_000.0))
        inject_on = {
            east: [*garbage, impostor, wrong_type],
            keys.uav_plan("north"): garbage,
            keys.clock: [*garbage, far_tick],
            keys.uav_verdict("south"): garbage,
        }
        summary = fleet.gcu.run(fleet.stop)
        fleet.join()
        assert injected.is_set()
        gcu_stats = fleet.gcu.drop_stats
        uav_stats = {u: n.drop_stats for u, n in fleet.uavs.items()}
    assert summary["ok"]
    _same_as_in_process(summary, reference("crossing"))
    # The GCU: 2 x 4 garbage + the Tick on a state key dropped; the impostor ignored.
    assert gcu_stats["dropped"] == 9, gcu_stats
    assert gcu_stats["ignored"] == 1, gcu_stats
    # Every UAV got the garbage on the clock (4) and ignored the far tick; south 4 more.
    for uid, stats in uav_stats.items():
        assert stats["dropped"] == 4 + (4 if uid == "south" else 0), (uid, stats)
        assert stats["ignored_reasons"].get("tick out of sequence") == 1, (uid, stats)
    assert len(uav_stats) == n_uavs


def test_real_time_mode_paces_the_clock(endpoint):
    """--rate: tick k never starts before k / rate wall seconds.

    Only the pacing is asserted, not that the flight succeeds: at 10 Hz a negotiation that
    overruns its 100 ms tick on a loaded machine is skipped (by design: real time is not
    deterministic), so `ok` would flake; lockstep runs check the outcome."""
    rate_hz = 10.0
    started, ends = [], []

    def on_status(event, **fields):
        if event == "started":
            started.append(time.monotonic())
        elif event == "progress":
            ends.append((fields["step"], time.monotonic()))

    with Fleet("case2", endpoint, run="e2e-rt", rate_hz=rate_hz, gcu_status=on_status) as fleet:
        summary = fleet.gcu.run(fleet.stop)
        fleet.join()
    assert summary is not None and fleet.gcu.ticks >= 1
    assert len(ends) == fleet.gcu.ticks  # every tick but the last (it ends the run) reported
    # The end of tick k comes after its start, which is not before started + k / rate_hz.
    early = [(k, t - started[0]) for k, t in ends if t - started[0] < k / rate_hz]
    assert not early, early
    assert fleet.gcu.flight_time_s >= fleet.gcu.ticks / rate_hz
    # Bounded: the clock keeps up with the rate (slack for the first plan and a loaded host).
    assert fleet.gcu.flight_time_s <= fleet.gcu.ticks / rate_hz + 10.0


def test_uav_holds_when_the_gcu_disappears(endpoint):
    """The GCU dies mid-flight: the UAV notices (liveliness), holds, and flies nothing more,
    not even a well-formed tick or turn sent afterwards."""
    from dcuav.common.domain.messages import Verdict

    reached_step = threading.Event()

    def on_status(event, **fields):
        if event == "progress" and fields["step"] >= 5:
            reached_step.set()
            gcu_stop.set()

    gcu_stop = threading.Event()
    with Fleet("case2", endpoint, run="e2e-gone", orphan_timeout_s=3.0,
               gcu_status=on_status) as fleet:  # fmt: skip
        uav = fleet.uavs["uav1"]
        assert fleet.gcu.run(gcu_stop) is None  # stopped at step 5
        assert reached_step.is_set()
        fleet.gcu.shutdown()  # its session closes: the token disappears at once
        assert bus.wait_until(lambda: uav.holding, WAIT_S), "the UAV did not notice"
        held_state = uav.agent.state.copy()
        held_t = uav.agent.t_s
        assert held_t == uav.step * fleet.scenario.dt_s
        with bus.open_session(fleet.client_cfg) as impostor:
            clock = bus.CountedPublisher(impostor, fleet.keys.clock)
            turn = bus.CountedPublisher(impostor, fleet.keys.uav_verdict("uav1"))
            assert clock.wait_matched(WAIT_S) and turn.wait_matched(WAIT_S)
            clock.put(wire.Tick(step=uav.step + 1, sim_time_s=held_t + fleet.scenario.dt_s))
            approve = Verdict(uav_id="uav1", plan_id=0, sim_time_s=held_t, decision="approved")
            turn.put(wire.Turn(uav_id="uav1", step=uav.step, round=5, verdict=approve))
            ignored = lambda: uav.drop_stats["ignored_reasons"].get("while holding (no GCU)", 0)  # noqa: E731
            assert bus.wait_until(lambda: ignored() == 2, WAIT_S), uav.drop_stats
        fleet.join(timeout_s=WAIT_S)  # the orphan timeout ends the UAV node
        assert fleet.ended == {"uav1": False}
        assert uav.agent.t_s == held_t
        assert np.array_equal(uav.agent.state, held_state)


def test_gcu_goes_on_without_a_lost_uav(endpoint):
    """A UAV process dies mid-run: the GCU declares it lost and finishes the run (not ok)."""
    killed = threading.Event()
    fleet_ref = []

    def on_status(event, **fields):
        if event == "progress" and fields["step"] == 2 and not killed.is_set():
            fleet_ref[0].kill("west")  # west's own thread shuts it down: its token goes
            killed.set()

    with Fleet("crossing", endpoint, run="e2e-lost", gcu_status=on_status) as fleet:
        fleet_ref.append(fleet)
        summary = fleet.gcu.run(fleet.stop)
        fleet.join()
    assert killed.is_set()
    assert fleet.ended["west"] is False
    assert fleet.gcu.supervisor.retired == ["west"]  # no longer monitored (still traffic)
    events = fleet.gcu.supervisor.events
    kinds = [e["kind"] for e in events if e["uav"] == "west"]
    after = kinds[kinds.index("retired") + 1 :]
    assert not set(after) & {"conflict", "intermediate_goals", "hold"}, after
    assert not summary["ok"]
    assert not summary["uavs"]["west"]["reached"]
    assert all(summary["uavs"][u]["reached"] for u in ("east", "north", "south"))


def test_a_lost_sample_is_recovered_by_a_resend(endpoint, reference):
    """A UAV that misses its first tick (as if the sample were lost) is asked again after
    `dcuav.gcu.node.RESEND_S`; the outcome is unchanged."""
    from dcuav.gcu import node as gcu_node

    with Fleet("case2", endpoint, run="e2e-resend") as fleet:
        uav = fleet.uavs["uav1"]
        real_handle = uav.handle
        lost = []

        def lossy_handle(item):
            if isinstance(item, bus.Inbound) and isinstance(item.msg, wire.Tick) and not lost:
                lost.append(item.msg)  # dropped on the floor: no answer
                return
            real_handle(item)

        uav.handle = lossy_handle
        t0 = time.monotonic()
        summary = fleet.gcu.run(fleet.stop)
        fleet.join()
    assert lost and lost[0].step == 0
    assert time.monotonic() - t0 >= gcu_node.RESEND_S
    _same_as_in_process(summary, reference("case2"))


class _Sink:
    """Stands in for a publisher: keeps what was put."""

    def __init__(self):
        self.sent = []

    def put(self, msg):
        self.sent.append(msg)


def test_uav_answers_repeated_requests_idempotently():
    """No bus: a repeated tick or turn is answered with the same message, never acted on twice;
    a tick a few steps on (the ones between lost) is flown to step by step, its plan's states
    one after the other; one too far on, or one already flown, is ignored."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.uav.node import UavNode

    sc = Scenario.load("case2")
    cfg = bus.BusConfig(mode="peer")
    node = UavNode(sc, "uav1", run="idem", bus=cfg)
    node.configure()
    node._pub_state, node._pub_answer, node._pub_events = _Sink(), _Sink(), _Sink()
    node._inbox = bus.Inbox()
    keys = node.keys

    def inbound(key, msg):
        node.handle(bus.Inbound(key, msg))

    inbound(keys.clock, wire.Tick(step=0, sim_time_s=0.0))
    inbound(keys.clock, wire.Tick(step=0, sim_time_s=0.0))
    assert len(node._pub_state.sent) == 2
    assert wire.fields_equal(*node._pub_state.sent)
    turn = wire.Turn(uav_id="uav1", step=0, round=0, verdict=None)
    inbound(keys.uav_verdict("uav1"), turn)
    inbound(keys.uav_verdict("uav1"), turn)
    first, again = node._pub_answer.sent
    assert first is again and first.proposal is not None  # planned once, answered twice
    assert len(node.agent.solve_times_s) == 1  # one planner call
    from dcuav.uav.node import MAX_TICK_GAP

    inbound(keys.clock, wire.Tick(step=2 + MAX_TICK_GAP, sim_time_s=2.0 + MAX_TICK_GAP))
    assert node.agent.t_s == 0.0 and len(node._pub_state.sent) == 2  # too far: ignored
    assert node.drop_stats["ignored_reasons"] == {"tick out of sequence": 1}
    node.agent.on_verdict(messages.Verdict("uav1", first.proposal.plan_id, 0.0, "approved"))
    inbound(keys.clock, wire.Tick(step=2, sim_time_s=2.0))  # tick 1 lost: flown through
    assert node.agent.t_s == 2.0 and len(node._pub_state.sent) == 3
    np.testing.assert_array_equal(node._pub_state.sent[-1].state, first.proposal.states[2])
    inbound(keys.clock, wire.Tick(step=1, sim_time_s=1.0))  # the lost one, late: ignored
    assert node.agent.t_s == 2.0 and len(node._pub_state.sent) == 3
    assert node.drop_stats["ignored_reasons"] == {
        "tick out of sequence": 2,
        "ticks missed, flown through": 1,
    }


# ---------------------------------------------------------------------------------------------
# A process never dies of what another sent it; the service commands' exit codes.
def test_the_gcu_survives_messages_its_supervisor_refuses(endpoint):
    """The supervisor raises ValueError on the first state and the first proposal it gets
    (as for a message it cannot handle): the GCU counts each, refuses the proposal
    ("continue") and finishes the run, which still succeeds (the UAV proposes again)."""
    with Fleet("case2", endpoint, run="e2e-refuse") as fleet:
        sup = fleet.gcu.supervisor
        real_on_state, real_review = sup.on_state, sup.review
        calls = {"on_state": 0, "review": 0}

        def once(name, real):
            def call(msg):
                calls[name] += 1
                if calls[name] == 1:
                    raise ValueError(f"{name}: refused for the test")
                return real(msg)

            return call

        sup.on_state = once("on_state", real_on_state)
        sup.review = once("review", real_review)
        summary = fleet.gcu.run(fleet.stop)
        fleet.join()
    assert summary["ok"]
    ignored = fleet.gcu.drop_stats["ignored_reasons"]
    assert ignored["state refused by the supervisor: ValueError"] == 1, ignored
    assert ignored["proposal refused by the supervisor: ValueError"] == 1, ignored
    assert any("refused for the test" in e["text"] for e in sup.events if e["kind"] == "rejected")


def test_a_uav_without_a_gcu_gives_up_after_its_join_timeout(endpoint):
    from dcuav.common.domain.scenario import Scenario
    from dcuav.uav.node import NodeError, UavNode

    hub_cfg, client_cfg = bus.hub_and_client(endpoint, lease_ms=500)
    with bus.open_session(hub_cfg):
        node = UavNode(Scenario.load("case2"), "uav1", run="e2e-nogcu", bus=client_cfg,
                       join_timeout_s=0.5)  # fmt: skip
        try:
            node.configure()
            node.activate()
            t0 = time.monotonic()
            with pytest.raises(NodeError, match="no GCU after 0.5 s"):
                node.run(threading.Event())
            assert time.monotonic() - t0 < WAIT_S
        finally:
            node.shutdown()
    assert UavNode(Scenario.load("case2"), "uav1", run="x", bus=client_cfg).join_timeout_s == 120


def test_a_uav_without_a_hub_gives_up_within_its_join_timeout(endpoint):
    # Nothing listens: reaching the hub is part of joining, so the join timeout bounds it
    # (not zenoh's connect timeout of the bus settings, 10 s by default).
    from dcuav.common.domain.scenario import Scenario
    from dcuav.uav.node import NodeError, UavNode

    _, client_cfg = bus.hub_and_client(endpoint)
    assert client_cfg.connect_timeout_ms == 10_000
    node = UavNode(Scenario.load("case2"), "uav1", run="e2e-nohub", bus=client_cfg,
                   join_timeout_s=0.5)  # fmt: skip
    try:
        node.configure()
        started = time.monotonic()
        with pytest.raises(NodeError, match=f"no GCU within 0.5 s: .* at {endpoint}"):
            node.activate()
        assert time.monotonic() - started < 0.5 + 2.0
    finally:
        node.shutdown()


@pytest.fixture
def keep_signals():
    """`stop_on_signals` leaves SIGTERM ignored on exit (by design): restore it for pytest."""
    import signal

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


@pytest.mark.parametrize(
    ("argv", "node"),
    [
        (["gcu", "case2"], "dcuav.gcu.node.GcuNode"),
        (["uav", "case2", "--id", "uav1"], "dcuav.uav.node.UavNode"),
    ],
)
def test_a_crashing_service_exits_4_with_an_error_status(argv, node, monkeypatch, capsys,
                                                          keep_signals):  # fmt: skip
    """An unexpected exception (a bug) is reported (status line, traceback on stderr) with an
    exit code of its own, never 1 ("summary not ok") or a traceback-only death."""
    from dcuav.common.cli import main
    from dcuav.common.runtime import process
    from dcuav.common.runtime.process import EXIT_CRASHED

    def broken(self):
        raise RuntimeError("a bug in configure")

    monkeypatch.setattr(f"{node}.configure", broken)
    monkeypatch.delenv("DCUAV_RUN", raising=False)
    assert main([*argv, "--status", "--insecure"]) == EXIT_CRASHED == 4
    out, err = capsys.readouterr()
    statuses = [process.parse_status(line) for line in out.splitlines()]
    (error,) = [s for s in statuses if s and s["event"] == "error"]
    assert error["message"] == "RuntimeError: a bug in configure" and error["crashed"]
    assert "crashed: RuntimeError: a bug in configure" in err
    assert "Traceback" in err and "in broken" in err


def test_the_run_id_is_the_same_from_every_source(monkeypatch):
    """--run, $DCUAV_RUN and the scenario name give the same id for the same text (the GCU
    and a UAV told the same run in different ways meet on one key space)."""
    import argparse

    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.runtime.services import run_id

    sc = Scenario.load("case2")
    monkeypatch.setenv("DCUAV_RUN", "my_run-1")
    from_env = run_id(argparse.Namespace(run=None), sc)
    from_flag = run_id(argparse.Namespace(run="my_run-1"), sc)
    assert from_env == from_flag == "my_run-1"
    monkeypatch.delenv("DCUAV_RUN")
    named = dataclasses.replace(sc, name="case_2")
    assert run_id(argparse.Namespace(run=None), named) == "case_2"
