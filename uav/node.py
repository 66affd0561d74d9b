"""The UAV process role: `UavNode` runs one `UavAgent` over Zenoh.

Lifecycle: ``configure()`` builds the agent (its planner is `dcuav.uav.planner.plan`);
``activate()`` opens the session, subscribes to the clock, its turns (``uav/<id>/verdict``),
the end of the run and the GCU's liveliness, then declares its own token ``alive/uav/<id>``
(last, so the GCU never talks to it before it listens); ``run(stop)`` answers the GCU until the
run ends; ``shutdown()`` closes everything (always, in ``finally``).

What it does with each message (the agent decides; the node only carries):

- `wire.Tick` (step k): fly to t_k (`UavAgent.advance`, one step of dt_s at a time; none at
  step 0; with a rigid-body plant the agent integrates it over the step) and report
  `UavState` (with the rigid body: the true state, and the 10 Hz samples since the last
  report in its ``track``). A repeated tick is answered with the same report, an older
  one is dropped and counted. A tick up to `MAX_TICK_GAP` steps further on than the next
  (real time: the ticks between were lost) is flown to step by step: the vehicle
  does not stop in the air because its clock messages did; it flies what the GCU approved
  (or hovers), which is where the GCU's checks put it.
- `wire.Turn` (step k, round r): ``agent.on_verdict(verdict)``, or ``agent.propose()`` for a
  round-0 turn without a verdict, answered by a `wire.Answer` carrying the proposal or None.
  The agent flies only the plans the GCU approved.
- `wire.RunDone`: the run is over; the UAV undeclares its token (the GCU, waiting for everyone
  to leave before it closes, need not wait for it) and `run` returns True.
- The GCU's token disappears: the UAV holds. It flies nothing more, not even its approved plan
  (time stands still for it: its state stays the last one the GCU saw) and ignores every tick
  and turn from then on; `run` returns False when stopped or after `orphan_timeout_s`.
- No GCU at all: `NodeError` once `join_timeout_s` (default 120 s, as the GCU waits for its
  UAVs; None: wait until stopped) has passed without the GCU's token, counted from
  ``activate()``: reaching the hub is part of it (``activate`` itself fails after that long
  when nothing accepts the connection), so the wait ends within the timeout plus a few
  milliseconds (``dcuav uav``: plus the process's start, about a second).

An exception in the agent (a malformed verdict the dataclass accepted but the agent refuses)
is logged, published as a `RunEvent`, counted, and answered with no proposal: the process
never dies of a message.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable

from dcuav.common.domain.messages import UavState
from dcuav.common.domain.scenario import Scenario
from dcuav.common.net import bus, wire
from dcuav.common.net.bus import NodeError

log = logging.getLogger("dcuav.uav")

# A tick at most this many steps past the next is flown to (real time: ticks lost on the bus);
# further on it is dropped as out of sequence (it would make the UAV jump ahead of its plan's
# checked present; a forged far tick of issue 14 advanced a UAV 8 steps at once).
MAX_TICK_GAP = 10


class UavNode(bus.Node):
    """One UAV of a run (see the module docstring).

    planner: passed to `UavAgent` (default `dcuav.uav.planner.plan`); on_status: called as
    ``on_status(event, **fields)`` (``holding``, ``done``).
    """

    def __init__(
        self,
        scenario: Scenario,
        uav_id: str,
        *,
        run: str,
        bus: bus.BusConfig,
        orphan_timeout_s: float | None = None,
        join_timeout_s: float | None = 120.0,
        planner: Callable | None = None,
        on_status: Callable[..., None] | None = None,
    ) -> None:
        super().__init__(f"UavNode {uav_id}")
        scenario.uav(uav_id)  # KeyError naming the known ids
        self.scenario = scenario
        self.uav_id = wire.check_name("uav_id", uav_id)
        self.keys = wire.Keys(run)
        self.bus_config = bus
        self.orphan_timeout_s = orphan_timeout_s
        if join_timeout_s is not None and not join_timeout_s > 0:
            raise ValueError(f"join_timeout_s must be > 0 or None, got {join_timeout_s!r}")
        self.join_timeout_s = join_timeout_s
        self.planner = planner
        self.on_status = on_status or (lambda event, **fields: None)
        self.agent = None
        self.holding = False  # the GCU disappeared: fly nothing more
        self.gcu_seen = False
        self.ended = False
        self.step = -1  # the last tick flown to
        self.agent_errors = 0
        self._last_state: UavState | None = None
        self._last_answer: wire.Answer | None = None
        self._held_since: float | None = None
        self._join_started = 0.0  # monotonic time of `activate`: the join timeout runs from it
        self._token = None

    # -- lifecycle -----------------------------------------------------------------------------
    def configure(self) -> None:
        from dcuav.uav.agent import UavAgent

        self._require("unconfigured")
        self.agent = UavAgent(self.scenario, self.uav_id, planner=self.planner)
        self.state = "configured"

    def activate(self) -> None:
        self._require("configured")
        self._join_started = time.monotonic()
        config = self.bus_config
        if self.join_timeout_s is not None:  # reaching the hub is part of joining
            config = dataclasses.replace(
                config, connect_timeout_ms=max(1, round(self.join_timeout_s * 1000))
            )
        try:
            try:
                inbox = self._open(config)
            except bus.BusUnreachable as exc:
                if self.join_timeout_s is None:
                    raise
                raise NodeError(
                    f"no GCU within {self.join_timeout_s:g} s: nothing accepted a connection "
                    f"at {', '.join(exc.endpoints)} (is the GCU, or its router, up?)"
                ) from None
            k = self.keys
            self._pub_state = self._publisher(k.uav_state(self.uav_id))
            self._pub_answer = self._publisher(k.uav_plan(self.uav_id))
            self._pub_events = self._publisher(k.events)
            inbox.subscribe(self._session, k.clock, wire.Tick)
            inbox.subscribe(self._session, k.uav_verdict(self.uav_id), wire.Turn)
            inbox.subscribe(self._session, k.done, wire.RunDone)
            inbox.watch(self._session, k.alive_gcu)
            self._token = self._session.liveliness().declare_token(k.alive_uav(self.uav_id))
            self._stack.callback(self._leave)
        except BaseException:
            self._stack.close()
            raise
        self.state = "active"

    def _leave(self) -> None:
        """Undeclare the liveliness token (once)."""
        token, self._token = self._token, None
        if token is not None:
            token.undeclare()

    # -- the run -------------------------------------------------------------------------------
    def run(self, stop=None) -> bool:
        """Answer the GCU until the run ends (True), or `stop` is set / the orphan timeout
        passes while holding (False); NodeError when no GCU appeared within `join_timeout_s`."""
        self._require("active")
        join_by = None
        if self.join_timeout_s is not None:  # counted from `activate`: connecting included
            join_by = self._join_started + self.join_timeout_s
        while not (stop is not None and stop.is_set()):
            if not self.gcu_seen and join_by is not None and time.monotonic() > join_by:
                raise NodeError(
                    f"no GCU after {self.join_timeout_s:g} s: connected, but no GCU of run "
                    f"{self.keys.run!r} appeared (is it running, with the same --run?)"
                )
            held = self._held_since is not None and self.orphan_timeout_s is not None
            if held and time.monotonic() - self._held_since >= self.orphan_timeout_s:
                return False
            item = self._inbox.get(0.1)
            if item is None:
                continue
            try:
                self.handle(item)
            except Exception as exc:  # a bug in handling one message must not kill the UAV
                log.exception("%s: failed to handle %r", self.uav_id, item)
                self._count_error(f"{type(exc).__name__}: {exc}")
            if self.ended:
                self._leave()  # out of the run: the GCU need not wait for this UAV any more
                self.on_status("done", uav_id=self.uav_id)
                return True
        return False

    def handle(self, item) -> None:
        """One inbox item (`bus.Inbound` or `bus.Presence`)."""
        if isinstance(item, bus.Presence):
            if item.key == self.keys.alive_gcu:
                if item.alive:
                    self.gcu_seen = True
                elif not self.ended:
                    self._hold("the GCU's liveliness token disappeared")
            return
        msg = item.msg
        if isinstance(msg, wire.RunDone):
            self.ended = True
            return
        if self.holding:
            self._inbox.stats.ignore("while holding (no GCU)")
            return
        if isinstance(msg, wire.Tick):
            self._on_tick(msg)
        elif isinstance(msg, wire.Turn):
            self._on_turn(msg)

    def _on_tick(self, tick: wire.Tick) -> None:
        agent = self.agent
        if tick.step == self.step and self._last_state is not None:
            self._pub_state.put(self._last_state)  # a resend: the same answer again
            return
        gap = tick.step - self.step - 1
        if gap < 0 or gap > MAX_TICK_GAP or (tick.step > 0 and self.step < 0):
            self._inbox.stats.ignore("tick out of sequence")
            log.warning("%s: tick %d out of sequence after %d", self.uav_id, tick.step, self.step)
            return
        dt = self.scenario.dt_s
        if abs(tick.sim_time_s - tick.step * dt) > 1e-6 * max(1.0, tick.step * dt):
            self._inbox.stats.ignore("tick time is not step x dt_s")
            return
        if tick.step > 0:
            if gap:
                self._inbox.stats.ignore("ticks missed, flown through")
                log.warning("%s: %d tick(s) missed before %d", self.uav_id, gap, tick.step)
            for k in range(self.step + 1, tick.step + 1):  # bounded: at most the run's steps
                agent.advance(tick.sim_time_s if k == tick.step else k * dt)
        elif abs(tick.sim_time_s - agent.t_s) > 1e-9:
            self._inbox.stats.ignore("tick 0 not at the start time")
            return
        self.step = tick.step
        self._last_answer = None
        self._last_state = agent.state_report(tick.sim_time_s)
        self._pub_state.put(self._last_state)

    def _on_turn(self, turn: wire.Turn) -> None:
        last = self._last_answer
        if last is not None and (last.step, last.round) == (turn.step, turn.round):
            self._pub_answer.put(last)  # a resend
            return
        if turn.step != self.step:
            self._inbox.stats.ignore("turn for another step")
            return
        proposal = None
        try:
            if turn.verdict is not None:
                proposal = self.agent.on_verdict(turn.verdict)
            elif turn.round == 0:
                proposal = self.agent.propose()
        except Exception as exc:  # the agent refused it: answer "nothing", keep running
            log.error("%s: refused turn %d.%d: %s", self.uav_id, turn.step, turn.round, exc)
            self._count_error(f"{type(exc).__name__}: {exc}")
        self._last_answer = wire.Answer(
            uav_id=self.uav_id, step=turn.step, round=turn.round, proposal=proposal
        )
        self._pub_answer.put(self._last_answer)

    def _hold(self, why: str) -> None:
        if self.holding:
            return
        self.holding = True
        self._held_since = time.monotonic()
        log.warning("%s holds at t = %g s: %s", self.uav_id, self.agent.t_s, why)
        self.on_status("holding", uav_id=self.uav_id, sim_time_s=self.agent.t_s, reason=why)
        self._event("holding", f"holds at t = {self.agent.t_s:g} s: {why}")

    def _count_error(self, why: str) -> None:
        self.agent_errors += 1
        self._inbox.stats.ignore(f"refused by the agent: {why.split(':', 1)[0]}")
        self._event("error", why)

    def _event(self, kind: str, text: str) -> None:
        with contextlib.suppress(Exception):
            self._pub_events.put(
                wire.RunEvent(
                    sim_time_s=float(self.agent.t_s),
                    source=self.uav_id,
                    kind=kind,
                    text=text[: wire.MAX_STR_LEN],
                )
            )
