"""The GCU's logic (`dcuav.gcu.supervisor`), the UAV agent (`dcuav.uav.agent`) and their
messages."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import safety_oracle as oracle

from dcuav.common.domain.messages import (
    MESSAGE_TYPES,
    Conflict,
    MessageError,
    PlanProposal,
    UavState,
    Verdict,
    to_plain,
)
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.response import ResponseModel
from dcuav.gcu.sim import NegotiationError, _Agents, fly, max_rounds, run_scenario
from dcuav.gcu.supervisor import Supervisor, candidate_goals
from dcuav.gcu.world import Motion, Obstacle
from dcuav.uav.agent import UavAgent
from dcuav.uav.planner import plan


def scene(obstacles=(), uavs=None, duration_s=60.0, **gcu) -> Scenario:
    uavs = uavs or [{"id": "uav1", "start_m": [5, 5, 5], "goal_m": [25, 25, 10]}]
    return Scenario.from_dict(
        {
            "scenario": {
                "name": "t",
                "steps": 10,
                "dt_s": 1.0,
                "params": "paper",
                "duration_s": duration_s,
                "safety_radius_m": 0.5,
            },
            "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [40, 40, 25]},
            "gcu": gcu,
            "uav": uavs,
            "obstacle": list(obstacles),
        }
    )


def sphere(oid, pos, r=1.5, vel=(0, 0, 0), **kw):
    return {
        "id": oid,
        "shape": "sphere",
        "radius_m": r,
        "position_m": list(pos),
        "velocity_mps": list(vel),
        **kw,
    }


def plan_with_tail(p, hold_s=10.0):
    """A plan's path and its hover tail, as the supervisor checks it (its module doc)."""
    return (
        np.append(p.times_s, p.times_s[-1] + hold_s),
        np.vstack([p.positions_m, p.positions_m[-1:]]),
    )


def assert_flown_safe(summary: dict, sc: Scenario) -> None:
    """Judged by the independent oracle (tests/safety_oracle.py): no sample of any flown path
    comes closer than the safety radius (a sample below it would prove a violation), the
    certified lower bound is within the oracle's bound (<= 1e-3 m) of it, no collision
    episode, and the summary's own figures agree with the oracle's."""
    s = sc.safety_radius_m
    for uid, u in summary["uavs"].items():
        clr = oracle.flown_clearance(summary, sc, uid)
        assert clr.min_sampled_m >= s, (uid, clr.closest_id)
        assert clr.min_lower_m >= s - clr.max_bound_m - oracle.FLOAT_M
        assert clr.episodes(s) == (0, 0) and u["collisions"] == 0
        assert clr.min_lower_m - oracle.FLOAT_M <= u["min_clearance_m"]
        assert u["min_clearance_m"] <= clr.min_sampled_m + oracle.FLOAT_M


def tick0(sc: Scenario):
    sup = Supervisor(sc)
    agents = {u: UavAgent(sc, u) for u in sorted(sc.uav_ids)}
    for a in agents.values():
        sup.on_state(a.state_report(0.0))
    return sup, agents


# ---------------------------------------------------------------------------------------------
def test_a_safe_plan_is_approved_as_proposed():
    sup, agents = tick0(scene())
    a = agents["uav1"]
    p = a.propose()
    v = sup.review(p)
    assert v.decision == "approved" and v.safe and v.plan_id == p.plan_id
    assert v.min_clearance_m >= 0.5
    clr = oracle.clearance(*plan_with_tail(p), oracle.scene_from_scenario(sup.scenario))
    assert clr.min_lower_m >= 0.5  # proven by the oracle: free space, 5 m from the floor
    assert a.on_verdict(v) is None
    assert a.approved is p


