"""The rigid-body plant wired into a run (issue 16): the [plant] and [wind] tables, the UAV
flying the plant and reporting its true path at 10 Hz, the GCU's tube (approvals, deviations)
and the summary's tracking errors; the kinematic default unchanged."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from dcuav.common.domain.messages import UavState
from dcuav.common.domain.plant_spec import (
    DEFAULT_TUBE_M,
    RIGID_GOAL_TOLERANCE_M,
    TRACKING_SHARE_M,
    PlantSpec,
    WindSpec,
    rounding_bound_m,
)
from dcuav.common.domain.scenario import Scenario, ScenarioError
from dcuav.gcu.sim import run_scenario
from dcuav.gcu.supervisor import DEVIATION_TOLERANCE_M, Supervisor
from dcuav.uav.agent import UavAgent, plant_spec_of
from dcuav.uav.plant import Wind

ISSUE_PLANT = {
    "model": "rigid_body", "rate_hz": 100, "mass_error": 0.1, "inertia_error": 0.1,
    "drag_n_per_mps": 0.1,
}  # fmt: skip
ISSUE_WIND = {"mean_mps": [1.0, -0.5, 0.0], "gust_std_mps": 0.6, "gust_time_s": 2.0, "seed": 7}


def scene_data(*, plant=None, wind=None, obstacles=()) -> dict:
    """One UAV flying 20 m along y in an empty 30 m cube (plus `obstacles`)."""
    data = {
        "scenario": {"name": "t", "steps": 10, "dt_s": 1.0, "params": "paper",
                     "duration_s": 60, "safety_radius_m": 0.5},
        "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [30, 30, 30]},
        "uav": [{"id": "a", "start_m": [5, 5, 5], "goal_m": [5, 25, 5]}],
        "obstacle": list(obstacles),
    }  # fmt: skip
    if plant is not None:
        data["plant"] = dict(plant)
    if wind is not None:
        data["wind"] = dict(wind)
    return data


def scene(**kw) -> Scenario:
    return Scenario.from_dict(scene_data(**kw))


# ---------------------------------------------------------------------------------------------
# The tables
def test_the_tables_map_onto_the_plant_spec_and_round_trip():
    sc = scene(plant=ISSUE_PLANT, wind=ISSUE_WIND)
    assert sc.plant == PlantSpec(
        model="rigid_body", rate_hz=100.0, mass_error=0.1, inertia_error=0.1,
        drag_n_per_mps=0.1, tube_m=DEFAULT_TUBE_M,
        wind=WindSpec(mean_mps=(1.0, -0.5, 0.0), gust_std_mps=0.6, gust_time_s=2.0, seed=7),
    )  # fmt: skip
    assert Scenario.from_dict(sc.to_dict()) == sc
    shipped = Scenario.load("windy_case2")
    assert Scenario.from_dict(shipped.to_dict()) == shipped
    assert shipped.plant.model == "rigid_body" and shipped.plant.wind.gust_std_mps == 0.6


def test_without_the_tables_the_plant_is_the_kinematic_replay_and_not_recorded():
    sc = scene()
    assert sc.plant == PlantSpec() and sc.plant.model == "kinematic" and sc.plant.tube_m == 0
    assert "plant" not in sc.to_dict() and "wind" not in sc.to_dict()  # run.json as before
    assert "plant" not in Scenario.load("case2").to_dict()
    # The wind seed defaults to the scenario's.
    data = scene_data(plant={"model": "rigid_body"}, wind={"gust_std_mps": 0.1})
    data["scenario"]["seed"] = 11
    assert Scenario.from_dict(data).plant.wind.seed == 11


@pytest.mark.parametrize(
    ("plant", "wind", "key", "problem"),
    [
        ({"model": "quad"}, None, "plant.model", "must be one of"),
        ({"model": "rigid_body", "rate_hz": 40}, None, "plant.rate_hz", "must be >= 50"),
        ({"model": "rigid_body", "rate_hz": 105}, None, "plant.rate_hz", "whole multiple of 10"),
        ({"model": "rigid_body", "rate_hz": True}, None, "plant.rate_hz", "must be a number"),
        ({"model": "rigid_body", "mass_error": -1}, None, "plant.mass_error", "must be > -1"),
        ({"model": "rigid_body", "inertia_error": 3}, None, "plant.inertia_error", "<= 1"),
        ({"model": "rigid_body", "drag_n_per_mps": -0.1}, None, "plant.drag_n_per_mps", ">= 0"),
        ({"model": "rigid_body", "tube_m": -1}, None, "plant.tube_m", "must be >= 0"),
        ({"model": "rigid_body", "max_thrust_to_weight": 1}, None,
         "plant.max_thrust_to_weight", "must be > 1"),
        ({"model": "rigid_body", "mass": 1}, None, "plant.mass", "unknown key"),
        (None, {"mean_mps": [1, 0, 0]}, "wind", 'needs [plant] model = "rigid_body"'),
        ({"model": "kinematic"}, {"seed": 1}, "wind", 'needs [plant] model = "rigid_body"'),
        ({"model": "rigid_body"}, {"mean_mps": [1, 0]}, "wind.mean_mps", "list of 3 numbers"),
        ({"model": "rigid_body"}, {"mean_mps": [1, 0, 99]}, "wind.mean_mps[2]", "within +-50"),
        ({"model": "rigid_body"}, {"gust_std_mps": -0.6}, "wind.gust_std_mps", "must be >= 0"),
        ({"model": "rigid_body"}, {"gust_time_s": 0}, "wind.gust_time_s", "must be > 0"),
        ({"model": "rigid_body"}, {"seed": -1}, "wind.seed", "must be >= 0"),
        ({"model": "rigid_body"}, {"gusts": 1}, "wind.gusts", "unknown key"),
        ("rigid_body", None, "plant", "must be a table"),
    ],
)  # fmt: skip
def test_a_bad_table_is_one_line_naming_the_key(plant, wind, key, problem):
    with pytest.raises(ScenarioError) as exc:
        scene(plant=plant, wind=wind) if not isinstance(plant, str) else Scenario.from_dict(
            {**scene_data(), "plant": plant}
        )
    assert exc.value.key == key, str(exc.value)
    assert problem in str(exc.value) and "\n" not in str(exc.value)


# ---------------------------------------------------------------------------------------------
# The UAV
def test_the_kinematic_agent_reports_no_track():
    agent = UavAgent(scene(), "a")
    report = agent.state_report(0.0)
    assert report.track is None and report.wind_mps is None


def _true_wind(sc: Scenario, uav_id: str, times_s) -> np.ndarray:
    """The wind the plant of `uav_id` holds over its step from each of `times_s` on, from its
    seed alone: the `Wind` of its plant spec stepped from t = 0, one step per plant step."""
    spec = plant_spec_of(sc, uav_id)
    steps = np.rint(np.asarray(times_s) * spec.rate_hz).astype(int)
    return Wind(spec.wind).sample(steps.max() + 1, spec.step_s)[steps]


def test_the_rigid_body_agent_reports_the_true_wind_at_each_sample_of_its_track():
    """Issue 16: what the UAV says it flew through is the plant's own wind (the truth, not an
    estimate), at every 10 Hz sample, a lost tick's included; mean plus gusts, so it varies."""
    sc = scene(plant=ISSUE_PLANT, wind=ISSUE_WIND)
    agent = UavAgent(sc, "a")
    assert agent.state_report(0.0).wind_mps.shape == (0, 3)
    reports = []
    for k in range(1, 6):
        agent.advance(float(k))
        if k != 3:  # tick 3 flown through without a report (uav/node.py: a lost tick)
            reports.append(agent.state_report(float(k)))
    for r in reports:
        assert r.wind_mps.shape == (len(r.track), 3)
    times = np.concatenate([r.track[:, 0] for r in reports])
    wind = np.concatenate([r.wind_mps for r in reports])
    assert len(times) == 9 * 5 + 1  # 9 per tick, and the state at the unreported tick 3
    np.testing.assert_array_equal(wind, _true_wind(sc, "a", times))  # bit for bit
    assert len(np.unique(wind, axis=0)) == len(wind)  # gusts: never twice the same
    calm = scene(plant=ISSUE_PLANT)  # no [wind]: the truth is calm
    agent = UavAgent(calm, "a")
    agent.advance(1.0)
    assert np.all(agent.state_report(1.0).wind_mps == 0.0)


