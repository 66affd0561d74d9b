"""Recordings are checked by reading them back (`rerun.chunk.RrdReader`), in Rerun's strict mode.

First tier: a synthetic flight fed straight into `Recorder`, whose ground truth the test knows.
Second tier: the logger process role over real Zenoh sessions on loopback. Third tier (slow):
the recording of a real `dcuav run`, compared with its `summary.json`.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from dcuav.common.bench.recording import file_growth, synthetic_flight
from dcuav.common.domain.model import get_params, rotor_speeds
from dcuav.common.domain.scenario import to_toml
from dcuav.common.recording.recorder import (
    BODY_SCALE,
    DC_ITERATION,
    SIM_TIME,
    Recorder,
    RecordingError,
    default_blueprint,
    euler_to_quaternion_xyzw,
)

# Rerun stores positions as float32: 60 m carries a rounding error of ~4e-6 m.
POS_ATOL_M = 1e-4


@pytest.fixture(autouse=True)
def strict_rerun():
    """Rerun's strict mode (a wrong argument raises instead of warning), restored after."""
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


# ---------------------------------------------------------------------------------------------
# Reading a recording back.
def _seconds(value) -> float:
    return value.total_seconds()


def read_rows(path: Path) -> dict[str, list[dict]]:
    """Every row of the recording store, by entity path: {"sim_time": s | None,
    "dc_iteration": int | None, "static": bool, <component>: value}. Sorted by sim_time
    (static rows first), then by dc_iteration."""
    store = RrdReader(path).store()
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n != "rerun.controls.RowId"]
        for row in batch.select(names).to_pylist():
            out = {"static": chunk.is_static}
            for name, value in row.items():
                if name == SIM_TIME:
                    out[SIM_TIME] = None if value is None else _seconds(value)
                elif name in (DC_ITERATION, "log_time") or value is not None:
                    out[name] = value
            out.setdefault(SIM_TIME, None)
            out.setdefault(DC_ITERATION, None)
            rows[chunk.entity_path].append(out)
    for entity_rows in rows.values():
        entity_rows.sort(
            key=lambda r: (
                not r["static"],
                -math.inf if r[SIM_TIME] is None else r[SIM_TIME],
                r[DC_ITERATION] or 0,
            )
        )
    return dict(rows)


def with_component(rows: list[dict], component: str) -> list[dict]:
    return [r for r in rows if component in r]


def entries(rows: list[dict], component: str) -> list[dict]:
    """Rows that draw something (an empty row ends what an earlier one showed)."""
    return [r for r in rows if r.get(component)]


def latest_at(rows: list[dict], component: str, t_s: float) -> dict:
    """The row a viewer shows at time `t_s` (latest-at semantics; static wins)."""
    candidates = with_component(rows, component)
    static = [r for r in candidates if r["static"]]
    if static:
        return static[-1]
    before = [r for r in candidates if r[SIM_TIME] is not None and r[SIM_TIME] <= t_s + 1e-9]
    assert before, f"nothing logged for {component} at or before t={t_s}"
    return before[-1]


def record_synthetic(path: Path, **kwargs):
    rec = rr.RecordingStream("dcuav", recording_id="test-synthetic")
    n_uavs = kwargs.get("n_uavs", 2)
    rec.save(path, default_blueprint=default_blueprint([f"uav{i + 1}" for i in range(n_uavs)]))
    flight = synthetic_flight(Recorder(rec), **kwargs)
    rec.flush()
    rec.disconnect()
    return flight


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    before = rr.strict_mode()
    rr.set_strict_mode(True)  # module-scoped fixtures run before the function-scoped one
    try:
        path = tmp_path_factory.mktemp("rec") / "recording.rrd"
        flight = record_synthetic(path, steps=25, n_uavs=2, n_obstacles=3, replan_every=10)
    finally:
        rr.set_strict_mode(before)
    return path, flight, read_rows(path)


# ---------------------------------------------------------------------------------------------
# Tier 1: a synthetic flight.
def test_entity_paths(synthetic):
    _, flight, rows = synthetic
    expected = {"/world", "/world/bounds", "/events"}
    for ob in flight.obstacles:
        expected.add(f"/world/obstacles/{ob.id}")
    for u in flight.starts:
        for leaf in ("body", "body/safety", "flown", "plan", "rejected", "proposal", "start",
                     "goal", "intermediate_goals"):  # fmt: skip
            expected.add(f"/world/uavs/{u}/{leaf}")
        for entity in ("controls/u1_N", "controls/u2_u4_Nm", "rotors/w1_w4_radps"):
            expected.add(f"/uavs/{u}/{entity}")
        expected |= {
            f"/uavs/{u}/convergence/log10_residual",
            f"/uavs/{u}/convergence/lambda",
            f"/uavs/{u}/planner/iterations",
            f"/uavs/{u}/planner/log10_max_residual",
        }
    recorded = {p for p in rows if not p.startswith("/__")}
    assert recorded == expected


def test_flown_path_equals_flight(synthetic):
    _, flight, rows = synthetic
    for u, flown in flight.flown.items():
        pts = with_component(rows[f"/world/uavs/{u}/flown"], "Points3D:positions")
        got = np.array([[r[SIM_TIME], *r["Points3D:positions"][0]] for r in pts])
        np.testing.assert_allclose(got, np.array(flown), atol=POS_ATOL_M)
        # One segment per step after the first, joining consecutive points: the path is
        # drawn from one small row per step, never re-logged whole.
        segs = with_component(rows[f"/world/uavs/{u}/flown"], "LineStrips3D:strips")
        assert len(segs) == len(flown) - 1
        for r, (a, b) in zip(segs, zip(flown[:-1], flown[1:], strict=True), strict=True):
            np.testing.assert_allclose(r["LineStrips3D:strips"][0], [a[1:], b[1:]], atol=POS_ATOL_M)


def test_one_plan_entry_per_plan(synthetic):
    _, flight, rows = synthetic
    for u in flight.starts:
        approved = entries(rows[f"/world/uavs/{u}/plan"], "LineStrips3D:strips")
        rejected = entries(rows[f"/world/uavs/{u}/rejected"], "LineStrips3D:strips")
        assert len(approved) == flight.approved[u] == 3  # t = 0, 10, 20 for 25 steps
        assert len(rejected) == flight.rejected[u] == 1
        assert all(len(r["LineStrips3D:strips"][0]) == 11 for r in approved)  # N + 1 states
        goals = with_component(rows[f"/world/uavs/{u}/intermediate_goals"], "Points3D:positions")
        np.testing.assert_allclose(
            [r["Points3D:positions"][0] for r in goals], flight.intermediate_goals[u],
            atol=POS_ATOL_M,
        )  # fmt: skip


def test_obstacles_at_their_positions(synthetic):
    _, flight, rows = synthetic
    for ob in flight.obstacles:
        ob_rows = rows[f"/world/obstacles/{ob.id}"]
        arch = "Ellipsoids3D" if ob.shape == "sphere" else "Boxes3D"
        for t in (0.0, 3.0, 7.5, 25.0):  # 7.5 s: between steps the viewer shows step 7
            row = latest_at(ob_rows, f"{arch}:centers", t)
            shown_t = math.floor(t) if ob.moving else 0.0
            np.testing.assert_allclose(
                row[f"{arch}:centers"][0], ob.center_at(shown_t), atol=POS_ATOL_M
            )
            half = row[f"{arch}:half_sizes"][0]
            if ob.shape == "sphere":
                np.testing.assert_allclose(half, [ob.radius_m] * 3, atol=1e-6)
            else:
                np.testing.assert_allclose(half, ob.size_m / 2, atol=1e-6)
                rot = row["Boxes3D:rotation_axis_angles"][0]
                assert rot["axis"] == [0.0, 0.0, 1.0]
                assert rot["angle"] == pytest.approx(ob.yaw_rad, abs=1e-6)
        assert all(r["static"] for r in ob_rows) == (not ob.moving)


def test_uav_pose_and_series(synthetic):
    _, flight, rows = synthetic
    steps = len(flight.flown["uav1"]) - 1
    body = with_component(rows["/world/uavs/uav1/body"], "Transform3D:translation")
    assert len(body) == steps + 1
    np.testing.assert_allclose(
        [r["Transform3D:translation"][0] for r in body],
        [f[1:] for f in flight.flown["uav1"]], atol=POS_ATOL_M,
    )  # fmt: skip
    q = np.array(body[3]["Transform3D:quaternion"][0])
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-6)
    for entity, width in (
        ("controls/u1_N", 1),
        ("controls/u2_u4_Nm", 3),
        ("rotors/w1_w4_radps", 4),
    ):
        series = with_component(rows[f"/uavs/uav1/{entity}"], "Scalars:scalars")
        assert [r[SIM_TIME] for r in series] == [float(k) for k in range(steps)]
        assert all(len(r["Scalars:scalars"]) == width for r in series)
        style = rows[f"/uavs/uav1/{entity}"][0]
        assert style["static"] and len(style["SeriesLines:names"]) == width
    for u, its in flight.iterations.items():
        lam = with_component(rows[f"/uavs/{u}/convergence/lambda"], "Scalars:scalars")
        res = with_component(rows[f"/uavs/{u}/convergence/log10_residual"], "Scalars:scalars")
        assert len(lam) == sum(its) and len(res) == sum(n + 1 for n in its)
        # The dc_iteration timeline continues from plan to plan, never overlapping.
        idx = [r[DC_ITERATION] for r in res]
        assert idx == list(range(len(idx)))
        assert all(r[SIM_TIME] is None for r in lam)  # convergence never touches sim_time
        assert res[0]["Scalars:scalars"] == [0.0]  # log10 of the initial residual 1.0
        iters = with_component(rows[f"/uavs/{u}/planner/iterations"], "Scalars:scalars")
        assert [r["Scalars:scalars"][0] for r in iters] == its


