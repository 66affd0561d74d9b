"""The continuous-time clearance of `dcuav.gcu.world` against brute-force dense sampling (the
independent oracle of tests/safety_oracle.py for whole paths: obstacle motion evaluated from
the data, not by `Motion`), an independent minimiser, and properties that must hold for any
motion."""

from __future__ import annotations

import numpy as np
import pytest
import safety_oracle as oracle
from hypothesis import given, settings
from hypothesis import strategies as st

from dcuav.common.domain.scenario import ObstacleSpec
from dcuav.gcu.world import (
    ACCEL_TOL_M,
    BOUND_FACES,
    Inflation,
    Motion,
    Obstacle,
    World,
    _box_min,
    _sphere_min,
)

DENSE = 20001  # samples per interval for the brute-force references
BIG = [-1e3, -1e3, -1e3], [1e3, 1e3, 1e3]  # bounds far away (their clearance never matters)

coord = st.floats(-10, 10, allow_nan=False)
vec = st.tuples(coord, coord, coord).map(np.array)
size = st.floats(0.05, 4.0)


def box_distance_reference(q: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance to an axis-aligned box, by projection (written independently):
    outside, the distance to the clamped point; inside, minus the distance to the nearest face."""
    clamped = np.clip(q, -half, half)
    outside = np.linalg.norm(q - clamped, axis=-1)
    inside = np.all(np.abs(q) <= half, axis=-1)
    depth = np.min(half - np.abs(q), axis=-1)
    return np.where(inside, -depth, outside)


def lipschitz_gap(dr: np.ndarray, n: int = DENSE) -> float:
    """How far the sampled minimum may sit above the true one: |dr| / (2 (n - 1)) (the
    distance function is 1-Lipschitz in space, the point moves |dr| per unit s)."""
    return float(np.linalg.norm(dr)) / (2 * (n - 1)) + 1e-12


# ---------------------------------------------------------------------------------------------
# Closed forms on one interval.
@settings(max_examples=300, deadline=None)
@given(vec, vec, st.floats(0.05, 5.0))
def test_sphere_interval_minimum_matches_dense_sampling(r0, dr, radius):
    c, s = _sphere_min(r0, dr, np.float64(radius))
    ss = np.linspace(0.0, 1.0, DENSE)
    sampled = np.linalg.norm(r0 + ss[:, None] * dr, axis=-1) - radius
    # The exact minimum is never above any sample, and at most the Lipschitz gap below them.
    assert c <= sampled.min() + 1e-12
    assert sampled.min() - c <= lipschitz_gap(dr)
    assert 0.0 <= s <= 1.0
    assert np.isclose(np.linalg.norm(r0 + s * dr) - radius, c, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(vec, vec, st.tuples(size, size, size).map(np.array), st.integers(0, 3))
def test_box_interval_minimum_matches_dense_sampling(q0, dq, half, zero_axis):
    if zero_axis < 3:  # motion parallel to a face: the degenerate crossings
        dq = dq.copy()
        dq[zero_axis] = 0.0
    c, s = _box_min(q0, dq, half)
    ss = np.linspace(0.0, 1.0, DENSE)
    sampled = box_distance_reference(q0 + ss[:, None] * dq, half)
    assert c <= sampled.min() + 1e-12
    assert sampled.min() - c <= lipschitz_gap(dq)
    assert np.isclose(box_distance_reference(q0 + s * dq, half), c, atol=1e-12)


def golden_section_min(f, lo: float, hi: float, xtol: float = 1e-10) -> float:
    """Minimum of a unimodal f on [lo, hi] by golden-section search (an independent
    minimiser: it only compares values, so it shares nothing with the closed form)."""
    inv_phi = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - inv_phi * (b - a), a + inv_phi * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(200):  # the bracket shrinks by 0.618 a step: 1e-10 takes ~48 steps
        if b - a <= xtol:
            break
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - inv_phi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + inv_phi * (b - a)
            fd = f(d)
    return min(fc, fd, f(lo), f(hi))


def test_box_minimum_agrees_with_an_independent_minimiser():
    """Golden-section search of the convex distance along the segment."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        q0, dq = rng.normal(size=3) * 4, rng.normal(size=3) * 6
        half = rng.uniform(0.1, 3.0, size=3)
        c, _ = _box_min(q0, dq, half)
        ref = golden_section_min(
            lambda s, q0=q0, dq=dq, half=half: float(box_distance_reference(q0 + s * dq, half)),
            0.0,
            1.0,
        )
        # The search brackets the minimiser to 1e-10 in s, and the distance is Lipschitz in s
        # with constant |dq|: the closed form must be at least as low, and not much lower.
        assert c <= ref + 1e-9
        assert ref - c <= np.linalg.norm(dq) * 1e-8 + 1e-9


# ---------------------------------------------------------------------------------------------
# Whole paths against whole moving worlds.
def both(obstacles, lo, hi):
    """The product's World and the oracle's Scene from the same obstacle data (scenario
    `ObstacleSpec` fields): the oracle never evaluates a `Motion`."""
    specs = [ObstacleSpec(**o) for o in obstacles]
    world = World(tuple(Obstacle.from_spec(o) for o in specs), lo, hi)
    scene = oracle.Scene(
        tuple(oracle.body_from_spec(o) for o in specs),
        np.array(lo, dtype=float),
        np.array(hi, dtype=float),
    )
    return world, scene


MOVING = [
    dict(
        id="ball",
        shape="sphere",
        radius_m=1.2,
        position_m=(2, 8, 3),
        velocity_mps=(1.5, -0.8, 0.2),
    ),
    dict(
        id="crate",
        shape="box",
        size_m=(3.0, 1.0, 2.0),
        yaw_rad=0.7,
        waypoints=((0.0, 10, 0, 4), (3.0, 6, 4, 5), (5.5, 6, 9, 3), (9.0, 0, 2, 4)),
    ),
    dict(id="still", shape="sphere", radius_m=0.8, position_m=(4, 4, 4)),
]


def test_path_clearance_matches_dense_sampling_per_step():
    """Per step and column: exact <= the oracle's least sample, and at most its certified
    bound below it (the oracle's proof: sampling error <= relative speed x spacing / 2;
    asked for 1e-4 m here)."""
    world, scene = both(MOVING, [-5, -5, 0], [20, 20, 12])
    times = np.arange(0.0, 11.0)
    rng = np.random.default_rng(3)
    for _ in range(5):
        pos = np.cumsum(rng.normal(size=(11, 3)) * 2.0, axis=0) + [4, 4, 4]
        chk = world.check(times, pos, 0.5)
        clr = oracle.clearance(times, pos, scene, tol_m=1e-4)
        assert chk.ids == clr.ids
        exact = chk.step_clearance_m
        assert np.all(exact <= clr.sampled_m + 1e-9)
        assert np.all(clr.sampled_m - exact <= clr.bound_m + 1e-9)
        assert clr.max_bound_m <= 1e-4 * (1 + 1e-12)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(coord, coord, coord), min_size=3, max_size=6),
    st.floats(0.2, 2.0),
    vec,
    vec,
    st.floats(-3.2, 3.2),
)
def test_properties_of_path_checks(points, dt, c0, v, yaw):
    """Exact minimum <= every sampled clearance, and within the oracle's certified bound of
    them; a safe path is safe at every instant; the batch check agrees with the single one;
    the reported conflict is real."""
    pos = np.array(points, dtype=float)
    times = dt * np.arange(len(pos))
    world, scene = both(
        [
            dict(id="s", shape="sphere", radius_m=1.0, position_m=tuple(c0), velocity_mps=tuple(v)),
            dict(
                id="b",
                shape="box",
                size_m=(2.0, 0.5, 1.0),
                yaw_rad=yaw,
                position_m=tuple(-c0),
                velocity_mps=tuple(-v),
            ),
        ],
        *BIG,
    )
    chk = world.check(times, pos, 0.5)
    clr = oracle.clearance(times, pos, scene)
    assert np.all(chk.step_clearance_m <= clr.sampled_m + 1e-9)
    assert np.all(clr.sampled_m - chk.step_clearance_m <= clr.bound_m + 1e-9)
    assert chk.min_clearance_m == pytest.approx(chk.step_clearance_m.min())
    assert chk.safe == (chk.min_clearance_m >= 0.5)
    batch = world.check_batch(times, np.stack([pos, pos + 100.0]), 0.5)
    assert batch.min_clearance_m[0] == pytest.approx(chk.min_clearance_m)
    if chk.conflict is not None:
        c = chk.conflict
        assert batch.first_conflict_s[0] == pytest.approx(c.sim_time_s)
        assert times[c.step] <= c.sim_time_s <= times[c.step + 1]
        # The reported positions are the UAV's and the obstacle's at that time (the
        # obstacle's from the data, by the oracle), and the reported clearance is the
        # clearance there.
        k = c.step
        frac = (c.sim_time_s - times[k]) / dt
        assert np.allclose(c.uav_position_m, pos[k] + frac * (pos[k + 1] - pos[k]))
        body = next(b for b in scene.bodies if b.id == c.obstacle_id)
        assert np.allclose(c.obstacle_position_m, body.motion.at(np.array([c.sim_time_s]))[0])
        at = oracle.clearance_at(c.sim_time_s, c.uav_position_m, body)
        assert at == pytest.approx(c.clearance_m, abs=1e-9)
        assert c.clearance_m < 0.5
        # Nothing earlier: every segment before the conflict's is clear.
        assert np.all(chk.step_clearance_m[:k] >= 0.5)
        assert not clr.below(0.5)[0][:k].any()  # nor certainly below, by the oracle