def test_the_rigid_body_agent_flies_its_plan_and_reports_its_true_path_at_10_hz():
    sc = scene(plant=ISSUE_PLANT, wind=ISSUE_WIND)
    agent, sup = UavAgent(sc, "a"), Supervisor(sc)
    first = agent.state_report(0.0)
    assert first.track.shape == (0, 13)
    sup.on_state(first)
    verdict = sup.review(agent.propose())
    assert verdict.decision == "approved"
    assert agent.on_verdict(verdict) is None
    plan = agent.approved
    for k in (1, 2, 3):
        agent.advance(float(k))
        report = agent.state_report(float(k))
        assert report.track.shape == (9, 13)  # 10 Hz: 9 samples between ticks, then the tick
        np.testing.assert_allclose(report.track[:, 0], k - 1 + np.arange(1, 10) / 10, atol=1e-12)
        # A real plant: not the plan's knot, yet within the tube of its segments.
        off = float(np.linalg.norm(report.state[0:3] - plan.states[k, 0:3]))
        assert 1e-6 < off < sc.plant.tube_m
        sup.on_state(report)
    assert agent.state_report(3.0).track.shape == (0, 13)  # reported once
    agent.advance(4.0)  # a tick flown through without a report (a lost tick, uav/node.py)
    agent.advance(5.0)
    report = agent.state_report(5.0)
    np.testing.assert_allclose(report.track[:, 0], 3 + np.arange(1, 20) / 10, atol=1e-12)
    sup.on_state(report)
    assert "deviation" not in [e["kind"] for e in sup.events]
    track = sup.flown_tracks()["a"]
    assert len(track.times_s) == 1 + 5 * 10 and np.allclose(np.diff(track.times_s), 0.1)


