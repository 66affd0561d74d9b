"""`dcuav bench avoidance`: random scenes of moving obstacles, flown with the GCU on and off.

Each scene (seeded, reproducible: scene i of seed S is `random_scene(S, i)`) is one UAV from a
random start to a random goal 15..35 m away in a 40 x 40 x 25 m room, with spheres and yawed
boxes (0.5..4 m) moving at constant velocity at 0.2..0.8 x the UAV's mean speed on the straight
flight (so the UAV can outrun them) in random directions: 2..5 placed to cross the UAV's
straight plan at a random time (so without the GCU nearly every flight collides), and 2..6 more
as background traffic anywhere in the room (they get in the way of detours). Starts and goals
keep 2 x the safety radius from every obstacle at all times (otherwise no goal could be
reached safely).

Reported: goal-reached rate, collision rate (flights with clearance below the safety radius
anywhere), the distribution of each flight's minimum clearance, interventions (conflicts the
GCU found) and replans per flight, simulated flight time, and the planner's wall time per plan
and per flight. Targets (issue 3): no flight below the safety radius; >= 99 % goals reached.

The flights are one batch of `dcuav.common.runtime.batch` (the engine of `dcuav batch`,
docs/batch.md): on one process per core by default, ``--workers N``, or the Dask cluster at
``--cluster ADDRESS``; ``--runs DIR`` keeps each flight's summary and the results table there,
and the same command flies only what is not there yet (10,000 scenes:
``dcuav bench avoidance --count 10000 --runs DIR``). Each mode's ``wall_time_s`` is its
flights' run times summed; the batch's own wall time is ``elapsed_s``.

``--sensing`` (issue 15): the same room with maneuvering obstacles instead (`random_scene` with
maneuvering=True): every obstacle changes its acceleration every 2..4 s, to a random one of
0.3..1 x `--accel` (default `MANEUVER_ACCEL_MPS2` = 0.25 m/s^2, a quarter of what the UAV's
plans use: it can outrun them; the GCU assumes `ASSUMED` = 1.2 x it), braking to rest when its
speed would pass 0.8 x the UAV's mean speed; placed as above so that the crossing ones are on
the straight plan at their crossing time. Each scene is flown three
ways: by the oracle GCU (the scene without [sensing]: it knows the true motion), by the sensed
GCU with envelopes (`SENSING`: 10 Hz, 5 cm noise, 0.1 s latency), and by a naive sensed GCU
(the same estimates, predicted at constant velocity without envelope). Clearance and
collisions are measured against the true motion in all three. Targets: sensed, no flight below
the safety radius and >= 99 % goals reached.

``--plant rigid_body`` (issue 16): the default (non-maneuvering) scenes with `[plant]` and
`[wind]` tables added (`random_scene(..., plant=...)`): the UAV flies the rigid-body plant
(dcuav.uav.plant) at 100 Hz under its tracking controller, by default in issue 16's wind
(`ISSUE16_PLANT`: mean [1, -0.5, 0] m/s, gusts 0.6 m/s over 2 s, +10 % mass and inertia, drag
0.1 N/(m/s), the GCU's tube 0.5 m), the gusts seeded per scene (`wind_seed`); `--wind-mean`,
`--gust-std`, `--gust-time`, `--mass-error`, `--drag`, `--tube` change it. Flown once, GCU on.
Clearance and collisions are measured along the flown 10 Hz path (the summary's); reported
as above plus the tracking error (each flight's max and median over its 10 Hz samples: their
median and p95 over the flights). Targets: no flight below the safety radius, >= 99 % goals
reached (at rest within 0.3 m).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import statistics
import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from dcuav.common.domain.scenario import Scenario
from dcuav.common.runtime.batch import BatchError, BatchRun, Outcome, run_batch
from dcuav.gcu.response import ResponseModel
from dcuav.gcu.world import Motion, Obstacle, World

ROOM_M = (40.0, 40.0, 25.0)
SAFETY_M = 0.5
STEPS, DT_S = 10, 1.0
DURATION_S = 120.0
# --sensing: the maneuvering obstacles' |a| at most (a quarter of what the UAV's plans use,
# ~1 m/s^2: it can outrun them), and the bound the GCU assumes (ASSUMED x that)
MANEUVER_ACCEL_MPS2 = 0.25
MAX_COUNT = 1_000_000  # --count at most
ASSUMED = 1.2
SENSING = {  # the sensors of --sensing's scenes (max_accel_mps2: ASSUMED x the maneuvers')
    "rate_hz": 10.0,
    "position_noise_m": 0.05,
    "latency_s": 0.1,
    "range_m": 50.0,
    "horizon_s": 3.0,
}
ISSUE16_PLANT = {  # --plant rigid_body's default tables (issue 16's wind and model error)
    "plant": {
        "model": "rigid_body",
        "rate_hz": 100.0,
        "mass_error": 0.1,
        "inertia_error": 0.1,
        "drag_n_per_mps": 0.1,
        "tube_m": 0.5,
    },
    "wind": {"mean_mps": [1.0, -0.5, 0.0], "gust_std_mps": 0.6, "gust_time_s": 2.0},
}


def wind_seed(seed: int, index: int) -> int:
    """The gusts' seed of scene `index` of `seed` (independent of the scene's own draws)."""
    return int(np.random.default_rng([seed, index, 16]).integers(2**31))


def random_scene(
    seed: int,
    index: int,
    *,
    maneuvering: bool = False,
    sensing: bool | None = None,
    accel_mps2: float = MANEUVER_ACCEL_MPS2,
    plant: dict | None = None,
) -> Scenario:
    """Scene `index` of the benchmark with `seed` (independent of every other scene);
    maneuvering: the obstacles of --sensing, |a| <= accel_mps2; sensing: with `SENSING` as
    its [sensing] table, assuming ASSUMED x accel_mps2 (default: when maneuvering); plant:
    {"plant": {...}, "wind": {...}} added as the scene's [plant] and [wind] tables (the wind's
    seed, unless given, `wind_seed(seed, index)`); the obstacles, start and goal are the same."""
    rng = np.random.default_rng([seed, index] + ([1] if maneuvering else []))
    room = np.array(ROOM_M)
    inset = 3.0
    for _ in range(100):
        start = rng.uniform(inset, room - inset)
        goal = rng.uniform(inset, room - inset)
        if 15.0 <= np.linalg.norm(goal - start) <= 35.0:
            break
    nominal = ResponseModel(STEPS, DT_S).leg(np.r_[start, np.zeros(9)], goal)[:, 0:3]
    cruise = np.linalg.norm(goal - start) / (STEPS * DT_S)
    bounds = World((), [0, 0, 0], room)
    obstacles = []
    n_path, n_background = int(rng.integers(2, 6)), int(rng.integers(2, 7))
    for j in range(n_path + n_background):
        for _ in range(20):
            if j < n_path:
                spec = _random_obstacle(
                    rng, f"obs{j}", nominal, cruise, maneuver_mps2=maneuvering and accel_mps2
                )
            else:  # background traffic: anywhere in the room, any time
                anywhere = rng.uniform(0.0, room, size=(2, 3))
                spec = _random_obstacle(
                    rng, f"bg{j - n_path}", anywhere, cruise, t_range=(0.0, 1.0),
                    maneuver_mps2=maneuvering and accel_mps2,
                )  # fmt: skip
            ob = _as_obstacle(spec)
            if _keeps_clear(bounds.with_obstacles([ob]), start, goal):
                obstacles.append(spec)
                break
    data = {
        "scenario": {
            "name": f"bench-{seed}-{index}",
            "description": "random avoidance scene (dcuav.common.bench.avoidance.random_scene)",
            "seed": int(seed),
            "steps": STEPS,
            "dt_s": DT_S,
            "params": "paper",
            "duration_s": DURATION_S,
            "safety_radius_m": SAFETY_M,
        },
        "world": {"bounds_min_m": [0.0, 0.0, 0.0], "bounds_max_m": list(ROOM_M)},
        "uav": [{"id": "uav1", "start_m": start.tolist(), "goal_m": goal.tolist()}],
        "obstacle": obstacles,
    }
    if maneuvering if sensing is None else sensing:
        data["sensing"] = dict(SENSING, max_accel_mps2=ASSUMED * accel_mps2)
    if plant is not None:
        data["plant"] = dict(plant["plant"])
        if plant.get("wind") is not None:
            data["wind"] = {"seed": wind_seed(seed, index), **plant["wind"]}
    return Scenario.from_dict(
        data, source=f"dcuav.common.bench.avoidance.random_scene({seed}, {index})"
    )


def _random_obstacle(
    rng, oid: str, nominal: np.ndarray, cruise: float, t_range=None, maneuver_mps2=0.0
) -> dict:
    """An obstacle crossing the path `nominal` ((K, 3) at t = 0, dt, ...) within t_range."""
    lo, hi = t_range if t_range is not None else (2.0, STEPS * DT_S - 1.0)
    t_cross = rng.uniform(lo, hi)
    k = int(t_cross // DT_S)
    frac = t_cross / DT_S - k
    at = nominal[k] + frac * (nominal[k + 1] - nominal[k])
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    speed = rng.uniform(0.2, 0.8) * cruise
    velocity = speed * direction
    if rng.random() < 0.5:
        size = {"radius_m": float(rng.uniform(0.5, 2.0))}
        shape, extent = "sphere", size["radius_m"]
    else:
        dims = rng.uniform(0.5, 4.0, size=3)
        size = {"size_m": dims.tolist(), "yaw_rad": float(rng.uniform(-np.pi, np.pi))}
        shape, extent = "box", float(dims.min()) / 2
    centre = at + rng.uniform(-0.5, 0.5, size=3) * extent
    if not maneuver_mps2:
        return {
            "id": oid,
            "shape": shape,
            **size,
            "position_m": (centre - velocity * t_cross).tolist(),
            "velocity_mps": velocity.tolist(),
        }
    rows = _maneuvers(rng, velocity, 0.8 * cruise, maneuver_mps2)
    moved = Motion.accelerating(np.zeros(3), velocity, rows).position(t_cross)
    return {
        "id": oid,
        "shape": shape,
        **size,
        "position_m": (centre - moved).tolist(),
        "velocity_mps": velocity.tolist(),
        "accel_mps2": rows,
    }


def _maneuvers(rng, velocity: np.ndarray, max_speed: float, a_max: float) -> list[list[float]]:
    """Piecewise-constant accelerations (module doc) over the run: |a| <= a_max, a new one
    every 2..4 s, braking to rest when the speed would pass `max_speed`."""
    rows, t, v = [], 0.0, np.array(velocity, dtype=float)
    while t < DURATION_S:  # bounded: at least 2 s per row
        a = rng.normal(size=3)
        a *= rng.uniform(0.3, 1.0) * a_max / np.linalg.norm(a)
        h = float(rng.uniform(2.0, 4.0))
        if np.linalg.norm(v + a * h) > max_speed:  # brake to rest instead
            speed = float(np.linalg.norm(v))
            h = max(speed / a_max, 0.5)
            a = -v / h
        rows.append([t, *map(float, a)])
        v = v + a * h
        t += h
    return rows


def _as_obstacle(spec: dict) -> Obstacle:
    if "accel_mps2" in spec:
        motion = Motion.accelerating(spec["position_m"], spec["velocity_mps"], spec["accel_mps2"])
    else:
        motion = Motion.constant_velocity(spec["position_m"], spec["velocity_mps"])
    if spec["shape"] == "sphere":
        return Obstacle.sphere(spec["id"], spec["radius_m"], motion)
    return Obstacle.box(spec["id"], spec["size_m"], motion, yaw_rad=spec["yaw_rad"])


def _keeps_clear(world: World, start: np.ndarray, goal: np.ndarray) -> bool:
    """Start and goal stay >= 2 x the safety radius from the obstacle over the whole run."""
    for p in (start, goal):
        check = world.check([0.0, DURATION_S], [p, p], 2 * SAFETY_M)
        obstacle_clear = check.step_clearance_m[:, : len(world.obstacles)]
        if obstacle_clear.size and obstacle_clear.min() < 2 * SAFETY_M:
            return False
    return True


def _pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


MODES = {  # mode: (maneuvering, sensing, GCU enabled, envelopes)
    "gcu_on": (False, False, True, True),
    "gcu_off": (False, False, False, True),
    "oracle": (True, False, True, True),
    "sensed": (True, True, True, True),
    "naive": (True, True, True, False),
    "rigid_body": (False, False, True, True),  # --plant rigid_body: the default scenes
}


def avoidance_runs(
    count: int,
    seed: int,
    *,
    sensing: bool = False,
    accel_mps2: float = MANEUVER_ACCEL_MPS2,
    plant: dict | None = None,
) -> list[BatchRun]:
    """The batch of `run_avoidance` (the same arguments): per mode, scene i of `seed` as the
    `BatchRun` ``<mode>/seed-<seed>/scene-<i>``, built in the worker by `random_scene` and
    flown with the mode's GCU."""
    if plant is not None:
        modes = ("rigid_body",)
    else:
        modes = ("oracle", "sensed", "naive") if sensing else ("gcu_on", "gcu_off")
    runs = []
    for mode in modes:
        maneuvering, sensed, enabled, envelopes = MODES[mode]
        kwargs = {
            "maneuvering": maneuvering,
            "sensing": sensed,
            "accel_mps2": accel_mps2,
            "plant": plant if mode == "rigid_body" else None,
        }
        for i in range(count):
            what = {"random_scene": [seed, i, kwargs], "gcu": enabled, "envelopes": envelopes}
            runs.append(
                BatchRun(
                    key=f"{mode}/seed-{seed}/scene-{i}",
                    scenario=f"avoidance {mode} scene {i}",
                    seed=seed,
                    make=functools.partial(random_scene, seed, i, **kwargs),
                    fingerprint=hashlib.sha256(
                        json.dumps(what, sort_keys=True).encode()
                    ).hexdigest(),
                    gcu_enabled=enabled,
                    envelopes=envelopes,
                )
            )
    return runs