def test_events_and_static_scene(synthetic):
    _, flight, rows = synthetic
    events = with_component(rows["/events"], "TextLog:text")
    levels = [r["TextLog:level"][0] for r in events]
    # flight.events plain events + one DEBUG line per plan on dc_iteration
    assert len(events) == flight.events + sum(len(v) for v in flight.iterations.values())
    assert "WARN" in levels and "INFO" in levels
    bounds = rows["/world/bounds"][0]
    assert bounds["static"]
    np.testing.assert_allclose(bounds["Boxes3D:centers"][0], (flight.bounds_max_m) / 2)
    start = rows["/world/uavs/uav1/start"][0]
    np.testing.assert_allclose(start["Points3D:positions"][0], flight.starts["uav1"])


def _unpack(rgba: int) -> tuple[int, int, int, int]:
    return (rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255, rgba & 255


def test_every_series_has_one_style_one_name_and_its_own_colour(synthetic):
    """Issue 12: each series of a plot has its own colour and a readable name with its unit,
    and one style only (a SeriesLines beside a nameless SeriesPoints made a second legend
    entry); the colours of a series are the same for every UAV, the thrust takes the UAV's."""
    _, flight, rows = synthetic
    colors = {}
    for u in flight.starts:
        for entity, n, unit in (
            ("controls/u1_N", 1, "(N)"),
            ("controls/u2_u4_Nm", 3, "(N m)"),
            ("rotors/w1_w4_radps", 4, "(rad/s)"),
            ("convergence/log10_residual", 1, "residual"),
            ("convergence/lambda", 1, "lambda"),
            ("planner/iterations", 1, "iterations"),
            ("planner/log10_max_residual", 1, "residual"),
        ):
            (style,) = [r for r in rows[f"/uavs/{u}/{entity}"] if r["static"]]
            kinds = [k for k in ("SeriesLines", "SeriesPoints") if f"{k}:names" in style]
            assert len(kinds) == 1, (u, entity, kinds)
            names, rgba = style[f"{kinds[0]}:names"], style[f"{kinds[0]}:colors"]
            assert len(names) == len(set(names)) == n and len(set(rgba)) == len(rgba) == n
            assert all(name.startswith(f"{u} ") and unit in name for name in names)
            colors[u, entity] = rgba
    for entity in ("controls/u2_u4_Nm", "rotors/w1_w4_radps"):
        assert colors["uav1", entity] == colors["uav2", entity]
    for u in flight.starts:  # the thrust in the UAV's colour, that of its flown path
        (flown,) = [r for r in rows[f"/world/uavs/{u}/flown"] if r["static"]]
        assert colors[u, "controls/u1_N"] == flown["LineStrips3D:colors"]
    assert colors["uav1", "controls/u1_N"] != colors["uav2", "controls/u1_N"]


def test_flown_path_and_plan_look_different(synthetic):
    """The flown path and the current plan overlap where the plan was flown: different colours
    and a thicker flown line (radii in UI points, negative)."""
    _, _, rows = synthetic
    (flown,) = [r for r in rows["/world/uavs/uav1/flown"] if r["static"]]
    (plan,) = [r for r in rows["/world/uavs/uav1/plan"] if r["static"]]
    (rejected,) = [r for r in rows["/world/uavs/uav1/rejected"] if r["static"]]
    lines = [r["LineStrips3D:colors"][0] for r in (flown, plan, rejected)]
    assert len(set(lines)) == 3
    assert flown["LineStrips3D:radii"][0] < plan["LineStrips3D:radii"][0] < 0
    assert flown["Points3D:colors"] != plan["Points3D:colors"]
    # The plan is a light tint of the UAV's colour: every channel at least as bright.
    assert all(p >= f for p, f in zip(_unpack(lines[1]), _unpack(lines[0]), strict=True))


def test_rotor_speeds_are_magnitudes(synthetic):
    """Signed speeds alternate by spin (two of four below zero): the plot shows |w_i|."""
    _, _, rows = synthetic
    w = with_component(rows["/uavs/uav1/rotors/w1_w4_radps"], "Scalars:scalars")
    assert w and all(v > 0 for r in w for v in r["Scalars:scalars"])


def test_intermediate_goals_are_labelled(synthetic):
    _, flight, rows = synthetic
    for u, goals in flight.intermediate_goals.items():
        rows_u = with_component(rows[f"/world/uavs/{u}/intermediate_goals"], "Points3D:labels")
        assert [r["Points3D:labels"] for r in rows_u] == [
            [f"{u} IG{n} t=0 s"] for n in range(1, len(goals) + 1)
        ]


def test_the_body_is_drawn_to_the_world_scale_and_only_with_a_pose(synthetic):
    """Issue 12: the body is sized from the world bounds, not a 1 m glyph; and its drawing
    (and its safety sphere) has no static geometry and no row before its first pose on any
    timeline: a drawing without a transform is drawn at the origin."""
    _, flight, rows = synthetic
    span = float(np.max(flight.bounds_max_m - flight.bounds_min_m))
    for u in flight.starts:
        body = rows[f"/world/uavs/{u}/body"]
        drawn = with_component(body, "Boxes3D:half_sizes")
        assert drawn and not any(r["static"] for r in drawn)
        arm = max(h[0] for r in drawn for h in r["Boxes3D:half_sizes"])
        assert arm == pytest.approx(BODY_SCALE * span, rel=1e-6)  # float32
        assert not any(r["static"] for r in with_component(body, "Ellipsoids3D:half_sizes"))
        safety = with_component(rows[f"/world/uavs/{u}/body/safety"], "Ellipsoids3D:half_sizes")
        assert safety and not any(r["static"] for r in safety)
        poses = with_component(body, "Transform3D:translation")
        for timeline in (SIM_TIME, DC_ITERATION):
            first_pose = min((r[timeline] for r in poses if r[timeline] is not None), default=None)
            for r in drawn + safety:
                if r[timeline] is not None:
                    assert first_pose is not None and r[timeline] >= first_pose, (u, timeline)


def test_no_wall_clock_timeline(synthetic):
    """Only sim_time and dc_iteration: on a log_time timeline the 3D view showed half the data
    (what `log` stamped) and bodies without a pose."""
    _, _, rows = synthetic
    assert not any("log_time" in r for e, rs in rows.items() for r in rs if e != "/__properties")


def test_convergence_is_outside_the_3d_view():
    """The 3D view shows /world only; the series (convergence and the controls) live under
    /uavs, so picking dc_iteration leaves the 3D view with what /world holds on it."""
    bp = default_blueprint(["uav1", "uav2"], bounds_m=([0, 0, 0], [30, 50, 60]))
    (world,) = [v for v in _views(bp.root_container) if isinstance(v, rrb.Spatial3DView)]
    assert str(world.origin) == "/world" and world.contents == "$origin/**"
    plots = [v for v in _views(bp.root_container) if isinstance(v, rrb.TimeSeriesView)]
    assert len(plots) == 2 * 4  # per UAV: thrust, torques, rotors, planner (in tabs)
    for v in plots:
        assert all(str(c).startswith("+ /uavs/") for c in v.contents), v.contents


def _views(container):
    for part in container.contents:
        if isinstance(part, rrb.Container):
            yield from _views(part)
        else:
            yield part


def test_blueprint_is_in_the_file(synthetic):
    path, _, _ = synthetic
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    summary = reader.store(store=bp).summary()
    assert "TimePanelBlueprint:timeline" in summary
    # The trails are history overrides on single entities of the 3D view.
    for u in ("uav1", "uav2"):
        assert f"ViewContents/overrides/world/uavs/{u}/flown/visualizers" in summary
    assert summary.count("class_identifier") >= 6  # 3D + 4 plots + text log


def test_quaternion_matches_rotation_matrix():
    # Independent reference: R = Rz(psi) Ry(theta) Rx(phi) built from elementary rotations.
    phi, theta, psi = 0.3, -0.2, 1.1
    x, y, z, w = euler_to_quaternion_xyzw(phi, theta, psi)
    r_q = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    np.testing.assert_allclose(r_q, rz @ ry @ rx, atol=1e-12)  # float64 round-off only


def test_bad_input_is_refused(tmp_path):
    rec = rr.RecordingStream("dcuav", recording_id="bad")
    rec.save(tmp_path / "bad.rrd")
    r = Recorder(rec)
    r.add_uav("uav1", [0, 0, 0], [1, 1, 1])
    with pytest.raises(RecordingError, match="unknown UAV"):
        r.log_uav_state("uav9", 0.0, np.zeros(12))
    with pytest.raises(RecordingError, match="shape"):
        r.log_plan("uav1", 0.0, np.zeros((4, 5)), approved=True)
    with pytest.raises(RecordingError, match="unknown shape"):
        r.log_obstacle(0.0, "o", "cone", [0, 0, 0])
    with pytest.raises(RecordingError, match="finite"):
        r.log_uav_state("uav1", 0.0, np.full(12, np.nan))
    rec.disconnect()


def test_file_grows_linearly():
    g = file_growth((40, 160), n_uavs=2, n_obstacles=3)
    # A path re-logged whole each step would make bytes/step grow 4x between these lengths;
    # compression and chunk boundaries leave some slack around 1.
    assert 0.6 < g["per_step_ratio_last_first"] < 1.4, g


# ---------------------------------------------------------------------------------------------
# Tier 2: the run's messages, in process and over Zenoh.
SCENARIO = {
    "scenario": {"name": "rectest", "steps": 4, "dt_s": 1.0, "params": "paper",
                 "duration_s": 20, "safety_radius_m": 0.5},
    "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [30, 50, 60]},
    "uav": [{"id": "uav1", "start_m": [5, 7, 2], "goal_m": [10, 33, 45]}],
    "obstacle": [
        {"id": "ball1", "shape": "sphere", "radius_m": 1.5, "position_m": [7, 15, 18],
         "velocity_mps": [0, 0.5, 0]},
        {"id": "box1", "shape": "box", "size_m": [2, 1, 3], "yaw_rad": 0.3,
         "position_m": [20, 30, 30]},
    ],
}  # fmt: skip


def scenario():
    from dcuav.common.domain.scenario import Scenario

    return Scenario.from_dict(SCENARIO, source="test_recording")


def run_messages(sc, steps: int = 4):
    """The messages of a small run, in the order the in-process loop produces them: plan 0 is
    refused with an intermediate goal, plan 1 approved and flown; obstacles every tick."""
    from dcuav.common.domain.messages import ObstacleStates, PlanProposal, UavState, Verdict
    from dcuav.common.net import wire

    u = sc.uavs[0]
    start = np.r_[u.start_m, np.zeros(9)]

    def proposal(pid: int, t: float, x0: np.ndarray) -> PlanProposal:
        states = np.linspace(x0, np.r_[u.goal_m, np.zeros(9)], steps + 1)
        controls = np.tile([5.0, 1e-3, -1e-3, 0.0], (steps, 1)) + 0.1 * np.arange(steps)[:, None]
        return PlanProposal(
            uav_id=u.id, plan_id=pid, sim_time_s=t, dt_s=sc.dt_s, purpose="goal",
            target_m=np.array(u.goal_m), intermediate_goals_m=np.zeros((0, 3)),
            leg_ends=(steps,), states=states, controls=controls, max_residual=1e-7,
        )  # fmt: skip

    def obstacles(t: float) -> ObstacleStates:
        return ObstacleStates(
            sim_time_s=t, ids=("ball1", "box1"), shapes=("sphere", "box"),
            positions_m=np.array([[7, 15 + 0.5 * t, 18], [20, 30, 30]], dtype=float),
            velocities_mps=np.array([[0, 0.5, 0], [0, 0, 0]], dtype=float),
            half_sizes_m=np.array([[1.5] * 3, [1.0, 0.5, 1.5]]), yaw_rad=np.array([0.0, 0.3]),
        )  # fmt: skip

    p0 = proposal(0, 0.0, start)
    p1 = proposal(1, 0.0, start)
    msgs = [
        obstacles(0.0),
        UavState(u.id, 0.0, start),
        p0,
        Verdict(
            u.id,
            0,
            0.0,
            "intermediate_goals",
            intermediate_goals_m=np.array([[6, 13, 20.0]]),
            safe=False,
            reason="test conflict",
        ),  # fmt: skip
        p1,
        p1,  # the same proposal seen twice (two keys): recorded once
        Verdict(u.id, 1, 0.0, "approved", min_clearance_m=1.7),
    ]
    for k in range(1, steps + 1):
        msgs += [obstacles(float(k)), UavState(u.id, float(k), p1.states[k], plan_id=1)]
    msgs.insert(3, UavState(u.id, 0.0, start))  # a state reported twice in one tick
    msgs += [
        wire.RunEvent(float(steps), "gcu", "info", "uav1 reached its goal"),
        wire.RunDone(float(steps), "all goals reached", True, "{}"),
    ]
    return msgs, p1


def test_recorder_consumes_run_messages(tmp_path):
    from dcuav.common.recording.recorder import Recorder, blueprint_for_scenario

    sc = scenario()
    msgs, flown_plan = run_messages(sc)
    path = tmp_path / "recording.rrd"
    rec = rr.RecordingStream("dcuav", recording_id="msgs")
    rec.save(path, default_blueprint=blueprint_for_scenario(sc))
    recorder = Recorder.for_scenario(rec, sc)
    for msg in msgs:
        recorder.record(msg)
    rec.flush()
    rec.disconnect()
    check_message_recording(path, flown_plan)


def check_message_recording(path: Path, flown_plan) -> None:
    rows = read_rows(path)
    flown = with_component(rows["/world/uavs/uav1/flown"], "Points3D:positions")
    np.testing.assert_allclose(
        [r["Points3D:positions"][0] for r in flown], flown_plan.states[:, 0:3], atol=POS_ATOL_M
    )
    assert [r[SIM_TIME] for r in flown] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert len(entries(rows["/world/uavs/uav1/plan"], "LineStrips3D:strips")) == 1
    rejected = with_component(rows["/world/uavs/uav1/rejected"], "LineStrips3D:strips")
    # Refused at t = 0, shown until the next state (t = 1 s), then an empty row.
    assert [(r[SIM_TIME], len(r["LineStrips3D:strips"])) for r in rejected] == [(0.0, 1), (1.0, 0)]
    ig = with_component(rows["/world/uavs/uav1/intermediate_goals"], "Points3D:positions")
    np.testing.assert_allclose(ig[0]["Points3D:positions"][0], [6, 13, 20], atol=POS_ATOL_M)
    # Controls of the approved plan at the instants it was flown from (t = 1..3; at t = 4 the
    # plan has ended), rotor speeds from the model with the scenario's parameters.
    u1 = with_component(rows["/uavs/uav1/controls/u1_N"], "Scalars:scalars")
    assert [(r[SIM_TIME], r["Scalars:scalars"][0]) for r in u1] == [
        (float(k), pytest.approx(flown_plan.controls[k, 0])) for k in (1, 2, 3)
    ]
    torques = with_component(rows["/uavs/uav1/controls/u2_u4_Nm"], "Scalars:scalars")
    np.testing.assert_allclose(torques[0]["Scalars:scalars"], flown_plan.controls[1, 1:])
    w = with_component(rows["/uavs/uav1/rotors/w1_w4_radps"], "Scalars:scalars")
    p = get_params(SCENARIO["scenario"]["params"])
    np.testing.assert_allclose(
        w[0]["Scalars:scalars"], np.abs(rotor_speeds(flown_plan.controls[1], p)), rtol=1e-12
    )  # magnitudes (signs alternate by spin); float64 all the way: only round-off
    assert len(w) == 3
    # The sphere moves, the box is static: logged once, at the first tick.
    ball = with_component(rows["/world/obstacles/ball1"], "Ellipsoids3D:centers")
    assert len(ball) == 5
    np.testing.assert_allclose(
        latest_at(ball, "Ellipsoids3D:centers", 2.5)["Ellipsoids3D:centers"][0], [7, 16, 18]
    )
    box = with_component(rows["/world/obstacles/box1"], "Boxes3D:centers")
    assert len(box) == 1 and box[0]["static"]  # fixed in the scenario: on every timeline
    np.testing.assert_allclose(box[0]["Boxes3D:half_sizes"][0], [1.0, 0.5, 1.5])
    ig_labels = [r["Points3D:labels"] for r in ig]
    assert ig_labels == [["uav1 IG1 t=0 s"]]
    texts = [r["TextLog:text"][0] for r in with_component(rows["/events"], "TextLog:text")]
    assert any("intermediate goals" in t for t in texts)
    assert any("approved" in t for t in texts)
    assert any("run ended" in t for t in texts)
    assert "/scenario" in rows


def test_verdict_before_its_proposal(tmp_path):
    """On the bus a verdict may overtake the copy of its proposal: it still counts once."""
    from dcuav.common.recording.recorder import Recorder

    sc = scenario()
    msgs, _ = run_messages(sc)
    path = tmp_path / "r.rrd"
    rec = rr.RecordingStream("dcuav", recording_id="order")
    rec.save(path)
    recorder = Recorder.for_scenario(rec, sc)
    approved = [m for m in msgs if type(m).__name__ == "Verdict" and m.decision == "approved"]
    proposals = [m for m in msgs if type(m).__name__ == "PlanProposal" and m.plan_id == 1]
    recorder.record(approved[0])
    recorder.record(proposals[0])
    recorder.record(approved[0])
    rec.flush()
    rec.disconnect()
    assert recorder.counts() == {"uav1": {"plans": 1, "rejected": 0}}


def _record_messages(path: Path, msgs, sc=None) -> Recorder:
    rec = rr.RecordingStream("dcuav", recording_id=path.stem)
    rec.save(path)
    recorder = Recorder.for_scenario(rec, sc or scenario())
    for msg in msgs:
        recorder.record(msg)
    recorder.flush()
    rec.flush()
    rec.disconnect()
    return recorder


def _texts(path: Path) -> list[str]:
    return [
        r["TextLog:text"][0] for r in with_component(read_rows(path)["/events"], "TextLog:text")
    ]


def test_each_decision_is_logged_once(tmp_path):
    """Issue 12: over the bus the GCU also reports its decisions as run events (`dcuav run`
    recorded each twice, in two wordings); the verdict is the one line of each decision.
    Other run events (a UAV reached its goal) stay."""
    from dcuav.common.net import wire

    msgs, _ = run_messages(scenario())
    gcu_events = [
        wire.RunEvent(0.0, "uav1", "rejected", "plan 0 (goal): test conflict"),
        wire.RunEvent(0.0, "uav1", "intermediate_goals", "[[6, 13, 20]] (behind +0 deg x1)"),
        wire.RunEvent(0.0, "uav1", "approved", "plan 1 (goal, 0 intermediate goals): safe"),
        wire.RunEvent(0.0, "uav1", "conflict", "monitoring: conflict with ball1"),
        wire.RunEvent(4.0, "uav1", "reached", "reached its goal at t = 4 s"),
    ]
    done = msgs.index(next(m for m in msgs if type(m).__name__ == "RunDone"))
    path = tmp_path / "r.rrd"
    _record_messages(path, msgs[:done] + gcu_events + msgs[done:])
    texts = _texts(path)
    assert [t for t in texts if "plan 0" in t] == [
        "uav1: plan 0 refused -> intermediate goals IG1 [6.0, 13.0, 20.0]: test conflict"
    ]
    assert [t for t in texts if "plan 1" in t] == ["uav1: plan 1 approved, min clearance 1.70 m"]
    assert "[uav1] reached: reached its goal at t = 4 s" in texts
    assert not any("conflict with ball1" in t for t in texts)
    assert sum(t.startswith("run ended") for t in texts) == 1


def test_goals_keep_their_number_and_are_drawn_once(tmp_path):
    """A later route keeps the goals it still has to pass: the goal already drawn keeps its
    label (IG1, when it was sent), the new one is IG2; the event names both; a verdict on the
    plan being flown says so; a "continue" is logged too."""
    from dcuav.common.domain.messages import Conflict, Verdict

    msgs, flown_plan = run_messages(scenario())
    done = msgs.index(next(m for m in msgs if type(m).__name__ == "RunEvent"))
    z = np.zeros(3)
    conflict = Conflict(6.0, 4, "ball1", -0.3, z, z, z, z)
    later = [
        Verdict("uav1", 1, 2.0, "intermediate_goals", safe=False, conflict=conflict,
                intermediate_goals_m=np.array([[6, 13, 20.0], [8, 20, 30.0]])),
        Verdict("uav1", 1, 3.0, "continue", safe=False, reason="no safe route; keep plan 1"),
    ]  # fmt: skip
    path = tmp_path / "r.rrd"
    _record_messages(path, msgs[:done] + later + msgs[done:])
    rows = read_rows(path)
    goals = with_component(rows["/world/uavs/uav1/intermediate_goals"], "Points3D:labels")
    assert [(r[SIM_TIME], r["Points3D:labels"]) for r in goals] == [
        (0.0, ["uav1 IG1 t=0 s"]),
        (2.0, ["uav1 IG2 t=2 s"]),
    ]
    np.testing.assert_allclose(goals[1]["Points3D:positions"][0], [8, 20, 30], atol=POS_ATOL_M)
    texts = _texts(path)
    assert (
        "uav1: flown plan 1 in conflict -> intermediate goals IG1 [6.0, 13.0, 20.0], "
        "IG2 [8.0, 20.0, 30.0]: conflict with ball1 at t=6.0 s (clearance -0.30 m)"
    ) in texts
    assert "uav1: keeps flying plan 1: no safe route; keep plan 1" in texts


def test_plans_on_the_dc_iteration_timeline(tmp_path):
    """On dc_iteration the 3D view shows each UAV where it planned (its pose at the plan's
    first state) and the path it proposed, from the plan's first iteration on; the drawing of
    the body is there from the first of them, never before a pose."""
    import dataclasses

    msgs, _ = run_messages(scenario())
    sent, plans = [], []
    for m in msgs:
        if type(m).__name__ == "PlanProposal" and m.plan_id not in [p.plan_id for p in plans]:
            n = 3 + m.plan_id  # iterations of this plan
            states = m.states.copy()
            states[0, 6:9] = [0.1 * m.plan_id, -0.05, 0.3]  # an attitude to see
            m = dataclasses.replace(
                m, states=states, residual_history=10.0 ** -np.arange(n + 1.0),
                lambda_history=np.ones(n),
            )  # fmt: skip
            plans.append(m)
        sent.append(m)
    path = tmp_path / "r.rrd"
    _record_messages(path, sent)
    rows = read_rows(path)
    first_iterations = [0, 3 + 1]  # plan 0 has 3 iterations, 4 residuals
    proposals = entries(rows["/world/uavs/uav1/proposal"], "LineStrips3D:strips")
    assert [(r[DC_ITERATION], r[SIM_TIME]) for r in proposals] == [
        (i, None) for i in first_iterations
    ]
    assert [r["LineStrips3D:labels"] for r in proposals] == [
        ["plan 0 proposed"],
        ["plan 1 proposed"],
    ]
    body = rows["/world/uavs/uav1/body"]
    poses = [
        r for r in with_component(body, "Transform3D:translation") if r[DC_ITERATION] is not None
    ]
    assert [r[DC_ITERATION] for r in poses] == first_iterations
    for pose, proposal, plan in zip(poses, proposals, plans, strict=True):
        np.testing.assert_allclose(
            pose["Transform3D:translation"][0], plan.states[0, :3], atol=POS_ATOL_M
        )
        np.testing.assert_allclose(
            pose["Transform3D:quaternion"][0], euler_to_quaternion_xyzw(*plan.states[0, 6:9]),
            atol=1e-7,
        )  # fmt: skip
        np.testing.assert_allclose(
            proposal["LineStrips3D:strips"][0], plan.states[:, :3], atol=POS_ATOL_M
        )
    drawn = [r for r in with_component(body, "Boxes3D:half_sizes") if r[DC_ITERATION] is not None]
    assert [r[DC_ITERATION] for r in drawn] == [0] and drawn[0][SIM_TIME] is None


def test_a_fixed_obstacle_that_moves_is_refused(tmp_path):
    """An obstacle the scenario never moves is drawn static from the scenario; a state that
    puts it elsewhere (another scenario's run) is refused, the others still recorded."""
    from dcuav.common.domain.messages import ObstacleStates

    path = tmp_path / "r.rrd"
    rec = rr.RecordingStream("dcuav", recording_id="fixed")
    rec.save(path)
    recorder = Recorder.for_scenario(rec, scenario())
    moved = ObstacleStates(
        sim_time_s=1.0, ids=("ball1", "box1"), shapes=("sphere", "box"),
        positions_m=np.array([[7, 15.5, 18], [21, 30, 30]], dtype=float),
        velocities_mps=np.zeros((2, 3)),
        half_sizes_m=np.array([[1.5] * 3, [1.0, 0.5, 1.5]]), yaw_rad=np.array([0.0, 0.3]),
    )  # fmt: skip
    with pytest.raises(RecordingError, match=r"box1 at \[21.0, 30.0, 30.0\]"):
        recorder.record(moved)
    recorder.flush()
    rec.flush()
    rec.disconnect()
    rows = read_rows(path)
    ball = with_component(rows["/world/obstacles/ball1"], "Ellipsoids3D:centers")
    assert [r[SIM_TIME] for r in ball] == [1.0]
    box = with_component(rows["/world/obstacles/box1"], "Boxes3D:centers")
    assert [(r["static"], r["Boxes3D:centers"][0]) for r in box] == [(True, [20.0, 30.0, 30.0])]


@pytest.fixture
def endpoint():
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="dcuav-r-"))
    try:
        yield f"unixsock-stream/{tmp}/hub.sock"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _on_wire(keys, msg, *, step: int = 0, round_: int = 0):
    """(key, message) as the runtime carries `msg`: a proposal inside the UAV's `Answer` on
    ``uav/<id>/plan``, a verdict inside the GCU's `Turn` on ``uav/<id>/verdict``."""
    from dcuav.common.net import wire

    name = type(msg).__name__
    if name == "PlanProposal":
        return keys.uav_plan(msg.uav_id), wire.Answer(msg.uav_id, step, round_, msg)
    if name == "Verdict":
        return keys.uav_verdict(msg.uav_id), wire.Turn(msg.uav_id, step, round_, msg)
    key = {
        "ObstacleStates": keys.obstacles, "RunEvent": keys.events, "RunDone": keys.done,
    }.get(name) or keys.uav_state(msg.uav_id)  # fmt: skip
    return key, msg


