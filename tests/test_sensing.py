"""The GCU without an oracle (issue 15): the [sensing] table, the sensors, the estimator and its
envelopes, the supervisor that never holds the truth, and safety measured against the truth.

References, each independent of the code under test:
- closed forms: a line fitted to noise-free points of a line is that line; the noise of a
  least-squares estimate has the variance sigma^2 (X^T X)^-1;
- the true motion of an accelerating obstacle from `tests/safety_oracle.py` (its own piecewise
  summation, no code of gcu/world.py or gcu/sensing.py);
- dense sampling of clearances (the oracle's proven error bound).
"""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest
import safety_oracle as oracle

from dcuav.common.domain.messages import (
    Envelopes,
    MessageError,
    Observations,
    ObstacleStates,
    UavState,
)
from dcuav.common.domain.scenario import Scenario, ScenarioError
from dcuav.common.net import wire
from dcuav.gcu.sensing import NOISE_SIGMAS, PRE_RUN_S, Tracker, WorldSim, fit
from dcuav.gcu.sim import run_scenario
from dcuav.gcu.supervisor import Supervisor
from dcuav.gcu.world import INFLATION_TOL_M, Inflation, Motion, Obstacle, World
from dcuav.uav.agent import UavAgent


def _scene(sensing=None, obstacles=None, **head) -> dict:
    data = {
        "scenario": {"name": "s", "steps": 10, "dt_s": 1.0, "params": "paper",
                     "duration_s": 40, "safety_radius_m": 0.5, **head},
        "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [50, 50, 30]},
        "uav": [{"id": "uav1", "start_m": [5, 25, 10], "goal_m": [45, 25, 10]}],
        "obstacle": obstacles if obstacles is not None else [
            {"id": "ball", "shape": "sphere", "radius_m": 1.0, "position_m": [25, 35, 10],
             "velocity_mps": [0, -0.5, 0], "accel_mps2": [[0, 0, 0, 0], [4, 0, 0.2, 0]]},
        ],
    }  # fmt: skip
    if sensing is not False:
        data["sensing"] = sensing or {
            "rate_hz": 10, "position_noise_m": 0.05, "latency_s": 0.1, "max_accel_mps2": 0.5,
        }  # fmt: skip
    return data


# -- the [sensing] table ---------------------------------------------------------------------
def test_the_sensing_table_loads_and_round_trips():
    sc = Scenario.from_dict(_scene())
    assert sc.sensing.rate_hz == 10 and sc.sensing.range_m is None
    assert sc.sensing.horizon_s == 3.0 and sc.sensing.seed == 0
    assert Scenario.from_dict(sc.to_dict()) == sc
    assert Scenario.from_dict(_scene(False)).sensing is None
    for name in ("sensed_swerve", "sensed_patrol"):
        assert Scenario.load(name).sensing is not None


@pytest.mark.parametrize(
    "change, key, words",
    [
        (lambda d: d["obstacle"][0].update(accel_mps2=[[0, 0, 0, 0], [2, 0.6, 0, 0]]),
         'obstacle[0] ("ball").accel_mps2[1]', "breaks the bound the GCU assumes"),
        (lambda d: d["obstacle"][0].update(max_accel_mps2=0.1),
         'obstacle[0] ("ball").accel_mps2[1]', "max_accel_mps2"),
        (lambda d: d["obstacle"].append({"id": "w", "shape": "sphere", "radius_m": 1,
                                         "waypoints": [[0, 1, 1, 1], [5, 9, 1, 1]]}),
         'obstacle[1] ("w").waypoints', "turns at once"),
        (lambda d: d["obstacle"][0].update(known_from_s=3.0),
         'obstacle[0] ("ball").known_from_s', "sensors"),
        (lambda d: d["sensing"].update(horizon_s=0.15), "sensing.horizon_s", "must exceed"),
        (lambda d: d["sensing"].pop("latency_s"), "sensing.latency_s", "missing"),
        (lambda d: d["sensing"].update(rate_hz=0), "sensing.rate_hz", "> 0"),
        (lambda d: d["sensing"].update(position_noise_m=-1), "sensing.position_noise_m", ">= 0"),
        (lambda d: d["sensing"].update(range_m=float("nan")), "sensing.range_m", ""),
        (lambda d: d["sensing"].update(fov_deg=90), "sensing.fov_deg", "unknown"),
    ],
)  # fmt: skip
def test_a_broken_sensing_scene_is_refused_in_one_line(change, key, words):
    data = _scene()
    data["sensing"] = dict(data["sensing"])
    change(data)
    with pytest.raises(ScenarioError) as err:
        Scenario.from_dict(data)
    assert err.value.key == key and words in str(err.value)
    assert "\n" not in str(err.value)


def test_an_obstacles_own_bound_overrides_the_tables():
    data = _scene()
    data["obstacle"][0]["max_accel_mps2"] = 0.25
    sc = Scenario.from_dict(data)
    assert sc.sensing.bound_for(sc.obstacles[0]) == 0.25
    data["obstacle"][0].pop("max_accel_mps2")
    sc = Scenario.from_dict(data)
    assert sc.sensing.bound_for(sc.obstacles[0]) == 0.5