def test_a_conflict_gets_an_intermediate_goal_and_the_replan_is_safe():
    straight = plan([5, 5, 5], [25, 25, 10])
    mid = straight.states[5, 0:3]
    vel = np.array([0.5, -0.5, 0.0])
    sup, agents = tick0(
        scene([sphere("ball", mid - 5.0 * vel, vel=vel.tolist())])
    )  # there at t = 5
    a = agents["uav1"]
    v = sup.review(a.propose())
    assert v.decision == "intermediate_goals"
    assert v.conflict is not None and v.conflict.obstacle_id == "ball"
    assert v.conflict.clearance_m < 0.5
    assert v.intermediate_goals_m.shape == (1, 3)
    p = a.on_verdict(v)
    assert p.intermediate_goals_m.tolist() == v.intermediate_goals_m.tolist()
    assert p.leg_ends == (10, 20) and p.states.shape == (21, 12)
    v2 = sup.review(p)
    assert v2.decision == "approved" and v2.safe
    # The approved flight, checked independently (the oracle, not the GCU's own world), keeps
    # the safety radius all along: the certified lower bound is >= 0.5 m, a proof.
    clr = oracle.clearance(*plan_with_tail(p), oracle.scene_from_scenario(sup.scenario))
    assert clr.min_lower_m >= 0.5


def _conflict(p, v, c, uav_v, vo=(0, 0, 0), oid="o"):
    return Conflict(
        0.0,
        0,
        oid,
        -1.0,
        np.array(p, float),
        np.array(uav_v, float),
        np.array(c, float),
        np.array(vo, float),
    )


RULE = dict(
    safety_radius_m=0.5,
    margin_m=0.5,
    dt_s=1.0,
    bounds_min_m=np.zeros(3) - 100,
    bounds_max_m=np.zeros(3) + 100,
)


def test_rule_passes_behind_a_crossing_obstacle():
    """Speed: an obstacle crossing the path (+y across a +x path) -> first goal on its -y side,
    at its extent + safety radius + margin + the distance it covers in one step."""
    ob = Obstacle.sphere("o", 2.0, Motion.path([0.0], [np.zeros(3)]))
    c = _conflict([0, 0.3, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0], vo=[0, 3.0, 0])
    cands = candidate_goals(c, ob, **RULE)
    first = cands[0]
    assert first.label.startswith("behind")
    assert np.allclose(first.point_m, [0, -(2.0 + 0.5 + 0.5 + 3.0), 0])
    assert [k.rank for k in cands] == list(range(len(cands)))


def test_rule_keeps_to_the_uav_side_of_a_static_obstacle():
    ob = Obstacle.sphere("o", 1.0, Motion.path([0.0], [np.zeros(3)]))
    c = _conflict([0, 0, 0.4], [1, 0, 0], [0, 0, 0], [2, 0, 0])
    first = candidate_goals(c, ob, **RULE)[0]
    assert first.label.startswith("own side")
    assert np.allclose(first.point_m, [0, 0, 1.0 + 0.5 + 0.5])


def test_rule_goes_round_the_narrow_side_of_a_box_head_on():
    """Orientation: head-on through the centre of a wall 10 m wide (y) and 2 m tall (z)
    -> over or under it (the thin way), at its half height + safety + margin."""
    ob = Obstacle.box("wall", [0.5, 10.0, 2.0], Motion.path([0.0], [np.zeros(3)]))
    c = _conflict([0, 0, 0], [1, 0, 0], [0, 0, 0], [3, 0, 0])
    first = candidate_goals(c, ob, **RULE)[0]
    assert first.label.startswith("narrow side")
    assert np.isclose(abs(first.point_m[2]), 1.0 + 0.5 + 0.5) and np.isclose(first.point_m[1], 0)
    yawed = Obstacle.box(
        "wall", [0.5, 10.0, 2.0], Motion.path([0.0], [np.zeros(3)]), yaw_rad=np.pi / 2
    )
    c2 = _conflict([0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 3, 0])
    assert candidate_goals(c2, yawed, **RULE)[0].label.startswith("narrow side")


def test_rule_keeps_goals_inside_the_bounds():
    ob = Obstacle.sphere("o", 3.0, Motion.path([0.0], [[1, 5, 5]]))
    c = _conflict([1, 5, 5.5], [0, 1, 0], [1, 5, 5], [0, 1, 0])
    rule = dict(RULE, bounds_min_m=np.zeros(3), bounds_max_m=np.full(3, 10.0))
    for cand in candidate_goals(c, ob, **rule):
        assert np.all(cand.point_m >= 1.0) and np.all(cand.point_m <= 9.0)


