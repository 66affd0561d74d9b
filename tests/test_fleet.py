"""One GCU, many UAVs (issue 17): the broad phase (`dcuav.gcu.broadphase`) against the exact
check on the whole world, the supervisor with it against the supervisor without (every
message, approval and summary identical), and `dcuav bench fleet`."""

from __future__ import annotations

import collections
import dataclasses
import json
import math

import numpy as np
import pytest

from dcuav.common.bench.fleet import (
    fit_exponent,
    fit_line,
    fleet_scenario,
    fleet_scenario_dict,
    side_m,
)
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.broadphase import BroadPhase, KnotSet, cells, swept_boxes
from dcuav.gcu.sim import PHASES, run_scenario
from dcuav.gcu.world import Inflation, Motion, Obstacle, World

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([40.0, 40.0, 20.0])


# ---------------------------------------------------------------------------------------------
# Random worlds, traffic and paths.
def _random_motion(rng, t_span=(0.0, 20.0)) -> Motion:
    kind = rng.integers(4)
    p = rng.uniform(LO, HI)
    if kind == 0:  # a waypoint path (one waypoint: a static obstacle)
        k = int(rng.integers(1, 6))
        times = np.sort(rng.uniform(*t_span, size=k))
        if rng.random() < 0.5:
            times = np.round(times)  # whole seconds, as a plan's or a patrol's
        times = np.unique(times)
        pts = p + np.cumsum(rng.normal(scale=3.0, size=(len(times), 3)), axis=0)
        return Motion.path(times, pts)
    if kind == 1:  # constant velocity: it goes anywhere (never hashed)
        return Motion.constant_velocity(p, rng.normal(scale=1.0, size=3), rng.uniform(*t_span))
    if kind == 2:  # accelerating (kept in every check)
        rows = [[0.0, *rng.normal(scale=0.3, size=3)], [8.0, *rng.normal(scale=0.3, size=3)]]
        return Motion.accelerating(p, rng.normal(scale=0.5, size=3), rows)
    return Motion.path([rng.uniform(*t_span)], [p])


def _random_obstacle(rng, oid: str) -> Obstacle:
    motion = _random_motion(rng)
    inflation = None
    if rng.random() < 0.15:  # a sensed obstacle's envelope
        inflation = Inflation(float(rng.uniform(0, 5)), 0.1, 0.2, 0.3, 3.0)
    if rng.random() < 0.6:
        return Obstacle(oid, "sphere", motion, radius_m=float(rng.uniform(0.3, 3.0)),
                        inflation=inflation)  # fmt: skip
    half = tuple(rng.uniform(0.2, 3.0, size=3))
    return Obstacle(oid, "box", motion, half_size_m=half, yaw_rad=float(rng.uniform(-3, 3)),
                    inflation=inflation)  # fmt: skip


def _random_traffic(rng, owner: str) -> tuple[Obstacle, ...]:
    """An owner's entries: a plan (whole-second times), sometimes a former plan and a held
    point, spheres of 0.5 m, as the supervisor makes them."""
    t0 = float(rng.integers(0, 5))
    n = int(rng.integers(1, 12))
    start = rng.uniform(LO, HI)
    pts = start + np.cumsum(rng.normal(scale=2.0, size=(n, 3)), axis=0)
    out = [Obstacle.sphere(f"uav:{owner}", 0.5, Motion.path(t0 + np.arange(n), pts))]
    if rng.random() < 0.3:
        out.append(Obstacle.sphere(f"uav:{owner}:former", 0.5, Motion.path([t0], [start])))
    if rng.random() < 0.2:
        out.append(Obstacle.sphere(f"uav:{owner}:held", 0.5, Motion.path([t0 + 0.5], [pts[-1]])))
    return tuple(out)