# -- messages --------------------------------------------------------------------------------
def _observations(**change):
    fields = {
        "sim_time_s": 1.0, "times_s": [0.8, 0.9], "ids": ("a", "a"), "shapes": ("sphere",) * 2,
        "half_sizes_m": [[1, 1, 1]] * 2, "yaw_rad": [0, 0], "positions_m": [[1, 2, 3]] * 2,
    }  # fmt: skip
    fields.update(change)
    return Observations(**fields)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"times_s": [0.8, 1.5]}, "Observations.times_s"),  # from the future
        ({"times_s": [0.8]}, "Observations.times_s"),
        ({"positions_m": [[1, 2, float("nan")]] * 2}, "Observations.positions_m"),
        ({"half_sizes_m": [[1, 1, 0]] * 2}, "Observations.half_sizes_m"),
        ({"shapes": ("sphere", "cone")}, "Observations.shapes[1]"),
        ({"ids": ("a", "")}, "Observations.ids[1]"),
    ],
)
def test_observations_are_validated_at_the_edge(change, field):
    with pytest.raises(MessageError) as err:
        _observations(**change)
    assert err.value.field == field


def test_observations_and_envelopes_cross_the_wire_on_their_keys():
    msg = _observations()
    back = wire.CODEC.decode(wire.CODEC.encode(msg))
    assert back.ids == msg.ids and np.array_equal(back.positions_m, msg.positions_m)
    env = Envelopes(sim_time_s=2.0, ids=("a",), shapes=("box",), positions_m=[[1, 2, 3]],
                    velocities_mps=[[0, 1, 0]], half_sizes_m=[[1, 2, 3]], yaw_rad=[0.5],
                    inflation_m=[0.7], observed_s=[1.9])  # fmt: skip
    assert wire.CODEC.decode(wire.CODEC.encode(env)).inflation_m.tolist() == [0.7]
    keys = wire.Keys("r1")
    assert keys.expected_for(keys.observed).types == (Observations,)
    assert keys.expected_for(keys.envelopes).types == (Envelopes,)
    with pytest.raises(MessageError):
        Envelopes(sim_time_s=2.0, ids=("a",), shapes=("box",), positions_m=[[1, 2, 3]],
                  velocities_mps=[[0, 1, 0]], half_sizes_m=[[1, 2, 3]], yaw_rad=[0.5],
                  inflation_m=[-0.1], observed_s=[1.9])  # fmt: skip


# -- the sensors -----------------------------------------------------------------------------
def test_the_sensors_observe_at_their_rate_with_latency_range_and_noise():
    data = _scene({"rate_hz": 20, "position_noise_m": 0.1, "latency_s": 0.25,
                   "max_accel_mps2": 0.5, "range_m": 12, "seed": 4})  # fmt: skip
    data["obstacle"].append({"id": "far", "shape": "box", "size_m": [2, 2, 2],
                             "position_m": [45, 45, 25]})  # fmt: skip
    sc = Scenario.from_dict(data)
    sim = WorldSim(sc)
    uav = np.array([[25.0, 25.0, 10.0]])  # 10 m from the ball's centre (9 m from its surface)
    first = sim.observe(0.0, uav)
    # From PRE_RUN_S before the run to t - latency, every 1/20 s, only the ball in range.
    assert set(first.ids) == {"ball"}
    assert first.times_s.min() == pytest.approx(-PRE_RUN_S)
    assert first.times_s.max() == pytest.approx(-0.25)
    assert len(first.ids) == round((PRE_RUN_S - 0.25) * 20) + 1
    second = sim.observe(1.0, uav)  # the next batch: nothing twice, nothing skipped
    assert np.allclose(np.diff(np.concatenate([first.times_s, second.times_s])), 0.05)
    assert second.times_s.max() == pytest.approx(0.75)
    assert set(sim.observe(2.0, [[44.0, 44.0, 20.0]]).ids) == {"far"}  # range follows the UAV
    # Noise: the observed minus the true centre (the oracle's own motion), sigma 0.1 per axis.
    ball = oracle.accelerating([25, 35, 10], [0, -0.5, 0], [[0, 0, 0, 0], [4, 0, 0.2, 0]])
    batches = [sim.observe(t, uav) for t in np.arange(3.0, 40.0, 1.0)]
    err = np.concatenate([b.positions_m - ball.at(b.times_s)
                          for b in batches])  # fmt: skip
    # 740 x 3 samples: the sample std is within 10 % of sigma with probability > 0.999.
    assert err.std() == pytest.approx(0.1, rel=0.1) and abs(err.mean()) < 0.02
    assert sim.observations == len(first.ids) + len(second.ids) + len(err) + 20


def test_without_sensing_the_world_simulation_is_the_oracle():
    sc = Scenario.load("swerve")
    sim = WorldSim(sc)
    assert sim.observe(1.0, [[0, 0, 0]]) is None and sim.report() is None
    assert isinstance(sim.snapshot(2.0), ObstacleStates)


