"""`dcuav bench recording`: what recording costs a run, and how the file grows.

Two measurements, each against a baseline timed in the same process:

- overhead: the wall time of a run with and without recording, for Case 2 and a 10-UAV
  scene (``swarm10``, generated). The target (<= 10 % slower, issue 5) is judged on what
  ``multiprocess`` times: the command ``dcuav run`` with and without the logger process
  (``--no-record``), start to exit, what a user waits for. Shown beside it, not judged: the
  flight alone of those runs (the GCU's ticks, without the processes' start-up), and the
  other sources: ``in-process`` times `dcuav.gcu.sim.run_scenario` with and without a recording of
  it, ``synthetic`` a synthetic flight with a fixed CPU load per step. Each overhead comes
  with a bootstrap confidence interval (`overhead_ci`); the target counts as met only when
  the whole interval is under it.
- growth: the `.rrd` size of synthetic flights of increasing length; the bytes per step must
  stay flat (linear growth), not grow with the length (quadratic growth, the cost of
  re-logging a whole path each step).

The synthetic flight also serves the tests (`tests/test_recording.py`): it returns the ground
truth it fed to the recorder.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dcuav.common.domain.model import rotor_speeds

MAX_OVERHEAD_PCT = 10.0  # issue 5: recording slows a run by no more than 10 %
MAX_PER_STEP_RATIO = 1.5  # bytes per step, longest run over shortest: flat means linear
CI_LEVEL = 0.90  # of the overhead's bootstrap confidence interval
CI_RESAMPLES = 2000  # bootstrap resamples
CI_SEED = 0  # the resampling's seed: with the same numpy, a report recomputes to its interval


@dataclass
class SyntheticObstacle:
    """A sphere or yawed box moving at constant velocity (the scenario's simplest motion)."""

    id: str
    shape: str
    position_m: np.ndarray
    velocity_mps: np.ndarray
    radius_m: float | None = None
    size_m: np.ndarray | None = None
    yaw_rad: float = 0.0

    def center_at(self, t_s: float) -> np.ndarray:
        return self.position_m + self.velocity_mps * t_s

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity_mps != 0))


@dataclass
class SyntheticFlight:
    """What a synthetic flight fed to a recorder: the ground truth tests compare with."""

    dt_s: float
    bounds_min_m: np.ndarray
    bounds_max_m: np.ndarray
    starts: dict[str, np.ndarray]
    goals: dict[str, np.ndarray]
    obstacles: list[SyntheticObstacle]
    flown: dict[str, list[list[float]]] = field(default_factory=dict)  # [t_s, x, y, z] rows
    approved: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    intermediate_goals: dict[str, list[list[float]]] = field(default_factory=dict)
    iterations: dict[str, list[int]] = field(default_factory=dict)
    events: int = 0


def _hover_controls(n: int, rng: np.random.Generator) -> np.ndarray:
    u = np.zeros((n, 4))
    u[:, 0] = 4.9 + 0.5 * rng.random(n)
    u[:, 1:] = 1e-3 * (rng.random((n, 3)) - 0.5)
    return u