def test_hold_fallback_is_checked_when_the_goal_is_blocked():
    """The goal inside a static obstacle: no route can be safe, so the GCU holds the UAV, and
    the hold is itself checked; nothing unsafe is flown, and every tick is bounded."""
    sc = scene([sphere("blocker", [25, 25, 10], r=3.0)], duration_s=6.0)
    res = run_scenario(sc)
    kinds = [e["kind"] for e in res.events]
    assert "hold" in kinds and "approved" in kinds
    u = res.summary["uavs"]["uav1"]
    assert not u["reached"] and not res.summary["ok"]
    assert u["collisions"] == 0 and u["min_clearance_m"] >= 0.5
    assert_flown_safe(res.summary, sc)
    assert np.allclose([row[1:] for row in u["flown"]], [5.0, 5.0, 5.0], atol=1e-9)  # held


def test_an_unsafe_hold_is_replaced_by_a_retreat():
    """Holding in place would be hit (a ball comes through the start at t = 15 s): the GCU
    retreats the UAV instead, and what it flies keeps the safety radius."""
    sc = scene(
        [
            sphere("blocker", [25, 25, 10], r=3.0),
            sphere("comer", [5, 20, 5], r=1.0, vel=(0, -1.0, 0)),
        ],
        duration_s=30.0,
    )
    stay = oracle.clearance([0.0, 30.0], [[5, 5, 5], [5, 5, 5]], oracle.scene_from_scenario(sc))
    assert stay.below(0.5)[0][0, stay.column("comer")]  # hovering at the start: certainly hit
    assert stay.closest_id == "comer"
    res = run_scenario(sc)
    u = res.summary["uavs"]["uav1"]
    assert u["min_clearance_m"] >= 0.5 and u["collisions"] == 0
    assert_flown_safe(res.summary, sc)
    assert any(np.linalg.norm(np.subtract(row[1:], [5, 5, 5])) > 1.0 for row in u["flown"])
    assert any(e["kind"] == "hold" and "hold here" not in e["text"] for e in res.events)


def test_monitoring_reacts_to_an_obstacle_the_gcu_learns_of_later():
    sc = Scenario.load("case2")
    sup, agents = tick0(sc)
    a = agents["uav1"]
    msg = a.propose()
    for _ in range(20):
        if msg is None:
            break
        msg = a.on_verdict(sup.review(msg))
    assert a.approved is not None
    first = a.approved
    verdicts = []
    for k in range(1, 8):
        a.advance(float(k))
        sup.on_state(a.state_report(float(k)))
        verdicts = sup.monitor(float(k))
        if verdicts:
            break
    assert k == 4  # ball2 is known from t = 4 s
    (v,) = verdicts
    assert v.decision == "intermediate_goals" and v.conflict.obstacle_id == "ball2"
    assert v.plan_id == first.plan_id
    # The remaining intermediate goal is kept and a second one added after it.
    assert np.allclose(v.intermediate_goals_m[0], first.intermediate_goals_m[0])
    p = a.on_verdict(v)
    assert np.allclose(p.states[0], a.state)  # planned from the current full (moving) state
    assert np.linalg.norm(a.state[3:6]) > 0
    assert sup.review(p).decision == "approved"


def test_deconfliction_keeps_uav_centres_two_safety_radii_apart():
    uavs = [
        {"id": "a", "start_m": [5, 20, 10], "goal_m": [35, 20, 10]},
        {"id": "b", "start_m": [35, 21.2, 10], "goal_m": [5, 18.8, 10.3]},  # 0.15 m apart mid-way
    ]
    sc = scene(uavs=uavs)
    off = run_scenario(sc, gcu_enabled=False).summary
    assert off["uavs"]["a"]["min_clearance_m"] < 0.5  # head-on: they would meet
    head_on = oracle.flown_clearance(off, sc, "a")
    assert head_on.min_sampled_m < 0.5 and head_on.closest_id == "uav:b"  # proven, by the oracle
    res = run_scenario(sc)
    assert res.ok
    assert_flown_safe(res.summary, sc)
    fa = np.array(res.summary["uavs"]["a"]["flown"])
    fb = np.array(res.summary["uavs"]["b"]["flown"])
    n = min(len(fa), len(fb))
    assert np.all(np.linalg.norm(fa[:n, 1:] - fb[:n, 1:], axis=1) >= 1.0)
    assert any("uav:a" in e["text"] for e in res.events if e["uav"] == "b")


