"""Scenario files: the shipped ones load, resolve to plain data and back, and every broken
file is rejected with an error naming the file, the key and the problem."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from dcuav.common.domain.scenario import SCENARIO_DIR, Scenario, ScenarioError, shipped

REQUIRED = {"case1", "case2", "crossing", "wall_gap", "fast"}


def test_the_issue_scenarios_are_shipped():
    assert REQUIRED <= set(shipped())


@pytest.mark.parametrize("name", shipped())
def test_shipped_scenarios_load_and_round_trip(name):
    sc = Scenario.load(name)
    assert sc.name == name  # the file name is the scenario name
    data = sc.to_dict()
    text = json.dumps(data)  # plain data only
    again = Scenario.from_dict(json.loads(text))
    assert again == sc
    assert again.to_dict() == data
    assert Scenario.from_file(SCENARIO_DIR / f"{name}.toml") == sc


def test_case1_is_the_papers():
    sc = Scenario.load("case1")
    assert (sc.steps, sc.dt_s, sc.params) == (10, 1.0, "paper")
    assert sc.uavs[0].start_m == (5.0, 7.0, 2.0)
    assert sc.uavs[0].goal_m == (10.0, 33.0, 45.0)
    assert sc.obstacles == ()


def test_case2_has_the_papers_start_and_goal_and_moving_obstacles():
    c1, c2 = Scenario.load("case1"), Scenario.load("case2")
    assert (c2.uavs[0].start_m, c2.uavs[0].goal_m) == (c1.uavs[0].start_m, c1.uavs[0].goal_m)
    assert any(o.velocity_mps != (0.0, 0.0, 0.0) for o in c2.obstacles)


def test_defaults_are_resolved():
    sc = Scenario.load("case1")
    assert sc.gcu.enabled is True
    assert sc.gcu.hold_horizon_s == sc.steps * sc.dt_s  # left out: N x dt
    assert sc.to_dict()["gcu"]["hold_horizon_s"] == 10.0


def test_replace_validates_again():
    sc = Scenario.load("case2")
    off = sc.replace(enabled=False, duration_s=50)
    assert off.gcu.enabled is False and off.duration_s == 50
    assert sc.gcu.enabled is True  # the original is untouched
    with pytest.raises(ScenarioError, match=r"scenario\.duration_s: must be > 0"):
        sc.replace(duration_s=-1)


def test_load_by_path_and_unknown_name(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text((SCENARIO_DIR / "case1.toml").read_text())
    assert Scenario.load(str(path)).name == "case1"
    with pytest.raises(ScenarioError, match="no shipped scenario of that name"):
        Scenario.load("no_such_scene")
    with pytest.raises(ScenarioError, match="no such file"):
        Scenario.load(tmp_path / "missing.toml")


@pytest.mark.parametrize("kind", ["folder", "file"])
def test_a_name_in_the_working_directory_does_not_hide_a_shipped_scenario(
    tmp_path, monkeypatch, kind
):
    """`load("case2")` is the shipped case2 even with a ``case2`` folder or file in the cwd;
    ``./case2`` names that path (and a folder there is a `ScenarioError`, not an OSError)."""
    monkeypatch.chdir(tmp_path)
    if kind == "folder":
        (tmp_path / "case2").mkdir()
    else:
        (tmp_path / "case2").write_text("not toml [")
    assert Scenario.load("case2") == Scenario.from_file(SCENARIO_DIR / "case2.toml")
    want = "is a directory" if kind == "folder" else "not valid TOML"
    with pytest.raises(ScenarioError, match=r"^case2: (file|toml): ") as info:
        Scenario.load("./case2")
    assert want in str(info.value)


def test_unreadable_files_are_scenario_errors(tmp_path):
    """Any OSError reading the file (a folder named .toml, no permission) names the file."""
    folder = tmp_path / "dir.toml"
    folder.mkdir()
    with pytest.raises(ScenarioError, match=rf"^{folder}: file: is a directory"):
        Scenario.from_file(folder)
    with pytest.raises(ScenarioError, match="is a directory"):
        Scenario.load(str(folder))
    looped = tmp_path / "loop.toml"
    looped.symlink_to(looped)  # ELOOP: an OSError that is neither missing nor a folder
    with pytest.raises(ScenarioError, match=rf"^{looped}: file: cannot read"):
        Scenario.from_file(looped)


BASE = Scenario.load("case2").to_dict()


def _broken(mutate):
    data = copy.deepcopy(BASE)
    mutate(data)
    return data


def _set(path, value):
    def mutate(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return mutate


def _delete(path):
    def mutate(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return mutate


def _waypoints_and_accel(data):
    ball = data["obstacle"][0]
    del ball["position_m"], ball["velocity_mps"]
    ball.update(waypoints=[[0, 1, 2, 3]], accel_mps2=[[0, 1, 0, 0]])


CASES = [
    ("missing name", _delete(("scenario", "name")), "scenario.name", "missing"),
    ("unknown key", _set(("scenario", "stpes"), 10), "scenario.stpes", "unknown key"),
    ("steps too few", _set(("scenario", "steps"), 2), "scenario.steps", "must be >= 4"),
    ("dt as text", _set(("scenario", "dt_s"), "1"), "scenario.dt_s", "must be a number"),
    (
        "bool as number",
        _set(("scenario", "safety_radius_m"), True),
        "scenario.safety_radius_m",
        "must be a number",
    ),
    (
        "unknown params",
        _set(("scenario", "params"), "mine"),
        "scenario.params",
        "unknown parameter set",
    ),
    (
        "short vector",
        _set(("world", "bounds_max_m"), [30, 50]),
        "world.bounds_max_m",
        "list of 3 numbers",
    ),
    (
        "bounds inverted",
        _set(("world", "bounds_max_m"), [0, 50, 60]),
        "world.bounds_max_m",
        "wider than",
    ),
    ("no uav", _set(("uav",), []), "uav", "non-empty"),
    ("uav unknown key", _set(("uav", 0, "speed"), 1), 'uav[0] ("uav1").speed', "unknown key"),
    (
        "start outside",
        _set(("uav", 0, "start_m"), [5, 7, 0.2]),
        'uav[0] ("uav1").start_m',
        "z = 0.2",
    ),
    ("bad id", _set(("uav", 0, "id"), "uav 1"), "uav[0].id", "must match"),
    (
        "negative radius",
        _set(("obstacle", 0, "radius_m"), -1.0),
        'obstacle[0] ("ball1").radius_m',
        "must be > 0",
    ),
    (
        "box without size",
        _set(("obstacle", 1, "size_m"), None),
        'obstacle[1] ("slab1").size_m',
        "list of 3",
    ),
    (
        "sphere with size",
        _set(("obstacle", 0, "size_m"), [1, 1, 1]),
        'obstacle[0] ("ball1").size_m',
        "only for shape",
    ),
    (
        "unknown shape",
        _set(("obstacle", 0, "shape"), "cone"),
        'obstacle[0] ("ball1").shape',
        "must be",
    ),
    ("duplicate id", _set(("obstacle", 1, "id"), "ball1"), 'obstacle[1] ("ball1").id', "duplicate"),
    (
        "waypoints and position",
        _set(("obstacle", 0, "waypoints"), [[0, 1, 2, 3], [1, 2, 3, 4]]),
        'obstacle[0] ("ball1").position_m',
        "either waypoints",
    ),
    (
        "accel with waypoints",
        _waypoints_and_accel,
        'obstacle[0] ("ball1").accel_mps2',
        "not with waypoints",
    ),
    (
        "accel not from zero",
        _set(("obstacle", 0, "accel_mps2"), [[1, 1, 0, 0]]),
        'obstacle[0] ("ball1").accel_mps2[0][0]',
        "the first row must be at t_s = 0, got 1.0",
    ),
    (
        "accel times",
        _set(("obstacle", 0, "accel_mps2"), [[0, 1, 0, 0], [2, 0, 0, 0], [2, 1, 0, 0]]),
        'obstacle[0] ("ball1").accel_mps2[2][0]',
        "times must increase strictly, got 2.0 after 2.0",
    ),
    (
        "accel not finite",
        _set(("obstacle", 0, "accel_mps2"), [[0, 1, float("nan"), 0]]),
        'obstacle[0] ("ball1").accel_mps2[0][2]',
        "must be finite",
    ),
    (
        "accel empty",
        _set(("obstacle", 0, "accel_mps2"), []),
        'obstacle[0] ("ball1").accel_mps2',
        "non-empty list",
    ),
    (
        "known_from negative",
        _set(("obstacle", 0, "known_from_s"), -1),
        'obstacle[0] ("ball1").known_from_s',
        ">= 0",
    ),
    ("gcu attempts", _set(("gcu", "max_attempts"), 0), "gcu.max_attempts", "must be >= 1"),
    ("gcu unknown", _set(("gcu", "clever"), True), "gcu.clever", "unknown key"),
]


@pytest.mark.parametrize(("label", "mutate", "key", "problem"), CASES, ids=[c[0] for c in CASES])
def test_broken_data_names_the_key_and_the_problem(label, mutate, key, problem):
    with pytest.raises(ScenarioError) as err:
        Scenario.from_dict(_broken(mutate), source="test.toml")
    assert err.value.source == "test.toml"
    assert err.value.key == key
    assert problem in err.value.problem
    assert str(err.value).startswith(f"test.toml: {key}: ")


def test_broken_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        (SCENARIO_DIR / "case2.toml").read_text().replace("radius_m = 1.5", "radius_m = -1.5", 1)
    )
    with pytest.raises(
        ScenarioError, match=rf"^{bad}: obstacle\[0\] \(\"ball1\"\)\.radius_m: must be > 0"
    ):
        Scenario.from_file(bad)
    syntax = tmp_path / "syntax.toml"
    syntax.write_text("[scenario\nname = 1\n")
    with pytest.raises(ScenarioError, match=rf"^{syntax}: toml: not valid TOML"):
        Scenario.from_file(syntax)


def test_accelerating_obstacles_round_trip_and_move_as_written():
    """accel_mps2 and max_accel_mps2 resolve to plain data and back; an obstacle without them
    keeps exactly the old layout; the speed is checked up to the end of the run, not beyond."""
    rows = [[0, 0, 1, 0], [3, 0, -1, 0], [6, 0, 0, 0]]  # 3 m/s sideways and back
    data = _broken(_set(("obstacle", 0, "accel_mps2"), rows))
    data["obstacle"][0]["max_accel_mps2"] = 1
    sc = Scenario.from_dict(data)
    ball = sc.obstacles[0]
    assert ball.accel_mps2 == tuple(tuple(float(x) for x in r) for r in rows)
    assert ball.max_accel_mps2 == 1.0 and ball.velocity_mps == (1.0, 0.0, 0.0)
    assert Scenario.from_dict(json.loads(json.dumps(sc.to_dict()))) == sc
    assert "accel_mps2" not in sc.to_dict()["obstacle"][1]  # the others as before
    assert "max_accel_mps2" not in sc.to_dict()["obstacle"][1]
    # 1 m/s, then a_x = 0.5 from t = 2 s: 1 + 0.5 (120 - 2) = 60 m/s at the end (the limit)
    at_end = _broken(_set(("obstacle", 0, "accel_mps2"), [[0, 0, 0, 0], [2, 0.5, 0, 0]]))
    Scenario.from_dict(at_end)
    at_end["scenario"]["duration_s"] = 121.0
    with pytest.raises(ScenarioError, match=r"accel_mps2\[1\]: speed 60\.5 m/s at t = 121 s"):
        Scenario.from_dict(at_end)
    at_end["obstacle"][0]["accel_mps2"][1][0] = 121.0  # from the end of the run on: not checked
    Scenario.from_dict(at_end)


def test_waypoints_must_increase_in_time(tmp_path):
    data = _broken(_delete(("obstacle", 0, "position_m")))
    del data["obstacle"][0]["velocity_mps"]
    data["obstacle"][0]["waypoints"] = [[0, 1, 2, 3], [5, 1, 2, 3], [5, 2, 2, 3]]
    with pytest.raises(ScenarioError, match=r"waypoints\[2\]\[0\]: times must increase strictly"):
        Scenario.from_dict(data)
    data["obstacle"][0]["waypoints"] = [[0, 1, 2, 3], [5, 1, 2, 3], [6, 2, 2, 3]]
    sc = Scenario.from_dict(data)
    assert sc.obstacles[0].waypoints[2] == (6.0, 2.0, 2.0, 3.0)
    assert Scenario.from_dict(sc.to_dict()) == sc


# ---------------------------------------------------------------------------------------------
# Bounds relative to the world, and placement (scenario module docstring, "Bounds" and
# "Placement"). Each bound: accepted at its value and just inside it, refused just outside it
# by a one-line error that names the key. Float bounds are probed one ulp (math.nextafter)
# beyond, so the comparison is exactly the documented one.
_L = 60.0  # case2's world: 30 x 50 x 60 m, so L (the largest edge) = 60 m
_D = math.dist((0, 0, 0), (30, 50, 60))  # and D (its diagonal) = 83.67 m
_INF = math.inf


def _up(x: float) -> float:
    return math.nextafter(x, _INF)


def _down(x: float) -> float:
    return math.nextafter(x, -_INF)


def _with(**changes):
    """A builder: `value -> case2 data` with `changes[name](data, value)` applied."""

    def build(value):
        data = copy.deepcopy(BASE)
        for change in changes.values():
            change(data, value)
        return data

    return build


def _put(*path):
    return lambda data, value: _set(path, value)(data)


def _fixed(*path, value):
    return lambda data, _: _set(path, value)(data)


def _shift_x(data, dx):
    """The whole scene moved by dx along x (the world, every start, goal and obstacle)."""
    data["world"]["bounds_min_m"][0] += dx
    data["world"]["bounds_max_m"][0] += dx
    for u in data["uav"]:
        u["start_m"][0] += dx
        u["goal_m"][0] += dx
    for o in data["obstacle"]:
        o["position_m"][0] += dx


def _uavs(data, n):
    """n UAVs 2.5 m apart, 10 x 19 a layer (up to 1140 in case2's world, clear of its obstacles)."""
    data["uav"] = [
        {"id": f"u{i}", "start_m": [2 + i % 10 * 2.5, 2 + i // 10 % 19 * 2.5, 2.0 + i // 190 * 2.5],
         "goal_m": [2 + i % 10 * 2.5, 2 + i // 10 % 19 * 2.5, 45.0 + i // 190 * 2.5]}
        for i in range(n)
    ]  # fmt: skip


def _obstacles(data, n):
    extra = [
        {"id": f"o{i}", "shape": "sphere", "radius_m": 0.2,
         "position_m": [1.0 + i % 28, 1.0 + i // 28, 58.0], "velocity_mps": [0.0, 0.0, 0.0]}
        for i in range(n - len(BASE["obstacle"]))
    ]  # fmt: skip
    data["obstacle"] += extra


def _waypoints(rows):
    """ball1 moving on `rows(value)` ([t, x, y, z] lists) instead of position/velocity."""

    def change(data, value):
        ball = data["obstacle"][0]
        del ball["position_m"], ball["velocity_mps"]
        ball["waypoints"] = rows(value)

    return change


def _accel(rows, **fixed):
    """ball1 (at 1 m/s along x from [1, 15.2, 23.5]) with accel_mps2 = rows(value), and any
    `fixed` keys set."""

    def change(data, value):
        data["obstacle"][0]["accel_mps2"] = rows(value)
        data["obstacle"][0].update(fixed)

    return change


def _second_uav(start, goal):
    return lambda data, value: data["uav"].append(
        {"id": "uav2", "start_m": start(value), "goal_m": goal(value)}
    )


BALL1, SLAB1, BALL2 = 'obstacle[0] ("ball1")', 'obstacle[1] ("slab1")', 'obstacle[2] ("ball2")'
BOUNDS = [
    # label, build(value), at the bound, just inside, just outside, key, words of the problem
    ("steps", _with(s=_put("scenario", "steps")), 1000, 999, 1001, "scenario.steps",
     "must be <= 1000"),
    ("duration", _with(d=_put("scenario", "duration_s")), 86400.0, _down(86400.0),
     _up(86400.0), "scenario.duration_s", "must be <= 86400"),
    ("dt", _with(d=_fixed("scenario", "duration_s", value=1.0), dt=_put("scenario", "dt_s")),
     1.0, 0.5, _up(1.0), "scenario.dt_s", "must be <= duration_s = 1.0"),
    ("ticks", _with(dt=_fixed("scenario", "dt_s", value=0.5), d=_put("scenario", "duration_s")),
     50000.0, 49999.0, _up(50000.0), "scenario.duration_s", "at most 100000 steps of dt_s"),
    ("world coordinate", _with(x=_shift_x), -1e6, -1e6 + 1, _down(-1e6),
     "world.bounds_min_m[0]", "must be within +-1e+06"),
    ("world edge", _with(y=_put("world", "bounds_max_m", 1)), 10000.0, 9999.0, _up(10000.0),
     "world.bounds_max_m", "y: the world must be at most 10000 m wide"),
    ("uav count", _with(n=_uavs), 1000, 999, 1001, "uav", "at most 1000 UAVs, got 1001"),
    ("obstacle count", _with(n=_obstacles), 1000, 999, 1001, "obstacle",
     "at most 1000 obstacles, got 1001"),
    ("waypoint count", _with(w=_waypoints(lambda n: [[t, 1, 15.2, 23.5] for t in range(n)])),
     1000, 999, 1001, f"{BALL1}.waypoints", "at most 1000 waypoints, got 1001"),
    ("attempts", _with(a=_put("gcu", "max_attempts")), 100, 99, 101, "gcu.max_attempts",
     "must be <= 100"),
    ("hold attempts", _with(a=_put("gcu", "max_hold_attempts")), 100, 99, 101,
     "gcu.max_hold_attempts", "must be <= 100"),
    ("intermediate goals", _with(k=_put("gcu", "max_intermediate_goals")), 16, 15, 17,
     "gcu.max_intermediate_goals", "must be <= 16"),
    ("margin", _with(m=_put("gcu", "margin_m")), _L, _L - 1, _up(_L), "gcu.margin_m",
     "must be <= 60"),
    ("hold horizon", _with(h=_put("gcu", "hold_horizon_s")), 86400.0, 1.0, _up(86400.0),
     "gcu.hold_horizon_s", "must be <= 86400"),
    ("reaction", _with(r=_put("gcu", "reaction_s")), 86400.0, 1.0, _up(86400.0),
     "gcu.reaction_s", "must be <= 86400"),
    ("known from", _with(k=_put("obstacle", 2, "known_from_s")), 86400.0, 1.0, _up(86400.0),
     f"{BALL2}.known_from_s", "must be <= 86400"),
    ("radius", _with(far=_fixed("obstacle", 0, "position_m", value=[-500.0, 15.2, 23.5]),
                     r=_put("obstacle", 0, "radius_m")),
     _D / 2, _D / 2 - 1, _up(_D / 2), f"{BALL1}.radius_m", "a diameter at most the world's"),
    ("box edge", _with(e=_put("obstacle", 1, "size_m", 0)), _D, _D - 1, _up(_D),
     f"{SLAB1}.size_m[0]", "the world's diagonal"),
    ("yaw", _with(y=_put("obstacle", 1, "yaw_rad")), 2 * math.pi, 6.0, _up(2 * math.pi),
     f"{SLAB1}.yaw_rad", "must be <= 2 pi"),
    ("negative yaw", _with(y=_put("obstacle", 1, "yaw_rad")), -2 * math.pi, -6.0,
     _down(-2 * math.pi), f"{SLAB1}.yaw_rad", "must be >= -6.28"),
    ("position", _with(x=_put("obstacle", 0, "position_m", 0)), -600.0, -599.0, _down(-600.0),
     f"{BALL1}.position_m", "x = -600.0000000000001 is more than 10 x the world's largest"),
    ("waypoint position", _with(w=_waypoints(lambda z: [[0, 1, 15.2, 23.5], [9e3, 1, 15.2, z]])),
     660.0, 659.0, _up(660.0), f"{BALL1}.waypoints[1]", "outside the world (-600 .. 660)"),
    ("waypoint time", _with(w=_waypoints(lambda t: [[t, 1, 15.2, 23.5]])), -86400.0, 0.0,
     _down(-86400.0), f"{BALL1}.waypoints[0][0]", "must be within +-86400"),
    ("speed per world", _with(v=_put("obstacle", 0, "velocity_mps", 0)), _L, _L - 1, _up(_L),
     f"{BALL1}.velocity_mps", "speed 60.00000000000001 m/s is above 60 m/s"),
    ("speed", _with(dt=_fixed("scenario", "dt_s", value=0.5), v=_put("obstacle", 0,
                                                                    "velocity_mps", 0)),
     100.0, 99.0, _up(100.0), f"{BALL1}.velocity_mps", "is above 100 m/s"),
    ("waypoint speed", _with(w=_waypoints(lambda x: [[0, 0, 15.2, 23.5], [1, x, 15.2, 23.5]])),
     _L, _L - 1, _up(_L), f"{BALL1}.waypoints[1]", "is above 60 m/s"),
    ("accel row count", _with(a=_accel(lambda n: [[t, 0, 0, 0] for t in range(n)])), 1000, 999,
     1001, f"{BALL1}.accel_mps2", "at most 1000 rows, got 1001"),
    ("accel", _with(a=_accel(lambda ax: [[0, ax, 0, 0], [0.1, 0, 0, 0]])), 100.0, 99.0,
     _up(100.0), f"{BALL1}.accel_mps2[0]", "is above MAX_ACCEL_MPS2 = 100 m/s^2"),
    ("declared accel", _with(a=_accel(lambda _: [[0, 0, 0, 0], [1, 0, 2.0, 0], [2, 0, 0, 0]]),
                             m=_put("obstacle", 0, "max_accel_mps2")),
     2.0, 2.5, _down(2.0), f"{BALL1}.accel_mps2[1]", "above this obstacle's max_accel_mps2"),
    ("max accel", _with(m=_put("obstacle", 0, "max_accel_mps2")), 100.0, 99.0, _up(100.0),
     f"{BALL1}.max_accel_mps2", "must be <= 100"),
    ("accel time", _with(a=_accel(lambda t: [[0, 0, 0, 0], [t, 0, 0, 0]])), 86400.0, 1.0,
     _up(86400.0), f"{BALL1}.accel_mps2[1][0]", "must be <= 86400"),
    # 1 m/s along x at t = 0, then a_x = x for 1 s: 1 + x m/s at t = 2 s
    ("accel speed", _with(a=_accel(lambda x: [[0, 0, 0, 0], [1, x, 0, 0], [2, 0, 0, 0]])),
     _L - 1, _L - 2, _up(_L - 1), f"{BALL1}.accel_mps2[1]", "at t = 2 s is above 60 m/s"),
    # ball2 (r = 1.5, a pop-up) moved to [10, 20, 30]; the start [x, 20, 30]: clearance x - 11.5
    ("start clear", _with(b=_fixed("obstacle", 2, "position_m", value=[10.0, 20.0, 30.0]),
                          s=_put("uav", 0, "start_m", 0),
                          yz=lambda d, _: d["uav"][0]["start_m"].__setitem__(slice(1, 3),
                                                                               [20.0, 30.0])),
     12.0, 12.5, _down(12.0), 'uav[0] ("uav1").start_m',
     'from the surface of obstacle[2] ("ball2") at t = 0, less than safety_radius_m = 0.5'),
    ("start separation", _with(u=_second_uav(lambda x: [x, 7.0, 2.0], lambda x: [20, 40, 50])),
     6.0, 6.5, _down(6.0), 'uav[1] ("uav2").start_m',
     "m from uav[0] (\"uav1\")'s start_m, less than 2 x safety_radius_m = 1.0"),
    ("goal separation", _with(u=_second_uav(lambda x: [20, 7, 2], lambda x: [x, 33.0, 45.0])),
     11.0, 11.5, _down(11.0), 'uav[1] ("uav2").goal_m',
     "m from uav[0] (\"uav1\")'s goal_m, less than 2 x safety_radius_m = 1.0"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("label", "build", "at", "inside", "outside", "key", "words"),
    BOUNDS,
    ids=[b[0] for b in BOUNDS],
)
def test_each_bound_holds_at_its_value_and_refuses_beyond_it(
    label, build, at, inside, outside, key, words
):
    for value in (at, inside):
        Scenario.from_dict(build(value), source="test.toml")  # accepted
    with pytest.raises(ScenarioError) as err:
        Scenario.from_dict(build(outside), source="test.toml")
    assert err.value.key == key
    assert words in err.value.problem
    text = str(err.value)
    assert text.startswith(f"test.toml: {key}: ") and "\n" not in text and len(text) < 400


def test_the_issues_scenarios_are_refused_by_name():
    """Issue 14's findings: each loaded and then crashed or ran for minutes, or was accepted."""
    cases = [
        (_set(("obstacle", 0, "velocity_mps"), [1.0, 0.0, -1e308]), f"{BALL1}.velocity_mps"),
        (_set(("obstacle", 1, "size_m"), [1e9, 1, 20]), f"{SLAB1}.size_m[0]"),
        (_set(("world", "bounds_max_m"), [30, 50, 9e18]), "world.bounds_max_m[2]"),
        (_set(("uav", 0, "start_m"), [1.0, 15.2, 23.5]), 'uav[0] ("uav1").start_m'),  # in ball1
        (lambda d: d["uav"].extend({"id": f"c{i}", "start_m": [5, 7, 2], "goal_m": [9, 9, i + 3]}
                                   for i in range(20)), 'uav[1] ("c0").start_m'),  # co-located
    ]  # fmt: skip
    for mutate, key in cases:
        with pytest.raises(ScenarioError) as err:
            Scenario.from_dict(_broken(mutate), source="issue.toml")
        assert err.value.key == key and "\n" not in str(err.value)


def test_start_clearance_is_the_gcus_clearance():
    """The loader's clearance (pure Python) against `dcuav.gcu.world`'s (numpy, the closed
    forms the GCU checks with) at random points around a sphere and a yawed box."""
    from dcuav.common.domain import scenario as sc
    from dcuav.gcu.world import Obstacle, World

    specs = Scenario.load("case2").obstacles[:2]  # ball1 (sphere) and slab1 (box, yaw 0.5)
    world = World(tuple(Obstacle.from_spec(o) for o in specs), [-100] * 3, [100] * 3)
    rng = np.random.default_rng(5)
    for o in specs:
        centre = np.array(o.position_m)
        for p in centre + rng.uniform(-5, 5, size=(200, 3)):
            # the GCU's clearance over [0, 1 ns] of a UAV hovering at p: the obstacle moves
            # by < 1e-8 m in that time
            gcu = world.interval_clearance([0.0, 1e-9], [p, p]).clearance_m[
                0, world.ids.index(o.id)
            ]
            # 1e-7: the motion above and float rounding of the rotation, far below any bound
            assert sc._clearance(tuple(p), o, o.position_m) == pytest.approx(gcu, abs=1e-7)


def test_waypoint_obstacles_are_placed_where_they_are_at_t_zero():
    """Interpolated between the waypoints around t = 0, held at the first before its time and
    at the last after it; a goal is not checked against obstacles (module docstring)."""
    start = BASE["uav"][0]["start_m"]  # [5, 7, 2]

    def ball1_on(rows):
        data = _with(w=_waypoints(lambda _: rows))(None)
        data["obstacle"][0]["radius_m"] = 1.0
        return data

    through_start_at_0 = [[-2.0, 5.0, 3.0, 2.0], [2.0, 5.0, 11.0, 2.0]]  # at [5, 7, 2] at t = 0
    for rows in (through_start_at_0, [[3.0, *start]], [[-9.0, 20, 40, 50], [-1.0, *start]]):
        with pytest.raises(ScenarioError, match=r'start_m: .* obstacle\[0\] \("ball1"\) at t = 0'):
            Scenario.from_dict(ball1_on(rows))
    Scenario.from_dict(ball1_on([[1.0, 25, 7, 2], [2.0, *start], [3.0, 25, 7, 2]]))  # later
    # a goal inside a static obstacle loads: the GCU holds the UAV short of it
    blocked = _broken(_set(("obstacle", 2, "position_m"), BASE["uav"][0]["goal_m"]))
    assert Scenario.from_dict(blocked).obstacles[2].position_m == (10.0, 33.0, 45.0)


def test_errors_are_one_line_and_short_whatever_the_file_holds():
    for mutate, key in [
        (_set(("scenario", "bad\nkey"), 1), "scenario.bad\nkey"),
        (_set(("uav", 0, "start_m"), list(range(10**6))), 'uav[0] ("uav1").start_m'),
        (_set(("scenario", "params"), "p" * 10**6), "scenario.params"),
        (_set(("scenario", "seed"), -(10**5000)), "scenario.seed"),
        (_set(("scenario", "duration_s"), 10**400), "scenario.duration_s"),
    ]:
        with pytest.raises(ScenarioError) as err:
            Scenario.from_dict(_broken(mutate), source="big.toml")
        assert err.value.key == key
        text = str(err.value)
        assert "\n" not in text and len(text) < 400, text[:500]


def test_placements_name_the_first_pair_the_nested_loops_would():
    """`placements` checks only the pairs a vectorised distance finds near (with a round-off
    allowance), each exactly: on random crowded scenes it refuses with the very message of
    checking every pair in order (every UAV against every obstacle, then every pair of UAVs),
    or accepts exactly when that does."""
    import math as _m
    import random

    from dcuav.common.domain import scenario as sc_mod

    rng = random.Random(5)
    refused = 0
    for _case in range(60):
        uavs = [
            {"id": f"u{i}", "start_m": [rng.uniform(1, 6) for _ in range(3)],
             "goal_m": [rng.uniform(1, 6) for _ in range(3)]}
            for i in range(rng.randint(1, 6))
        ]  # fmt: skip
        obstacles = []
        for j in range(rng.randint(0, 5)):
            p = [rng.uniform(2, 7) for _ in range(3)]
            if rng.random() < 0.5:
                obstacles.append({"id": f"o{j}", "shape": "sphere", "position_m": p,
                                  "radius_m": rng.uniform(0.2, 1.0)})  # fmt: skip
            else:
                obstacles.append({"id": f"o{j}", "shape": "box", "position_m": p,
                                  "size_m": [rng.uniform(0.2, 1.5) for _ in range(3)],
                                  "yaw_rad": rng.uniform(-3, 3)})  # fmt: skip
        data = {
            "scenario": {"name": "crowd", "steps": 10, "dt_s": 1.0, "duration_s": 30,
                         "params": "paper", "safety_radius_m": 0.5},
            "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [20, 20, 20]},
            "uav": uavs,
            "obstacle": obstacles,
        }  # fmt: skip
        try:
            Scenario.from_dict(data)
            got = None
        except sc_mod.ScenarioError as exc:
            got = str(exc)
        want = None
        # The nested loops, written out (the message of the first failing pair).
        for i, u in enumerate(uavs):
            for j, o in enumerate(obstacles):
                d = [a - b for a, b in zip(u["start_m"], o["position_m"], strict=True)]
                if o["shape"] == "sphere":
                    c = _m.hypot(*d) - o["radius_m"]
                else:
                    cs, sn = _m.cos(o["yaw_rad"]), _m.sin(o["yaw_rad"])
                    q = (cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2])
                    e = [abs(qi) - 0.5 * si for qi, si in zip(q, o["size_m"], strict=True)]
                    c = _m.hypot(*(max(x, 0.0) for x in e)) + min(max(e), 0.0)
                if c < 0.5 and want is None:
                    want = f'uav[{i}] ("{u["id"]}").start_m: ', f'obstacle[{j}] ("{o["id"]}")'
        if want is None:
            for what in ("start_m", "goal_m"):
                for i, a in enumerate(uavs):
                    for k, b in enumerate(uavs[:i]):
                        if _m.dist(a[what], b[what]) < 1.0 and want is None:
                            want = f'uav[{i}] ("{a["id"]}").{what}: ', f'uav[{k}] ("{b["id"]}")'
        if want is None:
            assert got is None, got
        else:
            assert got is not None and all(w in got for w in want), (got, want)
        refused += want is not None
    assert 10 < refused < 50  # both outcomes were met


def test_a_file_is_parsed_once_per_content(tmp_path):
    """`from_file` gives the same immutable object for the same bytes at the same path (a
    fleet's processes, forked from a server that parsed it, do not parse it again); a changed
    file is read anew; a broken one raises every time, and once fixed it loads."""
    path = tmp_path / "s.toml"
    text = (SCENARIO_DIR / "case1.toml").read_text()
    path.write_text(text)
    first = Scenario.from_file(path)
    assert Scenario.load(str(path)) is first and Scenario.from_file(path) is first
    path.write_text(text.replace('name = "case1"', 'name = "changed"'))
    assert Scenario.from_file(path).name == "changed"
    path.write_text(text.replace("[scenario]", "[scenario", 1))
    for _ in range(2):
        with pytest.raises(ScenarioError, match="not valid TOML"):
            Scenario.from_file(path)
    path.write_text(text)
    assert Scenario.from_file(path) == first
    path.write_bytes(b"\xff\xfe[scenario]\n")
    with pytest.raises(ScenarioError, match=r"s\.toml: toml: not valid TOML \(not UTF-8"):
        Scenario.from_file(path)


def test_the_fork_server_parses_a_service_childs_scenario_before_forking_it(tmp_path):
    from dcuav.common.domain import scenario as module
    from dcuav.common.runtime.forkserver import _parse_scenario

    path = tmp_path / "fleet.toml"
    path.write_text((SCENARIO_DIR / "crossing.toml").read_text())
    before = module._parse.cache_info()
    _parse_scenario(["uav", str(path), "--id", "west"])
    assert module._parse.cache_info().misses == before.misses + 1  # parsed here
    Scenario.load(str(path))  # what the child does: found parsed
    assert module._parse.cache_info().hits == before.hits + 1
    for args in (["auth", str(path)], ["uav", "--help"], ["gcu"], ["record", "no_such"]):
        _parse_scenario(args)  # not a service's scenario, or one that does not load: no error
    (tmp_path / "bad.toml").write_text("[scenario")
    _parse_scenario(["gcu", str(tmp_path / "bad.toml")])  # left to the child to report
