"""`dcuav report DIR`: draw a finished run as PNG figures (`dcuav.common.recording.report`)."""

from __future__ import annotations

from pathlib import Path

from dcuav.common.runtime.process import CliError


def register(sub) -> None:
    p = sub.add_parser(
        "report",
        help="draw a finished run (DIR/summary.json, run.json, flown.csv) as PNG figures",
        description="Draw the run in DIR in the paper's style: the paths in 3D and from above "
        "with the obstacles and the intermediate goals, the controls, the rotor speeds, the "
        "planner's convergence per DC iteration and the clearance against the safety radius.",
    )
    p.add_argument("run_dir", metavar="DIR", help="the folder of a finished `dcuav run`")
    p.add_argument("--out", metavar="DIR", help="where to write the figures (default DIR/report)")
    p.add_argument("--quiet", action="store_true", help="do not list the files written")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args) -> int:
    from dcuav.common.recording.report import ReportError, draw_report

    progress = None if args.quiet else (lambda line: print(line, flush=True))
    try:
        paths = draw_report(Path(args.run_dir), args.out, progress=progress)
    except ReportError as exc:
        raise CliError(str(exc)) from None
    if args.quiet:
        return 0
    print(f"{len(paths)} figures in {paths[0].parent}" if paths else "no figures")
    return 0
