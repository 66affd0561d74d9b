"""The lockstep tick sequence (`fly`), and the single-process run on it (`run_scenario`).

Each tick at t = k dt_s (k = 0, 1, ..., bounded by duration_s / dt_s)::

    1. every UAV (sorted ids) reports its state        link.states -> sup.on_state
    2. stop if every goal is reached or time is up     sup.done(t)
    3. the GCU re-checks every approved flight         sup.monitor(t) -> verdicts
    4. every UAV gets its turn: its monitoring verdict, or None (then it proposes a plan if
       it needs one); then per UAV (sorted ids) review / answer rounds until the GCU
       approves or says continue (bounded by `max_rounds`)
    5. every UAV flies one step                        link.end_tick

`fly` is that sequence, written once; a `UavLink` is how it reaches the UAVs. In this process
(`run_scenario`) they are `UavAgent` objects; over Zenoh (`dcuav.gcu.node.GcuNode`, issue 4) they
are processes that receive a turn and answer, so both runtimes call the supervisor in the same
order with the same messages (`dcuav.common.domain.messages`) and give the same summary.

Outputs (`write_outputs`): ``summary.json`` (exactly the summary contract of issue 3),
``flown.csv`` (one row per UAV and sample of the summary's ``flown``, a tick or, with the
rigid-body plant, a 10 Hz sample: the full state, the controls being flown and the rotor
speeds, `FLOWN_COLUMNS`) and ``run.json`` (the resolved
scenario that ran, the GCU's event log, interventions, the convergence history of every
approved plan, the planner's wall times, which are not deterministic and so stay out of
the summary, and with the rigid-body plant ``wind``: per UAV the statistics of the true wind
it reported meeting, `Supervisor.wind_report`). All of it comes from the supervisor, which
both runtimes drive the same way, so both write the same summary.json and flown.csv.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from dcuav.common.domain.messages import PlanProposal, UavState, Verdict
from dcuav.common.domain.model import CONTROL_NAMES, ROTOR_NAMES, STATE_NAMES
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.sensing import WorldSim
from dcuav.gcu.supervisor import FlownTrack, Supervisor

# The columns of flown.csv: the UAV, the sample's time, its full state, the controls flown
# from it, the rotor speeds they need, and the id of the plan flown from it (-1: none).
FLOWN_COLUMNS = ("uav_id", "t_s", *STATE_NAMES, *CONTROL_NAMES, *ROTOR_NAMES, "plan_id")


@dataclass(frozen=True)
class RunResult:
    """The outcome of one run: `summary` (the contract), `scenario` (resolved, plain dict),
    the GCU's `events`, `interventions` per UAV, planner `solve_times_s` per UAV (wall
    times), `flown` per UAV (`FlownTrack`: states, controls and rotor speeds at the summary's
    samples), `plans` per UAV (every approved plan with its convergence history, plain, as
    `plan_record` gives it), `ticks` simulated and the `wall_time_s` of the whole run;
    `wind` per rigid-body UAV (`Supervisor.wind_report`; None: no UAV reported its wind);
    `phases_s`: where the wall time went (`PHASES`; None: not timed)."""

    summary: dict
    scenario: dict
    events: list
    interventions: dict
    solve_times_s: dict
    failed_plans: dict
    flown: dict[str, FlownTrack]
    plans: dict[str, list[dict]]
    ticks: int
    wall_time_s: float
    sensing: dict | None = None
    wind: dict | None = None
    phases_s: dict[str, float] | None = None

    @property
    def ok(self) -> bool:
        return bool(self.summary["ok"])

    @classmethod
    def of(
        cls,
        sup: Supervisor,
        summary: dict,
        uavs: Mapping,
        *,
        ticks: int,
        wall_time_s: float,
        world: WorldSim | None = None,
        scenario: Scenario | None = None,
        phases_s: dict[str, float] | None = None,
    ) -> RunResult:
        """The result of a run the supervisor `sup` watched in `world` (the world simulation
        of `scenario`: with [sensing], the supervisor holds no obstacles); `uavs`: per UAV id,
        whatever counted its plans (`solve_times_s`, `failed_plans`): an agent in this
        process, the GCU's record of a UAV process."""
        return cls(
            summary=summary,
            scenario=(scenario or sup.scenario).to_dict(),
            sensing=world.report() if world is not None else None,
            events=list(sup.events),
            interventions=sup.interventions(),
            solve_times_s={uid: list(u.solve_times_s) for uid, u in uavs.items()},
            failed_plans={uid: u.failed_plans for uid, u in uavs.items()},
            flown=sup.flown_tracks(),
            plans={
                uid: [plan_record(p) for p in plans] for uid, plans in sup.approved_plans().items()
            },
            ticks=ticks,
            wall_time_s=wall_time_s,
            wind=sup.wind_report() or None,
            phases_s=phases_s,
        )


