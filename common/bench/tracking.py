"""`dcuav bench tracking`: plans flown by the rigid-body plant (`dcuav.uav.plant`) in the wind.

Case 1, the paper's Case 2 route (T_d1, T_d2, T_d) and `--count` seeded random start/goal pairs
(uniform in a 50 m box, as `dcuav bench planner`'s random set: pair i of seed S is
`random_pair(S + i)`), each planned by the DC planner (N = 10, dt = 1 s, params "paper") and
flown, in issue 16's wind (mean [1, -0.5, 0] m/s, gusts 0.6 m/s with a 2 s correlation time,
+10 % mass and inertia, 0.1 N/(m/s) drag; the wind seed is the pair's), with the plant at
`--rate` Hz and the settle time after each plan's end.

Reported per set: the max, median and p95 over flights of each flight's max tracking error
(distance from the true position to the plan's segments at the same time: what the GCU
approved), the median over flights of each flight's median error, the rounding bound of the
reference (its closed-form share of the error), the goal error at the end and how many flights
ended at rest within issue 16's 0.3 m, the saturated fraction of control steps, and the
plant's wall time per simulated second against the planner's solve time per plan (medians,
same run). `--reference polygon` flies the segments with the plan's controls held instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

CASE1 = ((5.0, 7.0, 2.0), (10.0, 33.0, 45.0))  # SPEC section 5
CASE2_GOALS = ((6.0, 13.0, 20.0), (9.0, 20.0, 25.0), (10.0, 33.0, 45.0))
BOX_M = 50.0
ISSUE_WIND = {"mean_mps": (1.0, -0.5, 0.0), "gust_std_mps": 0.6, "gust_time_s": 2.0}
ISSUE_PLANT = {"mass_error": 0.1, "inertia_error": 0.1, "drag_n_per_mps": 0.1}


def random_pair(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Start and goal (3,) uniform in the 50 m box (the recipe of `dcuav.uav.reference`)."""
    unit = np.random.default_rng(seed).uniform(0.0, 1.0, size=(2, 3))
    return BOX_M * unit[0], BOX_M * unit[1]


def _route(start, goals, steps: int, dt: float, params: str):
    """Plans through `goals` from `start` at rest, legs joined; (states, controls, solve_s)."""
    from dcuav.uav.planner import plan

    x = np.zeros(12)
    x[0:3] = start
    states, controls, solve = [x[None]], [], 0.0
    converged = True
    for goal in goals:
        r = plan(x, goal, steps=steps, dt=dt, params=params)
        states.append(r.states[1:])
        controls.append(r.controls)
        solve += r.solve_time_s
        converged &= bool(r.converged)
        x = r.states[-1]
    return np.vstack(states), np.vstack(controls), solve, len(goals), converged


def run(
    *, count: int = 50, seed: int = 0, rate_hz: float = 100.0, settle_s: float = 3.0,
    reference: str = "smoothed", progress=True,
) -> dict:  # fmt: skip
    """Fly every problem; a JSON-ready dict with `records` and `summary`."""
    if progress is True:
        progress = sys.stderr
    from dcuav.common.domain.model import get_params
    from dcuav.uav.planner import compile_kernels
    from dcuav.uav.plant import (
        RIGID_GOAL_TOLERANCE_M,
        PlantSpec,
        TrackingGains,
        WindSpec,
        build_reference,
        fly_plan,
    )

    compile_kernels()
    steps, dt, params = 10, 1.0, "paper"
    problems = [("case1", "case1", CASE1[0], (CASE1[1],), seed),
                ("case2", "case2", CASE1[0], CASE2_GOALS, seed)]  # fmt: skip
    for i in range(count):
        start, goal = random_pair(seed + i)
        problems.append(("random", f"seed{seed + i}", start, (goal,), seed + i))
    gains = TrackingGains()
    records = []
    for j, (set_name, label, start, goals, wind_seed) in enumerate(problems):
        if progress:
            print(f"bench tracking: {j + 1}/{len(problems)} ({label})", file=progress)
        X, U, solve_s, legs, converged = _route(start, goals, steps, dt, params)
        spec = PlantSpec(
            "rigid_body", rate_hz=rate_hz, **ISSUE_PLANT,
            wind=WindSpec(**ISSUE_WIND, seed=int(wind_seed)),
        )  # fmt: skip
        t0 = time.perf_counter()
        f = fly_plan(X, U, dt, spec, settle_s=settle_s, reference=reference, gains=gains)
        wall = time.perf_counter() - t0
        bound = build_reference(
            X, U, dt, 0.0, f.times_s[:1], get_params(params), kind=reference,
            smoothing_s=gains.smoothing_s,
        ).rounding_bound_m  # fmt: skip
        records.append({
            "set": set_name, "problem": label, "goals": [list(map(float, g)) for g in goals],
            "start": list(map(float, start)), "planner_converged": converged,
            "max_error_m": f.max_tracking_error_m, "median_error_m": f.median_tracking_error_m,
            "rounding_bound_m": bound, "goal_error_m": f.goal_error_m,
            "final_speed_mps": f.final_speed_mps,
            "reached": f.reached(RIGID_GOAL_TOLERANCE_M),
            "saturated_steps": f.saturated_steps, "control_steps": f.control_steps,
            "sim_time_s": f.duration_s, "plant_wall_s": wall,
            "plant_wall_per_sim_s": wall / f.duration_s, "planner_solve_s": solve_s / legs,
        })  # fmt: skip
    return {
        "benchmark": "tracking",
        "settings": {
            "count": count,
            "seed": seed,
            "rate_hz": rate_hz,
            "settle_s": settle_s,
            "reference": reference,
            "steps": steps,
            "dt": dt,
            "params": params,
            "wind": ISSUE_WIND,
            "plant": ISSUE_PLANT,
            "gains": dataclasses.asdict(gains),
        },  # fmt: skip
        "summary": _summarise(records),
        "records": records,
    }


