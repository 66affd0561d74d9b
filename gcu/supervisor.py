"""The GCU's supervision logic, pure (no I/O, no clock, no randomness): it checks every plan a
UAV proposes, chooses intermediate goals, falls back to a checked hold, and monitors the rest
of every approved flight as time advances (SPEC section 4).

It talks only in the messages of `dcuav.common.domain.messages`:

- `on_state(UavState)`: a UAV's full state at a tick (also recorded for the summary);
- `monitor(t_s) -> [Verdict]`: re-check every approved flight from now on against what the
  GCU knows now; a new conflict starts a negotiation (an "intermediate_goals" or "hold"
  verdict the UAV answers with a `PlanProposal`);
- `review(PlanProposal) -> Verdict`: approve it, or ask for another plan;
- `done(t_s)`, `summary()`: the end of the run and its summary (the contract of issue 3);
  `flown_tracks()` and `approved_plans()`: what each UAV flew (full states and the controls
  of the approved plans, at the summary's samples) and every plan approved (flown.csv and
  run.json, `dcuav.gcu.sim.write_outputs`); `wind_report()`: the statistics of the wind each
  rigid-body UAV reported meeting (run.json only).

The plant (`[plant]`, `dcuav.common.domain.plant_spec`). With the kinematic replay a UAV flies
its plan's states exactly. With the rigid body it tracks the plan's segments with rounded
corners, within a tube of `PlantSpec.tube_m` (the module docstring there says why a constant and
what it covers): every check below then demands clearance >= safety_radius_m + tube, every
other UAV is a sphere of safety_radius_m + tube (centres stay 2 x (s + tube) apart on the
plans, so 2 s apart on the flights), a proposal whose corners need more than the tube (its
`rounding_bound_m` + `TRACKING_SHARE_M`) is refused, a report is a deviation when any of its
samples (the 10 Hz `UavState.track` and the state) is further than the tube from the plan's
segment point at its time, and reached / at rest use the plant's goal tolerance and at-rest
speed (0.3 m, 0.1 m/s). The summary's `flown` then carries every reported sample (10 Hz), and
`max_tracking_error_m` / `median_tracking_error_m` are over the samples that name a plan: the
distance to that plan's segment point at the same time (0 for the kinematic replay).

What a check covers. A proposal is checked from its first state to its last, then hovering at
its end for `hold_horizon_s` (a UAV at rest cannot dodge at once), against the obstacles the
GCU knows at that time, the world bounds, and every other UAV's approved plan (a sphere of
radius safety_radius_m moving along it, hovering at its end forever; so centres stay 2 x
safety_radius_m apart). Safe means clearance >= safety_radius_m (+ `CHECK_EPS_M`) everywhere,
computed exactly in continuous time (`dcuav.gcu.world`; against an obstacle that accelerates,
a lower bound within `ACCEL_TOL_M` = 1e-4 m of the exact value).

How it stays fast with many UAVs (issue 17; `dcuav.gcu.broadphase`, docs/fleet.md). The other
UAVs' entries are kept in a `BroadPhase` (a spatial hash of their swept boxes, and every
knot time) and replaced only when a UAV's traffic changes (`_sync_traffic`), instead of a
world built for each check (`_world_for`, kept as the reference: `broad_phase=False`). A
check runs on the columns that can come within its radius, with the whole world's knots: the
same numbers for every kept column, so the same verdicts (tests/test_fleet.py compares every
message). Monitoring re-checks a flight only where something changed: a flight proven clear
(by its approval, or by a check of it to the end of the run, `_clear_for_life`) is not checked
again while its plan and the known world are the same objects and no new traffic came into
its cells (`_still_clear`); a re-check would find it safe (the exact minimum over a window
is that of any window containing it, up to round-off at the threshold, which
`CHECK_EPS_M` is for).

The intermediate-goal rule (the paper leaves it open: "chosen based on the orientation, speed
and size of the obstacle"; picture: docs/intermediate-goals.svg). From the first conflict, at
time t_c, with the UAV at p moving along d (unit velocity) and the obstacle's centre c moving
at v:

1. Escape plane: the plane through c perpendicular to d. Its first axis e1 is
   - speed: if the obstacle crosses the path (|v_perp| >= `MIN_CROSSING_SPEED_MPS`,
     v_perp = v - (v.d) d), e1 = -v_perp/|v_perp|: pass *behind* it, where it has already been;
   - else, if the UAV passes off-centre, e1 = the direction from c to p in the plane: keep to
     the side the UAV is already on (the smallest deviation);
   - else (head-on through a static obstacle), orientation: e1 = the plane direction along
     which the obstacle is thinnest (smallest support), e.g. around a wall's short edge.
2. Directions e = cos(a) e1 + sin(a) e2 (e2 = d x e1), a = 0, +-45, +-90, +-135, 180 degrees,
   in that order of preference, and two "yield" directions along -d (stop short, let it pass).
3. Size and orientation: g = c + r e with r = h(e) + s + m, h(e) the obstacle's extent along e
   (R for a sphere; sum_i h_i |e . a_i| for a box of half sizes h_i and yawed axes a_i),
   s = safety_radius_m, m = margin_m + |v| dt (speed: what the obstacle covers in one step);
   then the same directions at 2 r. Goals are kept inside the bounds (less s + margin_m).
   A world bound in conflict gives goals pushed inwards; another UAV is a sphere of radius s.
4. Ranking: every candidate route (current state -> the intermediate goals so far with g
   inserted in the leg of the conflict -> goal) is predicted with `ResponseModel` (the
   linear-quadratic model of the planner) and checked exactly; a route still in conflict
   later than before gets a further goal from its new conflict (up to
   `max_intermediate_goals`). Routes predicted safe come first (fewest goals, then the rule's
   order), then the others by how late their first conflict is.
5. Bounded attempts: the UAV plans the routes in that order, each checked exactly, at most
   `max_attempts`; the first safe one is approved.

What is refused. A `UavState` (ValueError from `on_state`) or a proposal (rejected by
`review`, the reason naming the field) whose positions lie further than the world's diagonal
outside its bounds, whose speed exceeds the diagonal per step, or whose attitude or rates
exceed `MAX_ATTITUDE`; a proposal that is stale, has another dt_s, does not start at the
reported state, is not `steps` long per leg (`leg_ends` = steps, 2 steps, ...), has more than
`max_intermediate_goals` goals (a hold: none), does not end at rest, did not converge or is
not feasible. A refused hold is never approved, not even as the best unsafe one.

Fallback. When no route is safe: if the flight already approved stays safe for more than
`reaction_s` (or the UAV hovers safely), the verdict is "continue" and it is tried again at the
next tick. Otherwise hold: the UAV plans to a hold point (stop where it is, stop further on,
retreat away from the obstacle or to its last rest point, ranked by the same prediction), each
checked, at most `max_hold_attempts`; the first safe one is approved, and if none is, the one
whose first conflict is latest (then with the largest clearance) is approved with safe=false
(only among the holds that passed the checks above; none: "continue").

Traffic that flows (issue 17). Every check treats another UAV as hovering at the end of its
approved plan for ever, so a UAV resting short of its goal (it has not left its start yet, or
holds) where another UAV's goal is blocks that goal for good: in a swap (two UAVs, a ring, a
crossing whose goals are the starts of the opposite side) every UAV waits for ever. The rule,
by priority (the sorted id order: the first id goes first):

1. When a goal proposal of u is refused and a UAV o rests (at rest, the rest of its plan
   within `DEVIATION_TOLERANCE_M` of its end; not reached, lost, deviating or unconfirmed)
   within two traffic spheres of u's goal, no route of u to its goal can be safe: u is not
   sent round it (no intermediate goals), it falls back at once (continue, or hold).
2. Every UAV o of lower priority resting within two traffic spheres and `margin_m` of u's
   goal is asked, at the next `monitor` (unless its own flight is then in conflict, which
   goes first), to make way: a "hold" verdict to a parking point (`parking_targets`: 2 (s +
   margin_m) from u's goal, across u's approach, above, below or beyond, then twice as far,
   ranked like holds), each proposal checked like any hold, at most `max_hold_attempts`.
   Parking is never approved unsafe: if none is safe, o keeps resting ("continue").
3. Nothing else changes: the parked UAV asks for its goal again at the next tick, as any UAV
   holding does, and u's next proposal is checked against o's parking plan.

A UAV of higher priority is never asked to make way for one of lower, so requests cannot go
round in a circle; every approval is still one of the checks above (a swap that cannot be done
safely, e.g. in a dead end, waits: not ok, never unsafe).

Where the UAVs are. The others' checks put a UAV on the plan it was approved (a sphere of
safety_radius_m along it). Where that may be wrong, the traffic it makes for the others grows
to cover every place it may be, and the GCU acts on the difference:

- A report that moves further from the previous one than its speed and `MAX_ACCEL_MPS2`
  allow is refused as not physical (ValueError from `on_state`, nothing recorded): a forged
  state 40 m on, at the goal, neither moves the UAV nor makes it reach its goal.
- A report further than `DEVIATION_TOLERANCE_M` (rigid body: the tube, at any of its
  samples) from the plan the UAV says it flies (or naming
  a plan the GCU never approved) is a deviation: recorded (it is where the UAV is), an event,
  no goal reached while it lasts, and at the next `monitor` a conflict: the UAV is asked to
  plan again from where it is (an "intermediate_goals" verdict with the goals it has left on
  the way, or with none left a "hold" at its goal, checked like any hold), and
  until a new plan is approved the others' checks see it both on its plan and held where it
  was last seen, so every flight near it is re-checked against that.
- An approval the UAV has not confirmed (`confirm`: its answer to the approving turn; in real
  time that answer can miss the tick) leaves two possible flights, the approved plan and what
  it flew before, and the others see both until it confirms or a report names the plan it
  flies (one naming the former plan: the approval was not taken, the former plan stands).
- A retired UAV (`retire`: its process was lost) is no longer monitored or negotiated with; it
  stays traffic for the others along its approved plan and held at its last report (it may
  have held there: a UAV that loses the GCU holds), and its summary entry says `lost`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from dcuav.common.domain.messages import (
    GOAL_TOLERANCE_M,
    REST_SPEED_MPS,
    Conflict,
    Envelopes,
    Observations,
    PlanProposal,
    UavState,
    Verdict,
)
from dcuav.common.domain.model import ANG, NU, NX, POS, RATE, VEL, get_params, rotor_speeds
from dcuav.common.domain.plant_spec import (
    TRACKING_SHARE_M,
    goal_tolerance_m,
    rest_speed_mps,
    rounding_bound_m,
)
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.broadphase import BroadPhase, View
from dcuav.gcu.response import ResponseModel
from dcuav.gcu.sensing import Tracker, envelopes_message
from dcuav.gcu.world import BOUND_FACES, Motion, Obstacle, PathCheck, World

CHECK_EPS_M = 1e-9  # approvals demand clearance >= safety radius + this (float round-off)
MIN_CROSSING_SPEED_MPS = 0.2  # below this an obstacle counts as not crossing the path
# Plausibility of what a UAV reports or proposes (module doc, "What is refused"): a state
# further than the world's diagonal outside the bounds, faster than the diagonal per step, or
# with an attitude or rate beyond this, is refused before any arithmetic (it would overflow).
MAX_ATTITUDE = 1e3  # rad for the angles, rad/s for the rates
# Consistency of what a UAV reports with what it was approved to fly (module doc, "Where the
# UAVs are"). A UAV replaying its plan reports its states to round-off (~1e-12 m); anything
# further than this from the plan it says it flies means it is not where the others' checks
# put it. With the rigid-body plant the tracking tube replaces it (`deviation_tolerance_m`).
DEVIATION_TOLERANCE_M = 0.1
# Between two reports a vehicle moves at most |v0| dt + a dt^2 / 2 + DEVIATION_TOLERANCE_M,
# with |a| <= this: 3 g, above what the paper's quadrotor can do (its plans accelerate at
# ~1 m/s^2; full thrust of its rotors is about 2 g): a report further off is not physical.
MAX_ACCEL_MPS2 = 3 * 9.81
_ATTITUDE = np.r_[ANG, RATE]  # the columns MAX_ATTITUDE bounds
_FAN_DEG = (0.0, 45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0)
_BEAM = 3  # routes carried to the next depth of the intermediate-goal search
_UNSAFE_TRIES = 2  # routes predicted unsafe that are still tried (the furthest-reaching)


@dataclass(frozen=True)
class SupervisorSettings:
    """What the supervisor needs from a scenario (see `dcuav.common.domain.scenario` for each
    key)."""

    enabled: bool
    safety_radius_m: float
    margin_m: float
    max_attempts: int
    max_hold_attempts: int
    max_intermediate_goals: int
    hold_horizon_s: float
    reaction_s: float
    steps: int
    dt_s: float
    params: str
    duration_s: float
    rigid: bool = False  # the rigid-body plant (module doc, "The plant")
    tube_m: float = 0.0
    goal_tolerance_m: float = GOAL_TOLERANCE_M
    rest_speed_mps: float = REST_SPEED_MPS

    @classmethod
    def from_scenario(cls, sc: Scenario, *, enabled: bool | None = None) -> SupervisorSettings:
        g = sc.gcu
        return cls(
            enabled=g.enabled if enabled is None else bool(enabled),
            safety_radius_m=sc.safety_radius_m,
            margin_m=g.margin_m,
            max_attempts=g.max_attempts,
            max_hold_attempts=g.max_hold_attempts,
            max_intermediate_goals=g.max_intermediate_goals,
            hold_horizon_s=g.hold_horizon_s,
            reaction_s=g.reaction_s,
            steps=sc.steps,
            dt_s=sc.dt_s,
            params=sc.params,
            duration_s=sc.duration_s,
            rigid=sc.plant.model == "rigid_body",
            tube_m=sc.plant.tube_m,
            goal_tolerance_m=goal_tolerance_m(sc.plant),
            rest_speed_mps=rest_speed_mps(sc.plant),
        )

    @property
    def required_m(self) -> float:
        """What every check demands: the safety radius, the tube (0 kinematic), round-off."""
        return self.safety_radius_m + self.tube_m + CHECK_EPS_M

    @property
    def traffic_radius_m(self) -> float:
        """Another UAV's sphere in the checks: the safety radius and its tube."""
        return self.safety_radius_m + self.tube_m

    @property
    def touch_m(self) -> float:
        """Closer than this, two UAVs' hovers conflict: two traffic spheres (and round-off)."""
        return 2.0 * self.traffic_radius_m + CHECK_EPS_M

    @property
    def make_way_m(self) -> float:
        """A UAV resting this near a higher-priority UAV's goal is asked to make way."""
        return self.touch_m + self.margin_m

    @property
    def deviation_tolerance_m(self) -> float:
        """How far a report may be from its plan: the tube with the rigid body."""
        return self.tube_m if self.rigid else DEVIATION_TOLERANCE_M


