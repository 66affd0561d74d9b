"""`dcuav bench faults`: the multiprocess runtime under faults, cell by cell.

A matrix of fault x clock x fleet, each cell run `--runs` times as a real ``dcuav run`` (its
own process tree, its recording on):

- faults: ``none``; ``kill-uav`` (one UAV SIGKILLed once the run flies); ``stop-uav`` (one
  UAV stopped for `STOP_S`, SIGSTOP then SIGCONT: slower than the former 1 s lease, well
  inside the 10 s one); ``kill-logger`` (the logger SIGKILLed); ``net`` (every process's
  messages with `NET_FAULTS`: 5 % loss, 50 ms delay, 10 ms jitter, 1 % duplicates:
  `dcuav.common.net.faults`);
- clocks: ``lockstep`` and ``realtime`` (``--rate 1``: the scenarios' dt_s = 1 s per wall second,
  really real time; faster, a 50 ms delay leaves no time for a negotiation within a tick);
- fleets: ``case2`` (1 UAV), ``crossing`` (4), ``grid10`` (10, `grid_scenario`).

Per cell it prints: runs; runs where the fault was injected (the logger is killed only once
its file exists: before that it has kept nothing, and a lockstep run may be over); ended by
themselves (before `RUN_TIMEOUT_S`); the right exit code
(`expected_exit`: 0, or 1 when a UAV was killed, 2 when the logger was); a summary written;
collisions between UAVs that kept reporting (UAV pairs, neither lost, whose flown paths come
closer than two safety radii: sampled every `SAMPLE_S` between the reports, so an independent
computation, not the GCU's); recordings that ``rerun rrd verify`` accepts; processes left
(any process of the run's tree still alive 10 s after the launcher exited). Targets (issue 14):
100 % ended and right, 0 collisions, 0 processes left, recordings that verify, with 5 % loss and
50 ms delay in real time.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FAULTS = ("none", "kill-uav", "stop-uav", "kill-logger", "net")
CLOCKS = ("lockstep", "realtime")
FLEETS = ("case2", "crossing", "grid10")
RATE_HZ = 1.0  # real time: one step of dt_s = 1 s per wall-clock second
STOP_S = 3.0
NET_FAULTS = "drop=0.05,delay_ms=50,jitter_ms=10,dup=0.01"
RUN_TIMEOUT_S = 300.0
LEFT_GRACE_S = 10.0
SAMPLE_S = 0.01
VICTIM = {"case2": "uav1", "crossing": "west", "grid10": "e0"}


def expected_exit(fault: str) -> int:
    """The exit code a correct ``dcuav run`` gives under `fault`."""
    return {"kill-uav": 1, "kill-logger": 2}.get(fault, 0)


@dataclass
class Outcome:
    injected: bool
    ended: bool
    code: int | None
    summary: bool
    collisions: int
    verified: bool
    left: int
    wall_s: float


def uav_collisions(summary: dict, safety_radius_m: float) -> int:
    """Pairs of UAVs, neither lost, whose flown paths (straight between reports) come closer
    than 2 safety radii, sampled every `SAMPLE_S` (module docstring)."""
    paths = {
        u: np.asarray(v["flown"], float) for u, v in summary["uavs"].items() if not v.get("lost")
    }
    if len(paths) < 2:
        return 0
    t_end = max(p[-1, 0] for p in paths.values())
    times = np.arange(0.0, t_end + SAMPLE_S, SAMPLE_S)
    at = {u: np.stack([np.interp(times, p[:, 0], p[:, i]) for i in (1, 2, 3)], 1)
          for u, p in paths.items()}  # fmt: skip
    hits = 0
    for a, b in itertools.combinations(sorted(at), 2):
        if np.min(np.linalg.norm(at[a] - at[b], axis=1)) < 2 * safety_radius_m - 1e-9:
            hits += 1
    return hits


def _alive(pid: int, start: str) -> bool:
    """`pid` is alive and is the process first seen (its start time), not a reused pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return stat[0] != "Z" and stat[19] == start


