"""The GCU's logic (`dcuav.gcu.supervisor`), the UAV agent (`dcuav.uav.agent`) and their
messages."""

from __future__ import annotations

import dataclasses
import math
import re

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
from dcuav.common.domain.model import get_params
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.response import ResponseModel
from dcuav.gcu.sim import NegotiationError, _Agents, fly, max_rounds, run_scenario
from dcuav.gcu.supervisor import Supervisor, candidate_goals, parking_targets
from dcuav.gcu.world import Motion, Obstacle, World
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
    assert v.decision == "approved" and v.safe and v.plan_id == p.plan_id and v.attempt == 0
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
    assert (v.attempt, v2.attempt) == (1, 1)  # one proposal refused before the approval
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
    assert v.decision == "approved" and v.reason == "GCU disabled: unchecked"
    assert v.safe and v.conflict is None and v.min_clearance_m == math.inf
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


# ---------------------------------------------------------------------------------------------
# What `make mutation` found untested (docs/mutation.md).
def test_refuse_ends_the_negotiation_and_keeps_the_current_plan():
    """`refuse` answers a proposal that could not be reviewed: "continue" with the approved
    plan (or -1 before any), not safe, the reason cut to 1000 characters, logged once."""
    sup, agents = tick0(scene())
    v = sup.refuse("uav1", "r" * 1500)
    assert (v.uav_id, v.plan_id, v.sim_time_s, v.decision, v.safe, v.reason) == (
        "uav1", -1, 0.0, "continue", False, "r" * 1000
    )  # fmt: skip
    assert v.conflict is None and v.hold_target_m is None and v.attempt == 0
    assert sup.events[-1] == {"sim_time_s": 0.0, "uav": "uav1", "kind": "rejected",
                              "text": "r" * 1500}  # fmt: skip
    p = agents["uav1"].propose()
    assert sup.review(p).decision == "approved"
    sup.on_state(agents["uav1"].state_report(0.0))
    v = sup.refuse("uav1", "undecodable")
    assert (v.plan_id, v.decision, v.safe, v.reason) == (
        p.plan_id,
        "continue",
        False,
        "undecodable",
    )
    assert sup.review(p).decision == "approved"  # a new negotiation starts from nothing
    with pytest.raises(ValueError, match="unknown uav_id 'nobody'"):
        sup.refuse("nobody", "x")


def test_retire_is_logged_once_and_ends_the_negotiation():
    sup, agents = tick0(scene())
    sup.retire("uav1")
    sup.retire("uav1")
    retired = [e for e in sup.events if e["kind"] == "retired"]
    text = "lost: no longer monitored (still traffic for the others)"
    assert retired == [{"sim_time_s": 0.0, "uav": "uav1", "kind": "retired", "text": text}]
    assert sup._uavs["uav1"].negotiation is None


@pytest.mark.parametrize(
    "d",
    [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.6, 0.0, 0.8),
     (0.48, 0.6, 0.64)],
)  # fmt: skip
def test_perpendicular_is_world_up_projected_else_x(d):
    from dcuav.gcu.supervisor import _perpendicular

    d = np.array(d)
    e = _perpendicular(d)
    up, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    ref = up if np.linalg.norm(up - (up @ d) * d) > 1e-6 else x
    want = ref - (ref @ d) * d
    np.testing.assert_allclose(e, want / np.linalg.norm(want), atol=1e-12)
    assert abs(e @ d) < 1e-12 and abs(np.linalg.norm(e) - 1.0) < 1e-12


def test_hold_targets_of_a_moving_uav_in_conflict():
    """Every hold point of the rule (its docstring), computed here from the numbers: a UAV at
    p moving at v, an obstacle of radius 1 at c moving at 2 m/s, inset = s + margin."""
    from dcuav.gcu.supervisor import hold_targets

    s, margin, steps, dt = 0.5, 0.25, 10, 1.0
    p, v = np.array([10.0, 10.0, 10.0]), np.array([1.0, 0.5, 0.0])
    c = np.array([13.0, 14.0, 10.0])
    state = np.concatenate([p, v, np.zeros(6)])
    obstacle = Obstacle.sphere("o", 1.0, Motion.constant_velocity(c, [0.0, 2.0, 0.0]))
    conflict = _conflict(p, v, c, v, vo=(0.0, 2.0, 0.0))
    rest = np.array([0.5, 2.0, 3.0])
    hi = np.array([12.0, 40.0, 40.0])  # "stop ahead" (x = 13) is clipped to 12 - inset
    got = hold_targets(
        state, conflict, obstacle, rest, safety_radius_m=s, margin_m=margin, steps=steps,
        dt_s=dt, bounds_min_m=np.zeros(3), bounds_max_m=hi,
    )  # fmt: skip
    inset = s + margin
    away = (p - c) / 5.0  # |p - c| = 5
    reach = 1.0 + inset
    want = [
        ("hold here", p),
        ("stop ahead", p + 0.3 * steps * dt * v),
        ("retreat x1", p + away * (reach + 2.0 * dt)),
        ("retreat x2", p + away * (2 * reach + 2.0 * dt)),
        ("back to last rest point", rest),
        ("up", p + [0.0, 0.0, 2 * inset]),
        ("down", p - [0.0, 0.0, 2 * inset]),
    ]
    assert [c.label for c in got] == [w[0] for w in want]
    assert [c.rank for c in got] == list(range(len(want)))
    for cand, (_, point) in zip(got, want, strict=True):
        np.testing.assert_allclose(cand.point_m, np.clip(point, inset, hi - inset), atol=1e-12)
    assert got[1].point_m[0] == 12.0 - inset
    assert got[4].point_m[0] == inset  # the rest point (0.5, 2, 3) is clipped into the bounds
    # At rest, with no conflict: no "stop ahead", no retreat.
    still = hold_targets(
        np.concatenate([p, np.zeros(9)]), None, None, rest, safety_radius_m=s, margin_m=margin,
        steps=steps, dt_s=dt, bounds_min_m=np.zeros(3), bounds_max_m=np.full(3, 40.0),
    )  # fmt: skip
    assert [c.label for c in still] == ["hold here", "back to last rest point", "up", "down"]