def _summarise(records: list[dict]) -> list[dict]:
    rows = []
    for name in ("case1", "case2", "random", "all"):
        sel = [r for r in records if name in ("all", r["set"])]
        if not sel:
            continue
        mx = [r["max_error_m"] for r in sel]
        rows.append({
            "set": name, "flights": len(sel),
            "max_error_max_m": max(mx), "max_error_median_m": statistics.median(mx),
            "max_error_p95_m": float(np.percentile(mx, 95)),
            "median_error_median_m": statistics.median(r["median_error_m"] for r in sel),
            "rounding_bound_max_m": max(r["rounding_bound_m"] for r in sel),
            "excess_over_bound_max_m": max(r["max_error_m"] - r["rounding_bound_m"] for r in sel),
            "goal_error_max_m": max(r["goal_error_m"] for r in sel),
            "reached": sum(r["reached"] for r in sel),
            "saturation_fraction": sum(r["saturated_steps"] for r in sel)
            / sum(r["control_steps"] for r in sel),
            "plant_wall_per_sim_s_median": statistics.median(
                r["plant_wall_per_sim_s"] for r in sel
            ),
            "planner_solve_s_median": statistics.median(r["planner_solve_s"] for r in sel),
        })  # fmt: skip
    return rows


def format_report(report: dict) -> str:
    s = report["settings"]
    lines = [
        "| set | flights | max err: max / median / p95 (m) | median err (m) | rounding bound "
        "max (m) | max err - bound, max (m) | goal err max (m) | reached (<= 0.3 m, at rest) "
        "| saturated steps | plant wall / sim s (ms) | planner solve / plan (ms) | ratio |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["summary"]:
        ratio = r["plant_wall_per_sim_s_median"] / r["planner_solve_s_median"]
        lines.append(
            f"| {r['set']} | {r['flights']} | {r['max_error_max_m']:.3f} / "
            f"{r['max_error_median_m']:.3f} / {r['max_error_p95_m']:.3f} "
            f"| {r['median_error_median_m']:.3f} | {r['rounding_bound_max_m']:.3f} "
            f"| {r['excess_over_bound_max_m']:+.3f} | {r['goal_error_max_m']:.3f} "
            f"| {r['reached']}/{r['flights']} | {100 * r['saturation_fraction']:.2f} % "
            f"| {1e3 * r['plant_wall_per_sim_s_median']:.1f} "
            f"| {1e3 * r['planner_solve_s_median']:.1f} | {ratio:.2f} |"
        )
    lines.append("")
    lines.append(
        f"Plant {s['rate_hz']:g} Hz (RK4), reference {s['reference']!r}, settle "
        f"{s['settle_s']:g} s; wind mean {list(s['wind']['mean_mps'])} m/s, gusts "
        f"{s['wind']['gust_std_mps']} m/s (Gauss-Markov, {s['wind']['gust_time_s']} s), mass and "
        f"inertia +{100 * s['plant']['mass_error']:g} %, drag {s['plant']['drag_n_per_mps']} "
        f"N/(m/s); plans N = {s['steps']}, dt = {s['dt']} s, params {s['params']!r}; random "
        f"pairs seeds {s['seed']}..{s['seed'] + s['count'] - 1} in a {BOX_M:g} m box. ratio = "
        "plant wall time per simulated second / planner solve time per plan (medians)."
    )
    return "\n".join(lines)


def _cmd_tracking(args: argparse.Namespace) -> int:
    from dcuav.common.runtime.process import CliError
    from dcuav.uav.plant import MIN_RATE_HZ, REFERENCES

    if args.count < 0:
        raise CliError(f"--count must be >= 0, got {args.count}")
    if not (np.isfinite(args.rate) and args.rate >= MIN_RATE_HZ):
        raise CliError(f"--rate must be >= {MIN_RATE_HZ:g} Hz, got {args.rate}")
    if not (np.isfinite(args.settle) and args.settle >= 0):
        raise CliError(f"--settle must be >= 0 s, got {args.settle}")
    if args.reference not in REFERENCES:
        raise CliError(f"--reference must be one of {REFERENCES}, got {args.reference!r}")
    report = run(
        count=args.count, seed=args.seed, rate_hz=args.rate, settle_s=args.settle,
        reference=args.reference,
    )  # fmt: skip
    print(format_report(report))
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1) + "\n")
        print(f"records written to {path}", file=sys.stderr)
    return 0


def register_bench(sub) -> None:
    p = sub.add_parser(
        "tracking",
        help="plans flown by the rigid-body plant in issue 16's wind: the plan-versus-flight gap",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--count", type=int, default=50, help="random start/goal pairs (50)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first pair (0)")
    p.add_argument("--rate", type=float, default=100.0, help="plant rate in Hz (100, >= 50)")
    p.add_argument("--settle", type=float, default=3.0, help="hold after each plan, s (3)")
    p.add_argument(
        "--reference", default="smoothed", help="smoothed (default) or polygon (see the docs)"
    )
    p.add_argument("--out", help="also write every record and the summary as JSON here")
    p.set_defaults(func=_cmd_tracking)