# ---------------------------------------------------------------------------------------------
# The rule (pure functions, tested on their own).
@dataclass(frozen=True)
class Candidate:
    """A candidate intermediate goal: where, why (`label`) and its place in the rule's order."""

    point_m: np.ndarray
    label: str
    rank: int


def _unit(v: np.ndarray) -> tuple[np.ndarray, float]:
    n = float(np.linalg.norm(v))
    return (v / n if n > 1e-12 else np.zeros(3)), n


def _perpendicular(d: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit d (world up projected, else x)."""
    for ref in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
        e, n = _unit(ref - (ref @ d) * d)
        if n > 1e-6:
            return e
    return np.array([0.0, 1.0, 0.0])


def candidate_goals(
    conflict: Conflict,
    obstacle: Obstacle | None,
    *,
    safety_radius_m: float,
    margin_m: float,
    dt_s: float,
    bounds_min_m: np.ndarray,
    bounds_max_m: np.ndarray,
    fallback_direction: np.ndarray | None = None,
) -> list[Candidate]:
    """Intermediate goals for one conflict, in the rule's order of preference (module doc).

    obstacle: the obstacle in conflict (None for a world bound).
    """
    p = np.asarray(conflict.uav_position_m, float)
    c = np.asarray(conflict.obstacle_position_m, float)
    v = np.asarray(conflict.obstacle_velocity_mps, float)
    s, lo, hi = safety_radius_m, np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    inset = s + margin_m
    out: list[Candidate] = []

    def add(point: np.ndarray, label: str) -> None:
        point = np.clip(point, lo + inset, hi - inset)
        out.append(Candidate(point, label, len(out)))

    if obstacle is None:  # a world bound: push the conflict point inwards
        face = BOUND_FACES.index(conflict.obstacle_id)
        axis, sign = face % 3, (1.0 if face < 3 else -1.0)
        for k in (1.0, 2.0):
            g = p.copy()
            wall = (lo if face < 3 else hi)[axis]
            g[axis] = wall + sign * k * inset
            add(g, f"inside {conflict.obstacle_id}")
        return out

    d, dn = _unit(np.asarray(conflict.uav_velocity_mps, float))
    if dn < 1e-6:
        d, dn = (
            _unit(np.asarray(fallback_direction, float))
            if fallback_direction is not None
            else (d, 0)
        )
    if dn < 1e-6:
        d, dn = _unit(p - c)
    if dn < 1e-6:
        d = np.array([1.0, 0.0, 0.0])
    v_perp = v - (v @ d) * d
    rel = p - c
    rel_perp = rel - (rel @ d) * d
    e1, vn = _unit(-v_perp)
    why = "behind"
    if vn < MIN_CROSSING_SPEED_MPS:
        e1, rn = _unit(rel_perp)
        why = "own side"
        if rn < 1e-6:
            base = _perpendicular(d)
            base2 = np.cross(d, base)
            angles = np.deg2rad(np.arange(0.0, 180.0, 22.5))
            dirs = np.cos(angles)[:, None] * base + np.sin(angles)[:, None] * base2
            e1 = dirs[int(np.argmin(obstacle.support_m(dirs)))]
            why = "narrow side"
    e2 = np.cross(d, e1)
    m = margin_m + float(np.linalg.norm(v)) * dt_s
    fan = np.deg2rad(np.array(_FAN_DEG))
    dirs = np.cos(fan)[:, None] * e1 + np.sin(fan)[:, None] * e2
    reach = obstacle.support_m(dirs) + s
    for scale in (1.0, 2.0):
        for j, (e, r) in enumerate(zip(dirs, reach, strict=True)):
            add(c + (scale * r + m) * e, f"{why} {_FAN_DEG[j]:+.0f} deg x{scale:.0f}")
        r_back = float(obstacle.support_m(-d)) + s
        add(c - (scale * r_back + m) * d, f"yield x{scale:.0f}")
    return out


def hold_targets(
    state: np.ndarray,
    conflict: Conflict | None,
    obstacle: Obstacle | None,
    last_rest_m: np.ndarray,
    *,
    safety_radius_m: float,
    margin_m: float,
    steps: int,
    dt_s: float,
    bounds_min_m: np.ndarray,
    bounds_max_m: np.ndarray,
) -> list[Candidate]:
    """Hold points for a UAV in `state`: stop here, stop further on, retreat (away from the
    obstacle in conflict, up, down) or back to its last rest point."""
    p, v = np.asarray(state[0:3], float), np.asarray(state[3:6], float)
    inset = safety_radius_m + margin_m
    lo, hi = np.asarray(bounds_min_m, float) + inset, np.asarray(bounds_max_m, float) - inset
    horizon = steps * dt_s
    out: list[Candidate] = []

    def add(point, label):
        out.append(Candidate(np.clip(point, lo, hi), label, len(out)))

    add(p, "hold here")
    if np.linalg.norm(v) > REST_SPEED_MPS:
        add(p + 0.3 * horizon * v, "stop ahead")
    if conflict is not None:
        c = np.asarray(conflict.obstacle_position_m, float)
        away, n = _unit(p - c)
        if n < 1e-6:
            away = _perpendicular(_unit(v)[0] if np.linalg.norm(v) > 0 else np.array([1.0, 0, 0]))
        reach = (float(obstacle.support_m(away)) if obstacle is not None else 0.0) + inset
        vo = float(np.linalg.norm(conflict.obstacle_velocity_mps))
        for k in (1.0, 2.0):
            add(p + away * (k * reach + vo * dt_s), f"retreat x{k:.0f}")
    add(np.asarray(last_rest_m, float), "back to last rest point")
    up = np.array([0.0, 0.0, 1.0])
    add(p + up * 2 * inset, "up")
    add(p - up * 2 * inset, "down")
    return out


def parking_targets(
    rest_m: np.ndarray,
    goal_m: np.ndarray,
    approach_from_m: np.ndarray,
    *,
    safety_radius_m: float,
    margin_m: float,
    bounds_min_m: np.ndarray,
    bounds_max_m: np.ndarray,
    label: str = "make way",
) -> list[Candidate]:
    """Where a UAV resting at `rest_m`, near another UAV's goal `goal_m` (approached from
    `approach_from_m`), parks to make way: points 2 (safety_radius_m + margin_m) from that
    goal (its hover then clears the other's by `2 margin_m`), across the approach (left,
    right, up, down) or beyond the goal, then twice as far; each side nearest the resting
    UAV first. Kept inside the bounds (less safety_radius_m + margin_m)."""
    rest, goal = np.asarray(rest_m, float), np.asarray(goal_m, float)
    inset = safety_radius_m + margin_m
    lo, hi = np.asarray(bounds_min_m, float) + inset, np.asarray(bounds_max_m, float) - inset
    d, n = _unit(goal - np.asarray(approach_from_m, float))
    if n < 1e-6:
        d = np.array([1.0, 0.0, 0.0])
    side, n = _unit(np.cross(np.array([0.0, 0.0, 1.0]), d))
    if n < 1e-6:  # a vertical approach: any horizontal direction is across it
        side = np.array([1.0, 0.0, 0.0])
    up = np.cross(d, side)
    dirs = [(side, "left"), (-side, "right"), (up, "up"), (-up, "down"), (d, "beyond")]
    # The side the resting UAV is already on first (the shortest move), then the rule's order.
    dirs.sort(key=lambda e: -float((rest - goal) @ e[0]))
    out: list[Candidate] = []
    for k in (1.0, 2.0):
        for e, name in dirs:
            point = np.clip(goal + 2.0 * k * inset * e, lo, hi)
            out.append(Candidate(point, f"{label}: park {name} x{k:.0f}", len(out)))
    return out


# ---------------------------------------------------------------------------------------------
@dataclass
class _Route:
    """A candidate route: intermediate goals (K, 3), its rule ranks, predicted outcome."""

    goals: np.ndarray
    ranks: tuple[int, ...]
    labels: tuple[str, ...]
    first_conflict_s: float = math.inf
    min_clearance_m: float = math.inf
    tier: int = 2  # 0: predicted safe with margin, 1: without margin, 2: predicted unsafe


@dataclass
class _Negotiation:
    """One UAV's negotiation at one tick."""

    t_s: float
    mode: str  # "goal" | "hold"
    base_goals: np.ndarray  # the intermediate goals of the route the conflict was found on
    base_conflict_s: float
    queue: list = field(default_factory=list)  # _Route (goal mode) or Candidate (hold mode)
    tried: set = field(default_factory=set)
    attempts: int = 0
    hold_attempts: int = 0
    holds: list = field(default_factory=list)  # (first_conflict_s, min_clearance_m, plan_id)
    from_monitor: bool = False
    make_way: str = ""  # parking for this UAV (module doc, "Traffic that flows"); "" otherwise


