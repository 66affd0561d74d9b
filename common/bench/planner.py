"""`dcuav bench planner`: the DC planner against CasADi's IPOPT and FATROP, timed in the same run.

For each set (N, dt) (default N = 10, 20, 50 at dt = 1 s, the paper's, and N = 200 at dt = 0.05 s)
it plans Case 1 and a seeded random set of start/goal pairs (`dcuav.uav.reference.random_pair`,
a 50 m box for horizons N dt of 10 s and more) with

- the DC planner's default coordinator ``newton``,
- the paper's ``gradient`` coordinator, slow: a bounded iteration budget (``--gradient-iter``)
  and one timed run per problem; its KKT residual at stop is reported,
- two references on the same transcription (forward Euler, p_N = goal, minimise J1), each
  solver built once per set (its build time is reported apart and not counted), cold start from
  the same straight-line guess: CasADi SX + IPOPT (`dcuav.uav.reference.ReferenceSolver`) and
  CasADi SX + FATROP, the structure-exploiting interior point (`FatropSolver`, structure
  detection ``auto``). A FATROP solve that stops short of its tolerance (its return status 1,
  seen on this problem at a J1 within ~1e-11 of IPOPT's) is counted as not converged and named
  below the table; its time counts like any other.

Replanning, apart from the cold starts above (`--replan-scenes`, `--no-replans`): the same
problems planned again as a UAV replans, each from its warm start
(`dcuav.uav.planner.WarmStart`) and, in the same run and interleaved, from the straight line:

- ``retry`` (every set): from state 1 of the converged cold plan (the next tick) to the same
  goal, the guess the rest of that plan then at rest at the goal (`WarmStart.shifted`);
- ``new goal`` (every set): from the same start to the goal moved by 10 % of the distance in a
  seeded random direction (another intermediate goal), the guess the cold plan with its end
  moved (`WarmStart.moved`);
- ``scenarios`` (N = 10, dt = 1 s, the shipped scenes' setting): every planner call the UAV
  agents warm-started in runs of the shipped kinematic-plant scenarios and of
  `--replan-scenes` avoidance scenes (`dcuav bench avoidance`'s, plain and maneuvering), with
  the guess the agent chose (`dcuav.uav.agent`: ``same``, ``moved``, ``shifted``).

Methods there: newton cold and warm, FATROP cold, IPOPT cold (the J1 reference). FATROP from
the same primal guess (`FatropSolver.solve(..., guess=)`) is not timed: on the retry of seed 0
at N = 10 it did not return. The warm rows' ratio is to the
cold newton and to the cold FATROP median on the same problems.

The DC planner's compiled kernels are likewise made ready (loaded from numba's cache, or
compiled) before anything is timed, and that time is reported apart.

Matched tolerances: IPOPT's and FATROP's ``tol`` (their scaled NLP error; IPOPT's constraint,
dual and complementarity tolerances too) are set to the Newton coordinator's own ``tol``
(max-abs KKT residual), whatever that is; they are printed. Methods are interleaved problem by
problem so that load from other processes hits them alike. The output is a Markdown table
(paste it in the docs); per-problem records go to ``--json PATH``. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import collections
import json
import platform
import statistics
import sys
import time

import numpy as np

from dcuav.common.bench import median_time_s

METHODS = ("newton", "gradient", "ipopt", "fatrop")
REFERENCES = ("ipopt", "fatrop")
DEFAULT_STEPS = "10,20,50,200:0.05"  # N at --dt (1 s), N:dt: N = 200 at 0.05 s, a 10 s horizon
DEFAULT_SETS = ((10, 1.0), (20, 1.0), (50, 1.0), (200, 0.05))  # (N, dt), parsed
TARGET_RATIO = 0.5  # issue 17: newton median <= 0.5 x FATROP's at N = 10, 50 and 200 ...
TARGET_STEPS = (10, 50, 200)  # ... on the same optimum, in at most FATROP's iterations
SAME_OPTIMUM_RTOL = 1e-6  # J1 relative to IPOPT's (tests/test_planner_reference.py's J1_RTOL)


def register_bench(sub) -> None:
    parser = sub.add_parser(
        "planner",
        help="time the DC planner's coordinators against CasADi's IPOPT and FATROP",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per problem (20)")
    parser.add_argument("--count", type=int, default=20, help="random start/goal pairs (20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first random pair (0)")
    parser.add_argument(
        "--steps",
        default=DEFAULT_STEPS,
        help=f"sets N or N:dt, comma-separated ({DEFAULT_STEPS}); N alone takes --dt",
    )
    parser.add_argument(
        "--dt", type=float, default=1.0, help="step in s of the sets without one (1.0, the paper's)"
    )
    parser.add_argument("--params", default="paper", help="parameter set (paper)")
    parser.add_argument(
        "--gradient-iter",
        type=int,
        default=1000,
        help="iteration budget of the gradient coordinator (1000); one timed run per problem",
    )
    parser.add_argument(
        "--gradient-count",
        type=int,
        default=5,
        help="random pairs the gradient coordinator also runs, after Case 1 (5)",
    )
    parser.add_argument(
        "--replan-scenes",
        type=int,
        default=5,
        help="avoidance scenes (each plain and maneuvering) whose replans are timed (5)",
    )
    parser.add_argument(
        "--no-replans", action="store_true", help="time the cold starts only (no replan table)"
    )
    parser.add_argument("--json", metavar="PATH", help="write every record and the summary")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from dcuav.common.runtime.process import CliError

    try:
        sets = parse_sets(args.steps, args.dt)
    except ValueError:
        raise CliError(
            f"--steps must be N or N:dt items separated by commas, got {args.steps!r}"
        ) from None
    for name, value, low in (
        ("--repeats", args.repeats, 1),
        ("--count", args.count, 0),
        ("--gradient-iter", args.gradient_iter, 1),
        ("--gradient-count", args.gradient_count, 0),
        ("--replan-scenes", args.replan_scenes, 0),
    ):
        if value < low:
            raise CliError(f"{name} must be >= {low}, got {value}")
    if any(n < 1 for n, _ in sets):
        raise CliError(f"--steps must all be >= 1, got {args.steps!r}")
    if not (np.isfinite(args.dt) and args.dt > 0):
        raise CliError(f"--dt must be finite and > 0, got {args.dt}")
    if not all(np.isfinite(dt) and dt > 0 for _, dt in sets):
        raise CliError(f"--steps: every dt must be finite and > 0, got {args.steps!r}")
    if len({n for n, _ in sets}) != len(sets):
        raise CliError(f"--steps: each N once, got {args.steps!r}")
    from dcuav.common.domain.model import PARAM_SETS

    if args.params not in PARAM_SETS:
        raise CliError(f"--params: unknown parameter set {args.params!r}")
    report = run(
        sets=sets,
        params=args.params,
        repeats=args.repeats,
        count=args.count,
        seed=args.seed,
        gradient_iter=args.gradient_iter,
        gradient_count=args.gradient_count,
        replans=not args.no_replans,
        replan_scenes=args.replan_scenes,
    )
    print(format_report(report))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=1)
        print(f"records written to {args.json}", file=sys.stderr)
    return 0


def parse_sets(text: str, dt: float) -> tuple[tuple[int, float], ...]:
    """``"10,50,200:0.05"`` -> ((10, dt), (50, dt), (200, 0.05)); ValueError if malformed."""
    out = []
    for item in str(text).split(","):
        n, sep, step = item.partition(":")
        out.append((int(n), float(step) if sep else float(dt)))
    return tuple(out)


def problems(count: int, seed: int, horizon_s: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Case 1 then `count` random pairs: (label, start (3,), goal (3,))."""
    from dcuav.uav.reference import CASE1_GOAL, CASE1_START, random_pair

    out = [("case1", np.array(CASE1_START), np.array(CASE1_GOAL))]
    for s in range(seed, seed + count):
        out.append((f"seed{s}", *random_pair(s, horizon_s)))
    return out