def test_a_whole_obstacle_between_two_samples_is_caught():
    """At 5 m/s and dt = 1 s a 1 m ball fits between two samples; sampling sees 1.5 m."""
    world = World((Obstacle.sphere("ball", 1.0, Motion.path([0.0], [[2.5, 0.3, 5.0]])),), *BIG)
    times = np.array([0.0, 1.0])
    pos = np.array([[0.0, 0.0, 5.0], [5.0, 0.0, 5.0]])
    at_samples = min(np.linalg.norm(p - [2.5, 0.3, 5.0]) - 1.0 for p in pos)
    assert at_samples > 1.5
    chk = world.check(times, pos, 0.5)
    assert not chk.safe
    assert chk.min_clearance_m == pytest.approx(0.3 - 1.0)
    assert chk.conflict.sim_time_s == pytest.approx(0.5)
    assert chk.conflict.obstacle_id == "ball"


def test_crossing_in_time_not_in_space_is_safe_and_timing_matters():
    """Two paths through the same point: a conflict only if they are there together."""
    ball = Obstacle.sphere(
        "ball", 0.5, Motion.constant_velocity([0.0, -10.0, 5.0], [0.0, 2.0, 0.0])
    )
    world = World((ball,), *BIG)
    times = np.arange(0.0, 11.0)
    through = np.c_[np.linspace(-10, 10, 11), np.zeros(11), np.full(11, 5.0)]  # at x = 0 at t = 5
    assert not world.check(times, through, 0.5).safe
    late = World(
        (
            Obstacle.sphere(
                "ball", 0.5, Motion.constant_velocity([0.0, -30.0, 5.0], [0.0, 2.0, 0.0])
            ),
        ),
        *BIG,
    )
    assert late.check(times, through, 0.5).safe


