"""dcuav: safe trajectory planning for quadrotor UAVs with the decomposition-coordination method.

The Python API, four functions over the packages below it::

    import dcuav

    res = dcuav.plan([5, 7, 2], [10, 33, 45])        # one DC plan: a PlanResult
    scenario = dcuav.load_scenario("case2")          # a shipped name or a .toml path
    out = dcuav.run(scenario, "runs/case2")          # fly it; writes summary.json, run.json, ...
    out = dcuav.read_result("runs/case2")            # read a finished run back

The packages, bottom to top (each imports only those before it): `dcuav.common.domain` (the
quadrotor model, scenarios, messages), `dcuav.common.net` (the wire codec and the Zenoh bus),
`dcuav.uav` (the DC planner and the UAV), `dcuav.gcu` (the world, the supervisor, the lockstep
loop), `dcuav.common.recording` (Rerun recording, report figures), `dcuav.common.runtime` (the
processes of a run), `dcuav.common.cli` and `dcuav.common.bench` (the ``dcuav`` command).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the package's import stays light: every dcuav process imports it first
    import numpy as np

    from dcuav.common.domain.scenario import Scenario
    from dcuav.uav.planner import PlanResult

__all__ = ["RunOutput", "load_scenario", "plan", "read_result", "run"]


def plan(start, goal, **options) -> PlanResult:
    """Plan from `start` to `goal` (3-vectors: positions at rest, or 12-vectors: full states)
    with the DC planner; `options` are `dcuav.uav.planner.plan`'s (``steps=10, dt=1.0,
    params="paper", coordinator=None, terminal="hard"``). Returns a `PlanResult`: states
    (N+1, 12), controls (N, 4), rotor speeds, J1, J2, E, converged, why it stopped,
    iterations, residuals, histories and solve time."""
    from dcuav.uav.planner import plan as dc_plan

    return dc_plan(start, goal, **options)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``"case2"``) or a scenario TOML file by path, validated:
    a broken file raises `dcuav.common.domain.scenario.ScenarioError` (a ValueError) naming
    the file, the key and the problem."""
    from dcuav.common.domain.scenario import Scenario

    return Scenario.load(name_or_path)


@dataclass(frozen=True)
class RunOutput:
    """A finished run read back from its folder.

    summary: summary.json (the outcome: ``ok``, per UAV ``reached``, ``min_clearance_m``,
    ``flown``...); run: run.json (the resolved scenario, the GCU's events, timings); flown:
    per UAV id, flown.csv's columns as arrays (``t_s``, ``x_m``..., the full state and the
    controls; empty if the run wrote none); recording: recording.rrd, or None."""

    dir: Path
    summary: dict[str, Any]
    run: dict[str, Any]
    flown: dict[str, dict[str, np.ndarray]]
    recording: Path | None

    @property
    def ok(self) -> bool:
        """Every UAV reached its goal with clearance >= the safety radius all along."""
        return bool(self.summary["ok"])


def read_result(out_dir: str | Path) -> RunOutput:
    """Read the outputs of a finished run from `out_dir` (what ``dcuav run --out`` wrote).
    Raises FileNotFoundError naming a missing summary.json or run.json, ValueError naming a
    file that is not what a run writes."""
    import numpy as np

    out = Path(out_dir)
    docs = {}
    for name in ("summary.json", "run.json"):
        path = out / name
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file (is {out} the --out of a run?)")
        try:
            docs[name] = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not JSON: {exc}") from None
        if not isinstance(docs[name], dict):
            raise ValueError(f"{path}: expected a JSON object")
    flown: dict[str, dict[str, np.ndarray]] = {}
    csv_path = out / "flown.csv"
    if csv_path.is_file():
        with csv_path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        try:
            for uid in dict.fromkeys(r["uav_id"] for r in rows):
                mine = [r for r in rows if r["uav_id"] == uid]
                flown[uid] = {
                    col: np.array([float(r[col]) for r in mine])
                    for col in mine[0]
                    if col != "uav_id"
                }
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"{csv_path}: not a flown.csv of dcuav: {exc}") from None
    rec = out / "recording.rrd"
    return RunOutput(
        dir=out,
        summary=docs["summary.json"],
        run=docs["run.json"],
        flown=flown,
        recording=rec if rec.is_file() else None,
    )


def run(
    scenario: Scenario | str | Path,
    out_dir: str | Path,
    *,
    multiprocess: bool = False,
    record: bool = False,
    progress: Callable[[str], None] | None = None,
) -> RunOutput:
    """Fly `scenario` (a `Scenario`, a shipped name or a TOML path) until every goal is
    reached or its duration ends, write its outputs into `out_dir` and return them read back.

    multiprocess: False runs the deterministic single-process lockstep loop (what
    ``dcuav run --in-process`` runs); True starts the GCU, one process per UAV (and the
    logger) over Zenoh on loopback, as ``dcuav run`` does. record: also write
    ``recording.rrd`` (open it with ``rerun``). progress: called with progress lines
    (in-process: the GCU's decisions as they happen). The two runtimes give the same
    summary for the same scenario.
    """
    from dcuav.common.domain.scenario import Scenario, to_toml

    out = Path(out_dir)
    if multiprocess:
        from dcuav.common.runtime.launch import run_multiprocess

        if isinstance(scenario, Scenario):  # the processes load it from a file of its own
            out.mkdir(parents=True, exist_ok=True)
            path = out / "scenario.toml"
            path.write_text(to_toml(scenario.to_dict()))
            scenario = str(path.resolve())
        run_multiprocess(str(scenario), out, record=record, progress=progress is not None)
        return read_result(out)
    from dcuav.gcu.sim import run_scenario, write_outputs

    sc = scenario if isinstance(scenario, Scenario) else Scenario.load(scenario)
    if record:
        from dcuav.common.runtime.logger import run_recording

        with run_recording(sc, out / "recording.rrd") as recorder:
            result = run_scenario(sc, progress=progress, observer=recorder.record)
            recorder.log_summary(result.summary)
    else:
        result = run_scenario(sc, progress=progress)
    write_outputs(result, out)
    return read_result(out)