def _logger_over_zenoh(
    tmp_path, endpoint, run: str, sent: list[tuple[str, bytes]], archive: list[bytes] = ()
):
    """Run `run_logger` in a thread, publish the raw `sent` payloads from a hub session, each
    on its key, and wait for the logger to end; its stats and the recording's path. The hub
    answers the run's ``archive`` queryable with the `archive` payloads, as the GCU does."""
    import threading

    from dcuav.common.net import bus, wire
    from dcuav.common.runtime.logger import run_logger

    sc = scenario()
    keys = wire.Keys(run)
    path = tmp_path / "recording.rrd"
    hub_cfg, client_cfg = bus.hub_and_client(endpoint)
    result: dict = {}
    ready = threading.Event()
    stop = threading.Event()
    with bus.open_session(hub_cfg) as hub:
        presence = bus.Inbox()
        presence.watch(hub, keys.alive_recorder)
        queries = []

        def answer(query):
            queries.append(str(query.selector))
            for payload in archive:
                query.reply(keys.archive, payload)

        queryable = hub.declare_queryable(keys.archive, answer)

        def logger():
            try:
                result["stats"] = run_logger(sc, run=keys.run, bus=client_cfg, out=path,
                                             stop=stop, on_ready=ready.set)  # fmt: skip
            except BaseException as exc:  # noqa: BLE001 - reported by the main thread
                result["error"] = exc

        thread = threading.Thread(target=logger, daemon=True)
        thread.start()
        try:
            item = presence.get(10.0)
            assert item is not None and item.alive, "the logger never announced itself"
            pubs = {key: bus.CountedPublisher(hub, key) for key in dict(sent)}
            for pub in pubs.values():
                assert pub.wait_matched(10.0)
            for key, payload in sent:
                pubs[key].put_raw(payload)
            thread.join(30.0)
            assert not thread.is_alive(), "the logger did not end on RunDone"
        finally:
            stop.set()
            thread.join(10.0)
            presence.close()
            queryable.undeclare()
    assert "error" not in result, result.get("error")
    result["stats"].queries = queries
    return result["stats"], path