def _start_time(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def role_pid(pids: list[int], role: str) -> int | None:
    """The pid among `pids` of the process named after `role` (``dcuav-<role>``, as the
    fork server names its children)."""
    for pid in pids:
        try:
            if Path(f"/proc/{pid}/comm").read_text().strip() == f"dcuav-{role}"[:15]:
                return pid
        except OSError:
            continue
    return None


def run_cell_once(scenario: str, fault: str, clock: str, victim: str, out: Path) -> Outcome:
    """One ``dcuav run`` of `scenario` under `fault` and `clock` (module docstring)."""
    from dcuav.common.bench.runtime import descendants
    from dcuav.common.domain.scenario import Scenario

    args = [sys.executable, "-m", "dcuav.common.cli", "run", scenario, "--out", str(out)]
    if clock == "realtime":
        args += ["--rate", f"{RATE_HZ:g}"]
    if fault == "net":
        args += ["--faults", NET_FAULTS]
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    env["PYTHONUNBUFFERED"] = "1"
    t0 = time.monotonic()
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    seen: dict[int, str] = {}
    stop = threading.Event()
    injected = [fault in ("none", "net")]
    recording = out / "recording.rrd"

    def watch() -> None:  # every process of the run's tree, while it runs
        while not stop.wait(0.05):
            pids = descendants(proc.pid)
            for pid in pids:
                if pid not in seen and (start := _start_time(pid)) is not None:
                    seen[pid] = start
            # The logger is killed once it has saved (its file exists): before, it has kept
            # nothing (rerun still starting); in lockstep that is often after the flight.
            if fault == "kill-logger" and not injected[0] and recording.is_file():
                pid = role_pid(pids, "recorder")
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    injected[0] = True

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    timer = threading.Timer(RUN_TIMEOUT_S, proc.kill)
    timer.start()
    try:
        for line in proc.stderr:
            if not injected[0] and "step" in line and fault in ("kill-uav", "stop-uav"):
                role = victim
                pid = role_pid(descendants(proc.pid), role)
                if pid is not None:
                    if fault == "stop-uav":
                        os.kill(pid, signal.SIGSTOP)
                        time.sleep(STOP_S)
                        os.kill(pid, signal.SIGCONT)
                    else:
                        os.kill(pid, signal.SIGKILL)
                    injected[0] = True
        code = proc.wait()
    finally:
        timer.cancel()
        stop.set()
        watcher.join(5.0)
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    wall = time.monotonic() - t0
    ended = wall < RUN_TIMEOUT_S and code >= 0
    deadline = time.monotonic() + LEFT_GRACE_S
    while any(_alive(p, s) for p, s in seen.items()) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [p for p, s in seen.items() if _alive(p, s)]
    for pid in left:  # the bench cleans up what the run left (and counts it)
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    summary_path = out / "summary.json"
    collisions = 0
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        collisions = uav_collisions(summary, Scenario.load(scenario).safety_radius_m)
    return Outcome(
        injected=injected[0],
        ended=ended,
        code=code,
        summary=summary_path.is_file(),
        collisions=collisions,
        verified=verify_recording(out / "recording.rrd"),
        left=len(left),
        wall_s=wall,
    )


def verify_recording(path: Path) -> bool:
    """``rerun rrd verify`` accepts `path` (False when it is missing)."""
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if not path.is_file() or rerun is None:
        return False
    res = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, timeout=120)
    return res.returncode == 0


def run_bench(args) -> int:
    from dcuav.common.bench.runtime import grid_scenario_toml

    faults = args.faults or list(FAULTS)
    clocks = args.clocks or list(CLOCKS)
    fleets = args.fleets or list(FLEETS)
    rows = []
    with tempfile.TemporaryDirectory(prefix="dcuav-bench-faults-") as tmp:
        grid = Path(tmp) / "grid10.toml"
        grid.write_text(grid_scenario_toml(5))
        cells = list(itertools.product(faults, clocks, fleets))
        for n, (fault, clock, fleet) in enumerate(cells, 1):
            scenario = str(grid) if fleet == "grid10" else fleet
            outcomes = []
            for i in range(args.runs):
                out = Path(tmp) / f"{fault}-{clock}-{fleet}-{i}"
                outcomes.append(run_cell_once(scenario, fault, clock, VICTIM[fleet], out))
                shutil.rmtree(out, ignore_errors=True)
            want = expected_exit(fault)
            row = {
                "fault": fault,
                "clock": clock,
                "fleet": fleet,
                "runs": len(outcomes),
                "injected": sum(o.injected for o in outcomes),
                "ended": sum(o.ended for o in outcomes),
                "right_exit": sum(o.code == (want if o.injected else 0) for o in outcomes),
                "summary": sum(o.summary for o in outcomes),
                "collisions": sum(o.collisions for o in outcomes),
                "verified": sum(o.verified for o in outcomes),
                "left": sum(o.left for o in outcomes),
                "wall_s": float(np.median([o.wall_s for o in outcomes])),
                "codes": [o.code for o in outcomes],
            }
            rows.append(row)
            if not args.json:
                print(f"[{n}/{len(cells)}] {_line(row)}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(_table(rows))
    ok = all(r["ended"] == r["runs"] == r["right_exit"] == r["injected"] == r["verified"]
             and r["collisions"] == 0 and r["left"] == 0 for r in rows)  # fmt: skip
    return 0 if ok else 1


def _line(r: dict) -> str:
    return (f"{r['fault']:<11} {r['clock']:<8} {r['fleet']:<8} runs {r['runs']} injected "
            f"{r['injected']} ended "
            f"{r['ended']} right exit {r['right_exit']} summary {r['summary']} collisions "
            f"{r['collisions']} verified {r['verified']} left {r['left']} "
            f"({r['wall_s']:.1f} s, exit {r['codes']})")  # fmt: skip


def _table(rows: list[dict]) -> str:
    head = (
        "| fault | clock | fleet | runs | fault injected | ended | right exit | summary "
        "| UAV collisions | recordings verified | processes left | median wall s |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            f"| {r['fault']} | {r['clock']} | {r['fleet']} | {r['runs']} | {r['injected']} | "
            f"{r['ended']} | "
            f"{r['right_exit']} | {r['summary']} | {r['collisions']} | {r['verified']} | "
            f"{r['left']} | {r['wall_s']:.1f} |"
        )
    return "\n".join(lines)


def register_bench(sub) -> None:
    p = sub.add_parser(
        "faults",
        help="the multiprocess runtime under process kills, stalls and a lossy bus",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--runs", type=int, default=1, help="runs per cell (default 1)")
    p.add_argument("--faults", nargs="+", choices=FAULTS, help="only these faults")
    p.add_argument("--clocks", nargs="+", choices=CLOCKS, help="only these clocks")
    p.add_argument("--fleets", nargs="+", choices=FLEETS, help="only these fleets")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run_bench)
