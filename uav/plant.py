"""A real plant for a plan (issue 16): continuous rigid-body flight, wind, model error, and the
controller that tracks the plan.

Pure (no I/O, no clock; randomness only from the seed of `WindSpec`), like `dcuav.uav.agent`:
a UAV process can hold a `Plant` and a `TrackingController` and step them; `fly_plan` flies one
plan with both and measures the gap between the plan and the flight.

The plant. The paper's 12-state model (SPEC section 1), the very equations the planner uses (the
compiled `dcuav.common.domain.model_kernel`, through `model_constants` of the *true* parameters:
`true_params`, mass and Ix, Iy, Iz scaled by 1 + error), integrated in continuous time by the
classical Runge-Kutta scheme (RK4) at `PlantSpec.rate_hz`, every command held over its step
(zero-order hold). Added to the velocity rows: linear drag on the air-relative velocity,
``-drag_n_per_mps (v - w) / m_true``, with the wind w held over each step as well (so RK4 keeps its
fourth order in the step).

The wind. ``w(t) = mean_mps + g(t)``, each component of the gust g an independent first-order
Gauss-Markov process (Ornstein-Uhlenbeck; not a Dryden model): ``dg = -g / T dt + sigma sqrt(2 / T)
dW``, T = `gust_time_s` (its correlation time: E[g(t) g(t + s)] = sigma^2 exp(-|s| / T)), sigma =
`gust_std_mps` (its stationary standard deviation). Sampled exactly at the plant's steps,
``g_{n+1} = e^{-h/T} g_n + sigma sqrt(1 - e^{-2h/T}) xi_n``, started from the stationary law, so
its statistics do not depend on the rate.

The reference. The GCU checks the plan as straight segments between its knots (`dcuav.gcu.world`:
forward Euler, p_{k+1} = p_k + dt v_k); no vehicle can fly those corners (the velocity jumps by
dt a_{k-1} at knot k, up to ~3 m/s at Case 1's last knot, where the plan stops in no time).
The controller tracks the same segments with every corner rounded over +-`smoothing_s` (0.5 s)
by a symmetric triangle kernel (`build_reference`): on the segments exactly outside the
roundings, at most |jump| x smoothing_s / 6 from them inside (`Reference.rounding_bound_m`, a
closed form: the floor of the tracking error that dt = 1 s forward-Euler plans impose on any
vehicle with finite acceleration). The feed-forward is the plan's controls, re-timed: the
velocity change dt a_{k-1} that the plan's u_{k-1} makes at its attitude x_{k-1} is applied as a
pulse of acceleration centred on knot k instead of over the step before it. ``reference=
"polygon"`` tracks the segments themselves with u_k's acceleration held over step k (literally
the plan's controls, zero-order hold); `dcuav bench tracking --reference polygon` shows what
that costs (the corners saturate the rotors and the error doubles). A C^2 cubic spline through
the knots was tried as well: it must pass every knot on time, so at Case 1's last segment it
overshoots (0.65 m from the segments without wind, against 0.25 m rounded). The tracking error
is always measured against what the GCU approved: the distance from the true position to the
segments' point at the same time.

The controller, and why this one. A cascade in the style of geometric controllers (Lee, Leok,
McClamroch 2010; Mellinger and Kumar 2011), on this model's Euler angles:

* position: ``a_cmd = a_ref + Kp e_p + Kd e_v + Ki int e_p`` (e = reference - true), the three
  gains placing a triple pole at -`position_bandwidth_radps` (Kp = 3 w^2, Kd = 3 w, Ki = w^3);
  the integral takes out what the controller cannot know: the true mass (+10 % is 0.49 N of
  missing thrust at hover), the mean wind's drag, the planner's neglect of drag;
* thrust and attitude by inverting the model exactly: the thrust vector ``F = m (a_cmd + g e3)``
  (tilt limited to `max_tilt_rad`) gives u1 = F . t(current attitude) and the desired phi, theta
  for the reference yaw (the model's thrust direction t(phi, theta, psi) solved in closed form);
* attitude: ``alpha = Ka (angles_d - angles) + Kr (rates_ref - rates)`` with a double pole at
  -`attitude_bandwidth_radps` (critically damped), torques ``I alpha`` minus the model's inertia
  coupling; rates_ref is the derivative of the reference attitude (from the reference alone, so
  no gust is differentiated).

Why not time-varying LQR on the plan's linearisation: the plan's knots (forward Euler, dt = 1 s)
are not a trajectory of the continuous dynamics, so the linearisation along them is about a path
the vehicle cannot follow; the cascade inverts the nonlinear thrust direction exactly at any
tilt, needs no Riccati sweep per plan (its cost per step is a few scalar operations: the plant
runs ~50 x faster than real time), and its gains are two bandwidths, set apart (attitude 6 x
position by default, at least 4 x enforced) so that the time-scale separation the cascade
assumes holds; with the model's Euler rates equal to body rates, the attitude loop is three
double integrators, where LQR and pole placement coincide up to the choice of weights. Stable
down to the lowest allowed rate (50 Hz: attitude bandwidth x step = 0.3 rad, inside the ZOH
margin); the tests fly at 50 and 200 Hz.

Rotor limits. The command is allocated to rotor speeds with the planner's k, l, d (the true
vehicle has the same rotors); feasible means 0 <= w_i^2 (SPEC section 1) and, beyond the issue's
table, w_i^2 at most the square that gives `max_thrust_to_weight` x the planner's weight over
four rotors (a real rotor has a top speed; inf removes the bound). An infeasible command is never
sent (`allocate`): attitude first, the thrust clipped to what the rotors give beside the torques,
then the yaw torque scaled down, then roll and pitch. Every step where that changed the command
counts as saturated (`Flight.saturated_steps`); the integrator is frozen on those steps
(anti-windup). (Thrust first, as tried at first, loses the attitude when the thrust is at its top
and a flight then diverges: 200 m off with corners rounded over 0.25 s.)
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from dcuav.common.domain.model import (
    ANG,
    NU,
    NX,
    POS,
    PSI,
    VEL,
    Params,
    get_params,
    model_constants,
)
from dcuav.common.domain.plant_spec import (  # noqa: F401  (re-exported: the plant's settings)
    MIN_RATE_HZ,
    PLANT_MODELS,
    RIGID_GOAL_TOLERANCE_M,
    RIGID_REST_SPEED_MPS,
    SMOOTHING_S,
    PlantSpec,
    WindSpec,
    _finite,
    rounding_bound_m,
)

REFERENCES = ("smoothed", "polygon")
_E3 = np.array([0.0, 0.0, 1.0])


def true_params(p: Params, spec: PlantSpec) -> Params:
    """The vehicle as it is: mass and Ix, Iy, Iz (1 + error) x the planner's `p`; the rotors
    (k, d, l, Ir) and g as planned."""
    mi, ii = 1.0 + spec.mass_error, 1.0 + spec.inertia_error
    return dataclasses.replace(
        p, name=f"{p.name}-true", m=p.m * mi, Ix=p.Ix * ii, Iy=p.Iy * ii, Iz=p.Iz * ii
    )


class Wind:
    """The wind of a `WindSpec` at successive steps of h (s): `step(h)` is w (3,) m/s over the
    next step (held constant over it). Seeded: the same spec gives the same sequence."""

    def __init__(self, spec: WindSpec):
        self.spec = spec
        self._rng = np.random.default_rng(spec.seed)
        self._mean = np.asarray(spec.mean_mps, dtype=float)
        self.gust = spec.gust_std_mps * self._rng.standard_normal(3)  # stationary start

    @property
    def now_mps(self) -> np.ndarray:
        """w (3,) m/s now: the Gauss-Markov process at this instant, the wind the next `step`
        holds over its step."""
        return self._mean + self.gust

    def step(self, h: float) -> np.ndarray:
        """The wind over the next step, then the gust moves on by h (exact discretisation)."""
        w = self._mean + self.gust
        a = np.exp(-h / self.spec.gust_time_s)
        self.gust = a * self.gust + self.spec.gust_std_mps * np.sqrt(
            1.0 - a * a
        ) * self._rng.standard_normal(3)
        return w

    def sample(self, n: int, h: float) -> np.ndarray:
        """(n, 3) winds of the next n steps."""
        return np.array([self.step(h) for _ in range(int(n))]).reshape(-1, 3)


class Plant:
    """The true vehicle: state x (12,), time t_s; `step(u)` flies one RK4 step of 1 / rate_hz
    with u (4,) held and the wind of that step. `u` must be feasible (see `allocate`)."""

    def __init__(
        self, spec: PlantSpec, x0, *, params: str | Params = "paper", t0_s: float = 0.0
    ) -> None:
        self.spec = spec
        self.planner_params = get_params(params)
        self.params = true_params(self.planner_params, spec)
        self._consts = model_constants(self.params)
        self.x = np.array(x0, dtype=float).reshape(NX)
        self.t_s = float(t0_s)
        self.h = spec.step_s
        self.wind = Wind(spec.wind)
        self.last_wind_mps = np.asarray(spec.wind.mean_mps, dtype=float)
        self._drag = spec.drag_n_per_mps / self.params.m

    def step(self, u: np.ndarray) -> np.ndarray:
        w = self.wind.step(self.h)
        self.last_wind_mps = w
        self.x = rk4_step(self.x, np.asarray(u, dtype=float), self.h, self._consts, self._drag, w)
        self.t_s += self.h
        return self.x


def _f(x, u, consts, drag_per_kg, wind_mps) -> np.ndarray:
    from dcuav.common.domain.model_kernel import batch_terms  # numba: loaded on first use only

    xd = batch_terms(x[None], u[None], x[None], 1.0, False, 0, consts)[0][0]
    if drag_per_kg:
        xd[VEL] -= drag_per_kg * (x[VEL] - wind_mps)
    return xd


def rk4_step(x, u, h: float, consts, drag_per_kg: float = 0.0, wind_mps=None) -> np.ndarray:
    """One classical Runge-Kutta step of h for x_dot = f(x, u) - drag, u and wind held.

    consts: `model_constants` of the parameters to integrate with; drag_per_kg: drag / mass."""
    w = np.zeros(3) if wind_mps is None else wind_mps
    x = np.ascontiguousarray(x, dtype=float)
    u = np.ascontiguousarray(u, dtype=float)
    k1 = _f(x, u, consts, drag_per_kg, w)
    k2 = _f(x + 0.5 * h * k1, u, consts, drag_per_kg, w)
    k3 = _f(x + 0.5 * h * k2, u, consts, drag_per_kg, w)
    k4 = _f(x + h * k3, u, consts, drag_per_kg, w)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ---------------------------------------------------------------------------------------------
# Rotor limits
def rotor_bounds(p: Params, max_thrust_to_weight: float) -> tuple[float, float]:
    """(lowest, highest) squared rotor speed the allocation aims within: a hair above 0 (so that
    rounding never puts a root of a negative number into the model's Omega) and the square giving
    max_thrust_to_weight x the planner's weight over four rotors (u1 = k sum w_i^2)."""
    hover = p.m * p.g / (4.0 * p.k)
    return 1e-9 * hover, max_thrust_to_weight * hover


def allocate(u, p: Params, max_thrust_to_weight: float) -> tuple[np.ndarray, bool]:
    """The nearest command the rotors can give, attitude first, and whether it had to change.

    w_i^2 = u1 / (4 k) + d_i(torques) (`dcuav.common.domain.model`'s rotor matrix). If the
    spread of d fits within `rotor_bounds`, only the thrust changes (clipped into the interval
    that keeps every rotor within bounds: losing some thrust for a moment costs less than losing
    the attitude, which the thrust direction depends on); otherwise the yaw torque is scaled
    down (bisection on its factor) until the spread fits, and if yaw 0 is not enough, roll and
    pitch torques are scaled alike. Always feasible: with zero torques the spread is 0.
    """
    from dcuav.common.domain.model import _rotor_matrix

    u = np.array(u, dtype=float)
    G = _rotor_matrix(p)
    lo, hi = rotor_bounds(p, max_thrust_to_weight)
    a = G @ u
    if np.all(a >= lo) and np.all(a <= hi):
        return u, False

    def spread(torques) -> float:
        d = G[:, 1:] @ torques
        return float(np.max(d) - np.min(d))

    room = (hi - lo) * (1.0 - 1e-9)
    tau = u[1:].copy()
    if spread(tau) > room:
        for scaled in ((2,), (0, 1)):  # yaw first, then roll and pitch
            if scaled == (0, 1):
                tau[2] = 0.0
            full = tau.copy()
            zero = tau.copy()
            zero[list(scaled)] = 0.0
            if spread(zero) > room:
                continue
            s_lo, s_hi = 0.0, 1.0
            for _ in range(40):  # bisection: the factor to 1e-12 of the torque
                mid = 0.5 * (s_lo + s_hi)
                trial = zero.copy()
                trial[list(scaled)] = mid * full[list(scaled)]
                s_lo, s_hi = (mid, s_hi) if spread(trial) <= room else (s_lo, mid)
            tau = zero.copy()
            tau[list(scaled)] = s_lo * full[list(scaled)]
            break
    d = G[:, 1:] @ tau
    c = min(max(u[0] * G[0, 0], lo - float(np.min(d))), hi - float(np.max(d)))
    return np.concatenate([[c / G[0, 0]], tau]), True


# ---------------------------------------------------------------------------------------------
# Reference
@dataclass(frozen=True)
class Reference:
    """The reference at the plant's steps: times_s (n,); the position, velocity and acceleration
    (n, 3) the controller tracks; the yaw psi_rad (n,); the rates of the feed-forward thrust's
    attitude rates_radps (n, 3); polygon_m (n, 3), the plan's point on
    its straight segments at the same time (what the GCU approved: tracking errors are measured
    against it); and rounding_bound_m, the largest distance between the tracked reference and
    the segments (a closed form, see `build_reference`)."""

    times_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    acc_mps2: np.ndarray
    psi_rad: np.ndarray
    rates_radps: np.ndarray
    polygon_m: np.ndarray
    rounding_bound_m: float


def polygon_points(states: np.ndarray, dt: float, t0_s: float, times_s: np.ndarray):
    """The plan's positions at `times_s` on its straight segments (its last one held after its
    end), the segment index k and the fraction of it at each time."""
    n = len(states) - 1
    s = np.clip((np.asarray(times_s, dtype=float) - t0_s) / dt, 0.0, n)
    k = np.minimum(np.floor(s + 1e-9).astype(int), n - 1)
    frac = s - k
    return states[k, POS] + frac[:, None] * (states[k + 1, POS] - states[k, POS]), k, frac


def _ramp(s: np.ndarray, tau: float) -> tuple[np.ndarray, ...]:
    """The triangle kernel K (half-width tau, area 1) at s, its integral, its double integral
    (both from -inf) and its slope: (K, int K, int int K, K')."""
    s = np.asarray(s, dtype=float)
    left, right = (s > -tau) & (s <= 0), (s > 0) & (s < tau)
    k = np.where(left | right, (tau - np.abs(s)) / tau**2, 0.0)
    k1 = np.where(s >= tau, 1.0, 0.0)
    k1 = np.where(left, (s + tau) ** 2 / (2 * tau**2), k1)
    k1 = np.where(right, 1.0 - (tau - s) ** 2 / (2 * tau**2), k1)
    k2 = np.where(s >= tau, s, 0.0)
    k2 = np.where(left, (s + tau) ** 3 / (6 * tau**2), k2)
    k2 = np.where(right, s + (tau - s) ** 3 / (6 * tau**2), k2)
    dk = np.where(left, 1.0 / tau**2, np.where(right, -1.0 / tau**2, 0.0))
    return k, k1, k2, dk


def build_reference(
    states, controls, dt: float, t0_s: float, times_s, p: Params, *,
    kind: str = "smoothed", smoothing_s: float = 0.5,
) -> Reference:  # fmt: skip
    """The reference of a plan (states (N+1, 12), controls (N, 4), step dt from t0_s) at
    `times_s` (n,); after the plan's end, its last position at rest.

    "smoothed": the plan's segments with every corner rounded. The velocity of the segments
    jumps by D_k = c_k - c_{k-1} at knot k (c_k = (p_{k+1} - p_k) / dt = v_k, the plan's velocity
    change dt a_{k-1} from its control u_{k-1}; at the end, to rest); each jump is spread by a
    triangle kernel of half-width tau = smoothing_s centred on the knot: acceleration
    ``sum_k D_k K(t - t_k)``. The kernel is symmetric, so outside [t_k - tau, t_k + tau] the
    reference is exactly on the segments (no lag), and inside it is at most |D_k| tau / 6 from
    them (the double integral of K at 0): `Reference.rounding_bound_m`. Its peak acceleration is
    |D_k| / tau. "polygon": the segments themselves, the velocity c_k, the acceleration the plan's
    u_k gives at its own attitude x_k held over step k (rounding bound 0; the vehicle cannot
    turn the corners, see `dcuav bench tracking --reference polygon`).
    """
    if kind not in REFERENCES:
        raise ValueError(f"reference must be one of {REFERENCES}, got {kind!r}")
    X = np.asarray(states, dtype=float)
    U = np.asarray(controls, dtype=float)
    t = np.asarray(times_s, dtype=float)
    n = len(X) - 1
    poly, k, frac = polygon_points(X, dt, t0_s, t)
    chords = np.diff(X[:, POS], axis=0) / dt
    after = (t - t0_s) > n * dt
    if kind == "smoothed":
        tau = float(smoothing_s)
        if not (np.isfinite(tau) and 0 < tau <= dt / 2):
            raise ValueError(f"smoothing_s must be in (0, dt / 2 = {dt / 2:g}], got {tau!r}")
        v_pre = X[0, VEL]
        jumps = np.diff(np.vstack([v_pre, chords, np.zeros(3)]), axis=0)  # (N + 1, 3), at t_k
        s = t[:, None] - (t0_s + dt * np.arange(n + 1))[None, :]  # (n_t, N + 1)
        K, K1, K2, dK = _ramp(s, tau)
        pos = X[0, POS] + np.outer(t - t0_s, v_pre) + K2 @ jumps
        vel = v_pre + K1 @ jumps
        acc = K @ jumps
        jerk = dK @ jumps
        bound = rounding_bound_m(X, dt, tau)
    else:
        pos, vel = poly, chords[k]
        acc = U[k, :1] / p.m * thrust_direction(X[k, ANG]) - p.g * _E3
        vel[after], acc[after] = 0.0, 0.0
        jerk = np.zeros_like(acc)
        bound = 0.0
    psi = X[k, PSI] + frac * (X[k + 1, PSI] - X[k, PSI])
    rates = _attitude_rates(acc, jerk, psi, t, p.g)
    if kind == "polygon":
        rates[:, 2] = X[k, 11]  # the plan's yaw rate; roll and pitch jump at the knots
    return Reference(t, pos, vel, acc, psi, rates, poly, bound)


def _attitude_rates(acc, jerk, psi, times_s, g: float) -> np.ndarray:
    """d/dt of `thrust_attitude` along the reference: roll and pitch by the chain rule, as a
    central difference of the acceleration along the jerk (error O(eps^2)), yaw from psi(t)."""
    eps = 1e-4
    up = thrust_attitude(acc + eps * jerk, psi, g)
    down = thrust_attitude(acc - eps * jerk, psi, g)
    rates = (up - down) / (2 * eps)
    rates[:, 2] = np.gradient(psi, times_s) if len(psi) > 1 else 0.0
    return rates


def thrust_direction(angles: np.ndarray) -> np.ndarray:
    """The model's thrust direction t = R(phi, theta, psi) e3 (..., 3) at angles (..., 3)."""
    ang = np.asarray(angles, dtype=float)
    sph, cph = np.sin(ang[..., 0]), np.cos(ang[..., 0])
    sth, cth = np.sin(ang[..., 1]), np.cos(ang[..., 1])
    sps, cps = np.sin(ang[..., 2]), np.cos(ang[..., 2])
    return np.stack([sth * cph * cps + sph * sps, sth * cph * sps - sph * cps, cth * cph], -1)


def thrust_attitude(acc: np.ndarray, psi: np.ndarray, g: float) -> np.ndarray:
    """(phi, theta, psi) (..., 3) whose thrust direction (`thrust_direction`) points along
    acc + g e3, for the given yaw: Rz(-psi) t = (s_th c_ph, -s_ph, c_th c_ph), solved."""
    F = np.asarray(acc, dtype=float) + g * _E3
    nrm = np.linalg.norm(F, axis=-1, keepdims=True)
    nvec = F / np.where(nrm > 0, nrm, 1.0)
    c, s = np.cos(psi), np.sin(psi)
    nx = c * nvec[..., 0] + s * nvec[..., 1]
    ny = -s * nvec[..., 0] + c * nvec[..., 1]
    phi = -np.arcsin(np.clip(ny, -1.0, 1.0))
    theta = np.arctan2(nx, nvec[..., 2])
    return np.stack([phi, theta, np.broadcast_to(psi, phi.shape)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Controller
@dataclass(frozen=True)
class TrackingGains:
    """position_bandwidth_radps: the triple pole of the position loop (with integral);
    attitude_bandwidth_radps: the double pole of the attitude loop; max_tilt_rad: the commanded
    thrust vector's largest angle from vertical; integral_limit_m_s: bound on each component of
    the position error's integral (anti-windup, besides freezing it while saturated);
    smoothing_s: the half-width of the corner rounding of the reference (`build_reference`)."""

    position_bandwidth_radps: float = 2.5
    attitude_bandwidth_radps: float = 15.0
    max_tilt_rad: float = 0.6
    integral_limit_m_s: float = 2.0
    smoothing_s: float = SMOOTHING_S

    def __post_init__(self) -> None:
        for name in (f.name for f in dataclasses.fields(self)):
            _finite(self, name, getattr(self, name), 0.0, strict=True)
        if self.max_tilt_rad >= np.pi / 2:
            raise ValueError(f"TrackingGains.max_tilt_rad must be < pi/2, got {self.max_tilt_rad}")
        if self.attitude_bandwidth_radps < 4 * self.position_bandwidth_radps:
            raise ValueError(
                "TrackingGains.attitude_bandwidth_radps must be >= 4 x the position bandwidth "
                f"(the cascade's time-scale separation), got {self.attitude_bandwidth_radps}"
            )


class TrackingController:
    """Tracks a `Reference` with the cascade of the module docstring, believing the planner's
    parameters `p`. `command(i, x, h)`: the command (4,) for the reference's sample i from the
    true state x (12,), h the step (s); feasible (`allocate`), and whether it saturated."""

    def __init__(
        self, p: Params, gains: TrackingGains | None = None, *, max_thrust_to_weight: float = 2.0
    ):
        self.p = p
        self.gains = gains or TrackingGains()
        self.max_thrust_to_weight = float(max_thrust_to_weight)
        w = self.gains.position_bandwidth_radps
        self.kp, self.kd, self.ki = 3.0 * w * w, 3.0 * w, w**3
        wa = self.gains.attitude_bandwidth_radps
        self.ka, self.kr = wa * wa, 2.0 * wa
        self.integral = [0.0, 0.0, 0.0]
        self._rows: list | None = None
        self._saturated = False
        lo, hi = rotor_bounds(p, self.max_thrust_to_weight)
        from dcuav.common.domain.model import _rotor_matrix

        self._G = _rotor_matrix(p).tolist()
        self._lo, self._hi = lo, hi

    def follow(self, reference: Reference) -> None:
        """Track a new reference (the integral is kept: it holds what the model gets wrong)."""
        r = reference
        self._rows = np.hstack(
            [r.pos_m, r.vel_mps, r.acc_mps2, r.psi_rad[:, None], r.rates_radps]
        ).tolist()

    def command(self, i: int, x: np.ndarray, h: float) -> tuple[np.ndarray, bool]:
        # Scalar arithmetic on Python floats: at one call per plant step, small numpy arrays
        # would cost ~10 x more than the plant's own RK4 step.
        p, g = self.p, self.gains
        row = self._rows[i]
        xs = x.tolist()
        lim = g.integral_limit_m_s
        a_cmd = [0.0, 0.0, 0.0]
        for j in range(3):
            e_p = row[j] - xs[j]
            if not self._saturated:
                self.integral[j] = min(max(self.integral[j] + h * e_p, -lim), lim)
            e_v = row[3 + j] - xs[3 + j]
            a_cmd[j] = row[6 + j] + self.kp * e_p + self.kd * e_v + self.ki * self.integral[j]
        fx, fy, fz = p.m * a_cmd[0], p.m * a_cmd[1], max(p.m * (a_cmd[2] + p.g), 0.1 * p.m * p.g)
        horiz, cap = math.hypot(fx, fy), math.tan(g.max_tilt_rad) * fz
        if horiz > cap:
            fx, fy = fx * cap / horiz, fy * cap / horiz
        psi_d = row[9]
        cps, sps = math.cos(psi_d), math.sin(psi_d)
        nrm = math.sqrt(fx * fx + fy * fy + fz * fz)
        nx, ny = (cps * fx + sps * fy) / nrm, (-sps * fx + cps * fy) / nrm
        phi_d, theta_d = -math.asin(max(-1.0, min(1.0, ny))), math.atan2(nx, fz / nrm)
        phi, theta, psi = xs[6], xs[7], xs[8]
        sph, cph, sth, cth = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
        sp, cp = math.sin(psi), math.cos(psi)
        u1 = fx * (sth * cph * cp + sph * sp) + fy * (sth * cph * sp - sph * cp) + fz * cth * cph
        e_psi = (psi_d - psi + math.pi) % (2 * math.pi) - math.pi
        r0, r1, r2 = xs[9], xs[10], xs[11]
        al0 = self.ka * (phi_d - phi) + self.kr * (row[10] - r0)
        al1 = self.ka * (theta_d - theta) + self.kr * (row[11] - r1)
        al2 = self.ka * e_psi + self.kr * (row[12] - r2)
        u = [
            max(u1, 0.0),
            p.Ix * al0 - (p.Iy - p.Iz) * r1 * r2,
            p.Iy * al1 - (p.Iz - p.Ix) * r0 * r2,
            p.Iz * al2 - (p.Ix - p.Iy) * r0 * r1,
        ]
        lo, hi = self._lo, self._hi
        feasible = True
        for gi in self._G:
            a = gi[0] * u[0] + gi[1] * u[1] + gi[2] * u[2] + gi[3] * u[3]
            if a < lo or a > hi:
                feasible = False
                break
        if feasible:
            self._saturated = False
            return np.array(u), False
        out, self._saturated = allocate(u, p, self.max_thrust_to_weight)
        return out, self._saturated


# ---------------------------------------------------------------------------------------------
# One plan, flown
@dataclass(frozen=True)
class Flight:
    """A plan flown by the plant. times_s (n,), states (n, 12) true, controls (n-1, 4) applied,
    wind_mps (n-1, 3), reference_m (n, 3) the plan's segment point at each time (what the GCU
    approved), tracking_error_m (n,) the distance between the two; saturated_steps of
    control_steps; goal_error_m and final_speed_mps at the end; wall_time_s of the flight."""

    times_s: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    wind_mps: np.ndarray
    reference_m: np.ndarray
    tracking_error_m: np.ndarray
    saturated_steps: int
    control_steps: int
    goal_error_m: float
    final_speed_mps: float
    wall_time_s: float
    model: str
    rate_hz: float

    @property
    def max_tracking_error_m(self) -> float:
        return float(np.max(self.tracking_error_m))

    @property
    def median_tracking_error_m(self) -> float:
        return float(np.median(self.tracking_error_m))

    @property
    def saturation_fraction(self) -> float:
        return self.saturated_steps / self.control_steps if self.control_steps else 0.0

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0])

    def reached(self, tolerance_m: float = RIGID_GOAL_TOLERANCE_M) -> bool:
        """Within tolerance_m of the plan's last position, at rest (RIGID_REST_SPEED_MPS)."""
        return self.goal_error_m <= tolerance_m and self.final_speed_mps <= RIGID_REST_SPEED_MPS

    def samples(self, rate_hz: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
        """(times (m,), states (m, 12)) every 1 / rate_hz s (a divisor of the plant's rate)."""
        every = max(1, int(round(self.rate_hz / rate_hz)))
        return self.times_s[::every], self.states[::every]


def fly_plan(
    plan_states,
    plan_controls,
    dt: float,
    spec: PlantSpec,
    *,
    x0=None,
    t0_s: float = 0.0,
    params: str | Params = "paper",
    gains: TrackingGains | None = None,
    settle_s: float = 3.0,
    reference: str = "smoothed",
) -> Flight:
    """Fly a plan (states (N+1, 12), controls (N, 4), step dt) with the plant of `spec` from x0
    (default: the plan's first state) at t0_s, then hold its last state for settle_s.

    "kinematic": the plan's knots as they are (tracking error 0). "rigid_body": the plant at
    spec.rate_hz under `TrackingController`; deterministic for spec.wind.seed."""
    started = time.perf_counter()
    X = np.asarray(plan_states, dtype=float)
    U = np.asarray(plan_controls, dtype=float)
    if X.ndim != 2 or X.shape[1] != NX or len(X) < 2:
        raise ValueError(f"plan_states must be (N+1, {NX}) with N >= 1, got shape {X.shape}")
    if U.shape != (len(X) - 1, NU):
        raise ValueError(f"plan_controls must be ({len(X) - 1}, {NU}), got shape {U.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    if not (np.isfinite(settle_s) and settle_s >= 0):
        raise ValueError(f"settle_s must be finite and >= 0, got {settle_s!r}")
    p = get_params(params)
    if spec.model == "kinematic":
        times = t0_s + dt * np.arange(len(X))
        return Flight(
            times, X.copy(), U.copy(), np.zeros((len(U), 3)), X[:, POS].copy(),
            np.zeros(len(X)), 0, len(U), 0.0, float(np.linalg.norm(X[-1, VEL])),
            time.perf_counter() - started, "kinematic", 1.0 / dt,
        )  # fmt: skip
    h = spec.step_s
    steps = int(round(((len(X) - 1) * dt + settle_s) / h))
    times = t0_s + h * np.arange(steps + 1)
    gains = gains or TrackingGains()
    ref = build_reference(
        X, U, dt, t0_s, times, p, kind=reference, smoothing_s=min(gains.smoothing_s, dt / 2)
    )
    plant = Plant(spec, X[0] if x0 is None else x0, params=p, t0_s=t0_s)
    ctrl = TrackingController(p, gains, max_thrust_to_weight=spec.max_thrust_to_weight)
    ctrl.follow(ref)
    states = np.empty((steps + 1, NX))
    controls = np.empty((steps, NU))
    winds = np.empty((steps, 3))
    states[0] = plant.x
    saturated = 0
    for i in range(steps):
        u, sat = ctrl.command(i, plant.x, h)
        saturated += sat
        controls[i] = u
        states[i + 1] = plant.step(u)
        winds[i] = plant.last_wind_mps
        if not np.all(np.isfinite(plant.x)):
            raise FloatingPointError(f"plant state not finite at t = {plant.t_s:.3f} s")
    err = np.linalg.norm(states[:, POS] - ref.polygon_m, axis=1)
    return Flight(
        times, states, controls, winds, ref.polygon_m, err, saturated, steps,
        float(np.linalg.norm(states[-1, POS] - X[-1, POS])),
        float(np.linalg.norm(states[-1, VEL])), time.perf_counter() - started,
        "rigid_body", spec.rate_hz,
    )  # fmt: skip
