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
    start = parse_vector(args.start, "start")
    goal = parse_vector(args.goal, "goal")
    if args.steps < 1:
        raise CliError(f"--steps: must be >= 1, got {args.steps}")
    if not (math.isfinite(args.dt) and args.dt > 0):
        raise CliError(f"--dt: must be a finite number > 0, got {args.dt}")
    if args.params not in PARAM_SETS:
        raise CliError(f"--params: unknown set {args.params!r} (known: {', '.join(PARAM_SETS)})")
    # The kernels first (compiled on first use, announced on stderr), then the planner, whose
    # import evaluates the model; apart from the plan, so that solve_time_s is the solve's.
    from dcuav.uav.planner_kernel import load_kernels

    kernels_s = load_kernels()
    from dcuav.uav.planner import COORDINATORS, compile_kernels, plan

    if args.coordinator is not None and args.coordinator not in COORDINATORS:
        known = ", ".join(COORDINATORS)
        raise CliError(f"--coordinator: unknown {args.coordinator!r} (known: {known})")
    kernels_s += compile_kernels()
    result = plan(
        start, goal, steps=args.steps, dt=args.dt, params=args.params,
        coordinator=args.coordinator, terminal=args.terminal,
    )  # fmt: skip
    if args.json:
        print(json.dumps(result_to_json(result) | {"kernels_load_s": kernels_s}))
    else:
        print(format_table(result))
        print(f"(the compiled kernels were made ready first, in {kernels_s * 1e3:.0f} ms)")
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


TABLE_WIDTH = 100  # columns `format_table` keeps within


def _table(headers: tuple[str, ...], rows: list[list[str]]) -> list[str]:
    """Right-aligned columns two spaces apart, each as wide as its header or widest cell."""
    widths = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(headers)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))]
    lines.append("-" * len(lines[0]))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return lines


def format_table(result) -> str:
    """The plan as two tables within `TABLE_WIDTH` columns, every column named with its unit
    (the model's layout names): the states p_0..p_N (positions, velocities, Euler angles; the
    angular rates are in ``--json``), then the controls u_0..u_{N-1} with the rotor speeds
    they need; then the settings, the costs and how the solve ended."""
    times = result.times_s()
    states = [
        [str(k), f"{t:.2f}", *(f"{v:.3f}" for v in x[:6]), *(f"{v:.4f}" for v in x[6:9])]
        for k, (t, x) in enumerate(zip(times, result.states, strict=True))
    ]
    controls = [
        [str(k), f"{times[k]:.2f}", f"{u[0]:.3f}", *(f"{v:.2e}" for v in u[1:]),
         *("nan" if math.isnan(w) else f"{w:.3f}" for w in ws)]
        for k, (u, ws) in enumerate(zip(result.controls, result.rotor_speeds, strict=True))
    ]  # fmt: skip
    lines = ["states p_k"]
    lines += _table(("k", "t_s", *STATE_NAMES[:9]), states)
    lines += ["", "controls u_k (held from t_k to t_k+1) and the rotor speeds they need"]
    lines += _table(("k", "t_s", *CONTROL_NAMES, *ROTOR_NAMES), controls)
    r = result.residuals
    if result.converged:
        outcome = f"converged in {result.iterations} iterations"
    else:
        outcome = f"NOT converged ({result.stop_reason}) after {result.iterations} iterations"
    lines += [
        "",
        f"params {result.params.name}, coordinator {result.coordinator}, terminal "
        f"{result.terminal}, N = {result.steps} steps of dt = {result.dt:g} s",
        f"J1 = {result.J1:.6f}  J2 = {result.J2:.3e}  E = {result.E:.6f}",
        f"{outcome}, {result.solve_time_s * 1e3:.2f} ms",
        f"residuals (max-abs): dynamics {r['dynamics']:.1e}  coupling {r['coupling']:.1e}  "
        f"terminal {r['terminal']:.1e}  stationarity {r['stationarity']:.1e}",
    ]
    if not result.rotors_feasible:
        lines.append("WARNING: some controls cannot be produced by the rotors (w = nan)")
    return "\n".join(lines)
