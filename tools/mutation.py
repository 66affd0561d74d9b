"""`make mutation`: mutation testing of the GCU's safety-critical modules (docs/mutation.md).

Never touches the working tree: everything happens in build/mutation/ (git-ignored), in copies
made from the files git lists (tracked and untracked-not-ignored), so it runs the same from a
fresh clone.

1. The audit's mutants (issue 13): the hand-made mutants that passed the whole suite on
   d716f0c, several of them out of mutmut's reach (a module constant, a property, a dataclass
   field's metadata). Each is applied as a text edit to a copy, and the selected test files must
   fail on it. One that survives, or a run that errors, fails the target.
2. mutmut 3 over the modules of ``[tool.mutmut] only_mutate`` (pyproject.toml), in
   build/mutation/project/: ``dcuav/`` (a copy of the package), ``tests/``, ``pyproject.toml``.
   mutmut copies these into ``mutants/`` and puts that folder first on sys.path, so the tests
   import the mutated ``dcuav`` (checked in every test process by `mutation_plugin`). Every
   mutant is listed first; then they run in a random order (`MUTATION_SEED`) in chunks, each
   chunk one ``mutmut run NAME...``, until `MUTATION_BUDGET_S` is spent. A chunk cut by the
   budget is discarded whole (mutmut runs a chunk's cheap mutants first, so its finished part
   is not a random sample), so the mutants counted are a simple random sample of all of them,
   or all of them.
3. build/mutation/report.md: kill rate per module (with a 95 % Wilson interval when sampled),
   the audit mutants, and every surviving mutant of the sample with file:line and its diff.
   Mutants judged equivalent are listed in tools/mutation_equivalents.toml (name, the mutated
   line, why); the rate "of the non-equivalent" leaves them out. An entry whose line no longer
   matches the mutant of that name is reported stale and not used.

Environment: MUTATION_BUDGET_S (default 2100 s for step 2), MUTATION_SEED (default 1),
MUTATION_JOBS (default 2, mutmut's --max-children). ``tools/mutation.py --report`` writes the
report again from the last run's build/mutation/run.json (after editing the equivalents);
``--recheck`` first runs the sample's mutants that were not killed again, with the tests as they
are now (after adding tests: minutes, not the whole run).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "build" / "mutation"
PROJECT = OUT / "project"
MUTANTS = PROJECT / "mutants"
AUDIT = OUT / "audit"
LOGS = OUT / "logs"
PLUGIN = ROOT / "tools" / "mutation_plugin.py"
EQUIVALENTS = ROOT / "tools" / "mutation_equivalents.toml"
BIN = Path(sys.executable).parent
# The first mutmut run only has to list the mutants and collect which tests cover what; it
# runs these few mutants (any that match) to do so.
FIRST_RUN = "dcuav.common.net.wire.x__need__mutmut_*"
MIN_CHUNK = 20
MAX_CHUNK = 400  # a chunk cut by the budget is lost whole: keep the loss small


# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AuditMutant:
    """One hand-made mutant of the audit: replace `old` by `new` (`count` times) in `path`."""

    name: str
    path: str
    old: str
    new: str
    count: int = 1


AUDIT_MUTANTS = (
    AuditMutant(
        "approval threshold 0.9 x the safety radius",
        "gcu/supervisor.py",
        "return self.safety_radius_m + self.tube_m + CHECK_EPS_M",
        "return 0.9 * self.safety_radius_m + self.tube_m + CHECK_EPS_M",
    ),
    AuditMutant(
        "hover tail dropped from every check",
        "gcu/supervisor.py",
        "if h <= 0:\n            return times, pos",
        "if True:\n            return times, pos",
        count=2,
    ),
    AuditMutant(
        "_remaining off by one (current step skipped)",
        "gcu/supervisor.py",
        "i = min(max(i, 0), p.steps)",
        "i = min(max(i + 1, 0), p.steps)",
    ),
    AuditMutant(
        "prediction margin dropped from route ranking",
        "gcu/supervisor.py",
        "world.check_batch(times, pos, st.required_m + 0.5 * st.margin_m)",
        "world.check_batch(times, pos, st.required_m)",
    ),
    AuditMutant(
        "path not split at obstacle waypoint times",
        "gcu/world.py",
        "grid = np.union1d(times, self.breakpoints(times[0], times[-1], knots_s))",
        "grid = times",
    ),
    AuditMutant(
        "first conflict by least clearance (within an interval)",
        "gcu/world.py",
        "np.lexsort((ic.clearance_m[i, cols], ic.t_min_s[i, cols]))",
        "np.lexsort((ic.t_min_s[i, cols], ic.clearance_m[i, cols]))",
    ),
    AuditMutant(
        "first conflict by least clearance (over the intervals)",
        "gcu/world.py",
        "i = rows[0]",
        "i = rows[np.argmin(ic.clearance_m[rows].min(axis=1))]",
    ),
    AuditMutant(
        "bound face minimum at the wrong end of the interval",
        "gcu/world.py",
        "bs = np.where(b1 < b0, 1.0, 0.0)",
        "bs = np.where(b1 < b0, 0.0, 1.0)",
    ),
    AuditMutant(
        "every unsafe segment counted as a collision episode",
        "gcu/supervisor.py",
        "episodes = int(np.sum(below[0]) + np.sum(below[1:] & ~below[:-1]))",
        "episodes = int(np.sum(below))",
    ),
    AuditMutant(
        "position box widened by 10 % (low side)",
        "gcu/supervisor.py",
        "self._plausible_lo = np.asarray(lo, float) - diagonal",
        "self._plausible_lo = np.asarray(lo, float) - 1.1 * diagonal",
    ),
    AuditMutant(
        "position box widened by 10 % (high side)",
        "gcu/supervisor.py",
        "self._plausible_hi = np.asarray(hi, float) + diagonal",
        "self._plausible_hi = np.asarray(hi, float) + 1.1 * diagonal",
    ),
    AuditMutant(
        "speed limit widened by 10 %",
        "gcu/supervisor.py",
        "self._max_speed_mps = diagonal / scenario.dt_s",
        "self._max_speed_mps = 1.1 * diagonal / scenario.dt_s",
    ),
    AuditMutant(
        "attitude and rate limit widened by 10 %",
        "gcu/supervisor.py",
        "MAX_ATTITUDE = 1e3",
        "MAX_ATTITUDE = 1.1e3",
    ),
    AuditMutant(
        "rest speed (end at rest, reached) widened 10 x",
        "common/domain/messages.py",
        "REST_SPEED_MPS = 1e-6",
        "REST_SPEED_MPS = 1e-5",
    ),
    AuditMutant(
        "goal tolerance widened by 10 %",
        "common/domain/messages.py",
        "GOAL_TOLERANCE_M = 0.1",
        "GOAL_TOLERANCE_M = 0.11",
    ),
    AuditMutant(
        "end-at-rest limit widened 10 x",
        "gcu/supervisor.py",
        "if end_speed > REST_SPEED_MPS:",
        "if end_speed > 10 * REST_SPEED_MPS:",
    ),
    AuditMutant(
        "Tick.sim_time_s accepted when not finite",
        "common/net/wire.py",
        "sim_time_s: float = field(metadata=spec(ge=0.0, finite=True))",
        "sim_time_s: float = field(metadata=spec(ge=0.0))",
    ),
    AuditMutant(
        "broad phase: obstacles hashed by their centres' paths, not their bodies",
        "gcu/broadphase.py",
        "lo, hi = swept_boxes(o.motion.positions_m, extent_m(o))",
        "lo, hi = swept_boxes(o.motion.positions_m, 0.0)",
        count=2,
    ),
    AuditMutant(
        "broad phase: the query not grown by the required clearance",
        "gcu/broadphase.py",
        "lo, hi = swept_boxes_batch(pos, radius_m)",
        "lo, hi = swept_boxes_batch(pos, 0.0)",
    ),
)


# ---------------------------------------------------------------------------------------------
def log(text: str) -> None:
    print(f"[mutation {time.strftime('%H:%M:%S')}] {text}", flush=True)


def fail(text: str) -> None:
    log(f"FAILED: {text}")
    sys.exit(1)


def repo_files() -> list[str]:
    """The files of the working tree that git knows of (tracked, or untracked and not
    ignored), as relative paths."""
    out = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        check=True,
        capture_output=True,
    ).stdout.decode()
    return sorted({f for f in out.split("\0") if f and (ROOT / f).is_file()})


def copy_files(files, dest: Path) -> None:
    for f in files:
        target = dest / f
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, target)


def mutmut_config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mutmut"]


def test_files() -> list[str]:
    return list(mutmut_config()["pytest_add_cli_args_test_selection"])


def base_env(root: Path, *, mutated: bool) -> dict:
    env = dict(os.environ)
    env.update(
        NUMBA_CACHE_DIR=str(OUT / "numba-cache"),
        DCUAV_MUTATION_ROOT=str(root / "dcuav"),
        DCUAV_MUTATION_MUTATED="1" if mutated else "0",
        PYTHONPATH=str(root),  # `dcuav` from the copy, also in any process a test starts
    )
    env.pop("MUTANT_UNDER_TEST", None)
    return env


# ---------------------------------------------------------------------------------------------
# 1. The audit's mutants.
def prepare_audit(files: list[str]) -> None:
    shutil.rmtree(AUDIT, ignore_errors=True)
    copy_files(files, AUDIT / "dcuav")
    shutil.copy2(PLUGIN, AUDIT / "mutation_plugin.py")


def run_audit() -> list[dict]:
    """Apply each audit mutant to the copy in build/mutation/audit/ and run the test files."""
    pkg = AUDIT / "dcuav"
    env = base_env(AUDIT, mutated=False)
    cmd = [
        str(BIN / "python"),
        "-m",
        "pytest",
        "-x",
        "-q",
        "-p",
        "no:cacheprovider",
        "-p",
        "mutation_plugin",
        *test_files(),
    ]

    def pytest_rc(tag: str) -> int:
        with open(LOGS / f"audit-{tag}.log", "w") as fh:
            return subprocess.run(
                cmd, cwd=pkg, env=env, stdout=fh, stderr=subprocess.STDOUT
            ).returncode

    rc = pytest_rc("baseline")
    if rc != 0:
        fail(f"the unmutated copy fails its tests (exit {rc}): see {LOGS / 'audit-baseline.log'}")
    results = []
    for k, m in enumerate(AUDIT_MUTANTS):
        target = pkg / m.path
        original = target.read_text()
        found = original.count(m.old)
        if found != m.count:
            fail(f"audit mutant {m.name!r}: {m.old!r} occurs {found} times in {m.path}")
        target.write_text(original.replace(m.old, m.new))
        try:
            t0 = time.monotonic()
            rc = pytest_rc(f"{k:02d}")
            seconds = time.monotonic() - t0
        finally:
            target.write_text(original)
        status = {0: "survived", 1: "killed"}.get(rc, f"error (pytest exit {rc})")
        log(f"audit mutant {k:2d} {status:9s} {seconds:5.1f} s  {m.name}")
        results.append({"mutant": m, "status": status, "seconds": seconds})
    return results


# ---------------------------------------------------------------------------------------------
# 2. mutmut.
def prepare_project(files: list[str]) -> None:
    shutil.rmtree(PROJECT, ignore_errors=True)
    copy_files([f for f in files if not f.startswith("tests/")], PROJECT / "dcuav")
    copy_files([f for f in files if f.startswith("tests/")], PROJECT)
    shutil.copy2(ROOT / "pyproject.toml", PROJECT / "pyproject.toml")
    shutil.copy2(PLUGIN, PROJECT / "mutation_plugin.py")
    # Made now, not by mutmut: a sys.path entry (PYTHONPATH) that does not exist when Python
    # starts is remembered as empty, and mutation_plugin could then not be imported from it.
    MUTANTS.mkdir()


def run_mutmut(names: list[str], tag: str, timeout_s: float | None, jobs: int) -> int | None:
    """One ``mutmut run`` (in its own process group); None if the budget cut it."""
    cmd = [str(BIN / "mutmut"), "run", "--max-children", str(jobs), *names]
    with open(LOGS / f"mutmut-{tag}.log", "w") as fh:
        proc = subprocess.Popen(
            cmd,
            cwd=PROJECT,
            env=base_env(MUTANTS, mutated=True),
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGINT)  # mutmut stops its workers on ^C
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            return None


def meta_files() -> list[Path]:
    return [MUTANTS / (pattern + ".meta") for pattern in mutmut_config()["only_mutate"]]


def read_metas() -> dict[str, dict]:
    """Per mutated file (relative to the package), mutmut's meta data."""
    out = {}
    for path in meta_files():
        if not path.exists():
            fail(f"mutmut wrote no {path}: see the logs in {LOGS}")
        out[str(path.relative_to(MUTANTS / "dcuav"))[: -len(".meta")]] = json.loads(
            path.read_text()
        )
    return out