def synthetic_flight(
    recorder,
    *,
    steps: int = 30,
    n_uavs: int = 2,
    n_obstacles: int = 3,
    dt_s: float = 1.0,
    replan_every: int = 10,
    work=None,
    seed: int = 0,
) -> SyntheticFlight:
    """Fly `n_uavs` on straight lines for `steps` steps and record it (recorder may be None).

    Each UAV's first plan is rejected with an intermediate goal, then every `replan_every`
    steps it gets a new approved plan with a convergence history. `work()`, when given, runs
    once per UAV per step (the stand-in for the planner and the GCU checks in the benchmark).
    """
    rng = np.random.default_rng(seed)
    lo, hi = np.zeros(3), np.array([30.0, 50.0, 60.0])
    starts = {f"uav{i + 1}": np.array([2.0 + 2 * i, 2.0, 2.0]) for i in range(n_uavs)}
    goals = {u: s + np.array([8.0, 40.0, 40.0]) for u, s in starts.items()}
    obstacles = []
    for j in range(n_obstacles):
        shape = "sphere" if j % 2 == 0 else "box"
        obstacles.append(
            SyntheticObstacle(
                id=f"{shape}{j + 1}",
                shape=shape,
                position_m=np.array([5.0 + 3 * j, 15.0 + 2 * j, 18.0]),
                velocity_mps=np.array([0.0, 0.5, 0.1]) if j != 2 else np.zeros(3),
                radius_m=1.5 if shape == "sphere" else None,
                size_m=np.array([2.0, 1.0, 3.0]) if shape == "box" else None,
                yaw_rad=0.4 * j if shape == "box" else 0.0,
            )
        )
    flight = SyntheticFlight(dt_s, lo, hi, starts, goals, obstacles)
    if recorder is not None:
        recorder.log_world(lo, hi)
        for u in starts:
            recorder.add_uav(u, starts[u], goals[u], safety_radius_m=0.5)
        for ob in obstacles:
            if not ob.moving:
                recorder.log_obstacle(
                    None,
                    ob.id,
                    ob.shape,
                    ob.position_m,
                    radius_m=ob.radius_m,
                    size_m=ob.size_m,
                    yaw_rad=ob.yaw_rad,
                )
    for u in starts:
        flight.flown[u] = []
        flight.approved[u] = flight.rejected[u] = 0
        flight.intermediate_goals[u] = []
        flight.iterations[u] = []
    controls = {u: _hover_controls(steps, rng) for u in starts}
    for k in range(steps + 1):
        t = k * dt_s
        if recorder is not None:
            for ob in obstacles:
                if ob.moving:
                    recorder.log_obstacle(
                        t,
                        ob.id,
                        ob.shape,
                        ob.center_at(t),
                        radius_m=ob.radius_m,
                        size_m=ob.size_m,
                        yaw_rad=ob.yaw_rad,
                    )
        for u in starts:
            frac = k / max(steps, 1)
            pos = starts[u] + frac * (goals[u] - starts[u])
            state = np.zeros(12)
            state[0:3] = pos
            state[6:9] = 0.02 * np.sin(k + np.arange(3))
            flight.flown[u].append([t, *pos.tolist()])
            if work is not None:
                work()
            if recorder is None:
                continue
            if k == 0:
                rejected = np.linspace(pos, goals[u], 11)
                recorder.log_plan(u, t, rejected, approved=False, label="T0")
                flight.rejected[u] += 1
                ig = pos + np.array([1.0, 6.0, 18.0])
                recorder.log_intermediate_goal(u, t, ig)
                flight.intermediate_goals[u].append(ig.tolist())
                recorder.log_event(t, f"{u}: conflict, intermediate goal", level="WARN")
                flight.events += 1
            if k % replan_every == 0 and k < steps:
                plan = np.linspace(pos, goals[u], 11)
                recorder.log_plan(u, t, plan, approved=True, label=f"plan {k // replan_every}")
                flight.approved[u] += 1
                n_it = 5 + k % 7
                residuals = 10.0 ** -np.linspace(0, 9, n_it + 1)
                lambdas = 0.5 ** np.arange(1, n_it + 1)
                recorder.log_convergence(u, t, residuals, lambdas)
                flight.iterations[u].append(n_it)
                recorder.log_event(t, f"{u}: plan approved")
                flight.events += 1
            recorder.log_uav_state(u, t, state)
            if k < steps:
                u_k = controls[u][k]
                w_k = rotor_speeds(u_k, _params(), strict=False)
                recorder.log_controls(u, t, u_k, w_k)
    return flight


def _params():
    from dcuav.common.domain.model import get_params

    return get_params("paper")


# ---------------------------------------------------------------------------------------------
def swarm_scenario(n_uavs: int = 10) -> dict:
    """A scene of `n_uavs` UAVs on parallel lanes crossed by two moving balls (the benchmark's
    many-UAV case), as scenario data (`Scenario.from_dict` layout)."""
    uavs = [
        {"id": f"uav{i + 1:02d}", "start_m": [3.0 + 2.6 * i, 3.0, 2.0],
         "goal_m": [3.0 + 2.6 * i, 45.0, 20.0 + i]}
        for i in range(n_uavs)
    ]  # fmt: skip
    return {
        "scenario": {"name": f"swarm{n_uavs}", "description": "parallel lanes, crossing balls",
                     "steps": 10, "dt_s": 1.0, "params": "paper", "duration_s": 120,
                     "safety_radius_m": 0.5},
        "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [6.0 + 2.6 * n_uavs, 50, 40]},
        "uav": uavs,
        "obstacle": [
            {"id": "ball1", "shape": "sphere", "radius_m": 1.5, "position_m": [0, 18, 10],
             "velocity_mps": [1.0, 0, 0]},
            {"id": "ball2", "shape": "sphere", "radius_m": 1.5, "position_m": [30, 30, 20],
             "velocity_mps": [-1.0, 0, 0]},
        ],
    }  # fmt: skip