def run_avoidance(
    count: int,
    seed: int,
    *,
    progress: TextIO | None = None,
    sensing: bool = False,
    accel_mps2: float = MANEUVER_ACCEL_MPS2,
    plant: dict | None = None,
    workers: int | None = None,
    cluster: str | None = None,
    runs_dir: str | Path | None = None,
) -> dict:
    """Fly `count` random scenes with the GCU on and off (sensing: the maneuvering scenes,
    |a| <= accel_mps2, with the oracle, sensed and naive GCUs; plant: the default scenes with
    these [plant]/[wind] tables, GCU on); the figures as a dict. The flights are one batch
    (`dcuav.common.runtime.batch.run_batch`) on `workers` local processes (default: one per
    core) or the Dask cluster at `cluster`, its progress bar on `progress`; with `runs_dir`,
    each flight's summary and the results table go there, and flights already there are not
    flown again. Raises KeyboardInterrupt when interrupted (what is in runs_dir stays)."""
    runs = avoidance_runs(count, seed, sensing=sensing, accel_mps2=accel_mps2, plant=plant)
    modes = tuple(dict.fromkeys(r.key.split("/")[0] for r in runs))
    out = {"count": count, "seed": seed, "safety_radius_m": SAFETY_M, "params": "paper"}
    out["modes"] = list(modes)
    if plant is not None:
        out["plant"] = plant
    if sensing:
        out["sensing"] = dict(
            SENSING, max_accel_mps2=ASSUMED * accel_mps2, maneuver_accel_mps2=accel_mps2
        )
    flights: dict[str, dict[int, dict]] = {mode: {} for mode in modes}

    def collect(run: BatchRun, got: Outcome) -> None:
        mode, i = run.key.split("/")[0], int(run.key.rsplit("-", 1)[1])
        flights[mode][i] = flight_record(i, mode, got)

    res = run_batch(
        runs, workers=workers, cluster=cluster, out_dir=runs_dir, progress=progress,
        on_outcome=collect,
    )  # fmt: skip
    if res.interrupted:
        raise KeyboardInterrupt
    out["elapsed_s"] = res.elapsed_s
    out["engine"] = f"Dask cluster {cluster}" if cluster else f"{workers or os.cpu_count()} workers"
    for mode in modes:
        out[mode] = mode_figures(mode, [flights[mode][i] for i in sorted(flights[mode])], count)
    return out