def _random_path(rng, batch: int | None = None):
    s = int(rng.integers(2, 15))
    t0 = float(rng.choice([0.0, 1.0, rng.uniform(0, 3)]))
    times = t0 + np.cumsum(rng.uniform(0.3, 1.5, size=s + 1)) - 0.3
    if rng.random() < 0.5:
        times = t0 + np.arange(s + 1.0)  # a plan's: whole steps
    shape = (s + 1, 3) if batch is None else (batch, s + 1, 3)
    start = rng.uniform(LO, HI, size=(1, 3) if batch is None else (batch, 1, 3))
    pos = start + np.cumsum(rng.normal(scale=2.5, size=shape), axis=-2)
    return times, pos


def _scene(rng, cell_m: float):
    """A broad phase, the whole world it stands for per owner, and the owners."""
    obstacles = tuple(_random_obstacle(rng, f"o{j}") for j in range(int(rng.integers(0, 25))))
    known = World(obstacles, LO, HI)
    owners = [f"u{i}" for i in range(int(rng.integers(1, 6)))]
    traffic = {k: _random_traffic(rng, k) for k in owners}
    bp = BroadPhase(LO, HI, cell_m=cell_m)
    bp.set_world(known)
    for rank, k in enumerate(owners):
        bp.set_entries(k, rank, traffic[k])
    if rng.random() < 0.3:  # an owner's entries replaced (the old ones leave the hash)
        k = owners[0]
        traffic[k] = _random_traffic(rng, k)
        bp.set_entries(k, 0, traffic[k])

    def whole(owner):
        others = [o for k in owners if k != owner for o in traffic[k]]
        return known.with_obstacles(others)

    return bp, whole, owners


def _same_check(a, b, *, exact_min: bool) -> None:
    assert a.safe == b.safe
    assert repr(a.conflict) == repr(b.conflict)  # every field, arrays included
    if exact_min or not a.safe:
        assert a.min_clearance_m == b.min_clearance_m
        assert a.closest_id == b.closest_id


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cell_m", [2.0, 16.0])
def test_broad_phase_never_drops_a_column_the_exact_check_finds_near(cell_m):
    """On random worlds, traffic and paths, every column the broad phase drops at radius R is
    further than R from the path by the exact check on the whole world, and the view's checks
    are the whole world's (verdict, conflict, least clearance and its column)."""
    rng = np.random.default_rng(17)
    dropped = 0
    for _case in range(40):
        bp, whole, owners = _scene(rng, cell_m)
        owner = str(rng.choice(owners + ["nobody"]))
        world = whole(owner)
        view = bp.view(owner)
        times, pos = _random_path(rng)
        required = float(rng.uniform(0.3, 3.0))
        ref = world.check(times, pos, required)
        per_column = ref.step_clearance_m.min(axis=0)
        for radius in (required, float(rng.uniform(0.0, 10.0))):
            kept = set(view.kept_ids(times, pos, radius))
            for j, oid in enumerate(ref.ids[: len(world.obstacles)]):
                if oid not in kept:
                    dropped += 1
                    assert per_column[j] > radius, (oid, per_column[j], radius)
        _same_check(view.check(times, pos, required), ref, exact_min=True)
        _same_check(view.check(times, pos, required, exact_min=False), ref, exact_min=False)
    assert dropped > 30  # the broad phase did drop columns (the test can fail)


def test_broad_phase_batches_are_the_whole_worlds():
    rng = np.random.default_rng(171)
    for _case in range(25):
        bp, whole, owners = _scene(rng, 16.0)
        owner = owners[-1]
        world = whole(owner)
        times, pos = _random_path(rng, batch=int(rng.integers(1, 6)))
        required = float(rng.uniform(0.3, 3.0))
        ref = world.check_batch(times, pos, required)
        got = bp.view(owner).check_batch(times, pos, required)
        assert np.array_equal(got.first_conflict_s, ref.first_conflict_s)
        assert np.array_equal(got.min_clearance_m, ref.min_clearance_m)
        fast = bp.view(owner, exact_min=False).check_batch(times, pos, required)
        assert np.array_equal(fast.first_conflict_s, ref.first_conflict_s)
        unsafe = ref.first_conflict_s < math.inf
        assert np.array_equal(fast.min_clearance_m[unsafe], ref.min_clearance_m[unsafe])
        assert np.all(fast.min_clearance_m >= ref.min_clearance_m)


