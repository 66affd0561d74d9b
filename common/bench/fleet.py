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
start-up, not the flight's). Where the in-process wall time goes: the medians of each part of
the ticks (`dcuav.gcu.sim.PHASES`: the supervisor's `on_state`, monitoring and reviews, the
UAVs' turns with their planner, the summary). ``--profile`` adds a cProfile of the largest
size's first run: the functions with the most cumulative time.

Multiprocess lockstep (``--runtimes``, for sizes up to ``--multiprocess-upto``): the same scene
written as a TOML file and flown `--repeats` times by `dcuav.common.runtime.launch.run_multiprocess`
(what ``dcuav run`` does: a GCU process and one process per UAV, forked from the fork server,
no logger), each run's summary checked equal to the in-process one. Reported: the whole run's
wall time from this process (start-up, joining, the flight, the summary, the exit) and the
flight's (the GCU's ticks, run.json's ``flight_time_s``), each as x real time; and the memory,
in one more run sampled every ``--memory-period`` s (`dcuav.common.bench.runtime.PeakMemory`):
the peak of the summed PSS (and RSS) of the run's processes, the GCU's peak PSS and the median
of the UAV processes' peaks, and over the sizes the fit peak PSS = fixed + per UAV x UAVs.
A run that cannot be made (processes that do not start, a bound exceeded) is a row with its
error.
"""

from __future__ import annotations

import cProfile
import io
import json
import math
import os
import pstats
import statistics
import tempfile
import time
from pathlib import Path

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
RUNTIMES = ("inprocess", "multiprocess")
MULTIPROCESS_UPTO = 100  # a process per UAV: 1000 of them on 2 cores is another question
MEMORY_PERIOD_S = 0.1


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


def fit_line(x, y) -> tuple[float, float]:
    """(intercept, slope) of y ~ a + b x, least squares (NaN, NaN with < 2 distinct x)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or np.ptp(x) == 0:
        return float("nan"), float("nan")
    b, a = np.polyfit(x, y, 1)
    return float(a), float(b)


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
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    sc = fleet_scenario(uavs, seed)
    walls, planner, phases, summary, prof = [], [], [], None, None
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
        phases.append(result.phases_s)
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
        "load_avg": load,  # the machine's 1-minute load average when this size started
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
        "phases_s": {k: statistics.median(p[k] for p in phases) for k in phases[0]},
        "summary": summary,
    }
    if prof is not None:
        row["profile"] = prof
    return row


MULTIPROCESS_KEYS = (
    "mp_wall_s", "mp_flight_s", "mp_x_real_time", "mp_flight_x_real_time", "peak_pss_mb",
    "peak_rss_mb", "gcu_pss_mb", "uav_pss_mb", "processes",
)  # fmt: skip