# -- the estimator ---------------------------------------------------------------------------
def test_a_line_is_fitted_exactly_and_the_noise_bound_is_the_closed_form():
    t = np.linspace(-1.0, 0.0, 11)
    p0, v0 = np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.25, -1.0])
    p, v, ep, ev = fit(t, p0 + t[:, None] * v0, 0.0, 0.0, 0.0)
    assert np.allclose(p, p0, atol=1e-12) and np.allclose(v, v0, atol=1e-12)
    assert ep == 0.0 and ev == 0.0
    # Noise only: sigma sqrt((X^T X)^-1)_ii for a line fitted at the window's end.
    x = np.column_stack([np.ones_like(t), t])
    cov = np.linalg.inv(x.T @ x)
    _, _, ep, ev = fit(t, p0 + t[:, None] * v0, 0.0, 0.05, 0.0)
    assert ep == pytest.approx(NOISE_SIGMAS * 0.05 * math.sqrt(cov[0, 0]), rel=1e-12)
    assert ev == pytest.approx(NOISE_SIGMAS * 0.05 * math.sqrt(cov[1, 1]), rel=1e-12)


def test_a_constant_velocity_obstacle_is_tracked_to_the_noise_level_with_latency():
    """The estimate at the newest observation is as good as the noise allows, and predicted
    to now (latency_s later) it is where the obstacle is now."""
    rng = np.random.default_rng(5)
    sigma, latency = 0.05, 0.3
    spec = Scenario.from_dict(
        _scene(
            {"rate_hz": 10, "position_noise_m": sigma, "latency_s": latency, "max_accel_mps2": 0.0},
            obstacles=[],
        )  # fmt: skip
    ).sensing
    p0, v0 = np.array([10.0, 5.0, 3.0]), np.array([1.5, -0.5, 0.2])
    errors, bounds = [], []
    for trial in range(300):  # bounded
        tracker = Tracker(spec, {})
        now = 5.0 + 0.01 * trial
        times = np.arange(-2.0, now - latency + 1e-9, 0.1)
        points = p0 + times[:, None] * v0 + rng.normal(0, sigma, (len(times), 3))
        tracker.add(Observations(sim_time_s=now, times_s=times, ids=("o",) * len(times),
                                 shapes=("sphere",) * len(times),
                                 half_sizes_m=np.ones((len(times), 3)),
                                 yaw_rad=np.zeros(len(times)), positions_m=points))  # fmt: skip
        (ob,) = tracker.obstacles(now)
        assert ob.motion.times_s[0] == pytest.approx(times[-1])  # the estimate's time
        errors.append(np.linalg.norm(ob.motion.position(now) - (p0 + now * v0)))
        bounds.append(float(ob.inflation.at(now)))
    errors = np.array(errors)
    # a = 0: the bound is the noise alone, 5 sigma of the estimate: never exceeded here, and
    # the errors are at the noise level: their RMS is sigma_hat sqrt(3) (3 axes), sigma_hat =
    # the bound / 5, within 20 % (300 trials: the RMS's own spread is ~5 %).
    assert np.all(errors <= np.array(bounds))
    sigma_hat = np.median(bounds) / NOISE_SIGMAS
    assert np.sqrt(np.mean(errors**2)) == pytest.approx(sigma_hat * math.sqrt(3), rel=0.2)
    assert np.median(bounds) < 0.25  # 5 cm of noise, 10 Hz: tracked to a few cm


def _random_profile(rng, a_max: float, v0, t_end: float):
    """Rows (t, ax, ay, az) over [0, t_end], |a| <= a_max: random, bang-bang or steady."""
    kind = rng.integers(3)
    rows, t = [], 0.0
    while t < t_end:  # bounded: >= 0.1 s per row
        if kind == 0:
            a = rng.normal(size=3)
            a *= rng.uniform(0, a_max) / np.linalg.norm(a)
        elif kind == 1:  # full thrust one way or the other (the worst case for the bound)
            a = rng.choice([-1.0, 1.0]) * a_max * np.eye(3)[rng.integers(3)]
        else:
            a = np.full(3, a_max / math.sqrt(3))
        rows.append([t, *a])
        t += float(rng.uniform(0.1, 2.0))
    return rows