def mutmut_phase(budget_s: float, seed: int, jobs: int) -> dict:
    log("mutmut: listing the mutants, collecting which tests cover what")
    rc = run_mutmut([FIRST_RUN], "first", None, jobs)
    if rc != 0:  # a test process that imported the wrong dcuav stops here (mutation_plugin)
        fail(
            f"the first mutmut run exited {rc}: see {LOGS / 'mutmut-first.log'} (if no mutant"
            f" matches {FIRST_RUN} any more, name another in tools/mutation.py)"
        )
    metas = read_metas()
    population = sorted(name for m in metas.values() for name in m["exit_code_by_key"])
    order = population[:]
    random.Random(seed).shuffle(order)
    log(f"{len(population)} mutants; sampling them in a random order (seed {seed})")
    t_start = time.monotonic()  # the budget is for the sample (the listing takes what it takes)
    deadline = t_start + budget_s
    done: list[str] = []
    cut: list[str] = []
    pos, chunk_no, size, rate = 0, 0, 150, None
    while pos < len(order):
        left = deadline - time.monotonic()
        if rate is not None:
            size = min(MAX_CHUNK, int(rate * left * 0.85))
        if size < MIN_CHUNK or left < 120:
            break
        chunk = order[pos : pos + size]
        chunk_no += 1
        t0 = time.monotonic()
        rc = run_mutmut(chunk, f"chunk{chunk_no:02d}", left, jobs)
        took = time.monotonic() - t0
        if rc is None:
            log(f"chunk {chunk_no}: {len(chunk)} mutants cut by the budget: discarded")
            cut = chunk
            break
        if rc != 0:
            fail(f"mutmut exited {rc} on chunk {chunk_no}: see {LOGS}")
        done += chunk
        pos += len(chunk)
        rate = len(done) / (time.monotonic() - t_start)
        log(f"chunk {chunk_no}: {len(chunk)} mutants in {took:.0f} s ({len(done)} done)")
    metas = read_metas()
    status = {}
    for rel, m in metas.items():
        for name, code in m["exit_code_by_key"].items():
            status[name] = (rel, code, m["source_span_by_key"].get(name))
    return {
        "population": population,
        "sample": done,
        "cut": cut,
        "status": status,
        "seconds": time.monotonic() - t_start,
    }


