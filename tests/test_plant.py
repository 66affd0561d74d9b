"""The rigid-body plant and its tracking controller (`dcuav.uav.plant`, issue 16).

References: closed forms of the model (free fall, hover, constant torque), the order of the
classical Runge-Kutta scheme (4), the statistics of a first-order Gauss-Markov process, and
the plan itself (what the GCU approved) for the closed loop. Each tolerance says why."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dcuav.common.domain.model import NX, get_params, model_constants, rotor_speeds_squared
from dcuav.uav.planner import plan
from dcuav.uav.plant import (
    RIGID_GOAL_TOLERANCE_M,
    Plant,
    PlantSpec,
    TrackingGains,
    Wind,
    WindSpec,
    allocate,
    build_reference,
    fly_plan,
    rk4_step,
    rotor_bounds,
    true_params,
)

P = get_params("paper")
CASE1 = ((5.0, 7.0, 2.0), (10.0, 33.0, 45.0))  # SPEC section 5
CASE2_GOALS = ((6.0, 13.0, 20.0), (9.0, 20.0, 25.0), (10.0, 33.0, 45.0))  # p_d1, p_d2, p_d
ISSUE_WIND = WindSpec(mean_mps=(1.0, -0.5, 0.0), gust_std_mps=0.6, gust_time_s=2.0, seed=7)
ISSUE = PlantSpec(  # issue 16's tables
    "rigid_body", mass_error=0.1, inertia_error=0.1, drag_n_per_mps=0.1, wind=ISSUE_WIND
)
CALM = PlantSpec("rigid_body")
# RK4 reproduces polynomials of degree <= 4 exactly: what is left is rounding, ~1e-16 relative
# per operation over a few hundred steps of values of order 10.
EXACT = 1e-11


def _at(position, velocity=(0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(NX)
    x[0:3], x[3:6] = position, velocity
    return x


@pytest.fixture(scope="module")
def case1():
    r = plan(*CASE1)
    return r.states, r.controls


@pytest.fixture(scope="module")
def case2():
    """The paper's Case 2 route, T1 = [T_d1, T_d2, T_d], legs joined as `UavAgent` joins them."""
    x, states, controls = _at(CASE1[0]), [_at(CASE1[0])[None]], []
    for goal in CASE2_GOALS:
        r = plan(x, goal)
        states.append(r.states[1:])
        controls.append(r.controls)
        x = r.states[-1]
    return np.vstack(states), np.vstack(controls)


# -- settings ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"model": "dryden"}, "PlantSpec.model"),
        ({"rate_hz": 40.0}, "PlantSpec.rate_hz"),
        ({"rate_hz": float("nan")}, "PlantSpec.rate_hz"),
        ({"mass_error": -1.0}, "PlantSpec.mass_error"),
        ({"inertia_error": "0.1"}, "PlantSpec.inertia_error"),
        ({"drag_n_per_mps": -0.1}, "PlantSpec.drag_n_per_mps"),
        ({"max_thrust_to_weight": 1.0}, "PlantSpec.max_thrust_to_weight"),
        ({"wind": {"mean_mps": [1, 0, 0]}}, "PlantSpec.wind"),
    ],
)
def test_plant_spec_names_the_bad_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        PlantSpec(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mean_mps": (1.0, 2.0)}, "WindSpec.mean_mps"),
        ({"mean_mps": (1.0, float("inf"), 0.0)}, "WindSpec.mean_mps"),
        ({"gust_std_mps": -0.6}, "WindSpec.gust_std_mps"),
        ({"gust_time_s": 0.0}, "WindSpec.gust_time_s"),
        ({"seed": 1.5}, "WindSpec.seed"),
        ({"seed": -1}, "WindSpec.seed"),
    ],
)
def test_wind_spec_names_the_bad_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        WindSpec(**kwargs)


def test_true_parameters_scale_mass_and_inertia_only():
    t = true_params(P, ISSUE)
    assert (t.m, t.Ix, t.Iy, t.Iz) == pytest.approx((1.1 * P.m, 1.1 * P.Ix, 1.1 * P.Iy, 1.1 * P.Iz))
    assert (t.k, t.d, t.l, t.Ir, t.g) == (P.k, P.d, P.l, P.Ir, P.g)


