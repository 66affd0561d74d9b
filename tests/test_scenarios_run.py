"""Every shipped scenario flies in-process and is ok; the written summary is read back and
checked on its own (the contract's keys, the goal, the clearance of the flown path: with the
rigid-body plant, its 10 Hz samples)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import safety_oracle as oracle

from dcuav.common.bench.runtime import crossroads_scenario_dict, ring_scenario_dict
from dcuav.common.cli import main
from dcuav.common.domain.plant_spec import goal_tolerance_m, samples_per_tick
from dcuav.common.domain.scenario import Scenario, shipped
from dcuav.gcu.sim import run_scenario, write_outputs

TOP_KEYS = {"scenario", "ok", "sim_time_s", "uavs"}
UAV_KEYS = {
    "reached", "final_error_m", "collisions", "min_clearance_m", "replans", "intermediate_goals_m",
    "flown", "max_tracking_error_m", "median_tracking_error_m",
}  # fmt: skip


def verify_summary(summary: dict, sc: Scenario) -> None:
    """Check a summary from its data alone, against the scenario's world."""
    assert set(summary) == TOP_KEYS
    assert summary["scenario"] == sc.name
    s = sc.safety_radius_m
    rigid = sc.plant.model == "rigid_body"
    # A sample at every planner step; with the rigid body, 10 Hz or more.
    spacing = sc.dt_s / samples_per_tick(sc.dt_s) if rigid else sc.dt_s
    paths = {}
    for uid, u in summary["uavs"].items():
        assert set(u) == UAV_KEYS
        flown = np.array(u["flown"], dtype=float)
        assert flown.shape[1] == 4 and flown[0, 0] == 0.0
        assert np.allclose(np.diff(flown[:, 0]), spacing)
        assert spacing <= (0.1 + 1e-12 if rigid else sc.dt_s)
        assert 0 <= u["median_tracking_error_m"] <= u["max_tracking_error_m"]
        if rigid:  # inside the tube the GCU checked with
            assert u["max_tracking_error_m"] <= sc.plant.tube_m
        else:
            assert u["max_tracking_error_m"] == 0.0
        assert np.allclose(flown[0, 1:], sc.uav(uid).start_m)
        paths[uid] = flown
    for uid, u in summary["uavs"].items():
        flown = paths[uid]
        # The independent oracle (tests/safety_oracle.py, no code of gcu/world.py): the exact
        # minimum lies in [sampled - bound, sampled]; 1e-9 m of float round-off either side.
        clr = oracle.flown_clearance(summary, sc, uid)
        assert clr.min_lower_m - 1e-9 <= u["min_clearance_m"] <= clr.min_sampled_m + 1e-9, uid
        assert clr.max_bound_m <= 1e-3
        assert u["collisions"] == clr.episodes(s)[0] == clr.episodes(s)[1], uid
        error = float(np.linalg.norm(flown[-1, 1:4] - sc.uav(uid).goal_m))
        assert error == pytest.approx(u["final_error_m"], abs=1e-9)
    ok = all(
        u["reached"]
        and u["final_error_m"] <= goal_tolerance_m(sc.plant)
        and u["min_clearance_m"] >= s
        for u in summary["uavs"].values()
    )
    assert summary["ok"] == ok


@pytest.mark.parametrize("name", shipped())
def test_every_shipped_scenario_runs_in_process_and_is_ok(name, tmp_path):
    sc = Scenario.load(name)
    res = run_scenario(sc)
    path = write_outputs(res, tmp_path)
    summary = json.loads(path.read_text())
    verify_summary(summary, sc)
    assert summary["ok"], json.dumps({k: v for k, v in summary.items() if k != "uavs"})
    for u in summary["uavs"].values():
        assert u["collisions"] == 0 and u["min_clearance_m"] >= sc.safety_radius_m
    run = json.loads((tmp_path / "run.json").read_text())
    assert Scenario.from_dict(run["scenario"]) == sc  # the run records what it ran
    assert run["runtime"] == "in-process"


@pytest.mark.parametrize("name", [n for n in shipped() if n != "case1"])
def test_scenes_are_not_trivial_without_the_gcu(name):
    """With every plan approved unchecked, every scene but free-space Case 1 collides."""
    sc = Scenario.load(name)
    res = run_scenario(sc, gcu_enabled=False)
    verify_summary(res.summary, sc)
    assert not res.summary["ok"]
    assert any(u["collisions"] > 0 for u in res.summary["uavs"].values())


def test_case2_needs_the_gcu_twice_like_the_paper():
    """Case 2: an intermediate goal at the first check, a second one from monitoring (the
    paper's T1 = [T_d1, T_d2, T_d])."""
    res = run_scenario(Scenario.load("case2"))
    u = res.summary["uavs"]["uav1"]
    assert len(u["intermediate_goals_m"]) == 2 and u["replans"] == 2
    kinds = [e["kind"] for e in res.events]
    assert "conflict" in kinds  # found by monitoring, in flight