@pytest.mark.parametrize("sigma", [0.0, 0.05])
def test_the_envelope_contains_every_admissible_motion(sigma):
    """Property: for random acceleration profiles within the bound (random, bang-bang,
    steady), the true centre (the oracle's motion) is inside the envelope at every sampled
    time of the horizon after the estimate. Without noise the bound is hard; with noise it
    holds with probability 1 - 1.5e-5 per estimate (NOISE_SIGMAS): fixed seed."""
    rng = np.random.default_rng(11)
    a_max, horizon = 0.5, 3.0
    spec = Scenario.from_dict(
        _scene(
            {
                "rate_hz": 10,
                "position_noise_m": sigma,
                "latency_s": 0.1,
                "max_accel_mps2": a_max,
                "horizon_s": horizon,
            }
        )  # fmt: skip
    ).sensing
    for trial in range(150):  # bounded
        v0 = rng.normal(size=3)
        rows = _random_profile(rng, a_max, v0, 12.0)
        truth = oracle.accelerating(rng.uniform(0, 10, 3), v0, rows)
        t_obs = float(rng.uniform(2.0, 8.0))
        times = np.arange(t_obs - 2.0, t_obs + 1e-9, 0.1)
        points = truth.at(times) + rng.normal(0, 1, (len(times), 3)) * sigma
        tracker = Tracker(spec, {})
        tracker.add(Observations(sim_time_s=t_obs + 0.1, times_s=times, ids=("o",) * len(times),
                                 shapes=("sphere",) * len(times),
                                 half_sizes_m=np.ones((len(times), 3)),
                                 yaw_rad=np.zeros(len(times)), positions_m=points))  # fmt: skip
        (ob,) = tracker.obstacles(t_obs + 0.1)
        ts = np.linspace(t_obs, t_obs + horizon, 31)
        off = np.linalg.norm(truth.at(ts) - ob.motion.position(ts), axis=1)
        assert np.all(off <= ob.inflation.at(ts) + 1e-9), (trial, off - ob.inflation.at(ts))


def test_an_obstacle_out_of_sight_for_the_horizon_leaves_the_supervisors_world():
    spec = Scenario.from_dict(_scene()).sensing
    tracker = Tracker(spec, {})
    times = np.arange(0.0, 1.0, 0.1)
    tracker.add(Observations(sim_time_s=1.0, times_s=times, ids=("o",) * 10,
                             shapes=("sphere",) * 10, half_sizes_m=np.ones((10, 3)),
                             yaw_rad=np.zeros(10), positions_m=np.zeros((10, 3))))  # fmt: skip
    assert len(tracker.obstacles(1.0)) == 1
    assert len(tracker.obstacles(0.9 + spec.horizon_s - 0.01)) == 1
    assert tracker.obstacles(0.9 + spec.horizon_s + 0.01) == ()
    two = Tracker(spec, {})  # two observations: no velocity yet, not in the world
    two.add(Observations(sim_time_s=1.0, times_s=[0.0, 0.1], ids=("o", "o"),
                         shapes=("sphere",) * 2, half_sizes_m=np.ones((2, 3)),
                         yaw_rad=np.zeros(2), positions_m=np.zeros((2, 3))))  # fmt: skip
    assert two.obstacles(1.0) == ()


# -- the envelope check in gcu/world.py ------------------------------------------------------
def _rho(infl: Inflation, t) -> np.ndarray:
    """rho from its definition (gcu/world.py, `Inflation`), written again."""
    tau = np.clip(np.asarray(t, dtype=float) - infl.t_s, 0.0, infl.horizon_s)
    return infl.position_m + infl.velocity_mps * tau + 0.5 * infl.accel_mps2 * tau * tau


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_the_envelope_check_is_a_lower_bound_within_its_tolerance(shape):
    """Against dense sampling of g(t) = f(r(t)) - rho(t) (the oracle's distances and motion):
    the true minimum lies in [sampled - L h / 2, sampled] (g is L-Lipschitz, L = the UAV's
    speed + the obstacle's + rho's growth rate; h the spacing), and the reported value in
    [true - INFLATION_TOL_M, true] (gcu/world.py): so reported <= sampled (+ 1e-9 of
    round-off) and >= sampled - L h / 2 - INFLATION_TOL_M."""
    rng = np.random.default_rng(2)
    dense = np.linspace(0.0, 6.0, 12001)
    h = dense[1] - dense[0]
    for trial in range(40):  # bounded
        c0, v = rng.uniform(-3, 3, 3), rng.normal(size=3)
        infl = Inflation(float(rng.uniform(0, 2)), float(rng.uniform(0, 0.3)),
                         float(rng.uniform(0, 0.5)), float(rng.uniform(0, 1)), 3.0)  # fmt: skip
        motion = Motion.constant_velocity(c0, v, 0.0)
        if shape == "sphere":
            ob = Obstacle("o", "sphere", motion, radius_m=1.0, inflation=infl)
            body_shape = oracle.Sphere(1.0)
        else:
            ob = Obstacle("o", "box", motion, half_size_m=(1.0, 0.5, 0.75), yaw_rad=0.4,
                          inflation=infl)  # fmt: skip
            body_shape = oracle.Box((2.0, 1.0, 1.5), 0.4)
        body = oracle.Body("o", oracle.linear(c0, v), body_shape)
        times = np.arange(0.0, 7.0, 1.0)
        path = rng.uniform(-6, 6, (len(times), 3))
        world = World((ob,), [-100] * 3, [100] * 3)
        reported = world.interval_clearance(times, path).clearance_m[:, 0].min()
        p = np.column_stack([np.interp(dense, times, path[:, i]) for i in range(3)])
        g = body_shape.clearance(p - body.motion.at(dense)) - _rho(infl, dense)
        speed = np.linalg.norm(np.diff(path, axis=0), axis=1).max()
        lipschitz = speed + np.linalg.norm(v) + infl.velocity_mps + infl.accel_mps2 * 3.0
        assert reported <= g.min() + 1e-9, trial
        assert reported >= g.min() - lipschitz * h / 2 - INFLATION_TOL_M - 1e-9, trial