# -- the plant against closed forms -----------------------------------------------------------
def test_free_fall_with_zero_thrust():
    """u = 0: x'' = y'' = 0, z'' = -g, whatever the attitude (the rotors give nothing)."""
    x0 = _at((1.0, 2.0, 50.0), (1.0, -2.0, 3.0))
    x0[6:9] = (0.2, -0.1, 0.5)
    plant = Plant(dataclasses.replace(CALM, mass_error=0.3), x0)
    for _ in range(200):  # 2 s at 100 Hz
        plant.step(np.zeros(4))
    t = 2.0
    expect = x0[0:3] + t * x0[3:6] + 0.5 * t**2 * np.array([0.0, 0.0, -P.g])
    assert plant.x[0:3] == pytest.approx(expect, abs=EXACT)
    assert plant.x[3:6] == pytest.approx(x0[3:6] + t * np.array([0.0, 0.0, -P.g]), abs=EXACT)
    assert plant.x[6:] == pytest.approx(x0[6:], abs=EXACT)


def test_hover_holds_with_the_true_mass_thrust_and_not_the_planners():
    spec = dataclasses.replace(CALM, mass_error=0.1, drag_n_per_mps=0.1)
    x0 = _at((3.0, 4.0, 5.0))
    true_hover = np.array([1.1 * P.m * P.g, 0.0, 0.0, 0.0])
    plant = Plant(spec, x0)
    for _ in range(500):  # 5 s
        plant.step(true_hover)
    assert plant.x == pytest.approx(x0, abs=EXACT)
    planner_hover = np.array([P.m * P.g, 0.0, 0.0, 0.0])
    short = Plant(dataclasses.replace(spec, drag_n_per_mps=0.0), x0)
    for _ in range(100):  # 1 s: the planner's thrust is 1/1.1 of the weight
        short.step(planner_hover)
    sink = 0.5 * P.g * (1 - 1 / 1.1)  # z = z0 - a t^2 / 2, a = g (1 - 1/1.1)
    assert short.x[2] == pytest.approx(x0[2] - sink, abs=EXACT)


def test_constant_yaw_torque_spins_up_as_u4_over_the_true_iz():
    """Yaw torque only: rotors 1, 3 slow down and 2, 4 speed up alike, so Omega = 0 and
    psi'' = u4 / Iz exactly (the other rates stay 0: no coupling term is driven)."""
    u4 = 2e-3
    plant = Plant(dataclasses.replace(CALM, inertia_error=0.2), _at((0.0, 0.0, 10.0)))
    for _ in range(100):
        plant.step(np.array([P.m * P.g, 0.0, 0.0, u4]))
    iz = 1.2 * P.Iz
    assert plant.x[8] == pytest.approx(u4 / (2 * iz), abs=EXACT)  # psi(1 s) = u4 t^2 / (2 Iz)
    assert plant.x[11] == pytest.approx(u4 / iz, abs=EXACT)
    assert plant.x[6:8] == pytest.approx([0.0, 0.0], abs=EXACT)


def test_constant_roll_torque_spins_up_as_u2_over_ix_without_rotor_inertia():
    """Roll torque with Ir = 0 (the gyroscopic term Ir dphi Omega would drive pitch):
    phi(t) = u2 t^2 / (2 Ix)."""
    p0 = dataclasses.replace(P, name="no-rotor-inertia", Ir=0.0)
    consts = model_constants(p0)
    x = _at((0.0, 0.0, 10.0))
    u = np.array([P.m * P.g, 1e-3, 0.0, 0.0])
    for _ in range(50):  # 0.5 s
        x = rk4_step(x, u, 0.01, consts)
    assert x[6] == pytest.approx(1e-3 * 0.25 / (2 * P.Ix), abs=EXACT)
    assert x[9] == pytest.approx(1e-3 * 0.5 / P.Ix, abs=EXACT)