def _three_leg_plan(t0=2.0, dt=0.5, purpose="goal"):
    goals = np.array([[1.0, 0, 0], [2.0, 0, 0]]) if purpose == "goal" else np.zeros((0, 3))
    steps = 30 if purpose == "goal" else 10
    ends = (10, 20, 30) if purpose == "goal" else (10,)
    return PlanProposal(
        uav_id="uav1", plan_id=3, sim_time_s=t0, dt_s=dt, purpose=purpose,
        target_m=np.array([3.0, 0, 0]), intermediate_goals_m=goals, leg_ends=ends,
        states=np.zeros((steps + 1, 12)), controls=np.zeros((steps, 4)),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("step_now", "k_abs", "goals_left", "insert_at"),
    [
        (12, 25, [[2.0, 0, 0]], 1),  # goal 0 passed (its leg ends at 10); conflict in leg 2
        (12, 20, [[2.0, 0, 0]], 1),  # segment 20 starts leg 2 (leg_ends are state indices)
        (12, 15, [[2.0, 0, 0]], 0),  # in leg 1: before the goal still ahead
        (10, 15, [[2.0, 0, 0]], 0),  # at state 10 the first goal is reached
        (9, 5, [[1.0, 0, 0], [2.0, 0, 0]], 0),  # nothing passed; conflict in leg 0
        (0, 25, [[1.0, 0, 0], [2.0, 0, 0]], 2),
        (25, 28, [], 0),  # every goal passed
    ],
)
def test_remaining_goals_of_a_monitored_flight(step_now, k_abs, goals_left, insert_at):
    """`_remaining_goals`: the approved plan's goals not yet reached at the UAV's time (dt_s
    0.5 s: the plan's own step), and where a goal for a conflict in segment k_abs goes."""
    sup, _ = tick0(scene())
    u = sup._uavs["uav1"]
    u.approved = _three_leg_plan()
    u.t_s = 2.0 + 0.5 * step_now
    goals, at = sup._remaining_goals(u, k_abs)
    np.testing.assert_array_equal(goals, np.array(goals_left).reshape(-1, 3))
    assert at == insert_at
    u.approved = _three_leg_plan(purpose="hold")
    goals, at = sup._remaining_goals(u, 5)
    assert goals.shape == (0, 3) and at == 0


def test_can_continue_needs_an_approved_flight_safe_for_the_reaction_time():
    """`_can_continue`: no approved plan, no; an approved flight that stays safe, yes; one
    whose first conflict comes later than reaction_s (5 s) from now, yes; sooner, no."""
    sup, agents = tick0(scene())
    u = sup._uavs["uav1"]
    assert not sup._can_continue(u)
    p = agents["uav1"].propose()
    assert sup.review(p).decision == "approved"
    assert sup._can_continue(u)  # its own plan is not traffic for itself
    ahead = p.positions_m[8]  # where the UAV is at t = 8 s
    sup.world = sup.world.with_obstacles(
        [Obstacle.sphere("late", 0.2, Motion.path([0.0], [ahead]))]
    )
    check = sup._world_for("uav1").check(*plan_with_tail(p), sup.settings.required_m)
    t_conflict = check.conflict.sim_time_s
    assert 6.0 < t_conflict <= 8.0
    assert sup._can_continue(u)  # t_conflict - 0 > 5 s
    u.t_s = t_conflict - 4.0  # 4 s left: less than reaction_s
    assert not sup._can_continue(u)


_NUM = r"-?\d+\.\d\d"
_CONFLICT = rf"conflict with \S+ at t = {_NUM} s \(step \d+\), clearance {_NUM} m"
EVENT_TEXT = {  # what each kind of event says (gcu/supervisor.py, `_event`)
    "approved": r"plan \d+ \((goal|hold), \d+ intermediate goals\): (safe|best hold found \(not"
    r" safe\))",
    "rejected": rf"plan \d+ \((goal|hold)\): ({_CONFLICT}|.+)",
    "intermediate_goals": r"\[\[.+\]\] \(.+\)",
    "hold": r"(hold here|stop ahead|retreat x[12]|back to last rest point|up|down) at \[.+\]",
    "continue": rf"no safe route in \d+ attempts; approved plan (still safe|{_CONFLICT}: retry"
    r" next tick)",
    "conflict": rf"monitoring: {_CONFLICT}",
    "reached": r"reached its goal at t = \d+(\.\d+)? s",
}
VERDICT_REASON = {
    "approved": r"safe|best hold found \(not safe\)",
    "intermediate_goals": rf"{_CONFLICT}; try via .+",
    "hold": r"no safe route: .+",
    "continue": r"no safe route found; keep flying plan \d+ \((still safe|.+: retry next tick)\)",
}


def boxed_in() -> Scenario:
    """The goal blocked, and a sphere of 12 m coming at the UAV at 2 m/s: no route and no hold
    is safe, so the GCU approves the best unsafe hold, then monitoring finds the conflict
    again every tick and the UAV continues on it."""
    return scene(
        [
            sphere("blocker", [25, 25, 10], r=3.0),
            sphere("wall", [5, 30, 5], r=12.0, vel=(0, -2, 0)),
        ],
        duration_s=4.0,
    )


@pytest.mark.parametrize("name", ["case2", "crossing", "blocked", "boxed-in"])
def test_every_event_and_verdict_says_what_happened(name):
    """The event log and every verdict's reason, read by a person and by the recording, follow
    the supervisor's formats (they name the conflict, the plan and why); replans count the
    intermediate-goal and hold verdicts, interventions the negotiations."""
    if name == "blocked":  # holds and "continue" (test_hold_fallback_is_checked_when_...)
        sc = scene([sphere("blocker", [25, 25, 10], r=3.0)], duration_s=6.0)
    elif name == "boxed-in":
        sc = boxed_in()
    else:
        sc = Scenario.load(name)
    verdicts = []
    res = run_scenario(sc, observer=lambda m: verdicts.append(m) if isinstance(m, Verdict) else 0)
    for uid, u in res.summary["uavs"].items():
        asked = [
            v for v in verdicts if v.uav_id == uid and v.decision in ("intermediate_goals", "hold")
        ]
        assert u["replans"] == len(asked)
    assert {e["kind"] for e in res.events} <= set(EVENT_TEXT)
    uavs = set(sc.uav_ids)
    for e in res.events:
        assert set(e) == {"sim_time_s", "uav", "kind", "text"} and e["uav"] in uavs
        assert re.fullmatch(EVENT_TEXT[e["kind"]], e["text"]), e
    assert verdicts and {v.decision for v in verdicts} <= set(VERDICT_REASON)
    for v in verdicts:
        assert re.fullmatch(VERDICT_REASON[v.decision], v.reason), v.reason
        assert v.uav_id in uavs
        if v.decision in ("intermediate_goals", "hold"):
            assert not v.safe
    for uid in uavs:  # the verdict names the same route as the event
        asked = [v for v in verdicts if v.uav_id == uid and v.decision == "intermediate_goals"]
        said = [e for e in res.events if e["uav"] == uid and e["kind"] == "intermediate_goals"]
        assert len(asked) == len(said)
        for v, e in zip(asked, said, strict=True):
            labels = e["text"].rpartition(" (")[2][:-1]
            assert v.reason.endswith(f"; try via {labels}"), (v.reason, e["text"])
        if v.decision == "intermediate_goals":
            assert v.conflict is not None and v.reason.startswith(Supervisor._describe(v.conflict))
    if name == "blocked":
        assert {"hold", "continue"} <= {e["kind"] for e in res.events}