def flight_record(i: int, mode: str, got: Outcome) -> dict:
    """Scene i's flight in `mode` as the figures use it (`error`: a run that failed)."""
    if got.summary is None:
        return {"index": i, "error": got.error}
    u = got.summary["uavs"]["uav1"]
    tracking = {}
    if mode == "rigid_body":
        tracking = {
            "max_tracking_error_m": u["max_tracking_error_m"],
            "median_tracking_error_m": u["median_tracking_error_m"],
            "final_error_m": u["final_error_m"],
        }
    return {
        "index": i,
        "reached": u["reached"],
        "min_clearance_m": u["min_clearance_m"],
        "collided": u["min_clearance_m"] < SAFETY_M,
        "interventions": got.record["interventions"]["uav1"],
        "replans": u["replans"],
        "sim_time_s": got.summary["sim_time_s"],
        "plan_times_s": got.record["solve_times_s"]["uav1"],
        "obstacles": len(got.record["scenario"]["obstacle"]),
        "wall_time_s": got.wall_time_s,
        **tracking,
    }


def mode_figures(mode: str, records: list[dict], count: int) -> dict:
    """One mode's figures over its flights (a failed run counts as a goal not reached and is
    listed in `errors`; the other figures are over the flights that ran)."""
    errors = [{"index": f["index"], "error": f["error"]} for f in records if "error" in f]
    flights = [f for f in records if "error" not in f]
    plan_times = [t for f in flights for t in f["plan_times_s"]]
    clear = [f["min_clearance_m"] for f in flights]
    fig = {
        "reached_rate": sum(f["reached"] for f in flights) / count,
        "collision_rate": sum(f["collided"] for f in flights) / count,
        "min_clearance_m": {
            "min": min(clear, default=float("nan")),
            "p1": _pct(clear, 1),
            "p5": _pct(clear, 5),
            "median": _pct(clear, 50),
        },
        "interventions_per_flight": _mean([f["interventions"] for f in flights]),
        "flights_with_intervention": sum(f["interventions"] > 0 for f in flights),
        "replans_per_flight": _mean([f["replans"] for f in flights]),
        "sim_time_s_median": _pct([f["sim_time_s"] for f in flights], 50),
        "plans": len(plan_times),
        "plan_time_s_median": _pct(plan_times, 50),
        "plan_time_s_p95": _pct(plan_times, 95),
        "planning_s_per_flight_median": _pct([sum(f["plan_times_s"]) for f in flights], 50),
        "wall_time_s": sum(f["wall_time_s"] for f in flights),
        "failures": [
            {k: f[k] for k in ("index", "reached", "min_clearance_m")}
            for f in flights
            if f["collided"] or not f["reached"]
        ],
        "errors": errors,
    }
    if mode == "rigid_body" and flights:
        keys = ("index", "reached", "min_clearance_m", "max_tracking_error_m",
                "median_tracking_error_m", "final_error_m")  # fmt: skip
        fig["tracking_error_m"] = tracking_distribution(flights)
        fig["flights"] = [{k: f[k] for k in keys} for f in flights]
    return fig


