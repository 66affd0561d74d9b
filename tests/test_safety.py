"""The GCU's safety judged by an independent oracle (`safety_oracle`: dense sampling with a
proven error bound, no code shared with `dcuav.gcu.world` or the supervisor), and the
boundary of every threshold the GCU applies (issue 13, item 1).

Tolerances used throughout:
- `oracle.FLOAT_M` (1e-9 m): float round-off when a product number is compared with an oracle
  number; the oracle's own sampling error is its certified bound (<= `oracle.DEFAULT_TOL_M`,
  1e-3 m, unless a test asks for less), stated with each comparison.
- `EPS_M` (1e-6 m): how far beside a clearance threshold a constructed plan is put. The
  supervisor approves at clearance >= safety radius + `CHECK_EPS_M` (1e-9 m); the closed forms
  that place the obstacle are exact to ~1e-14 m at these coordinates; so s - 1e-6 m is
  clearly below the bar and s + 1e-6 m clearly above it, while a threshold off by 10 %
  (0.05 m here) lands on the wrong side of one of them.
- `REL`: 1e-9, the relative step beside a plausibility limit: far above the ~1e-16 relative
  rounding with which the limit itself is computed, far below a limit widened by 10 %.
"""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
import safety_oracle as oracle

from dcuav.common.domain.messages import (
    GOAL_TOLERANCE_M,
    REST_SPEED_MPS,
    Conflict,
    MessageError,
    UavState,
)
from dcuav.common.domain.scenario import ObstacleSpec, Scenario, shipped
from dcuav.common.net import wire
from dcuav.gcu.sim import run_scenario
from dcuav.gcu.supervisor import (
    CHECK_EPS_M,
    MAX_ATTITUDE,
    MIN_CROSSING_SPEED_MPS,
    Supervisor,
    candidate_goals,
)
from dcuav.gcu.world import Obstacle, World
from dcuav.uav.agent import UavAgent

EPS_M = 1e-6  # beside a clearance threshold (module doc)
REL = 1e-9  # beside a plausibility limit, relative (module doc)
S = 0.5  # the safety radius of the constructed scenes
DT_S = 1.0  # their planner step
START, GOAL = [5.0, 5.0, 5.0], [25.0, 25.0, 10.0]
# Bounds whose diagonal is exact: |(40, 40, 20)| = 60 m, so with DT_S = 1 s the plausibility
# limits are 60 m/s and the box [-60, 100] x [-60, 100] x [-60, 80] m, all exact floats.
LO, HI, DIAGONAL = [0.0, 0.0, 0.0], [40.0, 40.0, 20.0], 60.0


def scene(obstacles=(), uavs=None, duration_s=60.0, **gcu) -> Scenario:
    uavs = uavs or [{"id": "uav1", "start_m": START, "goal_m": GOAL}]
    return Scenario.from_dict(
        {
            "scenario": {
                "name": "t",
                "steps": 10,
                "dt_s": DT_S,
                "params": "paper",
                "duration_s": duration_s,
                "safety_radius_m": S,
            },
            "world": {"bounds_min_m": LO, "bounds_max_m": HI},
            "gcu": gcu,
            "uav": uavs,
            "obstacle": list(obstacles),
        }
    )


def sphere(oid, pos, r, vel=(0.0, 0.0, 0.0), **kw) -> dict:
    return {
        "id": oid,
        "shape": "sphere",
        "radius_m": float(r),
        "position_m": [float(x) for x in pos],
        "velocity_mps": [float(x) for x in vel],
        **kw,
    }


def tick0(sc: Scenario):
    sup = Supervisor(sc)
    agents = {u: UavAgent(sc, u) for u in sorted(sc.uav_ids)}
    for a in agents.values():
        sup.on_state(a.state_report(0.0))
    return sup, agents


def with_tail(times, positions, hold_s=10.0):
    """A plan and its hover tail, as the supervisor checks it (its module doc)."""
    return np.append(times, times[-1] + hold_s), np.vstack([positions, positions[-1:]])


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@pytest.fixture(scope="module")
def straight():
    """The straight plan START -> GOAL of the constructed scenes (obstacles play no part in
    it: the UAV plans without them), proposed at t = 0."""
    sup, agents = tick0(scene())
    return agents["uav1"].propose()


def side() -> np.ndarray:
    """A unit vector perpendicular to the straight path (horizontal)."""
    return unit(np.cross(np.subtract(GOAL, START), [0.0, 0.0, 1.0]))


# =============================================================================================
# The oracle itself, against closed forms.
def assert_brackets(clr: oracle.Clearance, exact: float, column: str | None = None) -> None:
    """The oracle's certified interval [sampled - bound, sampled] holds the exact minimum."""
    j = slice(None) if column is None else clr.column(column)
    sampled = float(clr.sampled_m[:, j].min())
    lower = float(clr.lower_m[:, j].min())
    assert lower - oracle.FLOAT_M <= exact <= sampled + oracle.FLOAT_M
    assert clr.max_bound_m <= oracle.DEFAULT_TOL_M * (1 + 1e-12)


def lone(body: oracle.Body, lo=-100.0, hi=100.0) -> oracle.Scene:
    return oracle.Scene((body,), np.full(3, lo), np.full(3, hi))


def test_oracle_straight_pass_by_a_static_sphere():
    """Minimum = point-line distance - radius: the line x from -10 to 10, the centre at
    (1, 3, 4): distance 5, radius 1, so 4, at x = 1 (t = 2.2 s of 0..4)."""
    body = oracle.Body("ball", oracle.linear([1.0, 3.0, 4.0]), oracle.Sphere(1.0))
    clr = oracle.clearance([0.0, 4.0], [[-10, 0, 0], [10, 0, 0]], lone(body))
    assert_brackets(clr, 4.0, "ball")
    # The least sample is the one nearest t = 2.2 s (the distance along a line is symmetric
    # about its minimiser), so within half a spacing, h / 2 = bound / V with V = 5 m/s.
    j = clr.column("ball")
    assert clr.at_s[0, j] == pytest.approx(2.2, abs=clr.bound_m[0, j] / 5.0 + 1e-12)