# ---------------------------------------------------------------------------------------------
# 3. The report.
STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests"}
STATUS.update({c: "timeout" for c in (36, 24, -24, 152, 255)})
STATUS.update({34: "skipped", None: "not checked", -11: "segfault", -9: "segfault"})


# A test process that timed out or crashed (segfault: mutmut's name for a signal death) has
# noticed its mutant as surely as a failing test.
DETECTED = ("killed", "timeout", "segfault")


def status_of(code) -> str:
    return STATUS.get(code, "suspicious")


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def diff_of(name: str, rel: str) -> str:
    """mutmut's diff of one mutant of dcuav/`rel` (its function, before and after)."""
    from mutmut.mutation.diff_apply import get_diff_for_mutant

    cwd = os.getcwd()
    os.chdir(PROJECT)  # mutmut reads its config and files from there
    try:
        return get_diff_for_mutant(name, path=Path("dcuav") / rel)
    finally:
        os.chdir(cwd)


def changed_lines(diff: str) -> list[str]:
    return [
        line
        for line in diff.splitlines()
        if line[:1] in "+-" and not line.startswith(("+++", "---"))
    ]


def load_equivalents() -> dict[str, dict]:
    if not EQUIVALENTS.exists():
        return {}
    return tomllib.loads(EQUIVALENTS.read_text()).get("mutant", {})


