"""`dcuav bench traffic`: dense multi-UAV scenes where every goal is another UAV's start,
flown in-process with the GCU's make-way rule (and, with --baseline, without it, in the same
run).

Scenes (generators in `dcuav.common.bench.runtime`, ``duration_s`` from --duration):

- rings: `ring_scenario_dict(n, r)`, antipodal swaps of 4, 6, 8, 12, 16, 24, 30 UAVs on
  radii 6, 10, 20 m (every route through the centre);
- crossroads: `crossroads_scenario_dict(n)`, 8, 16, 24, 32, 40, 60 UAVs from four arms through
  one crossing;
- shuffles: `shuffle_scenario_dict(seed)`, 25 UAVs on a 5 x 5 grid 4 m apart, each to the start
  of another (a random derangement: cycles of every length), seeds 0-7.

Per scene and rule: ok, goals reached, the simulated time the run ended at (every goal
reached, or the duration), the least clearance of any flight (exact, against the other UAVs'
flown paths), collisions, make-way requests, wall time. `--quick`: three small scenes.
Exit 1 if a scene flown with the rule is not ok or any flight collides (docs/traffic.md).
"""

from __future__ import annotations

import json
import time

RING_SIZES = (4, 6, 8, 12, 16, 24, 30)
RING_RADII_M = (6.0, 10.0, 20.0)
CROSSROADS_SIZES = (8, 16, 24, 32, 40, 60)
SHUFFLE_SEEDS = tuple(range(8))


def scenes(*, quick: bool = False) -> list[tuple[str, dict]]:
    """(group, scenario dict) of the benchmark, in order."""
    from dcuav.common.bench.runtime import (
        crossroads_scenario_dict,
        ring_scenario_dict,
        shuffle_scenario_dict,
    )

    if quick:
        return [("ring", ring_scenario_dict(6, 10.0)), ("crossroads", crossroads_scenario_dict(8)),
                ("shuffle", shuffle_scenario_dict(0, per_side=3))]  # fmt: skip
    out = [("ring", ring_scenario_dict(n, r)) for n in RING_SIZES for r in RING_RADII_M]
    out += [("crossroads", crossroads_scenario_dict(n)) for n in CROSSROADS_SIZES]
    out += [("shuffle", shuffle_scenario_dict(seed)) for seed in SHUFFLE_SEEDS]
    return out


def fly_one(group: str, data: dict, *, make_way: bool, duration_s: float) -> dict:
    """One scene flown in-process; its row."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.gcu.sim import run_scenario

    data = {**data, "scenario": {**data["scenario"], "duration_s": duration_s}}
    sc = Scenario.from_dict(data)
    t0 = time.perf_counter()
    res = run_scenario(sc, make_way=make_way)
    wall = time.perf_counter() - t0
    uavs = res.summary["uavs"].values()
    return {
        "group": group,
        "scene": sc.name,
        "uavs": len(sc.uavs),
        "rule": "make way" if make_way else "none",
        "ok": bool(res.summary["ok"]),
        "reached": sum(bool(u["reached"]) for u in uavs),
        "end_s": float(res.summary["sim_time_s"]),
        "min_clearance_m": min(float(u["min_clearance_m"]) for u in uavs),
        "collisions": sum(int(u["collisions"]) for u in uavs),
        "make_way": sum(1 for e in res.events if e["kind"] == "hold" and "make way" in e["text"]),
        "wall_s": wall,
    }


def run_bench(args) -> int:
    rows = []
    todo = scenes(quick=args.quick)
    rules = (True, False) if args.baseline else (True,)
    for i, (group, data) in enumerate(todo, start=1):
        for rule in rules:
            row = fly_one(group, data, make_way=rule, duration_s=args.duration)
            rows.append(row)
            line = (f"  [{i}/{len(todo)}] {row['scene']} ({row['rule']}): "
                    f"{'ok' if row['ok'] else 'NOT ok'}, {row['reached']}/{row['uavs']} goals, "
                    f"ended at {row['end_s']:g} s, {row['wall_s']:.1f} s wall")  # fmt: skip
            print(line, flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
        return _verdict(rows)
    print(f"dcuav bench traffic: in-process, duration {args.duration:g} s, safety radius 0.5 m")
    print(f"{'scene':>18} {'uavs':>4} {'rule':>8} {'ok':>3} {'reached':>7} {'end s':>6} "
          f"{'min clr m':>9} {'coll':>4} {'make way':>8} {'wall s':>6}")  # fmt: skip
    for r in rows:
        print(f"{r['scene']:>18} {r['uavs']:>4} {r['rule']:>8} {'yes' if r['ok'] else 'no':>3} "
              f"{r['reached']:>7} {r['end_s']:>6g} {r['min_clearance_m']:>9.3f} "
              f"{r['collisions']:>4} {r['make_way']:>8} {r['wall_s']:>6.1f}")  # fmt: skip
    ruled = [r for r in rows if r["rule"] == "make way"]
    print(f"with the rule: {sum(r['ok'] for r in ruled)} of {len(ruled)} scenes ok; collisions in "
          f"all runs: {sum(r['collisions'] for r in rows)}")  # fmt: skip
    if args.baseline:
        base = [r for r in rows if r["rule"] == "none"]
        print(f"without it: {sum(r['ok'] for r in base)} of {len(base)} ok, "
              f"{sum(r['uavs'] - r['reached'] for r in base)} goals not reached")  # fmt: skip
    return _verdict(rows)


def _verdict(rows: list[dict]) -> int:
    bad = [r for r in rows if r["collisions"] or (r["rule"] == "make way" and not r["ok"])]
    return 1 if bad else 0


def register_bench(sub) -> None:
    p = sub.add_parser(
        "traffic",
        help="dense multi-UAV scenes (swaps, crossings, shuffles) with the make-way rule",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--quick", action="store_true", help="three small scenes only")
    p.add_argument(
        "--baseline", action="store_true", help="also fly every scene without the make-way rule"
    )
    p.add_argument(
        "--duration", type=float, default=300.0, help="each scene's duration_s (default 300)"
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run_bench)
