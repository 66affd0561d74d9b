"""`dcuav run SCENARIO`: fly a scenario and write its summary.

Two runtimes, one summary contract (issue 3):

- ``--in-process``: `dcuav.gcu.sim.run_scenario`, the GCU's `Supervisor` and one `UavAgent` per UAV
  in this process, in deterministic lockstep, recorded by a
  `dcuav.common.recording.recorder.Recorder` fed the
  same messages;
- the default, multiprocess: `dcuav.common.runtime.launch.run_multiprocess` (issue 4: the GCU, one
  process per
  UAV and the logger as OS processes over Zenoh). It is called as
  ``run_multiprocess(SCENARIO, out_dir, record=..., rate_hz=..., progress=...) -> summary dict``
  (SCENARIO as given on the command line) and writes DIR/summary.json itself; it raises
  `CliError` for bad arguments or a failed process.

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
    p.add_argument("--no-record", action="store_true", help="write no DIR/recording.rrd")
    p.add_argument("--viewer", action="store_true", help="also show the run live in a Rerun viewer")
    p.add_argument(
        "--serve", action="store_true", help="also serve a Rerun web viewer on 127.0.0.1"
    )
    p.add_argument("--rate", type=float, metavar="HZ", help="multiprocess: real time at HZ steps/s")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args) -> int:
    from dcuav.common.domain.scenario import Scenario, ScenarioError
    from dcuav.common.runtime.process import CliError

    try:
        scenario = Scenario.load(args.scenario)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    if args.rate is not None and not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    out_dir = Path(args.out) if args.out else Path("runs") / scenario.name
    progress = None if args.quiet else (lambda line: print(line, flush=True))
    if args.no_record and (args.viewer or args.serve):
        raise CliError("--viewer and --serve show the recording: drop --no-record")
    if args.no_gcu:
        if not args.in_process:
            raise CliError("--no-gcu is only for --in-process runs")
        scenario = scenario.replace(enabled=False)

    if args.in_process:
        from dcuav.gcu.sim import run_scenario, write_outputs

        if args.rate is not None:
            raise CliError("--rate applies to the multiprocess runtime, not --in-process")
        if args.no_record:
            result = run_scenario(scenario, progress=progress)
        else:
            from dcuav.common.runtime.logger import LoggerError, run_recording

            try:
                with run_recording(
                    scenario, out_dir / "recording.rrd", viewer=args.viewer, serve=args.serve
                ) as recorder:
                    result = run_scenario(scenario, progress=progress, observer=recorder.record)
                    recorder.log_summary(result.summary)
            except LoggerError as exc:
                raise CliError(str(exc)) from None
        path = write_outputs(result, out_dir)
        summary = result.summary
    else:
        from dcuav.common.runtime.launch import run_multiprocess

        summary = run_multiprocess(
            args.scenario,
            out_dir,
            record=not args.no_record,
            rate_hz=args.rate,
            progress=not args.quiet,
            viewer=args.viewer,
            serve=args.serve,
        )
        path = out_dir / "summary.json"
    print("\n".join(report_lines(summary)))
    print(f"summary: {path}", file=sys.stderr if args.quiet else sys.stdout)
    return 0 if summary["ok"] else 1


def report_lines(summary: dict) -> list[str]:
    """A short human-readable report of a summary (both runtimes; here, so that the CLI
    process of a multiprocess run imports neither `dcuav.gcu.sim` nor the supervisor)."""
    lines = [
        f"scenario {summary['scenario']}: {'ok' if summary['ok'] else 'NOT ok'} "
        f"(sim time {summary['sim_time_s']:g} s)"
    ]
    for uid, u in summary["uavs"].items():
        lines.append(
            f"  {uid}: {'reached' if u['reached'] else 'NOT reached'} "
            f"(final error {u['final_error_m']:.3f} m), "
            f"min clearance {u['min_clearance_m']:.2f} m, "
            f"collisions {u['collisions']}, replans {u['replans']}, "
            f"intermediate goals {len(u['intermediate_goals_m'])}"
        )
    return lines