def test_summary_keys_are_the_contract():
    """The summary's keys (issue 3's contract, `Supervisor.summary`), and the flown track of a
    UAV that never reported: one sample at its start."""
    uavs = [
        {"id": "a", "start_m": [5, 5, 5], "goal_m": [25, 25, 10]},
        {"id": "b", "start_m": [20, 39, 24], "goal_m": [20, 30, 10]},
    ]
    sc = scene(uavs=uavs)
    sup = Supervisor(sc)
    sup.on_state(UavAgent(sc, "a").state_report(0.0))
    summary = sup.summary()
    assert set(summary) == {"scenario", "ok", "sim_time_s", "uavs"}
    assert summary["scenario"] == "t" and summary["sim_time_s"] == 0.0
    assert set(summary["uavs"]) == {"a", "b"}
    keys = {"reached", "final_error_m", "collisions", "min_clearance_m", "replans",
            "intermediate_goals_m", "flown", "max_tracking_error_m",
            "median_tracking_error_m"}  # fmt: skip
    assert all(set(u) == keys for u in summary["uavs"].values())
    # b, never reported: its start held over one step, 1 m from the y_max and z_max bounds.
    assert summary["uavs"]["b"]["min_clearance_m"] == 1.0
    b = sup.flown_tracks()["b"]
    assert b.times_s.shape == (1,) and b.states.shape == (1, 12) and b.controls.shape == (1, 4)
    np.testing.assert_array_equal(b.states[0, 0:3], [20, 39, 24])
    assert b.plan_ids.tolist() == [-1]


def test_hold_ranking_offers_the_last_rest_point():
    """`_rank_holds` offers the point where the UAV was last at rest (its start), not where it
    is now."""
    sup, agents = tick0(scene())
    a = agents["uav1"]
    msg = a.propose()
    while msg is not None:
        msg = a.on_verdict(sup.review(msg))
    for k in (1, 2, 3):
        a.advance(float(k))
        sup.on_state(a.state_report(float(k)))
    u = sup._uavs["uav1"]
    assert np.linalg.norm(u.state[3:6]) > 0.1  # moving
    cands = {c.label: c.point_m for c in sup._rank_holds(u, None)}
    np.testing.assert_allclose(cands["back to last rest point"], [5, 5, 5])
    np.testing.assert_allclose(cands["hold here"], u.state[0:3])


def test_when_no_hold_is_safe_the_one_hit_latest_is_approved_unsafe():
    """`boxed_in`: every hold proposed at t = 0 is in conflict; the GCU approves the one whose
    first conflict comes latest, marked unsafe, with its check. Interventions: the review's
    negotiation at t = 0 and one per monitoring conflict (their rejected proposals add none)."""
    sc = boxed_in()
    msgs = []
    res = run_scenario(sc, observer=msgs.append)
    world = World.from_scenario(sc)
    holds = [m for m in msgs if isinstance(m, PlanProposal) and m.purpose == "hold"]
    assert len(holds) >= 2 and all(h.sim_time_s == 0.0 for h in holds)
    first = {}
    for h in holds:
        check = world.check(*plan_with_tail(h), sc.safety_radius_m + 1e-9)
        assert not check.safe
        first[h.plan_id] = check.conflict.sim_time_s
    approved = [m for m in msgs if isinstance(m, Verdict) and m.decision == "approved"]
    assert len(approved) == 1
    v = approved[0]
    assert (v.safe, v.reason) == (False, "best hold found (not safe)")
    assert first[v.plan_id] == max(first.values()) > min(first.values())
    assert v.conflict is not None and v.conflict.sim_time_s == first[v.plan_id]
    assert math.isfinite(v.min_clearance_m) and v.min_clearance_m < sc.safety_radius_m
    monitoring = [e for e in res.events if e["kind"] == "conflict"]
    assert monitoring and res.interventions["uav1"] == 1 + len(monitoring)
    for m in msgs:  # a rejected proposal's verdict carries its check
        if isinstance(m, Verdict) and m.decision == "hold":
            assert m.conflict is not None and math.isfinite(m.min_clearance_m)
    for m in msgs:  # so does a monitoring verdict
        if isinstance(m, Verdict) and m.sim_time_s > 0 and m.decision != "approved":
            assert m.conflict is not None and math.isfinite(m.min_clearance_m)
    continued = [e["text"] for e in res.events if e["kind"] == "continue"]
    assert all(t.startswith("no safe route in 1 attempts; ") for t in continued)
    assert [e["sim_time_s"] for e in res.events if e["kind"] == "continue"] == [
        e["sim_time_s"] for e in monitoring
    ]


def test_holds_are_ranked_predicted_safe_first_then_by_latest_conflict():
    """`_rank_holds` (module doc, Fallback): each hold point's predicted path (the response
    model, with the hover tail) checked against safety radius + margin / 2; the predicted-safe
    ones in the rule's order, then the others, latest first conflict first."""
    sc = scene(
        [
            sphere("blocker", [25, 25, 10], r=3.0),
            sphere("comer", [5, 20, 5], r=1.0, vel=(0, -1.0, 0)),
        ],
        duration_s=30.0,
    )
    sup, _ = tick0(sc)
    u = sup._uavs["uav1"]
    world = sup._world_for("uav1")
    conflict = world.check([0.0, 30.0], [[5, 5, 5], [5, 5, 5]], sup.settings.required_m).conflict
    assert conflict.obstacle_id == "comer"
    ranked = sup._rank_holds(u, conflict)
    bar = sup.settings.required_m + 0.5 * sup.settings.margin_m
    first = {}
    for c in ranked:
        path = sup.response.leg(u.state, c.point_m)[:, 0:3]
        times = np.arange(len(path)) * sc.dt_s
        check = world.check(*plan_with_tail_of(times, path, sup.settings.hold_horizon_s), bar)
        first[c.label] = math.inf if check.safe else check.conflict.sim_time_s
    safe = sorted((c for c in ranked if first[c.label] == math.inf), key=lambda c: c.rank)
    unsafe = sorted((c for c in ranked if first[c.label] < math.inf), key=lambda c: -first[c.label])
    assert safe and unsafe and first["hold here"] < math.inf
    assert [c.label for c in ranked] == [c.label for c in safe + unsafe]


def plan_with_tail_of(times, positions, hold_s):
    return np.append(times, times[-1] + hold_s), np.vstack([positions, positions[-1:]])


def test_flown_tracks_follow_the_samples_and_the_approved_plans():
    """`flown_tracks`: per sample of the summary's `flown`, the reported state, the control of
    the approved plan flown from it (the plan's own step), hover thrust past its end."""
    sc = scene(duration_s=14.0)
    proposals = []
    res = run_scenario(
        sc, observer=lambda m: proposals.append(m) if isinstance(m, PlanProposal) else 0
    )
    track = res.flown["uav1"]
    flown = np.array(res.summary["uavs"]["uav1"]["flown"])
    np.testing.assert_array_equal(track.times_s, flown[:, 0])
    np.testing.assert_array_equal(track.states[:, 0:3], flown[:, 1:4])
    assert track.states.shape == (len(flown), 12) and track.controls.shape == (len(flown), 4)
    (pid,) = [p["plan_id"] for p in res.plans["uav1"]]  # one plan, approved at t = 0
    assert track.plan_ids.tolist() == [pid] * len(flown)
    controls = next(p.controls for p in proposals if p.plan_id == pid)
    n = len(controls)
    np.testing.assert_array_equal(track.controls[:n], controls[: len(flown)])
    hover = [get_params(sc.params).hover_thrust_N, 0.0, 0.0, 0.0]
    assert len(flown) > n and np.all(track.controls[n:] == hover)
    assert np.all(np.isfinite(track.rotor_speeds_radps))