def test_world_bounds_are_obstacles():
    world = World((), [0, 0, 0], [10, 10, 10])
    times = np.array([0.0, 1.0, 2.0])
    pos = np.array([[5, 5, 2.0], [5, 5, 0.8], [5, 5, 0.2]])
    chk = world.check(times, pos, 0.5)
    assert chk.ids == BOUND_FACES
    assert not chk.safe
    assert chk.conflict.obstacle_id == "bounds:z_min"
    assert chk.conflict.step == 1
    assert chk.conflict.clearance_m == pytest.approx(0.2)
    assert np.allclose(chk.conflict.obstacle_position_m, [5, 5, 0])


def test_yaw_turns_the_box():
    long_x = Obstacle.box("b", [6.0, 1.0, 1.0], Motion.path([0.0], [[0, 0, 0]]), yaw_rad=0.0)
    long_y = Obstacle.box("b", [6.0, 1.0, 1.0], Motion.path([0.0], [[0, 0, 0]]), yaw_rad=np.pi / 2)
    times, pos = np.array([0.0, 1.0]), np.array([[2.5, -3, 0], [2.5, 3, 0]])  # crosses x = 2.5
    assert World((long_x,), *BIG).check(times, pos, 0.1).min_clearance_m == pytest.approx(-0.5)
    assert World((long_y,), *BIG).check(times, pos, 0.1).min_clearance_m == pytest.approx(2.0)
    assert long_y.support_m(np.array([0.0, 1.0, 0.0])) == pytest.approx(3.0)
    assert long_x.support_m(np.array([0.0, 1.0, 0.0])) == pytest.approx(0.5)