def test_logger_node_over_zenoh(tmp_path, endpoint):
    """The logger process role with real Zenoh sessions on loopback: it records every valid
    message, drops and counts invalid ones, and ends on RunDone with the file complete."""
    from dcuav.common.net import wire

    msgs, flown_plan = run_messages(scenario())
    keys = wire.Keys("t-logger")
    bad = [b"\x00not msgpack", b"\x93\x01\x02\x03", wire.encode(msgs[0])[:-3]]
    sent = []
    for i, msg in enumerate(msgs):
        if i == 2:  # garbage in the middle of the run: dropped, counted, harmless
            sent += [(keys.uav_state("uav1"), payload) for payload in bad]
        key, carried = _on_wire(keys, msg)
        sent.append((key, wire.encode(carried)))
    stats, path = _logger_over_zenoh(tmp_path, endpoint, keys.run, sent)
    assert stats.done and stats.reason == "all goals reached"
    assert stats.bus["dropped"] == len(bad)
    assert stats.bus["accepted"] == len(msgs)
    check_message_recording(path, flown_plan)


@pytest.mark.parametrize("in_archive", [True, False])
def test_the_logger_takes_what_the_bus_lost_from_the_gcu_archive(tmp_path, endpoint, in_archive):
    """The recording's plans are decided by what was sent, not by timing: a proposal the bus
    never brings the logger (here: never published to it) is taken from the GCU's archive
    once the RunDone says how many there were, and recorded; one the archive lacks too is
    counted as missing. A run whose count the bus met asks nothing."""
    import dataclasses

    from dcuav.common.net import wire

    msgs, flown_plan = run_messages(scenario())
    keys = wire.Keys(f"t-archive-{in_archive:d}")
    carried = [_on_wire(keys, msg, round_=i) for i, msg in enumerate(msgs)]  # one round each
    answers = [(k, m) for k, m in carried if isinstance(m, wire.Answer)]
    assert len(answers) >= 2
    # The flown plan's answers (it is sent twice) lost: as a starved logger lost in issue 13.
    lost = [m for _, m in answers if m.proposal is flown_plan]
    assert len(lost) == 2 and len(answers) == 3
    kept = [m for _, m in answers if m.proposal is not flown_plan]
    archive = [wire.encode(m) for m in (kept + lost if in_archive else kept)]
    done = dataclasses.replace(carried[-1][1], proposals=len(answers))
    sent = [(k, wire.encode(m)) for k, m in carried[:-1] if m not in lost]
    sent.append((keys.done, wire.encode(done)))
    stats, path = _logger_over_zenoh(tmp_path, endpoint, keys.run, sent, archive)
    assert stats.done and len(stats.queries) == 1
    if in_archive:
        assert (stats.recovered, stats.missing) == (2, 0)
        check_message_recording(path, flown_plan)  # complete, as if nothing had been lost
    else:
        assert (stats.recovered, stats.missing) == (0, 2)
        with pytest.raises(AssertionError):
            check_message_recording(path, flown_plan)
    # Nothing lost: no query at all.
    full = [(k, wire.encode(m)) for k, m in carried[:-1]] + [(keys.done, wire.encode(done))]
    (tmp_path / "full").mkdir()
    stats, _ = _logger_over_zenoh(tmp_path / "full", endpoint, keys.run, full, archive)
    assert stats.done and stats.queries == [] and (stats.recovered, stats.missing) == (0, 0)