def write_report(audit: list[dict], mm: dict, seed: int, budget_s: float) -> tuple[float, str]:
    equivalents = load_equivalents()
    sample = mm["sample"]
    full = len(sample) == len(mm["population"])
    per_module: dict[str, dict[str, int]] = {}
    survivors, stale = [], []
    for name in sample:
        rel, code, span = mm["status"][name]
        st = status_of(code)
        row = per_module.setdefault(rel, {})
        if st not in DETECTED:
            diff = diff_of(name, rel)
            changed = [line[1:].strip() for line in changed_lines(diff)]
            plus = [
                c for line, c in zip(changed_lines(diff), changed, strict=True) if line[0] == "+"
            ]
            eq = equivalents.get(name)
            if eq is not None and eq.get("line", "").strip() not in (plus or changed):
                stale.append(name)
                eq = None
            if eq is not None:
                st = "equivalent"
            survivors.append((rel, name, st, span, diff, eq))
        row[st] = row.get(st, 0) + 1
    lines = [
        "# Mutation testing report",
        "",
        f"Generated by `make mutation` (tools/mutation.py) at {time.strftime('%Y-%m-%d %H:%M')}"
        f" on {git_describe()}. mutmut {mutmut_version()}, seed {seed}, budget {budget_s:.0f} s"
        f" (used {mm['seconds']:.0f} s)."
        + (
            f" Then its {mm['rechecked']} mutants not killed were run again with the tests as"
            " they are now (`--recheck`)."
            if mm.get("rechecked")
            else ""
        ),
        "",
        "## The audit's mutants (issue 13)",
        "",
        "| mutant | file | result | time |",
        "| --- | --- | --- | --- |",
    ]
    for r in audit:
        m = r["mutant"]
        lines.append(f"| {m.name} | {m.path} | {r['status']} | {r['seconds']:.0f} s |")
    n_pop = len(mm["population"])
    what = "all of them" if full else f"a simple random sample of {len(sample)}"
    lines += [
        "",
        "## mutmut",
        "",
        f"{n_pop} mutants in {', '.join(sorted(per_module) or ['-'])}; run: {what}"
        + ("" if full or not mm["cut"] else f" ({len(mm['cut'])} more were cut by the budget)")
        + ".",
        "",
        "Kill rate = detected (killed, timed out or crashed) / (sampled - equivalent); 'no tests'"
        " (no test of the selection runs the function) counts as not killed."
        + ("" if full else " Intervals: 95 % Wilson score."),
        "",
        "| module | sampled | killed | timeout, crash | survived | no tests | other | equivalent |"
        " kill rate (non-equivalent) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    total = {"n": 0, "k": 0, "eq": 0}
    for rel in sorted(per_module):
        row = per_module[rel]
        n = sum(row.values())
        k = sum(row.get(d, 0) for d in DETECTED)
        eq = row.get("equivalent", 0)
        other = n - k - eq - row.get("survived", 0) - row.get("no tests", 0)
        total["n"] += n
        total["k"] += k
        total["eq"] += eq
        lines.append(
            f"| {rel} | {n} | {row.get('killed', 0)} | {k - row.get('killed', 0)} | "
            f"{row.get('survived', 0)} | {row.get('no tests', 0)} | {other} | {eq} | "
            f"{rate_text(k, n - eq, full)} |"
        )
    rate_all = total["k"] / max(1, total["n"] - total["eq"])
    headline = rate_text(total["k"], total["n"] - total["eq"], full)
    lines.append(
        f"| **all** | {total['n']} | {total['k']} (detected) | | | | | {total['eq']} | "
        f"**{headline}** |"
    )
    if stale:
        lines += [
            "",
            f"Stale entries of tools/mutation_equivalents.toml (the mutant of that name is now"
            f" another one; not used): {', '.join(stale)}",
        ]
    lines += ["", "## Surviving mutants of the sample", ""]
    if not survivors:
        lines.append("None.")
    for rel, name, st, span, diff, eq in sorted(survivors, key=lambda s: (s[0], s[3] or [0])):
        where = f"{rel}:{span[0]}" if span else rel
        lines += [f"### `{name}` ({st}) {where}", ""]
        if eq is not None:
            lines += [f"Equivalent: {eq['reason']}", ""]
        lines += ["```diff", *changed_lines(diff), "```", ""]
    (OUT / "report.md").write_text("\n".join(lines) + "\n")
    return rate_all, headline


def rate_text(k: int, n: int, full: bool) -> str:
    if n == 0:
        return "-"
    if full:
        return f"{100 * k / n:.1f} % ({k}/{n})"
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.1f} % ({k}/{n}; 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)"