def test_clear_until_is_the_start_of_the_first_interval_in_conflict():
    rng = np.random.default_rng(1717)
    for _case in range(25):
        bp, whole, owners = _scene(rng, 16.0)
        world = whole(owners[0])
        times, pos = _random_path(rng)
        required = float(rng.uniform(0.3, 3.0))
        until = bp.view(owners[0]).clear_until(times, pos, required)
        ic = world.interval_clearance(times, pos)
        bad = np.flatnonzero((ic.clearance_m < required).any(axis=-1))
        assert until == (ic.grid_s[bad[0]] if len(bad) else math.inf)


def test_cells_cover_every_point_of_a_box():
    rng = np.random.default_rng(3)
    for _ in range(50):
        lo = rng.uniform(-30, 30, size=(4, 3))
        hi = lo + rng.uniform(0, 20, size=(4, 3))
        got = cells(lo, hi, 7.0)
        pts = lo[:, None, :] + rng.random((4, 200, 3)) * (hi - lo)[:, None, :]
        for p in pts.reshape(-1, 3):
            assert tuple(np.floor(p / 7.0).astype(int).tolist()) in got
    for _ in range(300):  # exactly the cells of the boxes, by their indices (one cell or many)
        lo = rng.uniform(-100, 100, size=(int(rng.integers(1, 6)), 3))
        hi = lo + rng.uniform(0, 40, size=lo.shape) * (rng.random() < 0.5)
        i0, i1 = np.floor(lo / 16.0).astype(int), np.floor(hi / 16.0).astype(int)
        want = {
            (x, y, z)
            for a, b in zip(i0, i1, strict=True)
            for x in range(a[0], b[0] + 1)
            for y in range(a[1], b[1] + 1)
            for z in range(a[2], b[2] + 1)
        }
        assert cells(lo, hi, 16.0) == want
    assert cells(np.zeros((0, 3)), np.zeros((0, 3)), 16.0) == set()
    lo, hi = swept_boxes(np.array([[0.0, 0, 0], [3, -1, 2]]), 0.5)
    assert lo.tolist() == [[-0.5, -1.5, -0.5]] and hi.tolist() == [[3.5, 0.5, 2.5]]


def test_knot_set_is_a_multiset():
    """Against a Counter: the knots inside (t0, t1) of every motion added and not removed,
    the ones of `minus` left out."""
    rng = np.random.default_rng(5)
    ks, ref = KnotSet(), collections.Counter()
    live = []
    for _ in range(300):
        if live and rng.random() < 0.4:
            t = live.pop(int(rng.integers(len(live))))
            ks.add(t, -1)
            ref.subtract(t.tolist())
        else:
            t = np.unique(np.round(rng.uniform(0, 30, size=int(rng.integers(1, 8))), 1))
            ks.add(t)
            ref.update(t.tolist())
            live.append(t)
        t0, t1 = sorted(rng.uniform(0, 30, size=2))
        minus = live[:1]
        want = ref.copy()
        for m in minus:
            want.subtract(m.tolist())
        expect = sorted(k for k, c in want.items() if c > 0 and t0 < k < t1)
        assert ks.inside(t0, t1, minus).tolist() == expect
    with pytest.raises(ValueError, match="never added"):
        ks.add(np.array([99.5]), -1)


# ---------------------------------------------------------------------------------------------
def _messages(scenario: Scenario, broad_phase: bool, **kw):
    seen = []
    result = run_scenario(scenario, observer=seen.append, broad_phase=broad_phase, **kw)
    plain = [
        repr(dataclasses.replace(m, solve_time_s=0.0) if hasattr(m, "solve_time_s") else m)
        for m in seen
    ]  # the planner's wall time is the only field that is not deterministic
    return result, plain


