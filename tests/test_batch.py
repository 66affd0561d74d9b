"""`dcuav batch` and its engine (`dcuav.common.runtime.batch`): the rows against each run's own
summary.json and against `run_scenario` of the same scenario and seed; a broken file as a row;
resume; worker deaths and failing runs as rows; Ctrl-C keeping the finished rows; a real Dask
cluster (a LocalCluster on 127.0.0.1, started and closed here) giving the local rows; and
`dcuav bench avoidance` on the engine giving the figures of the scenes flown one by one.
Real processes and a real scheduler throughout, every wait bounded."""

from __future__ import annotations

import functools
import json
import os
import selectors
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dcuav.common.cli.batch import batch_runs, expand, parse_seeds
from dcuav.common.domain.scenario import Scenario
from dcuav.common.runtime.batch import COLUMNS, BatchError, BatchRun, read_table, run_batch
from dcuav.gcu.sim import run_scenario

DCUAV = [sys.executable, "-m", "dcuav.common.cli"]
ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 300  # one batch command of a few runs on a loaded 2-core machine, at most


def dcuav(*args: str, cwd=ROOT, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([*DCUAV, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _one_error_line(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def _figures(row: dict) -> dict:
    """A row without its wall time (the one column that is not deterministic)."""
    return {k: v for k, v in row.items() if k != "wall_time_s"}


def _row_of_summary(summary: dict) -> dict:
    """The figures a row must carry, computed here from a summary (an independent reading)."""
    u = list(summary["uavs"].values())
    return {
        "ok": summary["ok"],
        "uavs": len(u),
        "reached": sum(x["reached"] for x in u),
        "collisions": sum(x["collisions"] for x in u),
        "min_clearance_m": min(x["min_clearance_m"] for x in u),
        "replans": sum(x["replans"] for x in u),
        "sim_time_s": summary["sim_time_s"],
    }


# ---------------------------------------------------------------------------------------------
# Seeds and arguments
def test_seeds_are_a_half_open_range_or_one_seed():
    assert parse_seeds("0:3") == [0, 1, 2]
    assert parse_seeds("7") == [7]
    assert parse_seeds(None) is None
    for bad, says in (("3:1", "B must be > A"), ("a:b", "A:B"), ("-1:2", "A:B"), ("0:", "A:B")):
        with pytest.raises(ValueError, match=says):
            parse_seeds(bad)
    with pytest.raises(ValueError, match="at most"):
        parse_seeds("0:2000000")


def test_a_seed_sets_every_seed_of_the_file_and_never_the_scene():
    sensed, windy, plain = (Scenario.load(n) for n in ("sensed_swerve", "windy_case2", "case2"))
    for sc in (sensed, windy, plain):
        s5 = sc.with_seed(5)
        assert s5.seed == 5
        assert (s5.uavs, s5.obstacles, s5.bounds_max_m) == (sc.uavs, sc.obstacles, sc.bounds_max_m)
    assert sensed.with_seed(5).sensing.seed == 5
    assert sensed.with_seed(5).sensing.rate_hz == sensed.sensing.rate_hz
    assert windy.with_seed(5).plant.wind.seed == 5
    assert windy.with_seed(5).plant.wind.gust_std_mps == windy.plant.wind.gust_std_mps
    assert sensed.seeded_parts == ("sensing noise",)
    assert windy.seeded_parts == ("wind gusts",)
    assert plain.seeded_parts == ()


def test_a_quoted_glob_is_expanded_and_a_name_that_is_not_there_refused(tmp_path):
    (tmp_path / "b.toml").write_text("")
    (tmp_path / "a.toml").write_text("")
    assert expand([str(tmp_path / "*.toml"), "case1"]) == [
        str(tmp_path / "a.toml"), str(tmp_path / "b.toml"), "case1",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="no file matches"):
        expand([str(tmp_path / "x*.toml")])
    runs, _ = batch_runs(["case1", str(ROOT / "scenarios" / "case1.toml")], None)
    assert [r.key for r in runs] == ["case1/own-seeds"]  # one file named twice: one run
    with pytest.raises(ValueError, match="no shipped scenario"):
        batch_runs(["casee2"], None)
    with pytest.raises(ValueError, match="no such file"):
        batch_runs([str(tmp_path / "gone.toml")], None)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.toml").write_text("")
    with pytest.raises(ValueError, match="two scenarios named 'a'"):
        batch_runs([str(tmp_path / "a.toml"), str(tmp_path / "sub" / "a.toml")], None)


def test_bad_arguments_are_one_line_before_anything_runs(tmp_path):
    out = tmp_path / "out"
    for args, says in (
        (["casee2"], "casee2"),
        (["case1", "--seeds", "3:1"], "--seeds 3:1"),
        (["case1", "--workers", "0"], "--workers"),
        (["case1", "--workers", "2", "--cluster", "tcp://127.0.0.1:1"], "--workers is for local"),
        ([str(tmp_path / "none*.toml")], "no file matches"),
    ):
        line = _one_error_line(dcuav("batch", *args, "--out", str(out)))
        assert says in line, line
    assert not out.exists()  # nothing was started, nothing written


def test_an_unreachable_cluster_is_one_error_naming_it():
    runs = [BatchRun("a", "a", data=Scenario.load("case1").to_dict())]
    with pytest.raises(BatchError, match=r"--cluster tcp://127.0.0.1:9: cannot reach"):
        run_batch(runs, cluster="tcp://127.0.0.1:9", connect_timeout_s=1.0)


# ---------------------------------------------------------------------------------------------
# Batches
@pytest.mark.slow
def test_a_small_batch_matches_each_runs_summary_and_a_direct_run(tmp_path):
    """2 scenarios x 2 seeds on 2 workers: every row is its summary.json's, and that summary is
    exactly what run_scenario gives for the same scenario with that seed."""
    out = tmp_path / "out"
    res = dcuav("batch", "case1", "sensed_swerve", "--seeds", "0:2", "--workers", "2",
                "--out", str(out))  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "note: case1 has nothing random" in res.stderr  # its two seeds fly the same run
    assert "4 runs (4 flown now, 0 already done)" in res.stdout
    assert (out / "results.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    rows = read_table(out / "results.csv")
    assert [(r["scenario"], r["seed"]) for r in rows] == [
        ("case1", 0), ("case1", 1), ("sensed_swerve", 0), ("sensed_swerve", 1),
    ]  # fmt: skip
    summaries = {}
    for row in rows:
        assert row["error"] == "" and row["wall_time_s"] > 0
        folder = out / "runs" / row["key"]
        text = (folder / "summary.json").read_text()
        written = json.loads(text)
        assert {k: row[k] for k in _row_of_summary(written)} == _row_of_summary(written)
        direct = run_scenario(Scenario.load(row["scenario"]).with_seed(row["seed"])).summary
        assert text == json.dumps(direct, indent=1, allow_nan=False) + "\n"  # as dcuav run writes
        record = json.loads((folder / "run.json").read_text())
        assert record["scenario"]["scenario"]["seed"] == row["seed"]
        assert record["batch"]["row"]["key"] == row["key"]
        summaries[row["key"]] = written
    # The seeds of the sensed scenario are two different runs (the noise), case1's the same.
    assert summaries["case1/seed-0"] == summaries["case1/seed-1"]
    sensed = [summaries[f"sensed_swerve/seed-{s}"]["uavs"]["uav1"]["flown"] for s in (0, 1)]
    assert sensed[0] != sensed[1]


@pytest.mark.slow
def test_a_broken_file_is_a_row_naming_it_and_resume_flies_only_what_is_not_done(tmp_path):
    scenarios = tmp_path / "sc"
    scenarios.mkdir()
    good = scenarios / "good.toml"
    good.write_text((ROOT / "scenarios" / "case1.toml").read_text())
    text = (ROOT / "scenarios" / "case2.toml").read_text()
    (scenarios / "broken.toml").write_text(
        text.replace("safety_radius_m = 0.5", "safety_radius_m = -1")
    )
    assert "safety_radius_m = -1" in (scenarios / "broken.toml").read_text()
    out = tmp_path / "out"
    glob = str(scenarios / "*.toml")  # quoted: expanded by dcuav batch
    first = dcuav("batch", glob, "--workers", "2", "--out", str(out))
    assert first.returncode == 1, first.stdout + first.stderr  # a run failed
    rows = {r["key"]: r for r in read_table(out / "results.csv")}
    assert set(rows) == {"broken/own-seeds", "good/own-seeds"}
    broken = rows["broken/own-seeds"]
    assert broken["ok"] is False and broken["uavs"] is None
    assert str(scenarios / "broken.toml") in broken["error"]
    assert "scenario.safety_radius_m: must be > 0" in broken["error"]
    assert rows["good/own-seeds"]["ok"] is True and rows["good/own-seeds"]["error"] == ""
    assert rows["good/own-seeds"]["seed"] is None  # as written: the file's own seeds
    assert "safety_radius_m" in (out / "runs" / "broken" / "own-seeds" / "error.txt").read_text()
    summary = out / "runs" / "good" / "own-seeds" / "summary.json"
    written_ns = summary.stat().st_mtime_ns

    # Again: the good run is read back, not flown; the broken one is tried again.
    second = dcuav("batch", glob, "--workers", "2", "--out", str(out))
    assert second.returncode == 1
    assert "2 runs (1 flown now, 1 already done)" in second.stdout
    assert summary.stat().st_mtime_ns == written_ns
    assert [_figures(r) for r in read_table(out / "results.csv")] == [
        _figures(rows[k]) for k in ("broken/own-seeds", "good/own-seeds")
    ]

    # A changed file is a new run: its summary in DIR is not its own any more.
    good.write_text(good.read_text().replace("duration_s = ", "duration_s = 1"))
    third = dcuav("batch", str(good), "--out", str(out))
    assert third.returncode == 0, third.stdout + third.stderr
    assert "1 runs (1 flown now, 0 already done)" in third.stdout
    assert summary.stat().st_mtime_ns != written_ns


def _exit_now(code: int) -> None:  # a run that kills its worker process
    os._exit(code)


def _fails() -> Scenario:  # a run that raises
    raise RuntimeError("the scene generator broke")


@pytest.mark.slow
def test_a_worker_that_dies_and_a_run_that_raises_are_rows_and_the_others_finish(tmp_path):
    case1 = Scenario.load("case1").to_dict()
    runs = [
        BatchRun("a", "case1", data=case1),
        BatchRun("dies", "killer", make=functools.partial(_exit_now, 3)),
        BatchRun("raises", "broken generator", make=_fails),
        BatchRun("b", "case1", seed=1, data=Scenario.load("case1").with_seed(1).to_dict()),
    ]
    res = run_batch(runs, workers=2, out_dir=tmp_path)
    rows = {r["key"]: r for r in res.rows}
    assert list(rows) == ["a", "dies", "raises", "b"]
    assert rows["dies"]["error"] == "worker died (exit code 3)"
    assert rows["raises"]["error"].startswith("RuntimeError: the scene generator broke (at ")
    assert rows["a"]["ok"] is True and rows["b"]["ok"] is True
    assert (res.flown, res.failed, res.died, res.not_run) == (4, 2, 1, 0)
    assert "RuntimeError" in (tmp_path / "runs" / "raises" / "error.txt").read_text()
    assert [_figures(r) for r in read_table(tmp_path / "results.csv")] == [
        _figures(r) for r in res.rows
    ]


@pytest.mark.slow
def test_workers_that_cannot_start_end_the_batch_with_one_error(tmp_path):
    """Every spawned worker exits at its start (a sitecustomize that ends only them): no run
    is blamed for it, and the batch stops after a few tries, saying why."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import os, sys\nif '--multiprocessing-fork' in sys.argv:\n    os._exit(7)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = tmp_path / "o"
    res = subprocess.run(
        [*DCUAV, "batch", "case1", "--seeds", "0:3", "--workers", "2", "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S,
    )  # fmt: skip
    assert res.returncode == 2, res.stdout + res.stderr
    assert "dcuav batch: error: the local workers do not start (exit code 7;" in res.stderr
    assert "Traceback" not in res.stderr
    assert read_table(out / "results.csv") == []  # no run was blamed


@pytest.mark.slow
def test_ctrl_c_keeps_the_rows_finished_so_far(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [*DCUAV, "batch", "case1", "--seeds", "0:200", "--workers", "2", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stderr, selectors.EVENT_READ)
        deadline = time.monotonic() + TIMEOUT_S
        seen = ""
        while "batch [" not in seen or " 0/200" in seen.splitlines()[-1]:  # until a run is done
            assert time.monotonic() < deadline, f"no run finished in {TIMEOUT_S} s: {seen}"
            if sel.select(timeout=1.0):
                line = proc.stderr.readline()
                assert line, f"dcuav batch ended early: {seen}"
                seen += line
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted" in stderr and "the same command flies the rest" in stderr
    rows = read_table(out / "results.csv")
    done = sorted(p.parent.name for p in (out / "runs" / "case1").glob("*/summary.json"))
    assert 1 <= len(rows) < 200
    assert sorted(r["key"].split("/")[1] for r in rows) == done
    assert all(r["ok"] is True for r in rows)
    # What was done is kept: resuming with a smaller range flies nothing more than it needs.
    again = dcuav("batch", "case1", "--seeds", f"0:{len(rows)}", "--workers", "1",
                  "--out", str(out))  # fmt: skip
    assert again.returncode == 0, again.stdout + again.stderr
    wanted, done_keys = {f"case1/seed-{s}" for s in range(len(rows))}, {r["key"] for r in rows}
    flown, kept = len(wanted - done_keys), len(wanted & done_keys)
    assert f"({flown} flown now, {kept} already done)" in again.stdout


@pytest.mark.slow
def test_a_dask_cluster_gives_the_rows_of_the_local_engine(tmp_path):
    distributed = pytest.importorskip("distributed")
    runs, _ = batch_runs(["case1", "swerve"], [0, 1])
    local = run_batch(runs, workers=2, out_dir=tmp_path / "local")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, protocol="tcp://",
        host="127.0.0.1", dashboard_address=None,
    ) as cluster:  # fmt: skip
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = run_batch(runs, cluster=cluster.scheduler_address, out_dir=tmp_path / "dask")
    assert remote.flown == 4 and remote.failed == 0 and not remote.interrupted
    assert [_figures(r) for r in remote.rows] == [_figures(r) for r in local.rows]
    for run in runs:
        mine, theirs = (tmp_path / d / "runs" / run.key / "summary.json" for d in ("local", "dask"))
        assert mine.read_text() == theirs.read_text()


# ---------------------------------------------------------------------------------------------
# dcuav bench avoidance on the engine
@pytest.mark.slow
def test_avoidance_on_the_engine_gives_the_figures_of_the_scenes_flown_one_by_one(tmp_path):
    from dcuav.common.bench.avoidance import SAFETY_M, random_scene, run_avoidance

    count, seed = 3, 3
    fig = run_avoidance(count, seed, workers=2, runs_dir=tmp_path)
    assert fig["modes"] == ["gcu_on", "gcu_off"]
    for mode, enabled in (("gcu_on", True), ("gcu_off", False)):
        flights = [run_scenario(random_scene(seed, i), gcu_enabled=enabled) for i in range(count)]
        u = [f.summary["uavs"]["uav1"] for f in flights]
        clear = [x["min_clearance_m"] for x in u]
        m = fig[mode]
        assert m["reached_rate"] == sum(x["reached"] for x in u) / count
        assert m["collision_rate"] == sum(c < SAFETY_M for c in clear) / count
        assert m["min_clearance_m"]["min"] == min(clear)
        assert m["min_clearance_m"]["median"] == float(np.median(clear))
        assert m["replans_per_flight"] == statistics.fmean(x["replans"] for x in u)
        interventions = [f.interventions["uav1"] for f in flights]
        assert m["interventions_per_flight"] == statistics.fmean(interventions)
        assert m["plans"] == sum(len(f.solve_times_s["uav1"]) for f in flights)
        assert m["sim_time_s_median"] == float(
            np.median([f.summary["sim_time_s"] for f in flights])
        )
        assert m["errors"] == []
    assert fig["gcu_off"]["collision_rate"] > 0  # the scenes do need the GCU
    rows = read_table(tmp_path / "results.csv")
    assert [r["key"] for r in rows][:2] == ["gcu_on/seed-3/scene-0", "gcu_on/seed-3/scene-1"]
    assert len(rows) == 2 * count
    # Again with the same runs: read back from the files, the same figures.
    again = run_avoidance(count, seed, workers=2, runs_dir=tmp_path)
    for mode in fig["modes"]:
        assert {k: v for k, v in again[mode].items() if k != "wall_time_s"} == {
            k: v for k, v in fig[mode].items() if k != "wall_time_s"
        }