def _timed(fn, repeats: int):
    """(samples (s), last result) of `repeats` calls of fn()."""
    box = {}

    def call():
        box["result"] = fn()

    _, samples = median_time_s(call, repeats)
    return samples, box["result"]


def _measure(method, solver, coordinators, start, goal, N, dt, params, repeats) -> dict:
    """Time one method on one problem; its record (times, J1, convergence)."""
    from dcuav.uav.planner import plan

    if method in REFERENCES:
        samples, r = _timed(lambda: solver[method].solve(start, goal), repeats)
        return {
            "converged": r.success,
            "stop_reason": r.status,
            "iterations": r.iterations,
            "residual": None,  # IPOPT's own scaled test decides "converged"
            "J1": float(r.J1),
            "times_s": samples,
        }
    coord = coordinators[method]
    samples, r = _timed(
        lambda: plan(start, goal, steps=N, dt=dt, params=params, coordinator=coord),
        1 if method == "gradient" else repeats,
    )
    hist = np.asarray(r.residual_history)
    return {
        "converged": bool(r.converged),
        "stop_reason": r.stop_reason,
        "iterations": int(r.iterations),
        "residual": float(hist[-1]) if hist.size else None,
        "J1": float(r.J1),
        "times_s": samples,
    }


def run(
    *,
    sets=DEFAULT_SETS,
    params: str = "paper",
    repeats: int = 20,
    count: int = 20,
    seed: int = 0,
    gradient_iter: int = 1000,
    gradient_count: int = 5,
    progress=True,
    replans: bool = True,
    replan_scenes: int = 5,
) -> dict:
    """Run the benchmark; returns a JSON-ready dict with `records` and `summary`.

    progress: True for lines on the current sys.stderr, False for none, or a text stream."""
    if progress is True:
        progress = sys.stderr  # looked up now: a default bound at import outlives a redirect
    import casadi

    from dcuav.common.domain.model import get_params
    from dcuav.uav.planner import GradientCoordinator, NewtonCoordinator, compile_kernels
    from dcuav.uav.reference import box_side_m, fatrop_solver, reference_solver

    kernels_s = compile_kernels()  # the DC side of "solver built once": not timed below

    coordinators = {
        "newton": NewtonCoordinator(),
        "gradient": GradientCoordinator(max_iter=gradient_iter),
    }
    newton_tol = coordinators["newton"].tol
    records, builds = [], {name: {} for name in REFERENCES}
    for N, dt in sets:
        solver = {}
        for name, build in (("ipopt", reference_solver), ("fatrop", fatrop_solver)):
            t0 = time.perf_counter()
            solver[name] = build(N, float(dt), get_params(params), tol=newton_tol)
            builds[name][str(N)] = time.perf_counter() - t0
        probs = problems(count, seed, N * dt)
        for i, (label, start, goal) in enumerate(probs):
            if progress:
                print(f"bench planner: N={N} problem {i + 1}/{len(probs)} ({label})", file=progress)
            for method in METHODS:
                if method == "gradient" and i > gradient_count:  # problem 0 is Case 1
                    continue
                rec = _measure(method, solver, coordinators, start, goal, N, dt, params, repeats)
                rec |= {"steps": N, "dt": dt, "problem": label, "method": method}
                rec |= {"start": start.tolist(), "goal": goal.tolist()}
                records.append(rec)
    summary = _summarise(records, [N for N, _ in sets])
    replan_records = []
    if replans:
        items = []
        for N, dt in sets:
            items += synthetic_replans(N, float(dt), params, problems(count, seed, N * dt), seed)
        items += scenario_replans(replan_scenes, seed)
        replan_records = time_replans(items, repeats, newton_tol, progress)
    replan_summary = summarise_replans(replan_records)
    return {
        "benchmark": "planner",
        "settings": {
            "steps": [N for N, _ in sets],
            "dt": {str(N): dt for N, dt in sets},
            "params": params,
            "repeats": repeats,
            "count": count,
            "seed": seed,
            "gradient_iter": gradient_iter,
            "gradient_count": gradient_count,
            "box_m": {str(N): box_side_m(N * dt) for N, dt in sets},
            "newton_tol": newton_tol,
            "ipopt_tol": newton_tol,
            "fatrop_tol": newton_tol,
        },
        "environment": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "casadi": casadi.__version__,
            "machine": platform.machine(),
            "processor": platform.processor(),
        },
        "ipopt_build_s": builds["ipopt"],
        "fatrop_build_s": builds["fatrop"],
        "dc_kernels_s": kernels_s,
        "summary": summary,
        "records": records,
        "replans": {"scenes": replan_scenes if replans else 0, "enabled": bool(replans)},
        "replan_summary": replan_summary,
        "replan_records": replan_records,
    }