def test_logger_drops_messages_on_the_wrong_key(tmp_path, endpoint):
    """Each key carries only its message classes, and a UAV's key only that UAV's messages
    (`wire.Keys.expected_for`): a `RunDone` on another key does not end the recording, a
    `UavState` on another UAV's key is not drawn; each is dropped and counted."""
    from dcuav.common.domain.messages import UavState
    from dcuav.common.net import wire

    msgs, flown_plan = run_messages(scenario())
    keys = wire.Keys("t-impostor")
    done = msgs[-1]
    far = UavState("uav1", 0.5, np.r_[[29.0, 49.0, 59.0], np.zeros(9)])
    impostors = [
        (keys.events, done),  # a RunDone on the event log
        (keys.uav_state("uav1"), done),  # ... and on a UAV's key
        (keys.uav_state("uav2"), far),  # uav1's state on uav2's key
        (keys.uav_state("uav1"), UavState("uav2", 0.5, far.state)),  # uav2's on uav1's key
        (keys.uav_plan("uav1"), msgs[2]),  # a bare proposal where an Answer belongs
        (keys.clock, msgs[0]),  # obstacles on the clock
        (f"{keys.root}/uav/uav1/other", far),  # a key that carries nothing
    ]
    sent = [(key, wire.encode(msg)) for key, msg in impostors]
    for msg in msgs:
        key, carried = _on_wire(keys, msg)
        sent.append((key, wire.encode(carried)))
    stats, path = _logger_over_zenoh(tmp_path, endpoint, keys.run, sent)
    assert stats.done and stats.reason == "all goals reached"
    assert stats.bus["dropped"] == len(impostors), stats.bus
    assert stats.bus["accepted"] == len(msgs)
    assert stats.recorded["RunDone"] == 1
    check_message_recording(path, flown_plan)  # uav1 flown exactly as planned: no impostor
    assert not any(e.startswith("/world/uavs/uav2") for e in read_rows(path))


def test_logger_leaves_the_bus_before_it_records(tmp_path, endpoint):
    """Reception and recording are apart (`LoggerNode.receive`, then `run`): what arrives
    while no recorder can be made (rerun still starting) is queued, and once the run's
    RunDone has arrived the node leaves the bus, its token gone (the GCU waits for that),
    although nothing is recorded yet; `run` then records all of it."""
    import threading
    import time

    from dcuav.common.net import bus, wire
    from dcuav.common.runtime.logger import LoggerNode

    sc = scenario()
    msgs, flown_plan = run_messages(sc)
    keys = wire.Keys("t-apart")
    hub_cfg, client_cfg = bus.hub_and_client(endpoint)
    path = tmp_path / "recording.rrd"
    stop = threading.Event()
    with bus.open_session(hub_cfg) as hub, bus.open_session(client_cfg) as client:
        presence = bus.Inbox()
        presence.watch(hub, keys.alive_recorder)
        ended = []  # the backlog's length whenever on_end is called
        node = LoggerNode(client, keys.run, on_end=lambda: ended.append(len(node._backlog)))
        try:
            node.configure()
            item = presence.get(10.0)
            assert item is not None and item.alive, "the node never announced itself"
            _publish_run(hub, keys, msgs)
            deadline = time.monotonic() + 20.0
            node.receive(lambda: time.monotonic() > deadline, stop)  # never ready in time
            assert time.monotonic() < deadline, "receive did not end on RunDone"
            gone = presence.get(10.0)
            assert gone is not None and not gone.alive, "the token stayed up after RunDone"
            assert len(node._backlog) == len(msgs)  # every message queued, none recorded yet
            assert ended == [len(msgs)]  # the run's end was told once, before any recording
            rec = rr.RecordingStream("dcuav", recording_id="apart")
            rec.save(path)
            stats = node.run(Recorder.for_scenario(rec, sc), stop)
            rec.flush()
            rec.disconnect()
        finally:
            node.shutdown()
            presence.close()
    assert stats.done and stats.reason == "all goals reached"
    assert stats.bus["accepted"] == len(msgs) and stats.bus["dropped"] == 0
    assert ended == [len(msgs)]
    check_message_recording(path, flown_plan)


@pytest.mark.parametrize("own_session", [True, False])
def test_the_logger_lowers_its_session_priority_and_restores_it(own_session):
    """Leading a session of its own (as `dcuav run` starts the logger) it lowers its group's
    priority and puts it back at once (unprivileged, that write meets the kernel's 100 ms
    limit between two writes and is retried); in somebody else's session (a shell's) it
    leaves the group alone, also where that session has no group of its own (the kernel's
    default group, whose file reads empty: CI's first session in a container)."""
    import subprocess
    import sys
    from pathlib import Path

    if not Path("/proc/self/autogroup").exists():
        pytest.skip("no Linux autogroups here")
    code = (
        "import os, threading\n"
        "from dcuav.common.runtime.logger import autogroup_nice as nice, LowerPriority\n"
        "mine = lambda: os.getpriority(os.PRIO_PROCESS, 0)\n"
        "before = nice(), mine()\n"
        "priority = LowerPriority(7)\n"
        "priority.lower()\n"
        "during, born = (nice(), mine()), []\n"
        "t = threading.Thread(target=lambda: born.append(mine())); t.start(); t.join()\n"
        "priority.restore()\n"
        "def probe():  # may this process raise a priority back? (a thread of its own)\n"
        "    os.setpriority(os.PRIO_PROCESS, 0, mine() + 1)\n"
        "    try:\n"
        "        os.setpriority(os.PRIO_PROCESS, 0, mine() - 1); born.append(1)\n"
        "    except PermissionError:\n"
        "        born.append(0)\n"
        "t = threading.Thread(target=probe); t.start(); t.join()\n"
        "print(*before, *during, born[0], nice(), mine(), born[1])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
        start_new_session=own_session, check=True,
    )  # fmt: skip
    group, thread, group_during, thread_during, born, group_after, thread_after, can = (
        proc.stdout.split()
    )
    if int(thread) >= 19:
        pytest.skip("this test already runs at the lowest priority: no lowering to see")
    if own_session:  # setsid always makes a group of its own
        assert int(group_during) == min(19, int(group) + 7)
    else:  # untouched, whether a number or "None" (no group of its own)
        assert group_during == group
    lowered = str(min(19, int(thread) + 7))
    assert thread_during == born == lowered  # the thread's, and a thread started later
    assert group_after == group
    # Raising a thread's priority back takes the privilege to do so (CAP_SYS_NICE).
    assert thread_after == (thread if can == "1" else lowered)