@pytest.mark.slow
def test_a_rigid_body_run_is_reproducible_and_inside_its_tube():
    sc = scene(plant=ISSUE_PLANT, wind=ISSUE_WIND)
    first, second = run_scenario(sc).summary, run_scenario(sc).summary
    assert first == second and first["ok"]
    u = first["uavs"]["a"]
    assert 0 < u["median_tracking_error_m"] < u["max_tracking_error_m"] <= sc.plant.tube_m
    assert u["final_error_m"] <= RIGID_GOAL_TOLERANCE_M
    flown = np.array(u["flown"])
    assert np.allclose(np.diff(flown[:, 0]), 0.1)
    # Another wind seed, another flight.
    other = copy.deepcopy(sc.to_dict())
    other["wind"]["seed"] = 8
    assert run_scenario(Scenario.from_dict(other)).summary["uavs"]["a"]["flown"] != u["flown"]


@pytest.mark.slow
def test_the_kinematic_summary_has_zero_tracking_errors():
    res = run_scenario(scene())
    u = res.summary["uavs"]["a"]
    assert u["max_tracking_error_m"] == 0.0 and u["median_tracking_error_m"] == 0.0
    assert np.allclose(np.diff(np.array(u["flown"])[:, 0]), 1.0)
    assert res.wind is None  # no wind reported: none in run.json either


# ---------------------------------------------------------------------------------------------
# The GCU
# A ball whose surface is 0.75 m from the straight path x = 5, z = 5: clear of the safety
# radius (0.5 m), inside the safety radius plus the tube (1.0 m).
BALL = {"id": "ball", "shape": "sphere", "radius_m": 1.0, "position_m": [6.75, 15, 5]}


def _first_verdict(sc: Scenario):
    agent, sup = UavAgent(sc, "a"), Supervisor(sc)
    sup.on_state(agent.state_report(0.0))
    return sup.review(agent.propose())


def test_approvals_demand_the_safety_radius_plus_the_tube():
    kinematic = _first_verdict(scene(obstacles=[BALL]))
    assert kinematic.decision == "approved" and kinematic.safe
    assert 0.5 <= kinematic.min_clearance_m < 1.0  # the straight plan passes the ball there
    rigid = _first_verdict(scene(plant=ISSUE_PLANT, obstacles=[BALL]))
    assert rigid.decision != "approved"
    assert rigid.conflict is not None and rigid.conflict.obstacle_id == "ball"
    assert rigid.conflict.clearance_m == pytest.approx(kinematic.min_clearance_m, abs=1e-6)