def _mean(values: list) -> float:
    return statistics.fmean(values) if values else float("nan")


def tracking_distribution(flights: list[dict]) -> dict:
    """The tracking error over flights: of each flight's max and of its median, the median,
    p95 and max over the flights."""
    out = {}
    for key in ("max", "median"):
        values = [f[f"{key}_tracking_error_m"] for f in flights]
        out[key] = {"median": _pct(values, 50), "p95": _pct(values, 95), "max": max(values)}
    return out


def report(fig: dict) -> list[str]:
    lines = [
        f"avoidance benchmark: {fig['count']} random scenes, seed {fig['seed']}, "
        f"safety radius {fig['safety_radius_m']} m, params {fig['params']!r}; "
        f"{fig['elapsed_s']:.1f} s on {fig['engine']}"
    ]
    names = {
        "gcu_on": "GCU on ",
        "gcu_off": "GCU off",
        "oracle": "oracle GCU",
        "sensed": "sensed GCU (envelopes)",
        "naive": "naive sensed GCU (no envelope)",
        "rigid_body": "GCU on, rigid body",
    }
    if "sensing" in fig:
        sn = fig["sensing"]
        lines.append(
            f"maneuvering obstacles (|a| <= {sn['maneuver_accel_mps2']:g} m/s^2); sensors "
            f"{sn['rate_hz']:g} Hz, noise {sn['position_noise_m']:g} m, latency "
            f"{sn['latency_s']:g} s, assumed bound {sn['max_accel_mps2']:g} m/s^2"
        )
    if "plant" in fig:
        pl, wd = fig["plant"]["plant"], fig["plant"].get("wind") or {}
        lines.append(
            f"rigid-body plant {pl.get('rate_hz', 100.0):g} Hz, mass +"
            f"{100 * pl.get('mass_error', 0.0):g} %, inertia +"
            f"{100 * pl.get('inertia_error', 0.0):g} %, drag {pl.get('drag_n_per_mps', 0.0):g} "
            f"N/(m/s), tube {pl.get('tube_m', 0.5):g} m; wind mean "
            f"{list(wd.get('mean_mps', [0.0, 0.0, 0.0]))} m/s, gusts "
            f"{wd.get('gust_std_mps', 0.0):g} m/s over {wd.get('gust_time_s', 2.0):g} s "
            "(seeded per scene); clearance along the flown 10 Hz path"
        )
    for mode in fig.get("modes", ("gcu_on", "gcu_off")):
        m = fig[mode]
        c = m["min_clearance_m"]
        lines += [
            f"{names[mode]}: "
            f"reached {100 * m['reached_rate']:.1f} %, "
            f"collisions {100 * m['collision_rate']:.1f} % of flights",
            f"  min clearance per flight: min {c['min']:.2f} m, p1 {c['p1']:.2f}, "
            f"p5 {c['p5']:.2f}, median {c['median']:.2f} m",
            f"  interventions {m['interventions_per_flight']:.2f} per flight "
            f"({m['flights_with_intervention']} flights), "
            f"replans {m['replans_per_flight']:.2f} per flight, "
            f"flight time median {m['sim_time_s_median']:.0f} s",
            f"  planning: {m['plans']} plans, {1e3 * m['plan_time_s_median']:.1f} ms median, "
            f"{1e3 * m['plan_time_s_p95']:.1f} ms p95, "
            f"{m['planning_s_per_flight_median']:.2f} s per flight (median); "
            f"run time {m['wall_time_s']:.1f} s (summed over its flights)",
        ]
        if "tracking_error_m" in m:
            te = m["tracking_error_m"]
            lines.append(
                f"  tracking error per flight: max {te['max']['median']:.3f} m median, "
                f"{te['max']['p95']:.3f} p95, {te['max']['max']:.3f} worst; median "
                f"{te['median']['median']:.3f} m median, {te['median']['p95']:.3f} p95"
            )
        if m["failures"] and mode in ("gcu_on", "sensed", "oracle", "rigid_body"):
            lines.append(f"  failed scenes (index): {[f['index'] for f in m['failures']]}")
        for e in m["errors"][:5]:
            lines.append(f"  scene {e['index']} did not run: {e['error']}")
        if len(m["errors"]) > 5:
            lines.append(f"  ... and {len(m['errors']) - 5} more scenes that did not run")
    return lines