def test_motion_interpolates_holds_and_extrapolates():
    m = Motion.path([0, 10, 20], [[0, 0, 0], [10, 0, 0], [10, 10, 0]])
    assert np.allclose(
        m.position([-5, 0, 5, 10, 15, 30]),
        [[0, 0, 0], [0, 0, 0], [5, 0, 0], [10, 0, 0], [10, 5, 0], [10, 10, 0]],
    )
    assert np.allclose(
        m.velocity([-5, 5, 10, 15, 30]), [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0, 0]]
    )
    c = Motion.constant_velocity([1, 2, 3], [1, -1, 0], t0_s=2.0)
    assert np.allclose(c.position([0.0, 2.0, 4.0]), [[-1, 4, 3], [1, 2, 3], [3, 0, 3]])
    with pytest.raises(ValueError, match="increase"):
        Motion.path([0, 0], [[0, 0, 0], [1, 1, 1]])


def test_known_at_and_snapshot():
    pop = Obstacle.sphere(
        "pop", 1.0, Motion.constant_velocity([1, 1, 1], [1, 0, 0]), known_from_s=5.0
    )
    world = World((pop, Obstacle.box("b", [2, 2, 2], Motion.path([0.0], [[5, 5, 5]]))), *BIG)
    assert [o.id for o in world.known_at(4.9).obstacles] == ["b"]
    assert [o.id for o in world.known_at(5.0).obstacles] == ["pop", "b"]
    snap = world.snapshot(6.0)
    assert snap.ids == ("pop", "b")
    assert np.allclose(snap.positions_m, [[7, 1, 1], [5, 5, 5]])
    assert np.allclose(snap.half_sizes_m, [[1, 1, 1], [1, 1, 1]])


def test_checks_are_vectorised_over_many_paths_and_obstacles():
    """One call for 64 paths x 30 segments x 20 obstacles (the shape the GCU's ranking uses)."""
    rng = np.random.default_rng(0)
    obs = tuple(
        Obstacle.sphere(
            f"s{i}", 1.0, Motion.constant_velocity(rng.uniform(0, 30, 3), rng.normal(size=3))
        )
        if i % 2
        else Obstacle.box(
            f"b{i}",
            rng.uniform(1, 3, 3),
            Motion.constant_velocity(rng.uniform(0, 30, 3), rng.normal(size=3)),
            yaw_rad=1.0,
        )
        for i in range(20)
    )
    world = World(obs, [-50] * 3, [80] * 3)
    pos = rng.uniform(0, 30, size=(64, 31, 3))
    times = np.arange(31.0)
    batch = world.check_batch(times, pos, 0.5)
    singles = [world.check(times, p, 0.5) for p in pos[:4]]
    assert np.allclose(batch.min_clearance_m[:4], [c.min_clearance_m for c in singles])