def test_a_plan_whose_corners_need_more_than_the_tube_is_refused():
    sc = scene(plant={**ISSUE_PLANT, "tube_m": 0.05})  # less than the controller's share alone
    agent, sup = UavAgent(sc, "a"), Supervisor(sc)
    sup.on_state(agent.state_report(0.0))
    proposal = agent.propose()
    assert rounding_bound_m(proposal.states, proposal.dt_s) + TRACKING_SHARE_M > 0.05
    assert sup.review(proposal).decision != "approved"
    assert "its corners need a tube" in sup.events[0]["text"]


def _approved(sc: Scenario):
    agent, sup = UavAgent(sc, "a"), Supervisor(sc)
    sup.on_state(agent.state_report(0.0))
    verdict = sup.review(agent.propose())
    assert verdict.decision == "approved"
    agent.on_verdict(verdict)
    sup.confirm("a", verdict.plan_id)
    return agent.approved, sup


def _report(plan, t_s: float, offset_m: float, track_offset_m: float = 0.0) -> UavState:
    """A report on the plan's segments at t_s, `offset_m` off along x; its 10 Hz track too,
    `track_offset_m` off."""

    def at(t):
        x = np.zeros(12)
        x[0:3] = [np.interp(t, plan.times_s, plan.states[:, j]) for j in range(3)]
        x[3:6] = plan.states[int(t), 3:6]
        return x

    state = at(t_s)
    state[0] += offset_m
    times = t_s - 1 + np.arange(1, 10) / 10
    shift = np.zeros(12)
    shift[0] = track_offset_m
    track = np.array([np.concatenate([[t], at(t) + shift]) for t in times])
    return UavState(uav_id="a", sim_time_s=t_s, state=state, plan_id=plan.plan_id, track=track)


@pytest.mark.parametrize(("offset", "track_offset", "deviates"), [
    (0.45, 0.0, False),  # inside the 0.5 m tube: no deviation (the kinematic tolerance is 0.1)
    (0.55, 0.0, True),  # outside it at the tick
    (0.0, 0.6, True),  # outside it between ticks: the 10 Hz samples are checked too
])  # fmt: skip
def test_a_report_outside_the_tube_is_a_deviation_and_a_replan_from_there(
    offset, track_offset, deviates
):
    assert DEVIATION_TOLERANCE_M < 0.45
    plan, sup = _approved(scene(plant=ISSUE_PLANT))
    sup.on_state(_report(plan, 1.0, offset, track_offset))
    kinds = [e["kind"] for e in sup.events]
    assert ("deviation" in kinds) == deviates, sup.events
    verdicts = sup.monitor(1.0)
    if deviates:
        assert [v.decision for v in verdicts] == ["hold"]  # to its goal, from where it is
        assert "deviation" in verdicts[0].reason
        np.testing.assert_allclose(verdicts[0].hold_target_m, [5, 25, 5])
    else:
        assert verdicts == []


def test_reached_uses_the_plants_goal_tolerance():
    plan, sup = _approved(scene(plant=ISSUE_PLANT))
    end = plan.steps
    x = np.zeros(12)
    x[0:3] = plan.states[-1, 0:3] + [0.25, 0, 0]  # 0.25 m off the goal, at rest
    x[3:6] = [0.05, 0, 0]  # gusts keep it moving a little: at rest below 0.1 m/s
    sup.on_state(UavState(uav_id="a", sim_time_s=float(end), state=x, plan_id=plan.plan_id))
    assert sup.summary()["uavs"]["a"]["reached"] is True
    # The kinematic replay keeps 0.1 m (and 1e-6 m/s): moving at 0.05 m/s is not at rest,
    plan, sup = _approved(scene())
    sup.on_state(UavState(uav_id="a", sim_time_s=float(end), state=x, plan_id=plan.plan_id))
    assert sup.summary()["uavs"]["a"]["reached"] is False
    # ... and at rest 0.09 m off the goal is within it.
    plan, sup = _approved(scene())
    still = np.zeros(12)
    still[0:3] = plan.states[-1, 0:3] + [0.09, 0, 0]
    sup.on_state(UavState(uav_id="a", sim_time_s=float(end), state=still, plan_id=plan.plan_id))
    assert sup.summary()["uavs"]["a"]["reached"] is True


