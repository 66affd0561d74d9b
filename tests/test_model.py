"""Tests of the quadrotor model `dcuav.common.domain.model` (SPEC section 1-2).

Each numerical check is against something independent of the code under test: a closed form (hover,
free fall), finite differences, or the CasADi transcription of `dcuav.uav.reference`, which is
written separately from the SPEC equations. Each tolerance says why it is what it is.
"""

from __future__ import annotations

import dataclasses
import functools

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dcuav.common.domain.model import (
    NU,
    NX,
    PARAM_SETS,
    STATE_NAMES,
    InfeasibleCommand,
    Params,
    controls_from_rotor_speeds,
    discrete_derivatives,
    dynamics,
    euler_step,
    get_params,
    hover_jacobians,
    jacobians,
    rollout,
    rotor_speeds,
    rotor_speeds_squared,
)
from dcuav.uav.reference import dynamics_function, dynamics_sx

EPS = np.finfo(float).eps
PARAM_NAMES = sorted(PARAM_SETS)

# Scales of a random state: positions (m), velocities (m/s), angles (rad), rates (rad/s).
STATE_SCALE = np.array([50, 50, 50, 10, 10, 10, 1.0, 1.0, np.pi, 2, 2, 2])
unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
unit_arrays = functools.partial(hnp.arrays, float, elements=unit)
param_names = st.sampled_from(PARAM_NAMES)


def random_state(e: np.ndarray) -> np.ndarray:
    return STATE_SCALE * e


def feasible_control(p: Params, thrust_N: float, c: np.ndarray) -> np.ndarray:
    """A control the rotors can produce, from c in [-1, 1]^3.

    Each torque term under the rotor-speed roots (2 u2/(l k), 2 u3/(l k), u4/d) is kept below
    0.4 u1/k, so every w_i^2 >= 0.2 u1/(4 k) > 0 (SPEC section 1): feasible with margin, away
    from the square-root singularity at w_i = 0.
    """
    u1 = thrust_N
    return np.array([u1, 0.2 * p.l * u1 * c[0], 0.2 * p.l * u1 * c[1], 0.4 * p.d * u1 / p.k * c[2]])


points = st.tuples(
    param_names, unit_arrays(NX), st.floats(1.0, 10.0), unit_arrays(3), unit_arrays(NX)
)


def unpack(point):
    """(params, x, u, lam) from a hypothesis draw."""
    name, ex, thrust, cu, lam = point
    p = get_params(name)
    return p, random_state(ex), feasible_control(p, thrust, cu), lam


@functools.cache
def casadi_dynamics(name: str):
    return dynamics_function(name)


@functools.cache
def casadi_model(name: str):
    """f, df/dx, df/du and the Hessian blocks of lam . F (F the Euler step) by CasADi AD."""
    p = get_params(name)
    x, u, lam = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("lam", NX)
    dt = ca.SX.sym("dt")
    f = dynamics_sx(x, u, p)
    lagr = ca.dot(lam, x + dt * f)
    hxx, gx = ca.hessian(lagr, x)
    huu, gu = ca.hessian(lagr, u)
    hux = ca.jacobian(gu, x)
    return ca.Function(
        "model", [x, u, lam, dt], [f, ca.jacobian(f, x), ca.jacobian(f, u), hxx, hux, huu]
    )


# ---------------------------------------------------------------------------------------------
# Layout and parameters
def test_layout_is_twelve_states_and_four_controls():
    assert (NX, NU) == (12, 4)
    assert STATE_NAMES[:3] == ("x_m", "y_m", "z_m")
    assert len(set(STATE_NAMES)) == NX


