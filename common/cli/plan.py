"""`dcuav plan`: plan one trajectory with the DC planner and print it."""

from __future__ import annotations

import json
import math

import numpy as np

from dcuav.common.domain.model import CONTROL_NAMES, PARAM_SETS, ROTOR_NAMES, STATE_NAMES
from dcuav.common.runtime.process import CliError


def register(sub) -> None:
    parser = sub.add_parser(
        "plan",
        help="plan one trajectory (start -> goal) with the DC planner",
        description="Plan an optimal trajectory with the decomposition-coordination method. "
        "Vectors are comma-separated: 3 numbers (a position at rest) or 12 (a full state); "
        "write negative leading values as --start=-1,2,3.",
    )
    parser.add_argument("--start", required=True, metavar="X,Y,Z", help="start position or state")
    parser.add_argument("--goal", required=True, metavar="X,Y,Z", help="goal position or state")
    parser.add_argument("--steps", type=int, default=10, metavar="N", help="stages (default 10)")
    parser.add_argument("--dt", type=float, default=1.0, metavar="S", help="step in s (default 1)")
    parser.add_argument(
        "--params", default="paper", metavar="NAME",
        help=f"parameter set: {', '.join(sorted(PARAM_SETS))} (default paper)",
    )  # fmt: skip
    parser.add_argument(
        "--coordinator", default=None, metavar="NAME", help="newton (default) or gradient"
    )
    parser.add_argument(
        "--terminal", default="hard", choices=("hard", "soft"),
        help="hard p_N = p_d (the paper's, default) or soft minimax of w1 J1 and w2 J2",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run_plan)


def parse_vector(text: str, name: str) -> np.ndarray:
    """'1,2,3' -> array; a one-line CliError naming the argument otherwise."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise CliError(f"--{name}: expected comma-separated numbers, got {text!r}") from None
    if len(values) not in (3, 12):
        raise CliError(f"--{name}: expected 3 or 12 numbers, got {len(values)} in {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise CliError(f"--{name}: values must be finite, got {text!r}")
    return np.array(values)


def run_plan(args) -> int:
    from dcuav.uav.planner import COORDINATORS, compile_kernels, plan

    start = parse_vector(args.start, "start")
    goal = parse_vector(args.goal, "goal")
    if args.steps < 1:
        raise CliError(f"--steps: must be >= 1, got {args.steps}")
    if not (math.isfinite(args.dt) and args.dt > 0):
        raise CliError(f"--dt: must be a finite number > 0, got {args.dt}")
    if args.params not in PARAM_SETS:
        raise CliError(f"--params: unknown set {args.params!r} (known: {', '.join(PARAM_SETS)})")
    if args.coordinator is not None and args.coordinator not in COORDINATORS:
        known = ", ".join(COORDINATORS)
        raise CliError(f"--coordinator: unknown {args.coordinator!r} (known: {known})")
    kernels_s = compile_kernels()  # loaded (or compiled) apart, so solve_time_s is the solve's
    result = plan(
        start, goal, steps=args.steps, dt=args.dt, params=args.params,
        coordinator=args.coordinator, terminal=args.terminal,
    )  # fmt: skip
    if args.json:
        print(json.dumps(result_to_json(result) | {"kernels_load_s": kernels_s}))
    else:
        print(format_table(result))
        print(f"(compiled kernels made ready first in {kernels_s * 1e3:.0f} ms)")
    return 0 if result.converged else 1


def result_to_json(result) -> dict:
    """The `--json` object (the interface of issue 2; extend, never rename)."""
    return {
        "states": result.states.tolist(),
        "controls": result.controls.tolist(),
        "rotor_speeds": [[None if math.isnan(w) else w for w in row]
                         for row in result.rotor_speeds.tolist()],
        "cost": {"J1": result.J1, "J2": result.J2, "E": result.E},
        "converged": result.converged,
        "stop_reason": result.stop_reason,
        "iterations": result.iterations,
        "solve_time_s": result.solve_time_s,
        "residuals": dict(result.residuals),
        "params": result.params.values(),
        "params_name": result.params.name,
        "steps": result.steps,
        "dt_s": result.dt,
        "coordinator": result.coordinator,
        "terminal": result.terminal,
        "weights": list(result.weights),
        "residual_history": result.residual_history.tolist(),
        "lambda_history": result.lambda_history.tolist(),
        "layout": {"states": list(STATE_NAMES), "controls": list(CONTROL_NAMES),
                   "rotor_speeds": list(ROTOR_NAMES)},
    }  # fmt: skip


def format_table(result) -> str:
    head = (f"{'k':>3} {'t_s':>6} {'x_m':>8} {'y_m':>8} {'z_m':>8} {'vx':>7} {'vy':>7} "
            f"{'vz':>7} {'phi':>7} {'theta':>7} {'psi':>7} | {'u1_N':>7} {'u2_Nm':>9} "
            f"{'u3_Nm':>9} {'u4_Nm':>9} | {'w1':>8} {'w2':>8} {'w3':>8} {'w4':>8}")  # fmt: skip
    lines = [head, "-" * len(head)]
    for k, (t, x) in enumerate(zip(result.times_s(), result.states, strict=True)):
        row = f"{k:>3} {t:>6.2f} " + " ".join(f"{v:>8.3f}" for v in x[:3])
        row += " " + " ".join(f"{v:>7.3f}" for v in x[3:9])
        if k < result.steps:
            u, w = result.controls[k], result.rotor_speeds[k]
            row += f" | {u[0]:>7.3f} " + " ".join(f"{v:>9.2e}" for v in u[1:])
            row += " | " + " ".join(f"{v:>8.3f}" for v in w)
        lines.append(row)
    r = result.residuals
    lines += [
        "",
        f"params {result.params.name}  coordinator {result.coordinator}  terminal "
        f"{result.terminal}  N={result.steps} dt={result.dt:g} s",
        f"J1 = {result.J1:.6f}  J2 = {result.J2:.3e}  E = {result.E:.6f}",
        f"{'converged' if result.converged else 'NOT converged'} ({result.stop_reason}) in "
        f"{result.iterations} iterations, {result.solve_time_s * 1e3:.2f} ms",
        f"residuals: dynamics {r['dynamics']:.1e}  coupling {r['coupling']:.1e}  "
        f"terminal {r['terminal']:.1e}  stationarity {r['stationarity']:.1e}",
    ]
    if not result.rotors_feasible:
        lines.append("WARNING: some controls cannot be produced by the rotors (w = nan)")
    return "\n".join(lines)