def _cmd_avoidance(args) -> int:
    from dcuav.common.runtime.process import CliError, check_out_dir

    if not 1 <= args.count <= MAX_COUNT:
        raise CliError(f"--count must be in [1, {MAX_COUNT}], got {args.count}")
    if args.seed < 0:
        raise CliError(f"--seed must be >= 0, got {args.seed}")
    if not 0 < args.accel <= 10:
        raise CliError(f"--accel must be in (0, 10] m/s^2, got {args.accel}")
    if args.workers is not None:
        if args.cluster is not None:
            raise CliError("--workers is for local runs: the cluster at --cluster has its own")
        if not 1 <= args.workers <= 1024:
            raise CliError(f"--workers must be in [1, 1024], got {args.workers}")
    plant = plant_tables(args)
    runs_dir = check_out_dir(args.runs, "--runs") if args.runs else None
    if args.out:  # before the flights, not after them
        if Path(args.out).is_dir():
            raise CliError(f"--out {args.out}: is a directory (give the figures' file)")
        check_out_dir(Path(args.out).parent, "--out")
    try:
        fig = run_avoidance(
            args.count, args.seed, progress=sys.stderr, sensing=args.sensing,
            accel_mps2=args.accel, plant=plant, workers=args.workers, cluster=args.cluster,
            runs_dir=runs_dir,
        )  # fmt: skip
    except BatchError as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        if runs_dir is not None:
            print(f"the flights done are in {runs_dir}: the same command flies the rest")
        raise
    if args.out:  # first: a reader of the report that goes away (| head) loses nothing
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(fig, indent=1) + "\n")
    print("\n".join(report(fig)))
    if args.out:
        print(f"figures written to {path}")
    on = fig["rigid_body" if plant is not None else "sensed" if args.sensing else "gcu_on"]
    ran = not any(fig[m]["errors"] for m in fig["modes"])
    return 0 if ran and on["collision_rate"] == 0 and on["reached_rate"] >= 0.99 else 1


