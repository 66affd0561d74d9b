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

Conditions (`CONDITIONS`, `--conditions`): the same plans flown five ways, one factor at a
time: "calm" (no wind, the true model = the planner's), "mean" (the mean wind only), "gusts"
(the gusts only, mean 0), "model" (+10 % mass and inertia and the drag, no wind) and "issue"
(all of them: the table above); the wind pushes only through the drag, so "mean" and "gusts"
carry the drag too (without it they would be "calm"); reported side by side (max and median
tracking error, saturation, goals). Step size (`--dts`): the same flights planned at finer
steps (dt = 0.5, 0.25 s, steps scaled to keep the 10 s per leg), flown "calm" and "issue":
what the dt = 1 s forward-Euler plans cost in tracking error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dcuav.uav.plant import PlantSpec

CASE1 = ((5.0, 7.0, 2.0), (10.0, 33.0, 45.0))  # SPEC section 5
CASE2_GOALS = ((6.0, 13.0, 20.0), (9.0, 20.0, 25.0), (10.0, 33.0, 45.0))
BOX_M = 50.0
ISSUE_WIND = {"mean_mps": (1.0, -0.5, 0.0), "gust_std_mps": 0.6, "gust_time_s": 2.0}
ISSUE_PLANT = {"mass_error": 0.1, "inertia_error": 0.1, "drag_n_per_mps": 0.1}
CALM_WIND = {"mean_mps": (0.0, 0.0, 0.0), "gust_std_mps": 0.0, "gust_time_s": 2.0}
CALM_PLANT = {"mass_error": 0.0, "inertia_error": 0.0, "drag_n_per_mps": 0.0}
# The wind acts on the body only through the drag on the air-relative velocity: the wind
# conditions carry issue 16's drag (without it they would fly exactly as "calm").
DRAG_ONLY = dict(CALM_PLANT, drag_n_per_mps=ISSUE_PLANT["drag_n_per_mps"])
CONDITIONS = {  # name: (plant errors, wind): one of issue 16's factors at a time, then all
    "calm": (CALM_PLANT, CALM_WIND),
    "mean": (DRAG_ONLY, dict(CALM_WIND, mean_mps=ISSUE_WIND["mean_mps"])),
    "gusts": (DRAG_ONLY, dict(CALM_WIND, gust_std_mps=ISSUE_WIND["gust_std_mps"])),
    "model": (ISSUE_PLANT, CALM_WIND),
    "issue": (ISSUE_PLANT, ISSUE_WIND),
}
DT_CONDITIONS = ("calm", "issue")  # the step-size table's
DTS = (1.0, 0.5, 0.25)
HORIZON_S = 10.0  # steps x dt of each leg, kept when dt changes


def condition_spec(name: str, rate_hz: float, wind_seed: int) -> PlantSpec:
    """The rigid-body `PlantSpec` of condition `name` (`CONDITIONS`)."""
    from dcuav.uav.plant import PlantSpec, WindSpec

    errors, wind = CONDITIONS[name]
    return PlantSpec(
        "rigid_body", rate_hz=rate_hz, **errors, wind=WindSpec(**wind, seed=int(wind_seed))
    )


def steps_for(dt: float) -> int:
    """Plan steps of a leg at step `dt` (HORIZON_S kept); dt must divide it."""
    steps = HORIZON_S / dt if np.isfinite(dt) and dt > 0 else float("nan")
    if not (np.isfinite(steps) and steps >= 1 and abs(steps - round(steps)) < 1e-9):
        raise ValueError(f"dt must divide {HORIZON_S:g} s, got {dt!r}")
    return int(round(steps))


def parse_list(text: str, allowed=None, kind=str) -> tuple:
    """A comma-separated option: its items (stripped, empty ones dropped), each in `allowed`."""
    items = tuple(kind(v.strip()) for v in text.split(",") if v.strip())
    if allowed is not None:
        bad = [v for v in items if v not in allowed]
        if bad:
            raise ValueError(f"{bad[0]!r} is not one of {list(allowed)}")
    return items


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
    reference: str = "smoothed", progress=True, conditions=tuple(CONDITIONS), dts=DTS,
) -> dict:  # fmt: skip
    """Fly every problem in every condition (and, for the step-size table, planned at every
    dt of `dts` in `DT_CONDITIONS`); a JSON-ready dict with `records` and the summaries."""
    if progress is True:
        progress = sys.stderr
    from dcuav.uav.planner import compile_kernels
    from dcuav.uav.plant import TrackingGains

    compile_kernels()
    steps, dt, params = 10, 1.0, "paper"
    problems = [("case1", "case1", CASE1[0], (CASE1[1],), seed),
                ("case2", "case2", CASE1[0], CASE2_GOALS, seed)]  # fmt: skip
    for i in range(count):
        start, goal = random_pair(seed + i)
        problems.append(("random", f"seed{seed + i}", start, (goal,), seed + i))
    gains = TrackingGains()
    dts = tuple(dict.fromkeys(float(d) for d in dts))
    plans = [(1.0, c) for c in conditions]
    plans += [(d, c) for d in dts if d != 1.0 for c in DT_CONDITIONS if c in conditions]
    by_dt = sorted({d for d, _ in plans}, reverse=True)
    records = []
    for j, (set_name, label, start, goals, wind_seed) in enumerate(problems):
        if progress:
            print(f"bench tracking: {j + 1}/{len(problems)} ({label})", file=progress)
        for plan_dt in by_dt:
            n = steps if plan_dt == 1.0 else steps_for(plan_dt)
            X, U, solve_s, legs, converged = _route(start, goals, n, plan_dt, params)
            for cond in [c for d, c in plans if d == plan_dt]:
                spec = condition_spec(cond, rate_hz, wind_seed)
                rec = _fly(X, U, plan_dt, spec, settle_s, reference, gains)
                records.append({
                    "set": set_name, "problem": label, "condition": cond, "dt": plan_dt,
                    "steps": n, "goals": [list(map(float, g)) for g in goals],
                    "start": list(map(float, start)), "planner_converged": converged,
                    **rec, "planner_solve_s": solve_s / legs,
                })  # fmt: skip
    issue = [r for r in records if r["condition"] == "issue" and r["dt"] == 1.0]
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
            "conditions": {
                c: {"plant": CONDITIONS[c][0], "wind": CONDITIONS[c][1]} for c in conditions
            },
            "dts": list(by_dt),
            "dt_conditions": [c for c in DT_CONDITIONS if c in conditions],
        },  # fmt: skip
        "summary": _summarise(issue),
        "conditions": [
            dict(row, condition=c)
            for c in conditions
            for row in _summarise([r for r in records if r["condition"] == c and r["dt"] == 1.0])
        ],
        "steps": [
            dict(row, condition=c, dt=d)
            for c in DT_CONDITIONS
            for d in by_dt
            for row in _summarise([r for r in records if r["condition"] == c and r["dt"] == d])
        ],
        "records": records,
    }