# ---------------------------------------------------------------------------------------------
# What `make mutation` found untested (docs/mutation.md).
def test_snapshot_of_waypoint_obstacles_and_of_an_empty_world():
    """A waypoint obstacle's snapshot velocity is that of its current leg (not the one before
    its first waypoint); a yawed box keeps its half sizes and yaw; no known obstacle at all
    gives an empty, well-formed message."""
    walker = Obstacle.box(
        "walker", [2, 4, 6], Motion.path([0.0, 10.0], [[0, 0, 0], [10, 20, 0]]), yaw_rad=0.5
    )
    late = Obstacle.sphere("late", 1.0, Motion.path([0.0], [[9, 9, 9]]), known_from_s=8.0)
    world = World((walker, late), *BIG)
    snap = world.snapshot(5.0)
    assert snap.sim_time_s == 5.0 and snap.ids == ("walker",) and snap.shapes == ("box",)
    np.testing.assert_allclose(snap.positions_m, [[5, 10, 0]])
    np.testing.assert_allclose(snap.velocities_mps, [[1, 2, 0]])
    np.testing.assert_allclose(snap.half_sizes_m, [[1, 2, 3]])
    np.testing.assert_allclose(snap.yaw_rad, [0.5])
    empty = World((), *BIG).snapshot(2.0)
    assert empty.ids == () and empty.positions_m.shape == (0, 3)
    assert empty.half_sizes_m.shape == (0, 3) and empty.yaw_rad.shape == (0,)
    assert World((late,), *BIG).snapshot(1.0).ids == ()


def test_obstacle_constructors_default_to_no_yaw_known_from_the_start():
    m = Motion.path([0], [[0, 0, 0]])  # integers in, floats kept
    assert m.times_s.dtype == float and m.positions_m.dtype == float
    assert not m.times_s.flags.writeable and not m.positions_m.flags.writeable
    assert not m.velocity_before_mps.flags.writeable and not m.velocity_after_mps.flags.writeable
    acc = Motion.accelerating([0, 0, 0], [1, 0, 0], [[0.0, 1, 0, 0], [1.0, 0, 0, 0]])
    assert not acc.accelerations_mps2.flags.writeable
    spec = ObstacleSpec("b", "box", size_m=(2, 2, 2), position_m=(0, 0, 0), known_from_s=3.0)
    assert Obstacle.from_spec(spec).known_from_s == 3.0
    box = Obstacle.box("b", [2, 4, 6], m)
    assert (box.shape, box.half_size_m, box.yaw_rad, box.known_from_s) == (
        "box", (1.0, 2.0, 3.0), 0.0, 0.0
    )  # fmt: skip
    assert Obstacle.box("b", [2, 2, 2], m, 0.25, 3.0).known_from_s == 3.0
    ball = Obstacle.sphere("s", 1.5, m)
    assert (ball.shape, ball.radius_m, ball.known_from_s) == ("sphere", 1.5, 0.0)
    assert Obstacle.sphere("s", 1.5, m, known_from_s=2.0).known_from_s == 2.0


def test_world_checks_its_inputs_and_says_why():
    w = World((), [0, 0, 0], [10, 10, 10])
    assert w.bounds_min_m.dtype == float and w.bounds_max_m.dtype == float
    np.testing.assert_array_equal(w.bounds_max_m, [10, 10, 10])
    ball = Obstacle.sphere("o", 1.0, Motion.path([0.0], [[5, 5, 5]]))
    with pytest.raises(ValueError, match=r"^obstacle ids must be unique, got \['o', 'o'\]$"):
        World((ball, ball), *BIG)
    with pytest.raises(ValueError, match=r"^times_s must be \(S\+1,\) strictly increasing"):
        w.interval_clearance([0.0, 0.0], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"^check takes one path \(S\+1, 3\), got \(1, 2, 3\)"):
        w.check([0.0, 1.0], np.zeros((1, 2, 3)), 0.5)