# -- the supervisor never holds the truth ------------------------------------------------------
def _reachable(root, limit: int = 200_000):
    """Every object the instance `root` holds, through instance attributes (``__dict__`` and
    slots) and containers, bounded; classes, functions and modules are not followed (they
    lead to every module's globals, which is not what an instance holds)."""
    seen, stack, out = set(), [root], []
    leaves = (str, bytes, int, float, bool, type(None), np.ndarray, type, types.ModuleType,
              types.FunctionType, types.BuiltinFunctionType)  # fmt: skip
    while stack and len(out) < limit:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        out.append(obj)
        if isinstance(obj, leaves):
            continue
        if isinstance(obj, dict):
            stack.extend(obj.keys())
            stack.extend(obj.values())
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack.extend(obj)
        else:
            stack.extend(vars(obj).values() if hasattr(obj, "__dict__") else ())
            for cls in type(obj).__mro__:
                for name in getattr(cls, "__slots__", ()):
                    if hasattr(obj, name):
                        stack.append(getattr(obj, name))
    assert len(out) < limit
    return out


def test_a_sensed_supervisor_has_no_access_to_the_true_motion():
    sc = Scenario.load("sensed_patrol")
    sup = Supervisor(sc)
    assert sup.scenario.obstacles == () and sup.world.obstacles == ()
    with pytest.raises(ValueError, match="truth"):
        sup.summary()
    sim = WorldSim(sc)
    for t in (0.0, 1.0, 2.0):
        sup.on_observations(sim.observe(t, sup.uav_positions()))
    assert {o.id for o in sup.world.obstacles} <= {o.id for o in sc.obstacles}
    # The truth that feeds it: the scenario's specs, the world simulation's obstacles and
    # their true motions, none of them held by the supervisor.
    truth = sim.truth.obstacles
    spec_ids = (
        {id(o) for o in sc.obstacles} | {id(o) for o in truth} | {id(o.motion) for o in truth}
    )
    held = _reachable(sup)
    # The walk sees what a supervisor holds: its predictions here, the truth in an oracle one.
    assert sum(isinstance(obj, Motion) for obj in held) >= len(sup.world.obstacles) > 0
    oracle_sup = Supervisor(Scenario.load("swerve"))
    assert any(type(obj).__name__ == "ObstacleSpec" for obj in _reachable(oracle_sup))
    for obj in held:
        assert id(obj) not in spec_ids
        assert type(obj).__name__ != "ObstacleSpec"
        if isinstance(obj, Motion):  # only the supervisor's own predictions: constant velocity
            assert obj.accelerations_mps2 is None and len(obj.times_s) == 1
        assert not isinstance(obj, WorldSim)
    with pytest.raises(TypeError):
        sup.on_observations(sim.snapshot(3.0))
    with pytest.raises(ValueError, match="without"):
        Supervisor(Scenario.load("swerve")).on_observations(sim.observe(3.0, [[0, 0, 0]]))


# -- flights: caught before contact, safe against the truth -----------------------------------
def _swerve_scene() -> Scenario:
    """A sphere 8 m to the side of the straight flight, at rest where the UAV passes at
    t ~ 9 s, that swerves across the path: 0.5 m/s^2 towards it from t = 1 s for 4 s, then
    braking for 4 s: on the path (y = 25) at t = 9 s. At t = 0 nothing says it will."""
    data = _scene(obstacles=[{
        "id": "swerver", "shape": "sphere", "radius_m": 1.0, "position_m": [37.5, 33, 10],
        "accel_mps2": [[0, 0, 0, 0], [1, 0, -0.5, 0], [5, 0, 0.5, 0], [9, 0, 0, 0]],
    }])  # fmt: skip
    data["scenario"]["duration_s"] = 90  # it parks on the path: the detour takes a while
    return Scenario.from_dict(data)


@pytest.mark.slow
def test_a_maneuver_that_would_hit_an_approved_flight_is_caught_before_contact():
    """The first plan is approved (the swerver is at rest 8 m away) and, flown as approved,
    would come below the safety radius of the true swerver (the oracle's own motion); the
    sensed GCU finds the conflict while monitoring, before that time, and the flight stays
    safe against the truth."""
    sc = _swerve_scene()
    seen = []
    res = run_scenario(sc, observer=seen.append)
    approved = next(m for m in seen if getattr(m, "decision", None) == "approved")
    first = next(m for m in seen if getattr(m, "states", None) is not None
                 and m.plan_id == approved.plan_id)  # fmt: skip
    assert approved.sim_time_s == 0.0 and first.purpose == "goal"
    scene = oracle.scene_from_scenario(sc)
    t, p = first.times_s, first.positions_m
    dense = np.arange(t[0], t[-1], 0.01)
    near = [oracle.clearance_at(x, oracle.path_at(t, p, x), scene.bodies[0]) for x in dense]
    contact = dense[np.argmax(np.array(near) < sc.safety_radius_m)]
    assert min(near) < sc.safety_radius_m  # it would have hit
    caught = [e for e in res.events if e["kind"] == "conflict" and "monitoring" in e["text"]]
    assert caught and caught[0]["sim_time_s"] < contact - 2.0  # seconds before contact
    clr = oracle.flown_clearance(res.summary, sc, "uav1")
    assert clr.min_lower_m >= sc.safety_radius_m and res.ok
    obstacles = res.sensing["obstacles"]
    assert all(o["outside_envelope"] == 0 for o in obstacles.values())
    assert all(0 < o["max_position_error_m"] < 0.5 for o in obstacles.values())