@pytest.mark.parametrize(
    "name",
    [
        "fleet",
        "grid10",
        "case2",
        pytest.param("sensed_patrol", marks=pytest.mark.slow),
        "unchecked",
    ],
)
def test_supervisor_with_the_broad_phase_says_and_approves_the_same(name):
    """Every message (verdicts, proposals, approvals), event, approved plan and the summary
    are the same with the broad phase and the re-checks only where something changed, and
    without (the whole world for each check): a fleet with patrols, ten crossing UAVs (many
    replans), a pop-up obstacle, sensed obstacles, and the GCU off (the summary's
    collisions)."""
    kw = {}
    if name == "fleet":
        scenario = fleet_scenario(8, seed=3)
    elif name == "unchecked":
        scenario, kw = fleet_scenario(8, seed=4), {"gcu_enabled": False}
    else:
        scenario = Scenario.load(name)
    fast, fast_msgs = _messages(scenario, True, **kw)
    ref, ref_msgs = _messages(scenario, False, **kw)
    assert fast_msgs == ref_msgs
    assert fast.summary == ref.summary
    assert fast.events == ref.events
    assert json.dumps(fast.plans) == json.dumps(ref.plans)
    if name == "unchecked":
        assert sum(u["collisions"] for u in ref.summary["uavs"].values()) > 0
    if name == "grid10":
        assert sum(u["replans"] for u in ref.summary["uavs"].values()) > 0


# ---------------------------------------------------------------------------------------------
def test_fleet_scene_keeps_its_density_and_loads():
    d = fleet_scenario_dict(40, seed=2)
    assert d == fleet_scenario_dict(40, seed=2)  # reproducible
    assert len(d["uav"]) == 40 and len(d["obstacle"]) == 80
    assert d["world"]["bounds_max_m"][:2] == [side_m(40)] * 2
    assert side_m(400) == pytest.approx(300.0)  # 4 x the UAVs, 2 x the side: the same density
    for u in d["uav"]:
        assert math.dist(u["start_m"], u["goal_m"]) == pytest.approx(44.0)
    for o in d["obstacle"]:
        t = [w[0] for w in o["waypoints"]]
        assert t == [round(x) for x in t]  # whole seconds
    Scenario.from_dict(d)  # the scenario's own checks (placement, speeds, bounds)


def test_fit_exponent():
    n = np.array([10, 100, 1000])
    assert fit_exponent(n, 3.0 * n**1.1) == pytest.approx(1.1)
    assert math.isnan(fit_exponent([10], [1.0]))


def test_fit_line():
    a, b = fit_line([10, 50, 100], [100 + 10.0 * n for n in (10, 50, 100)])
    assert a == pytest.approx(100.0) and b == pytest.approx(10.0)
    assert all(math.isnan(v) for v in fit_line([10], [1.0]))


def test_bench_fleet_runs_in_process(capsys):
    from dcuav.common.cli import main

    argv = ["bench", "fleet", "--sizes", "3,5", "--repeats", "1", "--runtimes", "inprocess"]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["uavs"] for r in out["rows"]] == [3, 5]
    for r in out["rows"]:
        assert r["ok"] and r["min_clearance_m"] >= 0.5 and r["x_real_time"] > 0
        assert "mp_wall_s" not in r  # no multiprocess run asked for
        assert r["load_avg"] >= 0
        assert set(r["phases_s"]) == set(PHASES)
        assert 0 < sum(r["phases_s"].values()) <= r["wall_s"]
    assert math.isfinite(out["exponent"])
    assert math.isnan(out["pss_per_uav_mb"])