@pytest.mark.parametrize(
    "content, nice", [("/autogroup-123 nice 5\n", 5), ("", None), ("garbled", None), (None, None)]
)
def test_autogroup_nice_reads_none_where_the_session_has_no_group(
    tmp_path, monkeypatch, content, nice
):
    """The kernel's default group reads empty (CI ran there once, and a parser that took the
    last word failed); no file means no autogroups."""
    from dcuav.common.runtime import logger

    path = tmp_path / "autogroup"
    if content is not None:
        path.write_text(content)
    monkeypatch.setattr(logger, "AUTOGROUP", path)
    assert logger.autogroup_nice() == nice


def test_the_recording_bench_judges_the_command_rows_only():
    """The verdict reads the `dcuav run` rows (judged), not the flight alone nor in-process,
    and needs flat growth, at least one judged row, and every judged median and interval
    under 10 %."""
    from dcuav.common.bench.recording import verdict

    def row(pct, judged=True, ci="+-2"):
        return {
            "overhead_pct": pct,
            "judged": judged,
            "ci_pct": [pct - 2, pct + 2] if ci == "+-2" else ci,
        }

    flat, growing = {"per_step_ratio_last_first": 0.7}, {"per_step_ratio_last_first": 2.0}
    ok, text = verdict([row(7.9), row(30.0, judged=False)], flat)
    assert ok and text.endswith("met (every 90 % interval under it)")
    assert not verdict([row(7.9), row(10.1)], flat)[0]
    assert not verdict([row(10.1, ci=[8.0, 9.9])], flat)[0]  # the median alone over 10 %
    ok, text = verdict([row(5.0)], growing)
    assert not ok and "grow" in text
    ok, text = verdict([row(9.0)], flat)  # the median under 10 %, its interval not
    assert not ok and "NOT shown" in text and "+11.0 %" in text
    ok, text = verdict([row(5.0, ci=None)], flat)  # too few runs for an interval
    assert not ok and "too few runs" in text
    ok, text = verdict([row(5.0, ci=[3.0, math.nan])], flat)
    assert not ok and "not finite" in text
    nan = math.nan
    for rows in ([row(5.0), row(nan, ci=[nan, nan])], [row(nan, ci=[nan, nan]), row(5.0)]):
        assert not verdict(rows, flat)[0]  # a NaN row fails whatever the order
    ok, text = verdict([row(1.0, judged=False)], flat)
    assert not ok and "no judged row" in text


def test_the_overhead_interval_is_a_bootstrap_of_the_pairs():
    """Closed-form cases: a constant ratio gives a zero-width interval at it; the interval
    brackets the ratio of the medians, a lower level gives a narrower one inside it, and
    more pairs (the same noise) a narrower one around the true ratio; the same samples give
    the same interval (seeded); too few pairs give none, unpaired lists an error."""
    from dcuav.common.bench.recording import overhead_ci

    lo, hi = overhead_ci([1.0, 1.2, 0.9, 1.1, 1.3], [1.05, 1.26, 0.945, 1.155, 1.365])
    assert lo == pytest.approx(5.0) and hi == pytest.approx(5.0)
    rng = np.random.default_rng(7)

    def noisy(n):
        base = 1.0 + 0.3 * rng.random(n)  # the machine's drift, shared by both runs of a pair
        return list(base * (1 + 0.05 * rng.standard_normal(n))), list(
            1.08 * base * (1 + 0.05 * rng.standard_normal(n))
        )

    a, b = noisy(21)
    lo, hi = overhead_ci(a, b)
    point = 100 * (np.median(b) / np.median(a) - 1)
    assert lo < point < hi
    assert overhead_ci(a, b) == (lo, hi) == overhead_ci(a, b, level=0.9)
    lo50, hi50 = overhead_ci(a, b, level=0.5)
    # The bootstrap distribution of a median of 21 is discrete: its quartile may be the point.
    assert lo <= lo50 <= point <= hi50 <= hi and hi50 - lo50 < 0.6 * (hi - lo)
    a2, b2 = noisy(400)
    lo2, hi2 = overhead_ci(a2, b2)
    assert hi2 - lo2 < hi - lo and lo2 < 8.0 < hi2
    assert overhead_ci(a[:4], b[:4]) is None
    with pytest.raises(ValueError, match="not pairs"):
        overhead_ci(a, b[:-1])


def test_record_rejects_a_nice_value_out_of_range(capsys):
    from dcuav.common.cli import main

    assert main(["record", "case2", "--out", "x.rrd", "--nice", "20"]) == 2
    assert "--nice must be within 0..19" in capsys.readouterr().err


def _publish_run(hub, keys, msgs, *, upto: int | None = None) -> None:
    from dcuav.common.net import bus

    sent = [_on_wire(keys, msg) for msg in msgs[:upto]]
    pubs = {key: bus.CountedPublisher(hub, key) for key, _ in sent}
    for pub in pubs.values():
        assert pub.wait_matched(10.0)
    for key, msg in sent:
        pubs[key].put(msg)