_PLANT_OPTIONS = (  # option dest: (table, key)
    ("wind_mean", "wind", "mean_mps"),
    ("gust_std", "wind", "gust_std_mps"),
    ("gust_time", "wind", "gust_time_s"),
    ("mass_error", "plant", "mass_error"),
    ("inertia_error", "plant", "inertia_error"),
    ("drag", "plant", "drag_n_per_mps"),
    ("tube", "plant", "tube_m"),
    ("plant_rate", "plant", "rate_hz"),
)


def plant_tables(args) -> dict | None:
    """--plant and its options as `random_scene`'s plant tables (None: today's replay);
    `ISSUE16_PLANT` where an option is not given. Values are validated by the scenario."""
    from dcuav.common.runtime.process import CliError

    plant = getattr(args, "plant", None)
    given = [o for o, _, _ in _PLANT_OPTIONS if getattr(args, o, None) is not None]
    if plant in (None, "kinematic"):
        if given:
            raise CliError(f"--{given[0].replace('_', '-')} needs --plant rigid_body")
        return None
    if plant != "rigid_body":
        raise CliError(f"--plant must be kinematic or rigid_body, got {plant!r}")
    if args.sensing:
        raise CliError("--plant rigid_body flies the default scenes: not with --sensing")
    tables = {k: dict(v) for k, v in ISSUE16_PLANT.items()}
    for dest, table, key in _PLANT_OPTIONS:
        value = getattr(args, dest, None)
        if value is not None:
            tables[table][key] = value
    try:  # a bad value is refused before the first scene, with the scenario's message
        random_scene(0, 0, plant=tables)
    except ValueError as e:
        raise CliError(str(e)) from None
    return tables


