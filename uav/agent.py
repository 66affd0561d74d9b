"""The UAV side, pure (no I/O, no clock): its full state, planning with the DC planner, and
flying only what the GCU approved.

It talks only in the messages of `dcuav.common.domain.messages`: `state_report(t)` gives a
`UavState`; `propose()` plans from the current full 12-state to the goal when it needs a plan;
`on_verdict(Verdict)` stores an approval or plans what the GCU asks (through intermediate
goals, or to a hold point) and returns that `PlanProposal`; `advance(t_next)` flies one step.

Flying. The approved plan is flown state by state: after each step of dt_s the UAV is in the
next planned state (the planner's states satisfy forward-Euler dynamics to its residual,
`PlanProposal.max_residual`), so what the GCU checked is exactly what is flown. Past the end
of its plan (at rest, by the hard terminal constraint) it hovers there. With no approved plan
it never flies anything of its own: at rest it hovers, moving it coasts (hover thrust).

Routes. Planning "through intermediate goals g_1..g_K then to the goal" is K+1 calls of
`dcuav.uav.planner.plan`, each leg from the full state where the last one ended (at rest at g_i,
as the paper's T1 = [T_d1, T_d2, T_d]), N steps each.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dcuav.common.domain.messages import (
    GOAL_TOLERANCE_M,
    REST_SPEED_MPS,
    PlanProposal,
    UavState,
    Verdict,
)
from dcuav.common.domain.model import NX, euler_step, get_params
from dcuav.common.domain.scenario import Scenario


class UavAgent:
    """One UAV of a scenario. `planner` defaults to `dcuav.uav.planner.plan` (same signature)."""

    def __init__(self, scenario: Scenario, uav_id: str, *, planner: Callable | None = None):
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

    # -- state -------------------------------------------------------------------------------
    @property
    def at_rest(self) -> bool:
        return bool(np.linalg.norm(self.state[3:6]) <= REST_SPEED_MPS)

    @property
    def reached(self) -> bool:
        near = np.linalg.norm(self.state[0:3] - self.goal_m) <= GOAL_TOLERANCE_M
        return bool(near and self.at_rest)

    @property
    def plan_exhausted(self) -> bool:
        return self.approved is None or self._index >= self.approved.steps

    def state_report(self, t_s: float | None = None) -> UavState:
        if t_s is not None and abs(t_s - self.t_s) > 1e-9:
            raise ValueError(f"{self.uav_id}: asked for t = {t_s} s, the UAV is at {self.t_s} s")
        return UavState(
            uav_id=self.uav_id,
            sim_time_s=self.t_s,
            state=self.state.copy(),
            plan_id=-1 if self.approved is None else self.approved.plan_id,
            reached=self.reached,
        )

    def wants_plan(self) -> bool:
        """No approved plan, its plan is over short of the goal, or it holds at rest."""
        if self.reached:
            return False
        if self.plan_exhausted:
            return True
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
        if not self.plan_exhausted:
            self._index += 1
            self.state = np.array(self.approved.states[self._index])
        elif not self.at_rest:
            p = get_params(self.params)
            hover = np.array([p.m * p.g, 0.0, 0.0, 0.0])
            self.state = euler_step(self.state, hover, self.dt_s, p)
        self.t_s = float(t_next_s)

    # -- planning ----------------------------------------------------------------------------
    def _plan_route(self, goals: np.ndarray, target: np.ndarray, purpose: str) -> PlanProposal:
        goals = np.asarray(goals, dtype=float).reshape(-1, 3)
        ends = [*goals, np.asarray(target, dtype=float)]
        x = self.state.copy()
        states, controls, leg_ends = [x[None]], [], []
        converged, feasible, residual, solve = True, True, 0.0, 0.0
        res_hist, lam_hist = [], []
        for end in ends:
            r = self._planner(x, end, steps=self.steps, dt=self.dt_s, params=self.params)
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
