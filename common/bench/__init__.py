"""`dcuav bench ...`: the benchmarks the project ships.

Each benchmark measures against a baseline timed in the same run and reports medians (the
machines are shared and noisy). A module listed in `_BENCH_MODULES` exposes
``register_bench(subparsers)``.
"""

from __future__ import annotations

import importlib
import statistics
import time
from collections.abc import Callable

_BENCH_MODULES = (
    "dcuav.common.bench.planner",  # planner
    "dcuav.common.bench.recording",  # recording
    "dcuav.common.bench.avoidance",  # avoidance
    "dcuav.common.bench.runtime",  # runtime (Zenoh: replanning latency, lockstep wall time)
    "dcuav.common.bench.faults",  # faults (kills, stalls, a lossy bus: the runtime's verdicts)
    "dcuav.common.bench.tracking",  # tracking (the rigid-body plant in the wind: plan vs flight)
    "dcuav.common.bench.fleet",  # fleet (one GCU, many UAVs: x real time and its scaling)
    "dcuav.common.bench.traffic",  # traffic (dense swaps and crossings: does it flow)
)


def register(sub) -> None:
    parser = sub.add_parser("bench", help="run a shipped benchmark")
    bench_sub = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name in _BENCH_MODULES:
        importlib.import_module(name).register_bench(bench_sub)


def median_time_s(fn: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    """Median wall time of `fn()` over `repeats` calls, and every sample."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples), samples
