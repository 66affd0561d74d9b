"""`dcuav bench fleet`: one GCU, many UAVs (issue 17, target 1).

The scene (`fleet_scenario(uavs, seed)`, seeded, reproducible): a square world of side
``150 sqrt(uavs / 100)`` m (at least 50 m) and 40 m high (so the fleet's density is that of
100 UAVs in 150 x 150 m whatever its size), in which every UAV flies a straight 44 m crossing
flight at
one of `LEVELS_M` flight levels in a random horizontal direction, between `PATROLS_PER_UAV`
x uavs (at most `scenario.MAX_OBSTACLES`) patrolling spheres of 1..3 m radius: each goes back
and forth between two points 15..40 m apart at 0.5..1.5 m/s, its waypoints at whole seconds
(the planner's step; `docs/fleet.md` says why that matters). Starts and goals keep 3 m from
each other and 2 x the safety radius from every patrol's whole route (so the GCU, not the
scene, is what keeps them apart: the flights cross each other and the patrols do cross the
flights).

Reported per fleet size, medians over `--repeats` runs in this process
(`dcuav.gcu.sim.run_scenario`): the simulated time (until every goal is reached), the wall
time, x real time (simulated / wall), the share of the wall time in the UAVs' planner, and the
outcome (every goal reached and every clearance above the safety radius: ``ok``; the least
clearance of any UAV; replans). The exponent b of wall time per simulated second ~ UAVs^b is
fitted by least squares on the logs over the sizes. The baseline, timed in the same
invocation for sizes up to ``--reference-upto``: one run of the supervisor without the broad
phase (every check against the whole world, `run_scenario(broad_phase=False)`), which must
give the same summary. The planner's kernels are loaded before the clock starts (a process's
start-up, not the flight's). ``--profile`` adds a cProfile of the largest size's first run:
the functions with the most cumulative time.
"""

from __future__ import annotations

import cProfile
import io
import json
import math
import pstats
import statistics
import time

import numpy as np

from dcuav.common.domain.scenario import MAX_OBSTACLES, Scenario

SIDE_M_PER_100 = 150.0  # the world's side for 100 UAVs (issue 17's scene)
HEIGHT_M = 40.0
LEVELS_M = (8.0, 16.0, 24.0, 32.0)  # flight levels: crossings are real conflicts
FLIGHT_M = 44.0
PATROLS_PER_UAV = 2  # 100 UAVs: 200 spheres (issue 17)
SAFETY_M = 0.5
STEPS, DT_S = 10, 1.0
DURATION_S = 120.0
SEPARATION_M = 3.0  # starts (and goals) at least this far apart
MIN_SIDE_M = 50.0  # a 44 m flight inside the 2 m inset in any direction (11 UAVs: 49.7 m)
DEFAULT_SIZES = (10, 50, 100)


def side_m(uavs: int) -> float:
    """The world's side for `uavs` UAVs (constant density; at least MIN_SIDE_M, so that a
    flight fits in any direction: fewer than 11 UAVs are a little sparser)."""
    return max(SIDE_M_PER_100 * math.sqrt(uavs / 100.0), MIN_SIDE_M)


