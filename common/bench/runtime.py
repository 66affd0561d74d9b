"""`dcuav bench runtime`: what the Zenoh runtime costs, against the in-process loop.

For Case 2 and a 10-UAV crossing grid (`grid_scenario`), each run `--repeats` times in
lockstep with one OS process per role (`dcuav.common.runtime.launch.run_multiprocess`, no logger):

- replanning latency: the wall time from the GCU detecting a conflict (a verdict asking for
  another plan, from monitoring or from a review) to the UAV acknowledging the approval of
  its new plan, i.e. holding a new approved plan. It covers the GCU's search for intermediate
  goals, the UAV's planning and every message in between (`GcuNode.replan_latencies_s`).
  Median and p95 over every negotiation of every repeat;
- wall time of the whole run (`run_multiprocess`, what `dcuav run` calls, from this process:
  starting every process, the flight, the end; the CLI's own start-up is not in it), and
  of the flight alone (the GCU's loop from the first tick to the summary, from run.json),
  medians;
- the baselines, timed in the same invocation: the in-process loop (`dcuav.gcu.sim.run_scenario`),
  and the same multiprocess run with every process started as a fresh interpreter instead
  of forked from the fork server (`dcuav.common.runtime.forkserver`);
- memory: the peak of the summed proportional set size (PSS: shared pages divided among the
  processes that share them) of the run's processes (this process, the launcher, left out),
  sampled every 50 ms in one more run of each kind.

Every run must give the in-process summary (checked: a benchmark of a wrong run is void).
"""

from __future__ import annotations

import json
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

GRID_SPAN_M = (10.0, 40.0)


def alternated(i: int, kinds: tuple) -> tuple:
    """The kinds of run to time in round `i`: in order in even rounds, reversed in odd ones,
    so that neither kind always goes first (a machine that warms up or slows down over a
    round weighs on both alike)."""
    return kinds if i % 2 == 0 else kinds[::-1]


def grid_scenario_dict(per_side: int = 5) -> dict:
    """2 x `per_side` UAVs on a crossing grid at one altitude: `per_side` fly east along
    y lanes, as many fly north along x lanes offset by 1 m, so every lane crosses every other
    and the GCU must deconflict them (each approved plan is traffic for the others)."""
    if per_side < 2:
        raise ValueError(f"per_side must be >= 2, got {per_side}")
    lo, hi = GRID_SPAN_M
    lanes = [lo + (hi - lo) * i / (per_side - 1) for i in range(per_side)]
    uavs = [{"id": f"e{i}", "start_m": [3.0, y, 10.0], "goal_m": [47.0, y, 10.0]}
            for i, y in enumerate(lanes)]  # fmt: skip
    uavs += [{"id": f"n{i}", "start_m": [x + 1.0, 3.0, 10.0], "goal_m": [x + 1.0, 47.0, 10.0]}
             for i, x in enumerate(lanes)]  # fmt: skip
    what = f"{2 * per_side} UAVs crossing a grid of lanes at one altitude"
    return _scene(f"grid{2 * per_side}", what, [50, 50, 30], uavs)


def _scene(name: str, description: str, bounds_max_m: list, uavs: list[dict]) -> dict:
    """A generated scene of UAVs only: N = 10, dt = 1 s, the paper's parameters, 120 s, a
    safety radius of 0.5 m, the world from the origin to `bounds_max_m`."""
    return {
        "scenario": {
            "name": name,
            "description": description,
            "steps": 10,
            "dt_s": 1.0,
            "params": "paper",
            "duration_s": 120,
            "safety_radius_m": 0.5,
        },
        "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": bounds_max_m},
        "uav": uavs,
    }


def grid_scenario_toml(per_side: int = 5) -> str:
    """`grid_scenario_dict` as a TOML file's text (what the UAV processes load)."""
    from dcuav.common.domain.scenario import to_toml

    return to_toml(grid_scenario_dict(per_side))