def plan_record(p: PlanProposal) -> dict:
    """An approved plan as run.json keeps it: when and what it was, and the planner's
    convergence over its DC iterations (`residual_history` (I+1,): max-abs KKT residual;
    `lambda_history` (I,): coordination step length; both concatenated over the legs)."""
    return {
        "plan_id": p.plan_id,
        "sim_time_s": p.sim_time_s,
        "purpose": p.purpose,
        "legs": len(p.leg_ends),
        "intermediate_goals_m": p.intermediate_goals_m.tolist(),
        "converged": p.converged,
        "iterations": len(p.lambda_history),
        "residual_history": p.residual_history.tolist(),
        "lambda_history": p.lambda_history.tolist(),
    }


def max_rounds(scenario: Scenario) -> int:
    """Review/answer rounds one UAV may need in one tick (the GCU's attempt limits, plus the
    first proposal and the final answer)."""
    return scenario.gcu.max_attempts + scenario.gcu.max_hold_attempts + 2


class NegotiationError(RuntimeError):
    """A UAV and the GCU did not settle within the rounds `max_rounds` allows."""


# Where a run's wall time goes (`Flight.phases_s`, `RunResult.phases_s`): the UAVs' reports
# (`UavLink.states`), the supervisor taking them in (`on_state`), monitoring, the UAVs' turns
# (in this process: their agents and planner; over Zenoh: waiting for their answers), the
# reviews, the end of each tick (the UAVs fly a step), and after the ticks the summary.
PHASES = ("states", "on_state", "monitor", "turns", "review", "end_tick", "summary")


@dataclass
class Flight:
    """What `fly` returns: why the run ended ("every goal reached", "duration spent"; None
    when the link stopped it), the last tick, and the replanning latencies: wall time from
    the GCU asking a UAV for another plan (a verdict with intermediate goals or hold) to the
    UAV's answer to the approval of its new plan, one entry per negotiation settled in its
    tick; `phases_s`: the wall time spent in each part of the ticks (`PHASES`)."""

    reason: str | None
    ticks: int
    replan_latencies_s: list[float] = field(default_factory=list)
    phases_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))


class UavLink(Protocol):
    """The UAVs as `fly` sees them. `start_tick` and `end_tick` return False, `states` and
    `turns` None, when the run is to stop."""

    def start_tick(self, k: int, t: float) -> bool:
        """Tick k at simulated time t begins (publish the obstacles, start a deadline)."""

    def states(self, k: int, t: float) -> dict[str, UavState] | None:
        """The UAVs' states at t, by id (a UAV that did not report is left out)."""

    def turns(
        self, k: int, round_: int, verdicts: dict[str, Verdict | None]
    ) -> dict[str, PlanProposal | None] | None:
        """Give each UAV in `verdicts` its turn (None: propose if you need a plan); their
        answers by id: a proposal, or None when they are content."""

    def note_proposal(self, uid: str, proposal: PlanProposal) -> None:
        """A proposal the GCU is about to review."""

    def refused(self, uid: str, what: str, exc: ValueError) -> None:
        """The supervisor refused `what` ("state", "proposal") from `uid`: raise to end the
        run, or return to go on (a refused proposal is then answered "continue")."""

    def end_tick(self, k: int, t: float) -> bool:
        """Tick k has ended: the UAVs fly one step."""


def _asks_replan(verdict: Verdict) -> bool:
    """A verdict that reports a conflict and asks the UAV for another plan."""
    return verdict.decision in ("intermediate_goals", "hold")


def _named(ids: list[str], most: int = 10) -> str:
    """`ids` joined by commas, the first `most` of them and then how many more: a reason
    stays one short line (the wire's `RunDone.reason` holds 4096 characters; 996 lost UAVs'
    ids did not fit, and every UAV dropped the GCU's end of the run as invalid)."""
    if len(ids) <= most:
        return ", ".join(ids)
    return f"{', '.join(ids[:most])} and {len(ids) - most} more"