# FATROP from the same primal guess is not timed: on the retry replan of seed 0 (N = 10) it did
# not return (killed after minutes; its cold solve of the same problem takes 6 ms).
REPLAN_METHODS = ("newton cold", "newton warm", "fatrop cold", "ipopt cold")
NEW_GOAL_FRACTION = 0.1  # "new goal": the goal moved by this fraction of the start-goal distance


def synthetic_replans(N: int, dt: float, params: str, probs, seed: int) -> list[dict]:
    """The ``retry`` and ``new goal`` replans of each problem's converged cold plan (module
    docstring): dicts with set, kind, problem, start, goal (12,), N, dt, params, warm."""
    from dcuav.uav.planner import WarmStart, plan

    rng = np.random.default_rng([seed, N, 17])
    out = []
    for label, start, goal in probs:
        r = plan(start, goal, steps=N, dt=dt, params=params)
        direction = rng.normal(size=3)
        if not r.converged:
            continue
        base = {"set": "retry", "N": N, "dt": dt, "params": params, "problem": label}
        out.append(base | {"kind": "retry", "start": r.states[1], "goal": r.states[-1],
                           "warm": WarmStart.shifted(r, 1)})  # fmt: skip
        moved = np.array(goal, float) + NEW_GOAL_FRACTION * np.linalg.norm(
            np.subtract(goal, start)
        ) * direction / np.linalg.norm(direction)
        warm = WarmStart.of(r).moved(r.states[0], moved)
        out.append(base | {"set": "new goal", "kind": "moved", "start": r.states[0],
                           "goal": warm.states[-1], "warm": warm})  # fmt: skip
    return out


