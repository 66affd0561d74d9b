"""`dcuav run SCENARIO`: fly a scenario and write its summary.

Two runtimes, one summary contract (issue 3):

- ``--in-process``: `dcuav.gcu.sim.run_scenario`, the GCU's `Supervisor` and one `UavAgent` per UAV
  in this process, in deterministic lockstep, recorded by a
  `dcuav.common.recording.recorder.Recorder` fed the same messages;
- the default, multiprocess: `dcuav.common.runtime.launch.run_multiprocess` (issue 4: the GCU, one
  process per UAV and the logger as OS processes over Zenoh). It is called as
  ``run_multiprocess(SCENARIO, out_dir, record=..., rate_hz=..., progress=...) -> summary dict``
  (SCENARIO as given on the command line) and writes DIR/summary.json itself; it raises
  `CliError` for bad arguments or a failed process.

The output directory is checked (created, written to) before anything starts. Both runtimes
print a short report and where the files are (the recording with the command that opens it);
``--report`` then draws the figures (`dcuav.common.recording.report.draw_report`). The exit code
is 0 only if the summary is ``ok`` (1 otherwise, 2 for bad arguments, an output directory that
cannot be written, or a report that cannot be drawn).
"""

from __future__ import annotations

import contextlib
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
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario name>)")
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the single-process lockstep loop (no network)",
    )
    p.add_argument(
        "--no-gcu",
        action="store_true",
        help="approve every plan unchecked (a baseline; with --in-process only)",
    )
    p.add_argument("--no-record", action="store_true", help="write no DIR/recording.rrd")
    p.add_argument(
        "--viewer",
        action="store_true",
        help="also show the run live in a native Rerun viewer (needs a display; else --serve)",
    )
    p.add_argument(
        "--serve", action="store_true", help="also serve a Rerun web viewer on 127.0.0.1"
    )
    p.add_argument("--rate", type=float, metavar="HZ", help="multiprocess: real time at HZ steps/s")
    p.add_argument(
        "--report",
        action="store_true",
        help="at the end, draw the run's figures into DIR/report (as `dcuav report DIR`)",
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="multiprocess: how long a process may stall before the others drop it as lost "
        "(default 10000; a killed process is noticed at once)",
    )
    p.add_argument(
        "--faults",
        metavar="SPEC",
        help="multiprocess: faults in every message the GCU and the UAVs publish, e.g. "
        "drop=0.05,delay_ms=50,jitter_ms=10,dup=0.01,keys=uav/*/state|clock,seed=1",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args) -> int:
    from dcuav.common.domain.scenario import Scenario, ScenarioError
    from dcuav.common.runtime.process import CliError, check_out_dir

    try:
        scenario = Scenario.load(args.scenario)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    if args.rate is not None and not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    progress = None if args.quiet else (lambda line: print(line, flush=True))
    if args.no_record and (args.viewer or args.serve):
        raise CliError("--viewer and --serve show the recording: drop --no-record")
    if args.no_gcu:
        if not args.in_process:
            raise CliError("--no-gcu is only for --in-process runs")
        scenario = scenario.replace(enabled=False)
    if args.in_process and args.rate is not None:
        raise CliError("--rate applies to the multiprocess runtime, not --in-process")
    if args.lease_ms is not None:
        if args.in_process:
            raise CliError("--lease-ms applies to the multiprocess runtime, not --in-process")
        if not 100 <= args.lease_ms <= 600_000:
            raise CliError(f"--lease-ms must be in [100, 600000], got {args.lease_ms}")
    if args.faults is not None:
        from dcuav.common.net.faults import FaultError, FaultSpec

        if args.in_process:
            raise CliError("--faults applies to the multiprocess runtime, not --in-process")
        try:
            FaultSpec.parse(args.faults)
        except FaultError as exc:
            raise CliError(f"--faults: {exc}") from None
    if args.viewer:
        from dcuav.common.runtime.logger import LoggerError, check_display

        try:
            check_display()
        except LoggerError as exc:
            raise CliError(str(exc)) from None
    # Before anything starts: a bad --out fails now, not after the flight.
    out_dir = check_out_dir(Path(args.out) if args.out else Path("runs") / scenario.name)

    if args.in_process:
        from dcuav.uav.planner_kernel import load_kernels

        load_kernels()  # compiled on first use (announced on stderr), not in the first plan
        from dcuav.gcu.sim import run_scenario, write_outputs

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
        write_outputs(result, out_dir)
        summary = result.summary
    else:
        from dcuav.common.runtime.launch import run_multiprocess

        summary = run_multiprocess(
            args.scenario,
            out_dir,
            record=not args.no_record,
            rate_hz=args.rate,
            lease_ms=args.lease_ms,
            faults=args.faults,
            progress=not args.quiet,
            viewer=args.viewer,
            serve=args.serve,
        )
    print("\n".join(report_lines(summary)))
    where = sys.stderr if args.quiet else sys.stdout
    print("\n".join(output_lines(out_dir)), file=where)
    if args.report:
        for line in draw_report_lines(out_dir, progress):
            print(line, file=where)
    return 0 if summary["ok"] else 1


def output_lines(out_dir: Path) -> list[str]:
    """Where the run's files are: the summary, flown.csv and the recording (with the command
    that opens it) when they were written."""
    lines = [f"summary:   {out_dir / 'summary.json'}"]
    if (out_dir / "flown.csv").is_file():
        lines.append(f"flown:     {out_dir / 'flown.csv'}")
    recording = out_dir / "recording.rrd"
    if recording.is_file():
        lines.append(f"recording: {recording}  (view it: {rerun_command()} {recording})")
    return lines


def rerun_command() -> str:
    """The ``rerun`` next to the running Python (relative to the current directory when it is
    under it: ``.venv/bin/rerun``), else plain ``rerun``."""
    beside = Path(sys.executable).parent / "rerun"
    if not beside.is_file():
        return "rerun"
    with contextlib.suppress(ValueError):
        return str(beside.relative_to(Path.cwd()))
    return str(beside)


def draw_report_lines(out_dir: Path, progress) -> list[str]:
    """``--report``: the run's figures drawn into DIR/report; the lines that say where."""
    from dcuav.common.runtime.process import CliError

    try:
        from dcuav.common.recording.report import ReportError, draw_report
    except ImportError as exc:
        raise CliError(f"--report: cannot draw the report: {exc}") from None
    try:
        paths = draw_report(out_dir, progress=progress)
    except ReportError as exc:
        raise CliError(f"--report: {exc}") from None
    if not paths:
        return ["report:    no figures"]
    return [f"report:    {len(paths)} figures in {paths[0].parent}"]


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
            + (f"; LOST: {u['lost']}" if u.get("lost") else "")
        )
    return lines