@pytest.mark.parametrize("face", range(6))
def test_rule_pushes_a_bound_conflict_inwards(face):
    """A world bound in conflict (module doc, 3): goals at the conflict point moved to
    1 x and 2 x (safety radius + margin) inside that face."""
    from dcuav.gcu.world import BOUND_FACES

    lo, hi = np.zeros(3), np.full(3, 10.0)
    p = np.array([4.0, 5.0, 6.0])
    c = Conflict(0.0, 0, BOUND_FACES[face], 0.1, p, np.array([1.0, 0, 0]), p, np.zeros(3))
    rule = dict(RULE, bounds_min_m=lo, bounds_max_m=hi)
    got = candidate_goals(c, None, **rule)
    axis, inset = face % 3, 0.5 + 0.5
    assert [g.label for g in got] == [f"inside {BOUND_FACES[face]}"] * 2
    for k, g in zip((1.0, 2.0), got, strict=True):
        want = p.copy()
        want[axis] = lo[axis] + k * inset if face < 3 else hi[axis] - k * inset
        np.testing.assert_allclose(g.point_m, want)


def test_rule_at_rest_uses_the_direction_to_the_goal():
    """A UAV at rest has no direction of flight: the rule takes the fallback direction (to
    the goal), and only without one the direction from the obstacle to the UAV."""
    ob = Obstacle.sphere("o", 1.0, Motion.path([0.0], [np.zeros(3)]))
    c = _conflict([0, 0, 0.4], [0, 0, 0], [0, 0, 0], [0, 0, 0])  # at rest above the centre
    goal_way = candidate_goals(c, ob, **RULE, fallback_direction=np.array([0.0, 3.0, 0]))
    yield_goal = [g for g in goal_way if g.label == "yield x1"][0]
    np.testing.assert_allclose(yield_goal.point_m, [0, -(1.0 + 0.5 + 0.5), 0])  # back along -y
    up_way = candidate_goals(c, ob, **RULE)
    yield_up = [g for g in up_way if g.label == "yield x1"][0]
    np.testing.assert_allclose(yield_up.point_m, [0, 0, -(1.0 + 0.5 + 0.5)])  # d = p - c = +z


def test_remaining_flight_from_the_uav_time_with_the_hover_tail():
    """`_remaining`: the approved plan from the UAV's current step (dt_s 0.5 s, approved at
    t = 2 s) with the hover tail; past its end, the hover alone."""
    sup, _ = tick0(scene())
    u = sup._uavs["uav1"]
    p = _three_leg_plan()
    u.approved = p
    u.t_s = 2.0 + 0.5 * 12
    times, pos, i = sup._remaining(u)
    assert i == 12 and times[0] == u.t_s and len(times) == 31 - 12 + 1
    assert times[-1] == p.times_s[-1] + sup.settings.hold_horizon_s
    np.testing.assert_array_equal(pos[-1], pos[-2])
    u.t_s = 40.0  # long after the plan's end (t = 17 s)
    times, pos, i = sup._remaining(u)
    assert i == 30 and times.tolist() == [40.0, 40.0 + 10.0 + 0.5] and pos.shape == (2, 3)


def test_short_hover_tails_are_still_checked():
    """hold_horizon_s = 0.5 s: the tail is appended, in the single and the batch form."""
    sup = Supervisor(scene(hold_horizon_s=0.5))
    times, pos = np.array([0.0, 1.0]), np.array([[0.0, 0, 0], [1.0, 0, 0]])
    t, q = sup._path_with_tail(times, pos)
    assert t.tolist() == [0.0, 1.0, 1.5] and q.tolist() == [[0, 0, 0], [1, 0, 0], [1, 0, 0]]
    t, q = sup._path_with_tail_batch(times, pos[None])
    assert t.tolist() == [0.0, 1.0, 1.5] and q.shape == (1, 3, 3)
    off = Supervisor(scene(hold_horizon_s=0.0))
    assert off._path_with_tail(times, pos)[0].tolist() == [0.0, 1.0]
    assert off._path_with_tail_batch(times, pos[None])[1].shape == (1, 2, 3)


def test_the_run_is_done_at_its_duration_not_before():
    sup = Supervisor(scene(duration_s=20.0))
    assert not sup.done(19.5) and sup.done(20.0)


@pytest.mark.parametrize("max_holds", [4, 2])
def test_when_no_hold_can_be_flown_the_uav_keeps_its_plan(max_holds):
    """A planner that never converges: every proposal is refused as unflyable, so after the
    holds are spent the verdict is "continue" with the current plan (none: -1), not safe. At
    rest with no conflict there are 4 hold points: with max_hold_attempts 2, 2 are left
    untried."""

    def failing(*args, **kwargs):
        return dataclasses.replace(plan(*args, **kwargs), converged=False)

    sc = scene(duration_s=1.0, max_hold_attempts=max_holds)
    msgs = []
    res = run_scenario(sc, planner=failing, observer=msgs.append)
    verdicts = [m for m in msgs if isinstance(m, Verdict)]
    last = verdicts[-1]
    assert (last.decision, last.plan_id, last.safe) == ("continue", -1, False)
    assert last.reason == "no flyable hold was proposed; keep the current plan"
    assert res.events[-1]["kind"] == "continue"
    assert res.events[-1]["text"] == "no flyable hold was proposed"
    holds = [v for v in verdicts if v.decision == "hold"]
    assert len(holds) == sc.gcu.max_hold_attempts == max_holds
    assert all(
        "the planner did not converge" in e["text"] for e in res.events if e["kind"] == "rejected"
    )


# ---------------------------------------------------------------------------------------------
# The goal rule's helpers in full: every candidate, its label and rank, from numbers worked out
# here (module doc, the intermediate-goal rule), and each threshold at its value.
_FAN = (0.0, 45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0)