def test_sphere_minimum_of_a_slow_approach():
    """|dr| < 1 m per interval: the closed form's s* = -r0.dr / |dr|^2, not -r0.dr (a slip
    that only shows for slow relative motion)."""
    clear, s = _sphere_min(np.array([0.5, -0.5, 0.0]), np.array([0.0, 0.5, 0.0]), 0.1)
    assert s == 1.0 and np.isclose(clear, 0.4)
    clear, s = _sphere_min(np.array([0.5, -0.1, 0.0]), np.array([0.0, 0.4, 0.0]), 0.1)
    assert np.isclose(s, 0.25) and np.isclose(clear, 0.4)


@pytest.mark.parametrize("face", range(6))
def test_a_bound_conflict_puts_the_obstacle_point_on_that_face(face):
    """The conflict with a bound face reports the nearest point of that face."""
    lo, hi = np.zeros(3), np.array([10.0, 20.0, 30.0])
    world = World((), lo, hi)
    axis = face % 3
    start = (lo + hi) / 2
    end = start.copy()
    end[axis] = lo[axis] + 0.2 if face < 3 else hi[axis] - 0.2
    check = world.check([0.0, 1.0], [start, end], 0.5)
    c = check.conflict
    assert c.obstacle_id == BOUND_FACES[face]
    want = c.uav_position_m.copy()
    want[axis] = (lo if face < 3 else hi)[axis]
    np.testing.assert_allclose(c.obstacle_position_m, want)
    np.testing.assert_array_equal(c.obstacle_velocity_mps, np.zeros(3))


# ---------------------------------------------------------------------------------------------
# Accelerating obstacles (issue 15): Motion against closed forms, the check against the oracle.
def test_constant_acceleration_from_rest_is_a_t_squared_over_two():
    a = np.array([2.0, 0.0, -1.0])
    m = Motion.accelerating([1, 2, 3], [0, 0, 0], [[0.0, *a]])
    t = np.array([0.0, 0.5, 1.0, 3.0, 10.0])
    np.testing.assert_allclose(m.position(t), [1, 2, 3] + 0.5 * t[:, None] ** 2 * a, atol=1e-12)
    np.testing.assert_allclose(m.velocity(t), t[:, None] * a, atol=1e-12)
    np.testing.assert_array_equal(m.position([-2.0]), [[1, 2, 3]])  # at rest before t = 0
    np.testing.assert_array_equal(m.velocity([-2.0]), [[0, 0, 0]])


def test_an_acceleration_breakpoint_keeps_position_and_velocity_continuous():
    p0, v0 = np.array([0.0, 1.0, 2.0]), np.array([0.5, 0.0, -0.2])
    a0, a1 = np.array([1.0, 0.0, 0.0]), np.array([-3.0, 1.0, 0.5])
    m = Motion.accelerating(p0, v0, [[0.0, *a0], [2.0, *a1]])
    p2, v2 = p0 + 2.0 * v0 + 2.0 * a0, v0 + 2.0 * a0  # the closed form at t = 2 s
    for t in (2.0 - 1e-9, 2.0, 2.0 + 1e-9):  # both sides of the breakpoint
        np.testing.assert_allclose(m.position([t])[0], p2, atol=1e-8)
        np.testing.assert_allclose(m.velocity([t])[0], v2, atol=1e-8)
    tau = np.array([0.3, 1.0, 4.0])
    np.testing.assert_allclose(
        m.position(2.0 + tau), p2 + tau[:, None] * v2 + 0.5 * tau[:, None] ** 2 * a1, atol=1e-12
    )
    np.testing.assert_allclose(m.velocity(2.0 + tau), v2 + tau[:, None] * a1, atol=1e-12)
    with pytest.raises(ValueError, match="accelerations must be finite"):
        Motion([0.0], [[0, 0, 0]], accelerations_mps2=[[np.nan, 0, 0]])