def git_describe() -> str:
    out = subprocess.run(
        ["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
        capture_output=True,
        text=True,
    )
    return out.stdout.strip() or "?"


def mutmut_version() -> str:
    from importlib.metadata import version

    return version("mutmut")


def recheck(state: dict, jobs: int) -> None:
    """The last run's sampled mutants that were not killed, run again with the tests as they
    are now (copied into the project; the mutated modules are the run's). Tests are only ever
    added or strengthened, so a killed mutant stays killed: the sample's figures are then
    those of the current tests. The audit's mutants are not run again."""
    mm = state["mutmut"]
    names = [n for n in mm["sample"] if status_of(mm["status"][n][1]) not in DETECTED]
    log(f"recheck: {len(names)} mutants of the sample with the current tests")
    LOGS.mkdir(exist_ok=True)
    shutil.rmtree(PROJECT / "tests")
    copy_files([f for f in repo_files() if f.startswith("tests/")], PROJECT)
    rc = run_mutmut(names, "recheck", None, jobs)
    if rc != 0:
        fail(f"mutmut exited {rc} on the recheck: see {LOGS / 'mutmut-recheck.log'}")
    # Only these: mutmut forgets the results of every mutant whose tests changed.
    again = set(names)
    for rel, m in read_metas().items():
        for name, code in m["exit_code_by_key"].items():
            if name in again:
                mm["status"][name] = (rel, code, m["source_span_by_key"].get(name))
    mm["rechecked"] = len(names)
    (OUT / "run.json").write_text(json.dumps(state))


# ---------------------------------------------------------------------------------------------
def main() -> None:
    budget_s = float(os.environ.get("MUTATION_BUDGET_S", "2100"))
    seed = int(os.environ.get("MUTATION_SEED", "1"))
    jobs = int(os.environ.get("MUTATION_JOBS", "2"))
    if sys.argv[1:] in (["--report"], ["--recheck"]):
        state = json.loads((OUT / "run.json").read_text())
        audit = [dict(r, mutant=AuditMutant(**r["mutant"])) for r in state["audit"]]
        if sys.argv[1] == "--recheck":
            recheck(state, jobs)
        rate, headline = write_report(audit, state["mutmut"], state["seed"], state["budget_s"])
        log(f"kill rate of the non-equivalent mutants: {headline}; {OUT / 'report.md'}")
        return
    OUT.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(LOGS, ignore_errors=True)
    LOGS.mkdir()
    files = repo_files()
    log(f"audit mutants: {len(AUDIT_MUTANTS)}, tests {' '.join(test_files())}")
    prepare_audit(files)  # both copies first: the tests may be edited while this runs
    prepare_project(files)
    audit = run_audit()
    mm = mutmut_phase(budget_s, seed, jobs)
    state = {
        "audit": [dict(r, mutant=dataclasses.asdict(r["mutant"])) for r in audit],
        "mutmut": mm,
        "seed": seed,
        "budget_s": budget_s,
    }
    (OUT / "run.json").write_text(json.dumps(state))
    rate, headline = write_report(audit, mm, seed, budget_s)
    log(f"kill rate of the non-equivalent mutants: {headline}")
    log(f"report: {OUT / 'report.md'}")
    bad = [r["mutant"].name for r in audit if r["status"] != "killed"]
    if bad:
        fail(f"audit mutants not killed: {bad}")


if __name__ == "__main__":
    main()