@pytest.mark.slow
def test_the_naive_sensed_gcu_lets_a_maneuver_through_where_the_envelopes_do_not():
    """sensed_swerve flown by the naive GCU (the same estimates, no envelope) comes below the
    safety radius of the true obstacles; with the envelopes it does not (the oracle)."""
    sc = Scenario.load("sensed_swerve")
    naive = run_scenario(sc, envelopes=False)
    assert oracle.flown_clearance(naive.summary, sc, "uav1").min_sampled_m < sc.safety_radius_m
    res = run_scenario(sc)
    assert oracle.flown_clearance(res.summary, sc, "uav1").min_lower_m >= sc.safety_radius_m


@pytest.mark.slow
def test_the_summary_clearance_is_against_the_truth_and_agrees_with_dense_sampling():
    sc = Scenario.load("sensed_patrol")
    res = run_scenario(sc)
    for uid, u in res.summary["uavs"].items():
        clr = oracle.flown_clearance(res.summary, sc, uid)
        assert clr.min_lower_m - 1e-9 <= u["min_clearance_m"] <= clr.min_sampled_m + 1e-9
        assert u["collisions"] == 0 and u["min_clearance_m"] >= sc.safety_radius_m
    assert res.ok
    report = res.sensing
    assert report["settings"]["range_m"] == 25 and report["observations"] > 0
    assert set(report["obstacles"]) == {o.id for o in sc.obstacles}


@pytest.mark.slow
def test_the_recording_shows_the_observations_and_the_envelopes(tmp_path):
    """A real .rrd of sensed_swerve, read back: every observation (of the run, not the
    warm-up) at its time and place, and at every tick each envelope around the supervisor's
    estimate, larger than the obstacle by the inflation it had then."""
    import rerun as rr
    from test_recording import read_rows

    from dcuav.common.recording.recorder import Recorder, blueprint_for_scenario

    sc = Scenario.load("sensed_swerve")
    seen = []
    path = tmp_path / "recording.rrd"
    rec = rr.RecordingStream("dcuav", recording_id="sensed")
    rec.save(path, default_blueprint=blueprint_for_scenario(sc))
    recorder = Recorder.for_scenario(rec, sc)

    def both(msg):
        seen.append(msg)
        recorder.record(msg)

    run_scenario(sc, observer=both)
    recorder.flush()
    rec.flush()
    rec.disconnect()
    rows = read_rows(path)
    observed = [m for m in seen if isinstance(m, Observations)]
    envelopes = [m for m in seen if isinstance(m, Envelopes)]
    for oid in ("swerver", "crate"):
        points = [r for r in rows[f"/world/observed/{oid}"] if "Points3D:positions" in r]
        want = [
            (t, p)
            for m in observed
            for t, i, p in zip(m.times_s, m.ids, m.positions_m, strict=True)
            if i == oid and t >= 0
        ]
        assert [r["sim_time"] for r in points] == pytest.approx([t for t, _ in want])
        got = np.array([r["Points3D:positions"][0] for r in points])
        assert np.allclose(got, [p for _, p in want], atol=1e-5)  # float32 in the file
        drawn = [r for r in rows[f"/world/envelopes/{oid}"] if any("centers" in k for k in r)]
        assert len(drawn) == len(envelopes) > 10
        for r, env in zip(drawn, envelopes, strict=True):
            i = env.ids.index(oid)
            half = next(v for k, v in r.items() if k.endswith("half_sizes"))[0]
            assert np.allclose(half, env.half_sizes_m[i] + env.inflation_m[i], atol=1e-5)
            assert env.inflation_m[i] > 0


# -- the sensed supervisor's inputs, one call at a time (fast: in `make mutation`) -----------
def _fed(envelopes=True, obstacles=None, times=(0.0, 1.0)):
    """A sensed supervisor after the sensors' batches at `times` (the first also carries the
    PRE_RUN_S warm-up), and the scenario."""
    sc = Scenario.from_dict(_scene(obstacles=obstacles))
    sup, sim = Supervisor(sc, envelopes=envelopes), WorldSim(sc)
    for t in times:
        sup.on_observations(sim.observe(t, sup.uav_positions()))
    return sc, sup


_BALL_AND_CRATE = [
    {"id": "ball", "shape": "sphere", "radius_m": 1.0, "position_m": [25, 35, 10],
     "velocity_mps": [0, -0.5, 0]},
    {"id": "crate", "shape": "box", "size_m": [2, 4, 6], "yaw_rad": 0.3,
     "position_m": [30, 10, 10]},
]  # fmt: skip