@pytest.mark.parametrize("field", ["m", "g", "l", "Ix", "Iy", "Iz", "k", "d"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_params_reject_non_positive_or_non_finite(field, bad):
    values = get_params("paper").values() | {field: bad}
    with pytest.raises(ValueError, match=rf"parameter {field} must be finite and > 0"):
        Params("bad", **values)


@pytest.mark.parametrize("bad", [-1e-6, float("nan"), float("inf")])
def test_params_rotor_inertia_may_be_zero_but_not_negative(bad):
    values = get_params("paper").values()
    assert Params("no-gyro", **(values | {"Ir": 0.0})).Ir == 0.0
    with pytest.raises(ValueError, match=r"parameter Ir must be finite and >= 0"):
        Params("bad", **(values | {"Ir": bad}))


def test_params_frozen_and_named_sets():
    p = get_params("paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.m = 1.0  # type: ignore[misc]
    assert get_params(p) is p
    with pytest.raises(ValueError, match=r"unknown parameter set 'nope' \(known: paper, paper-si"):
        get_params("nope")
    # Table 1 with the inertia exponents restored (SPEC section 1).
    for name in PARAM_NAMES:
        q = get_params(name)
        assert (q.m, q.g, q.l, q.Ix, q.Iy, q.Iz, q.Ir) == (
            0.5,
            9.8,
            0.2,
            2e-3,
            2.9e-3,
            4.8e-3,
            2.02e-5,
        )


# ---------------------------------------------------------------------------------------------
# Closed forms
@pytest.mark.parametrize("name", PARAM_NAMES)
@given(pos=unit_arrays(3), yaw=unit, dt=st.floats(0.01, 2.0))
@settings(max_examples=25, deadline=None)
def test_hover_holds_the_state_exactly(name, pos, yaw, dt):
    p = get_params(name)
    # Exactness needs fl(fl(m g) / m) == g; it holds for the shipped sets (m = 0.5 is a power
    # of two). A set where it fails would see one-ulp drift of g, not a model error.
    assert p.hover_thrust_N / p.m == p.g
    x0 = np.zeros(NX)
    x0[:3] = 50 * pos
    x0[8] = np.pi * yaw  # any yaw: level attitude (phi = theta = 0) hovers
    u = np.tile([p.hover_thrust_N, 0.0, 0.0, 0.0], (500, 1))
    states = rollout(x0, u, dt, p)
    assert np.array_equal(states, np.broadcast_to(x0, states.shape))


@pytest.mark.parametrize("name", PARAM_NAMES)
@given(e=unit_arrays(NX), dt=st.floats(0.01, 1.0))
@settings(max_examples=25, deadline=None)
def test_free_fall_follows_the_discrete_closed_form(name, e, dt):
    """u = 0: the Euler recurrence has an exact closed form (position uses the old velocity)."""
    p = get_params(name)
    x0 = random_state(e)
    x0[9:11] = 0.0  # only a yaw rate: every gyroscopic and Euler cross term is then zero
    n = 200
    states = rollout(x0, np.zeros((n, NU)), dt, p)
    k = np.arange(n + 1)[:, None]
    expected = np.tile(x0, (n + 1, 1))
    expected[:, 0:3] = x0[0:3] + k * dt * x0[3:6]
    expected[:, 2] -= p.g * dt**2 * k[:, 0] * (k[:, 0] - 1) / 2
    expected[:, 5] -= p.g * dt * k[:, 0]
    expected[:, 8] = x0[8] + k[:, 0] * dt * x0[11]
    # The recurrence rounds once per step where the closed form rounds a few times overall:
    # the difference is bounded by ~n eps times the largest magnitude in the sum.
    scale = np.abs(x0).max() + n**2 * p.g * dt**2 + n * np.abs(x0).max() * dt
    np.testing.assert_allclose(states, expected, rtol=0, atol=4 * n * EPS * scale)
    assert states[-1, 5] < x0[5]  # it does fall (guards against a sign slip in both)


def test_euler_step_is_x_plus_dt_f():
    p = get_params("paper")
    rng = np.random.default_rng(0)
    x = random_state(rng.uniform(-1, 1, NX))
    u = feasible_control(p, 5.0, rng.uniform(-1, 1, 3))
    assert np.array_equal(euler_step(x, u, 0.3, p), x + 0.3 * dynamics(x, u, p))


def test_dynamics_is_vectorised_over_leading_axes():
    p = get_params("paper")
    rng = np.random.default_rng(1)
    xs = random_state(rng.uniform(-1, 1, (7, NX)))
    us = np.stack([feasible_control(p, 4.0, c) for c in rng.uniform(-1, 1, (7, 3))])
    batched = dynamics(xs, us, p)
    assert batched.shape == (7, NX)
    for i in range(7):
        np.testing.assert_array_equal(batched[i], dynamics(xs[i], us[i], p))


# ---------------------------------------------------------------------------------------------
# Against the independent CasADi transcription (dcuav.uav.reference.dynamics_sx)
@given(point=points)
@settings(max_examples=200, deadline=None)
def test_dynamics_matches_the_casadi_transcription(point):
    p, x, u, lam = unpack(point)
    f_ca = np.asarray(casadi_dynamics(p.name)(x, u)).ravel()
    # Two transcriptions of the same formulas differ only by rounding: a few ulps of the
    # largest term (|x_dot| here is at most ~1e3, so 1e-12 absolute is > 100 ulps of it).
    np.testing.assert_allclose(dynamics(x, u, p), f_ca, rtol=1e-12, atol=1e-12)


@given(point=points)
@settings(max_examples=200, deadline=None)
def test_jacobians_match_casadi_automatic_differentiation(point):
    p, x, u, lam = unpack(point)
    _, fx_ca, fu_ca, *_ = (np.asarray(v) for v in casadi_model(p.name)(x, u, lam, 1.0))
    fx, fu = jacobians(x, u, p)
    # AD is exact up to rounding, as is the analytic form: same reason as the value test.
    np.testing.assert_allclose(fx, fx_ca, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fu, fu_ca, rtol=1e-12, atol=1e-12)


@given(point=points, dt=st.floats(0.05, 2.0))
@settings(max_examples=200, deadline=None)
def test_discrete_second_derivatives_match_casadi(point, dt):
    p, x, u, lam = unpack(point)
    out = [np.asarray(v) for v in casadi_model(p.name)(x, u, lam, dt)]
    fx, fu, (hxx, hux, huu) = discrete_derivatives(x, u, lam, dt, p)
    np.testing.assert_allclose(fx, np.eye(NX) + dt * out[1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fu, dt * out[2], rtol=1e-12, atol=1e-12)
    # Same reason; Huu of "paper-si" carries 1/w^3 factors of size ~1e10 times Ir ~ 2e-5, so
    # the tolerance is relative there.
    np.testing.assert_allclose(hxx, out[3], rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(hux, out[4], rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(huu, out[5], rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("name", PARAM_NAMES)
def test_hover_jacobians_are_the_jacobians_at_hover(name):
    p = get_params(name)
    x, u = np.zeros(NX), np.array([p.m * p.g, 0.0, 0.0, 0.0])
    _, fx_ca, fu_ca, *_ = (np.asarray(v) for v in casadi_model(p.name)(x, u, np.zeros(NX), 1.0))
    hx, hu = hover_jacobians(p)
    fx, fu = jacobians(x, u, p)
    # Closed form vs AD vs the compiled form at the same point: rounding only (see above);
    # the gyroscopic entries are zero in the closed form and Ir * (sum of equal rotor speeds
    # with signs) ~ 1e-16 in the others.
    for ref_x, ref_u in ((fx_ca, fu_ca), (fx, fu)):
        np.testing.assert_allclose(hx, ref_x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(hu, ref_u, rtol=1e-12, atol=1e-12)


def test_gyroscopic_term_is_present_and_signed_as_spec():
    """Omega = w2 + w3 - w1 - w4 with signed speeds: check one case by hand."""
    p = get_params("paper")
    u = feasible_control(p, 5.0, np.array([0.3, -0.5, 0.7]))
    w = rotor_speeds(u, p)
    omega = w[1] + w[2] - w[0] - w[3]
    x = np.zeros(NX)
    x[9], x[10] = 0.7, -1.3  # dphi, dtheta
    f = dynamics(x, u, p)
    np.testing.assert_allclose(f[9], (-p.Ir * x[10] * omega + u[1]) / p.Ix, rtol=1e-14)
    np.testing.assert_allclose(f[10], (p.Ir * x[9] * omega + u[2]) / p.Iy, rtol=1e-14)
    assert abs(p.Ir * x[10] * omega / p.Ix) > 1e-6  # the term is not negligible at this point


# ---------------------------------------------------------------------------------------------
# Finite differences
def central_difference(fn, z: np.ndarray, h: float) -> np.ndarray:
    """d fn / d z (m, n) by central differences with absolute step h."""
    cols = []
    for j in range(z.size):
        dz = np.zeros_like(z)
        dz[j] = h
        cols.append((fn(z + dz) - fn(z - dz)) / (2 * h))
    return np.stack(cols, axis=-1)


# Central differences with h = 1e-6: truncation ~ h^2 |f'''| / 6 (|f'''| <= ~1e2 here, so
# ~1e-11) plus round-off ~ eps |f| / h (|f| <= ~1e3, so ~2e-7). 1e-6 absolute plus 1e-6
# relative covers both with margin, and is far below the smallest entry a slip would change
# (the gyroscopic entries are ~1e-3 and up).
FD_H = 1e-6
FD_TOL = {"rtol": 1e-6, "atol": 1e-6}


@given(point=points)
@settings(max_examples=50, deadline=None)
def test_jacobians_match_finite_differences(point):
    p, x, u, _ = unpack(point)
    fx, fu = jacobians(x, u, p)
    np.testing.assert_allclose(
        fx, central_difference(lambda z: dynamics(z, u, p), x, FD_H), **FD_TOL
    )
    # In u the third derivative is larger ("paper-si": d^3 sqrt(w^2)/du^3 ~ a^-5/2 G^3 times
    # Ir/Ix ~ 1e6 at the smallest w^2 drawn), still ~1e-7 of truncation with this h.
    fd_u = central_difference(lambda v: dynamics(x, v, p), u, FD_H)
    np.testing.assert_allclose(fu, fd_u, **FD_TOL)


@given(point=points, dt=st.floats(0.05, 2.0))
@settings(max_examples=50, deadline=None)
def test_second_derivative_blocks_match_differences_of_first_derivatives(point, dt):
    """Hxx, Hux, Huu of lam . F against central differences of the analytic gradients."""
    p, x, u, lam = unpack(point)
    _, _, (hxx, hux, huu) = discrete_derivatives(x, u, lam, dt, p)

    def grad_x(xx, uu):  # d (lam . F) / dx = Fx^T lam
        return lam @ discrete_derivatives(xx, uu, None, dt, p, order=1)[0]

    def grad_u(xx, uu):
        return lam @ discrete_derivatives(xx, uu, None, dt, p, order=1)[1]

    def along_u(g):
        return central_difference(lambda v: g(x, v), u, FD_H)

    # The gradients are first derivatives, so the same truncation/round-off budget applies,
    # scaled by |lam| <= 1 and dt <= 2 (both keep the error within FD_TOL).
    np.testing.assert_allclose(hxx, central_difference(lambda z: grad_x(z, u), x, FD_H), **FD_TOL)
    np.testing.assert_allclose(hux, central_difference(lambda z: grad_u(z, u), x, FD_H), **FD_TOL)
    np.testing.assert_allclose(hux.T, along_u(grad_x), **FD_TOL)
    # Huu: d^2 Omega / du^2 ~ G^2 / w^3 is large for "paper-si" (|G| ~ 1e5): relative check.
    np.testing.assert_allclose(huu, along_u(grad_u), rtol=1e-5, atol=1e-6 * (1 + np.abs(huu).max()))


def test_first_order_request_returns_no_hessian():
    p = get_params("paper")
    x = np.zeros(NX)
    u = np.array([p.hover_thrust_N, 0, 0, 0])
    assert discrete_derivatives(x, u, None, 1.0, p, order=1)[2] is None
    with pytest.raises(ValueError, match="multipliers lam"):  # not NaN Hessians
        discrete_derivatives(x, u, None, 1.0, p, order=2)


# ---------------------------------------------------------------------------------------------
# Rotor speeds
@given(name=param_names, thrust=st.floats(0.1, 20.0), c=unit_arrays(3))
@settings(max_examples=200, deadline=None)
def test_rotor_speed_round_trip(name, thrust, c):
    p = get_params(name)
    u = feasible_control(p, thrust, c)
    w = rotor_speeds(u, p)
    assert np.all(w[[0, 2]] > 0) and np.all(w[[1, 3]] < 0)  # 1, 3 counter-clockwise
    # u -> w^2 -> u is two 4x4 linear maps around a sqrt and its square: each entry picks up
    # a few ulps of the largest term, which is u1 (the torques are differences of k w^2).
    np.testing.assert_allclose(controls_from_rotor_speeds(w, p), u, rtol=0, atol=16 * EPS * thrust)


@given(name=param_names, mags=hnp.arrays(float, 4, elements=st.floats(0.1, 1.0)))
@settings(max_examples=200, deadline=None)
def test_rotor_speeds_invert_the_forward_map(name, mags):
    p = get_params(name)
    nominal = np.sqrt(p.hover_thrust_N / (4 * p.k))
    w = np.array([1.0, -1.0, 1.0, -1.0]) * mags * nominal
    # The inverse map subtracts squared speeds of similar size before the root: relative
    # error ~ eps * max(w^2) / w_i^2 <= eps * 100 here, then halved by the root.
    np.testing.assert_allclose(rotor_speeds(controls_from_rotor_speeds(w, p), p), w, rtol=1e-13)


def _infeasible_for(rotor: int, p: Params) -> np.ndarray:
    """A control with only w_rotor^2 < 0: a large torque of the sign that starves that rotor."""
    u = np.array([p.hover_thrust_N, 0.0, 0.0, 0.0])
    big = p.l * p.hover_thrust_N  # 2 u/(l k) = 2 u1/k > u1/k: that rotor's square goes negative
    if rotor == 1:
        u[2] = big  # w1^2 = (u1/k - 2 u3/(l k) - u4/d)/4
    elif rotor == 2:
        u[1] = big  # w2^2 = (u1/k - 2 u2/(l k) + u4/d)/4
    elif rotor == 3:
        u[2] = -big
    else:
        u[1] = -big
    return u


@pytest.mark.parametrize("name", PARAM_NAMES)
@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_infeasible_command_names_the_rotor_and_is_never_clipped(name, rotor):
    p = get_params(name)
    u = _infeasible_for(rotor, p)
    a = rotor_speeds_squared(u, p)
    assert a[rotor - 1] < 0 and np.all(np.delete(a, rotor - 1) > 0)
    with pytest.raises(InfeasibleCommand, match=rf"needs w{rotor}\^2 = -[0-9.e+-]+ < 0"):
        rotor_speeds(u, p)
    w = rotor_speeds(u, p, strict=False)
    assert np.isnan(w[rotor - 1])
    np.testing.assert_allclose(np.abs(np.delete(w, rotor - 1)), np.sqrt(np.delete(a, rotor - 1)))
    # The dynamics do not invent a gyroscopic term for it either: NaN, not a clipped value.
    assert np.all(np.isnan(dynamics(np.zeros(NX), u, p)[9:11]))
    assert issubclass(InfeasibleCommand, ValueError)


def test_infeasible_command_in_a_batch_names_the_step():
    p = get_params("paper")
    u = np.tile([p.hover_thrust_N, 0.0, 0.0, 0.0], (5, 1))
    u[3] = _infeasible_for(4, p)
    with pytest.raises(InfeasibleCommand, match=r"at index \(3,\) needs w4\^2"):
        rotor_speeds(u, p)
    w = rotor_speeds(u, p, strict=False)
    assert np.isnan(w).sum() == 1 and np.isnan(w[3, 3])


def test_negative_thrust_is_infeasible():
    p = get_params("paper")
    with pytest.raises(InfeasibleCommand, match=r"w1\^2"):
        rotor_speeds(np.array([-1.0, 0, 0, 0]), p)
    assert np.all(np.isnan(rotor_speeds(np.array([-1.0, 0, 0, 0]), p, strict=False)))
