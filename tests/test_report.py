"""flown.csv (what each UAV flew: full state, controls, rotor speeds) and `dcuav report` (the
run's figures), read back: the CSV against the summary and the model, the two runtimes
against each other, every PNG decoded, every figure's data against the run's files, and the
errors for a folder that is not a finished run."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dcuav.common.cli import main
from dcuav.common.domain.model import (
    CONTROL_NAMES,
    ROTOR_NAMES,
    STATE_NAMES,
    controls_from_rotor_speeds,
    euler_step,
    get_params,
)
from dcuav.common.domain.scenario import Scenario

pytest.importorskip("matplotlib")
from matplotlib.image import imread  # noqa: E402

from dcuav.common.recording import report  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RUN_TIMEOUT_S = 300  # one multiprocess `dcuav run`, generous for 2 shared cores
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The columns as issue 12 spells them (written out, not taken from the code under test).
COLUMNS = [
    "uav_id", "t_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
    "phi_rad", "theta_rad", "psi_rad", "dphi_radps", "dtheta_radps", "dpsi_radps",
    "u1_N", "u2_Nm", "u3_Nm", "u4_Nm", "w1_radps", "w2_radps", "w3_radps", "w4_radps",
    "plan_id",
]  # fmt: skip
# Two UAVs that must deconflict, and a yawed box patrolling on waypoints (piecewise linear).
TWO_TOML = """
[scenario]
name = "two"
steps = 10
dt_s = 1.0
params = "paper"
duration_s = 60
safety_radius_m = 0.5

[world]
bounds_min_m = [0, 0, 0]
bounds_max_m = [30, 30, 20]

[[uav]]
id = "a"
start_m = [5, 15, 8]
goal_m = [25, 15, 8]

[[uav]]
id = "b"
start_m = [15, 5, 8]
goal_m = [15, 25, 8]