def test_oracle_head_on_approach_of_two_constant_velocities():
    """UAV: x = -10 + 5 t; ball: x = 20 - 5 t, 0.6 m off the line; relative position
    (-30 + 10 t, -0.6, 0): closest at t = 3, 0.6 m, so clearance 0.6 - 0.5 = 0.1 m. The same
    for another UAV as a moving point (a sphere of the safety radius)."""
    path_t, path_p = [0.0, 4.0], [[-10, 0, 0], [10, 0, 0]]
    ball = oracle.Body("ball", oracle.linear([20, 0.6, 0], [-5, 0, 0]), oracle.Sphere(0.5))
    clr = oracle.clearance(path_t, path_p, lone(ball))
    assert_brackets(clr, 0.1, "ball")
    other = oracle.uav_body("b", [0.0, 4.0], [[20, 0.6, 0], [0, 0.6, 0]], S)
    clr = oracle.clearance(path_t, path_p, lone(other))
    assert_brackets(clr, 0.6 - S, "uav:b")
    # The bound is what the proof says: relative speed 10 m/s (5 + 5) x h / 2.
    n = math.ceil(10.0 * 4.0 / (2 * oracle.DEFAULT_TOL_M)) + 1
    assert clr.bound_m[0, clr.column("uav:b")] == pytest.approx(10.0 * (4.0 / (n - 1)) / 2)