def bench_multiprocess(
    uavs: int,
    repeats: int,
    seed: int,
    reference: dict,
    *,
    memory_period_s: float | None = MEMORY_PERIOD_S,
) -> dict:
    """Medians of `repeats` multiprocess lockstep runs of the fleet scene of `uavs` UAVs
    (module doc), each of which must give the summary `reference` (the in-process run's),
    and the memory of one more run sampled every memory_period_s (None: not measured). A run
    that fails leaves the row's figures NaN and says why in ``mp_error``."""
    from dcuav.common.bench.runtime import PeakMemory
    from dcuav.common.domain.scenario import to_toml
    from dcuav.common.runtime.launch import run_multiprocess
    from dcuav.common.runtime.process import CliError

    row: dict = dict.fromkeys(MULTIPROCESS_KEYS, float("nan"))
    row.update(mp_walls_s=[], mp_flights_s=[], mp_error="")
    sim = float(reference["sim_time_s"])
    bound_s = 300.0 + 3.0 * uavs  # start-up of every process, then the flight
    scene = fleet_scenario_dict(uavs, seed)
    names = {f"dcuav-{u['id']}"[:15] for u in scene["uav"]}  # a forked UAV's /proc comm
    with tempfile.TemporaryDirectory(prefix="dcuav-bench-fleet-") as tmp:
        path = Path(tmp) / f"fleet{uavs}.toml"
        path.write_text(to_toml(scene))

        def once(i: int) -> tuple[float, float]:
            out = Path(tmp) / f"run{i}"
            t0 = time.perf_counter()
            summary = run_multiprocess(
                str(path), out, record=False, progress=False, timeout_s=bound_s
            )
            wall = time.perf_counter() - t0
            if summary != reference:
                raise RuntimeError(
                    f"fleet{uavs}: a multiprocess run differs from the in-process one"
                )
            flight = float(json.loads((out / "run.json").read_text())["flight_time_s"])
            return wall, flight

        try:
            for i in range(repeats):
                wall, flight = once(i)
                row["mp_walls_s"].append(wall)
                row["mp_flights_s"].append(flight)
            if memory_period_s is not None:
                with PeakMemory(memory_period_s) as mem:
                    once(repeats)
                per_uav = [mb for comm, mb in mem.per_process if comm in names]
                gcu = [mb for comm, mb in mem.per_process if comm == "dcuav-gcu"]
                row.update(
                    peak_pss_mb=mem.pss_mb, peak_rss_mb=mem.rss_mb, processes=mem.processes,
                    gcu_pss_mb=gcu[0] if gcu else float("nan"),
                    uav_pss_mb=statistics.median(per_uav) if per_uav else float("nan"),
                )  # fmt: skip
        except CliError as exc:  # processes that did not start, or a bound exceeded
            row["mp_error"] = f"{type(exc).__name__}: {exc}"
    if row["mp_walls_s"]:
        row["mp_wall_s"] = statistics.median(row["mp_walls_s"])
        row["mp_flight_s"] = statistics.median(row["mp_flights_s"])
        row["mp_x_real_time"] = sim / row["mp_wall_s"]
        row["mp_flight_x_real_time"] = sim / row["mp_flight_s"]
    return row


def _parse_runtimes(text: str) -> tuple[str, ...]:
    from dcuav.common.runtime.process import CliError

    got = tuple(r.strip() for r in text.split(",") if r.strip())
    bad = [r for r in got if r not in RUNTIMES]
    if bad or not got:
        raise CliError(f"--runtimes takes {','.join(RUNTIMES)} (comma-separated), got {text!r}")
    return got


def _fmt_phases(row: dict) -> str:
    ph, wall = row["phases_s"], row["wall_s"]
    return " ".join(f"{100 * ph[k] / wall:>7.0f}%" for k in ph) + (
        f" {100 * (wall - sum(ph.values())) / wall:>7.0f}%"
    )