[[obstacle]]
id = "patrol"
shape = "box"
size_m = [2, 2, 2]
yaw_rad = 0.3
waypoints = [[0, 20, 22, 8], [10, 20, 16, 8], [20, 8, 16, 8]]
"""


def _run_in_process(scenario: Scenario, out: Path) -> Path:
    from dcuav.gcu.sim import run_scenario, write_outputs

    write_outputs(run_scenario(scenario), out)
    return out


@pytest.fixture(scope="module")
def case2_dir(tmp_path_factory) -> Path:
    return _run_in_process(Scenario.load("case2"), tmp_path_factory.mktemp("case2"))


@pytest.fixture(scope="module")
def two_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("two")
    (d / "two.toml").write_text(TWO_TOML)
    return _run_in_process(Scenario.load(d / "two.toml"), d / "out")


def _rows(run_dir: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(run_dir / "flown.csv", newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), list(reader)


def _columns(rows, uid: str, names) -> np.ndarray:
    return np.array([[float(r[n]) for n in names] for r in rows if r["uav_id"] == uid])


# ---------------------------------------------------------------------------------------------
# flown.csv
@pytest.mark.parametrize("run", ["case2_dir", "two_dir"])
def test_flown_csv_has_the_full_state_the_controls_and_the_rotor_speeds(run, request):
    header, rows = _rows(request.getfixturevalue(run))
    assert header == COLUMNS
    assert header[2:14] == list(STATE_NAMES)  # the model's layout, once
    assert header[14:18] == list(CONTROL_NAMES)
    assert header[18:22] == list(ROTOR_NAMES)
    assert rows and all(len(r) == len(COLUMNS) for r in rows)


@pytest.mark.parametrize("run", ["case2_dir", "two_dir"])
def test_flown_csv_positions_are_the_summary_flown(run, request):
    d = request.getfixturevalue(run)
    summary = json.loads((d / "summary.json").read_text())
    _, rows = _rows(d)
    assert sorted({r["uav_id"] for r in rows}) == sorted(summary["uavs"])
    for uid, u in summary["uavs"].items():
        got = _columns(rows, uid, ("t_s", "x_m", "y_m", "z_m"))
        # repr round-trips a float: the same numbers, not close ones
        assert got.tolist() == u["flown"], uid


@pytest.mark.parametrize("run", ["case2_dir", "two_dir"])
def test_flown_controls_fly_the_flown_states(run, request):
    """Each row's controls, one Euler step of the model from its state, give the next row's
    state: the controls written are the ones flown (a step off, or another plan's, would be
    off by whole m/s). Tolerance 1e-9: ten times the planner's KKT tolerance (1e-10), which
    bounds its dynamics residual; a hover step is exact."""
    d = request.getfixturevalue(run)
    sc = Scenario.from_dict(json.loads((d / "run.json").read_text())["scenario"])
    p = get_params(sc.params)
    _, rows = _rows(d)
    for uid in sc.uav_ids:
        x = _columns(rows, uid, STATE_NAMES)
        u = _columns(rows, uid, CONTROL_NAMES)
        assert len(x) > 5
        assert np.abs(euler_step(x[:-1], u[:-1], sc.dt_s, p) - x[1:]).max() < 1e-9, uid
        hover = [p.hover_thrust_N, 0.0, 0.0, 0.0]
        assert np.sum(np.abs(u - hover).max(axis=1) > 1e-6) > 5  # planned steps, not hover


def test_the_flown_plan_ids_are_the_approved_plans(case2_dir):
    """plan_id says which approved plan each row flies: the first approved from t = 0, each
    later one from its approval."""
    run = json.loads((case2_dir / "run.json").read_text())
    _, rows = _rows(case2_dir)
    plans = run["plans"]["uav1"]
    assert len(plans) == sum(e["kind"] == "approved" for e in run["events"]) >= 2
    for r in rows:
        t = float(r["t_s"])
        expected = [p["plan_id"] for p in plans if p["sim_time_s"] <= t][-1]
        assert int(r["plan_id"]) == expected, r["t_s"]


@pytest.mark.parametrize("run", ["case2_dir", "two_dir"])
def test_flown_rotor_speeds_produce_the_controls(run, request):
    """The forward map (rotor speeds -> controls) of the model gives the controls back."""
    d = request.getfixturevalue(run)
    p = get_params(json.loads((d / "run.json").read_text())["scenario"]["scenario"]["params"])
    _, rows = _rows(d)
    for uid in {r["uav_id"] for r in rows}:
        w = _columns(rows, uid, ROTOR_NAMES)
        u = _columns(rows, uid, CONTROL_NAMES)
        assert np.all(w[:, [0, 2]] > 0) and np.all(w[:, [1, 3]] < 0)  # the rotors' signs
        np.testing.assert_allclose(controls_from_rotor_speeds(w, p), u, rtol=1e-12, atol=1e-15)


def test_run_json_holds_the_convergence_of_every_approved_plan(case2_dir):
    run = json.loads((case2_dir / "run.json").read_text())
    for plan in run["plans"]["uav1"]:
        res, lam = plan["residual_history"], plan["lambda_history"]
        assert len(res) == len(lam) + 1 == plan["iterations"] + 1
        assert plan["converged"] and res[-1] <= 1e-10 < res[0]  # the planner's tolerance
        assert all(0 < x <= 1 for x in lam)


def test_flown_csv_and_summary_are_identical_in_both_runtimes(case2_dir, tmp_path):
    """A lockstep multiprocess run writes the same bytes as the in-process loop."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    res = subprocess.run(
        [sys.executable, "-m", "dcuav.common.cli", "run", "case2", "--out", str(tmp_path),
         "--no-record", "--quiet"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    for name in ("flown.csv", "summary.json"):
        assert (tmp_path / name).read_bytes() == (case2_dir / name).read_bytes(), name
    mp = json.loads((tmp_path / "run.json").read_text())
    assert mp["runtime"] == "zenoh-lockstep"
    assert mp["plans"] == json.loads((case2_dir / "run.json").read_text())["plans"]


# ---------------------------------------------------------------------------------------------
# dcuav report
def _by_gid(fig, gid: str):
    found = [a for ax in fig.axes for a in ax.get_children() if a.get_gid() == gid]
    assert len(found) == 1, (gid, len(found))
    return found[0]


def test_report_writes_valid_pngs(case2_dir, tmp_path):
    paths = report.draw_report(case2_dir, tmp_path / "fig")
    names = {p.name for p in paths}
    assert names == {
        "path_3d.png", "path_top.png", "controls_uav1.png", "rotors_uav1.png",
        "convergence_uav1.png", "clearance_uav1.png",
    }  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == sorted(names)
    for p in paths:
        assert p.read_bytes()[:8] == PNG_SIGNATURE, p
        image = imread(p)
        assert image.ndim == 3 and image.shape[0] >= 400 and image.shape[1] >= 600, p
        assert float(np.ptp(image[..., :3])) > 0.5, p  # drawn, not blank


def test_report_default_folder_and_command(case2_dir, capsys):
    assert main(["report", str(case2_dir)]) == 0
    out = capsys.readouterr().out
    assert "6 figures in" in out and str(case2_dir / "report" / "path_3d.png") in out
    assert (case2_dir / "report" / "clearance_uav1.png").read_bytes()[:8] == PNG_SIGNATURE


@pytest.mark.parametrize("run", ["case2_dir", "two_dir"])
def test_report_figures_plot_the_run(run, request):
    d = request.getfixturevalue(run)
    data = report.load_run(d)
    figs = report.build_figures(data)
    summary = json.loads((d / "summary.json").read_text())
    plans = json.loads((d / "run.json").read_text())["plans"]
    _, rows = _rows(d)
    for uid in summary["uavs"]:
        t = _columns(rows, uid, ("t_s",))[:, 0]
        xyz = _columns(rows, uid, ("x_m", "y_m", "z_m"))
        goals = np.array(summary["uavs"][uid]["intermediate_goals_m"]).reshape(-1, 3)
        # paths: 3D and from above, the intermediate goals of the summary
        np.testing.assert_array_equal(
            np.array(_by_gid(figs["path_3d"], f"path:{uid}").get_data_3d()).T, xyz
        )
        np.testing.assert_array_equal(
            np.array(_by_gid(figs["path_top"], f"path:{uid}").get_data()).T, xyz[:, :2]
        )
        if len(goals):
            np.testing.assert_array_equal(
                np.array(_by_gid(figs["path_3d"], f"goals:{uid}").get_data_3d()).T, goals
            )
        # controls and rotor speeds: the CSV's columns over its times
        for stem, names in (("controls", CONTROL_NAMES), ("rotors", ROTOR_NAMES)):
            fig = figs[f"{stem}_{uid}"]
            for name, column in zip(names, _columns(rows, uid, names).T, strict=True):
                line = _by_gid(fig, name)
                np.testing.assert_array_equal(line.get_xdata(), t)
                np.testing.assert_array_equal(line.get_ydata(), column)
        # convergence: one residual and one lambda series per approved plan, from run.json
        fig = figs[f"convergence_{uid}"]
        for p in plans[uid]:
            res = _by_gid(fig, f"residual:{p['plan_id']}")
            lam = _by_gid(fig, f"lambda:{p['plan_id']}")
            np.testing.assert_array_equal(res.get_ydata(), p["residual_history"])
            np.testing.assert_array_equal(lam.get_ydata(), p["lambda_history"])
            np.testing.assert_array_equal(lam.get_xdata(), np.arange(1, p["iterations"] + 1))
        series = [a.get_gid() for a in fig.axes[0].get_lines()]
        assert sorted(series) == sorted(f"residual:{p['plan_id']}" for p in plans[uid])


def _centre(spec: dict, t: np.ndarray) -> np.ndarray:
    """An obstacle's centre (T, 3) at times t (T,), from the scenario's numbers: waypoints
    linearly interpolated (held outside their span), else position_m + t velocity_mps."""
    if "waypoints" in spec:
        w = np.asarray(spec["waypoints"], float)
        return np.column_stack([np.interp(t, w[:, 0], w[:, i]) for i in (1, 2, 3)])
    return np.asarray(spec["position_m"]) + np.multiply.outer(t, spec["velocity_mps"])


def test_report_clearance_is_the_distance_to_each_obstacle(case2_dir):
    """At the flown samples the plotted clearance to each ball is |p - c(t)| - R with c(t)
    from the scenario's own numbers; its minimum is never below the summary's exact one and
    above it by at most what the relative motion covers in half a sample interval (the
    nearest sample lies that close to the exact minimum; clearance is 1-Lipschitz)."""
    data = report.load_run(case2_dir)
    fig = report.build_figures(data)["clearance_uav1"]
    run = json.loads((case2_dir / "run.json").read_text())
    summary = json.loads((case2_dir / "summary.json").read_text())
    _, rows = _rows(case2_dir)
    t = _columns(rows, "uav1", ("t_s",))[:, 0]
    xyz = _columns(rows, "uav1", ("x_m", "y_m", "z_m"))
    s = run["scenario"]["scenario"]["safety_radius_m"]
    lines = {line.get_gid(): line for line in fig.axes[0].get_lines()}
    obstacles = run["scenario"]["obstacle"]
    assert set(lines) >= {o["id"] for o in obstacles} | {"world bounds", "safety_radius"}
    np.testing.assert_array_equal(lines["safety_radius"].get_ydata(), [s, s])
    assert f"safety radius s = {s:g} m" in lines["safety_radius"].get_label()
    for spec in (o for o in obstacles if o["shape"] == "sphere"):
        line = lines[spec["id"]]
        at = np.searchsorted(line.get_xdata(), t)
        np.testing.assert_array_equal(line.get_xdata()[at], t)
        want = np.linalg.norm(xyz - _centre(spec, t), axis=1) - spec["radius_m"]
        np.testing.assert_allclose(line.get_ydata()[at], want, rtol=0, atol=1e-12)
    lowest = min(float(np.min(lines[k].get_ydata())) for k in lines if k != "safety_radius")
    exact = summary["uavs"]["uav1"]["min_clearance_m"]
    speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1).max() / run["scenario"]["scenario"]["dt_s"]
    obstacle_speed = max(np.linalg.norm(o["velocity_mps"]) for o in obstacles)
    half_interval = 0.5 * run["scenario"]["scenario"]["dt_s"] / report.SUBSTEPS
    assert exact - 1e-9 <= lowest <= exact + (speed + obstacle_speed) * half_interval
    assert f"{exact:.3f}" in lines["minimum"].get_label()