def test_the_gcu_switched_off_approves_everything_unchecked():
    straight = plan([5, 5, 5], [25, 25, 10])
    sc = scene([sphere("ball", straight.states[5, 0:3])])
    sup = Supervisor(sc, enabled=False)
    a = UavAgent(sc, "uav1")
    sup.on_state(a.state_report(0.0))
    v = sup.review(a.propose())
    assert v.decision == "approved" and "disabled" in v.reason
    assert sup.monitor(0.0) == []


def test_stale_or_foreign_proposals_are_not_approved():
    sup, agents = tick0(scene())
    p = agents["uav1"].propose()
    moved = dataclasses.replace(p, states=p.states + np.r_[1.0, np.zeros(11)])
    v = sup.review(moved)
    assert v.decision != "approved"
    with pytest.raises(ValueError, match="unknown uav_id"):
        sup.review(dataclasses.replace(p, uav_id="ghost"))


def test_negotiations_are_bounded_by_the_attempt_limits():
    """max_attempts = 1, max_hold_attempts = 1: any tick ends within 4 rounds."""
    sc = scene(
        [sphere("blocker", [25, 25, 10], r=3.0)],
        duration_s=3.0,
        max_attempts=1,
        max_hold_attempts=1,
    )
    res = run_scenario(sc)
    per_tick = {}
    for e in res.events:
        if e["kind"] in ("rejected", "approved"):
            per_tick[e["sim_time_s"]] = per_tick.get(e["sim_time_s"], 0) + 1
    assert max(per_tick.values()) <= 4


def test_fly_stops_when_the_link_says_so():
    sc = scene(duration_s=60.0)
    sup = Supervisor(sc)
    link = _Agents(sc, sup, None, None)
    ends = []
    link.end_tick = lambda k, t, end=link.end_tick: ends.append(k) or (end(k, t) and k < 3)
    flight = fly(sc, sup, link)
    assert flight.reason is None and flight.ticks == 3 and ends == [0, 1, 2, 3]


def test_fly_bounds_a_negotiation_that_never_settles():
    """A UAV that answers every verdict, approval included, with another proposal."""
    sc = scene(duration_s=10.0)
    sup = Supervisor(sc)
    link = _Agents(sc, sup, None, None)
    agent = link.agents["uav1"]
    first = agent.propose()
    link.turns = lambda k, r, verdicts: {u: dataclasses.replace(first, plan_id=r) for u in verdicts}
    with pytest.raises(NegotiationError, match=f"exceeded {max_rounds(sc)} rounds"):
        fly(sc, sup, link)


def test_runs_are_deterministic():
    sc = Scenario.load("crossing")
    assert run_scenario(sc).summary == run_scenario(sc).summary


def test_response_model_predicts_the_planner():
    """The GCU's LQ prediction of the DC planner (rest to rest) matches its states.

    Measured max position error on these two legs: 7.8e-7 m and 5.3e-7 m (the planner stops
    at its residual tolerance, the model is the planner's own LQ problem solved exactly). The
    bound 1e-5 m is that with a margin of more than 10x for BLAS and solver round-off; a
    model drifting from the planner (e.g. other params) is off by metres and fails it.
    """
    rm = ResponseModel(10, 1.0, "paper")
    for start, goal in (([5, 7, 2], [10, 33, 45]), ([20, 5, 10], [3, 30, 4])):
        predicted = rm.leg(np.r_[start, np.zeros(9)], np.array(goal, float))[:, 0:3]
        actual = plan(start, goal).states[:, 0:3]
        assert np.max(np.abs(predicted - actual)) < 1e-5