def test_approvals_see_one_planner_step_more_of_the_envelopes_than_monitoring():
    """Both worlds hold the same estimates (motion, shape, size, yaw) from the newest
    observation (t = 1 - latency 0.1 s); only the envelopes' horizons differ: approvals look
    horizon_s + dt_s ahead, monitoring horizon_s (module doc of gcu/sensing.py)."""
    sc, sup = _fed(obstacles=_BALL_AND_CRATE)
    h, dt = sc.sensing.horizon_s, sc.dt_s
    approve, watch = sup._world_for("uav1"), sup._world_for("uav1", monitor=True)
    assert [o.id for o in approve.obstacles] == [o.id for o in watch.obstacles] == ["ball", "crate"]
    for a, m in zip(approve.obstacles, watch.obstacles, strict=True):
        assert a.inflation.horizon_s == pytest.approx(h + dt)
        assert m.inflation.horizon_s == pytest.approx(h)
        assert dataclasses.replace(a.inflation, horizon_s=h) == m.inflation
        assert a.inflation.t_s == pytest.approx(0.9) and a.inflation.position_m > 0
        assert a.motion == m.motion and a.shape == m.shape
    crate = approve.obstacle("crate")
    assert crate.half_size_m == pytest.approx((1, 2, 3)) and crate.yaw_rad == pytest.approx(0.3)
    assert approve.obstacle("ball").radius_m == pytest.approx(1.0)
    # The estimate of the moving ball: its velocity within the fit's own error bound.
    est = sup.tracker.estimate("ball")
    assert np.abs(est.velocity_mps - [0, -0.5, 0]).max() <= est.velocity_error_mps
    # The naive GCU: the same estimates without any envelope, in both worlds.
    _, naive = _fed(envelopes=False, obstacles=_BALL_AND_CRATE)
    for w in (naive._world_for("uav1"), naive._world_for("uav1", monitor=True)):
        assert [o.inflation for o in w.obstacles] == [None, None]
        got, want = w.obstacle("ball").motion, approve.obstacle("ball").motion
        assert np.array_equal(got.positions_m, want.positions_m)
        assert np.array_equal(got.velocity_after_mps, want.velocity_after_mps)
    # The envelopes it publishes are the approval world's, at the time asked.
    env = sup.envelopes(2.0)
    assert env.ids == ("ball", "crate")
    want = [o.inflation.at(2.0) for o in approve.obstacles]
    assert env.inflation_m == pytest.approx(want)
    assert Supervisor(Scenario.load("swerve")).envelopes(2.0) is None


def test_a_late_batch_is_judged_at_the_supervisors_own_time():
    """Observations that reach a supervisor already at t = 10 s, taken before t = 1 s: older
    than horizon_s then, so nothing of them enters its world (a batch's own time would let a
    stale estimate in)."""
    sc = Scenario.from_dict(_scene())
    sup, sim = Supervisor(sc), WorldSim(sc)
    start = np.zeros(12)
    start[0:3] = sc.uavs[0].start_m
    sup.on_state(UavState(uav_id="uav1", sim_time_s=10.0, state=start, plan_id=-1,
                          reached=False))  # fmt: skip
    sup.on_observations(sim.observe(1.0, sup.uav_positions()))
    assert sup.world.obstacles == () and sup._world_for("uav1", monitor=True).obstacles == ()
    on_time = Supervisor(sc)
    on_time.on_observations(WorldSim(sc).observe(1.0, on_time.uav_positions()))
    assert [o.id for o in on_time.world.obstacles] == ["ball"]


def test_a_sensed_conflicts_obstacle_is_as_large_as_its_envelope_then():
    """What the rule of intermediate goals goes round: a sensed obstacle grown by its
    envelope at the conflict's time (sphere: radius; box: every half size; yaw kept), another
    UAV as a sphere of the traffic radius, the bounds as nothing."""
    sc, sup = _fed(obstacles=_BALL_AND_CRATE)
    u = sup._uav("uav1")
    for t in (0.0, 2.5, 9.0):
        ball, crate = sup.world.obstacle("ball"), sup.world.obstacle("crate")
        b = sup._obstacle_of(u, "ball", t)
        assert b.shape == "sphere" and b.motion == ball.motion
        assert b.radius_m == pytest.approx(1.0 + float(ball.inflation.at(t)))
        c = sup._obstacle_of(u, "crate", t)
        grow = float(crate.inflation.at(t))
        assert c.shape == "box" and c.half_size_m == pytest.approx((1 + grow, 2 + grow, 3 + grow))
        assert c.yaw_rad == pytest.approx(0.3) and c.motion == crate.motion
    assert sup._obstacle_of(u, "ball", 9.0).radius_m > sup._obstacle_of(u, "ball", 0.0).radius_m
    other = sup._obstacle_of(u, "uav:uav2", 3.0)
    assert other.shape == "sphere" and other.radius_m == sup.settings.traffic_radius_m
    assert sup._obstacle_of(u, "bounds:z_min", 3.0) is None
    assert sup._obstacle_of(u, "nowhere", 3.0) is None
    _, naive = _fed(envelopes=False, obstacles=_BALL_AND_CRATE)  # no envelope: as estimated
    assert naive._obstacle_of(naive._uav("uav1"), "ball", 9.0) == naive.world.obstacle("ball")