def _point_segment_m(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (P, Q) from points p (P, 3) to segments a..b (Q, 3)."""
    ab = b - a
    w = p[:, None, :] - a[None]
    s = np.clip(np.einsum("pqi,qi->pq", w, ab) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
    return np.linalg.norm(w - s[..., None] * ab[None], axis=-1)


def fleet_scenario_dict(uavs: int, seed: int = 0, obstacles: int | None = None) -> dict:
    """The fleet scene of `uavs` UAVs (module doc) as a scenario dict; obstacles: the number
    of patrolling spheres (default `PATROLS_PER_UAV` x uavs, at most MAX_OBSTACLES)."""
    if uavs < 1:
        raise ValueError(f"uavs must be >= 1, got {uavs}")
    n_obs = min(PATROLS_PER_UAV * uavs, MAX_OBSTACLES) if obstacles is None else int(obstacles)
    rng = np.random.default_rng([seed, uavs, 17])
    side = side_m(uavs)
    lo = np.array([0.0, 0.0, 0.0])
    hi = np.array([side, side, HEIGHT_M])
    inset = 2.0
    starts: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    for _ in range(100 * uavs):  # bounded: a draw fails only when the world is crowded
        if len(starts) == uavs:
            break
        z = float(rng.choice(LEVELS_M))
        heading = rng.uniform(-math.pi, math.pi)
        d = FLIGHT_M * np.array([math.cos(heading), math.sin(heading), 0.0])
        a = np.r_[rng.uniform(inset, side - inset, size=2), z]
        b = a + d
        if np.any(b[:2] < inset) or np.any(b[:2] > side - inset):
            continue
        if starts and (
            np.min(np.linalg.norm(np.array(starts) - a, axis=1)) < SEPARATION_M
            or np.min(np.linalg.norm(np.array(goals) - b, axis=1)) < SEPARATION_M
        ):
            continue
        starts.append(a)
        goals.append(b)
    if len(starts) < uavs:
        raise ValueError(f"could not place {uavs} flights in a {side:.0f} m world")
    ends = np.array(starts + goals)
    patrols = []
    for _ in range(100 * max(n_obs, 1)):
        if len(patrols) == n_obs:
            break
        radius = float(rng.uniform(1.0, 3.0))
        a = rng.uniform(lo + radius + 1.0, hi - radius - 1.0)
        heading = rng.normal(size=3)
        heading[2] *= 0.2  # mostly horizontal
        heading /= np.linalg.norm(heading)
        b = np.clip(a + rng.uniform(15.0, 40.0) * heading, lo + radius + 1.0, hi - radius - 1.0)
        length = float(np.linalg.norm(b - a))
        if length < 5.0:
            continue
        if np.min(_point_segment_m(ends, a[None], b[None])) < radius + 2 * SAFETY_M:
            continue
        leg_s = max(1, round(length / rng.uniform(0.5, 1.5)))  # whole seconds per leg
        phase = int(rng.integers(0, leg_s))
        times = np.arange(-phase, DURATION_S + leg_s + 1, leg_s, dtype=float)
        points = [a if k % 2 == 0 else b for k in range(len(times))]
        patrols.append(
            {
                "id": f"p{len(patrols)}",
                "shape": "sphere",
                "radius_m": round(radius, 3),
                "waypoints": [
                    [float(t), *map(float, p)] for t, p in zip(times, points, strict=True)
                ],
            }
        )
    if len(patrols) < n_obs:
        raise ValueError(f"could not place {n_obs} patrols in a {side:.0f} m world")
    width = len(str(uavs - 1))
    return {
        "scenario": {
            "name": f"fleet{uavs}",
            "description": (
                f"{uavs} UAVs on crossing {FLIGHT_M:g} m flights among {n_obs} patrolling spheres "
                "(dcuav.common.bench.fleet)"
            ),
            "seed": int(seed),
            "steps": STEPS,
            "dt_s": DT_S,
            "params": "paper",
            "duration_s": DURATION_S,
            "safety_radius_m": SAFETY_M,
        },
        "world": {"bounds_min_m": lo.tolist(), "bounds_max_m": hi.tolist()},
        "uav": [
            {"id": f"u{i:0{width}d}", "start_m": s.tolist(), "goal_m": g.tolist()}
            for i, (s, g) in enumerate(zip(starts, goals, strict=True))
        ],
        "obstacle": patrols,
    }


def fleet_scenario(uavs: int, seed: int = 0, obstacles: int | None = None) -> Scenario:
    """`fleet_scenario_dict` as a `Scenario`."""
    return Scenario.from_dict(
        fleet_scenario_dict(uavs, seed, obstacles),
        source=f"dcuav.common.bench.fleet.fleet_scenario({uavs}, {seed})",
    )


def fit_exponent(uavs, seconds_per_s) -> float:
    """b of seconds_per_s ~ c uavs^b, least squares on the logs (NaN with < 2 sizes)."""
    x, y = np.log(np.asarray(uavs, float)), np.log(np.asarray(seconds_per_s, float))
    if len(x) < 2 or np.ptp(x) == 0:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def bench_size(
    uavs: int, repeats: int, seed: int = 0, profile: bool = False, reference: bool = False
) -> dict:
    """Medians of `repeats` in-process runs of the fleet scene of `uavs` UAVs; reference: one
    more run without the broad phase (the baseline; it must give the same summary)."""
    from dcuav.gcu.sim import run_scenario
    from dcuav.uav.planner import compile_kernels

    compile_kernels()  # loaded before the clock starts: a start-up cost, not the flight's
    sc = fleet_scenario(uavs, seed)
    walls, planner, summary, prof = [], [], None, None
    for i in range(repeats):
        profiler = cProfile.Profile() if profile and i == 0 else None
        t0 = time.perf_counter()
        if profiler is not None:
            profiler.enable()
        result = run_scenario(sc)
        if profiler is not None:
            profiler.disable()
        walls.append(time.perf_counter() - t0)
        planner.append(sum(sum(v) for v in result.solve_times_s.values()))
        if summary is not None and result.summary != summary:
            raise RuntimeError(f"{sc.name}: two runs of one scene differ")
        summary = result.summary
        if profiler is not None:
            text = io.StringIO()
            pstats.Stats(profiler, stream=text).sort_stats("cumulative").print_stats(25)
            prof = text.getvalue()
    wall = statistics.median(walls)
    reference_wall = float("nan")
    if reference:
        t0 = time.perf_counter()
        base = run_scenario(sc, broad_phase=False)
        reference_wall = time.perf_counter() - t0
        if base.summary != summary:
            raise RuntimeError(f"{sc.name}: the broad phase changed the summary")
    sim = float(summary["sim_time_s"])
    per = summary["uavs"].values()
    row = {
        "uavs": uavs,
        "obstacles": len(sc.obstacles),
        "side_m": side_m(uavs),
        "sim_time_s": sim,
        "repeats": repeats,
        "wall_s": wall,
        "walls_s": walls,
        "x_real_time": sim / wall if wall > 0 else float("inf"),
        "wall_per_sim_s": wall / sim if sim > 0 else float("nan"),
        "planner_share": statistics.median(planner) / wall if wall > 0 else float("nan"),
        "reference_wall_s": reference_wall,
        "ok": bool(summary["ok"]),
        "reached": sum(bool(u["reached"]) for u in per),
        "min_clearance_m": min(u["min_clearance_m"] for u in per),
        "collisions": sum(u["collisions"] for u in per),
        "replans": sum(u["replans"] for u in per),
    }
    if prof is not None:
        row["profile"] = prof
    return row


def run_bench(args) -> int:
    from dcuav.common.runtime.process import CliError

    if args.repeats < 1:
        raise CliError(f"--repeats must be >= 1, got {args.repeats}")
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else list(DEFAULT_SIZES)
    if any(s < 1 for s in sizes):
        raise CliError(f"--sizes must be positive UAV counts, got {args.sizes}")
    rows = []
    for n in sizes:
        reps = args.repeats if n <= args.repeat_below else 1
        rows.append(
            bench_size(
                n, reps, args.seed, profile=args.profile and n == max(sizes),
                reference=n <= args.reference_upto,
            )
        )  # fmt: skip
        if not args.json:
            r = rows[-1]
            print(f"  {n} UAVs: {r['x_real_time']:.2f} x real time ({r['repeats']} runs)",
                  flush=True)  # fmt: skip
    exponent = fit_exponent([r["uavs"] for r in rows], [r["wall_per_sim_s"] for r in rows])
    if args.json:
        print(json.dumps({"rows": rows, "exponent": exponent}, indent=1))
        return 0
    print(f"dcuav bench fleet: in-process, medians of --repeats {args.repeats} runs "
          f"(sizes above {args.repeat_below}: one run), seed {args.seed}")  # fmt: skip
    print(
        f"{'uavs':>5} {'obst':>5} {'side m':>6} {'sim s':>6} {'wall s':>7} {'x real':>7} "
        f"{'planner':>7} {'ok':>3} {'reached':>7} {'min clr m':>9} {'coll':>4} {'replans':>7} "
        f"{'ref s':>7} {'speed-up':>8}"
    )
    for r in rows:
        print(
            f"{r['uavs']:>5} {r['obstacles']:>5} {r['side_m']:>6.0f} {r['sim_time_s']:>6.0f} "
            f"{r['wall_s']:>7.2f} {r['x_real_time']:>7.2f} {100 * r['planner_share']:>6.0f}% "
            f"{'yes' if r['ok'] else 'no':>3} {r['reached']:>7} {r['min_clearance_m']:>9.3f} "
            f"{r['collisions']:>4} {r['replans']:>7} {r['reference_wall_s']:>7.2f} "
            f"{r['reference_wall_s'] / r['wall_s']:>8.1f}"
        )
    print(f"wall time per simulated second ~ UAVs^{exponent:.2f} (least squares on the logs)")
    print("planner: the UAVs' planner's share of the wall time; ref s: one run without the broad "
          "phase (the whole world for each check), the same summary")  # fmt: skip
    for r in rows:
        if "profile" in r:
            print(f"profile of one run of {r['uavs']} UAVs (cumulative):\n{r['profile']}")
    return 0


def register_bench(sub) -> None:
    p = sub.add_parser(
        "fleet",
        help="one GCU, many UAVs: x real time per fleet size, and the scaling exponent",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--sizes", default="", help="comma-separated UAV counts (default 10,50,100)")
    p.add_argument("--repeats", type=int, default=3, help="runs per size (default 3)")
    p.add_argument(
        "--repeat-below", type=int, default=100, metavar="N",
        help="sizes above N are run once (default 100)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="the scenes' seed (default 0)")
    p.add_argument(
        "--reference-upto", type=int, default=50, metavar="N",
        help="time the reference (no broad phase) once for sizes up to N (default 50)",
    )  # fmt: skip
    p.add_argument("--profile", action="store_true", help="cProfile the largest size's first run")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run_bench)