def run_bench(args) -> int:
    from dcuav.common.runtime.process import CliError

    if args.repeats < 1:
        raise CliError(f"--repeats must be >= 1, got {args.repeats}")
    if not args.memory_period > 0:
        raise CliError(f"--memory-period must be > 0, got {args.memory_period}")
    runtimes = _parse_runtimes(args.runtimes)
    if "inprocess" not in runtimes:
        raise CliError("--runtimes: the in-process run is the reference of every other: keep it")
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
        r = rows[-1]
        if "multiprocess" in runtimes and n <= args.multiprocess_upto:
            r.update(
                bench_multiprocess(
                    n, reps, args.seed, r["summary"],
                    memory_period_s=None if args.no_memory else args.memory_period,
                )
            )  # fmt: skip
        if not args.json:
            mp = ""
            if "mp_wall_s" in r:
                mp = f", multiprocess {r['mp_x_real_time']:.2f} (flight "
                mp += f"{r['mp_flight_x_real_time']:.2f}) {r['mp_error']}"
            print(f"  {n} UAVs: {r['x_real_time']:.2f} x real time ({r['repeats']} runs){mp}",
                  flush=True)  # fmt: skip
    for r in rows:
        del r["summary"]
    exponent = fit_exponent([r["uavs"] for r in rows], [r["wall_per_sim_s"] for r in rows])
    mp_rows = [r for r in rows if "mp_wall_s" in r and math.isfinite(r["mp_flight_s"])]
    mp_exponent = fit_exponent(
        [r["uavs"] for r in mp_rows], [r["mp_flight_s"] / r["sim_time_s"] for r in mp_rows]
    )
    mem_rows = [r for r in mp_rows if math.isfinite(r["peak_pss_mb"])]
    fixed_mb, per_uav_mb = fit_line([r["uavs"] for r in mem_rows],
                                    [r["peak_pss_mb"] for r in mem_rows])  # fmt: skip
    fits = {
        "exponent": exponent,
        "multiprocess_flight_exponent": mp_exponent,
        "pss_fixed_mb": fixed_mb,
        "pss_per_uav_mb": per_uav_mb,
    }
    if args.json:
        print(json.dumps({"rows": rows, **fits}, indent=1))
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
    print("load average (1 min) when each size started: "
          + ", ".join(f"{r['uavs']}: {r['load_avg']:.1f}" for r in rows))  # fmt: skip
    print("planner: the UAVs' planner's share of the wall time; ref s: one run without the broad "
          "phase (the whole world for each check), the same summary")  # fmt: skip
    print("where the in-process wall time goes (medians, share of the wall time; turns: the "
          "UAVs' agents and planner):")  # fmt: skip
    print(f"{'uavs':>5} " + " ".join(f"{k:>8}" for k in rows[0]["phases_s"]) + f" {'other':>8}")
    for r in rows:
        print(f"{r['uavs']:>5} {_fmt_phases(r)}")
    if mp_rows or any(r.get("mp_error") for r in rows):
        print(
            f"multiprocess lockstep (a process per UAV, forked; no logger), medians of the same "
            f"runs per size; memory: one more run sampled every {args.memory_period:g} s"
        )
        print(
            f"{'uavs':>5} {'obst':>5} {'sim s':>6} {'run s':>7} {'x real':>7} {'flight s':>8} "
            f"{'x real':>7} {'procs':>5} {'PSS MB':>7} {'RSS MB':>7} {'GCU MB':>7} {'UAV MB':>7}"
        )
        for r in rows:
            if "mp_wall_s" not in r:
                continue
            if r["mp_error"] and not r["mp_walls_s"]:
                print(f"{r['uavs']:>5} {r['obstacles']:>5} {r['sim_time_s']:>6.0f}  not run: "
                      f"{r['mp_error']}")  # fmt: skip
                continue
            print(
                f"{r['uavs']:>5} {r['obstacles']:>5} {r['sim_time_s']:>6.0f} "
                f"{r['mp_wall_s']:>7.2f} {r['mp_x_real_time']:>7.2f} {r['mp_flight_s']:>8.2f} "
                f"{r['mp_flight_x_real_time']:>7.2f} {r['processes']:>5} "
                f"{r['peak_pss_mb']:>7.0f} {r['peak_rss_mb']:>7.0f} {r['gcu_pss_mb']:>7.1f} "
                f"{r['uav_pss_mb']:>7.1f}" + (f"  ({r['mp_error']})" if r["mp_error"] else "")
            )
        print(
            "run s: run_multiprocess from this process (start-up, joining, flight, summary, "
            "exit); flight s: the GCU's ticks; every run's summary is the in-process one"
        )
        print(f"flight time per simulated second ~ UAVs^{mp_exponent:.2f}; peak PSS ~ "
              f"{fixed_mb:.0f} MB + {per_uav_mb:.1f} MB per UAV (least squares over the sizes); "
              "UAV MB: the median of the UAV processes' peak PSS")  # fmt: skip
    for r in rows:
        if "profile" in r:
            print(f"profile of one run of {r['uavs']} UAVs (cumulative):\n{r['profile']}")
    return 0


def register_bench(sub) -> None:
    p = sub.add_parser(
        "fleet",
        help="one GCU, many UAVs: x real time per fleet size in-process and as processes, "
        "memory per UAV, where the time goes, the scaling exponents",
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
    p.add_argument(
        "--runtimes", default=",".join(RUNTIMES),
        help="comma-separated: inprocess,multiprocess (default both; multiprocess for sizes "
        "up to --multiprocess-upto)",
    )  # fmt: skip
    p.add_argument(
        "--multiprocess-upto", type=int, default=MULTIPROCESS_UPTO, metavar="N",
        help=f"multiprocess runs for sizes up to N (default {MULTIPROCESS_UPTO})",
    )  # fmt: skip
    p.add_argument(
        "--memory-period", type=float, default=MEMORY_PERIOD_S, metavar="S",
        help=f"sample the processes' memory every S s (default {MEMORY_PERIOD_S:g})",
    )  # fmt: skip
    p.add_argument("--no-memory", action="store_true", help="no memory-sampled multiprocess run")
    p.add_argument("--profile", action="store_true", help="cProfile the largest size's first run")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run_bench)
