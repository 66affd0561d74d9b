"""`dcuav batch SCENARIO_OR_GLOB... [--seeds A:B] [--workers N] [--cluster ADDRESS] --out DIR`.

Many in-process runs in parallel (`dcuav.common.runtime.batch`, docs/batch.md): every scenario
(a shipped name, a .toml path, or a glob of them, expanded here when the shell left it quoted)
once as written, or once per seed of ``--seeds A:B`` (A, A+1, ..., B-1: `Scenario.with_seed`),
on this machine's cores or on the Dask cluster at ``--cluster``. Writes DIR/results.csv (one row
per run) and each run's summary.json and run.json under DIR/runs/<scenario>/<seed-S|own-seeds>/;
run again with the same DIR, it flies only the runs not done yet.

A name or path that is not there, a pattern that matches nothing, a bad option: one line, exit
2, before anything runs. A file that is there but does not load is a row naming the file and
the key, and the other runs go on. Exit 0 when every run was ok, 1 when any was not (or
failed), 130 when interrupted (the rows finished so far are in the table).
"""

from __future__ import annotations

import glob
import re
import signal
import sys
from pathlib import Path

MAX_SEEDS = 1_000_000  # --seeds A:B: at most this many seeds per scenario
_GLOB = re.compile(r"[*?\[]")


def register(sub) -> None:
    p = sub.add_parser(
        "batch",
        help="fly many scenario runs in parallel (local cores or a Dask cluster) into one table",
        description="Fly every scenario (per seed of --seeds) in-process, in parallel; write "
        "DIR/results.csv (one row per run) and each run's summary under DIR/runs. Run again "
        "with the same --out to fly only what is not done yet.",
    )
    p.add_argument(
        "scenarios",
        nargs="+",
        metavar="SCENARIO_OR_GLOB",
        help="shipped scenario names, .toml paths or quoted globs of them ('scenarios/*.toml')",
    )
    p.add_argument(
        "--seeds",
        metavar="A:B",
        help="fly each scenario with seeds A .. B-1 (a seed sets the sensors' noise and the "
        "wind's gusts, never the scene: docs/batch.md); 'S' alone: seed S (default: once, "
        "with the file's own seeds)",
    )
    p.add_argument(
        "--workers", type=int, metavar="N", help="local worker processes (default: one per core)"
    )
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="fly on the Dask distributed scheduler at ADDRESS (tcp://host:8786) instead of "
        "local workers (needs dcuav[batch] here and on the workers)",
    )
    p.add_argument(
        "--out", metavar="DIR", required=True, help="results.csv and runs/ go here (resumable)"
    )
    p.set_defaults(func=_cmd_batch)


