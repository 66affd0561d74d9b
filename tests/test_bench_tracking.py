"""Issue 16's benchmarks: `dcuav bench tracking`'s conditions and step sizes, and `dcuav bench
avoidance --plant rigid_body`'s scenes (the same scenes with [plant]/[wind] tables)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from dcuav.common.bench import avoidance, tracking
from dcuav.common.runtime.process import CliError


def test_conditions_one_factor_at_a_time():
    spec = {c: tracking.condition_spec(c, 100.0, 3) for c in tracking.CONDITIONS}
    calm, mean, gusts, model, issue = (spec[c] for c in ("calm", "mean", "gusts", "model", "issue"))
    assert calm.model == "rigid_body" and calm.wind.seed == 3
    assert (calm.mass_error, calm.inertia_error, calm.drag_n_per_mps) == (0, 0, 0)
    assert calm.wind.gust_std_mps == 0 and not np.any(calm.wind.mean_mps)
    # the wind pushes through the drag only: both wind conditions carry it, and no mass error
    for s in (mean, gusts):
        assert s.drag_n_per_mps == 0.1 and s.mass_error == s.inertia_error == 0
    assert tuple(mean.wind.mean_mps) == (1.0, -0.5, 0.0) and mean.wind.gust_std_mps == 0
    assert not np.any(gusts.wind.mean_mps) and gusts.wind.gust_std_mps == 0.6
    assert gusts.wind.gust_time_s == 2.0
    assert (model.mass_error, model.inertia_error, model.drag_n_per_mps) == (0.1, 0.1, 0.1)
    assert model.wind.gust_std_mps == 0 and not np.any(model.wind.mean_mps)
    assert issue.wind.gust_std_mps == 0.6 and tuple(issue.wind.mean_mps) == (1.0, -0.5, 0.0)
    assert issue.mass_error == issue.inertia_error == issue.drag_n_per_mps == 0.1


def test_steps_keep_the_horizon_and_lists_parse():
    assert [tracking.steps_for(d) for d in (1.0, 0.5, 0.25, 2.0)] == [10, 20, 40, 5]
    for bad in (0.3, 0.0, 20.0, float("nan")):
        with pytest.raises(ValueError):
            tracking.steps_for(bad)
    assert tracking.parse_list(" calm, issue ,", tracking.CONDITIONS) == ("calm", "issue")
    assert tracking.parse_list("", kind=float) == ()
    assert tracking.parse_list("0.5,0.25", kind=float) == (0.5, 0.25)
    with pytest.raises(ValueError, match="'windy'"):
        tracking.parse_list("calm,windy", tracking.CONDITIONS)


def test_tracking_tables_small_run():
    """Case 1 and Case 2 only, no wind, dt 1 and 0.5: every table row is there (no "issue"
    condition: no detailed table); the finer plans' corner rounding is smaller."""
    rep = tracking.run(count=0, conditions=("calm",), dts=(1.0, 0.5), progress=False)
    assert len(rep["records"]) == 2 * 2  # 2 problems x 2 steps
    assert rep["summary"] == []
    assert {(r["set"], r["condition"]) for r in rep["conditions"]} == {
        (s, "calm") for s in ("case1", "case2", "all")
    }
    bound = {(r["condition"], r["dt"]): r["rounding_bound_max_m"] for r in rep["steps"]}
    assert bound[("calm", 0.5)] < bound[("calm", 1.0)]
    text = tracking.format_report(rep)
    assert "| case1 (1) | max err" in text and "| no wind | 0.5 | 20 | 2 |" in text


def _args(**kw):
    base = {o: None for o, _, _ in avoidance._PLANT_OPTIONS}
    return argparse.Namespace(**{"plant": None, "sensing": False, **base, **kw})


def test_avoidance_plant_tables():
    assert avoidance.plant_tables(_args()) is None
    assert avoidance.plant_tables(_args(plant="kinematic")) is None
    with pytest.raises(CliError, match="--gust-std needs --plant rigid_body"):
        avoidance.plant_tables(_args(gust_std=1.0))
    with pytest.raises(CliError, match="--sensing"):
        avoidance.plant_tables(_args(plant="rigid_body", sensing=True))
    assert avoidance.plant_tables(_args(plant="rigid_body")) == avoidance.ISSUE16_PLANT
    t = avoidance.plant_tables(_args(plant="rigid_body", gust_std=1.0, wind_mean=[0, 2, 0]))
    assert t["wind"] == {"mean_mps": [0, 2, 0], "gust_std_mps": 1.0, "gust_time_s": 2.0}
    assert t["plant"] == avoidance.ISSUE16_PLANT["plant"]
    with pytest.raises(CliError, match="plant.rate_hz"):  # the scenario's own message
        avoidance.plant_tables(_args(plant="rigid_body", plant_rate=10.0))


def test_avoidance_rigid_scene_is_the_same_scene():
    for i in range(3):
        plain = avoidance.random_scene(0, i)
        rigid = avoidance.random_scene(0, i, plant=avoidance.ISSUE16_PLANT)
        assert plain.plant.model == "kinematic" and rigid.plant.model == "rigid_body"
        assert rigid.plant.tube_m == 0.5 and rigid.plant.wind.gust_std_mps == 0.6
        assert rigid.plant.wind.seed == avoidance.wind_seed(0, i)
        assert [u.start_m for u in plain.uavs] == [u.start_m for u in rigid.uavs]
        assert [u.goal_m for u in plain.uavs] == [u.goal_m for u in rigid.uavs]
        assert plain.obstacles == rigid.obstacles
    seeds = {avoidance.wind_seed(s, i) for s in range(3) for i in range(50)}
    assert len(seeds) == 150  # per scene


def test_tracking_distribution():
    flights = [{"max_tracking_error_m": m, "median_tracking_error_m": m / 10} for m in range(1, 21)]
    d = avoidance.tracking_distribution(flights)
    assert d["max"] == {"median": 10.5, "p95": pytest.approx(19.05), "max": 20}
    assert d["median"]["median"] == pytest.approx(1.05)