def yawed_box(centre, size, yaw) -> tuple[oracle.Body, np.ndarray]:
    """A box and its rotation (box frame -> world: a turn by yaw about z)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    body = oracle.Body("box", oracle.linear(centre), oracle.Box(tuple(size), yaw))
    return body, rot


def test_oracle_yawed_box_corner_face_edge_and_inside():
    """Box 2 x 4 x 2 m yawed by 30 deg at (3, -2, 1). Passing a corner: every point of the
    plane through corner + d n, n = R (1, 1, 1) / sqrt(3), is >= d from the box (the box lies
    in the half-space n.(x - corner) <= 0), and the point corner + d n is exactly d away, so a
    segment in that plane through it has minimum d. Then a face, an edge, and inside."""
    centre = np.array([3.0, -2.0, 1.0])
    body, rot = yawed_box(centre, (2.0, 4.0, 2.0), math.pi / 6)
    corner = centre + rot @ [1.0, 2.0, 1.0]
    n = rot @ (np.ones(3) / math.sqrt(3.0))
    w = unit(np.cross(n, [0.0, 0.0, 1.0]))  # in the plane
    d = 0.7
    p0 = corner + d * n
    clr = oracle.clearance([0.0, 2.0], [p0 - 3 * w, p0 + 3 * w], lone(body))
    assert_brackets(clr, d, "box")
    for q, exact in (
        ([0.0, 2.5, 0.0], 0.5),  # off the +y face
        ([1.3, 2.4, 0.0], 0.5),  # off the +x+y edge: hypot(0.3, 0.4)
        ([0.2, 0.0, 0.0], -0.8),  # inside: 0.8 m from the +x face, the nearest
    ):
        p = centre + rot @ q
        assert oracle.clearance_at(0.0, p, body) == pytest.approx(exact, abs=1e-12)
        clr = oracle.clearance([0.0, 1.0], [p, p], lone(body))
        assert clr.sampled_m[0, clr.column("box")] == pytest.approx(exact, abs=1e-12)


def test_oracle_bound_faces_and_held_waypoints():
    """Faces: clearance linear along a segment, least at an end. Waypoints: linear between
    them, held before the first and after the last."""
    sc = oracle.Scene((), np.zeros(3), np.full(3, 10.0))
    clr = oracle.clearance([0.0, 1.0, 2.0], [[5, 5, 2.0], [5, 5, 0.8], [5, 5, 0.2]], sc)
    j = clr.column("bounds:z_min")
    assert clr.sampled_m[:, j] == pytest.approx([0.8, 0.2], abs=1e-12)
    assert clr.at_s[:, j] == pytest.approx([1.0, 2.0], abs=1e-12)
    m = oracle.waypoints([1.0, 3.0], [[0, 0, 0], [4, 0, 0]])
    assert m.at(np.array([0.0, 1.0, 2.0, 3.0, 9.0]))[:, 0] == pytest.approx([0, 0, 2, 4, 4])
    assert m.max_speed(0.0, 1.0) == 0.0 and m.max_speed(2.0, 5.0) == 2.0


def test_oracle_accelerating_ball_past_a_hovering_point():
    """A ball from rest at the origin at a = 1 m/s^2 along x until t = 6 s (x = 18 m, 6 m/s),
    then braking at -2 m/s^2 (at rest at x = 27 m, t = 9 s, then back); a UAV hovering at
    (8, 2, 0) over [0, 10] s: closest when x = 8 (t = 4 s), 2 m, clearance 2 - 0.5. The
    sampling bound uses the largest speed over the segment (6 m/s at t = 6 s), not the speed
    at its ends (4 and 2 m/s)."""
    ball = oracle.accelerating([0, 0, 0], [0, 0, 0], [[0, 1, 0, 0], [6, -2, 0, 0]])
    assert ball.at(np.array([-1.0, 4.0, 6.0, 9.0]))[:, 0] == pytest.approx([0, 8, 18, 27])
    assert ball.velocity_at(9.0) == pytest.approx([0, 0, 0])
    assert ball.max_speed(0.0, 10.0) == pytest.approx(6.0)
    assert ball.max_speed(0.0, 4.0) == pytest.approx(4.0)
    body = oracle.Body("ball", ball, oracle.Sphere(0.5))
    clr = oracle.clearance([0.0, 10.0], [[8, 2, 0], [8, 2, 0]], lone(body))
    assert_brackets(clr, 1.5, "ball")
    n = math.ceil(6.0 * 10.0 / (2 * oracle.DEFAULT_TOL_M)) + 1
    assert clr.bound_m[0, clr.column("ball")] == pytest.approx(6.0 * (10.0 / (n - 1)) / 2)
    with pytest.raises(ValueError, match="from t = 0"):
        oracle.accelerating([0, 0, 0], [0, 0, 0], [[1, 0, 0, 0]])


def test_oracle_episode_counts_on_constructed_cases():
    """Hand counts, per the summary's definition (oracle module doc): runs of consecutive
    segments below the safety radius, per obstacle."""
    t = np.arange(21.0)
    line = np.c_[t, np.zeros(21), np.zeros(21)]  # x = t, 1 m/s
    a = oracle.Body("a", oracle.linear([5, 0, 0]), oracle.Sphere(1.0))
    b = oracle.Body("b", oracle.linear([14, 0, 0]), oracle.Sphere(1.0))
    world = oracle.Scene((a, b), np.full(3, -100.0), np.full(3, 100.0))
    clr = oracle.clearance(t, line, world)
    # Below 0.5 where |x - c| < 1.5: segments [3, 4] .. [6, 7] for a, [12, 13] .. [15, 16]
    # for b: 8 unsafe segments, 2 episodes.
    surely, _ = clr.below(S)
    assert np.flatnonzero(surely[:, clr.column("a")]).tolist() == [3, 4, 5, 6]
    assert np.flatnonzero(surely[:, clr.column("b")]).tolist() == [12, 13, 14, 15]
    assert clr.episodes(S) == (2, 2)
    # Through the same ball twice, a clear segment between (>= 3 m from its centre: 2 m):
    # two episodes of one obstacle. (Segments share their ends, so a path that stops inside
    # the ball and leaves again is one episode.)
    zig = np.array([[2, 0, 0], [8, 0, 0], [8, 4, 0], [2, -4, 0]], float)
    clr = oracle.clearance(np.arange(4.0), zig, lone(a))
    assert clr.below(S)[0][:, clr.column("a")].tolist() == [True, False, True]
    assert clr.episodes(S) == (2, 2)
    # Hovering one long segment while a ball passes through twice: one segment, one episode.
    sweep = oracle.Body(
        "s",
        oracle.waypoints([0, 2, 4, 6, 8], [[9, 0, 0], [0, 0, 0], [9, 0, 0], [0, 0, 0], [9, 0, 0]]),
        oracle.Sphere(0.5),
    )
    clr = oracle.clearance([0.0, 8.0], [[0, 0, 0], [0, 0, 0]], lone(sweep))
    assert clr.episodes(S) == (1, 1)
    # Inside a ball that pokes through the floor: the ball and the floor, two episodes.
    low = oracle.Body("low", oracle.linear([0, 0, 0.2]), oracle.Sphere(1.0))
    floor = oracle.Scene((low,), np.array([-100.0, -100.0, 0.0]), np.full(3, 100.0))
    clr = oracle.clearance([0.0, 1.0], [[0, 0, 0.3], [0.5, 0, 0.3]], floor)
    assert clr.episodes(S) == (2, 2)


def test_oracle_undecided_segments_give_a_range():
    """Runs of True with free entries (None): the least and the most."""
    cases = [
        ([True, None, True], (1, 2)),
        ([None, False, None], (0, 2)),
        ([False, False], (0, 0)),
        ([True, True, False, True], (2, 2)),
        ([None], (0, 1)),
    ]
    for seq, want in cases:
        surely = np.array([x is True for x in seq])
        maybe = np.array([x is not False for x in seq])
        assert oracle._run_count_range(surely, maybe) == want, seq


# =============================================================================================
# Every shipped scenario, judged by the oracle.
@pytest.mark.parametrize("gcu", [True, False], ids=["gcu", "no-gcu"])
@pytest.mark.parametrize("name", shipped())
def test_shipped_runs_judged_by_the_oracle(name, gcu):
    """The summary's min_clearance_m lies in the oracle's certified interval (to FLOAT_M),
    its collisions equal the oracle's episode count, and with the GCU no sample of the flown
    path comes closer than the safety radius (a sample below it would prove a violation; the
    certified lower bound is at most the oracle's bound, <= 1e-3 m, below the truth)."""
    sc = Scenario.load(name)
    summary = run_scenario(sc, gcu_enabled=gcu).summary
    s = sc.safety_radius_m
    for uid, u in summary["uavs"].items():
        clr = oracle.flown_clearance(summary, sc, uid)
        assert clr.min_lower_m - oracle.FLOAT_M <= u["min_clearance_m"], uid
        assert u["min_clearance_m"] <= clr.min_sampled_m + oracle.FLOAT_M, uid
        lo, hi = clr.episodes(s)
        assert lo == hi, f"{uid}: segments too close to the radius to count at this bound"
        assert u["collisions"] == lo, uid
        if gcu:
            assert clr.min_sampled_m >= s, (uid, clr.closest_id)
            assert clr.min_lower_m >= s - clr.max_bound_m - oracle.FLOAT_M
            assert u["collisions"] == 0
    if not gcu and name != "case1":  # the scenes are not trivial: something is hit
        assert any(u["collisions"] > 0 for u in summary["uavs"].values())


# =============================================================================================
# The approval threshold: safety radius - EPS_M refused, + EPS_M approved.
@pytest.mark.parametrize("sign", [-1.0, 1.0], ids=["below", "above"])
@pytest.mark.parametrize("kind", ["static", "moving"])
def test_a_plan_at_the_safety_radius_of_a_sphere(straight, kind, sign):
    """A sphere placed from the plan so that the exact clearance of plan + hover tail is
    s + sign EPS_M: the centre moves at v (static: 0), so in its frame the UAV runs along the
    polyline of vertices p_k - v t_k, and the clearance is the centre's distance to that
    polyline (closed form) minus the radius."""
    times, pos = with_tail(straight.times_s, straight.positions_m)
    v = np.zeros(3) if kind == "static" else np.array([0.3, -0.2, 0.1])
    rel = pos - times[:, None] * v
    c0 = rel[5] + 3.0 * side()
    dist, _ = oracle.nearest_on_polyline(c0, rel)
    radius = dist - (S + sign * EPS_M)
    sc = scene([sphere("ball", c0, radius, v)])
    clr = oracle.clearance(times, pos, oracle.scene_from_scenario(sc))
    assert_brackets(clr, S + sign * EPS_M, "ball")
    sup, _ = tick0(sc)
    verdict = sup.review(straight)
    if sign < 0:
        assert verdict.decision != "approved"
        assert verdict.conflict.obstacle_id == "ball"
        assert verdict.conflict.clearance_m == pytest.approx(S - EPS_M, abs=1e-9)
    else:
        assert verdict.decision == "approved" and verdict.safe
        assert verdict.min_clearance_m == pytest.approx(S + EPS_M, abs=1e-9)


@pytest.mark.parametrize("sign", [-1.0, 1.0], ids=["below", "above"])
def test_a_plan_at_the_safety_radius_of_another_uav(straight, sign):
    """UAV b hovers at its start, a sphere of radius s for the others: placed 2 s + sign EPS_M
    from uav1's plan (moved along the ray from its nearest point q on the plan: q stays the
    nearest point of every point of that ray, so the distance is exact)."""
    times, pos = with_tail(straight.times_s, straight.positions_m)
    c = pos[5] + 3.0 * side()
    _, q = oracle.nearest_on_polyline(c, pos)
    b = q + (2 * S + sign * EPS_M) * unit(c - q)
    dist, _ = oracle.nearest_on_polyline(b, pos)
    assert dist == pytest.approx(2 * S + sign * EPS_M, abs=1e-12)
    uavs = [
        {"id": "uav1", "start_m": START, "goal_m": GOAL},
        {"id": "b", "start_m": b.tolist(), "goal_m": [35.0, 35.0, 15.0]},
    ]
    sup, _ = tick0(scene(uavs=uavs))
    verdict = sup.review(straight)
    if sign < 0:
        assert verdict.decision != "approved" and verdict.conflict.obstacle_id == "uav:b"
    else:
        assert verdict.decision == "approved" and verdict.safe


# =============================================================================================
# Plausibility of what a UAV reports (`Supervisor.on_state`) or proposes (`review`): at the
# limit accepted, just inside accepted, just outside refused.
def state_with(index: int, value: float) -> np.ndarray:
    x = np.zeros(12)
    x[0:3] = START
    x[index] = value
    return x


def at_under_over(limit: float, outward: float):
    """(value, accepted) at the limit, just inside and just outside (outward: +1 or -1)."""
    step = abs(limit) * REL
    return [(limit, True), (limit - outward * step, True), (limit + outward * step, False)]


POSITION_LIMITS = [
    (axis, side_, (LO[axis] - DIAGONAL) if side_ < 0 else (HI[axis] + DIAGONAL))
    for axis in range(3)
    for side_ in (-1.0, 1.0)
]


@pytest.mark.parametrize(("axis", "outward", "limit"), POSITION_LIMITS)
def test_state_position_box_boundary(axis, outward, limit):
    """A reported position may lie up to the world's diagonal (60 m) outside the bounds."""
    for value, accepted in at_under_over(limit, outward):
        sup = Supervisor(scene())
        msg = UavState("uav1", 0.0, state_with(axis, value))
        if accepted:
            sup.on_state(msg)
            assert sup.summary()["uavs"]["uav1"]["flown"][0][1 + axis] == value
        else:
            with pytest.raises(ValueError, match=r"UavState.state\[0\] position"):
                sup.on_state(msg)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_state_speed_boundary(axis, sign):
    """Speed up to the world's diagonal per step: 60 m/s, along each axis either way."""
    for value, accepted in at_under_over(sign * DIAGONAL / DT_S, sign):
        sup = Supervisor(scene())
        msg = UavState("uav1", 0.0, state_with(3 + axis, value))
        if accepted:
            sup.on_state(msg)
        else:
            with pytest.raises(ValueError, match=r"UavState.state\[0\] speed"):
                sup.on_state(msg)


def test_state_speed_is_the_norm_not_the_largest_component():
    """(a, a, 0): each component under 60 m/s, the speed over it, or just under it."""
    for factor, accepted in ((1 + REL, False), (1 - REL, True)):
        x = state_with(3, DIAGONAL / math.sqrt(2) * factor)
        x[4] = x[3]
        sup = Supervisor(scene())
        if accepted:
            sup.on_state(UavState("uav1", 0.0, x))
        else:
            with pytest.raises(ValueError, match="speed"):
                sup.on_state(UavState("uav1", 0.0, x))


@pytest.mark.parametrize("index", range(6, 12))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_state_attitude_and_rate_boundary(index, sign):
    for value, accepted in at_under_over(sign * MAX_ATTITUDE, sign):
        sup = Supervisor(scene())
        msg = UavState("uav1", 0.0, state_with(index, value))
        if accepted:
            sup.on_state(msg)
        else:
            with pytest.raises(ValueError, match="attitude or rate"):
                sup.on_state(msg)


def edited(p, row: int, index: int, value: float):
    """The plan with states[row, index] = value; a velocity component is set with the rest of
    that velocity zeroed, so the speed is exactly |value|."""
    states = np.array(p.states)
    if 3 <= index < 6:
        states[row, 3:6] = 0.0
    states[row, index] = value
    return dataclasses.replace(p, states=states)


def review_one(proposal):
    sup, _ = tick0(scene())
    verdict = sup.review(proposal)
    rejected = [e["text"] for e in sup.events if e["kind"] == "rejected"]
    return verdict, rejected


@pytest.mark.parametrize(
    ("row", "index", "limit", "words"),
    [
        (5, 3, DIAGONAL / DT_S, "states[5] speed"),  # speed in the plan: the diagonal per step
        (4, 10, MAX_ATTITUDE, "states[4] attitude or rate"),
        (-1, 3, REST_SPEED_MPS, "must end at rest"),  # the plan ends at rest
    ],
    ids=["speed", "attitude", "end-at-rest"],
)
def test_proposal_limits_boundary(straight, row, index, limit, words):
    """Only the one value is edited; the path (positions) is unchanged and safe, so a plan
    within the limit is approved and one beyond it rejected, naming the field."""
    for value, accepted in at_under_over(limit, 1.0):
        p = edited(straight, row, index, value)
        if 3 <= index < 6:  # a norm: with one non-zero component, exactly the value
            assert float(np.linalg.norm(p.states[row, 3:6])) == value
        verdict, rejected = review_one(p)
        if accepted:
            assert verdict.decision == "approved", (value, rejected)
        else:
            assert verdict.decision != "approved"
            assert any(words in text for text in rejected), rejected


def test_proposal_position_box_boundary(straight):
    """A plan state 60 m beyond the bounds is a flight outside the world (refused as unsafe,
    by the bound face), not implausible; beyond that it is refused as implausible."""
    limit = HI[0] + DIAGONAL
    for value, implausible in (
        (limit, False),
        (limit * (1 - REL), False),
        (limit * (1 + REL), True),
    ):
        verdict, rejected = review_one(edited(straight, 5, 0, value))
        assert verdict.decision != "approved"
        named = any("states[5] position" in text for text in rejected)
        assert named == implausible, (value, rejected)
        if not implausible:
            assert any("bounds:x_max" in text for text in rejected), rejected


def test_the_thresholds_have_their_documented_values():
    """The boundary tests above place their values from the product's own constants, so a
    constant changed in the product would move the tests' boundary with it (`make mutation`
    found MAX_ATTITUDE = 1.1e3 passing them): the values are pinned here, as documented."""
    assert MAX_ATTITUDE == 1e3  # rad, rad/s (gcu/supervisor.py, "What is refused")
    assert REST_SPEED_MPS == 1e-6  # m/s: "at rest" (the planner ends legs at 0 m/s)
    assert GOAL_TOLERANCE_M == 0.1  # m
    assert CHECK_EPS_M == 1e-9  # m: float round-off above the safety radius
    assert MIN_CROSSING_SPEED_MPS == 0.2  # m/s


def test_reached_needs_the_goal_tolerance_and_rest():
    """At rest within GOAL_TOLERANCE_M of the goal: reached; a hair further or faster: not."""
    cases = [
        (GOAL_TOLERANCE_M * (1 - REL), 0.0, True),
        (GOAL_TOLERANCE_M * (1 + REL), 0.0, False),
        (0.0, REST_SPEED_MPS, True),
        (0.0, REST_SPEED_MPS * (1 + REL), False),
    ]
    for offset, speed, reached in cases:
        x = np.zeros(12)
        x[0:3] = np.add(GOAL, [offset, 0.0, 0.0])
        x[3] = speed
        sup = Supervisor(scene())
        sup.on_state(UavState("uav1", 0.0, x))
        assert sup.summary()["uavs"]["uav1"]["reached"] is reached, (offset, speed)


def test_crossing_speed_threshold_of_the_rule():
    """An obstacle crossing the path at MIN_CROSSING_SPEED_MPS (0.2 m/s, perpendicular) is
    passed behind; a hair slower, on the UAV's own side."""
    ob = Obstacle.from_spec(ObstacleSpec("o", "sphere", radius_m=1.0, position_m=(0, 0, 0)))
    rule = dict(
        safety_radius_m=S,
        margin_m=0.5,
        dt_s=1.0,
        bounds_min_m=np.full(3, -100.0),
        bounds_max_m=np.full(3, 100.0),
    )
    for vy, label in ((0.2, "behind"), (0.2 * (1 - REL), "own side")):
        c = Conflict(
            0.0, 0, "o", -1.0, np.array([0, 0, 0.4]), np.array([1.0, 0, 0]), np.zeros(3),
            np.array([0.0, vy, 0.0]),
        )  # fmt: skip
        assert candidate_goals(c, ob, **rule)[0].label.startswith(label), vy


# =============================================================================================
# Non-finite time on the wire and in the messages.
def test_a_tick_with_infinite_time_is_refused_by_the_decoder():
    for t, ok in ((0.0, True), (1.7976931348623157e308, True), (math.inf, False)):
        payload = msgpack.packb(
            {"v": wire.SCHEMA_VERSION, "type": "Tick", "body": {"step": 1, "sim_time_s": t}}
        )
        if ok:
            assert wire.decode(payload).sim_time_s == t
        else:
            with pytest.raises(wire.WireError, match="must be finite") as info:
                wire.decode(payload)
            assert info.value.field == "Tick.sim_time_s"
    with pytest.raises(wire.WireError, match="must be finite"):
        wire.decode(wire.encode(wire.Tick(step=1, sim_time_s=math.inf)))


def test_a_state_with_infinite_time_is_refused():
    with pytest.raises(MessageError) as info:
        UavState("uav1", math.inf, state_with(0, START[0]))
    assert info.value.field == "UavState.sim_time_s"


# =============================================================================================
# Conflicts the checks must find, and report right.
def world_and_scene(obstacles, lo=(-100.0,) * 3, hi=(100.0,) * 3):
    """The product's World and the oracle's Scene, both from the same scenario data."""
    specs = [ObstacleSpec(**o) for o in obstacles]
    world = World(tuple(Obstacle.from_spec(o) for o in specs), lo, hi)
    return world, oracle.Scene(
        tuple(oracle.body_from_spec(o) for o in specs), np.array(lo), np.array(hi)
    )


def assert_conflict_is_real(chk, times, pos, scene_, required_m=S):
    """The reported conflict: its clearance is the clearance of that obstacle at the reported
    time and place (a point evaluation by the oracle, exact to round-off) and below the
    required clearance, inside its step, and no segment before its step is certainly below
    the required clearance (by the oracle)."""
    c = chk.conflict
    assert c.clearance_m < required_m
    clr = oracle.clearance(times, pos, scene_)
    assert not clr.below(required_m)[0][: c.step].any()
    assert times[c.step] - 1e-12 <= c.sim_time_s <= times[c.step + 1] + 1e-12
    assert np.allclose(c.uav_position_m, oracle.path_at(times, pos, c.sim_time_s), atol=1e-9)
    target = next((b for b in scene_.bodies if b.id == c.obstacle_id), c.obstacle_id)
    at = oracle.clearance_at(c.sim_time_s, c.uav_position_m, target, scene_)
    assert at == pytest.approx(c.clearance_m, abs=oracle.FLOAT_M)


def test_a_waypoint_obstacle_turning_onto_the_path_between_samples():
    """The ball turns at t = 0.5 s, mid-segment, onto the UAV's path and back: at both samples
    it is 6 m away, at 0.5 s it sits on the UAV. A check that does not split the segment at
    the waypoint time sees it 6 m away all along."""
    ball = dict(
        id="turner",
        shape="sphere",
        radius_m=0.5,
        waypoints=((0.0, 2.0, 6.0, 5.0), (0.5, 2.0, 0.0, 5.0), (1.0, 2.0, 6.0, 5.0)),
    )
    world, sc = world_and_scene([ball])
    times, pos = np.array([0.0, 1.0]), np.array([[0.0, 0.0, 5.0], [4.0, 0.0, 5.0]])
    clr = oracle.clearance(times, pos, sc)
    assert_brackets(clr, -0.5, "turner")
    chk = world.check(times, pos, S)
    assert clr.min_lower_m - oracle.FLOAT_M <= chk.min_clearance_m <= clr.min_sampled_m + 1e-9
    assert not chk.safe and chk.conflict.obstacle_id == "turner"
    assert chk.conflict.sim_time_s == pytest.approx(0.5, abs=1e-9)
    assert_conflict_is_real(chk, times, pos, sc)


def test_a_plan_crossed_by_a_waypoint_obstacle_between_samples_is_refused(straight):
    """The same in a plan: the obstacle comes onto the plan at t = 4.5 s, between the samples
    at 4 and 5 s, where it is 6 m to the side."""
    mid = oracle.path_at(straight.times_s, straight.positions_m, 4.5)
    far = mid + 6.0 * side()
    turner = {
        "id": "turner",
        "shape": "sphere",
        "radius_m": 0.5,
        "waypoints": [[4.0, *far], [4.5, *mid], [5.0, *far]],
    }
    sc = scene([turner])
    times, pos = with_tail(straight.times_s, straight.positions_m)
    clr = oracle.clearance(times, pos, oracle.scene_from_scenario(sc))
    surely, _ = clr.below(S)
    assert np.flatnonzero(surely[:, clr.column("turner")]).tolist() == [4]
    sup, _ = tick0(sc)
    verdict = sup.review(straight)
    assert verdict.decision != "approved"
    assert verdict.conflict.obstacle_id == "turner"
    assert 4.0 < verdict.conflict.sim_time_s < 5.0


def swerver(straight, known_from_s=0.0) -> dict:
    """A ball 6 m beside the straight plan's point at t = 6.5 s, at rest, that from t = 3 s
    accelerates towards the plan at 1.5 m/s^2 for 2 s and brakes for 2 s: 6 m across, at
    rest on the plan's line at t = 7 s (at 6.5 s 0.19 m short of it). Seen at t = 0 at rest
    and far: a constant-velocity prediction would pass the plan."""
    mid = oracle.path_at(straight.times_s, straight.positions_m, 6.5)
    n = side()
    rows = [[0.0, 0, 0, 0], [3.0, *(-1.5 * n)], [5.0, *(1.5 * n)], [7.0, 0, 0, 0]]
    return sphere("swerver", mid + 6.0 * n, 0.5, accel_mps2=rows, known_from_s=known_from_s)


def test_a_plan_an_accelerating_obstacle_swerves_into_is_refused(straight):
    """The oracle finds the straight plan certainly below the safety radius around 6.5 s, and
    clear of the ball's prediction at its initial velocity (at rest 6 m away); the supervisor
    refuses the plan, with the conflict in that step and the ball's velocity at the conflict
    time (the intermediate-goal rule reads it), not the one at t = 0."""
    sc = scene([swerver(straight)])
    world = oracle.scene_from_scenario(sc)
    times, pos = with_tail(straight.times_s, straight.positions_m)
    clr = oracle.clearance(times, pos, world)
    assert clr.below(S)[0][6, clr.column("swerver")]
    still = oracle.Body("still", oracle.linear(swerver(straight)["position_m"]), oracle.Sphere(0.5))
    assert oracle.clearance(times, pos, lone(still)).min_lower_m > 4.0
    sup, _ = tick0(sc)
    verdict = sup.review(straight)
    assert verdict.decision != "approved"
    c = verdict.conflict
    assert c.obstacle_id == "swerver" and 5.0 <= c.sim_time_s <= 7.0
    ball = world.bodies[0].motion
    np.testing.assert_allclose(c.obstacle_velocity_mps, ball.velocity_at(c.sim_time_s), atol=1e-9)
    assert np.linalg.norm(c.obstacle_velocity_mps) > 0.1  # moving then, at rest at t = 0
    at = oracle.clearance_at(c.sim_time_s, c.uav_position_m, world.bodies[0])
    assert c.clearance_m <= at + oracle.FLOAT_M  # a lower bound (gcu/world.py), below S
    assert c.clearance_m < S


def test_an_approved_flight_an_accelerating_obstacle_would_hit_is_replanned(straight):
    """The GCU learns of the swerving ball at t = 2 s, after approving the straight plan: the
    re-check at t = 2 s finds the conflict ahead (before the ball has started to move) and
    asks the UAV for a new plan; the run ends at the goal, clear of it by the oracle."""
    sc = scene([swerver(straight, known_from_s=2.0)])
    sup, agents = tick0(sc)
    a = agents["uav1"]
    assert a.on_verdict(sup.review(a.propose())) is None  # approved: the ball is not known yet
    for step in (1, 2):
        a.advance(float(step))
        sup.on_state(a.state_report(float(step)))
        verdicts = sup.monitor(float(step))
        assert (verdicts != []) == (step == 2), step
    assert verdicts[0].decision != "approved" and verdicts[0].conflict.obstacle_id == "swerver"
    res = run_scenario(sc)
    u = res.summary["uavs"]["uav1"]
    assert res.summary["ok"] and u["replans"] >= 1
    flown = np.array(u["flown"])
    clr = oracle.clearance(flown[:, 0], flown[:, 1:4], oracle.scene_from_scenario(sc))
    assert clr.min_lower_m >= S


@pytest.mark.parametrize("layout", ["one-interval", "two-steps"])
def test_of_two_conflicts_the_earliest_is_reported_not_the_deepest(layout):
    """A grazes the path early (clearance 0.2 m at x = 3), B is hit deep later (-1.5 m at
    x = 7): the first conflict is A's, whether both lie in one interval or in two steps."""
    a = dict(id="a", shape="sphere", radius_m=0.5, position_m=(3.0, 0.7, 0.0))
    b = dict(id="b", shape="sphere", radius_m=1.5, position_m=(7.0, 0.0, 0.0))
    world, sc = world_and_scene([b, a])  # B first in the columns too
    if layout == "one-interval":
        times, pos = np.array([0.0, 1.0]), np.array([[0.0, 0, 0], [10.0, 0, 0]])
    else:
        times, pos = np.array([0.0, 0.5, 1.0]), np.array([[0.0, 0, 0], [5, 0, 0], [10.0, 0, 0]])
    clr = oracle.clearance(times, pos, sc)
    assert_brackets(clr, 0.2, "a")
    assert_brackets(clr, -1.5, "b")
    chk = world.check(times, pos, S)
    c = chk.conflict
    assert c.obstacle_id == "a"
    assert c.sim_time_s == pytest.approx(0.3, abs=1e-9)
    assert c.clearance_m == pytest.approx(0.2, abs=1e-9)
    assert chk.min_clearance_m == pytest.approx(-1.5, abs=1e-9)
    assert_conflict_is_real(chk, times, pos, sc)


@pytest.mark.parametrize(
    ("pos", "face", "t_min", "clear"),
    [
        ([[5, 5, 2.0], [5, 5, 0.8], [5, 5, 0.2]], "bounds:z_min", 2.0, 0.2),  # least at the end
        ([[5, 5, 0.3], [5, 5, 2.0], [5, 5, 4.0]], "bounds:z_min", 0.0, 0.3),  # at the start
        ([[5, 9.0, 5], [5, 9.9, 5], [5, 9.0, 5]], "bounds:y_max", 1.0, 0.1),  # at the turn
    ],
)
def test_a_bound_face_conflict_is_reported_where_the_face_is_nearest(pos, face, t_min, clear):
    world, sc = world_and_scene([], lo=(0.0,) * 3, hi=(10.0,) * 3)
    times, pos = np.array([0.0, 1.0, 2.0]), np.array(pos, float)
    chk = world.check(times, pos, S)
    c = chk.conflict
    assert c.obstacle_id == face
    assert c.sim_time_s == pytest.approx(t_min, abs=1e-12)
    assert c.clearance_m == pytest.approx(clear, abs=1e-12)
    assert_conflict_is_real(chk, times, pos, sc)


def test_random_conflicts_are_real_and_first():
    """Seeded random paths through a world with moving spheres, a yawed box and waypoint
    obstacles turning between samples: the world's minimum lies in the oracle's interval,
    and its conflict is real (`assert_conflict_is_real`)."""
    rng = np.random.default_rng(13)
    for _ in range(12):  # bounded
        obstacles = [
            dict(
                id="s",
                shape="sphere",
                radius_m=1.0,
                position_m=tuple(rng.uniform(0, 10, 3)),
                velocity_mps=tuple(rng.normal(size=3)),
            ),
            dict(
                id="b",
                shape="box",
                size_m=tuple(rng.uniform(0.5, 3, 3)),
                yaw_rad=float(rng.uniform(-3, 3)),
                position_m=tuple(rng.uniform(0, 10, 3)),
            ),
            dict(
                id="w",
                shape="sphere",
                radius_m=0.8,
                waypoints=tuple(
                    (float(t), *map(float, rng.uniform(0, 10, 3)))
                    for t in np.sort(rng.uniform(0, 6, 5))
                ),
            ),
        ]
        world, sc = world_and_scene(obstacles, lo=(-2.0,) * 3, hi=(12.0,) * 3)
        times = np.arange(7.0)
        pos = rng.uniform(0, 10, size=(7, 3))
        clr = oracle.clearance(times, pos, sc)
        chk = world.check(times, pos, S)
        assert clr.min_lower_m - oracle.FLOAT_M <= chk.min_clearance_m
        assert chk.min_clearance_m <= clr.min_sampled_m + oracle.FLOAT_M
        surely, maybe = clr.below(S)
        if chk.conflict is None:
            assert not surely.any()
            continue
        assert_conflict_is_real(chk, times, pos, sc)
        assert maybe[chk.conflict.step].any()


def test_a_uav_at_rest_after_its_plan_is_checked_there(straight):
    """A ball crosses the goal at t = 14 s, 4 s after the plan ends there: the plan alone is
    clear (7 m at its end), the hover tail (10 s at the goal) is not, so the plan is refused."""
    n = side()
    comer = sphere("comer", np.array(GOAL) - 28.0 * n, 1.0, 2.0 * n)  # at the goal at t = 14
    sc = scene([comer])
    world = oracle.scene_from_scenario(sc)
    alone = oracle.clearance(straight.times_s, straight.positions_m, world)
    assert alone.lower_m[:, alone.column("comer")].min() >= 7.0 - oracle.DEFAULT_TOL_M
    tail = oracle.clearance(*with_tail(straight.times_s, straight.positions_m), world)
    surely, _ = tail.below(S)
    assert surely[-1, tail.column("comer")]  # in the tail segment, [10, 20] s
    sup, _ = tick0(sc)
    verdict = sup.review(straight)
    assert verdict.decision != "approved"
    assert verdict.conflict.obstacle_id == "comer"
    assert verdict.conflict.sim_time_s == pytest.approx(14.0, abs=1e-6)


@pytest.mark.parametrize("sign", [-1.0, 1.0], ids=["below", "above"])
def test_the_hover_tail_is_checked_to_its_end(straight, sign):
    """The tail is hold_horizon_s (10 s) long: a ball closing in on the hovering UAV at
    2 m/s, perpendicular to the path, is at clearance s + sign EPS_M exactly at its end,
    t = 20 s (farther before: clearance (t_c - t) 2 - R): refused below, approved above."""
    end = straight.positions_m[-1]
    n, w, r = side(), 2.0, 1.0
    t_c = 20.0 + (S + sign * EPS_M + r) / w  # when the ball's centre would reach the UAV
    sc = scene([sphere("closer", end + t_c * w * n, r, -w * n)])
    world = oracle.scene_from_scenario(sc)
    clr = oracle.clearance(*with_tail(straight.times_s, straight.positions_m), world)
    assert_brackets(clr, S + sign * EPS_M, "closer")
    j = clr.column("closer")
    assert clr.lower_m[:-1, j].min() > 20.0  # the plan itself: far from it
    sup, _ = tick0(sc)
    verdict = sup.review(straight)
    if sign < 0:
        assert verdict.decision != "approved" and verdict.conflict.obstacle_id == "closer"
        assert verdict.conflict.sim_time_s == pytest.approx(20.0, abs=1e-9)
    else:
        assert verdict.decision == "approved" and verdict.safe


def test_monitoring_checks_the_current_step(straight):
    """An obstacle the GCU learns of at t = 5 s sits on the approved plan mid-way through the
    step [5, 6] s. The re-check at t = 5 must find it: from t = 6 s on the plan is clear."""
    k = 5
    mid = oracle.path_at(straight.times_s, straight.positions_m, k + 0.5)
    sc = scene([sphere("late", mid, 0.3, known_from_s=float(k))])
    world = oracle.scene_from_scenario(sc)
    times, pos = with_tail(straight.times_s, straight.positions_m)
    now = oracle.clearance(times[k:], pos[k:], world)
    assert now.below(S)[0][0, now.column("late")]  # certainly below in [5, 6]
    later = oracle.clearance(times[k + 1 :], pos[k + 1 :], world)
    assert later.min_lower_m >= S  # certainly clear from 6 s on
    sup, agents = tick0(sc)
    a = agents["uav1"]
    assert a.on_verdict(sup.review(a.propose())) is None  # approved: `late` not known yet
    for step in range(1, k + 1):  # bounded: k ticks
        a.advance(float(step))
        sup.on_state(a.state_report(float(step)))
        verdicts = sup.monitor(float(step))
        assert (verdicts != []) == (step == k), step
    assert verdicts[0].conflict.obstacle_id == "late"
    assert k <= verdicts[0].conflict.sim_time_s <= k + 1


def test_route_ranking_demands_the_prediction_margin():
    """Routes count as predicted safe only with clearance >= required + margin / 2 (0.25 m)
    in the prediction. The first route the rule prefers around the ball is given a second
    obstacle that its prediction passes at s + 0.125 m: it must drop out of the predicted-safe
    routes, so the GCU's first suggestion changes; every route still ranked predicted-safe
    clears s + 0.25 m by the oracle."""
    sup0, _ = tick0(scene())
    plan0 = sup0.response.leg(np.r_[START, np.zeros(9)], np.array(GOAL))[:, 0:3]
    mid = plan0[5]
    vel = np.array([0.5, -0.5, 0.0])
    ball = sphere("ball", mid - 5.0 * vel, 1.5, vel)  # on the straight path at t = 5 s

    def first_routes(sc):
        sup, agents = tick0(sc)
        verdict = sup.review(agents["uav1"].propose())
        u = sup._uavs["uav1"]
        routes = sup._search_routes(u, np.zeros((0, 3)), 0, verdict.conflict)
        return sup, u, verdict, routes

    def predicted(sup, u, goals):
        pos = sup.response.chain(u.state, goals[None], u.goal_m)[0]
        return with_tail(np.arange(len(pos), dtype=float), pos)

    sup, u, verdict, routes = first_routes(scene([ball]))
    first = routes[0]
    assert first.tier == 0 and np.allclose(verdict.intermediate_goals_m, first.goals)
    times, pos = predicted(sup, u, first.goals)
    # The second obstacle: off the second leg, away from the straight path, at s + 0.125 m
    # from the prediction (exact: its distance to the static polyline minus its radius).
    q = pos[14]
    d0, near = oracle.nearest_on_polyline(q, plan0)
    centre = q + 2.5 * (q - near) / d0
    dist, _ = oracle.nearest_on_polyline(centre, pos)
    extra = sphere("near", centre, dist - (S + 0.125))
    sc = scene([ball, extra])
    world = oracle.scene_from_scenario(sc)
    clr = oracle.clearance(times, pos, world)
    assert_brackets(clr, S + 0.125, "near")
    straight_clr = oracle.clearance(*with_tail(np.arange(11.0), plan0), world)
    assert straight_clr.lower_m[:, straight_clr.column("near")].min() > 2.0  # not its conflict

    sup, u, verdict, routes = first_routes(sc)
    assert verdict.conflict.obstacle_id == "ball"
    assert not np.allclose(verdict.intermediate_goals_m, first.goals)
    assert all(r.tier > 0 for r in routes if np.allclose(r.goals, first.goals))
    # With room for every route (max_attempts 40): the first one is still there, predicted
    # safe without the margin but not with it, ranked after every route safe with it.
    sup, u, verdict, routes = first_routes(scene([ball, extra], max_attempts=40))
    near = [r for r in routes if np.allclose(r.goals, first.goals)]
    assert near and all(r.tier == 1 for r in near)
    tiers = [r.tier for r in routes]
    assert tiers == sorted(tiers) and 0 in tiers
    for a, b in zip(routes, routes[1:], strict=False):  # within a tier: the module doc's order
        if a.tier == b.tier == 0:
            assert (len(a.goals), a.ranks) <= (len(b.goals), b.ranks)
        elif a.tier == b.tier == 1:
            assert a.min_clearance_m >= b.min_clearance_m
        elif a.tier == b.tier == 2:
            assert a.first_conflict_s >= b.first_conflict_s
    for r in routes:  # bounded: at most max_attempts routes
        if r.tier == 0:
            clr = oracle.clearance(*predicted(sup, u, r.goals), world)
            assert clr.min_sampled_m >= S + CHECK_EPS_M + 0.25, r.labels


def test_collision_episodes_of_a_flight_through_two_obstacles():
    """With the GCU off the UAV flies straight through two balls, each over several steps:
    exactly two collision episodes (by the summary and by the oracle), not one per unsafe
    segment."""
    sup0, _ = tick0(scene())
    path = sup0.response.leg(np.r_[START, np.zeros(9)], np.array(GOAL))[:, 0:3]
    # path[4], not path[3]: path[3] is 0.76 m from the start, inside the ball at t = 0
    sc = scene([sphere("one", path[4], 1.5), sphere("two", path[7], 1.5)], enabled=False)
    summary = run_scenario(sc).summary
    u = summary["uavs"]["uav1"]
    clr = oracle.flown_clearance(summary, sc, "uav1")
    surely, _ = clr.below(S)
    assert surely[:, clr.column("one")].sum() >= 2 and surely[:, clr.column("two")].sum() >= 2
    assert clr.episodes(S) == (2, 2)
    assert u["collisions"] == 2