# ---------------------------------------------------------------------------------------------
# What is refused (module doc of dcuav.gcu.supervisor)
def test_a_hold_refused_as_invalid_is_never_approved():
    """The goal is blocked, so the GCU asks for holds; every hold proposed is a real plan
    marked not converged. None may be approved (not even as "the best unsafe hold"): the
    negotiation ends in "continue"."""
    sc = scene([sphere("blocker", [25, 25, 10], r=3.0)], duration_s=6.0)
    sup, agents = tick0(sc)
    a = agents["uav1"]
    msg, verdicts, holds = a.propose(), [], 0
    for _ in range(40):
        if msg is None:
            break
        if msg.purpose == "hold":
            holds += 1
            msg = dataclasses.replace(msg, converged=False)
        v = sup.review(msg)
        verdicts.append(v)
        msg = a.on_verdict(v)
    assert holds >= 1
    assert verdicts[-1].decision == "continue"
    assert not any(v.decision == "approved" for v in verdicts), [v.reason for v in verdicts]
    assert a.approved is None


def _straight(sc=None):
    sup, agents = tick0(sc or scene())
    return sup, agents["uav1"].propose()


def _edit_states(p, row, cols, value):
    states = np.array(p.states)
    states[row, cols] = value
    return dataclasses.replace(p, states=states)


def _two_legs(p, ends):
    return dataclasses.replace(p, intermediate_goals_m=p.states[ends[0], None, 0:3], leg_ends=ends)


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda p: _edit_states(p, 5, 0, 1e308), "states[5] position"),
        (lambda p: _edit_states(p, 5, 1, -1e308), "states[5] position"),
        (lambda p: _edit_states(p, 4, slice(3, 6), 1e300), "states[4] speed"),
        (lambda p: _edit_states(p, 3, 11, 1e200), "states[3] attitude or rate"),
        (lambda p: _edit_states(p, -1, 3, 0.5), "must end at rest"),
        (lambda p: _two_legs(p, (3, 10)), "every leg must be 10 steps"),
        (lambda p: dataclasses.replace(_two_legs(p, (3, 10)), purpose="hold"), "may have 0"),
    ],
)
def test_implausible_or_malformed_proposals_are_rejected_naming_the_field(edit, words):
    """Well-formed messages (they pass `PlanProposal`'s checks) that cannot be a real plan of
    this scenario: rejected with a reason naming the field; nothing overflows or raises."""
    sup, p = _straight()
    v = sup.review(edit(p))
    assert v.decision != "approved"
    rejected = [e["text"] for e in sup.events if e["kind"] == "rejected"]
    assert any(words in text for text in rejected), rejected


def test_too_many_intermediate_goals_are_rejected():
    sc = scene(max_intermediate_goals=1)
    sup, agents = tick0(sc)
    a = agents["uav1"]
    p = a._plan_route(np.array([[10.0, 10, 6], [15, 15, 8]]), a.goal_m, "goal")
    assert p.leg_ends == (10, 20, 30)
    sup.review(p)
    rejected = [e["text"] for e in sup.events if e["kind"] == "rejected"]
    assert "intermediate_goals_m: 2 goals, a goal plan may have 1" in rejected[0]


def test_an_implausible_state_is_refused_and_not_recorded():
    sup, agents = tick0(scene())
    far = np.zeros(12)
    far[0:3] = [1e308, 5, 5]
    with pytest.raises(ValueError, match=r"UavState.state\[0\] position"):
        sup.on_state(UavState("uav1", 1.0, far))
    assert sup.t_s == 0.0
    assert np.array_equal(sup.summary()["uavs"]["uav1"]["flown"], [[0.0, 5.0, 5.0, 5.0]])