def test_every_candidate_goal_behind_a_crossing_box():
    """A box of half sizes (1, 2, 3) at c crossing a +x path at 3 m/s along +y (and 0.5 m/s
    along the path): e1 = -y (behind it), e2 = d x e1 = -z, so the fan direction at angle a
    is (0, -cos a, -sin a), the box's extent along it 2 |cos a| + 3 |sin a|, the margin
    0.5 + |v| dt; then "yield" back along -x past its x extent 1. z is clipped at 17 - 1."""
    ob = Obstacle.box("o", [2.0, 4.0, 6.0], Motion.path([0.0], [[10.0, 10.0, 10.0]]))
    c = np.array([10.0, 10.0, 10.0])
    v = np.array([0.5, 3.0, 0.0])
    conflict = _conflict([8.5, 10.3, 10.2], [2, 0, 0], c, [2, 0, 0], vo=v)
    hi = np.array([40.0, 40.0, 17.0])
    rule = dict(RULE, bounds_min_m=np.zeros(3), bounds_max_m=hi, dt_s=2.0)
    got = candidate_goals(conflict, ob, **rule)
    inset, m = 0.5 + 0.5, 0.5 + math.sqrt(9.25) * 2.0
    want = []
    for k in (1.0, 2.0):
        for a in _FAN:
            ca, sa = math.cos(math.radians(a)), math.sin(math.radians(a))
            e = np.array([0.0, -ca, -sa])
            want.append(
                (
                    f"behind {a:+.0f} deg x{k:.0f}",
                    c + (k * (2 * abs(ca) + 3 * abs(sa) + 0.5) + m) * e,
                )
            )
        want.append((f"yield x{k:.0f}", c - (k * (1.0 + 0.5) + m) * np.array([1.0, 0, 0])))
    assert [g.label for g in got] == [w[0] for w in want]
    assert [g.rank for g in got] == list(range(len(want)))
    for g, (label, point) in zip(got, want, strict=True):
        np.testing.assert_allclose(
            g.point_m, np.clip(point, inset, hi - inset), atol=1e-12, err_msg=label
        )
    assert got[4].point_m[2] == 16.0  # -90 deg: straight up, clipped to hi - inset


def test_every_candidate_goal_on_the_own_side_of_a_slow_obstacle():
    """An obstacle slower across the path than MIN_CROSSING_SPEED_MPS: e1 is the UAV's side
    (rel = p - c across the path, here +z), e2 = d x e1 = +x x +z = -y; a sphere's extent is
    its radius in every direction."""
    ob = Obstacle.sphere("o", 1.5, Motion.path([0.0], [np.zeros(3)]))
    v = np.array([0.0, 0.1, 0.0])
    conflict = _conflict([-2.0, 0.0, 0.7], [1.0, 0, 0], [0, 0, 0], [1.0, 0, 0], vo=v)
    got = candidate_goals(conflict, ob, **RULE)
    m = 0.5 + 0.1 * 1.0
    want = []
    for k in (1.0, 2.0):
        for a in _FAN:
            ca, sa = math.cos(math.radians(a)), math.sin(math.radians(a))
            want.append(
                (f"own side {a:+.0f} deg x{k:.0f}", (k * 2.0 + m) * np.array([0.0, -sa, ca]))
            )
        want.append((f"yield x{k:.0f}", -(k * 2.0 + m) * np.array([1.0, 0, 0])))
    assert [g.label for g in got] == [w[0] for w in want]
    for g, (label, point) in zip(got, want, strict=True):
        np.testing.assert_allclose(g.point_m, point, atol=1e-12, err_msg=label)


def test_goal_rule_thresholds_at_their_values():
    """Each threshold of the rule at its value and just below it (the rule's `<`): a crossing
    speed of exactly MIN_CROSSING_SPEED_MPS is crossing; a UAV speed, fallback direction or
    offset across the path of exactly 1e-6 counts as one."""
    from dcuav.gcu.supervisor import MIN_CROSSING_SPEED_MPS

    ob = Obstacle.sphere("o", 1.0, Motion.path([0.0], [np.zeros(3)]))
    below = np.nextafter

    def first(uav_p, uav_v, vo=(0, 0, 0), **kw):
        return candidate_goals(_conflict(uav_p, uav_v, [0, 0, 0], uav_v, vo=vo), ob, **RULE, **kw)

    at, under = MIN_CROSSING_SPEED_MPS, below(MIN_CROSSING_SPEED_MPS, 0.0)
    assert first([0, 0, 0.4], [1, 0, 0], vo=[0, at, 0])[0].label == "behind +0 deg x1"
    assert first([0, 0, 0.4], [1, 0, 0], vo=[0, under, 0])[0].label == "own side +0 deg x1"

    def yield_direction(cands):
        g = [c for c in cands if c.label == "yield x1"][0].point_m
        return np.round(-g / np.linalg.norm(g), 12).tolist()  # d: the yield goal is at -d

    fallback = np.array([0.0, 3.0, 0.0])
    assert yield_direction(first([0, 0, 0.4], [1e-6, 0, 0], fallback_direction=fallback)) == [
        1,
        0,
        0,
    ]
    slow = [below(1e-6, 0.0), 0, 0]
    assert yield_direction(first([0, 0, 0.4], slow, fallback_direction=fallback)) == [0, 1, 0]
    tiny = np.array([0.0, 1e-6, 0.0])
    assert yield_direction(first([0, 0, 0.4], [0, 0, 0], fallback_direction=tiny)) == [0, 1, 0]
    tinier = np.array([0.0, below(1e-6, 0.0), 0.0])
    assert yield_direction(first([0, 0, 0.4], [0, 0, 0], fallback_direction=tinier)) == [0, 0, 1]
    # At the centre, at rest, no fallback: +x.
    assert yield_direction(first([0, 0, 0], [0, 0, 0])) == [1, 0, 0]
    assert yield_direction(first([0, 0, below(1e-6, 0.0)], [0, 0, 0])) == [1, 0, 0]
    assert yield_direction(first([0, 0, 1e-6], [0, 0, 0])) == [0, 0, 1]  # d = p - c
    # Across the path (d = +x): an offset of exactly 1e-6 is a side, less is none (narrow side).
    assert first([0, 0, 1e-6], [1, 0, 0])[0].label == "own side +0 deg x1"
    assert first([0, 0, below(1e-6, 0.0)], [1, 0, 0])[0].label == "narrow side +0 deg x1"


