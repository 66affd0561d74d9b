"""The single-process run: one `Supervisor` and one `UavAgent` per UAV in deterministic lockstep.

Each tick at t = k dt_s (k = 0, 1, ..., bounded by duration_s / dt_s)::

    1. every UAV (sorted ids) reports its state        agent.state_report(t) -> sup.on_state
    2. stop if every goal is reached or time is up     sup.done(t)
    3. the GCU re-checks every approved flight         sup.monitor(t) -> verdicts
    4. per UAV (sorted ids): its monitoring verdict, or its own proposal if it needs a plan,
       then review / answer rounds until the GCU approves or says continue (bounded)
    5. every UAV flies one step                        agent.advance(t + dt)

Only the messages of `common.messages` pass between the two sides, so the Zenoh runtime
(issue 4) runs the same classes in the same order over the network with the same outcome.

Outputs (`write_outputs`): ``summary.json`` (exactly the summary contract of issue 3) and
``run.json`` (the resolved scenario that ran, the GCU's event log, interventions, and the
planner's wall times, which are not deterministic and so stay out of the summary).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.scenario import Scenario
from gcu.supervisor import Supervisor
from uav.agent import UavAgent


@dataclass(frozen=True)
class RunResult:
    """The outcome of one run: `summary` (the contract), `scenario` (resolved, plain dict),
    the GCU's `events`, `interventions` per UAV, planner `solve_times_s` per UAV (wall
    times), `ticks` simulated and the `wall_time_s` of the whole run."""

    summary: dict
    scenario: dict
    events: list
    interventions: dict
    solve_times_s: dict
    failed_plans: dict
    ticks: int
    wall_time_s: float

    @property
    def ok(self) -> bool:
        return bool(self.summary["ok"])


def max_rounds(scenario: Scenario) -> int:
    """Review/answer rounds one UAV may need in one tick (the GCU's attempt limits, plus the
    first proposal and the final answer)."""
    return scenario.gcu.max_attempts + scenario.gcu.max_hold_attempts + 2


def run_scenario(
    scenario: Scenario,
    *,
    gcu_enabled: bool | None = None,
    planner: Callable | None = None,
    progress: Callable[[str], None] | None = None,
    observer: Callable[[object], None] | None = None,
) -> RunResult:
    """Fly `scenario` in this process until every goal is reached or duration_s is spent.

    gcu_enabled: override the scenario's ``[gcu] enabled`` (False: every plan is approved
    unchecked, the baseline); planner: the UAVs' planner (default `uav.planner.plan`);
    progress: called with one line per GCU event and one per 10 simulated steps;
    observer: called with every message the loop passes, in order (per tick the
    `ObstacleStates` first, then each `UavState`, monitoring `Verdict`, `PlanProposal` and
    review `Verdict`), e.g. a recorder's ``record``.
    """
    see = observer if observer is not None else (lambda msg: None)
    wall0 = time.perf_counter()
    sup = Supervisor(scenario, enabled=gcu_enabled)
    ids = sorted(scenario.uav_ids)
    agents = {uid: UavAgent(scenario, uid, planner=planner) for uid in ids}
    dt = scenario.dt_s
    last_step = math.ceil(scenario.duration_s / dt - 1e-9)
    bound = max_rounds(scenario)
    shown = 0
    ticks = 0
    for k in range(last_step + 1):
        t = k * dt
        ticks = k
        if observer is not None:
            see(sup.world.snapshot(t))
        for uid in ids:
            report = agents[uid].state_report(t)
            see(report)
            sup.on_state(report)
        if sup.done(t):
            break
        pending = {}
        for verdict in sup.monitor(t):
            see(verdict)
            pending[verdict.uav_id] = verdict
        for uid in ids:
            agent = agents[uid]
            msg = agent.on_verdict(pending[uid]) if uid in pending else agent.propose()
            for _ in range(bound):
                if msg is None:
                    break
                see(msg)
                verdict = sup.review(msg)
                see(verdict)
                msg = agent.on_verdict(verdict)
            if msg is not None:
                raise RuntimeError(f"{uid}: negotiation at t = {t} s exceeded {bound} rounds")
        if progress is not None:
            for ev in sup.events[shown:]:
                progress(
                    f"t={ev['sim_time_s']:6.1f} s  {ev['uav']:>8}  {ev['kind']:<18} {ev['text']}"
                )
            shown = len(sup.events)
            if k % 10 == 0:
                where = "  ".join(
                    f"{uid} {'reached' if a.reached else _fmt(a.state[0:3])}"
                    for uid, a in agents.items()
                )
                progress(f"t={t:6.1f} s  {where}")
        for uid in ids:
            agents[uid].advance((k + 1) * dt)
    if progress is not None:
        for ev in sup.events[shown:]:
            progress(f"t={ev['sim_time_s']:6.1f} s  {ev['uav']:>8}  {ev['kind']:<18} {ev['text']}")
    return RunResult(
        summary=sup.summary(),
        scenario=scenario.to_dict(),
        events=list(sup.events),
        interventions=sup.interventions(),
        solve_times_s={uid: list(a.solve_times_s) for uid, a in agents.items()},
        failed_plans={uid: a.failed_plans for uid, a in agents.items()},
        ticks=ticks,
        wall_time_s=time.perf_counter() - wall0,
    )


def _fmt(p) -> str:
    return "[" + ", ".join(f"{x:.1f}" for x in p) + "]"


def write_outputs(
    result: RunResult, out_dir: str | Path, *, runtime: str = "in-process", extra=None
) -> Path:
    """Write ``summary.json`` and ``run.json`` (which says which `runtime` ran, plus the
    runtime's own `extra` fields) into out_dir; returns the summary's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "summary.json"
    path.write_text(json.dumps(result.summary, indent=1, allow_nan=False) + "\n")
    run = {
        "scenario": result.scenario,
        "runtime": runtime,
        "ticks": result.ticks,
        "wall_time_s": result.wall_time_s,
        "interventions": result.interventions,
        "failed_plans": result.failed_plans,
        "solve_times_s": result.solve_times_s,
        "events": result.events,
        **(extra or {}),
    }
    (out / "run.json").write_text(json.dumps(run, indent=1, allow_nan=False) + "\n")
    return path