def _synthetic_recording(path: Path | None, steps: int, n_uavs: int, n_obstacles: int, work):
    """One synthetic flight, recorded to `path` (or not recorded when None); wall time."""
    import rerun as rr

    from dcuav.common.recording.recorder import FLUSH_EVERY_S, Recorder, default_blueprint

    t0 = time.perf_counter()
    if path is None:
        synthetic_flight(None, steps=steps, n_uavs=n_uavs, n_obstacles=n_obstacles, work=work)
        return time.perf_counter() - t0
    rec = rr.RecordingStream("dcuav", recording_id=f"bench-{steps}")
    uav_ids = [f"uav{i + 1}" for i in range(n_uavs)]
    rec.save(path, default_blueprint=default_blueprint(uav_ids))
    with Recorder(rec, flush_every_s=FLUSH_EVERY_S) as recorder:  # as Recorder.for_scenario does
        synthetic_flight(recorder, steps=steps, n_uavs=n_uavs, n_obstacles=n_obstacles, work=work)
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - t0


def file_growth(lengths=(50, 100, 200, 400), *, n_uavs: int = 2, n_obstacles: int = 3) -> dict:
    """Recording size per run length; `bytes_per_step` stays flat when growth is linear."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "zero.rrd"
        _synthetic_recording(base, 0, n_uavs, n_obstacles, None)
        size0 = base.stat().st_size
        for n in lengths:
            path = Path(tmp) / f"run{n}.rrd"
            _synthetic_recording(path, n, n_uavs, n_obstacles, None)
            size = path.stat().st_size
            rows.append({"steps": n, "bytes": size, "bytes_per_step": (size - size0) / n})
    per_step = [r["bytes_per_step"] for r in rows]
    return {
        "n_uavs": n_uavs,
        "n_obstacles": n_obstacles,
        "empty_bytes": size0,
        "rows": rows,
        # 1.0 for exactly linear growth; a quadratic file would give lengths[-1]/lengths[0].
        "per_step_ratio_last_first": per_step[-1] / per_step[0],
    }


def _numpy_work(ms: float):
    """A fixed CPU load of about `ms` milliseconds (numpy), standing in for a planner step."""
    a = np.random.default_rng(1).random((60, 60))

    def work():
        t_end = time.perf_counter() + ms / 1000
        while time.perf_counter() < t_end:
            np.linalg.solve(a + 60 * np.eye(60), a[:, 0])

    return work


def overhead_synthetic(
    *, steps: int, n_uavs: int, n_obstacles: int, work_ms: float, repeats: int
) -> dict:
    """Median wall time of a synthetic run with and without recording (interleaved)."""
    work = _numpy_work(work_ms)
    with_rec, without = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            without.append(_synthetic_recording(None, steps, n_uavs, n_obstacles, work))
            path = Path(tmp) / f"r{i}.rrd"
            with_rec.append(_synthetic_recording(path, steps, n_uavs, n_obstacles, work))
    return _overhead_row(f"synthetic {n_uavs} UAVs x {steps} steps", without, with_rec)


def overhead_ci(
    without: list[float],
    with_rec: list[float],
    *,
    level: float = CI_LEVEL,
    resamples: int = CI_RESAMPLES,
    seed: int = CI_SEED,
) -> tuple[float, float] | None:
    """A percentile-bootstrap confidence interval (in %) of the overhead, the ratio of the
    medians with and without recording; None with fewer than 5 pairs (ValueError if the two
    lists differ in length: they are pairs).

    Run i with and run i without were timed one after the other, so the pairs are resampled
    whole: what the machine was doing at that moment weighs on both sides alike. On this
    shared machine an invocation's median moves by several points from one invocation to
    the next; the interval says how far that one invocation pins the overhead down, not
    how far the next invocation may drift.
    """
    if len(without) != len(with_rec):
        raise ValueError(f"{len(without)} runs without and {len(with_rec)} with: not pairs")
    if len(without) < 5:
        return None
    a, b = np.asarray(without, dtype=float), np.asarray(with_rec, dtype=float)
    idx = np.random.default_rng(seed).integers(0, len(a), size=(resamples, len(a)))
    ratios = np.median(b[idx], axis=1) / np.median(a[idx], axis=1)
    lo, hi = np.quantile(ratios, [(1 - level) / 2, (1 + level) / 2])
    return 100.0 * (float(lo) - 1.0), 100.0 * (float(hi) - 1.0)


def _overhead_row(
    name: str, without: list[float], with_rec: list[float], *, judged: bool = False
) -> dict:
    """Medians with and without recording, and the overhead's confidence interval; `judged`:
    a row the target is judged on."""
    a, b = statistics.median(without), statistics.median(with_rec)
    ci = overhead_ci(without, with_rec)
    return {
        "case": name,
        "judged": judged,
        "without_s": a,
        "with_s": b,
        "overhead_pct": 100.0 * (b - a) / a if a > 0 else math.nan,
        "ci_pct": list(ci) if ci is not None else None,
        "ci_level": CI_LEVEL,
        "ci_resamples": CI_RESAMPLES,
        "ci_seed": CI_SEED,
        "samples_without_s": without,
        "samples_with_s": with_rec,
    }


def _load(name: str, tmp: Path):
    """A scenario by name: shipped, or ``swarmN`` (generated); with a TOML path for `dcuav`."""
    from dcuav.common.domain.scenario import Scenario, to_toml

    if name.startswith("swarm") and name[5:].isdigit():
        data = swarm_scenario(int(name[5:]))
        path = tmp / f"{name}.toml"
        path.write_text(to_toml(data))
        return Scenario.from_dict(data, source=str(path)), str(path)
    return Scenario.load(name), name


def overhead_in_process(name: str, repeats: int) -> dict:
    """Median wall time of `dcuav.gcu.sim.run_scenario` alone and with a recording of it (the
    recording stream, its layout and the final flush included; imports warmed up first)."""
    from dcuav.common.runtime.logger import run_recording
    from dcuav.gcu.sim import run_scenario

    with tempfile.TemporaryDirectory() as tmp:
        sc, _ = _load(name, Path(tmp))

        def recorded(path: Path) -> None:
            with run_recording(sc, path) as recorder:
                result = run_scenario(sc, observer=recorder.record)
                recorder.log_summary(result.summary)

        run_scenario(sc)  # warm-up: planner caches, imports
        recorded(Path(tmp) / "warm.rrd")
        with_rec, without = [], []
        for i in range(repeats):
            t0 = time.perf_counter()
            run_scenario(sc)
            without.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            recorded(Path(tmp) / f"r{i}.rrd")
            with_rec.append(time.perf_counter() - t0)
    return _overhead_row(f"{name} in-process", without, with_rec)


def overhead_multiprocess(name: str, repeats: int, rate_hz: float | None = None) -> list[dict]:
    """Median wall time of the command ``dcuav run`` (GCU, UAV processes; plus the logger
    process or not, ``--no-record``), in lockstep or at `rate_hz` steps per second: what a
    user waits for, from the command's start to its exit; and the median of its flight alone
    (the GCU's ticks, ``run.json`` ``flight_time_s``), which leaves out the processes'
    start-up."""
    import subprocess

    from dcuav.common.bench.runtime import alternated

    with tempfile.TemporaryDirectory() as tmp:
        _, arg = _load(name, Path(tmp))
        with_rec, without = [], []
        flight = {False: [], True: []}
        for i in range(repeats):
            for record, samples in alternated(i, ((False, without), (True, with_rec))):
                out = Path(tmp) / f"{i}-{int(record)}"
                cmd = [
                    sys.executable, "-m", "dcuav.common.cli", "run", arg,
                    "--out", str(out), "--quiet",
                    *([] if record else ["--no-record"]),
                    *(["--rate", str(rate_hz)] if rate_hz else []),
                ]  # fmt: skip
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
                samples.append(time.perf_counter() - t0)
                if proc.returncode not in (0, 1):
                    raise RuntimeError(f"{name}: `dcuav run` failed: {proc.stderr.strip()}")
                if record and not (out / "recording.rrd").exists():
                    raise RuntimeError(f"{name}: the logger wrote no recording")
                if proc.returncode == 1:
                    print(f"  note: {name} run {i} not ok", file=sys.stderr)
                run = json.loads((out / "run.json").read_text())
                flight[record].append(float(run["flight_time_s"]))
    pace = f" {rate_hz:g} Hz" if rate_hz else ""
    return [
        _overhead_row(f"{name} multiprocess{pace}", without, with_rec, judged=True),
        _overhead_row(f"{name} multiprocess{pace}: its flight", flight[False], flight[True]),
    ]


def run_bench(args) -> int:
    report: dict = {"growth": file_growth(tuple(args.lengths))}
    rows = []
    for source in args.source:
        for name in args.scenarios:
            if source == "in-process":
                rows.append(overhead_in_process(name, args.repeats))
            elif source == "multiprocess":
                rows += overhead_multiprocess(name, args.repeats, args.rate)
        if source == "synthetic":
            for n_uavs in (1, 10):
                rows.append(
                    overhead_synthetic(
                        steps=args.steps,
                        n_uavs=n_uavs,
                        n_obstacles=args.obstacles,
                        work_ms=args.work_ms,
                        repeats=args.repeats,
                    )
                )
    report["overhead"] = rows
    g = report["growth"]
    print(
        f"file size vs run length (synthetic flight, {g['n_uavs']} UAVs, "
        f"{g['n_obstacles']} obstacles; empty file {g['empty_bytes']} B):"
    )
    for r in g["rows"]:
        print(f"  {r['steps']:5d} steps  {r['bytes']:9d} B  {r['bytes_per_step']:8.0f} B/step")
    print(f"  bytes/step ratio last/first = {g['per_step_ratio_last_first']:.2f} (1 = linear)")
    print(
        f"recording overhead (median of {args.repeats} runs each, interleaved; "
        f"{100 * CI_LEVEL:.0f} % bootstrap interval; *: judged):"
    )
    for r in rows:
        ci = r["ci_pct"]
        print(
            f"{'*' if r['judged'] else ' '} {r['case']:38s} without {r['without_s']:7.3f} s"
            f"  with {r['with_s']:7.3f} s  overhead {r['overhead_pct']:+6.1f} %"
            + (f"  [{ci[0]:+6.1f}, {ci[1]:+6.1f}]" if ci else "  [n/a: under 5 runs]")
        )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    ok, text = verdict(rows, g)
    print(text)
    return 0 if ok else 1


def verdict(rows: list[dict], growth: dict) -> tuple[bool, str]:
    """Whether issue 5's target is met by this invocation: every judged row (the `dcuav run`
    command with vs without the logger) at most 10 % slower, the upper end of its confidence
    interval included, and the file's bytes per step flat. A median under 10 % whose
    interval reaches past it is reported as not shown. The interval measures this
    invocation's precision only; the drift between invocations on a shared machine comes
    on top (the README compares several)."""
    judged = [r for r in rows if r["judged"]]
    linear = growth["per_step_ratio_last_first"] < MAX_PER_STEP_RATIO

    # NaN (a zero baseline) is never <= anything; a row without an interval (fewer than 5
    # runs) or with an undefined one reaches infinity: neither can show the target met.
    medians_ok = bool(judged) and all(r["overhead_pct"] <= MAX_OVERHEAD_PCT for r in judged)
    no_interval = any(not r["ci_pct"] for r in judged)
    reach = max(
        (
            r["ci_pct"][1] if r["ci_pct"] and math.isfinite(r["ci_pct"][1]) else math.inf
            for r in judged
        ),
        default=math.inf,
    )
    ok = medians_ok and reach <= MAX_OVERHEAD_PCT and linear
    if not judged:
        what = "NOT met (no judged row: add --source multiprocess)"
    elif ok:
        what = f"met (every {100 * CI_LEVEL:.0f} % interval under it)"
    elif not linear:
        what = "NOT met (the file's bytes per step grow with the run's length)"
    elif medians_ok and no_interval:
        what = "NOT shown: the medians are under it, too few runs for an interval"
    elif medians_ok and math.isfinite(reach):
        what = f"NOT shown: the medians are under it, but an interval reaches {reach:+.1f} %"
    elif medians_ok:
        what = "NOT shown: the medians are under it, but an interval is not finite"
    else:
        what = "NOT met"
    return ok, (
        f"target (`dcuav run` with the logger <= {MAX_OVERHEAD_PCT:g} % slower, linear growth): "
        + what
    )


def register_bench(sub) -> None:
    p = sub.add_parser(
        "recording",
        help="cost of recording a run: overhead and file growth",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "--source",
        nargs="+",
        choices=("multiprocess", "in-process", "synthetic"),
        default=["multiprocess", "in-process"],
        help="what to time: `dcuav run` with/without the logger process, the in-process run "
        "with/without its recording, or a synthetic flight with a fixed CPU load",
    )
    p.add_argument(
        "--scenarios",
        nargs="+",
        default=["case2", "swarm10"],
        help="shipped scenarios, or swarmN (N UAVs on parallel lanes, generated)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=21,
        help="runs of each kind (default 21; an interval needs 5)",
    )
    p.add_argument(
        "--rate", type=float, metavar="HZ", help="multiprocess: real-time mode (default lockstep)"
    )
    p.add_argument(
        "--lengths",
        type=int,
        nargs="+",
        default=[50, 100, 200, 400],
        help="growth: steps of the synthetic flights (default 50 100 200 400)",
    )
    p.add_argument("--steps", type=int, default=60, help="synthetic: steps of the run")
    p.add_argument("--obstacles", type=int, default=6, help="synthetic: obstacles")
    p.add_argument(
        "--work-ms",
        type=float,
        default=20.0,
        help="synthetic: per-UAV per-step CPU load standing in for planning",
    )
    p.add_argument("--json", help="write the report to this file")
    p.set_defaults(func=run_bench)