def parse_seeds(text: str | None) -> list[int] | None:
    """``A:B`` as [A, ..., B-1], ``S`` as [S]; None for None. Raises ValueError naming it."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*(?::\s*(\d+)\s*)?", text)
    if m is None:
        raise ValueError(f"--seeds must be A:B (seeds A .. B-1) or S, integers >= 0; got {text!r}")
    a = int(m[1])
    b = int(m[2]) if m[2] is not None else a + 1
    if not b > a:
        raise ValueError(f"--seeds {text}: B must be > A (the seeds are A .. B-1)")
    if b - a > MAX_SEEDS:
        raise ValueError(f"--seeds {text}: at most {MAX_SEEDS} seeds, got {b - a}")
    if b - 1 >= 2**63:
        raise ValueError(f"--seeds {text}: seeds must be < 2**63")
    return list(range(a, b))


def expand(patterns: list[str]) -> list[str]:
    """The scenarios the arguments name, in order, each once: a glob (still quoted) by its
    sorted matches; a name or path as it is. Raises ValueError for a glob matching nothing."""
    out: dict[str, None] = {}
    for pat in patterns:
        if _GLOB.search(pat) and not Path(pat).exists():
            matches = sorted(glob.glob(pat, recursive=True))
            if not matches:
                raise ValueError(f"{pat}: no file matches this pattern")
            out.update(dict.fromkeys(matches))
        else:
            out[pat] = None
    return list(out)


def batch_runs(patterns: list[str], seeds: list[int] | None):
    """The `BatchRun`s of the arguments and the notes to show before they fly. A scenario
    named but not there raises ValueError (nothing has run); one that does not load gives
    runs that carry its error."""
    from dcuav.common.domain.scenario import NAME_RE, SCENARIO_DIR, Scenario, ScenarioError
    from dcuav.common.runtime.batch import BatchRun

    runs, notes, stems, seen = [], [], {}, set()
    for arg in expand(patterns):
        is_name = not arg.endswith(".toml") and NAME_RE.fullmatch(arg)
        where = (SCENARIO_DIR / f"{arg}.toml" if is_name else Path(arg)).resolve()
        if where in seen:  # the same file named twice (a name and its path, two globs)
            continue
        seen.add(where)
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(arg).stem)
        stem = stem.lstrip(".") or "scenario"
        if stem in stems:
            raise ValueError(
                f"{stems[stem]} and {arg}: two scenarios named {stem!r} (their runs would share "
                f"DIR/runs/{stem}): rename one or fly them in two batches"
            )
        stems[stem] = arg
        try:
            scenario, error = Scenario.load(arg), None
        except ScenarioError as exc:
            if exc.key in ("file", "name"):  # not there at all: a typo, refused before any run
                raise ValueError(str(exc)) from None
            scenario, error = None, str(exc)
        if seeds is not None and scenario is not None and not scenario.seeded_parts:
            notes.append(
                f"note: {arg} has nothing random ([sensing] noise or [wind] gusts): its "
                f"{len(seeds)} seeds fly the same run"
            )
        for seed in seeds if seeds is not None else [None]:
            key = f"{stem}/own-seeds" if seed is None else f"{stem}/seed-{seed}"
            if scenario is None:
                runs.append(BatchRun(key, arg, seed, error=error))
                continue
            seeded = scenario if seed is None else scenario.with_seed(seed)
            runs.append(BatchRun(key, arg, seed, data=seeded.to_dict()))
    return runs, notes


def _cmd_batch(args) -> int:
    from dcuav.common.runtime.batch import BatchError, run_batch
    from dcuav.common.runtime.process import CliError, check_out_dir

    if args.workers is not None:
        if args.cluster is not None:
            raise CliError("--workers is for local runs: the cluster at --cluster has its own")
        if not 1 <= args.workers <= 1024:
            raise CliError(f"--workers must be in [1, 1024], got {args.workers}")
    try:
        runs, notes = batch_runs(args.scenarios, parse_seeds(args.seeds))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    out = check_out_dir(args.out)
    for line in notes:
        print(line, file=sys.stderr)
    before = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops it as Ctrl-C does
    try:
        res = run_batch(
            runs, workers=args.workers, cluster=args.cluster, out_dir=out, progress=sys.stderr
        )
    except BatchError as exc:
        raise CliError(str(exc)) from None
    finally:
        signal.signal(signal.SIGTERM, before)
    print("\n".join(report_lines(res, out)))
    if res.interrupted:
        print(
            f"dcuav batch: interrupted: {len(res.rows)} of {len(runs)} runs in {out}; "
            "the same command flies the rest",
            file=sys.stderr,
        )
        return 130
    return 0 if res.rows and all(r["ok"] is True for r in res.rows) and not res.not_run else 1


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def report_lines(res, out: Path) -> list[str]:
    """The batch in a few lines: counts, per scenario its ok runs and worst clearance, the
    failures (first few), where the files are."""
    rows = res.rows
    ok = sum(r["ok"] is True for r in rows)
    failed = [r for r in rows if r["error"]]
    lines = [
        f"batch: {len(rows)} runs ({res.flown} flown now, {res.skipped} already done) in "
        f"{res.elapsed_s:.1f} s: {ok} ok, {len(rows) - ok - len(failed)} not ok, "
        f"{len(failed)} failed" + (f" ({res.died} by a worker's death)" if res.died else "")
    ]
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(r["scenario"], []).append(r)
    for name, rs in by.items():
        flown = [r for r in rs if not r["error"]]
        worst = min((float(r["min_clearance_m"]) for r in flown), default=None)
        lines.append(
            f"  {name}: {sum(r['ok'] is True for r in rs)}/{len(rs)} ok"
            + (f", min clearance {worst:.2f} m" if worst is not None else "")
            + (f", {len(rs) - len(flown)} failed" if len(flown) < len(rs) else "")
        )
    for r in failed[:5]:
        lines.append(f"  failed: {r['key']}: {r['error']}")
    if len(failed) > 5:
        lines.append(f"  ... {len(failed) - 5} more failures in the table")
    lines += res.notes
    lines.append(f"results:   {out / 'results.csv'}  (runs in {out / 'runs'})")
    return lines