def scenario_replans(scenes: int, seed: int) -> list[dict]:
    """Every warm-started planner call of the UAV agents in in-process runs of the shipped
    kinematic scenarios and of `scenes` avoidance scenes (plain and maneuvering, `seed`)."""
    from dcuav.common.bench.avoidance import random_scene
    from dcuav.common.domain.scenario import Scenario, shipped
    from dcuav.gcu.sim import run_scenario
    from dcuav.uav.planner import plan

    out = []
    runs = [(name, Scenario.load(name)) for name in shipped()]
    runs = [(name, sc) for name, sc in runs if sc.plant.model == "kinematic"]
    for i in range(scenes):
        for maneuvering in (False, True):
            tag = "m" if maneuvering else ""
            runs.append((f"scene{i}{tag}", random_scene(seed, i, maneuvering=maneuvering)))
    for name, sc in runs:

        def recording(x, g, *, warm_start=None, name=name, **kw):
            r = plan(x, g, warm_start=warm_start, **kw)
            if warm_start is not None:
                out.append({"set": "scenarios", "kind": warm_start.source, "problem": name,
                            "N": kw["steps"], "dt": kw["dt"], "params": kw["params"],
                            "start": np.array(x, float), "goal": np.array(r.goal, float),
                            "warm": warm_start})  # fmt: skip
            return r

        run_scenario(sc, planner=recording)
    return out