def _watched(gap_m: float):
    """A sensed supervisor that approved the direct flight (5, 25, 10) -> (45, 25, 10) before
    any observation, then sees a ball at rest gap_m beyond the envelopes' sizes from the goal
    (where the flight, and its hover tail, come nearest; rho is largest there). Returns the
    supervisor, the approval world's required gap minus the monitoring world's, and the
    remaining flight."""
    probe = _fed(obstacles=[{"id": "ball", "shape": "sphere", "radius_m": 1.0,
                             "position_m": [25, 45, 10]}])[1].world.obstacle("ball")  # fmt: skip
    h = Scenario.from_dict(_scene()).sensing.horizon_s
    rho_watch = float(dataclasses.replace(probe.inflation, horizon_s=h).at(1e3))
    rho_approve = float(probe.inflation.at(1e3))
    y = 25 + 1.0 + 0.5 + rho_watch + gap_m
    sc = Scenario.from_dict(_scene(obstacles=[{"id": "ball", "shape": "sphere", "radius_m": 1.0,
                                               "position_m": [45, y, 10]}]))  # fmt: skip
    sup, sim = Supervisor(sc), WorldSim(sc)
    agent = UavAgent(sc, "uav1")
    sup.on_state(agent.state_report(0.0))
    v = sup.review(agent.propose())
    assert v.decision == "approved"  # nothing observed yet
    sup.on_observations(sim.observe(1.0, sup.uav_positions()))
    times, pos, _ = sup._remaining(sup._uav("uav1"))
    return sup, rho_approve - rho_watch, (times, pos)


def test_monitoring_checks_approved_flights_against_the_monitoring_envelopes():
    """Half-way between the two envelopes' sizes the approved flight stays approved (an
    approval would have refused it); inside the monitoring envelope it is a conflict, and the
    sensed search starts from the direct route."""
    gap = 0.5 * _watched(0.0)[1]
    assert gap > 0.5  # a planner step of growth: a + e_v at least
    sup, _, (times, pos) = _watched(gap)
    assert sup.monitor(1.0) == []
    req = sup.settings.required_m
    assert not sup._world_for("uav1").check(times, pos, req).safe
    assert sup._world_for("uav1", monitor=True).check(times, pos, req).safe
    sup, _, _ = _watched(-0.2)
    (v,) = sup.monitor(1.0)
    assert v.decision in ("intermediate_goals", "approved") and v.conflict.obstacle_id == "ball"
    assert any(e["kind"] == "conflict" and "monitoring" in e["text"] for e in sup.events)


def test_a_sensed_monitoring_conflict_is_searched_from_the_direct_route():
    """The approved flight goes via one goal round ball A; ball B, seen now, sits on its
    state 12. The goals left were chosen for predictions since replaced, so the sensed search
    starts again from the direct route: each route it offers has the one goal round the
    conflict, not the old goal plus another."""
    from dcuav.uav.planner import plan

    start, goal = [5, 5, 5], [25, 25, 10]
    a_ball = {"id": "A", "shape": "sphere", "radius_m": 1.5,
              "position_m": plan(start, goal).states[5, 0:3].tolist()}  # fmt: skip
    data = _scene(obstacles=[a_ball], duration_s=60)
    data["world"]["bounds_max_m"] = [40, 40, 25]
    data["uav"] = [{"id": "uav1", "start_m": start, "goal_m": goal}]
    oracle_data = {k: v for k, v in data.items() if k != "sensing"}
    sup0 = Supervisor(Scenario.from_dict(oracle_data))
    agent = UavAgent(Scenario.from_dict(oracle_data), "uav1")
    sup0.on_state(agent.state_report(0.0))
    msg = agent.propose()
    for _ in range(20):  # bounded: a negotiation takes a few rounds
        if msg is None:
            break
        msg = sup0.review(msg) if not hasattr(msg, "decision") else agent.on_verdict(msg)
    via = agent.approved
    assert via.intermediate_goals_m.shape == (1, 3)
    data["obstacle"].append({"id": "B", "shape": "sphere", "radius_m": 1.0,
                             "position_m": via.states[12, 0:3].tolist()})  # fmt: skip
    sc = Scenario.from_dict(data)
    sup = Supervisor(sc)
    sup.on_state(UavAgent(sc, "uav1").state_report(0.0))
    u = sup._uav("uav1")
    u.approved, u.plans[via.plan_id] = via, via
    sup.on_observations(WorldSim(sc).observe(0.0, sup.uav_positions()))
    (v,) = sup.monitor(0.0)
    assert v.decision == "intermediate_goals", v.reason
    assert v.intermediate_goals_m.shape == (1, 3)
    assert not np.allclose(v.intermediate_goals_m[0], via.intermediate_goals_m[0])
    assert all(len(r.goals) == 1 for r in u.negotiation.queue)