def ring_scenario_dict(uavs: int = 10, radius_m: float = 15.0) -> dict:
    """`uavs` UAVs evenly on a horizontal ring of `radius_m`, each flying to the point of the
    ring opposite its start, which is where the UAV opposite starts: an antipodal swap, every
    route through the centre (the dense-traffic scene of issue 17)."""
    if uavs < 2 or uavs % 2:
        raise ValueError(f"uavs must be even and >= 2, got {uavs}")
    c = radius_m + 5.0
    out = []
    for i in range(uavs):
        a = 2.0 * math.pi * i / uavs
        x, y = radius_m * math.cos(a), radius_m * math.sin(a)
        start = [round(c + x, 3), round(c + y, 3), 10.0]
        goal = [round(c - x, 3), round(c - y, 3), 10.0]
        out.append({"id": f"r{i:02d}", "start_m": start, "goal_m": goal})
    name = f"ring{uavs}" if radius_m == 15.0 else f"ring{uavs}-r{radius_m:g}"
    what = f"{uavs} UAVs on a ring swap places with the UAV opposite"
    return _scene(name, what, [2 * c, 2 * c, 20], out)


def crossroads_scenario_dict(uavs: int = 50) -> dict:
    """`uavs` UAVs on the four arms of a crossing (west, east, south, north of the centre of a
    100 x 100 m world, at one altitude), three lanes 3 m apart and rows 5 m apart from 15 m
    out, each flying through the crossing to the mirror point of its start, where a UAV of the
    opposite arm starts (the 4-way crossing of issue 17)."""
    if not 4 <= uavs <= 60:
        raise ValueError(f"uavs must be within 4 .. 60, got {uavs}")
    c = 50.0
    arms = (("w", (-1, 0)), ("e", (1, 0)), ("s", (0, -1)), ("n", (0, 1)))
    out = []
    for k, (name, (dx, dy)) in enumerate(arms):
        for j in range(uavs // 4 + (1 if k < uavs % 4 else 0)):
            row, lane = divmod(j, 3)
            along, across = 15.0 + 5.0 * row, 3.0 * (lane - 1)
            x, y = c + dx * along + dy * across, c + dy * along + dx * across
            out.append({"id": f"{name}{j:02d}", "start_m": [x, y, 10.0],
                        "goal_m": [2 * c - x, 2 * c - y, 10.0]})  # fmt: skip
    what = f"{uavs} UAVs from four arms through one 4-way crossing"
    return _scene(f"crossroads{uavs}", what, [100, 100, 20], sorted(out, key=lambda u: u["id"]))


def shuffle_scenario_dict(seed: int = 0, per_side: int = 5, spacing_m: float = 4.0) -> dict:
    """per_side x per_side UAVs on a square grid `spacing_m` apart at one altitude, each flying
    to the start of another: a random derangement of the starts (seeded), so the moves form
    cycles of every length, not only swaps."""
    if per_side < 2:
        raise ValueError(f"per_side must be >= 2, got {per_side}")
    rng = np.random.default_rng(seed)
    pts = [[10.0 + spacing_m * i, 10.0 + spacing_m * j, 10.0]
           for i in range(per_side) for j in range(per_side)]  # fmt: skip
    n = len(pts)
    perm = rng.permutation(n)
    while np.any(perm == np.arange(n)):  # a derangement: nobody stays (expected e tries)
        perm = rng.permutation(n)
    side = 20.0 + spacing_m * (per_side - 1)
    uavs = [{"id": f"u{i:02d}", "start_m": pts[i], "goal_m": pts[int(perm[i])]}
            for i in range(n)]  # fmt: skip
    what = f"{n} UAVs on a grid, each to another's start (seed {seed})"
    return _scene(f"shuffle{n}-{seed}", what, [side, side, 20], uavs)


def descendants(pid: int) -> list[int]:
    """The pids of every live descendant of `pid` (Linux /proc), children first."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        parents.setdefault(ppid, []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _rollup_kb(pid: int) -> tuple[int, int]:
    """(PSS, RSS) in kB of a process, from /proc/PID/smaps_rollup ((0, 0): gone, unreadable)."""
    pss = rss = 0
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = int(line.split()[1])
            elif line.startswith("Rss:"):
                rss = int(line.split()[1])
    except (OSError, ValueError):
        pass
    return pss, rss


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


class PeakMemory:
    """While entered, a thread samples every `period_s` the summed PSS and RSS of every live
    descendant of this process (a run's processes; this process left out): `pss_mb` and
    `rss_mb` are the peaks of those sums (NaN without /proc), `processes` the most seen at
    once, `per_process` each process ever seen with its last name (/proc/PID/comm,
    ``dcuav-NAME`` for a forked child) and its own peak PSS in MB, `samples` how many were
    taken. PSS divides each shared page among the processes that share it, so its sum is what
    the run costs. A process's own peak, not its PSS at the summed peak: that sample can
    miss it (a UAV not yet forked, or gone)."""

    def __init__(self, period_s: float = 0.05) -> None:
        self.period_s = float(period_s)
        self.pss_mb = self.rss_mb = float("nan")
        self.processes = self.samples = 0
        self._seen: dict[int, tuple[str, float]] = {}
        self._done = None
        self._thread = None

    def _sample(self) -> None:
        import os

        me, peak_pss, peak_rss = os.getpid(), 0, 0
        while not self._done.wait(self.period_s):
            pids = descendants(me)
            rows = [(p, *_rollup_kb(p)) for p in pids]
            pss, rss = sum(r[1] for r in rows), sum(r[2] for r in rows)
            self.samples += 1
            self.processes = max(self.processes, sum(1 for r in rows if r[1] > 0))
            peak_pss, peak_rss = max(peak_pss, pss), max(peak_rss, rss)
            self.pss_mb, self.rss_mb = peak_pss / 1024, peak_rss / 1024
            for p, kb, _ in rows:
                if kb > 0:  # the name read anew: a forked child renames itself after the fork
                    name, peak = self._seen.get(p, ("", 0.0))
                    self._seen[p] = (_comm(p) or name, max(kb / 1024, peak))

    @property
    def per_process(self) -> list[tuple[str, float]]:
        """(name, peak PSS in MB) of every process seen, in the order first seen."""
        return list(self._seen.values())

    def __enter__(self) -> PeakMemory:
        import threading

        if Path("/proc/self/smaps_rollup").exists():
            self._done = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self._done.set()
            self._thread.join(timeout=30.0)


def peak_pss_mb(scenario: str, *, fork: bool, reference: dict | None = None) -> float:
    """The peak summed PSS (MB) of one multiprocess run's processes (NaN without /proc); with
    `reference`, the run must give that summary."""
    from dcuav.common.runtime.launch import run_multiprocess

    with PeakMemory(0.05) as mem, tempfile.TemporaryDirectory(prefix="dcuav-bench-") as tmp:
        summary = run_multiprocess(scenario, tmp, record=False, progress=False, fork=fork)
    if reference is not None and summary != reference:
        raise RuntimeError(f"{scenario}: a sampled run differs from the in-process one")
    return mem.pss_mb


def _percentile(samples: list[float], q: float) -> float:
    return float(np.percentile(samples, q)) if samples else float("nan")


def bench_scene(scenario: str, repeats: int) -> dict:
    """Medians of `repeats` in-process and multiprocess runs of `scenario` (name or path)."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.runtime.launch import run_multiprocess
    from dcuav.gcu.sim import run_scenario

    sc = Scenario.load(scenario)
    base, total, fresh, flight, latencies = [], [], [], [], []
    reference = None
    for i in range(repeats):
        t0 = time.perf_counter()
        reference = run_scenario(sc).summary
        base.append(time.perf_counter() - t0)
        for fork, walls in alternated(i, ((True, total), (False, fresh))):
            with tempfile.TemporaryDirectory(prefix="dcuav-bench-") as tmp:
                t0 = time.perf_counter()
                summary = run_multiprocess(scenario, tmp, record=False, progress=False, fork=fork)
                walls.append(time.perf_counter() - t0)
                run = json.loads((Path(tmp) / "run.json").read_text())
            if summary != reference:
                raise RuntimeError(f"{sc.name}: a multiprocess run differs from the in-process one")
            if fork:
                flight.append(run["flight_time_s"])
                latencies += run["replan_latency_s"]
    return {
        "scenario": sc.name,
        "uavs": len(sc.uavs),
        "ok": bool(reference["ok"]),
        "sim_time_s": reference["sim_time_s"],
        "repeats": repeats,
        "in_process_wall_s": statistics.median(base),
        "multiprocess_wall_s": statistics.median(total),
        "fresh_wall_s": statistics.median(fresh),
        "peak_pss_mb": peak_pss_mb(scenario, fork=True, reference=reference),
        "fresh_peak_pss_mb": peak_pss_mb(scenario, fork=False, reference=reference),
        "multiprocess_flight_s": statistics.median(flight),
        "replans": len(latencies) / repeats,  # per run (latencies pool every run's replans)
        "replan_latency_median_s": _percentile(latencies, 50),
        "replan_latency_p95_s": _percentile(latencies, 95),
    }


def run_bench(args) -> int:
    from dcuav.common.runtime.process import CliError

    if args.repeats < 1:
        raise CliError(f"--repeats must be >= 1, got {args.repeats}")
    if args.grid < 2:
        raise CliError(f"--grid must be >= 2, got {args.grid}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="dcuav-bench-") as tmp:
        if args.grid == 5:
            grid = "grid10"  # the shipped scene (scenarios/grid10.toml is this generator's)
        else:
            grid = Path(tmp) / f"grid{2 * args.grid}.toml"
            grid.write_text(grid_scenario_toml(args.grid))
        for scenario in (args.scenario, str(grid)):
            rows.append(bench_scene(scenario, args.repeats))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"dcuav bench runtime: lockstep, one process per role, medians of {args.repeats} runs")
    head = (
        f"{'scenario':<10} {'uavs':>4} {'sim s':>6} {'in-proc s':>9} {'run s':>11} "
        f"{'flight s':>8} {'replans':>7} {'latency med ms':>14} {'p95 ms':>7}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['scenario']:<10} {r['uavs']:>4} {r['sim_time_s']:>6.0f} "
            f"{r['in_process_wall_s']:>9.2f} {r['multiprocess_wall_s']:>11.2f} "
            f"{r['multiprocess_flight_s']:>8.2f} {r['replans']:>7g} "
            f"{1e3 * r['replan_latency_median_s']:>14.1f} {1e3 * r['replan_latency_p95_s']:>7.1f}"
        )
    print(
        "run s: run_multiprocess from this process (its processes' start-up included, not the "
        "CLI's); flight s: the GCU's loop; "
        "latency: conflict detected -> new plan approved and held by the UAV"
    )
    print("processes forked from the fork server vs started fresh (same invocation):")
    print(f"{'scenario':<10} {'forked s':>8} {'fresh s':>8} {'ratio':>6} "
          f"{'forked MB':>9} {'fresh MB':>8} {'ratio':>6}")  # fmt: skip
    for r in rows:
        print(
            f"{r['scenario']:<10} {r['multiprocess_wall_s']:>8.2f} {r['fresh_wall_s']:>8.2f} "
            f"{r['multiprocess_wall_s'] / r['fresh_wall_s']:>6.2f} "
            f"{r['peak_pss_mb']:>9.0f} {r['fresh_peak_pss_mb']:>8.0f} "
            f"{r['peak_pss_mb'] / r['fresh_peak_pss_mb']:>6.2f}"
        )
    print("s: median whole run; MB: peak summed PSS of the run's processes (one sampled run)")
    return 0


def register_bench(sub) -> None:
    p = sub.add_parser(
        "runtime",
        help="Zenoh runtime: replanning latency and lockstep wall time (Case 2, 10 UAVs)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--repeats", type=int, default=3, help="runs per scene (default 3)")
    p.add_argument("--scenario", default="case2", help="the single-UAV scene (default case2)")
    p.add_argument(
        "--grid", type=int, default=5, metavar="K",
        help="the multi-UAV scene: 2 x K UAVs on a crossing grid (default 5, 10 UAVs)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run_bench)