def fly(
    scenario: Scenario,
    sup: Supervisor,
    link: UavLink,
    *,
    observer: Callable[[object], None] | None = None,
    world: WorldSim | None = None,
) -> Flight:
    """Run the ticks of `scenario` (module docstring) between `sup` and the UAVs of `link`,
    in `world` (the world simulation: the truth, and with [sensing] the sensors that feed
    `sup`; default: a new one of `scenario`).

    observer: called with every message that passes, in order (per tick the `ObstacleStates`
    first, then each `UavState`, with [sensing] the `Observations` the supervisor takes in and
    the `Envelopes` it then believes, then monitoring `Verdict`, `PlanProposal` and review
    `Verdict`). Raises `NegotiationError` when a UAV and the GCU do not settle within
    `max_rounds`.
    """
    see = observer if observer is not None else (lambda msg: None)
    world = world if world is not None else WorldSim(scenario)
    ids = sorted(scenario.uav_ids)
    dt = scenario.dt_s
    last_step = math.ceil(scenario.duration_s / dt - 1e-9)
    bound = max_rounds(scenario)
    flight = Flight(reason=None, ticks=0)
    phase = flight.phases_s
    clock = time.perf_counter
    for k in range(last_step + 1):
        t = k * dt
        flight.ticks = k
        if not link.start_tick(k, t):
            return flight
        if observer is not None:
            see(world.snapshot(t))
        c0 = clock()
        states = link.states(k, t)
        c1 = clock()
        phase["states"] += c1 - c0
        if states is None:
            return flight
        for uid in ids:
            if uid in states:
                see(states[uid])
                try:
                    sup.on_state(states[uid])
                except ValueError as exc:  # implausible: set aside, the run goes on
                    link.refused(uid, "state", exc)
        phase["on_state"] += clock() - c1
        observed = world.observe(t, sup.uav_positions())
        if observed is not None:  # [sensing]: what reaches the supervisor by now
            see(observed)
            sup.on_observations(observed)
            belief = sup.envelopes(t)
            see(belief)
            world.score(belief)
        if sup.done(t):
            if t >= scenario.duration_s - 1e-9:
                done = "duration spent"
            elif sup.retired:
                done = f"every goal reached but {_named(sup.retired)}'s (lost)"
            else:
                done = "every goal reached"
            flight.reason = done
            return flight
        pending = {}
        c0 = clock()
        for verdict in sup.monitor(t):
            see(verdict)
            pending[verdict.uav_id] = verdict
        c1 = clock()
        phase["monitor"] += c1 - c0
        detected = {u: time.perf_counter() for u, v in pending.items() if _asks_replan(v)}
        answers = link.turns(k, 0, {u: pending.get(u) for u in ids if u in states})
        phase["turns"] += clock() - c1
        if answers is None:
            return flight
        for uid in ids:
            if uid not in answers:
                continue
            msg = answers[uid]
            for r in range(1, bound + 1):
                if msg is None:
                    break
                see(msg)
                link.note_proposal(uid, msg)
                c0 = clock()
                try:
                    verdict = sup.review(msg)
                except ValueError as exc:  # never die of what a UAV sent: refuse it
                    link.refused(uid, "proposal", exc)
                    verdict = sup.refuse(uid, f"plan {msg.plan_id} refused: {exc}")
                c1 = clock()
                phase["review"] += c1 - c0
                see(verdict)
                if _asks_replan(verdict):
                    detected.setdefault(uid, time.perf_counter())
                reply = link.turns(k, r, {uid: verdict})
                phase["turns"] += clock() - c1
                if reply is None:
                    return flight
                if uid not in reply:  # lost, or late in real time: an approval unconfirmed
                    msg = None
                    break
                if verdict.decision == "approved":
                    sup.confirm(uid, verdict.plan_id)  # it answered: it flies the plan
                if verdict.decision == "approved" and uid in detected:
                    # The UAV has answered the approval: it now holds the new plan.
                    flight.replan_latencies_s.append(time.perf_counter() - detected.pop(uid))
                msg = reply[uid]
            if msg is not None:
                raise NegotiationError(f"{uid}: negotiation at t = {t:g} s exceeded {bound} rounds")
        c0 = clock()
        ended = link.end_tick(k, t)
        phase["end_tick"] += clock() - c0
        if not ended:
            return flight
    flight.reason = "duration spent"
    return flight


class _Agents:
    """`UavLink` to `UavAgent` objects in this process; shows progress if asked."""

    def __init__(self, scenario: Scenario, sup: Supervisor, planner, progress) -> None:
        from dcuav.uav.agent import UavAgent  # not imported by the GCU process, which uses fly()

        self.sup = sup
        self.agents = {
            uid: UavAgent(scenario, uid, planner=planner) for uid in sorted(scenario.uav_ids)
        }
        self.dt = scenario.dt_s
        self.progress = progress
        self.shown = 0

    def start_tick(self, k: int, t: float) -> bool:
        return True

    def states(self, k: int, t: float) -> dict[str, UavState]:
        return {uid: a.state_report(t) for uid, a in self.agents.items()}

    def turns(self, k: int, round_: int, verdicts: dict[str, Verdict | None]):
        return {
            uid: self.agents[uid].on_verdict(v) if v is not None else self.agents[uid].propose()
            for uid, v in verdicts.items()
        }

    def note_proposal(self, uid: str, proposal: PlanProposal) -> None:
        pass  # the agents keep their own planner statistics

    def refused(self, uid: str, what: str, exc: ValueError) -> None:
        raise exc  # in one process a refused message is a bug: say so

    def end_tick(self, k: int, t: float) -> bool:
        if self.progress is not None:
            self.show_events()
            if k % 10 == 0:
                where = "  ".join(
                    f"{uid} {'reached' if a.reached else _fmt(a.state[0:3])}"
                    for uid, a in self.agents.items()
                )
                self.progress(f"t={t:6.1f} s  {where}")
        for agent in self.agents.values():
            agent.advance((k + 1) * self.dt)
        return True

    def show_events(self) -> None:
        for ev in self.sup.events[self.shown :]:
            self.progress(
                f"t={ev['sim_time_s']:6.1f} s  {ev['uav']:>8}  {ev['kind']:<18} {ev['text']}"
            )
        self.shown = len(self.sup.events)