def test_report_draws_the_obstacles_at_their_closest_approach(case2_dir, two_dir):
    """The top view's obstacle is where the scenario puts it at the time its clearance to the
    UAVs is least (found here on the same samples, with the scenario's numbers)."""
    for d in (case2_dir, two_dir):
        data = report.load_run(d)
        figs = report.build_figures(data)
        fig = figs["path_top"]
        run = json.loads((d / "run.json").read_text())
        for spec in run["scenario"]["obstacle"]:
            best = (math.inf, None)
            for uid in data.uav_ids:
                line = _by_gid(figs[f"clearance_{uid}"], spec["id"])
                i = int(np.argmin(line.get_ydata()))
                best = min(best, (float(line.get_ydata()[i]), float(line.get_xdata()[i])))
            t = best[1]
            c = _centre(spec, np.array([t]))[0]
            patch = _by_gid(fig, f"obstacle:{spec['id']}")
            if spec["shape"] == "sphere":
                np.testing.assert_allclose(patch.center, c[:2], atol=1e-12)
                assert patch.radius == spec["radius_m"]
            else:
                h = 0.5 * np.asarray(spec["size_m"])
                cos, sin = math.cos(spec["yaw_rad"]), math.sin(spec["yaw_rad"])
                corners = [
                    c[:2] + [cos * a - sin * b, sin * a + cos * b]
                    for a, b in ((-h[0], -h[1]), (-h[0], h[1]), (h[0], h[1]), (h[0], -h[1]))
                ]
                np.testing.assert_allclose(patch.get_xy()[:4], corners, atol=1e-12)
            assert f"t = {t:.1f} s" in patch.get_label()