def test_dcuav_run_in_process_exit_codes(tmp_path, capsys):
    assert main(["run", "case1", "--in-process", "--out", str(tmp_path / "c1"), "--quiet"]) == 0
    assert json.loads((tmp_path / "c1" / "summary.json").read_text())["ok"] is True
    assert (
        main(
            ["run", "case2", "--in-process", "--no-gcu", "--out", str(tmp_path / "off"), "--quiet"]
        )
        == 1
    )
    assert main(["run", "no_such_scene", "--in-process"]) == 2
    assert "no shipped scenario" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# The command line: each command imports only its own module.
def test_the_command_table_matches_what_each_module_registers():
    from dcuav.common import cli

    for module in cli.COMMAND_MODULES:
        parser = cli.build_parser((module,))
        registered = set(parser._subparsers._group_actions[0].choices)
        assert registered == {c for c, m in cli.COMMANDS.items() if m == module}, module


@pytest.mark.parametrize(
    ("argv", "absent"),
    [
        (
            ["uav", "--help"],
            (
                "dcuav.common.cli.plan",
                "dcuav.gcu.sim",
                "dcuav.common.bench",
                "dcuav.common.runtime.logger",
                "numpy",
            ),
        ),
        (
            ["run", "--help"],
            (
                "dcuav.common.cli.plan",
                "dcuav.gcu.sim",
                "dcuav.common.bench",
                "dcuav.common.runtime.services",
                "numpy",
            ),
        ),
    ],
)
def test_a_command_imports_only_its_own_module(argv, absent):
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from dcuav.common.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print(sorted(m for m in {list(absent) + ['dcuav.common.cli']!r} if m in sys.modules))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True,
        cwd=Path(__file__).resolve().parent.parent,
    )  # fmt: skip
    assert proc.stdout.strip().splitlines()[-1] == "['dcuav.common.cli']"
    assert f"usage: dcuav {argv[0]}" in proc.stdout


@pytest.mark.parametrize("argv", [["--help"], ["--help", "run"]])
def test_help_lists_every_command(argv, capsys):
    """`main` loads every command's module for `--help` first, whatever follows it (it picks a
    single module only for a command named first); each command has its own help line."""
    import re

    from dcuav.common import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert re.findall(r"^    (\w+)  ", out, re.M) == list(cli.COMMANDS)


@pytest.mark.parametrize(
    ("name", "build"),
    [
        ("ring10", lambda: ring_scenario_dict(10)),
        ("ring20", lambda: ring_scenario_dict(20)),
        ("crossroads50", lambda: crossroads_scenario_dict(50)),
    ],
)
def test_dense_traffic_scenes_are_their_generators_and_flow(name, build):
    """The shipped dense-traffic scenes (issue 17) are what their generators give, every goal
    is another UAV's start, and every UAV reaches its goal well before the duration ends."""
    sc = Scenario.load(name)
    assert sc == Scenario.from_dict(build())
    starts = {tuple(u.start_m) for u in sc.uavs}
    assert all(tuple(u.goal_m) in starts for u in sc.uavs)  # a swap: every goal is taken
    res = run_scenario(sc)
    assert res.summary["ok"]
    assert res.summary["sim_time_s"] <= sc.duration_s / 2


def test_bench_traffic_quick_flows_and_says_so(capsys):
    """`dcuav bench traffic --quick`: a ring, a crossing and a shuffle (a derangement of a
    grid), each ok with the make-way rule; the rows as JSON; exit 0."""
    assert main(["bench", "traffic", "--quick", "--json"]) == 0
    out = capsys.readouterr().out
    rows = json.loads(out[out.index("[\n") :])
    assert [r["group"] for r in rows] == ["ring", "crossroads", "shuffle"]
    for r in rows:
        assert r["ok"] and r["reached"] == r["uavs"] and r["collisions"] == 0, r
        assert r["min_clearance_m"] >= 0.5 and r["make_way"] > 0 and r["end_s"] < 300


def test_a_shuffle_is_a_derangement_of_the_grid():
    from dcuav.common.bench.runtime import shuffle_scenario_dict

    for seed in range(5):
        sc = Scenario.from_dict(shuffle_scenario_dict(seed))
        starts = sorted(tuple(u.start_m) for u in sc.uavs)
        assert sorted(tuple(u.goal_m) for u in sc.uavs) == starts  # a permutation
        assert all(u.start_m != u.goal_m for u in sc.uavs)  # nobody stays
    assert shuffle_scenario_dict(1) == shuffle_scenario_dict(1)  # seeded
    assert shuffle_scenario_dict(1) != shuffle_scenario_dict(2)
