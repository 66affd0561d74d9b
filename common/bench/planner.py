"""`dcuav bench planner`: the DC planner against CasADi + IPOPT, timed in the same run.

For each horizon N (default 10, 20, 50; dt = 1 s, the paper's) it plans Case 1 and a seeded
random set of start/goal pairs (`dcuav.uav.reference.random_pair`, a 50 m box) with

- the DC planner's default coordinator ``newton``,
- the paper's ``gradient`` coordinator, slow: a bounded iteration budget (``--gradient-iter``)
  and one timed run per problem; its KKT residual at stop is reported,
- the reference: CasADi SX + IPOPT (`dcuav.uav.reference`), the solver built once per N (its build
  time is reported apart and not counted), cold start from the straight-line guess.

The DC planner's compiled kernels are likewise made ready (loaded from numba's cache, or
compiled) before anything is timed, and that time is reported apart.

Matched tolerances: IPOPT's ``tol`` (its scaled NLP error; also its constraint, dual and
complementarity tolerances) is set to the Newton coordinator's own ``tol`` (max-abs KKT
residual), whatever that is; both are printed. Methods are interleaved problem by
problem so that load from other processes hits them alike. The output is a Markdown table
(paste it in the README); per-problem records go to ``--json PATH``. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import numpy as np

from dcuav.common.bench import median_time_s

METHODS = ("newton", "gradient", "ipopt")
DEFAULT_STEPS = (10, 20, 50)
TARGET_RATIO = 0.5  # issue 2: newton median <= 0.5 x IPOPT's, for N = 10 and N = 50
TARGET_STEPS = (10, 50)


def register_bench(sub) -> None:
    parser = sub.add_parser(
        "planner",
        help="time the DC planner's coordinators against CasADi + IPOPT",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per problem (20)")
    parser.add_argument("--count", type=int, default=20, help="random start/goal pairs (20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first random pair (0)")
    parser.add_argument(
        "--steps", default=",".join(map(str, DEFAULT_STEPS)), help="horizons N (10,20,50)"
    )
    parser.add_argument("--dt", type=float, default=1.0, help="step in s (1.0, the paper's)")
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
    parser.add_argument("--json", metavar="PATH", help="write every record and the summary")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from dcuav.common.runtime.process import CliError

    try:
        steps = tuple(int(s) for s in str(args.steps).split(","))
    except ValueError:
        raise CliError(
            f"--steps must be integers separated by commas, got {args.steps!r}"
        ) from None
    for name, value, low in (
        ("--repeats", args.repeats, 1),
        ("--count", args.count, 0),
        ("--gradient-iter", args.gradient_iter, 1),
        ("--gradient-count", args.gradient_count, 0),
    ):
        if value < low:
            raise CliError(f"{name} must be >= {low}, got {value}")
    if any(n < 1 for n in steps):
        raise CliError(f"--steps must all be >= 1, got {args.steps!r}")
    if not (np.isfinite(args.dt) and args.dt > 0):
        raise CliError(f"--dt must be finite and > 0, got {args.dt}")
    from dcuav.common.domain.model import PARAM_SETS

    if args.params not in PARAM_SETS:
        raise CliError(f"--params: unknown parameter set {args.params!r}")
    report = run(
        steps=steps,
        dt=args.dt,
        params=args.params,
        repeats=args.repeats,
        count=args.count,
        seed=args.seed,
        gradient_iter=args.gradient_iter,
        gradient_count=args.gradient_count,
    )
    print(format_report(report))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=1)
        print(f"records written to {args.json}", file=sys.stderr)
    return 0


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

    if method == "ipopt":
        samples, r = _timed(lambda: solver.solve(start, goal), repeats)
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
    steps=DEFAULT_STEPS,
    dt: float = 1.0,
    params: str = "paper",
    repeats: int = 20,
    count: int = 20,
    seed: int = 0,
    gradient_iter: int = 1000,
    gradient_count: int = 5,
    progress=True,
) -> dict:
    """Run the benchmark; returns a JSON-ready dict with `records` and `summary`.

    progress: True for lines on the current sys.stderr, False for none, or a text stream."""
    if progress is True:
        progress = sys.stderr  # looked up now: a default bound at import outlives a redirect
    import casadi

    from dcuav.common.domain.model import get_params
    from dcuav.uav.planner import GradientCoordinator, NewtonCoordinator, compile_kernels
    from dcuav.uav.reference import box_side_m, reference_solver

    kernels_s = compile_kernels()  # the DC side of "solver built once": not timed below

    coordinators = {
        "newton": NewtonCoordinator(),
        "gradient": GradientCoordinator(max_iter=gradient_iter),
    }
    newton_tol = coordinators["newton"].tol
    records, builds = [], {}
    for N in steps:
        t0 = time.perf_counter()
        solver = reference_solver(N, float(dt), get_params(params), tol=newton_tol)
        builds[N] = time.perf_counter() - t0
        probs = problems(count, seed, N * dt)
        for i, (label, start, goal) in enumerate(probs):
            if progress:
                print(f"bench planner: N={N} problem {i + 1}/{len(probs)} ({label})", file=progress)
            for method in METHODS:
                if method == "gradient" and i > gradient_count:  # problem 0 is Case 1
                    continue
                rec = _measure(method, solver, coordinators, start, goal, N, dt, params, repeats)
                rec |= {"steps": N, "problem": label, "method": method}
                rec |= {"start": start.tolist(), "goal": goal.tolist()}
                records.append(rec)
    summary = _summarise(records, steps)
    return {
        "benchmark": "planner",
        "settings": {
            "steps": list(steps),
            "dt": dt,
            "params": params,
            "repeats": repeats,
            "count": count,
            "seed": seed,
            "gradient_iter": gradient_iter,
            "gradient_count": gradient_count,
            "box_m": {str(N): box_side_m(N * dt) for N in steps},
            "newton_tol": newton_tol,
            "ipopt_tol": newton_tol,
        },
        "environment": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "casadi": casadi.__version__,
            "machine": platform.machine(),
            "processor": platform.processor(),
        },
        "ipopt_build_s": {str(k): v for k, v in builds.items()},
        "dc_kernels_s": kernels_s,
        "summary": summary,
        "records": records,
    }


def _summarise(records: list[dict], steps) -> list[dict]:
    """One row per (set, N, method). Times: median and p95 of all timed runs of the set.

    The ratio compares medians over the same problems (the gradient runs on a subset).
    """
    rows = []
    sets = (("case 1", lambda r: r["problem"] == "case1"),
            ("random", lambda r: r["problem"] != "case1"))  # fmt: skip
    for set_name, in_set in sets:
        for N in steps:
            ref = {r["problem"]: r for r in records
                   if r["steps"] == N and r["method"] == "ipopt" and in_set(r)}  # fmt: skip
            if not ref:
                continue
            for method in METHODS:
                sel = [r for r in records
                       if r["steps"] == N and r["method"] == method and in_set(r)]  # fmt: skip
                if not sel:
                    continue
                times = [t for r in sel for t in r["times_s"]]
                ref_times = [t for r in sel for t in ref[r["problem"]]["times_s"]]
                rel = [abs(r["J1"] - ref[r["problem"]]["J1"]) / abs(ref[r["problem"]]["J1"])
                       for r in sel]  # fmt: skip
                residuals = [r["residual"] for r in sel if r["residual"] is not None]
                rows.append({
                    "set": set_name,
                    "steps": N,
                    "method": method,
                    "problems": len(sel),
                    "converged": sum(r["converged"] for r in sel),
                    "iterations_median": statistics.median(r["iterations"] for r in sel),
                    "median_s": statistics.median(times),
                    "p95_s": float(np.percentile(times, 95)),
                    "ratio_to_ipopt": statistics.median(times) / statistics.median(ref_times),
                    "J1_rel_diff_max": max(rel),
                    "residual_max": max(residuals) if residuals else None,
                    "failed": [r["problem"] for r in sel if not r["converged"]],
                })  # fmt: skip
    return rows


def format_report(report: dict) -> str:
    """The summary as a Markdown table, with the settings and the target check below it."""
    s = report["settings"]
    lines = [
        "| set | N | method | converged | median iters | median (ms) | p95 (ms) "
        "| ratio to IPOPT | max J1 rel. diff | max KKT residual at stop |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in report["summary"]:
        resid = "-" if row["residual_max"] is None else f"{row['residual_max']:.1e}"
        lines.append(
            f"| {row['set']} | {row['steps']} | {row['method']} "
            f"| {row['converged']}/{row['problems']} | {row['iterations_median']:g} "
            f"| {1e3 * row['median_s']:.2f} | {1e3 * row['p95_s']:.2f} "
            f"| {row['ratio_to_ipopt']:.2f} | {row['J1_rel_diff_max']:.1e} | {resid} |"
        )
    lines.append("")
    builds = ", ".join(f"N={k}: {1e3 * v:.0f} ms" for k, v in report["ipopt_build_s"].items())
    lines.append(
        f"dt = {s['dt']} s, params = {s['params']!r}; {s['count']} random pairs (seeds "
        f"{s['seed']}..{s['seed'] + s['count'] - 1}; box side "
        + ", ".join(f"N={k}: {v:g} m" for k, v in s["box_m"].items())
        + f"), {s['repeats']} "
        f"timed runs each; gradient: Case 1 and the first {s['gradient_count']} pairs, one run "
        f"each, budget {s['gradient_iter']} iterations. Median and p95 over all timed runs of "
        "the set; ratio = median / IPOPT's median on the same problems. Tolerances: newton KKT "
        "max-abs "
        f"{s['newton_tol']:g}, IPOPT tol {s['ipopt_tol']:g}. IPOPT solver build (not timed "
        "above): " + builds + f"; DC kernels ready (numba, not timed above): "
        f"{1e3 * report['dc_kernels_s']:.0f} ms (~10 s when they must first be compiled)."
    )
    for row in report["summary"]:
        if row["method"] == "newton" and row["steps"] in TARGET_STEPS:
            ok = row["ratio_to_ipopt"] <= TARGET_RATIO
            lines.append(
                f"Target ({row['set']}, N={row['steps']}): newton/IPOPT median ratio "
                f"{row['ratio_to_ipopt']:.2f} (<= {TARGET_RATIO}): {'met' if ok else 'NOT met'}."
            )
    for r in report["summary"]:
        # The gradient coordinator is expected to stop on its budget: its residual column says
        # how far it got. A newton or IPOPT failure is news: name the problems.
        if r["failed"] and r["method"] != "gradient":
            lines.append(
                f"Not converged ({r['set']}, N={r['steps']}, {r['method']}): "
                f"{', '.join(r['failed'])}."
            )
    return "\n".join(lines)