def test_snapshot_and_conflict_give_the_velocity_at_their_time():
    """An obstacle at rest at t = 0 that accelerates: its snapshot and the conflict with it
    carry the velocity at their own time, not the initial one."""
    m = Motion.accelerating([5, 0, 0], [0, 0, 0], [[0.0, 0, 1.0, 0], [4.0, 0, 0, 0]])
    world = World((Obstacle.sphere("s", 0.5, m),), *BIG)
    snap = world.snapshot(3.0)
    np.testing.assert_allclose(snap.positions_m, [[5, 4.5, 0]], atol=1e-12)
    np.testing.assert_allclose(snap.velocities_mps, [[0, 3, 0]], atol=1e-12)
    np.testing.assert_allclose(world.snapshot(6.0).velocities_mps, [[0, 4, 0]], atol=1e-12)
    times = np.arange(0.0, 11.0)
    pos = np.c_[np.full(11, 5.0), np.linspace(-2, 18, 11), np.zeros(11)]  # 2 m/s along y
    c = world.check(times, pos, 0.5).conflict  # the ball (4 m/s from 4 s) catches up from behind
    assert c is not None and c.obstacle_id == "s"
    np.testing.assert_allclose(c.obstacle_velocity_mps, m.velocity([c.sim_time_s])[0])
    assert c.obstacle_velocity_mps[1] > 0


accel_row = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(coord, coord, coord), min_size=3, max_size=6),
    st.floats(0.2, 2.0),
    vec,
    st.lists(st.tuples(st.floats(0.05, 3.0), accel_row), min_size=0, max_size=4),
    accel_row,
    st.floats(-3.2, 3.2),
)
def test_checks_against_accelerating_obstacles_are_a_lower_bound_within_the_tolerance(
    points, dt, c0, later, first, yaw
):
    """Random piecewise-constant accelerations (a sphere and a yawed box, beside a
    constant-velocity ball): per step and column the check is never above the oracle's least
    sample, and at most ACCEL_TOL_M + the oracle's certified bound below it; Motion agrees with
    the oracle's own integration; a conflict's clearance is a lower bound of the clearance at
    its time and place within ACCEL_TOL_M; the batch check agrees with the single one."""
    pos = np.array(points, dtype=float)
    times = dt * np.arange(len(pos))
    t_rows = np.cumsum([0.0] + [gap for gap, _ in later])
    accels = [first] + [a for _, a in later]
    rows = tuple((float(t), *a) for t, a in zip(t_rows, accels, strict=True))
    world, scene = both(
        [
            dict(id="s", shape="sphere", radius_m=1.0, position_m=tuple(c0),
                 velocity_mps=(0.5, -0.5, 0.0), accel_mps2=rows),
            dict(id="b", shape="box", size_m=(2.0, 0.5, 1.0), yaw_rad=yaw,
                 position_m=tuple(-c0), velocity_mps=(0.0, 1.0, 0.0),
                 accel_mps2=tuple((r[0], -r[1], r[3], r[2]) for r in rows)),
            dict(id="c", shape="sphere", radius_m=0.7, position_m=(1.0, 1.0, 1.0),
                 velocity_mps=(-0.3, 0.2, 0.1)),
        ],
        *BIG,
    )  # fmt: skip
    ts = np.linspace(-1.0, times[-1] + 5.0, 97)
    for j, body in enumerate(scene.bodies):  # Motion against the oracle's integration
        np.testing.assert_allclose(world.positions(ts)[j], body.motion.at(ts), atol=1e-9)
    chk = world.check(times, pos, 0.5)
    clr = oracle.clearance(times, pos, scene, tol_m=1e-4)
    assert np.all(chk.step_clearance_m <= clr.sampled_m + 1e-9)
    assert np.all(clr.sampled_m - chk.step_clearance_m <= ACCEL_TOL_M + clr.bound_m + 1e-9)
    batch = world.check_batch(times, np.stack([pos, pos + 100.0]), 0.5)
    assert batch.min_clearance_m[0] == pytest.approx(chk.min_clearance_m)
    if chk.conflict is not None:
        c = chk.conflict
        assert batch.first_conflict_s[0] == pytest.approx(c.sim_time_s)
        assert times[c.step] - 1e-12 <= c.sim_time_s <= times[c.step + 1] + 1e-12
        body = next(b for b in scene.bodies if b.id == c.obstacle_id)
        assert np.allclose(c.obstacle_position_m, body.motion.at(np.array([c.sim_time_s]))[0])
        at = oracle.clearance_at(c.sim_time_s, c.uav_position_m, body)
        assert c.clearance_m <= at + 1e-9 and at - c.clearance_m <= ACCEL_TOL_M + 1e-9
        assert np.all(chk.step_clearance_m[: c.step] >= 0.5)