def time_replans(items: list[dict], repeats: int, tol: float, progress) -> list[dict]:
    """Each replan by every method of `REPLAN_METHODS`, interleaved; one record each."""
    records = []
    for i, it in enumerate(items):
        if progress and (i % 20 == 0 or i == len(items) - 1):
            print(f"bench planner: replan {i + 1}/{len(items)} ({it['set']}, N={it['N']})",
                  file=progress)  # fmt: skip
        N, dt = it["N"], it["dt"]
        calls = _replan_calls(it, tol)
        for method, fn in calls.items():
            samples, r = _timed(fn, repeats)
            converged = bool(r.converged if method.startswith("newton") else r.success)
            records.append({
                "set": it["set"], "kind": it["kind"], "problem": it["problem"], "steps": N,
                "dt": dt, "method": method, "converged": converged,
                "iterations": int(r.iterations), "J1": float(r.J1), "times_s": samples,
                "initial_guess": getattr(r, "initial_guess", None), "index": i,
            })  # fmt: skip
    return records


def _replan_calls(it: dict, tol: float) -> dict:
    """The calls `time_replans` times for one replan, by method."""
    from dcuav.uav.planner import plan
    from dcuav.uav.reference import fatrop_solver, reference_solver

    N, dt, params, x, g, warm = (it[k] for k in ("N", "dt", "params", "start", "goal", "warm"))
    fatrop = fatrop_solver(N, dt, params, tol=tol)
    ipopt = reference_solver(N, dt, params, tol=tol)
    return {
        "newton cold": lambda: plan(x, g, steps=N, dt=dt, params=params),
        "newton warm": lambda: plan(x, g, steps=N, dt=dt, params=params, warm_start=warm),
        "fatrop cold": lambda: fatrop.solve(x, g),
        "ipopt cold": lambda: ipopt.solve(x, g),
    }


def summarise_replans(records: list[dict]) -> list[dict]:
    """One row per (set, N, method): medians over the set's replans; ratios of medians over the
    same replans to the cold newton and cold FATROP ones; J1 relative to IPOPT's."""
    rows = []
    keys = sorted({(r["set"], r["steps"], r["dt"]) for r in records},
                  key=lambda k: (k[0] != "scenarios", k[0], k[1]))  # fmt: skip
    for set_name, N, dt in keys:
        sel = [r for r in records if (r["set"], r["steps"]) == (set_name, N)]
        by = {m: {r["index"]: r for r in sel if r["method"] == m} for m in REPLAN_METHODS}
        base = {m: statistics.median(t for r in by[m].values() for t in r["times_s"])
                for m in ("newton cold", "fatrop cold")}  # fmt: skip
        for method in REPLAN_METHODS:
            rs = list(by[method].values())
            times = [t for r in rs for t in r["times_s"]]
            rel = [abs(r["J1"] - by["ipopt cold"][r["index"]]["J1"])
                   / abs(by["ipopt cold"][r["index"]]["J1"]) for r in rs]  # fmt: skip
            rows.append({
                "set": set_name, "steps": N, "dt": dt, "method": method, "problems": len(rs),
                "converged": sum(r["converged"] for r in rs),
                "iterations_median": statistics.median(r["iterations"] for r in rs),
                "median_s": statistics.median(times),
                "ratio_to_newton_cold": statistics.median(times) / base["newton cold"],
                "ratio_to_fatrop_cold": statistics.median(times) / base["fatrop cold"],
                "J1_rel_diff_max": max(rel),
                "fell_back": sum(r["initial_guess"] == "warm_then_straight_line" for r in rs),
                "kinds": dict(sorted(collections.Counter(r["kind"] for r in rs).items())),
            })  # fmt: skip
    return rows


