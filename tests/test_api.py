"""The Python API at `dcuav` itself, and the README's example of it, run as written."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import dcuav

ROOT = Path(__file__).resolve().parents[1]


def _readme_example() -> str:
    """The README's Python API example: the ```python block under '## Python API'."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Python API", 1)[1].split("\n## ", 1)[0]
    (block,) = re.findall(r"```python\n(.*?)```", section, re.S)
    return block


def test_the_readme_example_runs_as_written(tmp_path):
    """Run in a fresh interpreter from an empty folder, as a user would paste it."""
    proc = subprocess.run(
        [sys.executable, "-c", _readme_example()],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "runs" / "case2" / "summary.json").is_file()
    assert proc.stdout.strip(), "the example prints what it found"


def test_plan_is_the_planners_plan():
    from dcuav.uav.planner import plan

    a = dcuav.plan([5, 7, 2], [10, 33, 45])
    b = plan([5, 7, 2], [10, 33, 45])
    assert a.converged and a.J1 == b.J1  # the same deterministic solver: equal to the bit
    assert a.states.shape == (11, 12) and a.controls.shape == (10, 4)
    assert dcuav.plan([5, 7, 2], [10, 33, 45], steps=20).states.shape == (21, 12)


def test_load_scenario_names_and_paths(tmp_path):
    sc = dcuav.load_scenario("case2")
    assert sc.name == "case2"
    path = tmp_path / "mine.toml"
    path.write_text((ROOT / "scenarios" / "case1.toml").read_text())
    assert dcuav.load_scenario(path).uav_ids == ("uav1",)
    broken = tmp_path / "broken.toml"
    broken.write_text((ROOT / "scenarios" / "case1.toml").read_text().replace("dt_s", "dt_x"))
    with pytest.raises(ValueError, match=r"broken\.toml"):
        dcuav.load_scenario(broken)


def test_run_in_process_writes_and_reads_back(tmp_path):
    out = dcuav.run("case2", tmp_path / "c2")
    assert out.ok and out.recording is None
    on_disk = json.loads((tmp_path / "c2" / "summary.json").read_text())
    assert out.summary == on_disk
    assert out.run["scenario"]["scenario"]["name"] == "case2"
    again = dcuav.read_result(tmp_path / "c2")
    assert again.summary == out.summary and again.run == out.run


def test_run_multiprocess_gives_the_in_process_summary(tmp_path):
    sc = dcuav.load_scenario("case2")
    one = dcuav.run(sc, tmp_path / "in")
    many = dcuav.run(sc, tmp_path / "mp", multiprocess=True)  # a Scenario object, not a name
    assert many.summary == one.summary
    assert many.run["runtime"] != one.run["runtime"]


def test_read_result_names_what_is_missing_or_broken(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"summary\.json"):
        dcuav.read_result(tmp_path)
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "run.json").write_text("[1, 2")
    with pytest.raises(ValueError, match=r"run\.json: not JSON"):
        dcuav.read_result(tmp_path)