def test_summary_of_a_uav_that_never_reported():
    """Lost before tick 0: its entry says it stayed at its start and did not reach its goal."""
    uavs = [
        {"id": "a", "start_m": [5, 5, 5], "goal_m": [25, 25, 10]},
        {"id": "b", "start_m": [35, 35, 5], "goal_m": [20, 30, 10]},
    ]
    sc = scene(uavs=uavs)
    sup = Supervisor(sc)
    sup.on_state(UavAgent(sc, "a").state_report(0.0))
    summary = sup.summary()
    b = summary["uavs"]["b"]
    assert b["flown"] == [[0.0, 35.0, 35.0, 5.0]]
    assert not b["reached"] and not summary["ok"]
    assert math.isclose(b["final_error_m"], float(np.linalg.norm([15, 5, -5])))


def test_a_retired_uav_is_not_monitored_but_stays_traffic():
    """case2: monitoring would intervene at t = 4 s (ball2 becomes known; see
    test_monitoring_reacts_to_an_obstacle_the_gcu_learns_of_later). Retired at t = 3 s, the
    UAV gets no verdict and no intervention, and its approved plan is still an obstacle."""
    sc = Scenario.load("case2")
    sup, agents = tick0(sc)
    a = agents["uav1"]
    msg = a.propose()
    while msg is not None:
        msg = a.on_verdict(sup.review(msg))
    before = sup.interventions()["uav1"]
    for k in range(1, 4):
        a.advance(float(k))
        sup.on_state(a.state_report(float(k)))
        assert sup.monitor(float(k)) == []
    sup.retire("uav1")
    assert sup.retired == ["uav1"]
    a.advance(4.0)
    sup.on_state(a.state_report(4.0))
    assert sup.monitor(4.0) == []
    assert sup.interventions()["uav1"] == before
    assert "uav:uav1" in sup._world_for("someone else").ids


# ---------------------------------------------------------------------------------------------
def test_messages_rebuild_from_their_fields_and_to_plain_data():
    sc = Scenario.load("case2")
    sup, agents = tick0(sc)
    a = agents["uav1"]
    report = a.state_report(0.0)
    p = a.propose()
    v = sup.review(p)
    snap = sup.world.snapshot(0.0)
    for msg in (report, p, v, v.conflict, snap):
        assert type(msg) in MESSAGE_TYPES
        again = type(msg)(**{f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)})
        plain = to_plain(msg)
        assert plain["type"] == type(msg).__name__
        for f in dataclasses.fields(msg):
            value = getattr(msg, f.name)
            if isinstance(value, np.ndarray):
                assert np.array_equal(getattr(again, f.name), value)
                assert not value.flags.writeable
                assert np.array_equal(np.array(plain[f.name]).reshape(value.shape), value)


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: UavState("u", 0.0, np.zeros(11)), "UavState.state"),
        (lambda: UavState("u", -1.0, np.zeros(12)), "UavState.sim_time_s"),
        (lambda: UavState("", 0.0, np.zeros(12)), "UavState.uav_id"),
        (lambda: Verdict("u", 0, 0.0, "maybe"), "Verdict.decision"),
        (lambda: Verdict("u", 0, 0.0, "hold"), "Verdict.hold_target_m"),
        (lambda: Verdict("u", 0, 0.0, "intermediate_goals"), "Verdict.intermediate_goals_m"),
        (
            lambda: Verdict("u", 0, 0.0, "approved", min_clearance_m=math.nan),
            "Verdict.min_clearance_m",
        ),
        (
            lambda: PlanProposal(
                "u",
                0,
                0.0,
                1.0,
                "goal",
                np.zeros(3),
                np.zeros((0, 3)),
                (3,),
                np.zeros((3, 12)),
                np.zeros((2, 4)),
            ),
            "PlanProposal.leg_ends",
        ),
        (
            lambda: PlanProposal(
                "u",
                0,
                0.0,
                1.0,
                "goal",
                np.zeros(3),
                np.zeros((0, 3)),
                (2,),
                np.full((3, 12), np.inf),
                np.zeros((2, 4)),
            ),
            "PlanProposal.states",
        ),
    ],
)
def test_messages_reject_bad_fields_naming_them(build, field):
    with pytest.raises(MessageError) as err:
        build()
    assert err.value.field == field
    assert isinstance(err.value, ValueError)
