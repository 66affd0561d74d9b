"""The UAV side, pure (no I/O, no clock): its full state, planning with the DC planner, and
flying only what the GCU approved.

It talks only in the messages of `dcuav.common.domain.messages`: `state_report(t)` gives a
`UavState`; `propose()` plans from the current full 12-state to the goal when it needs a plan;
`on_verdict(Verdict)` stores an approval or plans what the GCU asks (through intermediate
goals, or to a hold point) and returns that `PlanProposal`; `advance(t_next)` flies one step.

Flying, with the scenario's plant (`[plant] model`, `dcuav.common.domain.plant_spec`):

- "kinematic" (the default): the approved plan is flown state by state: after each step of
  dt_s the UAV is in the next planned state (the planner's states satisfy forward-Euler
  dynamics to its residual, `PlanProposal.max_residual`), so what the GCU checked is exactly
  what is flown. Past the end of its plan (at rest, by the hard terminal constraint) it hovers
  there. With no approved plan it never flies anything of its own: at rest it hovers, moving
  it coasts (hover thrust).
- "rigid_body": one `dcuav.uav.plant.Plant` (true parameters, drag, its own Gauss-Markov wind,
  seeded from [wind] seed and the UAV's index in the scenario) and one `TrackingController`
  (its integral kept across plans) for the whole run. `advance` integrates rate_hz x dt_s RK4
  steps, the controller tracking the approved plan's segments with rounded corners
  (`dcuav.uav.plant.build_reference`, built for the step's times: a new plan is followed from
  the tick it was approved at); past the plan's end the reference rests at its last position;
  with no plan ever approved, at the position where the UAV then was. `state_report` gives
  the TRUE state of the plant (no estimator) and, in `UavState.track`, the samples flown
  since the previous report (10 Hz: `samples_per_tick`), with the TRUE wind at each of them in
  `UavState.wind_mps` (the plant's own: mean plus its Gauss-Markov gust at that instant, held
  over the plant's next step; no anemometer, no estimate). New plans start from that true state.
  At rest means at most `RIGID_REST_SPEED_MPS` (0.1 m/s: gusts keep the vehicle moving by a
  few cm/s), reached at rest within `RIGID_GOAL_TOLERANCE_M` (0.3 m) of the goal. A plan
  that is over while the vehicle still settles onto its end (the rounded last corner reaches
  rest about smoothing_s after the last knot) wants no new plan until it is at rest.

Routes. Planning "through intermediate goals g_1..g_K then to the goal" is K+1 calls of
`dcuav.uav.planner.plan`, each leg from the full state where the last one ended (at rest at g_i,
as the paper's T1 = [T_d1, T_d2, T_d]), N steps each.

Warm starts (`warm_starts=True`, the default). The agent keeps its last `WARM_MEMORY` legs
(start, end, the planner's result) and starts a new leg from one of them instead of the
straight line (`dcuav.uav.planner.WarmStart`), the most recent that applies:

- the same start and end (a hold or a route retried at a later tick from where the UAV still
  is, or a leg shared by two candidate routes): that plan itself, which the planner accepts at
  once (it already passes the KKT test);
- the same start state, another end (the GCU's next candidate route, or another intermediate
  goal from the same point): that plan with its end points moved (`WarmStart.moved`);
- a start that is one of that plan's states j >= 1 (a replan in flight, kinematic plant: the
  UAV is exactly on its approved plan): the plan's rest from state j, then at rest at its end
  (`WarmStart.shifted`), with its end moved to the new one.

States are compared exactly (a rigid-body UAV's true state is never on its plan: its replans in
flight start cold). A moved guess is used only when its KKT residual is below the straight
line's (`WarmStart.compare`): on the replans of 10 avoidance scenes, each plain and
maneuvering, 27 % of the 94 moved guesses were, and those calls took 7 % fewer Newton
iterations in all than from the straight line (used always, a moved guess took more on 46 % of
them); a shifted guess is used always (110 calls: 13 % fewer iterations, none took more). The
planner solves again from the straight line if a warm solve does not converge. The guess
changes where the iteration starts, not the test it stops on; so the plans flown are the cold
plans' optimum to the planner's tolerance (J1 within 1e-8 relative on the replans of real runs,
`tests/test_planner_warm.py`), and the run's events and summaries are those of cold starts up
to that round-off.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from dcuav.common.domain.messages import PlanProposal, UavState, Verdict
from dcuav.common.domain.model import NX, PSI, euler_step, get_params
from dcuav.common.domain.plant_spec import (
    PlantSpec,
    goal_tolerance_m,
    rest_speed_mps,
    samples_per_tick,
)
from dcuav.common.domain.scenario import Scenario

WARM_MEMORY = 8  # legs remembered for warm starts (a route has a few; candidates a few more)


def plant_spec_of(scenario: Scenario, uav_id: str) -> PlantSpec:
    """The plant one UAV of `scenario` flies: its [plant], with the wind seeded from [wind]
    seed and the UAV's index in the scenario (each UAV meets gusts of its own)."""
    spec = scenario.plant
    index = list(scenario.uav_ids).index(uav_id)
    seed = int(np.random.SeedSequence([spec.wind.seed, index]).generate_state(1)[0])
    return dataclasses.replace(spec, wind=dataclasses.replace(spec.wind, seed=seed))