def _fly(X, U, dt, spec, settle_s, reference, gains) -> dict:
    """One flight's record (the plan's states X and controls U at step dt, with `spec`)."""
    from dcuav.uav.plant import RIGID_GOAL_TOLERANCE_M, fly_plan, rounding_bound_m

    t0 = time.perf_counter()
    f = fly_plan(X, U, dt, spec, settle_s=settle_s, reference=reference, gains=gains)
    wall = time.perf_counter() - t0
    bound = rounding_bound_m(X, dt, gains.smoothing_s) if reference == "smoothed" else 0.0
    return {
        "max_error_m": f.max_tracking_error_m, "median_error_m": f.median_tracking_error_m,
        "rounding_bound_m": bound, "goal_error_m": f.goal_error_m,
        "final_speed_mps": f.final_speed_mps,
        "reached": f.reached(RIGID_GOAL_TOLERANCE_M),
        "saturated_steps": f.saturated_steps, "control_steps": f.control_steps,
        "sim_time_s": f.duration_s, "plant_wall_s": wall,
        "plant_wall_per_sim_s": wall / f.duration_s,
    }  # fmt: skip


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
            "planner_converged": sum(r["planner_converged"] for r in sel),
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
    if not report["summary"]:
        lines = []
    else:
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
    if report.get("conditions"):
        lines += ["", *format_conditions(report)]
    if len(s.get("dts", ())) > 1 and report.get("steps"):
        lines += ["", *format_steps(report)]
    return "\n".join(lines)


def _cond_name(name: str) -> str:
    return {
        "calm": "no wind",
        "mean": "mean wind only",
        "gusts": "gusts only",
        "model": "model error only",
        "issue": "all (issue 16)",
    }[name]