@dataclass
class _Uav:
    uav_id: str
    start_m: np.ndarray
    goal_m: np.ndarray
    state: np.ndarray
    t_s: float = 0.0
    flown: list = field(default_factory=list)  # [t_s, x, y, z]
    states: list = field(default_factory=list)  # the full state (12,) at each sample of flown
    flown_plans: list = field(default_factory=list)  # the plan id each sample reports flying
    errors: list = field(default_factory=list)  # rigid body: the tracking error of each sample
    winds: list = field(default_factory=list)  # rigid body: the wind (3,) at each track sample
    plans: dict = field(default_factory=dict)  # every approved PlanProposal by plan_id, in order
    approved: PlanProposal | None = None
    approved_safe: bool = True
    reached: bool = False
    replans: int = 0
    interventions: int = 0
    intermediate_goals: list = field(default_factory=list)
    negotiation: _Negotiation | None = None
    last_rest_m: np.ndarray | None = None
    retired: bool = False  # lost: not monitored any more, still traffic for the others
    lost: str = ""  # why it was retired (the GCU node's words: "its liveliness token ...")
    deviation: str = ""  # why its last report is not on its plan ("" while it is)
    # An approval not confirmed yet: what it flew before (a plan, or None: no plan) is as
    # possible as the approved plan.
    unconfirmed: bool = False
    former: PlanProposal | None = None
    # The broad phase's record of a proof (`Supervisor._still_clear`): (plan, world, change
    # sequence number, cells, clear until t_s), or None.
    cleared: tuple | None = None

    @property
    def plan_id(self) -> int:
        """The id of the plan approved last (-1: none yet)."""
        return self.approved.plan_id if self.approved is not None else -1


@dataclass(frozen=True)
class FlownTrack:
    """What one UAV flew, sample by sample: the samples of the summary's `flown` (one per
    tick it reported; a UAV lost before its first report: its start at t = 0).

    times_s: (S,); states: (S, 12) as the UAV reported them (layout of
    `dcuav.common.domain.model`); controls: (S, 4) the controls flown from each sample on: the
    step of the plan the UAV reports flying at its next sample (at its last sample, of the
    plan the GCU approved last), and hover thrust [m g, 0, 0, 0] where no step of a plan
    applies (no plan yet, or past its end: the UAV hovers, or coasts on hover thrust); with
    the rigid body (10 Hz samples), the plan's step the sample lies in: the feed-forward, not
    the tracking controller's command;
    rotor_speeds_radps: (S, 4) signed, NaN where the rotors cannot produce the control;
    plan_ids: (S,) the plan flown from each sample (-1: none).
    """

    times_s: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    rotor_speeds_radps: np.ndarray
    plan_ids: np.ndarray