def format_replans(report: dict) -> list[str]:
    """The replanning table and its legend (none when the replans were not timed)."""
    rows = report.get("replan_summary") or []
    if not rows:
        return []
    lines = [
        "",
        "Replanning (warm starts; cold rows on the same problems, the same run):",
        "",
        "| set | N | dt (s) | method | problems | converged | median iters | median (ms) "
        "| ratio to newton cold | ratio to FATROP cold | max J1 rel. diff |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['set']} | {row['steps']} | {row['dt']:g} | {row['method']} "
            f"| {row['problems']} | {row['converged']}/{row['problems']} "
            f"| {row['iterations_median']:g} | {1e3 * row['median_s']:.3f} "
            f"| {row['ratio_to_newton_cold']:.2f} | {row['ratio_to_fatrop_cold']:.2f} "
            f"| {row['J1_rel_diff_max']:.1e} |"
        )
    kinds = {}
    for row in rows:
        if row["set"] == "scenarios" and row["method"] == "newton warm":
            kinds = row["kinds"]
    fell = sum(r["fell_back"] for r in rows if r["method"] == "newton warm")
    lines += [
        "",
        "retry: from the cold plan's state 1 to its goal (guess: its rest, then at rest); new "
        f"goal: the goal moved by {NEW_GOAL_FRACTION:g} x the distance (guess: the plan, its end "
        "moved); scenarios: the agents' warm-started calls in the shipped kinematic scenarios "
        f"and {report['replans']['scenes']} avoidance scenes x 2 ("
        + ", ".join(f"{k}: {v}" for k, v in kinds.items())
        + f"). J1 difference relative to IPOPT's (cold). Warm solves that fell back to the "
        f"straight line: {fell}.",
    ]
    return lines


def _summarise(records: list[dict], steps) -> list[dict]:
    """One row per (set, N, method). Times: median and p95 of all timed runs of the set.

    Each ratio compares medians over the same problems (the gradient runs on a subset); the J1
    difference is relative to IPOPT's J1 on the same problem.
    """
    rows = []
    sets = (("case 1", lambda r: r["problem"] == "case1"),
            ("random", lambda r: r["problem"] != "case1"))  # fmt: skip
    for set_name, in_set in sets:
        for N in steps:
            ref = {name: {r["problem"]: r for r in records
                          if r["steps"] == N and r["method"] == name and in_set(r)}
                   for name in REFERENCES}  # fmt: skip
            if not ref["ipopt"]:
                continue
            for method in METHODS:
                sel = [r for r in records
                       if r["steps"] == N and r["method"] == method and in_set(r)]  # fmt: skip
                if not sel:
                    continue
                times = [t for r in sel for t in r["times_s"]]
                ratios = {}
                for name in REFERENCES:
                    if ref[name]:
                        ref_times = [t for r in sel for t in ref[name][r["problem"]]["times_s"]]
                        ratios[name] = statistics.median(times) / statistics.median(ref_times)
                ipopt = ref["ipopt"]
                rel = [abs(r["J1"] - ipopt[r["problem"]]["J1"]) / abs(ipopt[r["problem"]]["J1"])
                       for r in sel]  # fmt: skip
                residuals = [r["residual"] for r in sel if r["residual"] is not None]
                rows.append({
                    "set": set_name,
                    "steps": N,
                    "dt": sel[0]["dt"],
                    "method": method,
                    "problems": len(sel),
                    "converged": sum(r["converged"] for r in sel),
                    "iterations_median": statistics.median(r["iterations"] for r in sel),
                    "median_s": statistics.median(times),
                    "p95_s": float(np.percentile(times, 95)),
                    "ratio_to_ipopt": ratios["ipopt"],
                    "ratio_to_fatrop": ratios.get("fatrop"),
                    "J1_rel_diff_max": max(rel),
                    "residual_max": max(residuals) if residuals else None,
                    "failed": [f"{r['problem']} ({r['stop_reason']})"
                               for r in sel if not r["converged"]],
                })  # fmt: skip
    return rows