def test_bench_fleet_runs_both_runtimes_and_measures_memory(capsys):
    """A multiprocess lockstep run per size (its summary checked equal to the in-process
    one inside the bench), its wall and flight times, and the memory of the run's processes
    (a GCU and one process per UAV, forked), fitted over the sizes."""
    from dcuav.common.cli import main

    argv = ["bench", "fleet", "--sizes", "2,4", "--repeats", "1", "--memory-period", "0.02"]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for r in out["rows"]:
        assert r["mp_error"] == ""
        assert 0 < r["mp_flight_s"] < r["mp_wall_s"]
        assert r["mp_flight_x_real_time"] > r["mp_x_real_time"] > 0
        assert r["processes"] >= r["uavs"] + 1  # the GCU, the UAVs (and the fork server)
        assert 0 < r["uav_pss_mb"] < r["peak_pss_mb"] <= r["peak_rss_mb"]
    assert math.isfinite(out["pss_per_uav_mb"]) and math.isfinite(out["pss_fixed_mb"])
    assert main(argv) == 0  # the table
    text = capsys.readouterr().out
    assert "multiprocess lockstep" in text and "MB per UAV" in text


def test_peak_memory_keeps_each_process_s_own_peak_and_last_name():
    """A child that renames itself after it starts, grows, shrinks and exits is reported
    under its new name with its own peak, although the summed peak may fall elsewhere."""
    import subprocess
    import sys

    from dcuav.common.bench.runtime import PeakMemory

    script = (
        "import time\n"
        "time.sleep(0.3)\n"
        "open('/proc/self/comm', 'w').write('dcuav-late')\n"
        "block = bytearray(64 * 2**20)\n"  # touched: zero-filled pages, counted in PSS
        "block[::4096] = b'x' * len(block[::4096])\n"
        "time.sleep(0.4)\n"
        "del block\n"
        "time.sleep(0.3)\n"
    )
    with PeakMemory(0.02) as mem:
        subprocess.run([sys.executable, "-c", script], check=True, timeout=30)
    if mem.samples == 0:
        pytest.skip("no /proc/PID/smaps_rollup here")
    late = [mb for name, mb in mem.per_process if name == "dcuav-late"]
    assert len(late) == 1 and 60 < late[0] <= mem.pss_mb  # 64 MB touched, plus the interpreter
    assert mem.processes >= 1  # with whatever else the test session keeps running


def test_bench_fleet_refuses_a_bad_runtime():
    from dcuav.common.cli import main

    assert main(["bench", "fleet", "--sizes", "2", "--runtimes", "inprocess,zenoh"]) == 2
    assert main(["bench", "fleet", "--sizes", "2", "--runtimes", "multiprocess"]) == 2


# ---------------------------------------------------------------------------------------------
# The broad phase at its edges (constructed cases; the distances are exact in binary).
def _one_world_bp(obstacle: Obstacle, cell_m: float = 1.0) -> BroadPhase:
    bp = BroadPhase([-50, -50, -50], [50, 50, 50], cell_m)
    bp.set_world(World((obstacle,), [-50, -50, -50], [50, 50, 50]))
    return bp


