"""The GCU process role: `GcuNode` runs the `Supervisor` of one scenario over Zenoh.

Lifecycle (explicit, like a ROS 2 lifecycle node): ``configure()`` builds the supervisor
(which owns the world) from the scenario; ``activate()`` opens the session and declares
subscribers, publishers and the liveliness token ``alive/gcu``; ``run(stop)`` waits for every
UAV (and the logger if expected), drives the clock until the run ends and returns the summary;
``shutdown()`` undeclares everything and closes the session (always call it, in ``finally``).

The clock. In lockstep (default) simulated time advances only when every UAV has answered: the node
is the `UavLink` of `dcuav.gcu.sim.fly`, the tick sequence the in-process loop
(`dcuav.gcu.sim.run_scenario`) runs too (its messages on the wire are in `dcuav.common.net.wire`),
so the same scenario gives the same summary as ``dcuav run --in-process``. Deconfliction is the
supervisor's: each approved plan is a moving obstacle (a sphere of radius safety_radius_m) for the
others, so centres stay 2 x safety_radius_m apart. In real-time mode (``rate_hz``) a tick starts
every 1/rate_hz wall seconds; whatever a UAV has not answered by then is skipped for that tick (the
UAV keeps flying its approved plan, or hovers), so that mode is not deterministic.

A UAV whose liveliness token disappears, or that does not answer within `step_timeout_s`, is
declared lost: the run goes on without it (`Supervisor.retire`: it is no longer monitored;
its last state and approved plan stay in the supervisor, as traffic for the others) and its
summary entry says it did not reach its goal.

A well-formed message the supervisor refuses (a ValueError from `on_state` or `review`: an
implausible state, a proposal it cannot check) is logged and counted in `drop_stats` (as
ignored, by reason); a refused proposal is answered "continue". The GCU never dies of what a
UAV sent.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dcuav.common.domain.messages import Envelopes, Observations, UavState, Verdict
from dcuav.common.domain.scenario import Scenario
from dcuav.common.net import bus, wire
from dcuav.common.net.bus import NodeError
from dcuav.gcu.sensing import WorldSim
from dcuav.gcu.sim import NegotiationError, RunResult, fly, write_outputs
from dcuav.gcu.supervisor import Supervisor

log = logging.getLogger("dcuav.gcu")

RESEND_S = 0.5  # a request unanswered this long is sent again (requests are idempotent;
# with 5-10 % of messages lost in lockstep, each loss costs this long: 2 s made runs crawl)
LINGER_S = 10.0  # after the end, how long the GCU waits for the others to leave
RESEND_DONE_S = 0.5  # ... sending its RunDone again this often to those still there


@dataclass
class _Peer:
    """What the GCU knows of one UAV process."""

    uav_id: str
    alive: bool = False
    lost: str = ""  # why it was declared lost ("" while it is in the run)
    proposals: int = 0
    solve_times_s: list | None = None
    failed_plans: int = 0


class GcuNode(bus.Node):
    """The GCU of one run (see the module docstring for the lifecycle and the clock).

    on_status: called as ``on_status(event, **fields)`` at ``started``, each ``progress``
    step and ``done`` (the service prints them for the launcher; tests may record them).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        run: str,
        bus: bus.BusConfig,
        out_dir: str | Path | None = None,
        rate_hz: float | None = None,
        expect_recorder: bool = False,
        join_timeout_s: float = 120.0,
        step_timeout_s: float = 600.0,
        on_status: Callable[..., None] | None = None,
    ) -> None:
        super().__init__("GcuNode")
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.scenario = scenario
        self.run_id = wire.check_name("run", run)
        self.keys = wire.Keys(run)
        self.bus_config = bus
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.rate_hz = rate_hz
        self.expect_recorder = expect_recorder
        self.join_timeout_s = join_timeout_s
        self.step_timeout_s = step_timeout_s
        self.on_status = on_status or (lambda event, **fields: None)
        self.supervisor = None
        self.summary: dict | None = None
        self.ticks = 0
        self.wall_time_s = 0.0  # run(): joining, flying, the summary
        self.flight_time_s = 0.0  # the ticks alone
        # Wall time from the GCU detecting a conflict (a verdict asking for another plan) to
        # the UAV acknowledging the approval of its new plan, one entry per negotiation.
        self.replan_latencies_s: list[float] = []
        self._peers: dict[str, _Peer] = {}
        self._recorder_alive = False
        # Every plan proposal received, encoded, by (uav, step, round): the `archive`
        # queryable, from which the logger fills what the bus did not bring it.
        self._archive: dict[tuple[str, int, int], bytes] = {}
        self._events_sent = 0
        self._stop = None
        self._wall0 = 0.0  # real time: the wall clock at tick 0
        self._deadline: float | None = None  # real time: when the current tick must end

    # -- lifecycle -----------------------------------------------------------------------------
    def configure(self) -> None:
        self._require("unconfigured")
        self.world = WorldSim(self.scenario)  # the truth; the supervisor sees what it may
        self.supervisor = Supervisor(self.scenario)
        self._ids = sorted(self.scenario.uav_ids)
        self._peers = {uid: _Peer(uid, solve_times_s=[]) for uid in self._ids}
        self.state = "configured"

    def activate(self) -> None:
        self._require("configured")
        try:
            inbox = self._open(self.bus_config)
            k = self.keys
            inbox.subscribe(self._session, k.uav_states, UavState)
            inbox.subscribe(self._session, k.uav_plans, wire.Answer)
            inbox.watch(self._session, k.alive_uavs)
            inbox.watch(self._session, k.alive_recorder)
            self._pub_clock = self._publisher(k.clock)
            self._pub_obstacles = self._publisher(k.obstacles)
            if self.scenario.sensing is not None:
                self._pub_observed = self._publisher(k.observed)
                self._pub_envelopes = self._publisher(k.envelopes)
            self._pub_events = self._publisher(k.events)
            self._pub_done = self._publisher(k.done)
            self._pub_turn = {uid: self._publisher(k.uav_verdict(uid)) for uid in self._ids}
            archive = self._session.declare_queryable(k.archive, self._on_archive_query)
            self._stack.callback(archive.undeclare)
            token = self._session.liveliness().declare_token(k.alive_gcu)
            self._stack.callback(token.undeclare)
        except BaseException:
            self._stack.close()
            raise
        self.state = "active"

    # -- the run -------------------------------------------------------------------------------
    def run(self, stop=None) -> dict | None:
        """Fly the scenario; the summary, or None when `stop` (a threading.Event) was set."""
        self._require("active")
        self._stop = stop
        wall0 = time.perf_counter()
        try:
            if not self._join():
                return None
            self.on_status("started", uavs=len(self._ids), run=self.run_id)
            flight0 = time.perf_counter()
            try:
                flight = fly(
                    self.scenario,
                    self.supervisor,
                    self,
                    world=self.world,
                    observer=self._sensed if self.scenario.sensing is not None else None,
                )
            except NegotiationError as exc:
                raise NodeError(str(exc)) from None
            self.flight_time_s = time.perf_counter() - flight0
            self.ticks = flight.ticks
            self.replan_latencies_s = flight.replan_latencies_s
            reason = flight.reason
            if reason is None:
                return None
        finally:
            self.wall_time_s = time.perf_counter() - wall0
        sup = self.supervisor
        self.summary = sup.summary(self.world.truth)
        self._publish_events()
        self._write_outputs()
        done = wire.RunDone(
            sim_time_s=float(sup.t_s),
            reason=reason[: wire.MAX_STR_LEN],  # sim keeps it short; the wire refuses more
            ok=bool(self.summary["ok"]),
            summary_json=json.dumps(self.summary, allow_nan=False),
            proposals=len(self._archive),
        )
        self._pub_done.put(done)
        self._linger(done)
        self.on_status(
            "done", ok=bool(self.summary["ok"]), reason=reason, **self._progress_fields()
        )
        self.state = "done"
        return self.summary

    def _linger(self, done: wire.RunDone) -> None:
        """After `RunDone`: stay up (the hub of the run) until the UAVs and the logger have
        left, at most `LINGER_S`, so none of them sees the GCU vanish before the end; `done`
        is sent again every `RESEND_DONE_S` to those still there (a lost one would leave them
        waiting). A lost UAV is not waited for."""
        self.state = "ending"
        deadline = time.monotonic() + LINGER_S
        resend = time.monotonic() + RESEND_DONE_S
        while not self._stopped() and time.monotonic() < deadline:
            waiting = any(p.alive and not p.lost for p in self._peers.values())
            if not waiting and not self._recorder_alive:
                return
            if time.monotonic() >= resend:
                self._pub_done.put(done)
                resend = time.monotonic() + RESEND_DONE_S
            self._handle(self._inbox.get(0.05))

    def _sensed(self, msg) -> None:
        """fly's observer: with [sensing], what the supervisor took in and believes, for the
        logger (the rest goes on the bus as the exchange itself)."""
        if isinstance(msg, Observations):
            self._pub_observed.put(msg)
        elif isinstance(msg, Envelopes):
            self._pub_envelopes.put(msg)

    def _stopped(self) -> bool:
        return self._stop is not None and self._stop.is_set()

    def _join(self) -> bool:
        """Wait for every UAV's token (and the logger's) and for their subscribers."""
        deadline = time.monotonic() + self.join_timeout_s
        while not self._stopped():
            ready = all(p.alive for p in self._peers.values()) and (
                self._recorder_alive or not self.expect_recorder
            )
            if ready and all(self._pub_turn[u].matched for u in self._ids):
                return True
            if time.monotonic() > deadline:
                missing = [u for u, p in self._peers.items() if not p.alive]
                if self.expect_recorder and not self._recorder_alive:
                    missing.append("recorder")
                waiting = ", ".join(missing) or "their subscribers"
                raise NodeError(f"not joined after {self.join_timeout_s:g} s: {waiting}")
            self._handle(self._inbox.get(0.05))
        return False

    # -- the UavLink of `dcuav.gcu.sim.fly`: the UAV processes over Zenoh
    # ---------------------------
    def start_tick(self, k: int, t: float) -> bool:
        if self._stopped():
            return False
        self.ticks = k  # the progress status line reports it
        if self.rate_hz is not None:
            if k == 0:
                self._wall0 = time.monotonic()
            self._deadline = self._wall0 + (k + 1) / self.rate_hz
        self._pub_obstacles.put(self.world.snapshot(t))
        return True

    def states(self, k: int, t: float) -> dict[str, UavState] | None:
        tick = wire.Tick(step=k, sim_time_s=t)
        return self._gather(
            lambda uids: self._pub_clock.put(tick),
            self._live(),
            lambda item: isinstance(item.msg, UavState) and abs(item.msg.sim_time_s - t) <= 1e-9,
            self._deadline,
            f"states at t = {t:g} s",
        )

    def turns(self, k: int, round_: int, verdicts: dict[str, Verdict | None]):
        """Send each UAV its turn; their proposals (uav_id -> proposal or None), or None when
        stopped."""
        turns = {
            uid: wire.Turn(uav_id=uid, step=k, round=round_, verdict=v)
            for uid, v in verdicts.items()
        }
        answers = self._gather(
            lambda uids: [self._pub_turn[u].put(turns[u]) for u in uids],
            [u for u in turns if not self._peers[u].lost],
            lambda item: (
                isinstance(item.msg, wire.Answer) and (item.msg.step, item.msg.round) == (k, round_)
            ),
            self._deadline,
            f"answers to step {k} round {round_}",
        )
        return None if answers is None else {u: a.proposal for u, a in answers.items()}

    def note_proposal(self, uid: str, proposal) -> None:
        peer = self._peers[uid]
        peer.proposals += 1
        peer.solve_times_s.append(float(proposal.solve_time_s))
        if not proposal.converged:
            peer.failed_plans += 1

    def refused(self, uid: str, what: str, exc: ValueError) -> None:
        """A well-formed message from `uid` the supervisor refused: counted (as ignored, by
        reason; the inbox counted it as received and valid), logged, and the run goes on."""
        log.warning("%s: %s refused: %s", uid, what, exc)
        self._inbox.stats.ignore(f"{what} refused by the supervisor: {type(exc).__name__}")

    def end_tick(self, k: int, t: float) -> bool:
        self._publish_events()
        self.on_status("progress", **self._progress_fields(t))
        if self._deadline is None:
            return True  # lockstep: a stop is seen when the next tick starts
        self._idle_until(self._deadline)
        return not self._stopped()

    def _gather(self, send, uids, matches, deadline, what: str):
        """Send the request (``send(uids)``) and collect one matching reply from each UAV.

        Late replies trigger a resend to those still silent; a UAV that is lost, or silent
        until `step_timeout_s` (lockstep) or the tick `deadline` (real time), is left out.
        None when stopped.
        """
        uids = sorted(set(uids))
        if not uids:
            return {}
        send(uids)
        sent = time.monotonic()
        got: dict[str, Any] = {}
        give_up = time.monotonic() + self.step_timeout_s if deadline is None else deadline
        while True:
            waiting = [u for u in uids if u not in got and not self._peers[u].lost]
            if not waiting:
                return got
            if self._stopped():
                return None
            now = time.monotonic()
            if now >= give_up:
                if deadline is None:
                    for uid in waiting:
                        self._lose(uid, f"no {what} within {self.step_timeout_s:g} s")
                    continue
                return got  # real time: the tick moves on without them
            if now - sent > RESEND_S:
                log.info("resending %s to %s", what, ", ".join(waiting))
                send(waiting)
                sent = now
            item = self._inbox.get(min(0.1, max(0.0, give_up - now)))
            if item is None or not self._handle(item):
                continue
            uid = self._sender(item)
            if uid in waiting and matches(item):
                got[uid] = item.msg
            else:
                self._late(item)

    def _idle_until(self, deadline: float) -> None:
        """Real time: handle liveliness and drop late replies until the next tick is due."""
        while not self._stopped():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            item = self._inbox.get(min(left, 0.1))
            if self._handle(item):
                self._late(item)

    # -- inputs --------------------------------------------------------------------------------
    def _handle(self, item) -> bool:
        """Update liveliness; True for a message from a known UAV (key and content agree)."""
        if item is None:
            return False
        if isinstance(item, bus.Presence):
            if item.key == self.keys.alive_recorder:
                self._recorder_alive = item.alive
                return False
            with contextlib.suppress(wire.WireError):
                uid = self.keys.uav_id_of(item.key)
                peer = self._peers.get(uid)
                if peer is not None:
                    peer.alive = item.alive
                    if not item.alive and self.state == "active" and not peer.lost:
                        self._lose(uid, "its liveliness token disappeared")
            return False
        uid = self._sender(item)
        if uid is None:
            self._inbox.stats.ignore("from an unknown UAV, or uav_id differs from its key")
            return False
        msg = item.msg
        if isinstance(msg, wire.Answer) and msg.proposal is not None:
            key = (uid, msg.step, msg.round)
            if key not in self._archive:
                self._archive[key] = wire.encode(msg)
        return True

    def _on_archive_query(self, query) -> None:
        """Zenoh's thread: reply with every archived proposal (a snapshot of the dict)."""
        try:
            for payload in list(self._archive.values()):
                query.reply(self.keys.archive, payload)
        except Exception as exc:  # noqa: BLE001 - a failed reply must not reach zenoh's thread
            log.warning("could not answer an archive query: %r", exc)

    def _late(self, item) -> None:
        """Real time: a state that missed its tick is still where the UAV was then. It goes
        into the UAV's flown record (what the GCU has seen it fly, in time order) when it is
        newer than the last one there; decisions went on without it."""
        msg = item.msg
        if not isinstance(msg, UavState) or self.supervisor is None:
            return
        last = self.supervisor.last_report_s(msg.uav_id)
        if last is not None and msg.sim_time_s <= last + 1e-9:
            return  # a resend, or older than what is recorded
        try:
            self.supervisor.on_state(msg)
        except ValueError as exc:
            self.refused(msg.uav_id, "late state", exc)

    def _sender(self, item) -> str | None:
        try:
            uid = self.keys.uav_id_of(item.key)
        except wire.WireError:
            return None
        if uid not in self._peers or getattr(item.msg, "uav_id", uid) != uid:
            return None
        return uid

    def _lose(self, uid: str, why: str) -> None:
        peer = self._peers[uid]
        if not peer.lost:
            peer.lost = why
            log.warning("UAV %s lost: %s", uid, why)
            if self.supervisor is not None:
                self.supervisor.retire(uid, why)  # not monitored any more; still traffic
            t = float(self.supervisor.t_s) if self.supervisor is not None else 0.0
            self._pub_events.put(wire.RunEvent(sim_time_s=t, source="gcu", kind="lost",
                                               text=f"{uid} lost: {why}"))  # fmt: skip

    def _live(self) -> list[str]:
        return [u for u in self._ids if not self._peers[u].lost]

    # -- outputs -------------------------------------------------------------------------------
    def _publish_events(self) -> None:
        events = self.supervisor.events
        for ev in events[self._events_sent :]:
            self._pub_events.put(
                wire.RunEvent(
                    sim_time_s=float(ev["sim_time_s"]),
                    source=str(ev["uav"]),
                    kind=str(ev["kind"]),
                    text=str(ev["text"])[: wire.MAX_STR_LEN],
                )
            )
        self._events_sent = len(events)

    def _progress_fields(self, t: float | None = None) -> dict:
        sup = self.supervisor
        return {
            "step": self.ticks,
            "sim_time_s": float(sup.t_s if t is None else t),
            "duration_s": float(self.scenario.duration_s),
            "uavs": len(self._ids),
            "reached": sum(1 for ev in sup.events if ev["kind"] == "reached"),
            "replans": sum(1 for ev in sup.events if ev["kind"] in ("intermediate_goals", "hold")),
            "lost": sorted(u for u, p in self._peers.items() if p.lost),
        }

    def _write_outputs(self) -> None:
        if self.out_dir is None:
            return
        result = RunResult.of(
            self.supervisor,
            self.summary,
            self._peers,
            ticks=self.ticks,
            wall_time_s=self.wall_time_s,
            world=self.world,
            scenario=self.scenario,
        )
        write_outputs(
            result,
            self.out_dir,
            runtime="zenoh-" + ("lockstep" if self.rate_hz is None else "realtime"),
            extra={
                "rate_hz": self.rate_hz,
                "lost": {u: p.lost for u, p in self._peers.items() if p.lost},
                "dropped_messages": self.drop_stats,
                "replan_latency_s": list(self.replan_latencies_s),
                "flight_time_s": self.flight_time_s,
                # What `--faults` did to the GCU's own messages (dcuav.common.net.faults).
                "injected_faults": dict(self.faults.stats) if self.faults is not None else {},
            },
        )