def _wind_mean(text: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(text)
    return [float(v) for v in parts]


def register_bench(sub) -> None:
    p = sub.add_parser(
        "avoidance",
        help="random moving-obstacle scenes flown with the GCU on and off",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--count", type=int, default=200, help="number of scenes (default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes (default 0)")
    p.add_argument("--out", help="also write the figures as JSON to this file")
    p.add_argument(
        "--workers", type=int, metavar="N", help="local worker processes (default: one per core)"
    )
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="fly the scenes on the Dask distributed scheduler at ADDRESS (tcp://host:8786)",
    )
    p.add_argument(
        "--runs",
        metavar="DIR",
        help="keep each flight's summary and the results table in DIR (as dcuav batch "
        "--out); run again with the same DIR, only the flights not there are flown",
    )
    p.add_argument(
        "--sensing",
        action="store_true",
        help="maneuvering obstacles, flown by the oracle, sensed and naive sensed GCUs",
    )
    p.add_argument(
        "--accel",
        type=float,
        default=MANEUVER_ACCEL_MPS2,
        help=f"with --sensing: the obstacles' maneuvers at most this in m/s^2 (default "
        f"{MANEUVER_ACCEL_MPS2:g}; the GCU assumes {ASSUMED:g} x it)",
    )
    p.add_argument(
        "--plant",
        choices=("kinematic", "rigid_body"),
        help="rigid_body: the default scenes flown by the rigid-body plant in the wind, GCU on "
        "(default: kinematic, today's replay)",
    )
    w, pl = ISSUE16_PLANT["wind"], ISSUE16_PLANT["plant"]
    p.add_argument(
        "--wind-mean", type=_wind_mean, metavar="X,Y,Z",
        help="with --plant rigid_body: mean wind in m/s (default "
        f"{','.join(map(str, w['mean_mps']))})",
    )  # fmt: skip
    for flag, dest, default, what in (
        ("--gust-std", "gust_std", w["gust_std_mps"], "gusts' std in m/s"),
        ("--gust-time", "gust_time", w["gust_time_s"], "gusts' correlation time in s"),
        ("--mass-error", "mass_error", pl["mass_error"], "true mass = (1 + this) x planned"),
        ("--inertia-error", "inertia_error", pl["inertia_error"], "the same for the inertia"),
        ("--drag", "drag", pl["drag_n_per_mps"], "linear drag in N/(m/s)"),
        ("--tube", "tube", pl["tube_m"], "the GCU's tracking tube in m"),
        ("--plant-rate", "plant_rate", pl["rate_hz"], "plant rate in Hz"),
    ):
        p.add_argument(
            flag, dest=dest, type=float,
            help=f"with --plant rigid_body: {what} (default {default:g})",
        )  # fmt: skip
    p.set_defaults(func=_cmd_avoidance)