@pytest.mark.parametrize("ending", ["run_done", "sigterm"])
def test_record_command_process(tmp_path, endpoint, ending):
    """`dcuav record` as its own OS process: exit 0 on RunDone; flushed file and exit 130 on
    SIGTERM."""
    import signal
    import subprocess
    import sys

    from dcuav.common.net import bus, wire

    sc_file = tmp_path / "rectest.toml"
    sc_file.write_text(to_toml(SCENARIO))
    msgs, flown_plan = run_messages(scenario())
    keys = wire.Keys("t-record")
    path = tmp_path / "out" / "recording.rrd"
    hub_cfg, client_cfg = bus.hub_and_client(endpoint)
    with bus.open_session(hub_cfg) as hub:
        presence = bus.Inbox()
        presence.watch(hub, keys.alive_recorder)
        proc = subprocess.Popen(
            [sys.executable, "-m", "dcuav.common.runtime.logger", "record", str(sc_file),
             "--run", keys.run,
             "--mode", "client", "--connect", endpoint, "--out", str(path), "--status"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            item = presence.get(30.0)
            assert item is not None and item.alive, "the logger process never announced itself"
            if ending == "run_done":
                _publish_run(hub, keys, msgs)
            else:
                _publish_run(hub, keys, msgs, upto=6)
                # No fixed sleep: the publishers are reliable and BLOCK; the logger records what
                # arrived before the signal, or at least the set-up, and must flush either way.
                proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=30)
            out = proc.stdout.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            presence.close()
    assert code == (0 if ending == "run_done" else 130), out
    assert '"event": "ready"' in out and '"event": "done"' in out
    if ending == "run_done":
        check_message_recording(path, flown_plan)
    else:
        rows = read_rows(path)  # readable: the footer was written
        assert "/world/bounds" in rows and "/world/uavs/uav1/start" in rows


def _rerun_verify(path: Path) -> subprocess.CompletedProcess:
    """``rerun rrd verify PATH`` (footers checked, the default), bounded in time."""
    from dcuav.common.runtime.logger import _rerun_cli

    return subprocess.run(
        [*_rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60
    )


def _status_lines(stream) -> queue.Queue:
    """The status lines a process prints on `stream`, parsed, from a reader thread (None at
    EOF)."""
    import threading

    from dcuav.common.runtime.process import parse_status

    lines: queue.Queue = queue.Queue()

    def read() -> None:
        for line in stream:
            status = parse_status(line.rstrip("\n"))
            if status is not None:
                lines.put(status)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    return lines


def _wait_status(lines: queue.Queue, want, timeout_s: float) -> dict:
    """The first status for which ``want(status)`` holds, within `timeout_s` (bounded: one
    get per line, each within what is left)."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            status = lines.get(timeout=left)
        except queue.Empty:
            break
        assert status is not None, "the process ended first"
        if want(status):
            return status
    raise AssertionError(f"no such status line within {timeout_s:g} s")


def test_a_killed_logger_leaves_a_complete_recording_of_what_it_saved(tmp_path, endpoint):
    """`dcuav record` SIGKILLed mid-run (issue 14): its file is a complete .rrd that
    `rerun rrd verify` accepts (footer included), holding everything recorded up to its last
    save, which it announced (``saved``, with the simulated time held). Rerun's file sink
    left a file without its footer there, which verify refuses."""
    import signal

    from dcuav.common.net import bus, wire

    sc_file = tmp_path / "rectest.toml"
    sc_file.write_text(to_toml(SCENARIO))
    msgs, flown_plan = run_messages(scenario())
    # Up to uav1's state at t = 2 s, of a run to t = 4 s (no RunDone: the run is on).
    upto = next(i for i, m in enumerate(msgs) if type(m).__name__ == "UavState" and
                m.sim_time_s == 2.0) + 1  # fmt: skip
    keys = wire.Keys("t-killed")
    path = tmp_path / "out" / "recording.rrd"
    hub_cfg, client_cfg = bus.hub_and_client(endpoint)
    with bus.open_session(hub_cfg) as hub:
        presence = bus.Inbox()
        presence.watch(hub, keys.alive_recorder)
        proc = subprocess.Popen(
            [sys.executable, "-m", "dcuav.common.runtime.logger", "record", str(sc_file),
             "--run", keys.run, "--mode", "client", "--connect", endpoint, "--out", str(path),
             "--status"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            lines = _status_lines(proc.stdout)
            item = presence.get(30.0)
            assert item is not None and item.alive, "the logger process never announced itself"
            _publish_run(hub, keys, msgs, upto=upto)
            saved = _wait_status(
                lines,
                lambda s: s["event"] == "saved" and (s.get("sim_time_s") or -1) >= 2.0,
                timeout_s=30.0,
            )
            assert saved["path"] == str(path) and saved["bytes"] > 0
            os.kill(proc.pid, signal.SIGKILL)
            assert proc.wait(timeout=30) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            presence.close()
    verified = _rerun_verify(path)
    assert verified.returncode == 0, verified.stderr
    assert not (path.parent / f".{path.name}.tmp").exists()  # nothing new: no save under way
    assert path.stat().st_size == saved["bytes"]
    rows = read_rows(path)
    flown = with_component(rows["/world/uavs/uav1/flown"], "Points3D:positions")
    assert [r[SIM_TIME] for r in flown] == [0.0, 1.0, 2.0]
    np.testing.assert_allclose(
        [r["Points3D:positions"][0] for r in flown], flown_plan.states[:3, 0:3], atol=POS_ATOL_M
    )
    assert len(entries(rows["/world/uavs/uav1/plan"], "LineStrips3D:strips")) == 1
    ball = with_component(rows["/world/obstacles/ball1"], "Ellipsoids3D:centers")
    assert [r[SIM_TIME] for r in ball] == [0.0, 1.0, 2.0]
    texts = [r["TextLog:text"][0] for r in with_component(rows["/events"], "TextLog:text")]
    assert any("approved" in t for t in texts) and not any("run ended" in t for t in texts)
    assert "/scenario" in rows and "/world/bounds" in rows
    (bp,) = RrdReader(path).blueprints()  # the layout survives too
    assert "TimePanelBlueprint:timeline" in RrdReader(path).store(store=bp).summary()


def _listening_addresses(pid: int) -> set[str]:
    """Local addresses `pid` listens on (from /proc: no ss or netstat needed)."""
    import os

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        with open(table) as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # 0A = LISTEN
                    host, port = cols[1].split(":")
                    if width == 8:
                        ip = ".".join(str(int(host[i : i + 2], 16)) for i in (6, 4, 2, 0))
                    else:
                        ip = host
                    found.add(f"{ip}:{int(port, 16)}")
    return found


def test_serve_binds_loopback_only(tmp_path):
    """`--serve` streams through a Rerun gRPC proxy on 127.0.0.1 (no viewer is started: the
    proxy alone, which is what the web viewer connects to)."""
    import socket

    from dcuav.common.recording.recorder import Recorder
    from dcuav.common.runtime.logger import open_recording, start_web_server

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = start_web_server(grpc_port=port, web=False)
    try:
        assert _listening_addresses(server.proc.pid) == {f"127.0.0.1:{port}"}
        path = tmp_path / "served.rrd"
        with open_recording(path, None, recording_id="served", grpc_urls=(server.grpc_url,)) as rec:
            Recorder(rec).log_world([0, 0, 0], [1, 1, 1])
        assert "/world/bounds" in read_rows(path)  # the file sink works beside the stream
    finally:
        server.proc.terminate()
        server.proc.wait(10)


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_viewer_port_taken_already_is_refused():
    """Something already listening on the port (an old viewer left running) is not taken for
    the new viewer: `start_*` fails and starts nothing."""
    import socket

    from dcuav.common.runtime.logger import LoggerError, start_viewer, start_web_server

    with socket.socket() as old:
        old.bind(("127.0.0.1", 0))
        old.listen()
        port = old.getsockname()[1]
        with pytest.raises(LoggerError, match="already in use"):
            start_viewer(port=port)
        with pytest.raises(LoggerError, match="already in use"):
            start_web_server(grpc_port=port, web=False)
        with pytest.raises(LoggerError, match="already in use"):
            start_web_server(grpc_port=_free_tcp_port(), web_port=port, web=True)


def test_wait_listening_wants_the_new_process_itself():
    """A port answered by another process while ours is alive but not listening: not ready."""
    import socket
    import subprocess
    import sys

    from dcuav.common.runtime.logger import LoggerError, _wait_listening

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with socket.socket() as other:
            other.bind(("127.0.0.1", 0))
            other.listen()
            with pytest.raises(LoggerError, match="did not listen"):
                _wait_listening(other.getsockname()[1], 1.0, proc)
    finally:
        proc.kill()
        proc.wait()


def test_a_failed_logger_leaves_no_viewer_behind(tmp_path):
    """`--serve` starts a loopback server first; when joining the bus then fails, the server
    is stopped (not left running with a pid announced for a run that never happened)."""
    import os

    from dcuav.common.net import bus
    from dcuav.common.net.bus import BusError
    from dcuav.common.runtime.logger import run_logger

    said: list[str] = []
    unreachable = bus.BusConfig(
        mode="client",
        connect=(f"unixsock-stream/{tmp_path}/nobody.sock",),
        connect_timeout_ms=300,
    )
    grpc_port, web_port = _free_tcp_port(), _free_tcp_port()
    with pytest.raises(BusError):
        run_logger(scenario(), run="t-leak", bus=unreachable, out=tmp_path / "r.rrd", serve=True,
                   grpc_port=grpc_port, web_port=web_port, announce=said.append)  # fmt: skip
    pids = [int(w.split("pid ", 1)[1].split(")")[0]) for w in said if "(pid " in w]
    assert pids, said
    for pid in pids:  # reaped by the logger: no such process any more
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert any("stopped" in w for w in said)


@pytest.mark.parametrize("gcu", ["never", "leaves"])
def test_record_gives_up_on_a_run_that_is_not_coming(tmp_path, endpoint, gcu):
    """Bounded waits (the defaults of `dcuav record`): no GCU token within `join_timeout_s`,
    or the GCU's token gone for `gone_timeout_s` without RunDone, end the recording, flushed."""
    import threading
    import time

    from dcuav.common.net import bus, wire
    from dcuav.common.runtime.logger import run_logger

    keys = wire.Keys(f"t-gone-{gcu}")
    path = tmp_path / "recording.rrd"
    hub_cfg, client_cfg = bus.hub_and_client(endpoint)
    with bus.open_session(hub_cfg) as hub:
        presence = bus.Inbox()
        presence.watch(hub, keys.alive_recorder)
        box: dict = {}

        def logger():
            box["stats"] = run_logger(scenario(), run=keys.run, bus=client_cfg, out=path,
                                      join_timeout_s=1.0 if gcu == "never" else 30.0,
                                      gone_timeout_s=0.5)  # fmt: skip

        thread = threading.Thread(target=logger, daemon=True)
        started = time.monotonic()
        thread.start()
        try:
            item = presence.get(20.0)
            assert item is not None and item.alive, "the logger never announced itself"
            if gcu == "leaves":
                # The hub knows the logger's liveliness subscriber (declared before its token,
                # on the same link): the GCU's token going up then down reaches it in order.
                hub.liveliness().declare_token(keys.alive_gcu).undeclare()
            thread.join(30.0)
            assert not thread.is_alive(), "the logger waited on"
        finally:
            presence.close()
    stats = box["stats"]
    assert not stats.done
    want = "no GCU joined within 1 s" if gcu == "never" else "the GCU left without RunDone"
    assert stats.reason.startswith(want), stats.reason
    assert time.monotonic() - started < 25.0
    assert "/world/bounds" in read_rows(path)  # flushed and readable


def test_batching_changes_nothing_but_the_chunks(tmp_path):
    """Per-step rows sent in batches (`max_rows` at a time; the wall-time cut set too long to
    act) read back exactly as rows sent one by one: same entities, same rows, same values."""

    def rows_of(max_rows: int | None) -> dict:
        path = tmp_path / f"b{max_rows}.rrd"
        rec = rr.RecordingStream("dcuav", recording_id="batch")
        rec.save(path)
        batching = {} if max_rows is None else {"flush_every_s": 3600.0, "max_rows": max_rows}
        with Recorder(rec, **batching) as recorder:
            synthetic_flight(recorder, steps=23, n_uavs=2, n_obstacles=3)
        rec.flush()
        rec.disconnect()
        out = {}
        for entity, entity_rows in read_rows(path).items():
            if entity.startswith("/__"):
                continue
            out[entity] = [{k: v for k, v in r.items() if k != "log_time"} for r in entity_rows]
        return out

    assert rows_of(None) == rows_of(7) == rows_of(1000)


def _raw_rows(path: Path, entity: str, component: str) -> list[tuple[int, list]]:
    """(sim_time in integer nanoseconds, value) of each row of `entity` holding `component`,
    sorted (read raw: `read_rows` goes through `timedelta`, which keeps microseconds)."""
    import pyarrow as pa

    out = []
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path != entity or component not in batch.schema.names:
            continue
        times = batch.column(SIM_TIME).cast(pa.int64()).to_pylist()
        values = batch.column(component).to_pylist()
        out += [(t, v) for t, v in zip(times, values, strict=True) if v]
    return sorted(out)


def test_batched_rows_equal_rows_logged_one_by_one(tmp_path):
    """Per-step rows the recorder holds back and sends with `send_columns` (here in batches cut
    by `max_rows`) read back as the same rows logged one at a time with `rr.log` at
    `set_time`: the same times to the nanosecond, the same values. The times are multiples of
    1/30 s, whose nanoseconds truncate and round differently (set_time rounds)."""
    from dcuav.common.recording.recorder import THRUST, uav_path, world_path

    rng = np.random.default_rng(7)
    times = [k / 30 for k in range(40)]
    positions = 20 * rng.random((len(times), 3))
    controls = rng.random((len(times), 4))
    assert any(int(t * 1e9) != round(t * 1e9) for t in times)  # the case that must round

    batched = tmp_path / "batched.rrd"
    rec = rr.RecordingStream("dcuav", recording_id="batched")
    rec.save(batched)
    with Recorder(rec, flush_every_s=60.0, max_rows=7) as recorder:
        recorder.add_uav("uav1", positions[0], positions[-1])
        for t, p, u in zip(times, positions, controls, strict=True):
            recorder.log_uav_state("uav1", t, p)
            recorder.log_controls("uav1", t, u)
    rec.flush()
    rec.disconnect()

    one_by_one = tmp_path / "one_by_one.rrd"
    ref = rr.RecordingStream("dcuav", recording_id="one_by_one")
    ref.save(one_by_one)
    flown, thrust = world_path("uavs", "uav1", "flown"), uav_path("uav1", *THRUST)
    for t, p, u in zip(times, positions, controls, strict=True):
        ref.set_time(SIM_TIME, duration=t)
        ref.log(flown, rr.Points3D([p]))
        ref.log(thrust, rr.Scalars(u[:1]))
    ref.flush()
    ref.disconnect()

    for entity, component in ((flown, "Points3D:positions"), (thrust, "Scalars:scalars")):
        got = _raw_rows(batched, entity, component)
        want = _raw_rows(one_by_one, entity, component)
        assert len(got) == len(times), (entity, len(got))
        assert got == want, entity


# ---------------------------------------------------------------------------------------------
# Tier 3: recordings of real runs, compared with their summary.
def obstacle_center(spec, t_s: float) -> np.ndarray:
    """Where the scenario puts an obstacle at `t_s` (independent of dcuav.gcu.world): constant
    velocity from position_m, or the piecewise-linear waypoints held outside their span."""
    if spec.waypoints:
        wp = np.array(spec.waypoints, dtype=float)
        return np.array([np.interp(t_s, wp[:, 0], wp[:, i]) for i in (1, 2, 3)])
    return np.asarray(spec.position_m, float) + np.asarray(spec.velocity_mps, float) * t_s


def check_run_recording(path: Path, sc, summary: dict) -> None:
    rows = read_rows(path)
    t_end = float(summary["sim_time_s"])
    for spec in sc.obstacles:
        ob_rows = rows[f"/world/obstacles/{spec.id}"]
        arch = "Ellipsoids3D" if spec.shape == "sphere" else "Boxes3D"
        for t in sorted({spec.known_from_s, 0.5 * t_end, t_end}):
            if t < spec.known_from_s:
                continue
            # The recording holds obstacles at the ticks; between two, the viewer shows the last.
            tick = math.floor(t / sc.dt_s + 1e-9) * sc.dt_s
            row = latest_at(ob_rows, f"{arch}:centers", t)
            np.testing.assert_allclose(
                row[f"{arch}:centers"][0], obstacle_center(spec, max(tick, spec.known_from_s)),
                atol=POS_ATOL_M, err_msg=f"{spec.id} at t={t}",
            )  # fmt: skip
            half = row[f"{arch}:half_sizes"][0]
            want = [spec.radius_m] * 3 if spec.shape == "sphere" else np.array(spec.size_m) / 2
            np.testing.assert_allclose(half, want, atol=1e-6)
    for uav, u in summary["uavs"].items():
        flown = entries(rows[f"/world/uavs/{uav}/flown"], "Points3D:positions")
        got = [[r[SIM_TIME], *r["Points3D:positions"][0]] for r in flown]
        np.testing.assert_allclose(got, u["flown"], atol=POS_ATOL_M)
        # One plan entry per plan: the first, and one per replan (intermediate goals or hold).
        approved = entries(rows[f"/world/uavs/{uav}/plan"], "LineStrips3D:strips")
        rejected = entries(rows[f"/world/uavs/{uav}/rejected"], "LineStrips3D:strips")
        assert len(approved) + len(rejected) == 1 + u["replans"], uav
        goals = entries(rows.get(f"/world/uavs/{uav}/intermediate_goals", []), "Points3D:positions")
        recorded = [r["Points3D:positions"][0] for r in goals]
        for g in u["intermediate_goals_m"]:  # every goal flown through was drawn
            assert any(np.allclose(g, r, atol=POS_ATOL_M) for r in recorded), (uav, g)
        # Fig. 15: the coordination residuals of every plan, on one increasing timeline.
        res = entries(rows[f"/uavs/{uav}/convergence/log10_residual"], "Scalars:scalars")
        lam = entries(rows[f"/uavs/{uav}/convergence/lambda"], "Scalars:scalars")
        proposals = len(entries(rows[f"/uavs/{uav}/planner/iterations"], "Scalars:scalars"))
        assert proposals >= len(approved) + len(rejected)
        assert len(res) == len(lam) + proposals  # n + 1 residuals for n steps, per plan
        assert [r[DC_ITERATION] for r in res] == list(range(len(res)))
    texts = [r["TextLog:text"][0] for r in entries(rows["/events"], "TextLog:text")]
    assert any(t.startswith("run ended") for t in texts)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["case2", "crossing"])
def test_in_process_run_recording(tmp_path, name):
    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.runtime.logger import run_recording
    from dcuav.gcu.sim import run_scenario

    sc = Scenario.load(name)
    path = tmp_path / "recording.rrd"
    with run_recording(sc, path) as recorder:
        result = run_scenario(sc, observer=recorder.record)
        recorder.log_summary(result.summary)
    assert result.ok
    check_run_recording(path, sc, result.summary)


@pytest.mark.slow
@pytest.mark.parametrize("fork", [True, False])
def test_dcuav_run_recording(tmp_path, fork):
    """The recording of a real multiprocess `dcuav run` (GCU, UAV and logger processes),
    forked from the fork server (as `dcuav run` does) or started fresh (the baseline)."""
    import json

    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.runtime.launch import run_multiprocess

    out = tmp_path / "run"
    summary = run_multiprocess("case2", out, progress=False, timeout_s=300, fork=fork)
    assert summary == json.loads((out / "summary.json").read_text())
    check_run_recording(out / "recording.rrd", Scenario.load("case2"), summary)


def _run_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["logger", "everything"])
def test_a_run_killed_mid_flight_leaves_a_recording_that_verifies(tmp_path, victim):
    """SIGKILL mid-flight (issue 14) of the logger of a real `dcuav run` (real time, 2 steps
    per second), or of every process of the run at once: the file is a complete recording
    (`rerun rrd verify`) of the flight up to the logger's last save. With the logger killed
    the run flies on and fails (exit 2), and `dcuav run` names the logger, its signal and
    how far the partial file goes, which the file and the GCU's summary confirm."""
    import json
    import re
    import signal
    import threading

    from dcuav.common.bench.runtime import descendants

    out = tmp_path / "run"
    path = out / "recording.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dcuav.common.cli", "run", "case2", "--out", str(out),
         "--rate", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_run_env(),
    )  # fmt: skip
    lines: queue.Queue = queue.Queue()
    said: list[str] = []

    def read() -> None:
        for line in proc.stderr:
            said.append(line)
            lines.put(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 120.0
        flying = False
        while True:  # the file, read mid-flight, holds 3 states (and the GCU is at t >= 6 s)
            assert time.monotonic() < deadline, "no 3 states saved at t >= 6 s within 120 s"
            assert proc.poll() is None, f"the run ended before the kill: {''.join(said)}"
            with contextlib.suppress(queue.Empty):
                progress = re.search(r"\bt=(\d+\.\d)/", lines.get(timeout=0.5))
                flying |= progress is not None and float(progress.group(1)) >= 6.0
            seen |= set(descendants(proc.pid))
            if flying and path.is_file():  # complete whenever it is there (an atomic replace)
                saved = read_rows(path).get("/world/uavs/uav1/flown", [])
                if len(entries(saved, "Points3D:positions")) >= 3:
                    break
        seen |= set(descendants(proc.pid))
        comm = {pid: _comm(pid) for pid in seen}
        logger = [pid for pid, name in comm.items() if name == "dcuav-recorder"]
        assert len(logger) == 1, comm
        victims = logger if victim == "logger" else [proc.pid, *seen]
        for pid in victims:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        code = proc.wait(timeout=120)
        reader.join(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for pid in seen:  # whatever is left (a zombie is harmless)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    verified = _rerun_verify(path)
    assert verified.returncode == 0, verified.stderr
    rows = read_rows(path)
    flown = entries(rows["/world/uavs/uav1/flown"], "Points3D:positions")
    times = [r[SIM_TIME] for r in flown]
    assert times and times == [float(k) for k in range(len(times))], times  # from t = 0 on
    assert "/world/bounds" in rows and "/scenario" in rows
    if victim == "everything":
        assert code == -signal.SIGKILL
        return
    text = "".join(said)
    assert code == 2, text
    assert "the logger (recorder) was killed by signal 9 (SIGKILL)" in text, text
    held = re.search(rf"the partial recording at {re.escape(str(path))} holds the run up to "
                     r"t=(\S+) s", text)  # fmt: skip
    assert held is not None, text
    t_saved = float(held.group(1))
    # The file holds the flight up to that time (a state at t_saved may have come after the
    # obstacles of its tick, both before the save), and as the GCU's summary has it.
    assert t_saved - 1.0 <= times[-1] <= t_saved, (times, t_saved)
    summary = json.loads((out / "summary.json").read_text())
    want = [p for p in summary["uavs"]["uav1"]["flown"] if p[0] <= times[-1]]
    np.testing.assert_allclose([[r[SIM_TIME], *r["Points3D:positions"][0]] for r in flown], want,
                               atol=POS_ATOL_M)  # fmt: skip


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def test_an_obstacle_that_accelerates_from_rest_is_recorded_moving(tmp_path):
    """An obstacle at rest at t = 0 that accelerates later is not drawn as static (it would
    then be refused as "a fixed obstacle that moves" once it does)."""
    import dcuav
    from dcuav.common.domain.scenario import Scenario

    data = Scenario.load("swerve").to_dict()
    for ob in data["obstacle"]:
        ob["velocity_mps"] = [0.0, 0.0, 0.0]  # at rest until its first acceleration row
    out = dcuav.run(Scenario.from_dict(data), tmp_path / "run", record=True)
    rows = read_rows(tmp_path / "run" / "recording.rrd")
    ball = with_component(rows["/world/obstacles/swerver"], "Ellipsoids3D:centers")
    assert len(ball) > 1  # drawn at its positions over time, not once
    assert out.summary["scenario"] == "swerve"