def _ratio(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def format_report(report: dict) -> str:
    """The summary as a Markdown table, with the settings and the target check below it."""
    s = report["settings"]
    lines = [
        "| set | N | dt (s) | method | converged | median iters | median (ms) | p95 (ms) "
        "| ratio to IPOPT | ratio to FATROP | max J1 rel. diff | max KKT residual at stop |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in report["summary"]:
        resid = "-" if row["residual_max"] is None else f"{row['residual_max']:.1e}"
        lines.append(
            f"| {row['set']} | {row['steps']} | {row['dt']:g} | {row['method']} "
            f"| {row['converged']}/{row['problems']} | {row['iterations_median']:g} "
            f"| {1e3 * row['median_s']:.2f} | {1e3 * row['p95_s']:.2f} "
            f"| {_ratio(row['ratio_to_ipopt'])} | {_ratio(row['ratio_to_fatrop'])} "
            f"| {row['J1_rel_diff_max']:.1e} | {resid} |"
        )
    lines.append("")

    def builds(name):
        return ", ".join(f"N={k}: {1e3 * v:.0f} ms" for k, v in report[f"{name}_build_s"].items())

    lines.append(
        f"params = {s['params']!r}; sets (N, dt) "
        + ", ".join(f"({k}, {v:g} s)" for k, v in s["dt"].items())
        + f"; {s['count']} random pairs (seeds {s['seed']}..{s['seed'] + s['count'] - 1}; box "
        "side " + ", ".join(f"N={k}: {v:g} m" for k, v in s["box_m"].items()) + f"), "
        f"{s['repeats']} timed runs each; gradient: Case 1 and the first {s['gradient_count']} "
        f"pairs, one run each, budget {s['gradient_iter']} iterations. Median and p95 over all "
        "timed runs of the set; ratio = median / the reference's median on the same problems; "
        "J1 difference relative to IPOPT's. Tolerances: newton KKT max-abs "
        f"{s['newton_tol']:g}, IPOPT tol {s['ipopt_tol']:g}, FATROP tol {s['fatrop_tol']:g}. "
        f"Solver builds (not timed above): IPOPT {builds('ipopt')}; FATROP {builds('fatrop')}; "
        f"DC kernels ready (numba, not timed above): {1e3 * report['dc_kernels_s']:.0f} ms "
        "(~20 s when they must first be compiled)."
    )
    by_key = {(r["set"], r["steps"], r["method"]): r for r in report["summary"]}
    for row in report["summary"]:
        if row["method"] != "newton" or row["steps"] not in TARGET_STEPS:
            continue
        fatrop = by_key.get((row["set"], row["steps"], "fatrop"))
        if fatrop is None:
            continue
        time_ok = row["ratio_to_fatrop"] <= TARGET_RATIO
        iter_ok = row["iterations_median"] <= fatrop["iterations_median"]
        same = row["J1_rel_diff_max"] <= SAME_OPTIMUM_RTOL and row["converged"] == row["problems"]
        ok = time_ok and iter_ok and same
        lines.append(
            f"Target ({row['set']}, N={row['steps']}): newton/FATROP median ratio "
            f"{row['ratio_to_fatrop']:.2f} (<= {TARGET_RATIO}), median iterations "
            f"{row['iterations_median']:g} vs FATROP's {fatrop['iterations_median']:g}, J1 within "
            f"{row['J1_rel_diff_max']:.0e} of IPOPT's (<= {SAME_OPTIMUM_RTOL:g}): "
            f"{'met' if ok else 'NOT met'}."
        )
    for r in report["summary"]:
        # The gradient coordinator is expected to stop on its budget: its residual column says
        # how far it got. A newton, IPOPT or FATROP failure is news: name the problems.
        if r["failed"] and r["method"] != "gradient":
            lines.append(
                f"Not converged ({r['set']}, N={r['steps']}, {r['method']}): "
                f"{', '.join(r['failed'])}."
            )
    lines += format_replans(report)
    return "\n".join(lines)