# ---------------------------------------------------------------------------------------------
# Bad input: one line naming the file, exit code 2
def _copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for name in ("summary.json", "run.json", "flown.csv"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def _report_error(capsys, *argv) -> str:
    assert main(["report", *map(str, argv)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dcuav report: error: ") and "\n" not in err, err
    return err


def test_report_of_a_folder_without_summary(tmp_path, capsys):
    err = _report_error(capsys, tmp_path)
    assert str(tmp_path / "summary.json") in err and "not found" in err
    assert "not a directory" in _report_error(capsys, tmp_path / "missing")


def test_report_of_broken_files(case2_dir, tmp_path, capsys):
    d = _copy_run(case2_dir, tmp_path / "broken_json")
    (d / "run.json").write_text('{"scenario": {"name": ')
    err = _report_error(capsys, d)
    assert str(d / "run.json") in err and "not valid JSON" in err and "line 1" in err

    d = _copy_run(case2_dir, tmp_path / "no_column")
    text = (d / "flown.csv").read_text().replace("u3_Nm", "u3", 1)
    (d / "flown.csv").write_text(text)
    err = _report_error(capsys, d)
    assert str(d / "flown.csv") in err and "u3_Nm" in err

    d = _copy_run(case2_dir, tmp_path / "bad_number")
    lines = (d / "flown.csv").read_text().splitlines()
    cells = lines[3].split(",")
    cells[1] = "oops"  # t_s of the fourth line
    lines[3] = ",".join(cells)
    (d / "flown.csv").write_text("\n".join(lines) + "\n")
    err = _report_error(capsys, d)
    assert str(d / "flown.csv") in err and "line 4" in err and "t_s" in err

    d = _copy_run(case2_dir, tmp_path / "no_flown")
    (d / "flown.csv").unlink()
    assert str(d / "flown.csv") in _report_error(capsys, d)

    d = _copy_run(case2_dir, tmp_path / "old_run")
    run = json.loads((d / "run.json").read_text())
    del run["plans"]
    (d / "run.json").write_text(json.dumps(run))
    err = _report_error(capsys, d)
    assert str(d / "run.json") in err and "plans" in err


def test_a_fleet_report_names_no_uav_on_its_path_figures(tmp_path):
    """ring10 (10 UAVs, more than CROWD_UAVS): every path is drawn, but one legend entry
    stands for them all, with no time marks or p_d labels; two UAVs (below) are named."""
    d = _run_in_process(Scenario.load("ring10"), tmp_path / "ring10")
    data = report.load_run(d)
    assert len(data.uav_ids) > report.CROWD_UAVS
    at = report.closest_approaches(data, report.clearances(data))
    with report.rc_context(report._STYLE):
        top, full = report.path_top(data, at), report.path_3d(data, at)
    for fig in (top, full):
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        assert [t for t in labels if "flown" in t] == ["10 UAVs flown (one colour each)"]
        assert not any("intermediate goals" in t for t in labels)
        for uid in data.uav_ids:
            assert _by_gid(fig, f"path:{uid}") is not None
    assert not top.axes[0].texts  # no p_d labels either


def test_a_small_run_names_every_uav(two_dir):
    data = report.load_run(two_dir)
    at = report.closest_approaches(data, report.clearances(data))
    with report.rc_context(report._STYLE):
        labels = [t.get_text() for t in report.path_top(data, at).legends[0].get_texts()]
    assert {"a flown", "b flown"} <= set(labels)