def test_a_path_parallel_to_a_bound_face_meets_it_at_the_start_of_each_interval():
    """Flying level 0.3 m above the floor (0.5 m required): the distance to z_min is the same
    all along an interval, so its minimum is placed at the interval's start, the earliest
    time it holds, and the first conflict is at t = 0, where the path starts."""
    w = World((), np.zeros(3), np.full(3, 10.0))
    times = np.array([0.0, 1.0, 2.0])
    path = np.array([[1.0, 5, 0.3], [2.0, 5, 0.3], [3.0, 5, 0.3]])
    ic = w.interval_clearance(times, path[None])
    z_min = ic.ids.index("bounds:z_min")
    np.testing.assert_array_equal(ic.clearance_m[0, :, z_min], [0.3, 0.3])
    np.testing.assert_array_equal(ic.t_min_s[0, :, z_min], [0.0, 1.0])
    c = w.check(times, path, 0.5).conflict
    assert (c.obstacle_id, c.sim_time_s, c.step) == ("bounds:z_min", 0.0, 0)
    np.testing.assert_array_equal(c.uav_position_m, path[0])


def test_an_envelope_does_not_grow_after_its_horizon():
    """Inflation.max_rate: on an interval that starts where the growth ends (t_s + horizon_s)
    the rate is 0; on one that ends there, the rate at that end."""
    inf = Inflation(t_s=1.0, position_m=0.5, velocity_mps=0.25, accel_mps2=0.5, horizon_s=2.0)
    assert inf.max_rate(3.0, 5.0) == 0.0
    assert inf.max_rate(2.0, 3.0) == 0.25 + 0.5 * 2.0
    assert inf.max_rate(0.0, 1.0) == 0.0  # before t_s it does not grow either
    assert inf.at(3.0) == inf.at(9.0) == 0.5 + 2.0 * (0.25 + 0.25 * 2.0)


def test_a_waypoint_path_is_held_at_its_ends_and_an_empty_world_has_no_positions():
    m = Motion.path([2.0, 4.0, 6.0], [[0, 0, 0], [2, 0, 0], [2, 2, 0]])
    w = World((Obstacle.sphere("o", 1.0, m),), [-10, -10, -10], [10, 10, 10])
    got = w.positions(np.array([0.0, 1.0, 3.0, 5.0, 8.0]))[0]
    np.testing.assert_allclose(got, [[0, 0, 0], [0, 0, 0], [1, 0, 0], [2, 1, 0], [2, 2, 0]])
    np.testing.assert_allclose(w.velocities(np.array([1.0, 8.0]))[0], 0.0)
    empty = World((), [-10, -10, -10], [10, 10, 10])
    assert empty.positions(np.array([0.0, 1.0])).shape == (0, 2, 3)
    # A path starting before the waypoints: its check sees the obstacle held at (0, 0, 0).
    chk = w.check(np.array([0.0, 1.0]), np.array([[0.0, 0, 3], [0.0, 0, 3]]), 1.5)
    assert chk.min_clearance_m == pytest.approx(2.0)