class UavAgent:
    """One UAV of a scenario. `planner` defaults to `dcuav.uav.planner.plan` (same signature)."""

    def __init__(
        self,
        scenario: Scenario,
        uav_id: str,
        *,
        planner: Callable | None = None,
        warm_starts: bool = True,
    ):
        spec = scenario.uav(uav_id)
        if planner is None:
            from dcuav.uav.planner import compile_kernels
            from dcuav.uav.planner import plan as planner

            compile_kernels()  # now, at start-up, rather than inside the first plan
        self.uav_id = uav_id
        self.goal_m = np.array(spec.goal_m, dtype=float)
        self.steps = scenario.steps
        self.dt_s = scenario.dt_s
        self.params = scenario.params
        self._planner = planner
        self.state = np.zeros(NX)
        self.state[0:3] = spec.start_m
        self.t_s = 0.0
        self.approved: PlanProposal | None = None
        self._index = 0  # index of the current state in approved.states
        self._pending: dict[int, PlanProposal] = {}
        self._next_id = 0
        self.solve_times_s: list[float] = []  # wall time of every planner call (informative)
        self.failed_plans = 0
        self.warm_starts = bool(warm_starts)
        self._legs: list[tuple[np.ndarray, np.ndarray, object]] = []  # (start, end, result)
        self.guesses: list[str] = []  # per planner call: "cold", "same", "moved", "shifted"
        self.rigid = scenario.plant.model == "rigid_body"
        self._rest_speed = rest_speed_mps(scenario.plant)
        self._goal_tolerance = goal_tolerance_m(scenario.plant)
        self._unreported: list[np.ndarray] = []  # rigid body: [t, state] since the last report
        self._unreported_wind: list[np.ndarray] = []  # ... and the wind (3,) at each of them
        self._reported_s = 0.0  # the time of the last report
        if self.rigid:
            self._start_plant(scenario, uav_id)

    def _start_plant(self, scenario: Scenario, uav_id: str) -> None:
        from dcuav.uav.plant import Plant, TrackingController

        spec = plant_spec_of(scenario, uav_id)
        self.plant = Plant(spec, self.state, params=self.params, t0_s=self.t_s)
        self.controller = TrackingController(
            get_params(self.params), max_thrust_to_weight=spec.max_thrust_to_weight
        )
        self._steps_per_tick = round(spec.rate_hz * self.dt_s)
        self._sample_every = self._steps_per_tick // samples_per_tick(self.dt_s)
        self._rest_plan: tuple[np.ndarray, np.ndarray, float] | None = None

    # -- state -------------------------------------------------------------------------------
    @property
    def at_rest(self) -> bool:
        v = self.state[3:6]
        return bool(math.sqrt(float(np.dot(v, v))) <= self._rest_speed)  # np.linalg.norm's

    @property
    def reached(self) -> bool:
        d = self.state[0:3] - self.goal_m
        near = math.sqrt(float(np.dot(d, d))) <= self._goal_tolerance  # np.linalg.norm's
        return bool(near and self.at_rest)

    @property
    def plan_exhausted(self) -> bool:
        return self.approved is None or self._index >= self.approved.steps

    def state_report(self, t_s: float | None = None) -> UavState:
        """The state now (the plant's true state with the rigid body) and, with the rigid body,
        the samples flown since the previous report (then forgotten: one report per tick)."""
        if t_s is not None and abs(t_s - self.t_s) > 1e-9:
            raise ValueError(f"{self.uav_id}: asked for t = {t_s} s, the UAV is at {self.t_s} s")
        track = wind = None
        if self.rigid:
            track = np.array(self._unreported).reshape(-1, 1 + NX)
            wind = np.array(self._unreported_wind).reshape(-1, 3)
            self._unreported, self._unreported_wind = [], []
            self._reported_s = self.t_s
        return UavState(
            uav_id=self.uav_id,
            sim_time_s=self.t_s,
            state=self.state.copy(),
            plan_id=-1 if self.approved is None else self.approved.plan_id,
            reached=self.reached,
            track=track,
            wind_mps=wind,
        )

    def wants_plan(self) -> bool:
        """No approved plan, its plan is over short of the goal (with the rigid body: once at
        rest, not while it settles onto the plan's end), or it holds at rest."""
        if self.reached:
            return False
        if self.approved is None:
            return True
        if self.plan_exhausted:
            return self.at_rest or not self.rigid
        return self.approved.purpose == "hold" and self.at_rest

    # -- exchange ----------------------------------------------------------------------------
    def propose(self) -> PlanProposal | None:
        """A plan straight to the goal if it needs one (see `wants_plan`), else None."""
        if not self.wants_plan():
            return None
        self._pending.clear()
        return self._plan_route(np.zeros((0, 3)), self.goal_m, "goal")

    def on_verdict(self, verdict: Verdict) -> PlanProposal | None:
        """Act on a GCU verdict; returns the next proposal, or None when there is nothing to say."""
        if verdict.uav_id != self.uav_id:
            raise ValueError(f"{self.uav_id}: got a verdict for {verdict.uav_id}")
        if verdict.decision == "approved":
            chosen = self._pending.get(verdict.plan_id)
            if chosen is None:
                if self.approved is not None and self.approved.plan_id == verdict.plan_id:
                    self._pending.clear()
                    return None
                raise ValueError(f"{self.uav_id}: approval of unknown plan {verdict.plan_id}")
            if abs(chosen.sim_time_s - self.t_s) > 1e-9:
                raise ValueError(f"{self.uav_id}: approval of plan {verdict.plan_id} is stale")
            self.approved = chosen
            self._index = 0
            self._pending.clear()
            return None
        if verdict.decision == "continue":
            self._pending.clear()
            return None
        if verdict.decision == "intermediate_goals":
            return self._plan_route(verdict.intermediate_goals_m, self.goal_m, "goal")
        return self._plan_route(np.zeros((0, 3)), verdict.hold_target_m, "hold")  # hold

    def advance(self, t_next_s: float) -> None:
        """Fly one step of dt_s: the next approved state, or hover/coast without a plan."""
        if abs(t_next_s - (self.t_s + self.dt_s)) > 1e-9:
            raise ValueError(
                f"{self.uav_id}: advance to {t_next_s} s from {self.t_s} s is not one step"
            )
        self._pending.clear()
        if self.rigid:
            self._fly_plant(float(t_next_s))
            if not self.plan_exhausted:
                self._index += 1
        elif not self.plan_exhausted:
            self._index += 1
            self.state = np.array(self.approved.states[self._index])
        elif not self.at_rest:
            p = get_params(self.params)
            hover = np.array([p.m * p.g, 0.0, 0.0, 0.0])
            self.state = euler_step(self.state, hover, self.dt_s, p)
        self.t_s = float(t_next_s)

    def _fly_plant(self, t_next_s: float) -> None:
        """One tick of the rigid body: rate_hz x dt_s RK4 steps under the tracking controller."""
        from dcuav.uav.plant import build_reference

        if self.approved is not None:
            X, U, t0 = self.approved.states, self.approved.controls, self.approved.sim_time_s
        else:  # nothing approved yet: rest where it is (then, and from then on)
            if self._rest_plan is None:
                x = np.zeros(NX)
                x[0:3], x[PSI] = self.state[0:3], self.state[PSI]
                p = get_params(self.params)
                self._rest_plan = (np.stack([x, x]), np.array([[p.m * p.g, 0, 0, 0]]), self.t_s)
            X, U, t0 = self._rest_plan
        n = self._steps_per_tick
        t = self.t_s
        if t > self._reported_s + 1e-9:  # a tick flown through without a report: its state too
            self._sample(t)
        times = t + (t_next_s - t) * np.arange(n) / n
        gains = self.controller.gains
        ref = build_reference(
            X, U, self.dt_s, t0, times, get_params(self.params),
            smoothing_s=min(gains.smoothing_s, self.dt_s / 2),
        )  # fmt: skip
        self.controller.follow(ref)
        h = self.plant.h
        for i in range(n):
            if i and i % self._sample_every == 0:
                self._sample(times[i])
            u, _ = self.controller.command(i, self.plant.x, h)
            self.plant.step(u)
            if not np.all(np.isfinite(self.plant.x)):
                raise FloatingPointError(f"{self.uav_id}: plant state not finite at {times[i]} s")
        self.state = self.plant.x.copy()

    def _sample(self, t_s: float) -> None:
        """One sample for the next report: the plant's state and its wind at t_s."""
        self._unreported.append(np.concatenate([[t_s], self.plant.x]))
        self._unreported_wind.append(self.plant.wind.now_mps)

    # -- planning ----------------------------------------------------------------------------
    def _plan_route(self, goals: np.ndarray, target: np.ndarray, purpose: str) -> PlanProposal:
        goals = np.asarray(goals, dtype=float).reshape(-1, 3)
        ends = [*goals, np.asarray(target, dtype=float)]
        x = self.state.copy()
        states, controls, leg_ends = [x[None]], [], []
        converged, feasible, residual, solve = True, True, 0.0, 0.0
        res_hist, lam_hist = [], []
        for end in ends:
            kw = {}
            warm = self._warm_start(x, end)
            if warm is not None:
                kw["warm_start"] = warm
            r = self._planner(x, end, steps=self.steps, dt=self.dt_s, params=self.params, **kw)
            self.guesses.append("cold" if warm is None else warm.source)
            self._remember(x, end, r)
            states.append(r.states[1:])
            controls.append(r.controls)
            leg_ends.append(sum(len(c) for c in controls))
            converged &= bool(r.converged)
            feasible &= bool(np.all(np.isfinite(r.rotor_speeds)))
            residual = max(
                residual, r.residuals.get("dynamics", 0.0), r.residuals.get("terminal", 0.0)
            )
            solve += r.solve_time_s
            res_hist.append(np.asarray(r.residual_history, float)[(1 if res_hist else 0) :])
            lam_hist.append(np.asarray(r.lambda_history, float))
            self.solve_times_s.append(r.solve_time_s)
            x = r.states[-1].copy()
        if not converged:
            self.failed_plans += 1
        proposal = PlanProposal(
            uav_id=self.uav_id,
            plan_id=self._next_id,
            sim_time_s=self.t_s,
            dt_s=self.dt_s,
            purpose=purpose,
            target_m=ends[-1],
            intermediate_goals_m=goals,
            leg_ends=tuple(leg_ends),
            states=np.vstack(states),
            controls=np.vstack(controls),
            converged=converged,
            feasible=feasible,
            max_residual=float(residual),
            solve_time_s=float(solve),
            residual_history=np.concatenate(res_hist),
            lambda_history=np.concatenate(lam_hist),
        )
        self._next_id += 1
        self._pending[proposal.plan_id] = proposal
        return proposal

    def _warm_start(self, x: np.ndarray, end: np.ndarray):
        """The guess for the leg x -> end from the remembered legs (module docstring), or None."""
        if not self.warm_starts:
            return None
        from dcuav.uav.planner import WarmStart

        end = np.asarray(end, dtype=float)
        for start, prev_end, r in reversed(self._legs):
            if np.array_equal(start, x):
                if np.array_equal(prev_end, end):
                    return WarmStart.of(r, "same")
                return WarmStart.of(r).moved(x, end, "moved")
        for _, _, r in reversed(self._legs):
            hits = np.flatnonzero(np.all(r.states[1:] == x, axis=1))
            if hits.size:
                guess = WarmStart.shifted(r, int(hits[0]) + 1)
                return guess.moved(x, end, "shifted", compare=False)
        return None

    def _remember(self, x: np.ndarray, end: np.ndarray, result) -> None:
        """Keep a converged leg for later warm starts (the last `WARM_MEMORY`)."""
        if not (self.warm_starts and getattr(result, "converged", False)):
            return
        if getattr(result, "multipliers", None) is None or len(result.controls) != self.steps:
            return
        self._legs.append((x.copy(), np.array(end, dtype=float), result))
        del self._legs[:-WARM_MEMORY]