class Supervisor:
    """The GCU's logic for one scenario. Deterministic: the same calls give the same answers.

    UAVs are handled in sorted id order; `monitor` and `done`/`summary` follow that order too.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        enabled: bool | None = None,
        envelopes: bool = True,
        broad_phase: bool = True,
        make_way: bool = True,
    ):
        """broad_phase: check against the obstacles and traffic a `BroadPhase` keeps (the
        same verdicts, `dcuav.gcu.broadphase`); False: against the whole world built for each
        check (`_world_for`, the reference the tests compare it with). make_way: the rule of
        "Traffic that flows" (module doc); False: without it (the baseline of `dcuav bench
        traffic`)."""
        self.settings = SupervisorSettings.from_scenario(scenario, enabled=enabled)
        self.tracker: Tracker | None = None
        self.envelopes_on = envelopes
        if scenario.sensing is None:  # the oracle: the true motion of every obstacle
            self.scenario = scenario
            self.world = World.from_scenario(scenario)
        else:  # sensed: the obstacles' declared bounds, never their motion (module doc)
            spec = scenario.sensing
            self.tracker = Tracker(spec, {o.id: spec.bound_for(o) for o in scenario.obstacles})
            self.scenario = dataclasses.replace(scenario, obstacles=())
            self.world = World((), scenario.bounds_min_m, scenario.bounds_max_m)
            self._monitor_world = self.world
        lo, hi = self.world.bounds_min_m, self.world.bounds_max_m
        diagonal = float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))
        self._plausible_lo = np.asarray(lo, float) - diagonal
        self._plausible_hi = np.asarray(hi, float) + diagonal
        self._max_speed_mps = diagonal / scenario.dt_s
        self.response = ResponseModel(scenario.steps, scenario.dt_s, scenario.params)
        self.t_s = 0.0
        self.events: list[dict] = []
        self._uavs: dict[str, _Uav] = {}
        self._broad = BroadPhase(lo, hi) if broad_phase else None
        self._traffic_keys: dict[str, tuple] = {}  # what each UAV's entries were built from
        self._dirty: set[str] = set()  # UAVs whose traffic may have changed since
        self._known_cache: tuple | None = None
        self._make_way: dict[str, str] = {}  # UAV asked to make way -> for whom (by priority)
        self.make_way_on = make_way
        for spec in sorted(scenario.uavs, key=lambda u: u.id):
            start = np.zeros(12)
            start[0:3] = spec.start_m
            self._uavs[spec.id] = _Uav(
                spec.id,
                np.array(spec.start_m, float),
                np.array(spec.goal_m, float),
                start,
                last_rest_m=np.array(spec.start_m, float),
            )
            self._dirty.add(spec.id)
        self._rank = {uid: i for i, uid in enumerate(self._uavs)}  # the order of their columns
        self._uav_list = list(self._uavs.values())  # in that order (rows of `uav_positions`)

    # -- inputs ------------------------------------------------------------------------------
    def on_state(self, msg: UavState) -> None:
        """Record a UAV's state at a tick; ValueError for an unknown UAV or an implausible
        state (module doc, "What is refused"), and nothing is recorded."""
        u = self._uav(msg.uav_id)
        problem = self._implausible(np.asarray(msg.state, float)[None], "UavState.state")
        track = np.zeros((0, 1 + NX)) if msg.track is None else np.asarray(msg.track, float)
        if problem is None and len(track):
            problem = self._implausible(track[:, 1:], "UavState.track")
        if problem is None:
            problem = self._unphysical(u, msg)
        if problem is not None:
            raise ValueError(f"{msg.uav_id}: {problem}")
        self._dirty.add(u.uav_id)  # its traffic may change (module doc, "Where the UAVs are")
        self._follow_plan(u, msg, track)
        u.state = np.array(msg.state, dtype=float)
        u.t_s = float(msg.sim_time_s)
        self.t_s = max(self.t_s, u.t_s)
        if not u.flown or msg.sim_time_s > u.flown[-1][0]:
            for i, row in enumerate(track):  # the rigid body's samples since its previous report
                if not u.flown or row[0] > u.flown[-1][0]:
                    self._record(u, float(row[0]), row[1:], int(msg.plan_id))
                    if msg.wind_mps is not None:
                        u.winds.append(msg.wind_mps[i])
            self._record(u, float(msg.sim_time_s), u.state, int(msg.plan_id))
        at_rest = _norm(u.state[3:6]) <= self.settings.rest_speed_mps
        if at_rest:
            u.last_rest_m = u.state[0:3].copy()
        if (
            at_rest
            and _norm(u.state[0:3] - u.goal_m) <= self.settings.goal_tolerance_m
            and not u.reached
            and not u.deviation
        ):
            u.reached = True
            self._event(u, "reached", f"reached its goal at t = {u.t_s:g} s")

    def _record(self, u: _Uav, t_s: float, state: np.ndarray, plan_id: int) -> None:
        """One sample of the flown path (and, rigid body, its tracking error)."""
        u.flown.append([t_s, *map(float, state[0:3])])
        u.states.append(np.array(state, dtype=float))
        u.flown_plans.append(plan_id)
        plan = u.plans.get(plan_id)
        if self.settings.rigid and plan is not None:
            u.errors.append(float(np.linalg.norm(state[0:3] - _segment_point(plan, t_s))))

    def on_observations(self, msg: Observations) -> None:
        """Take in what the sensors saw (with [sensing]): the obstacles of the supervisor's
        world are now the tracked ones on their predictions, grown by their envelopes
        (`dcuav.gcu.sensing`). TypeError for anything but `Observations`; ValueError without
        [sensing]."""
        if not isinstance(msg, Observations):
            raise TypeError(f"on_observations takes Observations, got {type(msg).__name__}")
        if self.tracker is None:
            raise ValueError("observations for a supervisor without [sensing] (the oracle)")
        self.tracker.add(msg)
        t = max(self.t_s, float(msg.sim_time_s))
        lo, hi = self.world.bounds_min_m, self.world.bounds_max_m
        h = self.tracker.spec.horizon_s
        # Approvals look one step further than monitoring (module doc of gcu/sensing.py).
        ahead = self.tracker.obstacles(
            t, envelopes=self.envelopes_on, horizon_s=h + self.settings.dt_s
        )
        self.world = World(ahead, lo, hi)
        self._monitor_world = World(tuple(_with_horizon(o, h) for o in ahead), lo, hi)

    def envelopes(self, t_s: float) -> Envelopes | None:
        """What the supervisor believes of the obstacles at t_s (None without [sensing])."""
        return None if self.tracker is None else envelopes_message(self.world, t_s)

    def _unphysical(self, u: _Uav, msg: UavState) -> str | None:
        """Why `msg` cannot follow the UAV's previous report (or its start), or None."""
        if u.flown:
            t0, p0, v0 = u.flown[-1][0], np.asarray(u.flown[-1][1:4]), u.state[VEL]
        else:
            t0, p0, v0 = 0.0, u.start_m, np.zeros(3)
        dt = float(msg.sim_time_s) - t0
        if dt <= 0:
            return None  # a report of a time already seen: the recorded one stays
        moved = _norm(np.asarray(msg.state[0:3], float) - p0)
        reach = _norm(v0) * dt + 0.5 * MAX_ACCEL_MPS2 * dt**2
        if moved > reach + DEVIATION_TOLERANCE_M:
            return (
                f"moved {moved:.3g} m in {dt:g} s from its previous report: more than its speed "
                f"and {MAX_ACCEL_MPS2:g} m/s^2 allow ({reach:.3g} m)"
            )
        return None

    def _follow_plan(self, u: _Uav, msg: UavState, track: np.ndarray) -> None:
        """Compare a report with the plan it names (module doc, "Where the UAVs are")."""
        pid = int(msg.plan_id)
        # Only a report after the approval's time tells what was flown from then on.
        if u.unconfirmed and u.approved is not None and msg.sim_time_s > u.approved.sim_time_s:
            if pid == u.approved.plan_id:
                u.unconfirmed, u.former = False, None
            elif pid == (u.former.plan_id if u.former is not None else -1):
                self._event(
                    u,
                    "not_taken",
                    f"flies plan {pid}: the approval of plan {u.approved.plan_id} was not taken",
                )
                u.approved, u.unconfirmed, u.former = u.former, False, None
        plan = u.plans.get(pid)
        why = ""
        if pid >= 0 and plan is None:
            why = f"flies plan {pid}, which the GCU never approved"
        elif plan is not None and self.settings.rigid:  # every sample, on the segments
            times = np.append(track[:, 0], float(msg.sim_time_s))
            pos = np.vstack([track[:, 1:4], np.asarray(msg.state[0:3], float)[None]])
            offs = np.linalg.norm(pos - _segment_point(plan, times), axis=1)
            j = int(np.argmax(offs))
            if times[0] < plan.sim_time_s - 1e-9 or offs[j] > self.settings.deviation_tolerance_m:
                why = (
                    f"{offs[j]:.3g} m off plan {pid} at t = {times[j]:g} s (tube "
                    f"{self.settings.tube_m:g} m)"
                )
        elif plan is not None:
            i = int(round((float(msg.sim_time_s) - plan.sim_time_s) / plan.dt_s))
            expected = plan.positions_m[min(max(i, 0), plan.steps)]
            off = _norm(np.asarray(msg.state[0:3], float) - expected)
            if i < 0 or off > self.settings.deviation_tolerance_m:
                why = f"{off:.3g} m off plan {pid} at t = {float(msg.sim_time_s):g} s"
        if why and not u.deviation:
            self._event(u, "deviation", why)
        u.deviation = why

    def uav_positions(self) -> np.ndarray:
        """Every UAV's position (U, 3) as last reported (its start before), in id order."""
        return np.array([u.state[0:3] for u in self._uavs.values()], dtype=float).reshape(-1, 3)

    def flown_times(self, uav_id: str) -> list[float]:
        """The times of the UAV's recorded reports, in order."""
        return [row[0] for row in self._uav(uav_id).flown]

    def last_report_s(self, uav_id: str) -> float | None:
        """The time of the UAV's latest recorded report (None before any), without a copy."""
        flown = self._uav(uav_id).flown
        return flown[-1][0] if flown else None

    def confirm(self, uav_id: str, plan_id: int) -> None:
        """The UAV answered the turn that approved `plan_id`: it flies it."""
        u = self._uav(uav_id)
        if u.approved is not None and u.approved.plan_id == plan_id:
            u.unconfirmed, u.former = False, None
            self._dirty.add(uav_id)

    def retire(self, uav_id: str, why: str = "") -> None:
        """The UAV's process is lost (`why`): stop monitoring and negotiating with it. Its last
        state and approved plan stay, as traffic for the others; its summary entry stays too,
        with ``lost``: `why` (or "lost")."""
        u = self._uav(uav_id)
        if not u.retired:
            self._dirty.add(uav_id)
            u.retired = True
            u.lost = why or "lost"
            u.negotiation = None
            self._event(u, "retired", "lost: no longer monitored (still traffic for the others)")

    @property
    def retired(self) -> list[str]:
        """The ids of the retired UAVs, sorted."""
        return [u.uav_id for u in self._uavs.values() if u.retired]

    def done(self, t_s: float) -> bool:
        """The run is over: every UAV still in the run (not retired) reached its goal, or the
        duration is spent. A lost UAV cannot reach its goal any more: waiting for it would
        only fly the others' hover until `duration_s`."""
        flying = [u for u in self._uavs.values() if not u.retired]
        return all(u.reached for u in flying) or t_s >= self.settings.duration_s - 1e-9

    # -- monitoring --------------------------------------------------------------------------
    def monitor(self, t_s: float) -> list[Verdict]:
        """Re-check the rest of every approved flight; a verdict for each UAV in conflict, and
        for each UAV asked to make way (module doc, "Traffic that flows") that is not."""
        self.t_s = max(self.t_s, float(t_s))
        out: list[Verdict] = []
        if not self.settings.enabled:
            return out
        for u in self._uavs.values():
            if u.retired:
                self._make_way.pop(u.uav_id, None)
                continue
            verdict = self._monitor_one(u, t_s)
            if u.uav_id in self._make_way:
                if verdict is None:
                    verdict = self._make_way_verdict(u, t_s)
                else:  # its own conflict first; asked again if it still rests in the way
                    del self._make_way[u.uav_id]
            if verdict is not None:
                out.append(verdict)
        return out

    def _monitor_one(self, u: _Uav, t_s: float) -> Verdict | None:
        if u.deviation and u.negotiation is None:
            return self._replan_from_here(u, t_s)
        if u.approved is None:
            return None
        times, pos, offset = self._remaining(u)
        if self._still_clear(u, times[-1]):
            return None  # proven clear before, nothing new near it since
        # Only safe and the conflict are used here (a verdict only for a conflict).
        checker = self._checker(u.uav_id, monitor=True, exact_min=False)
        if (
            isinstance(checker, View)
            and self.tracker is None
            and self._clear_for_life(u, checker, times, pos)
        ):
            return None
        check = checker.check(times, pos, self.settings.required_m)
        if check.safe:
            return None
        u.interventions += 1
        conflict = check.conflict
        self._event(u, "conflict", f"monitoring: {self._describe(conflict)}")
        k_abs = conflict.step + offset
        if self.tracker is None:
            goals, insert_at = self._remaining_goals(u, k_abs)
        else:  # sensed: the goals left were chosen for predictions since replaced, so
            goals, insert_at = np.zeros((0, 3)), 0  # search from the direct route
        neg = _Negotiation(t_s, "goal", goals, conflict.sim_time_s, from_monitor=True)
        u.negotiation = neg
        neg.queue = self._search_routes(u, goals, insert_at, conflict)
        if neg.queue:
            return self._next_goal_verdict(u, neg, u.approved.plan_id, conflict, check)
        return self._fallback(u, neg, u.approved.plan_id, conflict, check)

    def _clear_for_life(self, u: _Uav, view: View, times, pos) -> bool:
        """Check u's flight from now to the end of the run (its plan, then hovering at its end
        until every window monitoring can check has passed: duration_s + hold_horizon_s +
        dt_s); remember how long it is clear, and say whether that covers the window
        times[0] .. times[-1] checked now."""
        st = self.settings
        window_end = float(times[-1])
        end = max(window_end, st.duration_s + st.hold_horizon_s + st.dt_s)
        if end > window_end:
            times, pos = np.append(times, end), np.vstack([pos, pos[-1:]])
        view.cells = None
        until = view.clear_until(times, pos, st.required_m)
        u.cleared = (u.approved, view.world, view.seq, view.cells, until)
        return until >= window_end

    def _replan_from_here(self, u: _Uav, t_s: float) -> Verdict:
        """A deviating UAV: plan again from the reported state, through the goals it has left."""
        u.interventions += 1
        u.replans += 1
        plan_id = u.plan_id
        if u.approved is not None:  # (where a new goal would go is not needed here)
            goals, _ = self._remaining_goals(u, 0)
        else:
            goals = np.zeros((0, 3))
        reason = f"deviation: {u.deviation}; plan again from the reported state"
        if len(goals):
            u.negotiation = _Negotiation(t_s, "goal", goals, t_s, from_monitor=True)
            self._event(u, "intermediate_goals", f"plan again from where it is ({u.deviation})")
            return Verdict(uav_id=u.uav_id, plan_id=plan_id, sim_time_s=u.t_s,
                           decision="intermediate_goals", intermediate_goals_m=goals,
                           safe=False, reason=reason)  # fmt: skip
        # No goal left on the way: a plan to rest at the goal (a hold there, checked as any).
        u.negotiation = _Negotiation(t_s, "hold", goals, t_s, from_monitor=True)
        self._event(u, "hold", f"plan again from where it is to its goal ({u.deviation})")
        return Verdict(uav_id=u.uav_id, plan_id=plan_id, sim_time_s=u.t_s, decision="hold",
                       hold_target_m=u.goal_m.copy(), safe=False, reason=reason)  # fmt: skip

    # -- review ------------------------------------------------------------------------------
    def review(self, proposal: PlanProposal) -> Verdict:
        """Approve a proposal, or answer with the next intermediate goals / hold / continue."""
        u = self._uav(proposal.uav_id)
        neg = u.negotiation
        if neg is None or neg.t_s != u.t_s:
            neg = u.negotiation = _Negotiation(u.t_s, "goal", np.zeros((0, 3)), math.inf)
        if not self.settings.enabled:
            return self._approve(u, proposal, None, safe=True, reason="GCU disabled: unchecked")
        problem = self._invalid(u, proposal)
        check = None
        if problem is None:
            times, pos = self._path_with_tail(proposal.times_s, proposal.positions_m)
            checker = self._checker(u.uav_id)
            check = checker.check(times, pos, self.settings.required_m)
            if check.safe:
                verdict = self._approve(u, proposal, check, safe=True, reason="safe")
                if isinstance(checker, View) and self.tracker is None:  # monitoring's world
                    u.cleared = (proposal, checker.world, checker.seq, checker.cells, times[-1])
                return verdict
            problem = self._describe(check.conflict)
        if proposal.purpose == "hold":
            neg.hold_attempts += 1
            if check is not None:  # flyable, only unsafe: a candidate for the best hold
                first, clear = check.conflict.sim_time_s, check.min_clearance_m
                neg.holds.append((first, clear, proposal.plan_id, proposal))
        else:
            neg.attempts += 1
            if neg.attempts == 1 and not neg.from_monitor:
                u.interventions += 1  # a new conflict (monitoring counts its own)
            if self.make_way_on and self._goal_blocked(u):  # no safe route: wait (module doc)
                neg.queue = []
            else:
                self._learn(u, neg, proposal, check)
        self._event(u, "rejected", f"plan {proposal.plan_id} ({proposal.purpose}): {problem}")
        conflict = check.conflict if check is not None else None
        # Routes predicted unsafe are only worth a plan when the UAV cannot just go on.
        if (
            neg.mode == "goal"
            and neg.attempts < self.settings.max_attempts
            and neg.queue
            and (neg.queue[0].tier < 2 or not self._can_continue(u))
        ):
            return self._next_goal_verdict(u, neg, proposal.plan_id, conflict, check)
        return self._fallback(u, neg, proposal.plan_id, conflict, check)

    def refuse(self, uav_id: str, reason: str) -> Verdict:
        """The answer to a proposal that could not be reviewed (`review` raised): end the
        negotiation and keep the current plan ("continue", not safe)."""
        return self._continue(self._uav(uav_id), reason, kind="rejected", reason=reason[:1000])

    def _can_continue(self, u: _Uav) -> bool:
        if u.approved is None:
            return False
        times, pos, _ = self._remaining(u)
        cur = self._checker(u.uav_id, monitor=True).check(times, pos, self.settings.required_m)
        return cur.safe or cur.conflict.sim_time_s > u.t_s + self.settings.reaction_s

    # -- summary -----------------------------------------------------------------------------
    def summary(self, truth: World | None = None) -> dict:
        """The run summary of issue 3's contract, from the states the UAVs reported, measured
        against `truth` (the true obstacles: the world simulation's; without [sensing] the
        supervisor's own world is the truth, and truth may be left out).

        Per UAV: `reached` (at rest within `GOAL_TOLERANCE_M` of its goal at some tick),
        `final_error_m` (last reported position to goal), `min_clearance_m` (exact, over the
        flown straight segments, to every obstacle of the scenario whether the GCU knew it or
        not, to the world bounds and to the other UAVs' flown paths as spheres of
        safety_radius_m), `collisions` (episodes of consecutive flown segments closer than
        safety_radius_m to one obstacle, bound or UAV), `replans` (plans the GCU asked for:
        intermediate-goal and hold verdicts), `intermediate_goals_m` (of the approved plans,
        in order, each once), `flown` ([t_s, x, y, z] at every tick; with the rigid body at
        every reported sample, 10 Hz), `max_tracking_error_m` and `median_tracking_error_m`
        (rigid body: over the flown samples that name a plan, the distance to its segment
        point at the same time; 0 for the kinematic replay). `ok`: every UAV reached its goal
        and kept min_clearance_m >= safety_radius_m.
        """
        s = self.settings.safety_radius_m
        samples = {  # a UAV lost before its first report: at its start at t = 0
            u.uav_id: u.flown or [[0.0, *map(float, u.start_m)]] for u in self._uavs.values()
        }
        paths = {}
        for u in self._uavs.values():
            flown = np.asarray(samples[u.uav_id], dtype=float).reshape(-1, 4)
            if len(flown) == 1:  # one sample: the point over one step
                flown = np.vstack([flown, flown + [self.settings.dt_s, 0, 0, 0]])
            paths[u.uav_id] = flown
        flown_as = {oid: Obstacle.sphere(f"uav:{oid}", s, Motion.path(f[:, 0], f[:, 1:4]))
                    for oid, f in paths.items()}  # fmt: skip
        broad = None
        if self._broad is not None:  # the same checks, on what can come near (broadphase.py)
            broad = BroadPhase(self.world.bounds_min_m, self.world.bounds_max_m)
            broad.set_world(self._truth(truth))
            for rank, (oid, o) in enumerate(flown_as.items()):
                broad.set_entries(oid, rank, (o,))
        uavs = {}
        for u in self._uavs.values():
            flown = paths[u.uav_id]
            if broad is not None:
                world = broad.view(u.uav_id)
            else:
                others = [o for oid, o in flown_as.items() if oid != u.uav_id]
                world = self._truth(truth).with_obstacles(others)
            check = world.check(flown[:, 0], flown[:, 1:4], s)
            below = check.step_clearance_m < s  # (S, M)
            episodes = int(np.sum(below[0]) + np.sum(below[1:] & ~below[:-1]))
            final = np.asarray(samples[u.uav_id][-1][1:4])
            uavs[u.uav_id] = {
                "reached": bool(u.reached),
                "final_error_m": float(np.linalg.norm(final - u.goal_m)),
                "collisions": episodes,
                "min_clearance_m": float(check.min_clearance_m),
                "replans": int(u.replans),
                "intermediate_goals_m": [list(map(float, g)) for g in u.intermediate_goals],
                "flown": [list(map(float, row)) for row in samples[u.uav_id]],
                "max_tracking_error_m": float(max(u.errors, default=0.0)),
                "median_tracking_error_m": float(np.median(u.errors)) if u.errors else 0.0,
            }
            if u.retired:  # only then: the summary of a run without losses is unchanged
                uavs[u.uav_id]["lost"] = u.lost
        ok = all(v["reached"] and v["min_clearance_m"] >= s for v in uavs.values())
        return {
            "scenario": self.scenario.name,
            "ok": bool(ok),
            "sim_time_s": float(self.t_s),
            "uavs": uavs,
        }

    def _truth(self, truth: World | None) -> World:
        if truth is not None:
            return truth
        if self.tracker is not None:
            raise ValueError("a sensed supervisor does not know the truth: pass truth=")
        return self.world

    def flown_tracks(self) -> dict[str, FlownTrack]:
        """What every UAV flew, at the samples of the summary's `flown` (`FlownTrack`)."""
        p = get_params(self.settings.params)
        hover = np.array([p.hover_thrust_N, 0.0, 0.0, 0.0])
        out = {}
        for u in self._uavs.values():
            if u.states:
                times = np.array([row[0] for row in u.flown])
                states = np.array(u.states)
                reported = u.flown_plans
            else:  # lost before its first report: at its start at t = 0 (as in the summary)
                times, states, reported = np.zeros(1), np.zeros((1, NX)), [-1]
                states[0, POS] = u.start_m
            # The plan flown from sample j is the one the UAV reports at sample j + 1; from
            # the last, the one the GCU approved last.
            last = u.plan_id
            flying = [*reported[1:], last]
            controls = np.empty((len(times), NU))
            for j, (t, pid) in enumerate(zip(times, flying, strict=True)):
                plan = u.plans.get(pid)
                # The plan's step at t (a 10 Hz sample of the rigid body: the step it lies in).
                i = -1 if plan is None else math.floor((t - plan.sim_time_s) / plan.dt_s + 1e-6)
                controls[j] = plan.controls[i] if 0 <= i < len(plan.controls) else hover
            out[u.uav_id] = FlownTrack(
                times_s=times,
                states=states,
                controls=controls,
                rotor_speeds_radps=rotor_speeds(controls, p, strict=False),
                plan_ids=np.array(flying, dtype=int),
            )
        return out

    def wind_report(self) -> dict[str, dict]:
        """Per UAV that reported its wind (`UavState.wind_mps`, rigid body): how many samples,
        their mean_mps and std_mps per axis (sample std) and max_speed_mps; {} for none."""
        out = {}
        for u in self._uavs.values():
            if u.winds:
                w = np.array(u.winds)
                out[u.uav_id] = {
                    "samples": len(w),
                    "mean_mps": w.mean(axis=0).tolist(),
                    "std_mps": (w.std(axis=0, ddof=1) if len(w) > 1 else np.zeros(3)).tolist(),
                    "max_speed_mps": float(np.linalg.norm(w, axis=1).max()),
                }
        return out

    def approved_plans(self) -> dict[str, list[PlanProposal]]:
        """Every plan the GCU approved, per UAV, in the order of approval."""
        return {u.uav_id: list(u.plans.values()) for u in self._uavs.values()}

    def interventions(self) -> dict[str, int]:
        """Conflicts the GCU found (in proposals and by monitoring), per UAV."""
        return {u.uav_id: u.interventions for u in self._uavs.values()}

    # =========================================================================================
    def _uav(self, uav_id: str) -> _Uav:
        try:
            return self._uavs[uav_id]
        except KeyError:
            raise ValueError(f"unknown uav_id {uav_id!r} (known: {sorted(self._uavs)})") from None

    def _event(self, u: _Uav, kind: str, text: str) -> None:
        self.events.append({"sim_time_s": u.t_s, "uav": u.uav_id, "kind": kind, "text": text})

    @staticmethod
    def _describe(conflict: Conflict | None) -> str:
        if conflict is None:
            return "no conflict"
        return (
            f"conflict with {conflict.obstacle_id} at t = {conflict.sim_time_s:.2f} s "
            f"(step {conflict.step}), clearance {conflict.clearance_m:.2f} m"
        )

    def _implausible(self, states: np.ndarray, name: str) -> str | None:
        """Why `states` ((S+1, 12) array) cannot be a real flight, or None (module doc)."""
        pos = states[:, POS]
        # At once when plainly plausible (|v| <= sqrt(3) max |v_i|; NaN fails every test).
        if (
            (pos >= self._plausible_lo).all()
            and (pos <= self._plausible_hi).all()
            and np.abs(states[:, VEL]).max() * math.sqrt(3.0) <= self._max_speed_mps
            and np.abs(states[:, _ATTITUDE]).max() <= MAX_ATTITUDE
        ):
            return None
        out = np.any((pos < self._plausible_lo) | (pos > self._plausible_hi), axis=1)
        if np.any(out):
            k = int(np.argmax(out))
            return (
                f"{name}[{k}] position {pos[k].tolist()} m is more than the world's diagonal "
                "outside its bounds"
            )
        vel = states[:, VEL]
        # The largest component first: squaring a huge one would overflow.
        speed = np.max(np.abs(vel), axis=1)
        if np.all(speed <= self._max_speed_mps):
            speed = np.linalg.norm(vel, axis=1)
        if np.any(speed > self._max_speed_mps):
            k = int(np.argmax(speed))
            return (
                f"{name}[{k}] speed {speed[k]:.3g} m/s exceeds {self._max_speed_mps:.3g} m/s "
                "(the world's diagonal per step)"
            )
        att = np.abs(states[:, _ATTITUDE])
        if np.any(att > MAX_ATTITUDE):
            k = int(np.argmax(np.max(att, axis=1)))
            return f"{name}[{k}] attitude or rate beyond {MAX_ATTITUDE:g} rad (rad/s)"
        return None

    def _invalid(self, u: _Uav, p: PlanProposal) -> str | None:
        st = self.settings
        if abs(p.sim_time_s - u.t_s) > 1e-9:
            return f"stale: starts at t = {p.sim_time_s} s, the UAV reported t = {u.t_s} s"
        if abs(p.dt_s - st.dt_s) > 1e-12:
            return f"dt_s {p.dt_s} differs from the scenario's {st.dt_s}"
        k = len(p.intermediate_goals_m)
        k_max = st.max_intermediate_goals if p.purpose == "goal" else 0
        if k > k_max:
            return f"intermediate_goals_m: {k} goals, a {p.purpose} plan may have {k_max}"
        legs = tuple(st.steps * (j + 1) for j in range(k + 1))
        if p.leg_ends != legs:
            return f"leg_ends {list(p.leg_ends)}: every leg must be {st.steps} steps, {list(legs)}"
        problem = self._implausible(p.states, "states")
        if problem is not None:
            return problem
        if np.max(np.abs(p.states[0] - u.state)) > 1e-9:
            return "does not start at the state the UAV reported"
        if not p.converged:
            return "the planner did not converge"
        if not p.feasible:
            return "a command the rotors cannot produce"
        end_speed = float(np.linalg.norm(p.states[-1, VEL]))
        if end_speed > REST_SPEED_MPS:
            return f"states[-1] speed {end_speed:.3g} m/s: the plan must end at rest"
        if st.rigid:
            need = rounding_bound_m(p.states, p.dt_s) + TRACKING_SHARE_M
            if need > st.tube_m:
                return (
                    f"its corners need a tube of {need:.3g} m (rounding bound + "
                    f"{TRACKING_SHARE_M:g} m), more than tube_m = {st.tube_m:g} m"
                )
        return None

    def _path_with_tail(self, times: np.ndarray, pos: np.ndarray):
        h = self.settings.hold_horizon_s
        if h <= 0:
            return times, pos
        return np.append(times, times[-1] + h), np.vstack([pos, pos[-1:]])

    def _world_for(self, uav_id: str, t_s: float | None = None, *, monitor=False) -> World:
        """What the GCU knows now plus every other UAV's approved plan (or hover); sensed,
        `monitor`: with the envelopes monitoring checks approved flights against."""
        t = self.t_s if t_s is None else t_s
        known = self._monitor_world if monitor and self.tracker is not None else self.world
        traffic = []
        for o in self._uavs.values():
            if o.uav_id != uav_id:
                traffic.extend(self._traffic(o))
        return known.known_at(t).with_obstacles(traffic)

    def _traffic(self, o: _Uav) -> list[Obstacle]:
        """Where UAV `o` may be, for the others' checks: a sphere of traffic_radius_m along its
        approved plan (or at its last report), and where else it may be (module doc, "Where the
        UAVs are")."""
        s = self.settings.traffic_radius_m
        if o.approved is not None:
            motion = Motion.path(o.approved.times_s, o.approved.positions_m)
        else:
            motion = Motion.path([o.t_s], [o.state[0:3]])
        traffic = [Obstacle.sphere(f"uav:{o.uav_id}", s, motion)]
        if o.unconfirmed:
            f = o.former
            alt = (Motion.path(f.times_s, f.positions_m) if f is not None
                   else Motion.path([o.t_s], [o.state[0:3]]))  # fmt: skip
            traffic.append(Obstacle.sphere(f"uav:{o.uav_id}:former", s, alt))
        if (o.deviation or o.retired) and o.approved is not None:
            held = Motion.path([o.t_s], [o.state[0:3]])
            traffic.append(Obstacle.sphere(f"uav:{o.uav_id}:held", s, held))
        return traffic

    @staticmethod
    def _traffic_key(o: _Uav) -> tuple:
        """What `_traffic(o)` is built from: equal keys, equal entries."""
        here = (o.t_s, *map(float, o.state[0:3]))
        main = id(o.approved) if o.approved is not None else here
        former = (id(o.former) if o.former is not None else here) if o.unconfirmed else None
        held = here if (o.deviation or o.retired) and o.approved is not None else None
        return main, former, held

    def _checker(self, uav_id: str, *, monitor=False, exact_min=True):
        """What checks UAV `uav_id`'s paths: with the broad phase a `View` of it (module doc of
        `dcuav.gcu.broadphase`: the same results; exact_min False where the least clearance
        of a safe path is not used), else the world of `_world_for`."""
        if self._broad is None:
            return self._world_for(uav_id, monitor=monitor)
        self._sync_traffic()
        known = self._monitor_world if monitor and self.tracker is not None else self.world
        self._broad.set_world(self._known_at(known, self.t_s))
        return self._broad.view(uav_id, exact_min=exact_min)

    def _sync_traffic(self) -> None:
        """Give the broad phase the entries of every UAV whose traffic changed (an entry whose
        motion is the same stays the same object: nothing new near the paths around it)."""
        for uid in self._dirty:
            o = self._uavs[uid]
            key = self._traffic_key(o)
            if self._traffic_keys.get(uid) == key:
                continue
            self._traffic_keys[uid] = key
            old = {ob.id: ob for ob in self._broad.entries(uid)}
            new = []
            for ob in self._traffic(o):
                was = old.get(ob.id)
                same = (
                    was is not None
                    and np.array_equal(was.motion.times_s, ob.motion.times_s)
                    and np.array_equal(was.motion.positions_m, ob.motion.positions_m)
                )
                new.append(was if same else ob)
            self._broad.set_entries(uid, self._rank[uid], tuple(new))
        self._dirty.clear()

    def _still_clear(self, u: _Uav, until_s: float) -> bool:
        """u's approved flight was proven clear up to at least until_s against the world it is
        checked against now, and no other UAV's traffic came near it since (module doc of
        `dcuav.gcu.broadphase`): checking it again would find it safe."""
        c = u.cleared
        if c is None or self._broad is None or self.tracker is not None:
            return False
        plan, world, seq, cells, until = c
        if plan is not u.approved or until_s > until:
            return False
        self._sync_traffic()
        if world is not self._known_at(self.world, self.t_s):
            return False
        return not self._broad.changed_near(seq, u.uav_id, cells)

    def _known_at(self, known: World, t_s: float) -> World:
        """known.known_at(t_s), the same object while the same obstacles are known (pop-ups)."""
        c = self._known_cache
        if c is not None and c[0] is known and c[1] <= t_s < c[2]:
            return c[3]
        since = np.array([o.known_from_s for o in known.obstacles], dtype=float)
        later = since[since > t_s]
        until = float(later.min()) if len(later) else math.inf
        earlier = since[since <= t_s]
        start = float(earlier.max()) if len(earlier) else -math.inf
        self._known_cache = (known, start, until, known.known_at(t_s))
        return self._known_cache[3]

    def _remaining(self, u: _Uav):
        """Times and positions of the approved flight from the UAV's current time, with the
        hover tail, and the index of the current state in the plan."""
        p = u.approved
        i = int(round((u.t_s - p.sim_time_s) / p.dt_s))
        i = min(max(i, 0), p.steps)
        times, pos = p.times_s[i:], p.positions_m[i:]
        if len(times) == 1:
            times = np.array([u.t_s, u.t_s + self.settings.hold_horizon_s + p.dt_s])
            pos = np.vstack([pos, pos])
            return times, pos, i
        t, q = self._path_with_tail(times, pos)
        return t, q, i

    def _remaining_goals(self, u: _Uav, k_abs: int):
        """The approved plan's intermediate goals not yet reached, and where a goal for a
        conflict in segment k_abs goes in that list."""
        p = u.approved
        i = int(round((u.t_s - p.sim_time_s) / p.dt_s))
        if p.purpose == "hold":
            return np.zeros((0, 3)), 0
        ends = np.asarray(p.leg_ends)
        keep = [j for j in range(len(p.intermediate_goals_m)) if ends[j] > i]
        goals = p.intermediate_goals_m[keep] if keep else np.zeros((0, 3))
        leg = int(np.searchsorted(ends, k_abs, side="right"))  # leg of segment k_abs
        insert_at = min(max(leg - (len(p.intermediate_goals_m) - len(keep)), 0), len(goals))
        return goals, insert_at

    def _approve(
        self, u: _Uav, p: PlanProposal, check: PathCheck | None, *, safe: bool, reason: str
    ) -> Verdict:
        neg = u.negotiation
        attempts = 0 if neg is None else neg.attempts + neg.hold_attempts
        self._dirty.add(u.uav_id)
        if not u.unconfirmed:
            u.former = u.approved
        u.unconfirmed = u.approved is not p
        u.deviation = ""  # the new plan starts at the reported state
        u.approved = p
        u.cleared = None  # not proven clear yet (review: it is, `_still_clear`)
        u.approved_safe = safe
        u.plans[p.plan_id] = p
        u.negotiation = None
        if p.purpose == "goal":
            for g in p.intermediate_goals_m:
                g = [float(x) for x in g]
                if g not in u.intermediate_goals:
                    u.intermediate_goals.append(g)
        self._event(
            u,
            "approved",
            f"plan {p.plan_id} ({p.purpose}, "
            f"{len(p.intermediate_goals_m)} intermediate goals): {reason}",
        )
        return Verdict(
            uav_id=u.uav_id,
            plan_id=p.plan_id,
            sim_time_s=u.t_s,
            decision="approved",
            safe=safe,
            min_clearance_m=check.min_clearance_m if check is not None else math.inf,
            conflict=None if check is None else check.conflict,
            attempt=attempts,
            reason=reason,
        )

    def _next_goal_verdict(self, u, neg, plan_id, conflict, check) -> Verdict:
        route = neg.queue.pop(0)
        neg.tried.add(route.goals.tobytes())
        u.replans += 1
        self._event(
            u,
            "intermediate_goals",
            f"{[g.round(2).tolist() for g in route.goals]} ({', '.join(route.labels)})",
        )
        return Verdict(
            uav_id=u.uav_id,
            plan_id=plan_id,
            sim_time_s=u.t_s,
            decision="intermediate_goals",
            intermediate_goals_m=route.goals,
            safe=False,
            min_clearance_m=check.min_clearance_m if check is not None else math.inf,
            conflict=conflict,
            attempt=neg.attempts,
            reason=f"{self._describe(conflict)}; try via {', '.join(route.labels)}",
        )

    def _learn(self, u: _Uav, neg: _Negotiation, p: PlanProposal, check: PathCheck | None) -> None:
        """After a failed goal proposal: if it got further than the base route, search on from
        its conflict (its routes go first)."""
        if check is None or check.conflict is None:
            return
        c = check.conflict
        if neg.base_conflict_s == math.inf and len(p.intermediate_goals_m) == 0:
            neg.base_goals, neg.base_conflict_s = np.zeros((0, 3)), c.sim_time_s
            neg.queue = self._search_routes(u, neg.base_goals, 0, c)
            return
        if (
            c.sim_time_s > neg.base_conflict_s + 1e-9
            and len(p.intermediate_goals_m) < self.settings.max_intermediate_goals
        ):
            leg = int(np.searchsorted(np.asarray(p.leg_ends), c.step, side="right"))
            fresh = self._search_routes(
                u, p.intermediate_goals_m, min(leg, len(p.intermediate_goals_m)), c
            )
            fresh = [
                r
                for r in fresh
                if r.goals.tobytes() not in neg.tried and r.first_conflict_s == math.inf
            ]
            neg.queue = fresh + neg.queue
            neg.base_goals, neg.base_conflict_s = p.intermediate_goals_m, c.sim_time_s

    def _obstacle_of(self, u: _Uav, obstacle_id: str, t_s: float = 0.0) -> Obstacle | None:
        if obstacle_id.startswith("bounds:"):
            return None
        if obstacle_id.startswith("uav:"):
            return Obstacle.sphere(
                obstacle_id, self.settings.traffic_radius_m, Motion.path([0.0], [np.zeros(3)])
            )
        o = self.world.obstacle(obstacle_id)
        if o is None or o.inflation is None:
            return o
        grow = float(o.inflation.at(t_s))  # a sensed obstacle: as large as its envelope then
        if o.shape == "sphere":
            return Obstacle.sphere(o.id, o.radius_m + grow, o.motion)
        return Obstacle(o.id, "box", o.motion, half_size_m=tuple(h + grow for h in o.half_size_m),
                        yaw_rad=o.yaw_rad)  # fmt: skip

    def _search_routes(
        self, u: _Uav, goals: np.ndarray, insert_at: int, conflict: Conflict
    ) -> list[_Route]:
        """Candidate routes for a conflict, ranked by the predicted outcome (module doc, 4)."""
        st = self.settings
        # Ranking uses the least clearance of the routes in conflict only (exact_min off).
        world = self._checker(u.uav_id, exact_min=False)
        x0 = u.state
        frontier = [(np.asarray(goals, float).reshape(-1, 3), int(insert_at), conflict, (), ())]
        routes: list[_Route] = []
        to_goal = u.goal_m - x0[0:3]
        for _depth in range(st.max_intermediate_goals - len(goals)):
            batch: list[_Route] = []
            for base, at, c, ranks, labels in frontier:
                cands = candidate_goals(
                    c,
                    self._obstacle_of(u, c.obstacle_id, c.sim_time_s),
                    safety_radius_m=st.traffic_radius_m,  # with the tube (module doc)
                    margin_m=st.margin_m,
                    dt_s=st.dt_s,
                    bounds_min_m=self.world.bounds_min_m,
                    bounds_max_m=self.world.bounds_max_m,
                    fallback_direction=to_goal,
                )
                for cand in cands:
                    new = np.vstack([base[:at], cand.point_m[None], base[at:]])
                    batch.append(_Route(new, ranks + (cand.rank,), labels + (cand.label,)))
            if not batch:
                break
            g = np.stack([r.goals for r in batch])
            pos = self.response.chain(x0, g, u.goal_m)
            times = u.t_s + st.dt_s * np.arange(pos.shape[1])
            times, pos = self._path_with_tail_batch(times, pos)
            res = world.check_batch(times, pos, st.required_m + 0.5 * st.margin_m)
            for r, t1, mc in zip(batch, res.first_conflict_s, res.min_clearance_m, strict=True):
                r.first_conflict_s, r.min_clearance_m = float(t1), float(mc)
            routes.extend(batch)
            # Carry the routes that got furthest (but are not safe) one level deeper.
            unsafe = [
                r
                for r in batch
                if r.first_conflict_s < math.inf and r.first_conflict_s > c.sim_time_s
            ]
            unsafe.sort(key=lambda r: (-r.first_conflict_s, -r.min_clearance_m, r.ranks))
            frontier = []
            for r in unsafe[:_BEAM]:
                path = self.response.chain(x0, r.goals[None], u.goal_m)[0]
                t = u.t_s + st.dt_s * np.arange(len(path))
                t, path = self._path_with_tail(t, path)
                chk = world.check(t, path, st.required_m + 0.5 * st.margin_m)
                if chk.conflict is None:
                    continue
                leg = min(chk.conflict.step // st.steps, len(r.goals))
                frontier.append((r.goals, leg, chk.conflict, r.ranks, r.labels))
            if any(r.first_conflict_s == math.inf for r in batch) or not frontier:
                break
        # Tiers: predicted safe with the margin; predicted safe without it; the two that got
        # furthest (a real plan differs a little from the prediction and may do better).
        for r in routes:
            r.tier = (
                0
                if r.first_conflict_s == math.inf
                else (1 if r.min_clearance_m >= st.required_m else 2)
            )
        safe = sorted((r for r in routes if r.tier == 0), key=lambda r: (len(r.goals), r.ranks))
        near = sorted(
            (r for r in routes if r.tier == 1),
            key=lambda r: (-r.min_clearance_m, len(r.goals), r.ranks),
        )
        rest = sorted(
            (r for r in routes if r.tier == 2),
            key=lambda r: (-r.first_conflict_s, -r.min_clearance_m, len(r.goals), r.ranks),
        )
        return (safe + near + rest[:_UNSAFE_TRIES])[: st.max_attempts]

    def _path_with_tail_batch(self, times, pos):
        h = self.settings.hold_horizon_s
        if h <= 0:
            return times, pos
        return np.append(times, times[-1] + h), np.concatenate([pos, pos[:, -1:]], axis=1)

    def _fallback(self, u: _Uav, neg: _Negotiation, plan_id: int, conflict, check) -> Verdict:
        st = self.settings
        # Keep flying (or hovering on) the approved flight while it is safe long enough.
        if neg.mode == "goal" and u.approved is not None:
            times, pos, _ = self._remaining(u)
            cur = self._checker(u.uav_id, monitor=True).check(times, pos, st.required_m)
            if cur.safe or cur.conflict.sim_time_s > u.t_s + st.reaction_s:
                u.negotiation = None
                why = (
                    "still safe" if cur.safe else f"{self._describe(cur.conflict)}: retry next tick"
                )
                self._event(
                    u, "continue", f"no safe route in {neg.attempts} attempts; approved plan {why}"
                )
                return Verdict(
                    uav_id=u.uav_id,
                    plan_id=u.approved.plan_id,
                    sim_time_s=u.t_s,
                    decision="continue",
                    safe=cur.safe,
                    min_clearance_m=cur.min_clearance_m,
                    conflict=cur.conflict,
                    attempt=neg.attempts,
                    reason=f"no safe route found; keep flying plan {u.approved.plan_id} ({why})",
                )
        if neg.mode == "goal":
            neg.mode = "hold"
            neg.queue = self._rank_holds(u, conflict)
        if neg.queue and neg.hold_attempts < st.max_hold_attempts:
            target = neg.queue.pop(0)
            u.replans += 1
            self._event(u, "hold", f"{target.label} at {target.point_m.round(2).tolist()}")
            return Verdict(
                uav_id=u.uav_id,
                plan_id=plan_id,
                sim_time_s=u.t_s,
                decision="hold",
                hold_target_m=target.point_m,
                safe=False,
                min_clearance_m=check.min_clearance_m if check is not None else math.inf,
                conflict=conflict,
                attempt=neg.attempts + neg.hold_attempts,
                reason=target.label if neg.make_way else f"no safe route: {target.label}",
            )
        if neg.make_way:  # parking is a courtesy: never an unsafe one, else keep resting
            why = f"no safe place to make way for {neg.make_way}"
            return self._continue(u, why, conflict=conflict, attempt=neg.hold_attempts)
        if not neg.holds:  # nothing flyable was proposed (e.g. the planner kept failing)
            return self._continue(u, "no flyable hold was proposed", conflict=conflict,
                                  attempt=neg.attempts + neg.hold_attempts)  # fmt: skip
        first, clear, best_id, best = max(neg.holds, key=lambda h: (h[0], h[1], -h[2]))
        times, pos = self._path_with_tail(best.times_s, best.positions_m)
        chk = self._checker(u.uav_id).check(times, pos, st.required_m)
        verdict = self._approve(u, best, chk, safe=False, reason="best hold found (not safe)")
        return verdict

    def _continue(
        self, u: _Uav, why: str, *, kind="continue", conflict=None, attempt=0, reason=None
    ) -> Verdict:
        """End the negotiation and keep the current plan (not a safe verdict: nothing new);
        the event `kind` says `why`."""
        u.negotiation = None
        self._event(u, kind, why)
        return Verdict(
            uav_id=u.uav_id,
            plan_id=u.plan_id,
            sim_time_s=u.t_s,
            decision="continue",
            safe=False,
            conflict=conflict,
            attempt=attempt,
            reason=f"{why}; keep the current plan" if reason is None else reason,
        )

    # -- traffic that flows (module doc) -----------------------------------------------------
    def _resting_point(self, o: _Uav) -> np.ndarray | None:
        """Where UAV o rests for good as far as the others' checks go (its traffic hovers
        there forever), if it rests short of its goal: at rest, and the rest of its plan
        within `DEVIATION_TOLERANCE_M` of its end (a hold where it is, or the plan is over).
        None while it flies, has reached its goal, is lost, deviates or has an approval it
        has not confirmed."""
        if o.reached or o.retired or o.deviation or o.unconfirmed:
            return None
        p = o.approved
        if p is None:
            return o.state[0:3]
        v = o.state[3:6]
        if float(v @ v) > self.settings.rest_speed_mps**2:
            return None
        i = min(max(int(round((o.t_s - p.sim_time_s) / p.dt_s)), 0), p.steps)
        end = p.positions_m[-1]
        if float(np.max(np.sum((p.positions_m[i:] - end) ** 2, axis=1))) > DEVIATION_TOLERANCE_M**2:
            return None
        return end

    def _goal_blocked(self, u: _Uav) -> bool:
        """Whether a UAV resting short of its goal rests so near u's goal that no route of u
        to its goal can be safe (the two hovers closer than two traffic spheres); asks every
        one of lower priority resting within that and `margin_m` to make way (at the next
        `monitor`)."""
        st = self.settings
        # A resting UAV's report is within deviation_tolerance_m of its plan, whose rest is
        # within DEVIATION_TOLERANCE_M of its end: only the UAVs reported that near (and 1 m
        # to spare) are looked at.
        near = np.sum((self.uav_positions() - u.goal_m) ** 2, axis=1)
        reach = st.make_way_m + st.deviation_tolerance_m + DEVIATION_TOLERANCE_M + 1.0
        blocked = False
        for k in np.flatnonzero(near < reach**2):
            o = self._uav_list[k]
            rest = None if o is u else self._resting_point(o)
            if rest is None:
                continue
            d = rest - u.goal_m
            dist = math.sqrt(float(d @ d))
            if dist >= st.make_way_m:
                continue
            blocked = blocked or dist < st.touch_m
            if self._rank[o.uav_id] > self._rank[u.uav_id] and o.uav_id not in self._make_way:
                self._make_way[o.uav_id] = u.uav_id
        return blocked

    def _make_way_verdict(self, u: _Uav, t_s: float) -> Verdict | None:
        """Ask u, resting near the goal of a UAV of higher priority, to park clear of it: a
        "hold" verdict to the first of `parking_targets` (ranked as holds are); None if u
        no longer rests there."""
        st = self.settings
        other = self._uavs[self._make_way.pop(u.uav_id)]
        rest = self._resting_point(u)
        busy = u.negotiation is not None and u.negotiation.t_s == t_s  # one of this tick
        if rest is None or other.reached or busy:
            return None
        d = rest - other.goal_m
        if math.sqrt(float(d @ d)) >= st.make_way_m:
            return None
        cands = parking_targets(
            rest,
            other.goal_m,
            other.state[0:3],
            safety_radius_m=st.traffic_radius_m,
            margin_m=st.margin_m,
            bounds_min_m=self.world.bounds_min_m,
            bounds_max_m=self.world.bounds_max_m,
            label=f"make way for {other.uav_id}",
        )
        queue = self._rank_targets(u, cands)
        neg = _Negotiation(t_s, "hold", np.zeros((0, 3)), t_s, from_monitor=True)
        neg.make_way, neg.queue = other.uav_id, queue[1:]
        u.negotiation = neg
        u.interventions += 1
        u.replans += 1
        target = queue[0]
        self._event(u, "hold", f"{target.label} at {target.point_m.round(2).tolist()}")
        return Verdict(
            uav_id=u.uav_id,
            plan_id=u.plan_id,
            sim_time_s=u.t_s,
            decision="hold",
            hold_target_m=target.point_m,
            safe=False,
            reason=target.label,
        )

    def _rank_holds(self, u: _Uav, conflict: Conflict | None) -> list:
        st = self.settings
        obstacle = (
            self._obstacle_of(u, conflict.obstacle_id, conflict.sim_time_s)
            if conflict is not None
            else None
        )
        cands = hold_targets(
            u.state,
            conflict,
            obstacle,
            u.last_rest_m if u.last_rest_m is not None else u.state[0:3],
            safety_radius_m=st.traffic_radius_m,  # with the tube (module doc)
            margin_m=st.margin_m,
            steps=st.steps,
            dt_s=st.dt_s,
            bounds_min_m=self.world.bounds_min_m,
            bounds_max_m=self.world.bounds_max_m,
        )
        return self._rank_targets(u, cands)

    def _rank_targets(self, u: _Uav, cands: list[Candidate]) -> list[Candidate]:
        """Rest points for u ranked by the predicted flight to each (`ResponseModel.leg`)."""
        st = self.settings
        targets = np.stack([c.point_m for c in cands])
        states = self.response.leg(np.broadcast_to(u.state, (len(cands), 12)), targets)
        times = u.t_s + st.dt_s * np.arange(states.shape[1])
        times, pos = self._path_with_tail_batch(times, states[:, :, 0:3])
        # Ranked by the least clearance of the holds in conflict only (exact_min off).
        res = self._checker(u.uav_id, exact_min=False).check_batch(
            times, pos, st.required_m + 0.5 * st.margin_m
        )
        # Predicted safe ones in the order of `hold_targets` (hold here first), then the others
        # by how late their first conflict comes and by clearance.
        order = sorted(
            range(len(cands)),
            key=lambda i: (
                (0, cands[i].rank, 0.0)
                if res.first_conflict_s[i] == math.inf
                else (1, -res.first_conflict_s[i], -res.min_clearance_m[i])
            ),
        )
        return [cands[i] for i in order]


def _with_horizon(o: Obstacle, horizon_s: float) -> Obstacle:
    """A sensed obstacle whose envelope grows for `horizon_s` instead (the same estimate)."""
    if o.inflation is None:
        return o
    return dataclasses.replace(o, inflation=dataclasses.replace(o.inflation, horizon_s=horizon_s))


def _norm(v: np.ndarray) -> float:
    """|v| of one vector, as np.linalg.norm computes it (sqrt of v.v), without its overhead
    (the hot path of `on_state`, once per UAV and tick)."""
    return math.sqrt(float(np.dot(v, v)))


def _segment_point(plan: PlanProposal, times_s):
    """The plan's point on its straight segments at times_s ((n,) -> (n, 3); a scalar -> (3,)),
    held at its last position after its end (and at its first before its start)."""
    t = np.atleast_1d(np.asarray(times_s, dtype=float))
    pos = plan.positions_m
    out = np.column_stack([np.interp(t, plan.times_s, pos[:, j]) for j in range(3)])
    return out if np.ndim(times_s) else out[0]