def format_conditions(report: dict) -> list[str]:
    """The conditions side by side: one column per condition, per set its max error (max /
    median / p95 over flights), its median error (median over flights) and saturation."""
    conds = report["settings"]["conditions"]
    rows = {(r["set"], r["condition"]): r for r in report["conditions"]}
    sets = list(dict.fromkeys(r["set"] for r in report["conditions"]))
    lines = [
        "| set | quantity | " + " | ".join(_cond_name(c) for c in conds) + " |",
        "|---|---|" + "---:|" * len(conds),
    ]
    quantities = (
        ("max err: max / median / p95 (m)", lambda r: f"{r['max_error_max_m']:.3f} / "
         f"{r['max_error_median_m']:.3f} / {r['max_error_p95_m']:.3f}"),
        ("median err, median (m)", lambda r: f"{r['median_error_median_m']:.3f}"),
        ("saturated steps", lambda r: f"{100 * r['saturation_fraction']:.2f} %"),
        ("goal err max (m), reached", lambda r: f"{r['goal_error_max_m']:.3f}, "
         f"{r['reached']}/{r['flights']}"),
    )  # fmt: skip
    for name in sets:
        n = rows[(name, next(iter(conds)))]["flights"]
        for q, (label, cell) in enumerate(quantities):
            head = f"{name} ({n})" if q == 0 else ""
            lines.append(
                f"| {head} | {label} | " + " | ".join(cell(rows[(name, c)]) for c in conds) + " |"
            )
    wind, plant = ISSUE_WIND, ISSUE_PLANT
    lines += [
        "",
        f"Each condition one of issue 16's factors alone: mean wind {list(wind['mean_mps'])} m/s; "
        f"gusts {wind['gust_std_mps']} m/s std, {wind['gust_time_s']} s (Gauss-Markov, mean 0); "
        f"model error mass and inertia +{100 * plant['mass_error']:g} % and drag "
        f"{plant['drag_n_per_mps']} N/(m/s); all: every one of them. The wind pushes only "
        "through the drag: both wind columns carry the drag too (the true mass and inertia the "
        "planner's). The same plans (N = 10, dt = 1 s) in every column; (n) flights per set.",
    ]
    return lines


def format_steps(report: dict) -> list[str]:
    """The step-size table: the same flights planned at each dt (10 s per leg)."""
    s = report["settings"]
    lines = [
        "| condition | dt (s) | steps / leg | flights | planner converged | rounding bound max (m) "
        "| max err: max / median / p95 (m) | median err, median (m) | saturated steps "
        "| goal err max (m) | planner solve / plan (ms) |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["steps"]:
        if r["set"] != "all":
            continue
        lines.append(
            f"| {_cond_name(r['condition'])} | {r['dt']:g} | {steps_for(r['dt'])} | {r['flights']} "
            f"| {r['planner_converged']}/{r['flights']} | {r['rounding_bound_max_m']:.3f} "
            f"| {r['max_error_max_m']:.3f} / {r['max_error_median_m']:.3f} / "
            f"{r['max_error_p95_m']:.3f} | {r['median_error_median_m']:.3f} "
            f"| {100 * r['saturation_fraction']:.2f} % | {r['goal_error_max_m']:.3f} "
            f"| {1e3 * r['planner_solve_s_median']:.1f} |"
        )
    lines += [
        "",
        "The same start/goal pairs (all: Case 1, Case 2 and the random set) planned with "
        "forward Euler at dt = " + ", ".join(f"{d:g}" for d in s["dts"]) + " s, steps "
        f"scaled to keep {HORIZON_S:g} s per leg, the reference's corner rounding min(0.5, "
        "dt / 2) s; flown as above.",
    ]
    return lines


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
    try:
        conditions = parse_list(args.conditions, CONDITIONS)
        dts = parse_list(args.dts, kind=float)
        for d in dts:
            steps_for(d)
    except ValueError as e:
        raise CliError(f"--conditions / --dts: {e}") from None
    if not conditions:
        raise CliError("--conditions must name at least one of " + ", ".join(CONDITIONS))
    report = run(
        count=args.count, seed=args.seed, rate_hz=args.rate, settle_s=args.settle,
        reference=args.reference, conditions=conditions, dts=(1.0, *dts),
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
    p.add_argument(
        "--conditions", default=",".join(CONDITIONS),
        help="comma-separated, of " + ", ".join(CONDITIONS) + " (all; see the docs)",
    )  # fmt: skip
    p.add_argument(
        "--dts", default=",".join(f"{d:g}" for d in DTS if d != 1.0),
        help="finer plan steps in s for the step-size table, dividing 10 (0.5,0.25; '' for none)",
    )  # fmt: skip
    p.add_argument("--out", help="also write every record and the summary as JSON here")
    p.set_defaults(func=_cmd_tracking)