def test_hold_targets_thresholds_and_a_bound_in_conflict():
    """ "stop ahead" only above REST_SPEED_MPS; a UAV at the obstacle's centre (|p - c| below
    1e-6) retreats across its own motion (`_perpendicular`), one 1e-6 off retreats away from
    it; a world bound in conflict (no obstacle) has no extent: the retreat is inset + the
    distance the bound's "obstacle" covers in a step (it does not move: 0)."""
    from dcuav.common.domain.messages import REST_SPEED_MPS
    from dcuav.gcu.supervisor import hold_targets

    s, margin, steps, dt = 0.5, 0.5, 10, 2.0
    inset = s + margin
    p = np.zeros(3)  # at the origin: p - c below is exact
    rule = dict(
        safety_radius_m=s, margin_m=margin, steps=steps, dt_s=dt, bounds_min_m=np.full(3, -40.0),
        bounds_max_m=np.full(3, 40.0),
    )  # fmt: skip
    rest = np.array([5.0, 5.0, 5.0])

    def targets(v, conflict=None, obstacle=None):
        state = np.concatenate([p, v, np.zeros(6)])
        return {g.label: g.point_m for g in hold_targets(state, conflict, obstacle, rest, **rule)}

    assert "stop ahead" not in targets([REST_SPEED_MPS, 0, 0])
    faster = np.nextafter(REST_SPEED_MPS, 1.0)
    ahead = targets([faster, 0, 0])["stop ahead"]
    np.testing.assert_allclose(ahead, p + [0.3 * steps * dt * faster, 0, 0], rtol=0, atol=1e-12)
    ob = Obstacle.sphere("o", 1.0, Motion.path([0.0], [p]))
    vo = np.array([0.0, 0.0, 0.25])
    reach = 1.0 + inset
    for c, v, away in (
        (p, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),  # at the centre, climbing: across it is +x
        (p, [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),  # along +x: across it is up
        (p, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),  # at rest: across +x, up
        (p - [0.0, 1e-6, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]),  # 1e-6 off: away from it
        (p - [0.0, np.nextafter(1e-6, 0.0), 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
    ):
        conflict = _conflict(p, v, c, v, vo=vo)
        got = targets(v, conflict, ob)
        for k in (1, 2):
            want = p + np.array(away) * (k * reach + 0.25 * dt)
            np.testing.assert_allclose(got[f"retreat x{k}"], want, atol=1e-9, err_msg=(c, v, k))
    bound = Conflict(0.0, 0, "bounds:z_max", 0.1, p, np.zeros(3), p + [0, 0, 40.0], np.zeros(3))
    got = targets([0.0, 0, 0], bound, None)
    for k in (1, 2):
        np.testing.assert_allclose(got[f"retreat x{k}"], p - [0, 0, k * inset], atol=1e-12)
    assert list(got) == [
        "hold here",
        "retreat x1",
        "retreat x2",
        "back to last rest point",
        "up",
        "down",
    ]
    np.testing.assert_allclose(got["up"], p + [0, 0, 2 * inset], atol=1e-12)
    np.testing.assert_allclose(got["down"], p - [0, 0, 2 * inset], atol=1e-12)


def test_a_failed_goal_proposal_that_got_further_is_searched_on_from_its_conflict():
    """`_learn`: the straight plan meets ball A at t = 5 s; a plan via a goal g high on the
    side passes A but meets ball B (placed on that plan's second leg) at t = 15 s, later than
    A: the GCU searches on from B's conflict and keeps g, the new goal after it (B is on the
    second leg)."""
    start, goal = [5, 5, 5], np.array([25.0, 25.0, 10.0])
    a_at = plan(start, goal).states[5, 0:3]
    g = np.array([15.0, 5.0, 20.0])
    _, probe = tick0(scene())
    b_at = probe["uav1"]._plan_route([g], goal, "goal").states[15, 0:3]
    sup, agents = tick0(scene([sphere("A", a_at), sphere("B", b_at)]))
    a = agents["uav1"]
    v0 = sup.review(a.propose())
    assert (v0.decision, v0.conflict.obstacle_id, v0.conflict.sim_time_s) == (
        "intermediate_goals",
        "A",
        5.0,
    )
    assert v0.intermediate_goals_m.shape == (1, 3)
    via_g = a._plan_route([g], goal, "goal")
    v1 = sup.review(via_g)
    assert (v1.decision, v1.conflict.obstacle_id, v1.conflict.sim_time_s) == (
        "intermediate_goals",
        "B",
        15.0,
    )
    assert v1.intermediate_goals_m.shape == (2, 3)
    np.testing.assert_array_equal(v1.intermediate_goals_m[0], g)
    assert v1.attempt == 2


def test_routes_are_predicted_against_the_safety_radius_plus_half_the_margin():
    """`_search_routes` (module doc, 4): every route's predicted path (the response model
    through its goals, with the hover tail) checked against safety radius + margin / 2 (here
    0.5 + 0.25); a route clear of that bar is tier 0, the tier-0 routes come first by the
    number of goals and then the rule's order. The routes here pass ball A at 0.84 to 2.5 m:
    a bar of 1.5 m (0.5 + 0.5 / 0.5) would make some of them unsafe."""
    start, goal = [5, 5, 5], np.array([25.0, 25.0, 10.0])
    sup, agents = tick0(scene([sphere("A", plan(start, goal).states[5, 0:3])], margin_m=0.5))
    u = sup._uavs["uav1"]
    world = sup._world_for("uav1")
    p0 = agents["uav1"].propose()
    conflict = world.check(*plan_with_tail(p0), sup.settings.required_m).conflict
    routes = sup._search_routes(u, np.zeros((0, 3)), 0, conflict)
    assert len(routes) == sup.settings.max_attempts
    bar = sup.settings.required_m + 0.25
    for r in routes:
        path = sup.response.chain(u.state, r.goals[None], u.goal_m)[0]
        times = u.t_s + sup.settings.dt_s * np.arange(len(path))
        check = world.check(*plan_with_tail_of(times, path, sup.settings.hold_horizon_s), bar)
        assert r.min_clearance_m == pytest.approx(check.min_clearance_m, abs=1e-9)
        assert r.first_conflict_s == (math.inf if check.safe else check.conflict.sim_time_s)
        near = check.min_clearance_m >= sup.settings.required_m
        assert r.tier == (0 if check.safe else 1 if near else 2)
    assert all(r.tier == 0 for r in routes)
    assert min(r.min_clearance_m for r in routes) < 1.5  # a wrong bar would show
    keys = [(len(r.goals), r.ranks) for r in routes]
    assert keys == sorted(keys)


@pytest.mark.parametrize(("k", "decision"), [(6, "hold"), (7, "continue")])
def test_no_safe_route_keeps_the_plan_only_if_its_conflict_is_beyond_the_reaction_time(k, decision):
    """`_fallback` (module doc, Fallback): ball A, known from t = 1 s, sits on the approved
    plan's state k; at t = 1 s a proposal fails and no route is left (max_attempts 1). The
    approved plan's conflict at t = k s is then exactly reaction_s (5 s) ahead for k = 6: not
    beyond it, a hold; for k = 7 beyond it: keep flying the plan, reported not safe."""
    start, goal = [5, 5, 5], np.array([25.0, 25.0, 10.0])
    a_at = plan(start, goal).states[k, 0:3]
    sc = scene([sphere("A", a_at, known_from_s=1.0)], max_attempts=1, reaction_s=5.0)
    sup, agents = tick0(sc)
    a = agents["uav1"]
    v0 = sup.review(a.propose())
    assert v0.decision == "approved"  # A is not known yet
    a.on_verdict(v0)
    sup.confirm("uav1", v0.plan_id)
    a.advance(1.0)
    sup.on_state(a.state_report(1.0))
    times, pos, _ = sup._remaining(sup._uavs["uav1"])
    cur = sup._world_for("uav1").check(times, pos, sup.settings.required_m)
    assert (cur.conflict.obstacle_id, cur.conflict.sim_time_s) == ("A", float(k))
    v1 = sup.review(a._plan_route(np.zeros((0, 3)), goal, "goal"))
    assert (v1.decision, v1.safe) == (decision, False)
    if decision == "continue":
        assert v1.plan_id == v0.plan_id and v1.conflict.sim_time_s == k
        assert v1.reason.endswith("clearance -1.50 m: retry next tick)")
    else:
        assert v1.reason == "no safe route: hold here"


def _negotiate(sup: Supervisor, a: UavAgent) -> PlanProposal:
    """`a`'s proposals reviewed until one is approved (bounded), the approval confirmed."""
    msg = a.propose()
    for _ in range(20):  # bounded: a negotiation takes a few rounds
        if msg is None:
            break
        v = sup.review(msg)
        msg = a.on_verdict(v)
        if v.decision == "approved":
            sup.confirm(a.uav_id, v.plan_id)
    assert msg is None
    return a.approved


@pytest.mark.parametrize(("k", "decision"), [(6, "hold"), (15, "continue")])
def test_monitoring_with_no_goal_left_to_add_falls_back(k, decision):
    """`monitor` -> `_fallback`: with max_intermediate_goals 1 the approved plan (via one goal,
    round ball A) has no room for another, so a conflict monitoring finds (ball B, known from
    t = 1 s, on the plan's state k) has no route: far ahead (t = 15 s) the UAV keeps its plan,
    not safe; near (t = 5 s, less than reaction_s ahead) it holds."""
    start, goal = [5, 5, 5], np.array([25.0, 25.0, 10.0])
    a_ball = sphere("A", plan(start, goal).states[5, 0:3])
    sup0, probe = tick0(scene([a_ball], max_intermediate_goals=1))
    via = _negotiate(sup0, probe["uav1"])
    assert via.intermediate_goals_m.shape == (1, 3) and via.leg_ends == (10, 20)
    b_ball = sphere("B", via.states[k, 0:3], known_from_s=1.0)
    sup, agents = tick0(scene([a_ball, b_ball], max_intermediate_goals=1))
    a = agents["uav1"]
    approved = _negotiate(sup, a)
    assert np.array_equal(approved.states, via.states)  # B is not known yet: the same plan
    a.advance(1.0)
    sup.on_state(a.state_report(1.0))
    (v,) = sup.monitor(1.0)
    assert (v.decision, v.safe, v.plan_id, v.conflict.obstacle_id) == (
        decision, False, approved.plan_id, "B"
    )  # fmt: skip
    if decision == "continue":
        assert v.reason.startswith(f"no safe route found; keep flying plan {approved.plan_id}")
    else:
        assert v.reason == "no safe route: hold here"
    assert sup.interventions()["uav1"] == 2  # A at t = 0, B now


def test_a_deviating_uav_replans_through_its_goals_and_that_negotiation_goes_on():
    """`_replan_from_here`: uav1, approved via one goal g round ball A, is 0.2 m off its plan
    at t = 1 s; monitoring asks it to plan again from there through g. Ball B (known from
    t = 1 s, on the plan's state 15) is in the way of that plan: the negotiation started by
    the deviation goes on (its goals are the base, a search from B's later conflict keeps
    g and adds one after it), and it counts as that one intervention, not a new one."""
    start, goal = [5, 5, 5], np.array([25.0, 25.0, 10.0])
    a_ball = sphere("A", plan(start, goal).states[5, 0:3])
    sup0, probe = tick0(scene([a_ball]))
    via = _negotiate(sup0, probe["uav1"])
    b_ball = sphere("B", via.states[15, 0:3], known_from_s=1.0)
    sup, agents = tick0(scene([a_ball, b_ball]))
    a = agents["uav1"]
    approved = _negotiate(sup, a)
    g = approved.intermediate_goals_m[0]
    a.advance(1.0)
    a.state = a.state + np.r_[0.0, 0.0, 0.2, np.zeros(9)]  # pushed up, beyond the tolerance
    sup.on_state(a.state_report(1.0))
    (v,) = sup.monitor(1.0)
    assert v.decision == "intermediate_goals" and v.reason.startswith("deviation: 0.2 m off")
    np.testing.assert_array_equal(v.intermediate_goals_m, [g])
    assert sup.interventions()["uav1"] == 2  # A at t = 0, the deviation now
    v2 = sup.review(a.on_verdict(v))
    assert (v2.decision, v2.conflict.obstacle_id, v2.attempt) == ("intermediate_goals", "B", 1)
    assert v2.intermediate_goals_m.shape == (2, 3)
    np.testing.assert_array_equal(v2.intermediate_goals_m[0], g)
    assert sup.interventions()["uav1"] == 2


# ---------------------------------------------------------------------------------------------
# What is refused names itself; what is recorded from a first report; the former plan.
def test_a_bad_track_is_refused_naming_its_field_and_value():
    x = np.zeros(12)
    track = np.array([[0.5, *x], [0.2, *x]])
    with pytest.raises(MessageError) as exc:
        UavState(uav_id="uav1", sim_time_s=1.0, state=x, plan_id=-1, track=track)
    assert exc.value.field == "UavState.track" and "precede sim_time_s" in str(exc.value)
    assert "shape=(2,)" in str(exc.value)  # the sample times it refused
    sup, _ = tick0(scene())
    far = np.array([[0.5, 1e9, *x[1:]]])
    with pytest.raises(ValueError, match=r"uav1: UavState\.track"):
        sup.on_state(UavState(uav_id="uav1", sim_time_s=1.0, state=x, plan_id=-1, track=far))


def test_envelopes_refused_name_the_message_and_the_value():
    from dcuav.common.domain.messages import Envelopes

    good = dict(sim_time_s=1.0, ids=("a",), shapes=("sphere",), positions_m=np.zeros((1, 3)),
                velocities_mps=np.zeros((1, 3)), half_sizes_m=np.ones((1, 3)),
                yaw_rad=np.zeros(1), inflation_m=np.zeros(1), observed_s=np.zeros(1))  # fmt: skip
    with pytest.raises(MessageError) as exc:
        Envelopes(**{**good, "inflation_m": np.array([-0.5])})
    assert str(exc.value).startswith("Envelopes.inflation_m: must be >= 0 (got array")
    with pytest.raises(MessageError) as exc:
        Envelopes(**{**good, "yaw_rad": np.zeros(2)})
    assert exc.value.field.startswith("Envelopes.")


def test_a_first_report_with_a_track_records_its_samples():
    """A supervisor whose first report of a UAV comes with samples (its t = 0 report lost):
    every sample is recorded, then the report."""
    sup, _ = tick0(scene())
    sup2 = Supervisor(scene())
    x = np.zeros(12)
    x[0:3] = [5, 5, 5]
    track = np.array([[t, *x] for t in (0.25, 0.5, 0.75)])
    sup2.on_state(UavState(uav_id="uav1", sim_time_s=1.0, state=x, plan_id=-1, track=track))
    assert sup2.flown_times("uav1") == [0.25, 0.5, 0.75, 1.0]
    assert sup2.last_report_s("uav1") == 1.0
    assert Supervisor(scene()).last_report_s("uav1") is None
    assert sup.last_report_s("uav1") == 0.0


def test_a_new_approval_keeps_the_confirmed_plan_as_the_former_until_confirmed():
    """uav1 flies confirmed plan A; plan B is approved, not yet confirmed: for uav2 both are
    traffic (B, and A as `former`); once confirmed, only B. Goal plans' intermediate goals
    are listed in the summary."""
    uavs = [{"id": "uav1", "start_m": [5, 5, 5], "goal_m": [25, 25, 10]},
            {"id": "uav2", "start_m": [35, 5, 5], "goal_m": [35, 30, 5]}]  # fmt: skip
    sup, agents = tick0(scene(uavs=uavs))
    a = agents["uav1"]
    va = sup.review(a.propose())
    a.on_verdict(va)
    sup.confirm("uav1", va.plan_id)
    plan_a = a.approved
    a.advance(1.0)
    sup.on_state(a.state_report(1.0))
    # A goal plan via one intermediate goal, from where it is now (as monitoring would ask).
    b = a.on_verdict(Verdict(uav_id="uav1", plan_id=plan_a.plan_id, sim_time_s=1.0,
                             decision="intermediate_goals", safe=False,
                             intermediate_goals_m=np.array([[15.0, 10.0, 8.0]])))  # fmt: skip
    vb = sup.review(b)
    assert vb.decision == "approved", vb.reason
    u = sup._uav("uav1")
    assert u.approved is b and u.unconfirmed and u.former is plan_a
    ids = [o.id for o in sup._world_for("uav2").obstacles]
    assert "uav:uav1" in ids and "uav:uav1:former" in ids
    sup.confirm("uav1", vb.plan_id)
    assert "uav:uav1:former" not in [o.id for o in sup._world_for("uav2").obstacles]
    listed = sup.summary()["uavs"]["uav1"]["intermediate_goals_m"]
    assert listed == [[15.0, 10.0, 8.0]]


# ---------------------------------------------------------------------------------------------
# Traffic that flows (module doc): a UAV resting near the goal of one of higher priority parks.
def swap_pair(obstacles=(), duration_s=40.0) -> Scenario:
    """a and b swap places on one line: each one's goal is where the other rests."""
    uavs = [
        {"id": "a", "start_m": [10, 20, 10], "goal_m": [30, 20, 10]},
        {"id": "b", "start_m": [30, 20, 10], "goal_m": [10, 20, 10]},
    ]
    return scene(obstacles, uavs=uavs, duration_s=duration_s)


def test_parking_targets_clear_the_goal_by_two_margins_on_the_resting_side_first():
    rest, goal, came_from = np.array([30.2, 20.3, 10.0]), np.array([30.0, 20.0, 10.0]), [10, 20, 10]
    cands = parking_targets(
        rest, goal, came_from, safety_radius_m=0.5, margin_m=0.5,
        bounds_min_m=[0, 0, 0], bounds_max_m=[40, 40, 25], label="make way for a",
    )  # fmt: skip
    assert len(cands) == 10 and [c.rank for c in cands] == list(range(10))
    dist = [float(np.linalg.norm(c.point_m - goal)) for c in cands]
    assert np.allclose(dist, [2.0] * 5 + [4.0] * 5)  # 2 (s + m): the hovers clear by 2 m
    first = cands[0].point_m - goal
    assert first[1] > 1.99 and "park left x1" in cands[0].label  # b is on the +y side of x
    assert cands[0].label.startswith("make way for a: ")
    names = [c.label.split("park ")[1] for c in cands[:5]]
    assert sorted(names) == sorted(["left x1", "right x1", "up x1", "down x1", "beyond x1"])
    # Clipped inside the bounds (less s + m): next to the ceiling "up" stays below it.
    top = parking_targets(
        np.array([30, 20, 24.0]), np.array([30, 20, 24.0]), came_from, safety_radius_m=0.5,
        margin_m=0.5, bounds_min_m=[0, 0, 0], bounds_max_m=[40, 40, 25],
    )  # fmt: skip
    assert max(c.point_m[2] for c in top) == pytest.approx(24.0)


def test_a_swap_flows_the_lower_priority_uav_making_way():
    """Without the rule each one's goal is held by the other's hover for ever and neither
    moves; with it b (after a in id order) parks clear of a's goal, a flies, then b: both
    reach their goals, and what they flew keeps the safety radius (the oracle)."""
    sc = swap_pair()
    stuck = run_scenario(dataclasses.replace(sc, duration_s=15.0), make_way=False).summary
    assert not any(u["reached"] for u in stuck["uavs"].values())  # the baseline: nobody goes
    res = run_scenario(sc)
    assert res.summary["ok"], res.summary
    assert_flown_safe(res.summary, sc)
    texts = {u: [e["text"] for e in res.events if e["uav"] == u] for u in "ab"}
    assert any(t.startswith("make way for a: park") for t in texts["b"])
    assert not any("make way" in t for t in texts["a"])  # priority: a never yields to b
    # a's first goal proposal is refused for b's hover at its goal and not searched on (no
    # route to a held goal can be safe): a holds and waits, no intermediate goal tried.
    at_start = [e["kind"] for e in res.events if e["uav"] == "a" and e["sim_time_s"] == 0.0]
    assert at_start == ["rejected", "hold", "approved"], at_start


def test_a_uav_that_cannot_park_safely_keeps_resting_and_nothing_unsafe_is_approved():
    """Every parking point of b (and the way to it) is taken by a ball: b is asked to make
    way, every parking plan is refused, b keeps resting ("continue"); a waits at its start
    for the whole run. Not ok, but safe: no plan is ever approved unsafe."""
    s_m = 2 * (0.5 + 0.5)
    goal = np.array([30.0, 20.0, 10.0])
    balls = []
    for k in (1, 2):
        for e in ([0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, 0, 0]):
            pos = goal + k * s_m * np.array(e, float)
            balls.append(sphere(f"ball{len(balls)}", pos.tolist(), r=0.45))
    sc = swap_pair(balls, duration_s=15.0)
    res = run_scenario(sc)
    assert not res.summary["ok"]
    assert_flown_safe(res.summary, sc)
    b = [e for e in res.events if e["uav"] == "b"]
    assert any(e["text"].startswith("make way for a") for e in b)
    assert any(e["kind"] == "continue" and "no safe place to make way for a" in e["text"]
               for e in b)  # fmt: skip
    approved = [e for e in res.events if e["kind"] == "approved"]
    assert approved and all(e["text"].endswith(": safe") for e in approved)
    for u in res.summary["uavs"].values():  # neither moved off its start
        assert np.allclose(u["flown"][-1][1:], u["flown"][0][1:], atol=1e-9)
