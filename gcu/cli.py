"""`dcuav run SCENARIO`: fly a scenario and write its summary.

Two runtimes, one summary contract (issue 3):

- ``--in-process``: `gcu.sim.run_scenario`, the GCU's `Supervisor` and one `UavAgent` per UAV
  in this process, in deterministic lockstep;
- the default, multiprocess: `common.launch.run_multiprocess` (issue 4: the GCU, one process per
  UAV and the logger as OS processes over Zenoh). It is called as
  ``run_multiprocess(SCENARIO, out_dir, record=..., rate_hz=..., progress=...) -> summary dict``
  (SCENARIO as given on the command line) and writes DIR/summary.json itself; it raises
  `CliError` for bad arguments or a failed process. If that module cannot be imported, the
  default path says so and asks for ``--in-process``.

Both print a short report; the exit code is 0 only if the summary is ``ok`` (1 otherwise, 2 for
bad arguments).
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="fly a scenario (GCU + UAVs) and write DIR/summary.json",
        description="Fly a scenario until every goal is reached or its duration ends; "
        "exit 0 only if every UAV reached its goal with clearance >= safety_radius_m.",
    )
    p.add_argument("scenario", help="a shipped scenario name (case1, case2, ...) or a .toml path")
    p.add_argument("--out", help="output directory (default runs/<scenario name>)")
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the single-process lockstep loop (no network)",
    )
    p.add_argument(
        "--no-gcu", action="store_true", help="approve every plan unchecked (a baseline)"
    )
    p.add_argument("--no-record", action="store_true", help="multiprocess: start no recorder")
    p.add_argument("--rate", type=float, metavar="HZ", help="multiprocess: real time at HZ steps/s")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args) -> int:
    from common.cli import CliError
    from common.scenario import Scenario, ScenarioError
    from gcu.sim import report_lines, run_scenario, write_outputs

    try:
        scenario = Scenario.load(args.scenario)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    if args.rate is not None and not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    out_dir = Path(args.out) if args.out else Path("runs") / scenario.name
    progress = None if args.quiet else (lambda line: print(line, flush=True))
    if args.no_gcu:
        if not args.in_process:
            raise CliError("--no-gcu is only for --in-process runs")
        scenario = scenario.replace(enabled=False)

    if args.in_process:
        if args.rate is not None:
            raise CliError("--rate applies to the multiprocess runtime, not --in-process")
        result = run_scenario(scenario, progress=progress)
        path = write_outputs(result, out_dir)
        summary = result.summary
    else:
        try:
            from common.launch import run_multiprocess
        except ImportError as exc:
            raise CliError(
                f"the multiprocess runtime is not available ({exc}); use --in-process"
            ) from None
        summary = run_multiprocess(
            args.scenario,
            out_dir,
            record=not args.no_record,
            rate_hz=args.rate,
            progress=not args.quiet,
        )
        path = out_dir / "summary.json"
    print("\n".join(report_lines(summary)))
    print(f"summary: {path}", file=sys.stderr if args.quiet else sys.stdout)
    return 0 if summary["ok"] else 1