def run_scenario(
    scenario: Scenario,
    *,
    gcu_enabled: bool | None = None,
    planner: Callable | None = None,
    progress: Callable[[str], None] | None = None,
    observer: Callable[[object], None] | None = None,
    envelopes: bool = True,
    broad_phase: bool = True,
    make_way: bool = True,
) -> RunResult:
    """Fly `scenario` in this process until every goal is reached or duration_s is spent.

    gcu_enabled: override the scenario's ``[gcu] enabled`` (False: every plan is approved
    unchecked, the baseline); planner: the UAVs' planner (default `dcuav.uav.planner.plan`);
    progress: called with one line per GCU event and one per 10 simulated steps;
    observer: called with every message the loop passes, in order (`fly`), e.g. a
    recorder's ``record``; envelopes: with [sensing], False gives the naive GCU (the
    predictions without their envelopes: a baseline of `dcuav bench avoidance --sensing`);
    broad_phase: False checks against the whole world each time (`Supervisor`'s reference:
    the same result, slower); make_way: False flies without the GCU's make-way rule (the
    baseline of `dcuav bench traffic`).
    """
    wall0 = time.perf_counter()
    world = WorldSim(scenario)
    sup = Supervisor(scenario, enabled=gcu_enabled, envelopes=envelopes, broad_phase=broad_phase,
                     make_way=make_way)  # fmt: skip
    link = _Agents(scenario, sup, planner, progress)
    flight = fly(scenario, sup, link, observer=observer, world=world)
    if progress is not None:
        link.show_events()
    c0 = time.perf_counter()
    summary = sup.summary(world.truth)
    phases = {**flight.phases_s, "summary": time.perf_counter() - c0}
    return RunResult.of(
        sup,
        summary,
        link.agents,
        ticks=flight.ticks,
        wall_time_s=time.perf_counter() - wall0,
        world=world,
        scenario=scenario,
        phases_s=phases,
    )


def _fmt(p) -> str:
    return "[" + ", ".join(f"{x:.1f}" for x in p) + "]"


def write_outputs(
    result: RunResult, out_dir: str | Path, *, runtime: str = "in-process", extra=None
) -> Path:
    """Write ``summary.json``, ``flown.csv`` and ``run.json`` (which says which `runtime`
    ran, plus the runtime's own `extra` fields) into out_dir; returns the summary's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "summary.json"
    path.write_text(json.dumps(result.summary, indent=1, allow_nan=False) + "\n")
    write_flown_csv(out / "flown.csv", result.flown)
    run = {
        "scenario": result.scenario,
        "runtime": runtime,
        "ticks": result.ticks,
        "wall_time_s": result.wall_time_s,
        "interventions": result.interventions,
        "failed_plans": result.failed_plans,
        "solve_times_s": result.solve_times_s,
        "plans": result.plans,
        "events": result.events,
        **({"sensing": result.sensing} if result.sensing is not None else {}),
        **({"wind": result.wind} if result.wind is not None else {}),
        **(extra or {}),
    }
    (out / "run.json").write_text(json.dumps(run, indent=1, allow_nan=False) + "\n")
    return path


def write_flown_csv(path: str | Path, flown: Mapping[str, FlownTrack]) -> None:
    """`FLOWN_COLUMNS`, one row per UAV (sorted ids) and sample, numbers as repr writes them
    (they read back exactly; ``nan``: a rotor speed the rotors cannot produce)."""
    with open(path, "w", newline="") as f:
        out = csv.writer(f, lineterminator="\n")
        out.writerow(FLOWN_COLUMNS)
        for uid in sorted(flown):
            tr = flown[uid]
            numbers = np.column_stack(
                [tr.times_s, tr.states, tr.controls, tr.rotor_speeds_radps]
            ).tolist()
            for row, plan_id in zip(numbers, tr.plan_ids.tolist(), strict=True):
                out.writerow([uid, *row, plan_id])