def test_a_turning_path_keeps_what_is_near_its_diagonal_piece():
    """A path (0, 0) -> (10, 0) -> (0, 10) at z = 0 passes (5, 5) on its second piece, far
    from both of its other corners' boxes; a ball 1.5 m beyond it must be kept at R = 1, and
    a patrol on that path must be kept for a UAV hovering at (5, 5)."""
    ball = Obstacle.sphere("ball", 1.0, Motion.path([0.0], [[6.5, 6.5, 0.0]]))
    bp = _one_world_bp(ball)
    times, pos = np.array([0.0, 1.0, 2.0]), np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    assert bp.view(None).kept_ids(times, pos, 1.0) == ("ball",)
    patrol = Obstacle.sphere("patrol", 1.0, Motion.path(times, pos))
    bp = _one_world_bp(patrol)
    here = np.array([[5.0, 5.0, 1.5]] * 2)
    assert bp.view(None).kept_ids(np.array([0.0, 2.0]), here, 1.0) == ("patrol",)
    lo, hi = swept_boxes(pos, 0.0)
    np.testing.assert_array_equal(lo, [[0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(hi, [[10, 0, 0], [10, 10, 0]])


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_an_obstacle_exactly_at_the_check_radius_is_kept(side):
    """A ball whose surface is exactly R from the path (its box touching the query box): the
    claim is that a dropped one is further than R, so this one is kept, on either side."""
    ball = Obstacle.sphere("ball", 1.0, Motion.path([0.0], [[10.0 + side * 2.0, 0.0, 0.0]]))
    bp = _one_world_bp(ball, cell_m=16.0)
    hover = np.array([[10.0, 0.0, 0.0]] * 2)
    assert bp.view(None).kept_ids(np.array([0.0, 5.0]), hover, 1.0) == ("ball",)
    assert bp.view(None).kept_ids(np.array([0.0, 5.0]), hover, 0.5) == ()


def test_a_tie_with_a_bound_found_only_by_the_wide_query_names_the_first_column():
    """A UAV hovering 10 m above the floor (the least clearance of the first query, at 1 m:
    the floor) with two balls whose surfaces are exactly 10 m away too: the whole world's
    least clearance is a tie, and it names the first column in the whole world's order (a
    ball; the wide query must keep both, though each is at its limit)."""
    lo, hi = [-50, -50, -10], [50, 50, 50]
    balls = tuple(
        Obstacle.sphere(f"b{i}", 2.0, Motion.path([0.0], [[x, 0.0, 0.0]]))
        for i, x in enumerate((12.0, -12.0))
    )
    world = World(balls, lo, hi)
    bp = BroadPhase(lo, hi)
    bp.set_world(world)
    times, hover = np.array([0.0, 5.0]), np.zeros((2, 3))
    ref = world.check(times, hover, 1.0)
    assert ref.min_clearance_m == 10.0 and ref.closest_id == "b0"
    _same_check(bp.view(None).check(times, hover, 1.0), ref, exact_min=True)
    far = World((Obstacle.sphere("b0", 2.0, Motion.path([0.0], [[12.5, 0, 0]])),), lo, hi)
    bp.set_world(far)  # a ball 10.5 m away: the floor is the least
    got = bp.view(None).check(times, hover, 1.0)
    assert (got.min_clearance_m, got.closest_id) == (10.0, "bounds:z_min")


def test_traffic_replaced_many_times_stays_the_whole_worlds():
    """Entries replaced again and again (some emptied, longer plans than any before): every
    view still checks as the whole world of the entries now held (the hash, the knots and
    the change log follow every replacement)."""
    rng = np.random.default_rng(29)
    known = World(tuple(_random_obstacle(rng, f"o{j}") for j in range(10)), LO, HI)
    owners = [f"u{i}" for i in range(6)]
    bp = BroadPhase(LO, HI)
    bp.set_world(known)
    traffic = {}
    for step in range(60):
        k = owners[int(rng.integers(len(owners)))]
        traffic[k] = () if rng.random() < 0.15 else _random_traffic(rng, k)
        if step > 40:  # a longer plan than any before
            t0 = float(rng.integers(0, 5))
            n = 20 + step
            pts = rng.uniform(LO, HI) + np.cumsum(rng.normal(scale=0.5, size=(n, 3)), axis=0)
            traffic[k] = (Obstacle.sphere(f"uav:{k}", 0.5, Motion.path(t0 + np.arange(n), pts)),)
        bp.set_entries(k, owners.index(k), traffic[k])
        owner = owners[int(rng.integers(len(owners)))]
        whole = known.with_obstacles([o for q in owners if q != owner for o in traffic.get(q, ())])
        times, pos = _random_path(rng)
        required = float(rng.uniform(0.3, 3.0))
        _same_check(bp.view(owner).check(times, pos, required), whole.check(times, pos, required),
                    exact_min=True)  # fmt: skip