def test_starts_and_goals_keep_the_tube_too():
    """Starts within safety radius + tube of an obstacle, or two starts (goals) within twice
    that, would be in conflict at once: refused with the rigid body, as without the tube."""
    near_ball = {**BALL, "position_m": [5, 6.75, 5]}  # its surface 0.75 m from the start
    assert scene(obstacles=[near_ball]).plant.tube_m == 0  # fine for the replay
    with pytest.raises(ScenarioError) as exc:
        scene(plant=ISSUE_PLANT, obstacles=[near_ball])
    assert exc.value.key == 'uav[0] ("a").start_m'
    assert "less than safety_radius_m + plant.tube_m = 1.0" in str(exc.value)
    data = scene_data(plant=ISSUE_PLANT)
    data["uav"].append({"id": "b", "start_m": [6.5, 5, 5], "goal_m": [15, 25, 5]})
    with pytest.raises(ScenarioError) as exc:
        Scenario.from_dict(data)
    assert exc.value.key == 'uav[1] ("b").start_m'
    assert "2 x (safety_radius_m + plant.tube_m) = 2.0" in str(exc.value)
    del data["plant"]
    assert len(Scenario.from_dict(data).uavs) == 2  # 1.5 m apart: fine for the replay


@pytest.mark.slow
def test_in_a_storm_the_flight_leaves_the_tube_and_the_gcu_replans_from_there():
    """windy_case2 in gusts of 2 m/s with +40 % mass and drag 0.5 N s/m, tube 0.4 m: the
    vehicle is blown out of the tube; each deviation is answered at once by a replan from the
    reported state (the existing logic), and the flown path stays clear."""
    data = Scenario.load("windy_case2").to_dict()
    data["wind"]["gust_std_mps"] = 2.0
    data["plant"].update(tube_m=0.4, mass_error=0.4, drag_n_per_mps=0.5)
    sc = Scenario.from_dict(data)
    res = run_scenario(sc)
    events = res.events
    deviations = [i for i, e in enumerate(events) if e["kind"] == "deviation"]
    assert deviations and all("(tube 0.4 m)" in events[i]["text"] for i in deviations)
    for i in deviations:  # the next event of the UAV: a verdict to plan again from there
        after = events[i + 1]
        assert after["kind"] in ("intermediate_goals", "hold"), after
        assert after["text"].startswith("plan again from where it is"), after
    u = res.summary["uavs"]["uav1"]
    assert u["max_tracking_error_m"] > sc.plant.tube_m  # what the tube did not contain
    assert res.summary["ok"] and u["collisions"] == 0


def _recorded(name: str, out):
    from test_recording import read_rows

    from dcuav.common.cli import main

    assert main(["run", name, "--in-process", "--out", str(out), "--quiet"]) in (0, 1)
    return read_rows(out / "recording.rrd"), json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def windy_recording(tmp_path_factory):
    """windy_case2 flown in-process with its recording: (rows, summary, run.json, the
    recording's blueprint as text)."""
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    out = tmp_path_factory.mktemp("windy")
    rows, summary = _recorded("windy_case2", out)
    reader = RrdReader(out / "recording.rrd")
    (blueprint,) = reader.blueprints()
    layout = "\n".join(
        str(chunk.to_record_batch().to_pylist()) for chunk in reader.store(store=blueprint).stream()
    )
    return rows, summary, json.loads((out / "run.json").read_text()), layout


@pytest.mark.slow
def test_the_recording_shows_the_tube_the_wind_and_the_10_hz_flown_path(tmp_path, windy_recording):
    from test_recording import with_component

    rows, summary, _, _ = windy_recording
    tube = with_component(rows["/world/uavs/uav1/body/tube"], "Ellipsoids3D:half_sizes")
    assert tube and tube[0]["Ellipsoids3D:half_sizes"] == [[1.0, 1.0, 1.0]]  # 0.5 + 0.5 m
    wind = with_component(rows["/world/wind"], "Arrows3D:vectors")
    assert wind[0]["static"] and wind[0]["Arrows3D:vectors"] == [[1.0, -0.5, 0.0]]
    flown = with_component(rows["/world/uavs/uav1/flown"], "Points3D:positions")
    assert len(flown) == len(summary["uavs"]["uav1"]["flown"])  # every 10 Hz sample
    rows, _ = _recorded("case1", tmp_path / "case1")  # the replay: none of them
    assert "/world/uavs/uav1/body/tube" not in rows and "/world/wind" not in rows
    assert not [e for e in rows if "wind" in e]  # no gusts either: the replay has no wind