def test_rk4_is_fourth_order():
    """Every state moving, gyroscopic terms on: halving the step divides the error by 2^4;
    [14, 18] leaves room for the next term of the error expansion (measured: 15.98, 15.99)."""
    consts = model_constants(P)
    x0 = np.array([0.0, 0.0, 5.0, 1.0, 2.0, 0.5, 0.1, -0.05, 0.3, 0.2, -0.1, 0.05])
    u = np.array([1.1 * P.m * P.g, 1e-4, -2e-4, 1e-4])

    def flown(n: int) -> np.ndarray:
        x = x0.copy()
        for _ in range(n):
            x = rk4_step(x, u, 1.0 / n, consts)
        return x

    ref = flown(1600)
    errors = [np.max(np.abs(flown(n) - ref)) for n in (25, 50, 100)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(14.0 < r < 18.0 for r in ratios), (errors, ratios)


# -- the gap between the plan and the continuous dynamics --------------------------------------
def test_the_plans_controls_open_loop_leave_its_path(case1):
    """The forward-Euler plan at dt = 1 s and the continuous dynamics under the same controls
    (zero-order hold, no wind, no model error) part by metres: that is why a tracking
    controller is needed. Measured: 8.7 m at t = 6 s, 1.1 m at the goal."""
    states, controls = case1
    plant = Plant(CALM, states[0])
    knots = [plant.x.copy()]
    for u in controls:
        for _ in range(100):
            plant.step(u)
        knots.append(plant.x.copy())
    gap = np.linalg.norm(np.array(knots)[:, 0:3] - states[:, 0:3], axis=1)
    assert gap[0] == 0.0
    assert gap.max() > 5.0
    assert gap[-1] > 0.5


def test_calm_tracking_error_is_the_corner_rounding_at_every_rate(case1):
    """No wind, no model error: the error is the reference's rounding of the plan's corners
    (a closed form: `rounding_bound_m`) plus the controller's lag; it is the same at 50, 100 and
    200 Hz to 1 cm (what is left is the discretisation of the plan, not of the plant), and at
    most the rounding bound + 5 cm (the controller's share, measured: below the bound)."""
    states, controls = case1
    errors = {}
    for rate in (50.0, 100.0, 200.0):
        f = fly_plan(states, controls, 1.0, dataclasses.replace(CALM, rate_hz=rate))
        ref = build_reference(states, controls, 1.0, 0.0, f.times_s, P)
        assert f.max_tracking_error_m <= ref.rounding_bound_m + 0.05
        assert f.saturated_steps == 0
        errors[rate] = f.max_tracking_error_m
    assert max(errors.values()) - min(errors.values()) < 0.01, errors
    assert min(errors.values()) > 0.1  # the dt = 1 s plan's corners cost this much


@pytest.mark.parametrize("which", ["case1", "case2"])
def test_tracks_real_plans_within_the_tube_in_the_issues_wind(which, request):
    """Issue 16's wind and model error: the true position stays within the tube (the rounding
    bound + 0.1 m for the controller: gusts of 0.6 m/s through 0.1 N/(m/s) of drag and +10 % of
    mass the integral has to find; measured: max 0.235 m of bound 0.268 on Case 1, 0.117 of
    0.128 on Case 2), and ends at rest within issue 16's 0.3 m of the goal (measured <= 2 cm)."""
    states, controls = request.getfixturevalue(which)
    f = fly_plan(states, controls, 1.0, ISSUE)
    ref = build_reference(states, controls, 1.0, 0.0, f.times_s, P)
    assert f.max_tracking_error_m <= ref.rounding_bound_m + 0.1
    assert f.median_tracking_error_m <= 0.05  # measured 0.01-0.02: off the corners, on the path
    assert f.goal_error_m <= RIGID_GOAL_TOLERANCE_M and f.reached()
    assert f.saturation_fraction < 0.01
    times, samples = f.samples(10.0)
    assert np.diff(times) == pytest.approx(0.1) and samples.shape == (len(times), NX)


def test_the_plans_controls_as_zero_order_hold_reference_cost_more(case1):
    """reference="polygon" (the segments, the plan's controls held over each step): the
    corners cannot be flown, so the error is larger than with the rounded reference and the
    rotors saturate there."""
    states, controls = case1
    rounded = fly_plan(states, controls, 1.0, ISSUE)
    polygon = fly_plan(states, controls, 1.0, ISSUE, reference="polygon")
    assert polygon.max_tracking_error_m > 1.5 * rounded.max_tracking_error_m
    assert polygon.saturated_steps > rounded.saturated_steps


def test_a_constant_disturbance_is_rejected():
    """Hover plan; the plant 10 % heavier, in a steady 3 m/s wind with drag, from 0.2 m off:
    without integral action that would be an offset of (0.49 N + 0.3 N) / (m Kp) ~ 0.1 m; the
    integral takes it out (triple pole at 2.5 rad/s: below 1 mm after 8 s)."""
    hover = np.tile(_at((0.0, 0.0, 10.0)), (3, 1))
    controls = np.tile([P.m * P.g, 0.0, 0.0, 0.0], (2, 1))
    spec = dataclasses.replace(
        CALM, mass_error=0.1, drag_n_per_mps=0.1, wind=WindSpec(mean_mps=(3.0, 0.0, 0.0))
    )
    f = fly_plan(hover, controls, 1.0, spec, x0=_at((0.2, 0.0, 10.0)), settle_s=8.0)
    assert f.tracking_error_m[0] == pytest.approx(0.2)
    assert f.goal_error_m < 1e-3 and f.final_speed_mps < 1e-3


def test_a_seeded_flight_is_reproducible(case1):
    states, controls = case1
    a = fly_plan(states, controls, 1.0, ISSUE)
    b = fly_plan(states, controls, 1.0, ISSUE)
    c = fly_plan(states, controls, 1.0, dataclasses.replace(ISSUE, wind=WindSpec(seed=8)))
    assert np.array_equal(a.states, b.states) and np.array_equal(a.wind_mps, b.wind_mps)
    assert not np.array_equal(a.states, c.states)


def test_the_kinematic_plant_replays_the_plan(case1):
    states, controls = case1
    f = fly_plan(states, controls, 1.0, PlantSpec())
    assert np.array_equal(f.states, states) and f.max_tracking_error_m == 0.0
    assert f.times_s == pytest.approx(np.arange(11.0))


# -- wind -------------------------------------------------------------------------------------
def test_gauss_markov_wind_has_its_mean_std_and_correlation_time():
    """2000 s at 10 Hz (the discretisation is exact at any step), 1000 correlation times per
    axis. Sampling errors of an Ornstein-Uhlenbeck process over a duration D: the mean's std is
    sigma sqrt(2 T / D) = 0.027 m/s (allowed 0.09: 3.3 of them); the pooled variance's relative
    std ~ sqrt(2 T / (3 D)) = 2.6 % (std allowed 6 %, ~4.6 on the variance); the pooled
    autocorrelation at lag T has std ~ sqrt((1 + e^-2) T / (3 D)) ~ 0.019 (allowed 0.06)."""
    spec = WindSpec(mean_mps=(1.0, -0.5, 0.0), gust_std_mps=0.6, gust_time_s=2.0, seed=3)
    h, n = 0.1, 20_000
    w = Wind(spec).sample(n, h)
    assert np.abs(w.mean(axis=0) - spec.mean_mps) == pytest.approx(np.zeros(3), abs=0.09)
    g = w - w.mean(axis=0)
    assert g.std() == pytest.approx(0.6, rel=0.06)
    lag = int(round(spec.gust_time_s / h))
    rho = float(np.sum(g[:-lag] * g[lag:]) / np.sum(g * g))
    assert rho == pytest.approx(np.exp(-1.0), abs=0.06)


def test_no_gust_is_the_mean_wind():
    w = Wind(WindSpec(mean_mps=(1.0, 2.0, 3.0))).sample(10, 0.01)
    assert np.array_equal(w, np.tile([1.0, 2.0, 3.0], (10, 1)))


# -- rotor limits -----------------------------------------------------------------------------
def test_allocation_gives_feasible_rotor_speeds_and_keeps_feasible_commands():
    rng = np.random.default_rng(0)
    lo, hi = rotor_bounds(P, 2.0)
    for _ in range(200):
        u = np.array([rng.uniform(-5, 20), *rng.normal(0, 0.5, 3)])
        out, saturated = allocate(u, P, 2.0)
        a = rotor_speeds_squared(out, P)
        assert np.all(a >= lo * (1 - 1e-6)) and np.all(a <= hi * (1 + 1e-6)), (u, out)
        a_in = rotor_speeds_squared(u, P)
        assert saturated == (not (np.all(a_in >= lo) and np.all(a_in <= hi)))
        assert saturated or np.array_equal(out, u)
    hover = np.array([P.m * P.g, 1e-3, -1e-3, 1e-3])
    assert allocate(hover, P, 2.0) == (pytest.approx(hover), False)


def test_allocation_keeps_the_attitude_before_the_thrust():
    top = 2.0 * P.m * P.g
    u = np.array([top, 0.05, 0.0, 0.0])  # all the thrust there is, and a roll torque
    out, saturated = allocate(u, P, 2.0)
    assert saturated and out[1] == pytest.approx(0.05) and out[0] < top


def test_gains_keep_the_cascade_apart():
    with pytest.raises(ValueError, match="attitude_bandwidth_radps"):
        TrackingGains(position_bandwidth_radps=5.0, attitude_bandwidth_radps=10.0)
