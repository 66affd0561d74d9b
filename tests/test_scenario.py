"""Scenario files: the shipped ones load, resolve to plain data and back, and every broken
file is rejected with an error naming the file, the key and the problem."""

from __future__ import annotations

import copy
import json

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