@pytest.mark.slow
def test_the_recording_shows_the_gusts_each_uav_met(windy_recording):
    """The wind at the UAV over time (/world/wind/uav1: an arrow from where it was, as the mean
    wind's, 1 m per m/s; /uavs/uav1/wind/wind_mps: its components) is the true wind of its
    plant at each 10 Hz sample, changes over time, and has the statistics of [wind].

    Tolerances. The arrows are float32 in Rerun (1e-6 m/s at these speeds), the series
    float64. The gust g is a Gauss-Markov process of correlation time tau = gust_time_s: over a
    flight of T s it gives about n = T / (2 tau) independent samples per axis (9 here, 27 over
    the three axes). Its RMS about the scenario's mean (no sample mean subtracted: unbiased for
    sigma^2) then has a relative standard error of about 1 / sqrt(2 n) = 0.14, and the sample
    mean a standard error of sigma / sqrt(n) per axis: both are asked to hold to 3 standard
    errors (300 seeded OU flights of 35 s gave an RMS within 0.34 sigma of sigma, at most:
    the count is conservative, the variance's own effective count being T / tau)."""
    from test_recording import POS_ATOL_M, with_component

    from dcuav.common.recording.recorder import SIM_TIME

    rows, summary, run, layout = windy_recording
    assert "+ /uavs/uav1/wind/wind_mps" in layout  # a plot of its own in the UAV's tab
    sc = Scenario.load("windy_case2")
    spec = sc.plant.wind
    arrows = with_component(rows["/world/wind/uav1"], "Arrows3D:vectors")
    (style,) = [r for r in rows["/world/wind/uav1"] if r["static"]]
    (mean_arrow,) = with_component(rows["/world/wind"], "Arrows3D:colors")
    assert style["Arrows3D:colors"] == mean_arrow["Arrows3D:colors"]  # drawn as the mean's
    arrows = [r for r in arrows if not r["static"]]
    times = np.array([r[SIM_TIME] for r in arrows])
    vectors = np.array([r["Arrows3D:vectors"][0] for r in arrows])
    series = with_component(rows["/uavs/uav1/wind/wind_mps"], "Scalars:scalars")
    assert [r[SIM_TIME] for r in series] == times.tolist()
    wind = np.array([r["Scalars:scalars"] for r in series])
    # The truth: the plant's own wind at every sample the UAV reported (all but the ticks,
    # whose states go in the state field, not the track).
    flown = np.array(summary["uavs"]["uav1"]["flown"])
    samples = flown[np.abs(flown[:, 0] - np.rint(flown[:, 0])) > 1e-9]
    np.testing.assert_allclose(times, samples[:, 0], atol=1e-9)
    truth = _true_wind(sc, "uav1", times)
    np.testing.assert_allclose(wind, truth, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vectors, truth, rtol=0, atol=1e-6)
    origins = np.array([r["Arrows3D:origins"][0] for r in arrows])
    np.testing.assert_allclose(origins, samples[:, 1:4], atol=POS_ATOL_M)  # at the UAV
    # It changes over time: no two samples alike, and every component moves.
    assert len(np.unique(wind, axis=0)) == len(wind) and np.all(np.ptp(wind, axis=0) > 0.5)
    # Its statistics against [wind] (tolerances in the docstring).
    duration = times[-1] - times[0]
    n = duration / (2 * spec.gust_time_s)
    assert n > 8  # a 35 s flight
    gust = wind - np.asarray(spec.mean_mps)
    rms = float(np.sqrt(np.mean(gust**2)))
    assert abs(rms / spec.gust_std_mps - 1) <= 3 / np.sqrt(2 * 3 * n), rms
    assert np.all(np.abs(gust.mean(axis=0)) <= 3 * spec.gust_std_mps / np.sqrt(n))
    # run.json's statistics are those of the same samples (summary.json has none: its contract).
    stats = run["wind"]["uav1"]
    assert stats["samples"] == len(wind)
    np.testing.assert_allclose(stats["mean_mps"], wind.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats["std_mps"], wind.std(axis=0, ddof=1), rtol=1e-12)
    assert stats["max_speed_mps"] == pytest.approx(np.linalg.norm(wind, axis=1).max())
    assert not any("wind" in key for key in summary["uavs"]["uav1"])
